"""Per-move checks of the data-driven proposals (inference/scene_retype.py, inference/scene_pose.py)."""

import itertools
import math

import numpy as np
import pytest
from test_scene_helpers import assert_time_odds, log_integrated_single_cover, one_or_two_covers, trained_state

from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_pose as P
from spatialzoo.inference import scene_retype as R
from spatialzoo.models import scene as M


@pytest.fixture(scope="module")
def trained():
    return trained_state(5, 15)


def _instances(state):
    return [(s, j) for s, sc in enumerate(state.scenes) for j, inst in enumerate(sc.instances) if inst.parts]


def test_typed_proposal_scores_what_it_samples(trained):
    """log q of every draw of ``_typed`` equals its score as a target, for object sets of 1 to 4 objects."""
    problem, state = trained
    rng = np.random.default_rng(1)
    full_fit = set()
    for s, j in _instances(state):
        edit = I.Edit(problem, state)
        inst = edit.detach(s, j)
        mid = edit.finish()
        for objects in (R._objects_of(inst), R._objects_of(inst)[:1]):
            full_fit.add(len(objects) >= 2)
            for _ in range(3):
                new, log_q = R._typed(problem, mid, s, objects, rng=rng)
                assert sorted(i for _, i in new.parts) == objects and np.isfinite(log_q)
                target = (new.type, {i: k for k, i in new.parts}, new.pose)
                assert R._typed(problem, mid, s, objects, target=target)[1] == pytest.approx(log_q, abs=1e-9)
    assert full_fit == {True, False}


@pytest.mark.parametrize("n_objects", [1, 3])
def test_laplace_pose_proposal_is_a_density(n_objects):
    """The pose proposal integrates to one over (c, theta): exactly Gaussian in c given theta (one object),
    and with the wrapped angle summed (three objects); Monte Carlo by importance sampling from a wider box."""
    rng = np.random.default_rng(2)
    x = np.array([[0.1, 0.0], [0.22, 0.05], [0.12, 0.15]])[:n_objects]
    mu = np.array([[0.0, 0.0], [0.12, 0.04], [0.01, 0.15]])[:n_objects]
    prec = np.array([np.eye(2) / 0.02**2] * n_objects)
    lap = P.Laplace(x, mu, prec, 0.3)
    assert lap.full == (n_objects == 3)
    n = 20000
    sd_box = 4 * np.sqrt(np.diag(lap.cov))
    centre = lap.mean
    z = centre + rng.uniform(-1, 1, (n, len(centre))) * sd_box
    vals = np.exp([lap.log_q((p[0], p[1], p[2] if lap.full else 0.3)) for p in z]) * np.prod(2 * sd_box)
    se = vals.std() / math.sqrt(n)
    assert se < 0.03 and vals.mean() == pytest.approx(1.0, abs=4 * se + 0.01)
    draws = np.array([lap.draw(rng, 0.3) for _ in range(3000)])
    assert np.abs(draws[:, :2].mean(0) - centre[:2]).max() < 4 * math.sqrt(lap.cov[0, 0] / 3000) + 1e-4


def test_shed_and_absorb_ratios_are_each_others_negatives(trained):
    """Every accepted-or-not shed proposal: the absorb that undoes it, scored independently, has minus its log
    proposal ratio; and every absorb proposal likewise against the shed that undoes it."""
    problem, state = trained
    rng = np.random.default_rng(3)
    checked = {"shed": 0, "absorb": 0}
    for _ in range(60):
        s = int(rng.integers(len(state.scenes)))
        out = R.propose_shed(rng, problem, state, s)
        if out is None:
            continue
        new, log_q = out
        n_m = len(state.scenes[s].instances)
        born = new.scenes[s].instances[-1]
        j = next(p for p, (a, b) in enumerate(zip(state.scenes[s].instances, new.scenes[s].instances)) if a != b)
        old = state.scenes[s].instances[j]
        edit = I.Edit(problem, new)
        edit.detach(s, n_m)
        s0 = edit.finish()
        objects = R._objects_of(born)
        _, log_absorb = R.absorb_objects(problem, s0, s, j, objects,
                                     target={i: (k if k in s0.types[old.type].parts else I.NEW)
                                             for k, i in old.parts if i in objects})
        log_typed = R._typed(problem, s0, s, objects, target=R._target(s0, born))[1]
        reverse = R._shed_log_choice(problem, s, old, objects) + log_typed - log_absorb + math.log(n_m + 1)
        assert log_q == pytest.approx(-reverse, abs=1e-9)
        checked["shed"] += 1
        # the absorb from the shed state back to a state like the old one scores the same pieces
        for _ in range(5):
            out = R.propose_absorb(rng, problem, new, s)
            if out is not None:
                joined_state, log_q2 = out
                jj = next(p for p, (a, b) in enumerate(zip(new.scenes[s].instances, joined_state.scenes[s].instances))
                          if a != b)
                joined = joined_state.scenes[s].instances[jj]
                last = new.scenes[s].instances[-1]
                edit = I.Edit(problem, new)
                edit.detach(s, n_m)
                t0 = edit.finish()
                ts = t0.types[joined.type]
                lo = R._objects_of(last)
                absorb = R.absorb_objects(problem, t0, s, jj, lo,
                                   target={i: (k if k in ts.parts else I.NEW) for k, i in joined.parts if i in lo})[1]
                typed = R._typed(problem, t0, s, lo, target=R._target(t0, last))[1]
                expect = R._shed_log_choice(problem, s, joined, lo) + typed - absorb + math.log(n_m + 1)
                assert log_q2 == pytest.approx(expect, abs=1e-9)
                checked["absorb"] += 1
    assert checked["shed"] >= 5 and checked["absorb"] >= 3


