"""The single-type birth / death pair of inference/scene_singletons.py: its ratios scored as sampled and undone
exactly, and a chain of it (with the pose moves) against the exact posterior of a five-object table; the
clutter-as-covers state that scripts/bench_scene_regimes.py starts from."""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from test_scene_helpers import trained_state

from spatialzoo.data import scene as sd
from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_singletons as S
from spatialzoo.models import scene as M

XY = np.array([[-0.4, 0.1], [0.5, -0.3], [0.1, -0.1], [0.2, 0.6], [-0.3, -0.5]])
LABELS = np.array([0, 0, 0, 1, 1])
MOVES = ("single_type_birth", "single_type_death", "shift", "pose", "single_scale")


def _five_objects():
    """Three objects of label a and two of label b near the middle of a 4 x 4 m table: wide enough that the
    covers' positions, integrated over, never meet its edge."""
    cfg = M.SceneConfig(nw_t0=0.004, nw_kappa0=0.5, label_beta=0.5, alpha_eps=5.0)
    return I.make_problem(SceneData(("a", "b"), (Scene("s", 4.0, 4.0, XY, LABELS),)), cfg)


def _explanations():
    """Every state the pair reaches from all-noise: up to two single-object types, each of >= 2 of the five
    objects (of one label or mixed), as a tuple of object tuples."""
    subsets = [c for r in range(2, 6) for c in itertools.combinations(range(5), r)]
    pairs = [tuple(sorted((a, b))) for a, b in itertools.combinations(subsets, 2) if not set(a) & set(b)]
    return [()] + [(a,) for a in subsets] + pairs


def _structure(key):
    rng = np.random.default_rng(0)
    return [[{"pose": (float(XY[o, 0] + 0.03), float(XY[o, 1] - 0.02), float(rng.uniform(-3, 3))), "type": t,
              "parts": {0: o}} for t, objs in enumerate(key) for o in objs]]


def _exact(problem) -> dict:
    """The posterior of each explanation. A single-object cover's angle is free and its centre an isometry of
    its relative position u, so the poses integrate out: the joint at any poses, minus the normal-Wishart
    density (5.15) of the types' u's there, plus log 2 pi per cover."""
    logm = {}
    for key in _explanations():
        state = I.state_from_structure(problem, _structure(key))
        logm[key] = state.log_joint
        for ts in state.types.values():
            q = next(iter(ts.parts.values()))
            logm[key] += (q.n * math.log(2 * math.pi) - K.nw_log_ml(
                float(q.n), q.sx[0], q.sx[1], q.sxx[0, 0], q.sxx[0, 1], q.sxx[1, 1], I.nw_args(problem.config)))
    v = np.array(list(logm.values()))
    p = np.exp(v - v.max())
    return dict(zip(logm, p / p.sum()))


def _explanation(state):
    types: dict = {}
    for inst in state.scenes[0].instances:
        types.setdefault(inst.type, []).append(inst.parts[0][1])
    return tuple(sorted(tuple(sorted(objs)) for objs in types.values()))


def test_single_type_moves_keep_the_exact_posterior_of_the_explanations():
    """A chain of the pair (and the pose moves) from all-noise spends in each of the 52 explanations, and with
    0, 1 and 2 types, the time of its exact posterior (batch means over 20 blocks, 4 standard errors plus
    0.005)."""
    problem = _five_objects()
    exact = _exact(problem)
    rng = np.random.default_rng(1)
    state = I.state_from_structure(problem, _structure(()))
    keys = list(exact)
    hits, counts = [], {}
    for _ in range(30000):
        state = I.sweep(rng, problem, state, counts, moves=MOVES)
        hits.append(keys.index(_explanation(state)))
    assert counts["single_type_death"][1] > 1000
    blocks = np.array_split(np.array(hits), 20)
    events = {key: [key] for key in keys} | {f"{n} types": [k for k in keys if len(k) == n] for n in range(3)}
    for name, members in events.items():
        codes = [keys.index(k) for k in members]
        frac = np.array([np.mean(np.isin(block, codes)) for block in blocks])
        p = sum(exact[k] for k in members)
        se = frac.std(ddof=1) / math.sqrt(len(frac))
        assert abs(frac.mean() - p) < 4 * se + 0.005, f"{name}: chain {frac.mean():.4f} vs exact {p:.4f} (se {se:.4f})"


