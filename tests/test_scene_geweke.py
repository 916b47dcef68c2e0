"""Joint-distribution ("getting it right", Geweke 2004) test of the whole exact scene sampler.

Chains start from exact draws of the joint (sample_prior); each step is one sampler sweep (every move) followed
by a redraw of the objects from p(z | structure) (models.scene.sample_objects). If every move leaves the
posterior invariant, the pair (swept structure, objects it was swept on) is again an exact joint draw, and so is
the pair after the redraw; the step-averaged statistics must match the prior's. A wrong proposal density or
combinatorial factor drifts the counts away from the prior's; a wrong pose move (a biased shift, a wrong pose
density in birth / switch) shows in the pose statistics, and a pose that does not follow its objects in the
statistics of the objects' positions relative to their instance.

The statistics are recorded on the swept structure with the objects it was swept on (before the redraw), so
that the pose / object relation the sampler produced is what is measured. They use no type or part ids (only
the grouping of objects into parts within one state), so moves that relabel or merge types keep them
meaningful."""

import math

import numpy as np
import pytest

from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M

TABLES = [(0.6, 0.5), (0.5, 0.45)]
LABELS = ("a", "b")
CONFIG = M.SceneConfig(alpha_c=4.0, alpha_t=1.0, alpha_p=1.5, c_p=1.0, alpha_eps=1.0, nw_t0=0.002,
                       nw_kappa0=0.05, label_beta=0.5)
SQUARED = ("covers", "parts", "noise", "pose_x", "pose_y", "part_ux", "part_uy")  # also compared as squares


def _stats(structure, data):
    """Counts, plus continuous summaries with known prior means: sums over instances of the pose (x, y and the
    angle's cos, sin), sums over associated objects of their offset from the instance centre (scene frame) and
    of their relative position u (instance frame), and per-part summaries of u (the part mean and spread)."""
    covers = [len(sc) for sc in structure]
    assoc = [sum(len(i["parts"]) for i in sc) for sc in structure]
    types = {i["type"] for sc in structure for i in sc}
    n_obj = [s.n_objects for s in data.scenes]
    pose = np.array([i["pose"] for sc in structure for i in sc], dtype=float).reshape(-1, 3)
    members: dict = {}  # (type, part) -> relative positions u of its objects
    d_all, u_all = [], []
    for sc, scene in zip(structure, data.scenes):
        for inst in sc:
            for k, i in inst["parts"].items():
                d = scene.xy[i] - np.asarray(inst["pose"][:2])
                u = M.to_cover_frame(scene.xy[i], inst["pose"])
                d_all.append(d)
                u_all.append(u)
                members.setdefault((inst["type"], k), []).append(u)
    d_all = np.array(d_all).reshape(-1, 2)
    u_all = np.array(u_all).reshape(-1, 2)
    means = np.array([np.mean(v, axis=0) for v in members.values()]).reshape(-1, 2)
    spread = [np.mean(np.sum((np.array(v) - np.mean(v, axis=0)) ** 2, axis=1)) for v in members.values()
              if len(v) >= 2]
    return {"covers": sum(covers), "covers0": covers[0], "noise": sum(n_obj) - sum(assoc), "types": len(types),
            "parts": len(members), "objects": sum(n_obj),
            "empty_covers": sum(not i["parts"] for sc in structure for i in sc),
            "pose_x": pose[:, 0].sum(), "pose_y": pose[:, 1].sum(), "pose_xx": np.sum(pose[:, 0] ** 2),
            "pose_yy": np.sum(pose[:, 1] ** 2), "pose_cos": np.cos(pose[:, 2]).sum(),
            "pose_sin": np.sin(pose[:, 2]).sum(), "pose_cos2": np.cos(2 * pose[:, 2]).sum(),
            "off_x": d_all[:, 0].sum(), "off_y": d_all[:, 1].sum(), "u_x": u_all[:, 0].sum(),
            "u_y": u_all[:, 1].sum(), "u_sq": np.sum(u_all**2),
            "part_ux": means[:, 0].mean() if len(means) else 0.0, "part_uy": means[:, 1].mean() if len(means) else 0.0,
            "part_mean_sq": np.sum(means**2, axis=1).mean() if len(means) else 0.0,
            "part_spread": np.mean(spread) if spread else 0.0}


def _with_squares(rec):
    return rec | {k + "^2": rec[k] ** 2 for k in SQUARED}


def _prior(rng, n):
    out = []
    for _ in range(n):
        data, st = M.sample_prior(rng, TABLES, LABELS, CONFIG)
        out.append(_with_squares(_stats(st, data)))
    return {k: np.array([o[k] for o in out], dtype=float) for k in out[0]}


def _successive(rng, n_chains, n_steps, moves=I.MOVES, sweeps=1):
    means = []
    for _ in range(n_chains):
        data, st = M.sample_prior(rng, TABLES, LABELS, CONFIG)
        rec = []
        for _ in range(n_steps):
            problem = I.make_problem(data, CONFIG)
            state = I.state_from_structure(problem, st)
            for _ in range(sweeps):
                state = I.sweep(rng, problem, state, moves=moves)
            st = I.structure_of(state)
            rec.append(_with_squares(_stats(st, data)))
            data = M.sample_objects(rng, st, data, CONFIG)
        means.append({k: np.mean([r[k] for r in rec]) for k in rec[0]})
    return {k: np.array([m[k] for m in means]) for k in means[0]}


def _check(n_prior, n_chains, n_steps, seed, limit=4.0, moves=I.MOVES, sweeps=1):
    rng = np.random.default_rng(seed)
    prior = _prior(rng, n_prior)
    sc = _successive(rng, n_chains, n_steps, moves, sweeps)
    z = {}
    for k in sc:
        se = math.sqrt(np.var(sc[k], ddof=1) / n_chains + np.var(prior[k], ddof=1) / n_prior)
        z[k] = (sc[k].mean() - prior[k].mean()) / se if se > 0 else 0.0
    bad = {k: round(v, 2) for k, v in z.items() if abs(v) > limit}
    assert not bad, f"successive-conditional means differ from the prior (z-scores {bad}; all {z})"
    return z


def test_geweke_short():
    _check(n_prior=3000, n_chains=120, n_steps=15, seed=11)


def test_geweke_group_moves():
    """The collective shed / absorb alone (``scene_groups``), several proposals per step: the structure they
    change (covers, parts, noise-free groupings) must keep the prior's statistics."""
    _check(n_prior=3000, n_chains=150, n_steps=15, seed=13, moves=("group_shed", "group_absorb"), sweeps=6)


def test_geweke_divide_unite():
    """The divide / unite pair alone (``scene_retype``), several proposals per step: the covers it splits and
    joins, and their re-drawn poses, must keep the prior's statistics."""
    _check(n_prior=3000, n_chains=150, n_steps=15, seed=14, moves=("divide", "unite"), sweeps=6)


@pytest.mark.slow
def test_geweke_long():
    _check(n_prior=20000, n_chains=800, n_steps=40, seed=12)