def _divide_log_ratio(problem, s, s0, s1, united, first, second, n_divided):
    """log r of the divide of ``united`` into ``first`` and ``second`` (the new last instance), its pieces scored
    independently as targets: s0 the state without any of them, s1 = s0 with ``first``, ``n_divided`` the
    scene's instances after the divide (the joint's new states themselves cancel against ``log_joint``)."""
    q_united = R._typed(problem, s0, s, R._objects_of(united), target=R._target(s0, united))[1]
    q1 = R._typed(problem, s0, s, R._objects_of(first), target=R._target(s0, first))[1]
    q2 = R._typed(problem, s1, s, R._objects_of(second), target=R._target(s1, second))[1]
    return q_united - R._shed_log_choice(problem, s, united, R._objects_of(second)) - q1 - q2 - math.log(n_divided)


def test_divide_and_unite_ratios_are_each_others_negatives(trained):
    """Every divide proposal: the unite that undoes it (its pieces scored independently, as targets) has minus
    its log proposal ratio; and every unite proposal likewise against the divide that undoes it."""
    problem, state = trained
    rng = np.random.default_rng(4)
    checked = {"divide": 0, "unite": 0}
    for _ in range(80):
        s = int(rng.integers(len(state.scenes)))
        insts = state.scenes[s].instances
        out = R.propose_divide(rng, problem, state, s)
        if out is not None:
            new, log_q = out
            j = next(p for p, (a, b) in enumerate(zip(insts, new.scenes[s].instances)) if a != b)
            old, first, second = insts[j], new.scenes[s].instances[j], new.scenes[s].instances[-1]
            s1 = I.detached(problem, new, s, len(insts))[1]
            s0 = I.detached(problem, s1, s, j)[1]
            assert sorted(R._objects_of(first) + R._objects_of(second)) == R._objects_of(old)
            assert log_q == pytest.approx(_divide_log_ratio(problem, s, s0, s1, old, first, second, len(insts) + 1),
                                          abs=1e-9)
            checked["divide"] += 1
        out = R.propose_unite(rng, problem, state, s)
        if out is not None:
            new, log_q = out
            j = next(p for p, (a, b) in enumerate(zip(insts, new.scenes[s].instances)) if a != b)
            s0 = I.detached(problem, new, s, j)[1]
            s1 = I.attached(problem, s0, s, insts[j], j)
            assert len(new.scenes[s].instances) == len(insts) - 1
            assert log_q == pytest.approx(-_divide_log_ratio(problem, s, s0, s1, new.scenes[s].instances[j], insts[j],
                                                             insts[-1], len(insts)), abs=1e-9)
            checked["unite"] += 1
    assert checked["divide"] >= 5 and checked["unite"] >= 5


