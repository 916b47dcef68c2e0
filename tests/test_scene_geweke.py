"""Joint-distribution ("getting it right", Geweke 2004) test of the whole exact scene sampler.

Chains start from exact draws of the joint (sample_prior); each step is one sampler sweep (every move) followed
by a redraw of the objects from p(z | structure) (models.scene.sample_objects). If every move leaves the
posterior invariant, every step is again an exact joint draw, so the step-averaged statistics must match the
prior's. A wrong proposal density or combinatorial factor drifts them away from the prior."""

import math

import numpy as np
import pytest

from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M

TABLES = [(0.6, 0.5), (0.5, 0.45)]
LABELS = ("a", "b")
CONFIG = M.SceneConfig(alpha_c=4.0, alpha_t=1.0, alpha_p=1.5, c_p=1.0, alpha_eps=1.0, nw_t0=0.002,
                       nw_kappa0=0.05, label_beta=0.5)


def _stats(structure, data):
    covers = [len(sc) for sc in structure]
    assoc = [sum(len(i["parts"]) for i in sc) for sc in structure]
    types = {i["type"] for sc in structure for i in sc}
    parts = {(i["type"], k) for sc in structure for i in sc for k in i["parts"]}
    n_obj = [s.n_objects for s in data.scenes]
    return {"covers": sum(covers), "covers0": covers[0], "noise": sum(n_obj) - sum(assoc), "types": len(types),
            "parts": len(parts), "objects": sum(n_obj), "empty_covers": sum(not i["parts"] for sc in structure for i in sc)}


def _prior(rng, n):
    out = []
    for _ in range(n):
        data, st = M.sample_prior(rng, TABLES, LABELS, CONFIG)
        out.append(_stats(st, data))
    return {k: np.array([o[k] for o in out], dtype=float) for k in out[0]}


def _successive(rng, n_chains, n_steps):
    means = []
    for _ in range(n_chains):
        data, st = M.sample_prior(rng, TABLES, LABELS, CONFIG)
        rec = []
        for _ in range(n_steps):
            problem = I.make_problem(data, CONFIG)
            state = I.sweep(rng, problem, I.state_from_structure(problem, st))
            st = I.structure_of(state)
            data = M.sample_objects(rng, st, data, CONFIG)
            rec.append(_stats(st, data))
        means.append({k: np.mean([r[k] for r in rec]) for k in rec[0]}
                     | {k + "^2": np.mean([r[k] ** 2 for r in rec]) for k in ("covers", "parts", "noise")})
    return {k: np.array([m[k] for m in means]) for k in means[0]}


def _check(n_prior, n_chains, n_steps, seed, limit=4.0):
    rng = np.random.default_rng(seed)
    prior = _prior(rng, n_prior)
    for k in ("covers", "parts", "noise"):
        prior[k + "^2"] = prior[k] ** 2
    sc = _successive(rng, n_chains, n_steps)
    z = {}
    for k in sc:
        se = math.sqrt(np.var(sc[k], ddof=1) / n_chains + np.var(prior[k], ddof=1) / n_prior)
        z[k] = (sc[k].mean() - prior[k].mean()) / se if se > 0 else 0.0
    bad = {k: round(v, 2) for k, v in z.items() if abs(v) > limit}
    assert not bad, f"successive-conditional means differ from the prior (z-scores {bad}; all {z})"
    return z


def test_geweke_short():
    _check(n_prior=3000, n_chains=120, n_steps=15, seed=11)


@pytest.mark.slow
def test_geweke_long():
    _check(n_prior=20000, n_chains=800, n_steps=40, seed=12)
