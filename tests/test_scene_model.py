"""The resolved joint of the scene model: its conjugate pieces, combinatorial factors and configuration."""

import math

import numpy as np
import pytest
from scipy.special import gammaln

from spatialzoo.data import scene as sd
from spatialzoo.models import processes
from spatialzoo.models import scene as M
from spatialzoo.numeric import normal_factor


def test_ibp_term_is_ibp_log_prob_plus_the_new_part_factorials():
    """The n_+! of Eq. 5.14: canonical parts = ordered-matrix probability times each customer's n_+!."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        z = processes.ibp_sample(rng, 6, alpha=2.5, c=0.7)
        first = np.argmax(z, axis=0)
        k_new = np.bincount(first, minlength=z.shape[0])
        expected = processes.ibp_log_prob(z, 2.5, 0.7) + gammaln(k_new + 1).sum()
        assert M.ibp_structure_term(z.shape[0], z.sum(0), 2.5, 0.7) == pytest.approx(expected, abs=1e-9)


def test_ibp_term_predictive_is_eq_5_13_and_5_14():
    """Adding one instance to a type multiplies the term by prod_k (5.13) and n_+! Pois(n_+) (5.14)."""
    alpha, c, n = 2.5, 0.25, 4
    m = np.array([3, 1, 2])
    base = M.ibp_structure_term(n, m, alpha, c)
    # the new instance activates parts 0 and 2 and two new parts
    new = M.ibp_structure_term(n + 1, np.array([4, 1, 3, 1, 1]), alpha, c)
    rate = c * alpha / (n + c)
    pred = (3 / (n + c)) * ((n - 1 + c) / (n + c)) * (2 / (n + c)) * math.factorial(2) * rate**2 * math.exp(-rate) / 2
    assert new - base == pytest.approx(math.log(pred), abs=1e-10)


def test_log_joint_counts_noise_and_instances_with_their_factorials():
    data = sd.load(None)
    cfg = M.SceneConfig()
    empty = [[] for _ in data.scenes]
    expected = 0.0
    for s in data.scenes:
        n = s.n_objects
        expected += (n * math.log(cfg.alpha_eps) - cfg.alpha_eps - n * math.log(len(data.labels) * s.area)
                     - cfg.alpha_c * s.area - gammaln(n + 1))
    assert M.log_joint(empty, data, cfg) == pytest.approx(expected)
    one = [list(sc) for sc in empty]
    one[0] = [{"pose": (0.0, 0.0, 0.3), "type": "a", "parts": {}}]
    area = data.scenes[0].area
    # one empty instance: lambda / (2 pi |A|) * CRP(1 customer) = 1 * IBP(no parts) = exp(-alpha_p)
    diff = math.log(cfg.alpha_c * area / (2 * math.pi * area)) - cfg.alpha_p
    assert M.log_joint(one, data, cfg) - M.log_joint(empty, data, cfg) == pytest.approx(diff)
    one[0] = [{"pose": (9.0, 0.0, 0.3), "type": "a", "parts": {}}]
    assert M.log_joint(one, data, cfg) == -math.inf


def test_sample_prior_counts_follow_their_poisson_rates():
    cfg = M.SceneConfig(alpha_c=3.0, alpha_eps=1.5)
    rng = np.random.default_rng(0)
    covers, noise = [], []
    for r in range(300):
        data, st = M.sample_prior(rng, [(1.0, 0.8)], ("a", "b"), cfg)
        covers.append(len(st[0]))
        noise.append(data.scenes[0].n_objects - sum(len(i["parts"]) for i in st[0]))
        if r < 40:
            assert np.isfinite(M.log_joint(st, data, cfg))
    assert abs(np.mean(covers) - 2.4) < 4 * math.sqrt(2.4 / 300)
    assert abs(np.mean(noise) - 1.5) < 4 * math.sqrt(1.5 / 300)


def test_normal_factor_gives_numpys_multivariate_normal_draws_bit_for_bit():
    """The simulators' shortcut (``numeric.normal_factor``): the same draws as ``rng.multivariate_normal`` for
    covariances from wide to nearly singular, 2-D and 3-D (the factor with V^T in place of U differs)."""
    picker = np.random.default_rng(0)
    fast, slow = np.random.default_rng(1), np.random.default_rng(1)
    for d in (2, 3):
        for scale in (1e-6, 1e-2, 1.0, 1e3):
            a = picker.normal(size=(d, d))
            cov = scale * (a @ a.T + 1e-9 * np.eye(d))
            mean = picker.normal(size=d)
            factor = normal_factor(cov)
            for _ in range(20):
                assert np.array_equal(mean + fast.standard_normal(d) @ factor.T, slow.multivariate_normal(mean, cov))


def test_config_defaults_and_overrides():
    cfg = M.load_config(None)
    assert (cfg.alpha_eps, cfg.c_p, cfg.alpha_p, cfg.alpha_t, cfg.alpha_c) == (0.5, 0.25, 2.5, 5.0, 1.0)
    assert M.load_config({"alpha_t": 2}).alpha_t == 2


@pytest.mark.parametrize("key, value", [("alpha_t", 0), ("alpha_c", -1.0), ("c_p", float("nan")),
                                        ("nw_t0", 0.0), ("label_beta", "x"), ("alpha_eps", -0.5)])
def test_config_refuses_non_positive_values(key, value):
    with pytest.raises(ValueError, match=key):
        M.load_config({key: value})


def test_config_refuses_unknown_keys():
    with pytest.raises(ValueError, match="unknown key.*alpha_m"):
        M.load_config({"alpha_m": 1.0})


@pytest.mark.parametrize("n", [0, 1, 5, 40])
def test_part_predictive_equals_the_normal_wishart_reference(n):
    """models.scene.part_predictive (numpy, for the sampler's inner loop) against conjugate.nw_predictive (Eq. A.7)."""
    from spatialzoo.models import conjugate

    cfg = M.SceneConfig()
    u = np.random.default_rng(n).normal([0.1, -0.2], 0.03, size=(n, 2))
    df, mu, scale = M.part_predictive(cfg, n, u.sum(0), u.T @ u)
    ref_df, ref_mu, ref_scale = conjugate.nw_predictive(cfg.nw, n, u.sum(0), u.T @ u)
    assert df == pytest.approx(float(ref_df))
    np.testing.assert_allclose(mu, np.asarray(ref_mu), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(scale, np.asarray(ref_scale), rtol=1e-10)
