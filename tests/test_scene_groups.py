"""Per-move checks of the collective group shed / absorb (inference/scene_groups.py)."""

import math
from collections import Counter

import numpy as np
import pytest
from test_scene_helpers import assert_time_odds, one_or_two_covers, trained_state

from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_groups as G
from spatialzoo.models import scene as M

SETTING = {0: (-0.04, 0.0), 1: (0.04, 0.0)}  # labels a, b about a plate centre
CEREAL = {2: (0.0, -0.03), 3: (0.0, 0.03)}  # labels c, d about a cereal centre


def _tables(n_scenes=8, n_composite=3, seed=0):
    """Tables each holding a plate setting (a, b) at (-0.15, 0) and a cereal set (c, d) at (0.15, 0), jittered;
    returns the data and the plain structures of the clean state and of the state where the first
    ``n_composite`` plate covers swallowed their cereal set (its objects in two parts of their own)."""
    rng = np.random.default_rng(seed)
    scenes, clean, composite = [], [], []
    for s in range(n_scenes):
        plate, cereal = np.array([-0.15, 0.0]) + rng.normal(0, 0.01, 2), np.array([0.15, 0.0]) + rng.normal(0, 0.04, 2)
        xy = [plate + off + rng.normal(0, 0.003, 2) for off in SETTING.values()]
        xy += [cereal + off + rng.normal(0, 0.003, 2) for off in CEREAL.values()]
        scenes.append(Scene(f"t{s}", 0.6, 0.5, np.array(xy), np.array([0, 1, 2, 3])))
        p_inst = {"pose": (*plate, 0.0), "type": "plate", "parts": {0: 0, 1: 1}}
        c_inst = {"pose": (*cereal, 0.0), "type": "cereal", "parts": {0: 2, 1: 3}}
        clean.append([p_inst, c_inst])
        if s < n_composite:
            composite.append([{**p_inst, "parts": {0: 0, 1: 1, 2: 2, 3: 3}}])
        else:
            composite.append([p_inst, c_inst])
    return SceneData(("a", "b", "c", "d"), tuple(scenes)), clean, composite


def _grouping(state: I.State):
    """The state up to type and part ids and poses: objects per part, instance and type, and the noise."""
    groups = {}
    for s, sc in enumerate(state.scenes):
        for inst in sc.instances:
            for k, i in inst.parts:
                groups.setdefault(("part", inst.type, k), set()).add((s, i))
            groups.setdefault(("type", inst.type), set()).add((s, tuple(sorted(i for _, i in inst.parts))))
    return sorted((key[0], sorted(v)) for key, v in groups.items()), [sc.noise for sc in state.scenes]


def _same(x: I.State, y: I.State) -> bool:
    """Equal up to type and part ids: the same grouping, poses and joint."""
    poses = [sorted(i.pose for i in sc.instances) for sc in x.scenes]
    return (_grouping(x) == _grouping(y) and poses == [sorted(i.pose for i in sc.instances) for sc in y.scenes]
            and x.log_joint == pytest.approx(y.log_joint, abs=1e-8))


def _order(state):
    """Per scene the instances' (pose, objects) in list order."""
    return [[(inst.pose, G._objects(inst)) for inst in sc.instances] for sc in state.scenes]


def _changed(old, new, s, keep_pose: bool):
    """Object sets of scene s's instances present in ``new`` but not in ``old``, with a pose of ``old``'s
    instances (the holders of a shed, the absorbers) or without (the shed covers)."""
    before = {G._objects(i) for i in old.scenes[s].instances}
    poses = {i.pose for i in old.scenes[s].instances}
    return [G._objects(i) for i in new.scenes[s].instances
            if G._objects(i) not in before and (i.pose in poses) == keep_pose]


@pytest.fixture(scope="module")
def composite():
    data, clean, comp = _tables()
    problem = I.make_problem(data, M.SceneConfig())
    return problem, I.state_from_structure(problem, clean), I.state_from_structure(problem, comp)


def test_group_shed_leaves_the_composite_covers_in_one_move(composite):
    """Three plate covers that swallowed their cereal sets: the group shed alone reaches the clean grouping."""
    problem, clean, comp = composite
    assert clean.log_joint > comp.log_joint
    rng = np.random.default_rng(0)
    state, counts = comp, {}
    for _ in range(40):
        state = I.sweep(rng, problem, state, counts, moves=("group_shed",))
    assert counts["group_shed"][1] >= 1
    assert _grouping(state) == _grouping(clean)


