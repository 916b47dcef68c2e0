"""numpyro inference for the scene twin (inference/scene_twin.py): the Gibbs block's conditionals against a
brute-force normalization of the relaxed joint, its stationary distribution against exact enumeration, the
conversion of draws to exact-model structures, and the end-to-end runs."""

import functools
import itertools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy import stats

from spatialzoo import cli
from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_twin as T
from spatialzoo.models import scene as M
from spatialzoo.models import scene_twin as tw

CONFIG = M.SceneConfig(alpha_eps=0.7, alpha_c=2.0)
TRUNC = T.Truncation(K=2, P=2, M=3, E=0)
L = 3
TABLES = [(1.0, 0.8), (0.9, 0.7)]


def _data():
    xy0 = np.array([[-0.25, 0.12], [-0.2, 0.05], [0.3, -0.2], [0.1, 0.05]])
    xy1 = np.array([[0.2, -0.1], [0.25, -0.05], [-0.3, 0.2]])
    return SceneData(tuple("abc"), (Scene("s0", *TABLES[0], xy0, np.array([0, 1, 2, 0])),
                                    Scene("s1", *TABLES[1], xy1, np.array([1, 2, 0]))))


def _values(seed=0):
    """Constrained values of every site of ``scene_twin_relaxed`` on ``_data``: part rates and positions chosen
    so that the conditionals are far from degenerate."""
    rng = np.random.default_rng(seed)
    cov = np.array([stats.invwishart(df=6, scale=0.02 * np.eye(2)).rvs(random_state=rng) for _ in range(4)])
    return {
        "type_stick": np.array([0.6]),
        "part_prob": rng.uniform(0.2, 0.9, (2, 2)),
        "part_precision": np.linalg.inv(cov).reshape(2, 2, 2, 2),
        "part_mean": rng.normal(0, 0.08, (2, 2, 2)),
        "part_label_probs": rng.dirichlet(np.ones(L), (2, 2)),
        "n_covers": np.array([2, 1]),
        "cover_x": np.array([[-0.22, 0.25, 0.0], [0.22, -0.1, 0.3]]),
        "cover_y": np.array([[0.1, -0.15, 0.3], [-0.08, 0.1, 0.2]]),
        "cover_theta": np.array([[0.4, -2.0, 1.0], [3.0, -0.5, 2.0]]),
        "cover_type": np.array([[1, 0, 1], [0, 1, 1]]),
    }


def _twin_sites(v):
    """The same values as the reparameterized sites the Gibbs block sees."""
    w, d = np.array(TABLES).T
    out = {k: jnp.asarray(v[k]) for k in ("type_stick", "part_prob", "part_precision", "part_mean",
                                          "part_label_probs", "n_covers", "cover_type")}
    out["cover_x_unit"] = jnp.asarray(v["cover_x"] / w[:, None] + 0.5)
    out["cover_y_unit"] = jnp.asarray(v["cover_y"] / d[:, None] + 0.5)
    out["cover_theta_unwrapped"] = jnp.asarray(v["cover_theta"])
    return out


@functools.lru_cache(maxsize=1)
def _joint_fn():
    xy, labels, mask = tw.pad_objects(_data())
    args = (TABLES, L, xy, labels, mask, CONFIG)
    kwargs = {"K": TRUNC.K, "P": TRUNC.P, "M": TRUNC.M}
    return jax.jit(lambda v: log_density(tw.scene_twin_relaxed, args, kwargs, v)[0])


def _joint(v):
    """log density of ``scene_twin_relaxed`` on ``_data()`` with every site fixed (numpyro's ``log_density``)."""
    return float(_joint_fn()({k: jnp.asarray(x) for k, x in v.items()}))


def _softmax(x):
    x = np.asarray(x, float)
    return np.exp(x - np.logaddexp.reduce(x))


@jax.jit
def _slot_terms(arr, sites):
    log_w, pi, mu, cov, gamma, cx, cy, theta = T._params(arr, sites, TRUNC.K)
    return (*T.slot_type_terms(arr, pi, mu, cov, gamma, cx, cy, theta), log_w)


