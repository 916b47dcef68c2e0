"""Per-move checks of the type-level moves (inference/scene_merge.py): merge / split and the type-frame shift."""

import functools
import itertools
import math

import numpy as np
import pytest
from test_scene_helpers import assert_time_odds, empty_scene_exact, log_integrated_single_cover, trained_state

from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_merge as G
from spatialzoo.models import processes
from spatialzoo.models import scene as M


@pytest.fixture(scope="module")
def trained():
    """Six default scenes after some sweeps without the type moves: several types of several instances."""
    problem, state = trained_state(6, 12, moves=I.MOVES[:6])
    assert len(state.types) >= 3
    return problem, state


def _canonical(state):
    poses = [sorted((tuple(np.round(inst.pose, 9)), tuple(sorted(i for _, i in inst.parts)))
                    for inst in sc.instances) for sc in state.scenes]
    parts, types = {}, {}
    for s, sc in enumerate(state.scenes):
        for j, inst in enumerate(sc.instances):
            types.setdefault(inst.type, []).append((s, j))
            for k, i in inst.parts:
                parts.setdefault((inst.type, k), []).append((s, i))
    return poses, sorted(map(sorted, parts.values())), sorted(map(sorted, types.values()))


def test_merge_and_split_are_each_others_exact_reverse(trained):
    """The reverse move, given the forward move's frame and implied choices, restores the state exactly and
    scores the same two proposal densities; every proposed state's incremental joint is the reference joint."""
    problem, state = trained
    rng = np.random.default_rng(1)
    kinds = set()
    for step in range(24):
        choice = G._choose(rng, state)
        if G._type_of(state, choice.i) != G._type_of(state, choice.j):
            fwd = G.merge(rng, problem, state, choice)
            back = G.split(None, problem, fwd.state, choice, groups=fwd.reverse, g=fwd.g)
            kinds.add("merge")
        else:
            fwd = G.split(rng, problem, state, choice)
            back = G.merge(None, problem, fwd.state, choice, matching=fwd.reverse, g=fwd.g)
            kinds.add("split")
        # the closed-form log joint is the built state's (from a state of finite joint, as a chain's are)
        assert fwd.proposed.log_joint == pytest.approx(fwd.state.log_joint, abs=1e-8)
        if np.isfinite(fwd.state.log_joint):
            assert back.proposed.log_joint == pytest.approx(state.log_joint, abs=1e-8)
        assert _canonical(back.state) == _canonical(state)
        assert back.state.log_joint == pytest.approx(state.log_joint, abs=1e-8)
        assert back.log_fwd == pytest.approx(fwd.log_rev, abs=1e-9)
        assert back.log_rev == pytest.approx(fwd.log_fwd, abs=1e-9)
        if step % 4 == 0 and np.isfinite(fwd.state.log_joint):
            ref = M.log_joint(I.structure_of(fwd.state), problem.data, problem.config)
            assert fwd.state.log_joint == pytest.approx(ref, abs=1e-7)
    assert kinds == {"merge", "split"}


def test_allocation_and_matching_are_distributions(trained):
    """Summed over every outcome, the sequential allocation q_a and the part matching q_m have mass one."""
    problem, state = trained
    rng = np.random.default_rng(2)
    big = max(state.types, key=lambda t: state.types[t].n_instances)
    refs = G._refs(state, {big})
    i, j, others = refs[0], refs[1], refs[2:7]
    objects = functools.partial(G._objects, problem, state)
    parts = state.types[big].parts
    total = sum(math.exp(G._allocation(problem, objects, parts, i, j, others, target=dict(zip(others, groups)))[1])
                for groups in itertools.product((0, 1), repeat=len(others)))
    assert len(others) >= 3 and total == pytest.approx(1.0, abs=1e-9)
    ta, tb = sorted(state.types, key=lambda t: -len(state.types[t].parts))[:2]
    a_parts, b_parts = sorted(state.types[ta].parts), sorted(state.types[tb].parts)
    args = (problem, state.types[ta].parts, state.types[tb].parts, G._part_first_object(state, tb))
    total = 0.0
    for assign in itertools.product([None] + a_parts, repeat=len(b_parts)):
        used = [a for a in assign if a is not None]
        if len(used) == len(set(used)):
            total += math.exp(G._matching(*args, target=dict(zip(b_parts, assign)))[1])
    assert len(b_parts) >= 2 and total == pytest.approx(1.0, abs=1e-9)
    matching, log_q = G._matching(*args, rng=rng)
    assert G._matching(*args, target=matching)[1] == pytest.approx(log_q, abs=1e-12)


