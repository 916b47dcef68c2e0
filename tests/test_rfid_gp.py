"""The GP signal-strength maps of Sec. 3.5.3 (tinygp kernels, optax-learned hyperparameters) against direct
numpy/scipy computations, simulated GP data with known hyperparameters, and the MCL observation interface."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from spatialzoo.inference import rfid as inf
from spatialzoo.models import rfid as models

HYPER = {"mean": 6.0, "signal_sd": 0.9, "length": 0.8, "length_theta": 0.6, "noise_sd": 0.2}


def _kernel_np(a, b, kind, sf, length, length_theta):
    d2 = ((a[:, None, :2] - b[None, :, :2]) ** 2).sum(-1)
    k = sf**2 * np.exp(-0.5 * d2 / length**2)
    if kind == "pose":
        k = k * np.exp(-(1 - np.cos(a[:, None, 2] - b[None, :, 2])) / length_theta**2)
    return k


def _poses(rng, n, size=3.0):
    return np.column_stack([rng.uniform(0, size, n), rng.uniform(0, size, n), rng.uniform(-np.pi, np.pi, n)])


def _simulate(rng, kind, n_tags, n):
    xs, ys = [], []
    for _ in range(n_tags):
        x = _poses(rng, n)
        cov = _kernel_np(x, x, kind, HYPER["signal_sd"], HYPER["length"], HYPER["length_theta"])
        cov += HYPER["noise_sd"] ** 2 * np.eye(n)
        xs.append(x)
        ys.append(HYPER["mean"] + np.linalg.cholesky(cov) @ rng.standard_normal(n))
    return xs, ys


def _fixed(xs, ys, kind, max_points):
    """Maps with the true hyperparameters (no learning) on top of the data's own mean/sd start values."""
    return models.fit_gp_maps(xs, ys, kind, max_points=max_points, steps=0, length=HYPER["length"],
                              length_theta=HYPER["length_theta"], noise_sd=HYPER["noise_sd"])


@pytest.mark.parametrize("kind", ["point", "pose"])
def test_predictive_density_and_marginal_likelihood_match_numpy(kind):
    rng = np.random.default_rng(1)
    xs, ys = _simulate(rng, kind, 2, 7)
    gp = _fixed(xs, ys, kind, max_points=10)  # three padding rows per tag
    test = _poses(rng, 5)
    for g in range(2):
        x, y = xs[g], ys[g]
        lt = gp.length_theta if kind == "pose" else 1.0
        kxx = _kernel_np(x, x, kind, gp.signal_sd, gp.length, lt) + gp.noise_sd**2 * np.eye(len(x))
        ks = _kernel_np(test, x, kind, gp.signal_sd, gp.length, lt)
        mu = gp.mean + ks @ np.linalg.solve(kxx, y - gp.mean)
        var = gp.signal_sd**2 - np.einsum("ij,ji->i", ks, np.linalg.solve(kxx, ks.T))
        s = 6.3
        ref = stats.norm.logpdf(s, mu, np.sqrt(var + gp.noise_sd**2))
        np.testing.assert_allclose(models.gp_log_likelihood(gp, test, g, s), ref, rtol=1e-9, atol=1e-9)
        lml = models._log_marginal(gp.params, kind, gp.inputs[g], gp.values[g], gp.weight[g])
        np.testing.assert_allclose(float(lml), stats.multivariate_normal(np.full(len(x), gp.mean), kxx).logpdf(y),
                                   rtol=1e-10)


def test_pose_kernel_is_periodic_in_theta_and_positive_semidefinite():
    rng = np.random.default_rng(2)
    x = np.c_[_poses(rng, 40), np.ones(40)]
    shifted = x + np.array([0.0, 0.0, 2 * np.pi, 0.0]) * rng.integers(-2, 3, (40, 1))
    pose = models._gp_kernel("pose", 1.3, 0.7, 0.5)
    k = np.asarray(pose(x, x))
    np.testing.assert_allclose(np.asarray(pose(shifted, x)), k, atol=1e-12)
    np.testing.assert_allclose(k, _kernel_np(x, x, "pose", 1.3, 0.7, 0.5), rtol=1e-12)
    assert np.linalg.eigvalsh(k).min() > -1e-10
    # theta = pi - eps and -pi + eps are neighbours; the point kernel ignores theta
    q = np.array([[2.0, 1.0, np.pi - 0.01, 1.0], [2.0, 1.0, -np.pi + 0.01, 1.0], [2.0, 1.0, 0.0, 1.0]])
    kq = np.asarray(pose(q, q)) / 1.3**2
    assert kq[0, 1] > 0.999 and kq[0, 2] < 1e-3
    np.testing.assert_allclose(np.asarray(models._gp_kernel("point", 1.3, 0.7, 0.5)(q, q)), 1.3**2)