def _terms(data, v):
    arr = T._arrays(data, CONFIG, TRUNC)
    return arr, *_slot_terms(arr, _twin_sites(v))


@pytest.mark.parametrize("scene", [0, 1])
def test_n_covers_conditional_equals_enumeration(scene):
    data, v = _data(), _values()
    brute = []
    for n in range(TRUNC.M + 1):
        w = {**v, "n_covers": v["n_covers"].copy()}
        w["n_covers"][scene] = n
        brute.append(_joint(w))
    arr, A, mass, _ = _terms(data, v)
    args = (A[scene], mass, arr.log_noise[scene], arr.mask[scene], jnp.asarray(v["cover_type"][scene]))
    got = T.n_covers_logits(*args, arr.cover_prior[scene], CONFIG.alpha_eps)
    np.testing.assert_allclose(_softmax(got), _softmax(brute), rtol=1e-9, atol=1e-12)
    assert 0.02 < _softmax(brute).max() < 0.98  # not degenerate, so the check has power
    # the same comparison rejects a conditional that forgets the Poisson prior of the cover count (5.2)
    wrong = T.n_covers_logits(*args, jnp.zeros(TRUNC.M + 1), CONFIG.alpha_eps)
    assert np.max(np.abs(_softmax(wrong) - _softmax(brute))) > 0.05


@pytest.mark.parametrize("scene,slot", [(0, 0), (0, 1), (1, 0), (0, 2)])
def test_cover_type_conditional_equals_enumeration(scene, slot):
    """Slots of existing covers and (0, 2) one that does not exist (its conditional is the prior)."""
    data, v = _data(), _values()
    brute = []
    for k in range(TRUNC.K):
        w = {**v, "cover_type": v["cover_type"].copy()}
        w["cover_type"][scene, slot] = k
        brute.append(_joint(w))
    arr, A, mass, log_w = _terms(data, v)
    exists = jnp.arange(TRUNC.M) < v["n_covers"][scene]
    args = (A[scene], mass, arr.log_noise[scene], arr.mask[scene], exists, jnp.asarray(v["cover_type"][scene]),
            slot)
    np.testing.assert_allclose(_softmax(T.type_logits(*args, log_w)), _softmax(brute), rtol=1e-9, atol=1e-12)
    if slot < v["n_covers"][scene]:
        assert 0.02 < _softmax(brute).max() < 0.98
        # ... and rejects one that drops the expected-emission term -sum_p pi of the relaxation
        wrong = T.type_logits(A[scene], jnp.zeros_like(mass), *args[2:], log_w)
        assert np.max(np.abs(_softmax(wrong) - _softmax(brute))) > 0.02


def _stationary_check(arr, data, v, n_chains=4000, steps=25):
    """Chi-square statistic of the Gibbs block's states after ``steps`` sweeps (independent chains from uniform
    starts, continuous sites fixed) against the exact joint conditional p(n_covers, cover_type | rest) of scene
    0, enumerated with ``log_density`` (scene 1 is held at its values by conditioning on it)."""
    sites = _twin_sites(v)
    configs = list(itertools.product(range(TRUNC.M + 1), *[range(TRUNC.K)] * TRUNC.M))
    logp = []
    for n, *t in configs:
        w = {**v, "n_covers": v["n_covers"].copy(), "cover_type": v["cover_type"].copy()}
        w["n_covers"][0], w["cover_type"][0] = n, t
        logp.append(_joint(w))
    exact = _softmax(logp)
    one = arr._replace(**{f: getattr(arr, f)[:1] for f in arr._fields})
    hmc = {k: (x[:1] if k.startswith("cover_") else x) for k, x in sites.items()}

    def chain(key):
        k0, k1, k2 = jax.random.split(key, 3)
        g = {"n_covers": jax.random.randint(k0, (1,), 0, TRUNC.M + 1),
             "cover_type": jax.random.randint(k1, (1, TRUNC.M), 0, TRUNC.K)}

        def body(g, k):
            return T.gibbs_update(k, g, hmc, one, CONFIG.alpha_eps, TRUNC.K), None

        g, _ = jax.lax.scan(body, g, jax.random.split(k2, steps))
        return g["n_covers"][0] * TRUNC.K ** TRUNC.M + jnp.sum(g["cover_type"][0] * TRUNC.K ** jnp.arange(TRUNC.M)[::-1])

    idx = np.asarray(jax.jit(jax.vmap(chain))(jax.random.split(jax.random.PRNGKey(1), n_chains)))
    freq = np.bincount(idx, minlength=len(configs)) / n_chains
    expected = exact * n_chains
    big = expected >= 5
    chi2 = float(np.sum((freq[big] * n_chains - expected[big]) ** 2 / expected[big]))
    return chi2, int(big.sum()) - 1, exact