@pytest.mark.parametrize("n_pairs", [0, 1, 3])
def test_frame_densities_integrate_to_one(n_pairs):
    """q_g of the merge and q_s of the split are densities in (phi, t): Monte Carlo integrals over a box that
    holds their mass are one."""
    rng = np.random.default_rng(3)
    fit = G._FrameFit(0.4 if n_pairs >= 2 else None, 30.0, np.array([0.05, -0.02]), np.array([0.1, 0.03]), 0.04)
    n, sd = 20000, 2 * fit.sd  # importance sampling: phi uniform, t from a Gaussian twice as wide
    phi = rng.uniform(-math.pi, math.pi, n)
    centre = fit.a - np.einsum("nij,j->ni", np.array([M.rotation(p) for p in phi]), fit.b)
    t = centre + rng.normal(0, sd, (n, 2))
    log_prop = -math.log(2 * math.pi) - 0.5 * np.sum((t - centre) ** 2, 1) / sd**2 - math.log(2 * math.pi * sd**2)
    vals = np.exp([G._frame_log_q(fit, (p, tt)) - lp for p, tt, lp in zip(phi, t, log_prop)])
    assert vals.mean() == pytest.approx(1.0, abs=4 * vals.std() / math.sqrt(n))
    assert vals.std() / math.sqrt(n) < 0.05
    draws = [G._frame_draw(rng, fit) for _ in range(2000)]
    resid = np.array([tt - (fit.a - M.rotation(p) @ fit.b) for p, tt in draws])
    assert resid.std() == pytest.approx(fit.sd, rel=0.06)


def test_type_frame_keeps_every_relative_position(trained):
    """A frame move changes poses but no object's position relative to the others of its part: the part
    scatter matrices only rotate, and the proposal is symmetric (its inverse has the same density)."""
    problem, state = trained
    rng = np.random.default_rng(4)
    t = max(state.types, key=lambda t: state.types[t].n_instances)
    proposed, log_q = G.propose_type_frame(rng, problem, state, t)
    new = proposed.state()
    assert log_q == 0.0 and proposed.log_joint == pytest.approx(new.log_joint, abs=1e-8)
    moved = [(a.pose, b.pose) for sa, sb in zip(state.scenes, new.scenes)
             for a, b in zip(sa.instances, sb.instances) if a.type == t]
    assert moved and all(not np.allclose(a, b) for a, b in moved)
    for k, q in state.types[t].parts.items():
        r = new.types[t].parts[k]
        scatter = lambda p: p.sxx - np.outer(p.sx, p.sx) / p.n
        for f in (np.trace, np.linalg.det):  # the scatter is rotated with the frame: its invariants stay
            assert f(scatter(r)) == pytest.approx(f(scatter(q)), rel=1e-9, abs=1e-15)
    g = (0.3, np.array([0.02, -0.05]))
    inverse = (-g[0], -M.rotation(-g[0]) @ g[1])
    for a, _ in moved:
        np.testing.assert_allclose(G._forward(G._forward(a, g), inverse), a, atol=1e-12)
        np.testing.assert_allclose(G._backward(G._forward(a, g), g), a, atol=1e-12)


def _check_empty_scene_law(moves, seed, accepted):
    """A table without objects: ``moves`` must give the exact joint law of the numbers of instances and of
    types (5.9, 5.12), each move in ``accepted`` being accepted more than 200 times in 8000 sweeps."""
    cfg = M.SceneConfig(alpha_c=2.0, alpha_t=1.5, alpha_p=0.5, c_p=1.0)
    data = SceneData(("a",), (Scene("empty", 1.0, 1.0, np.zeros((0, 2)), np.zeros(0, dtype=np.int64)),))
    exact = empty_scene_exact(1.0, cfg)
    problem = I.make_problem(data, cfg)
    state = I.empty_state(problem)
    rng = np.random.default_rng(seed)
    n, visits, counts = 8000, {}, {}
    for _ in range(n):
        state = I.sweep(rng, problem, state, counts, moves=moves)
        key = (len(state.scenes[0].instances), len(state.types))
        visits[key] = visits.get(key, 0) + 1
    assert all(counts[m][1] > 200 for m in accepted)
    keys = sorted(set(exact) | set(visits))
    emp = np.array([visits.get(k, 0) / n for k in keys])
    ref = np.array([exact.get(k, 0.0) for k in keys])
    assert 0.5 * np.abs(emp - ref).sum() < 0.04
    for k in sorted(exact, key=exact.get, reverse=True)[:5]:
        assert abs(visits.get(k, 0) / n - exact[k]) < 4 * math.sqrt(exact[k] * (1 - exact[k]) / n) * 2.5