def _retype_problem():
    """Scene 0 (held fixed): two instances of type 0 (labels a, b side by side) and two of type 1 (b above a).
    Scene 1: one instance owning two objects a and b, whose type, parts and pose the re-typing resamples."""
    from spatialzoo.data.scene import Scene

    rel = {0: {0: ((-0.05, 0.0), 0), 1: ((0.05, 0.0), 1)}, 1: {0: ((0.0, 0.06), 1), 1: ((0.0, -0.06), 0)}}
    centres = [((-0.2, 0.12), 0), ((0.2, 0.12), 0), ((-0.2, -0.12), 1), ((0.2, -0.12), 1)]
    xy, labels, structure = [], [], [[], []]
    for (cx, cy), t in centres:
        parts = {}
        for k, ((ux, uy), lab) in rel[t].items():
            parts[k] = len(xy)
            xy.append((cx + ux + 0.004 * len(xy), cy + uy - 0.003 * len(xy)))
            labels.append(lab)
        structure[0].append({"pose": (cx, cy, 0.0), "type": t, "parts": parts})
    s0 = Scene("fixed", 0.7, 0.5, np.array(xy), np.array(labels))
    s1 = Scene("free", 0.6, 0.5, np.array([[0.02, 0.03], [0.1, 0.05]]), np.array([0, 1]))
    structure[1].append({"pose": (0.06, 0.04, 0.1), "type": 0, "parts": {0: 0, 1: 1}})
    cfg = M.SceneConfig(nw_t0=0.004, nw_kappa0=0.5, alpha_p=1.0, c_p=1.0, label_beta=0.5)
    return SceneData(("a", "b"), (s0, s1)), structure, cfg


def _retype_exact(problem, structure):
    """Exact posterior of (type, part of object 0, part of object 1) of scene 1's instance, its pose integrated
    on a grid: log p at a reference pose plus the change of the two objects' predictives (5.15, 5.16)."""
    scene = problem.data.scenes[1]
    gx, gy, gt = np.meshgrid(np.linspace(-0.3, 0.3, 61), np.linspace(-0.25, 0.25, 51),
                             np.linspace(-math.pi, math.pi, 72, endpoint=False), indexing="ij")
    grid = np.stack([gx.ravel(), gy.ravel(), gt.ravel()], 1)
    base = I.state_from_structure(problem, [structure[0], []])
    options = {0: [0, 1, "new"], 1: [0, 1, "new"], "new": ["new"]}
    out = {}
    for t, parts in options.items():
        for k0 in parts:
            for k1 in parts:
                if k0 == k1 != "new":
                    continue
                assoc = {}
                for obj, k in ((0, k0), (1, k1)):
                    assoc[k if k != "new" else f"new{obj}"] = obj
                ref_pose = (0.06, 0.04, 0.1)
                inst = {"pose": ref_pose, "type": t if t != "new" else "fresh", "parts": assoc}
                ref = I.state_from_structure(problem, [structure[0], [inst]]).log_joint
                delta = np.zeros(len(grid))
                for obj, k in ((0, k0), (1, k1)):
                    def pred(poses, obj=obj, k=k, t=t):
                        c, sn = np.cos(poses[:, 2]), np.sin(poses[:, 2])
                        d = scene.xy[obj] - poses[:, :2]
                        u = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], 1)
                        if k == "new":
                            return I.log_pred_new(problem, u)
                        ids, n, sx, sxx, counts = I.type_arrays(problem, base.types[t])
                        lp = I.log_pred(problem, u, np.full(len(u), scene.labels[obj]), n, sx, sxx, counts)
                        return lp[:, ids.index(k)]
                    delta += pred(grid) - pred(np.array([ref_pose]))[0]
                out[(t, k0, k1)] = ref + I.logsumexp(delta)
    logp = np.array(list(out.values()))
    return dict(zip(out, np.exp(logp - I.logsumexp(logp))))


def test_retype_alone_reaches_the_exact_posterior_of_type_and_parts():
    """The re-typing move alone (types and parts of scene 0 held fixed) must visit every (type, parts) of the
    instance with its exact posterior probability, the pose integrated out."""
    data, structure, cfg = _retype_problem()
    problem = I.make_problem(data, cfg, movable=(1,))
    exact = _retype_exact(problem, structure)
    state = I.state_from_structure(problem, structure)
    rng = np.random.default_rng(4)
    n, batches, counts, seen = 20000, 20, {}, []
    for _ in range(n):
        state = I.sweep(rng, problem, state, counts, moves=("retype",))
        inst = state.scenes[1].instances[0]
        t = inst.type if inst.type in (0, 1) else "new"
        k = {i: (kk if t != "new" and state.types[inst.type].parts[kk].n > 1 else "new") for kk, i in inst.parts}
        seen.append((t, k.get(0), k.get(1)))
    assert counts["retype"][1] > 1000
    assert set(seen) <= set(exact)
    for key, p in exact.items():
        if p < 0.01:
            continue
        hits = np.array([x == key for x in seen], dtype=float)
        freq = np.array([b.mean() for b in np.array_split(hits, batches)])
        se = freq.std(ddof=1) / math.sqrt(batches)
        assert abs(freq.mean() - p) < 4 * se + 2e-3, f"{key}: {freq.mean():.4f} vs exact {p:.4f} (se {se:.4f})"