def test_gibbs_block_samples_the_exact_joint_conditional():
    """Stated bound: the chi-square statistic over the cells with >= 5 expected counts stays below its 0.999
    quantile; a Gibbs block built on a conditional without the cover-count prior fails the same check."""
    data, v = _data(), _values()
    arr = T._arrays(data, CONFIG, TRUNC)
    chi2, dof, exact = _stationary_check(arr, data, v)
    assert np.sort(exact)[-1] < 0.9 and dof >= 5
    assert chi2 < stats.chi2.ppf(0.999, dof)
    chi2_wrong, dof, _ = _stationary_check(arr._replace(cover_prior=jnp.zeros_like(arr.cover_prior)), data, v)
    assert chi2_wrong > stats.chi2.ppf(0.999, dof)


def test_correspondences_follow_their_conditional_for_a_single_object():
    """One object: its source is drawn with probability proportional to its term of lambda(z)."""
    v = _values()
    scene = Scene("one", *TABLES[0], np.array([[-0.2, 0.08]]), np.array([0]))
    data = SceneData(tuple("abc"), (scene, _data().scenes[1]))
    arr = T._arrays(data, CONFIG, TRUNC)
    terms = np.asarray(T._source_terms(arr, _twin_sites(v), TRUNC.K))[0, 0]
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    many = np.asarray(jax.vmap(lambda k: T._correspondences(k, arr, _twin_sites(v), TRUNC.K))(keys))[:, 0, 0]
    freq = np.bincount(many + 1, minlength=len(terms)) / len(many)
    p = _softmax(terms)
    assert np.sort(p)[-2] > 0.1  # at least two plausible sources
    assert np.all(np.abs(freq - p) <= 4 * np.sqrt(p * (1 - p) / len(many)) + 1e-12)