def test_empty_instances_reach_the_exact_distribution_with_the_type_moves():
    """Birth / death with merge / split and frame moves (the type moves alone change the types here)."""
    _check_empty_scene_law(("birth", "death", "merge", "split", "type_frame"), 5, ("merge", "split"))


def test_type_moves_are_not_proposed_while_scenes_are_held_fixed(trained):
    problem, state = trained
    held = problem._replace(movable=(0,))
    assert G.propose_merge_split(np.random.default_rng(0), held, state) == (None, None)


def _part_problem():
    """Five instances at fixed poses; instance 0 has two objects (one per cluster), the others one each."""
    poses = [(-0.3, 0.0, 0.0), (0.0, 0.25, 0.0), (0.25, 0.2, 0.0), (0.3, -0.25, 0.0), (-0.25, -0.3, 0.0)]
    owner = [0, 0, 1, 2, 3, 4]
    u = np.array([[-0.1, 0.0], [0.1, 0.0], [-0.09, 0.02], [0.11, -0.01], [-0.12, -0.01], [0.08, 0.02]])
    xy = u + np.array([poses[o][:2] for o in owner])
    data = SceneData(("a", "b"), (Scene("s", 1.0, 1.0, xy, np.array([0, 1, 0, 1, 0, 0])),))
    cfg = M.SceneConfig(alpha_p=1.0, c_p=1.0, nw_t0=0.003, nw_kappa0=0.5, label_beta=1.0)

    def structure(blocks):
        parts = [{} for _ in poses]
        for k, block in enumerate(blocks):
            for i in block:
                parts[owner[i]][k] = i
        return [[{"pose": p, "type": 0, "parts": d} for p, d in zip(poses, parts)]]

    partitions = ([[i for i, g in enumerate(labels) if g == block] for block in range(max(labels) + 1)]
                  for labels in processes.set_partitions(6))
    valid = [b for b in partitions if all(len({owner[i] for i in x}) == len(x) for x in b)]
    return data, cfg, structure, valid


def _blocks(state):
    blocks = {}
    for inst in state.scenes[0].instances:
        for k, i in inst.parts:
            blocks.setdefault(k, set()).add(i)
    return frozenset(frozenset(b) for b in blocks.values())


def test_part_merge_and_split_are_each_others_exact_reverse():
    data, cfg, structure, valid = _part_problem()
    problem = I.make_problem(data, cfg)
    rng = np.random.default_rng(7)
    kinds = set()
    for blocks in valid[::7]:
        state = I.state_from_structure(problem, structure(blocks))
        members = G._members(problem, state, 0)
        for _ in range(3):
            a, b = (members[x] for x in rng.choice(len(members), 2, replace=False))
            order = [m for m in members if m[2] in (a[2], b[2]) and m is not a and m is not b]
            order = [order[p] for p in rng.permutation(len(order))]
            if a[2] != b[2]:
                fwd = G.part_merge(problem, state, 0, a, b, order)
                if fwd is None:
                    continue
                new = {G._key(m): m for m in G._members(problem, fwd.state, 0)}
                back = G.part_split(None, problem, fwd.state, 0, new[G._key(a)], new[G._key(b)],
                                    [new[G._key(m)] for m in order], groups=fwd.reverse)
            else:
                fwd = G.part_split(rng, problem, state, 0, a, b, order)
                new = {G._key(m): m for m in G._members(problem, fwd.state, 0)}
                back = G.part_merge(problem, fwd.state, 0, new[G._key(a)], new[G._key(b)],
                                    [new[G._key(m)] for m in order])
            kinds.add(a[2] != b[2])
            assert fwd.proposed.log_joint == pytest.approx(fwd.state.log_joint, abs=1e-9)
            assert back.proposed.log_joint == pytest.approx(state.log_joint, abs=1e-9)
            assert _blocks(back.state) == _blocks(state)
            assert back.state.log_joint == pytest.approx(state.log_joint, abs=1e-9)
            assert (back.log_fwd, back.log_rev) == pytest.approx((fwd.log_rev, fwd.log_fwd), abs=1e-12)
    assert kinds == {True, False}


