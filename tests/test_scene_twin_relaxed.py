"""The Poisson-process relaxation's set likelihood (models/scene_twin.py) against a brute-force sum over every
assignment of the objects to their sources (noise or one part of one cover) on a tiny scene."""

import itertools
import math

import jax
import numpy as np
import pytest
from numpyro import handlers
from scipy import stats

from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.models import scene_twin as tw
from spatialzoo.models.scene import SceneConfig, to_cover_frame

CONFIG = SceneConfig(alpha_eps=0.7)
K, P, M, L = 2, 2, 3, 3
WIDTH, DEPTH = 1.0, 0.8


def _params(rng):
    cov = np.array([stats.invwishart(df=4, scale=0.01 * np.eye(2)).rvs(random_state=rng) for _ in range(K * P)])
    return {
        "type_stick": np.array([0.6]),
        "part_prob": rng.uniform(0.2, 0.9, (K, P)),
        "part_precision": np.linalg.inv(cov).reshape(K, P, 2, 2),
        "part_mean": rng.normal(0, 0.1, (K, P, 2)),
        "part_label_probs": rng.dirichlet(np.ones(L), (K, P)),
        "n_covers": np.array([2]),
        "cover_x": np.array([[-0.2, 0.25, 0.0]]),
        "cover_y": np.array([[0.1, -0.15, 0.3]]),
        "cover_theta": np.array([[0.4, -2.0, 1.0]]),
        "cover_type": np.array([[1, 0, 1]]),
    }


def _scene(rng):
    xy = np.array([[-0.25, 0.12], [0.3, -0.2], [0.1, 0.05], [0.62, 0.1]])  # the last is off the table
    return SceneData(tuple("abc"), (Scene("tiny", WIDTH, DEPTH, xy, rng.integers(L, size=4)),))


def brute_force_log_set_density(data, v, alpha_eps):
    """log sum over maps objects -> sources of prod_sources exp(-m) prod_{i -> source} m f(z_i)."""
    scene = data.scenes[0]
    cov = np.linalg.inv(v["part_precision"])
    sources = [(alpha_eps, lambda x, lab: float(abs(x[0]) <= WIDTH / 2 and abs(x[1]) <= DEPTH / 2) / (L * WIDTH * DEPTH))]
    for j in range(int(v["n_covers"][0])):
        pose = (v["cover_x"][0, j], v["cover_y"][0, j], v["cover_theta"][0, j])
        t = v["cover_type"][0, j]
        for k in range(P):
            def f(x, lab, pose=pose, t=t, k=k):
                u = to_cover_frame(x[None], pose)[0]
                return stats.multivariate_normal(v["part_mean"][t, k], cov[t, k]).pdf(u) * v["part_label_probs"][t, k, lab]
            sources.append((v["part_prob"][t, k], f))
    total = 0.0
    for assign in itertools.product(range(len(sources)), repeat=scene.n_objects):
        term = math.exp(-sum(m for m, _ in sources))
        for i, src in enumerate(assign):
            m, f = sources[src]
            term *= m * f(scene.xy[i], scene.labels[i])
        total += term
    return math.log(total)


@pytest.mark.parametrize("seed", [0, 1])
def test_relaxed_model_factor_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    v, data = _params(rng), _scene(rng)
    xy, labels, mask = tw.pad_objects(data)
    model = handlers.substitute(handlers.seed(tw.scene_twin_relaxed, jax.random.PRNGKey(0)), data=v)
    trace = handlers.trace(model).get_trace([(WIDTH, DEPTH)], L, xy, labels, mask, CONFIG, K=K, P=P, M=M)
    factor = float(np.sum(trace["objects"]["fn"].log_prob(trace["objects"]["value"])))
    expected = brute_force_log_set_density(data, v, CONFIG.alpha_eps)
    assert factor == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_relaxed_padding_and_no_covers():
    """Padded objects contribute nothing; with no covers the set density is the noise process' alone."""
    rng = np.random.default_rng(3)
    v, data = _params(rng), _scene(rng)
    v["n_covers"] = np.array([0])
    xy, labels, mask = tw.pad_objects(data)
    xy, labels, mask = (np.concatenate([a, np.zeros_like(a[:, :2])], axis=1) for a in (xy, labels, mask))
    model = handlers.substitute(handlers.seed(tw.scene_twin_relaxed, jax.random.PRNGKey(0)), data=v)
    trace = handlers.trace(model).get_trace([(WIDTH, DEPTH)], L, xy, labels, mask, CONFIG, K=K, P=P, M=M)
    factor = float(np.sum(trace["objects"]["fn"].log_prob(trace["objects"]["value"])))
    assert factor == -math.inf  # the off-table object cannot be noise
    keep = np.array([[True, True, True, False, False, False]])
    trace = handlers.trace(model).get_trace([(WIDTH, DEPTH)], L, xy, labels, keep, CONFIG, K=K, P=P, M=M)
    expected = -CONFIG.alpha_eps + 3 * math.log(CONFIG.alpha_eps / (L * WIDTH * DEPTH))
    assert float(np.sum(trace["objects"]["fn"].log_prob(trace["objects"]["value"]))) == pytest.approx(expected, rel=1e-12)


def test_relaxed_shape_mismatch_names_field():
    with pytest.raises(ValueError, match="xy"):
        handlers.seed(tw.scene_twin_relaxed, 0)([(1.0, 1.0)], 3, np.zeros((2, 4, 2)), np.zeros((2, 4), int),
                                                np.ones((2, 4), bool), CONFIG, K=2, P=2, M=2)