@pytest.mark.parametrize("start", ["composite", "trained"])
def test_shed_and_absorb_undo_each_other_with_opposite_ratios(composite, start):
    """Every shed proposal is undone by the absorb of its new covers into their holders (scored independently,
    as a target), which returns the start state with minus the shed's log ratio; and every absorb proposal
    likewise by the shed of the absorbed objects."""
    problem, state = (composite[0], composite[2]) if start == "composite" else trained_state(5, 15)
    rng = np.random.default_rng(1)
    done = Counter()
    for _ in range(300):
        out = G.propose_group_shed(rng, problem, state)
        if out is not None and np.isfinite(out[0].log_joint):
            new, log_r = out
            pairs, parts_in_s, b = [], {}, None
            for s in range(len(state.scenes)):
                for c_obj in _changed(state, new, s, keep_pose=False):
                    holder = next(i for i in state.scenes[s].instances if c_obj < G._objects(i))
                    pairs.append((s, c_obj, G._objects(holder) - c_obj))
                    parts_in_s.update({(s, i): k for k, i in holder.parts})
                    b = next(i.type for i in new.scenes[s].instances if G._objects(i) == c_obj)
            back, log_back = G._absorb_move(problem, new, holder.type, b, G._pairs_in_order(new, pairs),
                                            target=parts_in_s)
            assert _same(back, state) and log_back == pytest.approx(-log_r, abs=1e-9)
            done["shed"] += 1
        out = G.propose_group_absorb(rng, problem, state)
        if out is not None and np.isfinite(out[0].log_joint):
            new, log_r = out
            groups, c_of = [], {}
            for s in range(len(state.scenes)):
                for joined in _changed(state, new, s, keep_pose=True):
                    pose = new.scenes[s].instances[G._position(new, s, joined)].pose
                    c_obj = next(G._objects(i) for i in state.scenes[s].instances
                                 if G._objects(i) < joined and i.pose != pose)
                    groups.append((s, G._position(new, s, joined), c_obj))
                    c_of[s, c_obj] = (state.scenes[s].instances[G._position(state, s, c_obj)],
                                      G._position(state, s, c_obj))
            a = new.scenes[groups[0][0]].instances[groups[0][1]].type
            b = next(iter(c_of.values()))[0].type
            back, log_back = G._shed_move(problem, new, G._Shed(a, sorted(groups), b), target=c_of)
            assert _same(back, state) and _order(back) == _order(state)
            assert log_back == pytest.approx(-log_r, abs=1e-9)
            done["absorb"] += 1
    assert done["shed"] >= 5 and done["absorb"] >= (3 if start == "composite" else 1)


def test_absorb_choices_follow_their_density(composite, monkeypatch):
    """The absorb's steps (1)-(2) choose (a, b, pairs) with the probability ``_log_pairs`` gives them (the
    ratio of both moves rests on it)."""
    problem, clean, _ = composite
    seen = Counter()
    monkeypatch.setattr(G, "_absorb_move", lambda problem, state, a, b, pairs, rng=None: seen.update(
        [(a, b, tuple(pairs))]))
    rng = np.random.default_rng(2)
    n = 20000
    for _ in range(n):
        G.propose_group_absorb(rng, problem, clean)
    assert len(seen) > 20
    for (a, b, pairs), hits in seen.most_common(12):
        p = math.exp(G._log_pairs(clean, a, b, list(pairs)))
        assert hits / n == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / n) + 1e-4)
    # the choices seen carry the probability of the proposals that got as far (none is left unscored)
    total = sum(math.exp(G._log_pairs(clean, a, b, list(pairs))) for a, b, pairs in seen)
    assert total == pytest.approx(sum(seen.values()) / n, abs=0.01)


def test_group_moves_keep_the_exact_odds_of_one_cover_and_two():
    """Objects a and b as one cover of two parts (A) or as two covers of their own types (B), every pose
    integrated on a grid: with the group moves (and pose moves within A and B) alone, the chain's time in A and
    in B has the exact odds."""
    hits, log_odds, counts = one_or_two_covers((0.1, 0.05), ("group_shed", "group_absorb", "shift", "pose"), seed=14)
    assert counts["group_shed"][1] > 200 and counts["group_absorb"][1] > 200
    assert_time_odds(hits, log_odds)


def test_part_choice_counts_every_part_that_gives_the_groups():
    """log(h / P_a) from the holders' prefilter equals h counted over every part of a in full (``_groups`` of
    each), for every part's groups of every type of a trained state and of the composite tables."""
    data, _, composite = _tables()
    problem_c = I.make_problem(data, M.SceneConfig())
    cases = [trained_state(10, 30), (problem_c, I.state_from_structure(problem_c, composite))]
    checked = 0
    for problem, state in cases:
        for a, ts in state.types.items():
            for k in ts.parts:
                groups = G._groups(problem, state, a, k)
                if not groups:
                    continue
                h = sum(G._groups(problem, state, a, k2) == groups for k2 in ts.parts)
                assert G._log_part_choice(problem, state, a, groups) == pytest.approx(math.log(h / len(ts.parts)))
                checked += 1
    assert checked >= 10