def test_part_moves_reach_the_exact_distribution_of_part_partitions():
    """Part merge / split alone must visit the partitions of the six objects into parts (no two of one instance
    together) with their exact probabilities."""
    data, cfg, structure, valid = _part_problem()
    problem = I.make_problem(data, cfg)
    logp = np.array([M.log_joint(structure(b), data, cfg) for b in valid])
    exact = dict(zip([frozenset(map(frozenset, b)) for b in valid], np.exp(logp - I.logsumexp(logp))))
    state = I.state_from_structure(problem, structure([[0, 2, 4], [1, 3, 5]]))
    rng = np.random.default_rng(6)
    n, batches, counts = 40000, 20, {}
    seen = []
    for _ in range(n):
        state = I.sweep(rng, problem, state, counts, moves=("part_merge", "part_split"))
        seen.append(_blocks(state))
    assert counts["part_merge"][1] > 1000 and counts["part_split"][1] > 1000
    assert set(seen) <= set(exact)
    # batch means: the chain is autocorrelated, so each frequency's Monte Carlo error comes from the spread of
    # its frequency over 20 consecutive batches
    checks = {f"state {sorted(map(sorted, k))}": (lambda x, k=k: x == k, p) for k, p in exact.items() if p > 0.01}
    for size in range(2, 6):
        checks[f"{size} parts"] = (lambda x, size=size: len(x) == size,
                                   sum(p for k, p in exact.items() if len(k) == size))
    for name, (hit, p) in checks.items():
        freq = np.array([np.mean([hit(x) for x in b]) for b in np.array_split(np.array(seen, dtype=object), batches)])
        se = freq.std(ddof=1) / math.sqrt(batches)
        assert abs(freq.mean() - p) < 4 * se + 1e-3, f"{name}: {freq.mean():.4f} vs exact {p:.4f} (se {se:.4f})"


def test_cover_split_and_merge_reach_the_exact_distribution_of_empty_instances():
    _check_empty_scene_law(("birth", "death", "cover_split", "cover_merge"), 8, ("cover_split", "cover_merge"))


def test_cover_split_ratio_is_minus_the_merge_ratio_back(trained):
    """For every instance j: the split's returned log ratio equals minus the log ratio of the merge of its two
    new instances back into the old one, scored independently with q_b (5.17, Sec. 5.1.2.7); and the merge's
    returned ratio is the same formula for the instance it drew."""
    problem, state = trained
    rng = np.random.default_rng(9)
    for s, sc in enumerate(state.scenes):
        n_m = len(sc.instances)
        for j in range(n_m):
            new, log_q = I.propose_cover_split(rng, problem, state, s, j)
            c1, c2 = new.scenes[s].instances[j], new.scenes[s].instances[n_m]
            edit = I.Edit(problem, new)
            edit.detach(s, n_m)
            s1 = edit.finish()
            edit = I.Edit(problem, s1)
            edit.detach(s, j)
            s0 = edit.finish()
            edit = I.Edit(problem, state)
            old = edit.detach(s, j)
            assert _canonical(edit.finish()) == _canonical(s0)
            back = (I.birth_log_q(problem, s0, s, c1) + I.birth_log_q(problem, s1, s, c2)
                    - I.birth_log_q(problem, s0, s, old) + math.log(n_m + 1))
            assert log_q == pytest.approx(-back, abs=1e-9)
            merged, log_q_merge = I.propose_cover_merge(rng, problem, new, s, j)
            born = merged.scenes[s].instances[j]
            assert len(merged.scenes[s].instances) == n_m
            assert log_q_merge == pytest.approx(back + I.birth_log_q(problem, s0, s, old)
                                                - I.birth_log_q(problem, s0, s, born), abs=1e-9)