def test_conversion_gives_a_valid_exact_structure():
    """Every object assigned to a part is in the structure (no two objects of one part of one cover), the exact
    model accepts it with a finite joint equal to ``models.scene.log_joint``, and summarize agrees."""
    data, v = _data(), _values()
    problem = I.make_problem(data, CONFIG)
    sites = _twin_sites(v)
    arr = T._arrays(data, CONFIG, TRUNC)
    cx, cy, theta = (np.asarray(x) for x in T.poses(arr, sites))
    crowded = {**v, "part_prob": np.full((2, 2), 5.0)}  # every object wants a part: collisions are likely
    for seed in range(8):
        for vv in (v, crowded):
            assign = T.sample_correspondences(jax.random.PRNGKey(seed), data, CONFIG, TRUNC, _twin_sites(vv))
            for s, sc in enumerate(data.scenes):
                a = assign[s, :sc.n_objects]
                used = a[a >= 0]
                assert len(used) == len(set(used.tolist()))
                assert np.all(used // TRUNC.P < vv["n_covers"][s])
            structure = T.to_structure(assign, cx, cy, theta, v["cover_type"], data, TRUNC.P)
            assert sum(len(i["parts"]) for sc in structure for i in sc) == int(np.sum(assign >= 0))
            assert all(inst["parts"] for sc in structure for inst in sc)
            exact = M.log_joint(structure, data, CONFIG)
            state = I.state_from_structure(problem, structure)
            summary = I.summarize(state, problem)
            assert math.isfinite(exact) and summary["log_joint"] == pytest.approx(exact, rel=1e-10)
            assert list(summary["n_covers"]) == [len(sc) for sc in structure]


def test_envelope_wraps_to_the_uniform():
    """The angle reparameterization's density on the real line sums over 2 pi shifts to 1 / (2 pi)."""
    density = jax.jit(lambda x: jnp.exp(T._Envelope().log_prob(x)))
    x = np.linspace(-math.pi, math.pi, 7)
    total = np.asarray(density(x[:, None] + 2 * math.pi * np.arange(-8, 9))).sum(1)
    np.testing.assert_allclose(total, 1 / (2 * math.pi), rtol=1e-10)
    grid = np.linspace(-15, 15, 30001)
    assert float(np.sum(density(grid)) * (grid[1] - grid[0])) == pytest.approx(1.0, rel=1e-6)


def test_bad_input_names_the_field():
    data = _data()
    with pytest.raises(ValueError, match="K"):
        T.run_twin(data, CONFIG, 1, 2, 2, 0, truncation=T.Truncation(K=0))
    with pytest.raises(ValueError, match="M"):
        T.run_twin(data, CONFIG, 1, 2, 2, 0, truncation=T.Truncation(M=2.5))
    with pytest.raises(ValueError, match="truncation"):
        T.run_twin(data, CONFIG, 1, 2, 2, 0, truncation=(2, 2, 2, 2))
    with pytest.raises(ValueError, match="chains"):
        T.run_twin(data, CONFIG, 0, 2, 2, 0)
    with pytest.raises(ValueError, match="draws"):
        T.run_twin(data, CONFIG, 1, 0, 2, 0)
    with pytest.raises(ValueError, match="labels"):
        T.complete_twin(data, SceneData(tuple("xyz"), data.scenes), CONFIG, 1, 2, 2, 0)


@pytest.mark.slow
def test_run_twin_end_to_end_and_deterministic():
    """Same seed, same draws; the draws have summarize's variables; completion entries in the zoo's format."""
    data = _data()
    kw = {"chains": 2, "draws": 3, "warmup": 3, "seed": 5, "progress": False, "truncation": TRUNC}
    res, entries = T.complete_twin(SceneData(data.labels, data.scenes[:1]), SceneData(data.labels, data.scenes[1:]),
                                   CONFIG, **kw)
    again = T.run_twin(data, CONFIG, **kw)
    assert set(res.draws) == {"n_covers", "n_types", "n_parts", "log_joint", "cover_of", "part_of", "type_of"}
    for k in res.draws:
        np.testing.assert_array_equal(res.draws[k], again.draws[k])
    assert res.draws["n_covers"].shape == (2, 3, 2) and res.draws["cover_of"].shape == (2, 3, data.n_objects)
    assert np.all(np.isfinite(res.draws["log_joint"]))
    problem = I.make_problem(data, CONFIG)
    for c, state in enumerate(res.final_states):
        assert I.summarize(state, problem)["log_joint"] == res.draws["log_joint"][c, -1]
    keys = {"scene", "chain", "instance", "type", "part", "p_missing", "label_probabilities", "mean", "cov"}
    assert all(set(e) == keys and e["scene"] == "s1" for e in entries)
    assert res.compile_seconds > 0 and res.sampling_seconds > 0


@pytest.mark.slow
def test_cli_fit_numpyro_writes_netcdf(tmp_path):
    import arviz as az

    out = tmp_path / "fit"
    assert cli.main(["fit", "scene", "--sampler", "numpyro", "--chains", "1", "--draws", "3", "--warmup", "3",
                     "--no-progress", "--out", str(out)]) == 0
    post = az.from_netcdf(str(out / "numpyro.nc")).posterior
    for var in ("n_covers", "total_covers", "n_types", "n_parts", "log_joint", "cover_of"):
        assert var in post and post[var].sizes["draw"] == 3
    assert "compile_seconds" in post.attrs
    assert json.loads((out / "run.json").read_text())["samplers"] == ["numpyro"]