def test_single_birth_and_death_ratios_are_each_others_negatives(trained):
    """A single-object birth and the death that removes its cover again, scored independently, have opposite log
    proposal ratios; the death restores the state."""
    problem, trained_state = trained
    rng = np.random.default_rng(5)
    done, most_singles = 0, 0
    for s, start in itertools.product(range(len(trained_state.scenes)), (trained_state, I.empty_state(problem))):
        state = start
        for _ in range(4):  # each birth from the state of the last one: several single-object covers
            out = R.propose_single_birth(rng, problem, state, s)
            if out is None:
                continue
            new, log_q = out
            born = next(j for j, inst in enumerate(new.scenes[s].instances)
                        if j >= len(state.scenes[s].instances) or inst != state.scenes[s].instances[j])
            back, death = R.propose_single_death(rng, problem, new, s, j=born)
            assert back.scenes[s].noise == state.scenes[s].noise and back.log_joint == pytest.approx(state.log_joint)
            assert log_q == pytest.approx(-death, abs=1e-9)
            ref = M.log_joint(I.structure_of(new), problem.data, problem.config)
            assert new.log_joint == pytest.approx(ref, abs=1e-7) or not np.isfinite(new.log_joint)
            done, most_singles = done + 1, max(most_singles, len(R._singles(new, s)))
            state = new
    assert done >= 5 and most_singles >= 3


def test_single_birth_death_keep_the_exact_odds_of_noise_and_a_cover_of_its_own():
    """Object b as noise (A) or as the only object of a cover of a second type (B, that cover's pose integrated
    on a grid), beside a fixed cover of a: with single births and deaths alone the chain's time in A and in B
    has the exact odds, whatever else it visits."""
    cfg = M.SceneConfig(nw_t0=0.004, nw_kappa0=0.5, alpha_p=1.0, c_p=1.0, label_beta=0.5)
    data = SceneData(("a", "b"), (Scene("s", 0.6, 0.5, np.array([[0.0, 0.0], [0.15, 0.1]]), np.array([0, 1])),))
    problem = I.make_problem(data, cfg)
    pose0 = (0.02, 0.0, 0.0)
    state_a = I.state_from_structure(problem, [[{"pose": pose0, "type": 0, "parts": {0: 0}}]])
    ref_pose = (0.1, 0.05, 0.3)
    state_b = I.state_from_structure(problem, [[{"pose": pose0, "type": 0, "parts": {0: 0}},
                                                 {"pose": ref_pose, "type": 1, "parts": {0: 1}}]])
    log_odds = state_a.log_joint - log_integrated_single_cover(problem, state_b, 1, ref_pose)
    rng = np.random.default_rng(13)
    state, hits, counts = state_a, [], {}
    for _ in range(20000):
        state = I.sweep(rng, problem, state, counts, moves=("single_birth", "single_death"))
        insts = state.scenes[0].instances
        objs = sorted(tuple(sorted(i for _, i in inst.parts)) for inst in insts)
        two_types = len({inst.type for inst in insts}) == 2
        hits.append(1 if objs == [(0,)] else (2 if objs == [(0,), (1,)] and two_types else 0))
    assert counts["single_birth"][1] > 200 and counts["single_death"][1] > 200
    assert_time_odds(hits, log_odds)


def test_divide_and_unite_keep_the_exact_odds_of_one_cover_and_two():
    """Objects a and b (30 cm apart) as one cover of two parts (A) or as two covers of their own types (B), every pose
    integrated on a grid: with divide / unite (and pose moves within A and B) alone, the chain's time in A and
    in B has the exact odds (other states, e.g. two covers of one type, count for neither)."""
    hits, log_odds, counts = one_or_two_covers((0.3, 0.05), ("divide", "unite", "shift", "pose"), seed=15)
    assert counts["divide"][1] > 200 and counts["unite"][1] > 200
    assert_time_odds(hits, log_odds)