def test_detach_and_attach_are_each_others_exact_reverse(trained):
    """Detaching a part into a type of single-object covers and attaching that type back restore the state,
    with opposite log proposal ratios (inference/scene_singletons.py)."""
    from spatialzoo.inference import scene_singletons as S

    problem, state = trained
    rng = np.random.default_rng(10)
    done = 0
    for t in sorted(state.types):
        for k in sorted(state.types[t].parts):
            out = S.detach(rng, problem, state, t, k)
            if out is None:
                continue
            new, log_q = out
            singles = new.next_type - 1
            assert S._is_singleton(new.types[singles]) and new.types[singles].n_instances == state.types[t].parts[k].n
            back, log_q_back = S.attach(problem, new, singles, t)
            assert _canonical(back) == _canonical(state)
            assert back.log_joint == pytest.approx(state.log_joint, abs=1e-8)
            assert log_q_back == pytest.approx(-log_q, abs=1e-9)
            ref = M.log_joint(I.structure_of(new), problem.data, problem.config)
            assert new.log_joint == pytest.approx(ref, abs=1e-7) or not np.isfinite(new.log_joint)
            done += 1
    assert done >= 3


def test_offset_density_is_the_sampled_gaussian():
    """The offsets' joint density (a common offset plus a spread) integrates to one and matches draws."""
    from spatialzoo.inference import scene_singletons as S

    rng = np.random.default_rng(11)
    for m in (1, 3):
        sd = math.sqrt(S.OFFSET_SD**2 + S.SPREAD_SD**2)
        n = 20000
        draws = rng.normal(0, 2 * sd, (n, m, 2))  # importance sampling from a wider independent Gaussian
        log_prop = np.sum(-0.5 * (draws / (2 * sd)) ** 2 - math.log(math.sqrt(2 * math.pi) * 2 * sd), axis=(1, 2))
        if m == 3:  # the wider proposal misses the correlated mass: use the exact draws' mean log density instead
            exact = [S._log_q_offsets(rng.normal(0, S.OFFSET_SD, 2) + rng.normal(0, S.SPREAD_SD, (m, 2)))
                     for _ in range(4000)]
            cov = S.SPREAD_SD**2 * np.eye(m) + S.OFFSET_SD**2 * np.ones((m, m))
            entropy = 2 * 0.5 * (m * math.log(2 * math.pi * math.e) + np.linalg.slogdet(cov)[1])
            assert np.mean(exact) == pytest.approx(-entropy, abs=4 * np.std(exact) / math.sqrt(4000))
        else:
            vals = np.exp([S._log_q_offsets(d) - lp for d, lp in zip(draws, log_prop)])
            assert vals.mean() == pytest.approx(1.0, abs=4 * vals.std() / math.sqrt(n))


def test_detach_attach_keep_the_exact_odds_of_the_two_explanations():
    """One cover holding a and b (A), or a alone with b as a single-object cover of its own type (B, that
    cover's pose integrated on a grid): with detach / attach alone, the chain's time in A and in B must have the
    exact odds, whatever else it visits (the stationary law restricted to two sets keeps their ratio)."""
    cfg = M.SceneConfig(nw_t0=0.004, nw_kappa0=0.5, alpha_p=1.0, c_p=1.0, label_beta=0.5)
    data = SceneData(("a", "b"), (Scene("s", 0.6, 0.5, np.array([[0.0, 0.0], [0.07, 0.02]]), np.array([0, 1])),))
    problem = I.make_problem(data, cfg)
    pose0 = (0.02, 0.0, 0.0)
    state_a = I.state_from_structure(problem, [[{"pose": pose0, "type": 0, "parts": {0: 0, 1: 1}}]])
    ref_pose = (0.1, 0.05, 0.3)
    state_b = I.state_from_structure(problem, [[{"pose": pose0, "type": 0, "parts": {0: 0}},
                                                 {"pose": ref_pose, "type": 1, "parts": {0: 1}}]])
    log_odds = state_a.log_joint - log_integrated_single_cover(problem, state_b, 1, ref_pose)
    rng = np.random.default_rng(12)
    state, hits, counts = state_a, [], {}
    for _ in range(30000):
        state = I.sweep(rng, problem, state, counts, moves=("detach", "attach"))
        insts = state.scenes[0].instances
        objs = sorted(tuple(sorted(i for _, i in inst.parts)) for inst in insts)
        hits.append(1 if objs == [(0, 1)] else (2 if objs == [(0,), (1,)] and len(state.types) == 2 else 0))
    assert counts["detach"][1] > 200 and counts["attach"][1] > 200
    assert_time_odds(hits, log_odds)