@pytest.fixture(scope="module")
def trained():
    return trained_state(5, 15)


def test_single_type_birth_is_scored_as_sampled_and_undone_by_the_death(trained):
    """Every birth from a trained state: scoring its objects and poses gives its log ratio; the death of the new
    type returns the start's structure with minus that ratio; the death of each single type of the last birth's
    state leaves its objects to noise."""
    problem, state = trained
    rng = np.random.default_rng(4)
    births = deaths = 0
    for _ in range(600):
        res = S.propose_single_type_birth(rng, problem, state)
        if res is None:
            continue
        new, log_r = res
        t = max(new.types)
        covers = sorted((s, inst.parts[0][1], inst.pose) for s, sc in enumerate(new.scenes) for inst in sc.instances
                        if inst.type == t)
        target = ([(s, o) for s, o, _ in covers], [pose for *_, pose in covers])
        assert S.propose_single_type_birth(None, problem, state, target=target)[1] == pytest.approx(log_r, abs=1e-9)
        back, log_back = S.propose_single_type_death(None, problem, new, t=t)
        assert sorted(map(sorted, _covers_of(back))) == sorted(map(sorted, _covers_of(state)))
        assert log_back == pytest.approx(-log_r, abs=1e-9) and back.log_joint == pytest.approx(state.log_joint)
        births += 1
    state = new
    for t in S._group_types(state):
        objects = {(s, inst.parts[0][1]) for s, sc in enumerate(state.scenes) for inst in sc.instances
                   if inst.type == t}
        dead, log_r = S.propose_single_type_death(None, problem, state, t=t)
        assert t not in dead.types and np.isfinite(log_r)
        assert objects <= {(s, i) for s, sc in enumerate(dead.scenes) for i in sc.noise}
        deaths += 1
    assert births > 50 and deaths > 0


def _covers_of(state):
    return [[(s, tuple(sorted(i for _, i in inst.parts))) for inst in sc.instances] for s, sc in enumerate(state.scenes)]


def test_single_type_death_refuses_a_type_it_cannot_take():
    problem = _five_objects()
    state = I.state_from_structure(problem, _structure(((0, 1),)))
    assert S.propose_single_type_death(np.random.default_rng(0), problem,
                                       I.state_from_structure(problem, _structure(()))) is None
    with pytest.raises(ValueError, match="t: type 7"):
        S.propose_single_type_death(None, problem, state, t=7)


def test_clutter_as_covers_fixture_is_that_state_on_the_default_tables():
    """scripts/bench_scene_regimes.py starts from scripts/fixtures/scene_clutter_as_covers.json: on the 25 default
    training tables it must be a valid state (finite log joint) whose cover types own no clutter part and whose
    clutter-only types hold covers of their own (the explanation the script measures chains leaving)."""
    data = sd.load(None)
    problem = I.make_problem(SceneData(data.labels, data.scenes[:25]), M.SceneConfig())
    fixture = Path(__file__).parents[1] / "scripts" / "fixtures" / "scene_clutter_as_covers.json"
    state = I.state_from_structure(problem, json.loads(fixture.read_text()))
    assert np.isfinite(state.log_joint)
    clutter = {data.labels.index("salt"), data.labels.index("vase")}
    total = sum(ts.n_instances for ts in state.types.values())
    major = {t for t, ts in state.types.items() if ts.n_instances >= 0.1 * total}
    in_major = [int(problem.data.scenes[s].labels[i]) in clutter for s, sc in enumerate(state.scenes)
                for inst in sc.instances if inst.type in major for _, i in inst.parts]
    assert len(major) == 2 and not any(in_major)
    assert sum(len(sc.instances) for sc in state.scenes) >= 97  # the script's default threshold
    assert any(S._is_singleton(ts) and ts.n_instances >= 5 for ts in state.types.values())