def test_learning_recovers_known_hyperparameters_and_maximizes_the_marginal_likelihood():
    xs, ys = _simulate(np.random.default_rng(3), "pose", 16, 50)
    # start far from the truth (lengths 2.5x and 3x, noise sd 3x), so that learning has to move
    gp = models.fit_gp_maps(xs, ys, "pose", max_points=50, steps=300, length=2.0, length_theta=1.8, noise_sd=0.6)
    learned = {k: getattr(gp, k) for k in HYPER}
    # tolerances: about 3 sds of the estimates over simulation seeds 3-8 (length 0.74-0.80, length_theta
    # 0.55-0.62, noise_sd 0.17-0.21, signal_sd 0.86-0.91)
    for key, tol in (("length", 0.15), ("length_theta", 0.2), ("noise_sd", 0.2), ("signal_sd", 0.2)):
        assert abs(learned[key] / HYPER[key] - 1) < tol, (key, learned[key])
    assert abs(learned["mean"] - HYPER["mean"]) < 0.4
    assert gp.log_marginal[-1] > gp.log_marginal[0] + 0.1

    def total(p):
        return float(jnp.sum(jax.vmap(models._log_marginal, (None, None, 0, 0, 0))(p, "pose", gp.inputs,
                                                                                     gp.values, gp.weight)))

    best = total(gp.params)
    np.testing.assert_allclose(best / gp.weight.sum(), gp.log_marginal[-1], rtol=1e-10)
    for key in gp.params:  # a local maximum: a step of 0.05 either way lowers it
        for step in (-0.05, 0.05):
            assert total({**gp.params, key: gp.params[key] + step}) < best, key


def test_padding_points_are_inert():
    xs, ys = _simulate(np.random.default_rng(4), "pose", 3, 12)
    test = _poses(np.random.default_rng(5), 6)
    a = models.fit_gp_maps(xs, ys, "pose", max_points=12, steps=30)
    b = models.fit_gp_maps(xs, ys, "pose", max_points=25, steps=30)
    assert a.weight.sum() == b.weight.sum() == 36 and b.weight.shape == (3, 25)
    np.testing.assert_allclose(a.log_marginal, b.log_marginal, rtol=1e-9)  # the same learning path
    for g in range(3):
        np.testing.assert_allclose(models.gp_log_likelihood(a, test, g, 6.1),
                                   models.gp_log_likelihood(b, test, g, 6.1), rtol=1e-9)


def test_gp_observation_sums_the_per_detection_log_likelihoods():
    xs, ys = _simulate(np.random.default_rng(6), "pose", 4, 10)
    gp = models.fit_gp_maps(xs, ys, "pose", steps=0)
    rng = np.random.default_rng(7)
    obs = inf.GPObservation(gp)
    for k in (1, 3):
        poses = np.stack([_poses(rng, 9) for _ in range(k)], axis=1)
        tags, s = rng.integers(0, 4, k), rng.normal(6, 1, k)
        ref = sum(models.gp_log_likelihood(gp, poses[:, j], tags[j], s[j]) for j in range(k))
        out = obs(poses, tags, s)
        assert out.shape == (9,)
        np.testing.assert_allclose(out, ref, rtol=1e-10)
        np.testing.assert_allclose(models.gp_log_likelihood(gp, poses, tags, s).sum(1), ref, rtol=1e-10)
    np.testing.assert_array_equal(obs(np.zeros((9, 0, 3)), np.zeros(0, int), np.zeros(0)), np.zeros(9))


def test_gp_maps_refuse_bad_input():
    xs, ys = _simulate(np.random.default_rng(8), "point", 2, 5)
    gp = models.fit_gp_maps(xs, ys, "point", steps=0)
    with pytest.raises(ValueError, match="kind"):
        models.fit_gp_maps(xs, ys, "circle")
    with pytest.raises(ValueError, match="steps"):
        models.fit_gp_maps(xs, ys, steps=-1)
    with pytest.raises(ValueError, match="max_points"):
        models.fit_gp_maps(xs, ys, max_points=0)
    with pytest.raises(ValueError, match=r"log_rssi_by_tag\[1\]"):
        models.fit_gp_maps(xs, [ys[0], ys[1][:-1]])
    with pytest.raises(ValueError, match="tag"):
        models.gp_log_likelihood(gp, xs[0], 2, 6.0)
    with pytest.raises(ValueError, match="antenna_pose"):
        models.gp_log_likelihood(gp, xs[0][:, :2], 0, 6.0)