def _spread(problem, state) -> float:
    """Sum over the covers of their object's squared distance (cover frame) from the covers' mean."""
    u = np.array([M.to_cover_frame(problem.data.scenes[s].xy[inst.parts[0][1]], inst.pose)
                  for s, sc in enumerate(state.scenes) for inst in sc.instances])
    return float(np.sum((u - u.mean(axis=0)) ** 2))


def test_scale_move_keeps_the_predictive_law_of_a_single_object_types_spread():
    """Three single-object covers of one type on a large table, the structure fixed: their objects' relative
    positions u follow the part's normal-Wishart predictive (5.15), so the spread of the u's about their mean has
    the law of three draws from the prior's part. Chains started from exact draws of that law (poses from drawn
    u's and uniform angles) and moved by the scale move and shifts alone stay exact at every sweep: the mean over
    independent chains of their time averages of log spread and of (spread < the exact median) must match the
    exact values (4 standard errors of the chain means)."""
    from scipy import stats

    cfg = M.SceneConfig()
    xy = np.array([[0.0, 0.0], [0.3, 0.1], [-0.2, 0.25]])
    data = SceneData(("a",), (Scene("s", 3.0, 3.0, xy, np.array([0, 0, 0])),))
    problem = I.make_problem(data, cfg)
    rng = np.random.default_rng(16)
    iw = stats.invwishart(df=cfg.nw_nu0, scale=cfg.nw_t0 * np.eye(2))

    def exact_u(n):
        covs = iw.rvs(n, random_state=rng).reshape(n, 2, 2)
        mu = np.einsum("nij,nj->ni", np.linalg.cholesky(covs / cfg.nw_kappa0), rng.normal(size=(n, 2)))
        return mu[:, None] + np.einsum("nij,nkj->nki", np.linalg.cholesky(covs), rng.normal(size=(n, 3, 2)))

    exact = [float(np.sum((u - u.mean(axis=0)) ** 2)) for u in exact_u(200000)]
    median, want = float(np.median(exact)), (float(np.mean(np.log(exact))), 0.5)
    counts, means = {}, []
    for u in exact_u(40):
        thetas = rng.uniform(-math.pi, math.pi, 3)
        poses = [tuple(x - M.rotation(th) @ v) + (th,) for x, v, th in zip(xy, u, thetas)]
        state = I.state_from_structure(problem, [[{"pose": p, "type": 0, "parts": {0: i}} for i, p in enumerate(poses)]])
        rec = []
        for _ in range(500):
            state = I.sweep(rng, problem, state, counts, moves=("single_scale", "shift"))
            rec.append(_spread(problem, state))
        rec = np.array(rec)
        means.append((np.log(rec).mean(), np.mean(rec < median)))
    means = np.array(means)
    assert counts["single_scale"][1] > 5000
    for got, w in zip(means.T, want):
        se = got.std(ddof=1) / math.sqrt(len(got))
        assert abs(got.mean() - w) < 4 * se, (got.mean(), w, se)


def test_moved_statistics_are_those_of_the_moved_points():
    """sx' = R sx + n t and sxx' = R sxx R^T + R sx t^T + t sx^T R^T + n t t^T are the statistics of the points
    R u + t, and the inverse map gives the points back."""
    rng = np.random.default_rng(5)
    u = rng.normal(0, 0.1, (7, 2))
    g = (0.7, np.array([0.03, -0.12]))
    moved = u @ M.rotation(g[0]).T + g[1]
    sx, sxx = G._moved(len(u), u.sum(0), u.T @ u, g)
    np.testing.assert_allclose(sx, moved.sum(0), atol=1e-14)
    np.testing.assert_allclose(sxx, moved.T @ moved, atol=1e-14)
    back = G._moved(len(u), sx, sxx, G._inverse(g))
    np.testing.assert_allclose(back[0], u.sum(0), atol=1e-14)
    np.testing.assert_allclose(back[1], u.T @ u, atol=1e-14)


def test_a_deferred_state_is_built_only_when_accepted_and_once(trained):
    _, state = trained
    built = []

    def build():
        built.append(1)
        return state

    rng = np.random.default_rng(6)
    assert I.accept(rng, state, (I.Deferred(-math.inf, build), 0.0)) == (state, False) and not built
    proposed = I.Deferred(state.log_joint + 50.0, build)
    assert I.accept(rng, state, (proposed, 0.0)) == (state, True) and built == [1]
    assert proposed.state() is state and built == [1]
