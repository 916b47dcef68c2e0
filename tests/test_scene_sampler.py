"""Per-move checks of the exact scene sampler: bookkeeping, exact enumeration, birth density, the birth / death
ratios, shift invariance."""

import itertools
import math

import numpy as np
import pytest
from scipy import stats
from test_scene_helpers import association_problem, empty_scene_exact, enumerate_associations, roles_of

from spatialzoo.data import scene as sd
from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M


@pytest.fixture(scope="module")
def trained():
    """A few default scenes after some sweeps: several types with several parts (matching mode available)."""
    full = sd.load(None)
    data = SceneData(full.labels, full.scenes[:4])
    cfg = M.SceneConfig()
    problem = I.make_problem(data, cfg)
    rng = np.random.default_rng(0)
    state = I.empty_state(problem)
    counts = {}
    for _ in range(15):
        state = I.sweep(rng, problem, state, counts)
    return problem, state, counts


def _freed(problem, state):
    """The state with each scene's largest instance removed, so that its objects are noise again."""
    edit = I.Edit(problem, state)
    for s, sc in enumerate(state.scenes):
        if sc.instances:
            edit.detach(s, max(range(len(sc.instances)), key=lambda j: len(sc.instances[j].parts)))
    return edit.finish()


def test_incremental_joint_equals_the_reference_joint(trained):
    problem, state, _ = trained
    assert state.types, "the sweeps should have created instances"
    assert state.log_joint == pytest.approx(M.log_joint(I.structure_of(state), problem.data, problem.config),
                                            abs=1e-8)
    rebuilt = I.state_from_structure(problem, I.structure_of(state))
    assert rebuilt.log_joint == pytest.approx(state.log_joint, abs=1e-8)


def test_gibbs_association_is_always_accepted(trained):
    """The 5.20 weights are exact full conditionals, so the shared MH step must accept every proposal."""
    _, _, counts = trained
    proposed, accepted = counts["assoc_existing"]
    assert proposed > 50 and accepted == proposed


def test_association_moves_match_exact_enumeration():
    """One instance with a fixed pose and three objects: the association moves (5.20, 5.21) alone must visit
    the 44 possible associations with their exact posterior probabilities."""
    data, structure, cfg = association_problem()
    exact = enumerate_associations(data, structure, cfg)
    problem = I.make_problem(data, cfg, movable=(1,))
    state = I.state_from_structure(problem, structure)
    rng = np.random.default_rng(1)
    n = 6000
    visits = {}
    for _ in range(n):
        state = I.sweep(rng, problem, state, moves=("assoc_existing", "assoc_new"))
        key = roles_of(state)
        visits[key] = visits.get(key, 0) + 1
    assert set(visits) <= set(exact)
    emp = np.array([visits.get(k, 0) / n for k in exact])
    ref = np.array(list(exact.values()))
    assert 0.5 * np.abs(emp - ref).sum() < 0.04
    for k in sorted(exact, key=exact.get, reverse=True)[:4]:
        assert abs(visits.get(k, 0) / n - exact[k]) < 5 * math.sqrt(exact[k] * (1 - exact[k]) / n) * 2.5


def test_birth_sample_density_equals_birth_log_q(trained):
    problem, state, _ = trained
    state = _freed(problem, state)
    rng = np.random.default_rng(5)
    modes = set()
    for s in range(len(problem.data.scenes)):
        ctx = I._birth_context(problem, state, s)
        modes |= set(ctx.mode_logw)
        for _ in range(15):
            inst, log_q = I.birth_sample(rng, problem, state, s)
            assert np.isfinite(log_q)
            assert I.birth_log_q(problem, state, s, inst) == pytest.approx(log_q, abs=1e-9)
    assert modes == {"uniform", "object", "match"}


def _enumerate_targets(noise, part_ids):
    options = ["noise", I.NEW] + list(part_ids)
    for roles in itertools.product(options, repeat=len(noise)):
        used = [r for r in roles if r not in ("noise", I.NEW)]
        if len(used) == len(set(used)):
            yield {i: r for i, r in zip(noise, roles) if r != "noise"}


def test_birth_associations_sum_to_one(trained):
    """For a fixed pose and type, q_b's association sequence is a distribution over all associations."""
    problem, state, _ = trained
    state = _freed(problem, state)
    s = min(range(len(problem.data.scenes)), key=lambda s: len(state.scenes[s].noise) if
            len(state.scenes[s].noise) >= 2 else 99)
    ctx = I._birth_context(problem, state, s)
    noise = [int(i) for i in ctx.noise][:4]
    ctx = ctx._replace(noise=np.array(noise))
    for t in list(state.types)[:2] + [I.NEW]:
        ids = list(state.types[t].parts) if t in state.types else []
        pose = (0.05, -0.1, 0.7)
        total = 0.0
        for target in _enumerate_targets(noise, ids):
            _, lq = I._associations(problem, state, s, ctx, pose, t, target=target)
            total += math.exp(lq)
        assert total == pytest.approx(1.0, abs=1e-9)


def test_birth_pose_type_density_integrates_to_one(trained):
    """sum_t integral q(T, t) dT = 1 (Monte Carlo on a box holding all the mass; broad match kernels)."""
    problem, state, _ = trained
    state = _freed(problem, state)
    problem = problem._replace(config=M.SceneConfig(birth_match_sd=0.15, birth_match_kappa=1.0,
                                                    birth_object_sd=0.12))
    s = max(range(len(problem.data.scenes)), key=lambda s: len(state.scenes[s].noise))
    scene = problem.data.scenes[s]
    ctx = I._birth_context(problem, state, s)
    assert "match" in ctx.mode_logw
    centres = ctx.match[4].reshape(-1, 2)  # the matching mode's pose centres, which may lie off the table
    hx = max(scene.width / 2, np.abs(centres[:, 0]).max()) + 0.75
    hy = max(scene.depth / 2, np.abs(centres[:, 1]).max()) + 0.75
    n = 10000
    rng = np.random.default_rng(2)
    vals = []
    for px, py, pt in rng.random((n, 3)):
        pose = (-hx + 2 * hx * px, -hy + 2 * hy * py, -math.pi + 2 * math.pi * pt)
        vals.append(sum(math.exp(I._pose_type_log_q(problem, s, ctx, pose, t)) for t in ctx.crp_log))
    vals = np.array(vals) * (2 * hx) * (2 * hy) * 2 * math.pi
    integral, se = vals.mean(), vals.std() / math.sqrt(n)
    assert se < 0.05  # catches any wrong factor of the mixture (1 / n_eps, 2 pi, pair normalisation)
    assert abs(integral - 1.0) < 4 * se


def test_birth_death_reach_the_exact_distribution_of_empty_instances():
    """A table without objects: birth / death / switch alone must give the exact joint law of the number of
    instances and of types (the n_m! of 5.9, the CRP of 5.12 and the no-part probability of the IBP)."""
    cfg = M.SceneConfig(alpha_c=2.0, alpha_t=1.5, alpha_p=0.5, c_p=1.0)
    data = SceneData(("a",), (Scene("empty", 1.0, 1.0, np.zeros((0, 2)), np.zeros(0, dtype=np.int64)),))
    exact = empty_scene_exact(1.0, cfg)
    problem = I.make_problem(data, cfg)
    state = I.empty_state(problem)
    rng = np.random.default_rng(3)
    n = 8000
    visits = {}
    for _ in range(n):
        state = I.sweep(rng, problem, state, moves=("birth", "death", "switch"))
        key = (len(state.scenes[0].instances), len(state.types))
        visits[key] = visits.get(key, 0) + 1
    keys = sorted(set(exact) | set(visits))
    emp = np.array([visits.get(k, 0) / n for k in keys])
    ref = np.array([exact.get(k, 0.0) for k in keys])
    assert 0.5 * np.abs(emp - ref).sum() < 0.04
    mean_emp = sum(k[0] * v for k, v in visits.items()) / n
    mean_ref = sum(k[0] * v for k, v in exact.items())
    assert mean_emp == pytest.approx(mean_ref, abs=0.12)


def _assert_same_instances(a, b):
    assert [(i.pose, i.type, i.parts) for i in a] == [(i.pose, i.type, i.parts) for i in b]


def test_death_ratio_is_the_reverse_birth_density(trained):
    """propose_death's returned log ratio for instance j is log q_b(C_j | state without j) + log n_m (5.17): the
    reverse birth proposes C_j with density q_b and puts it back at position j with probability 1 / n_m.
    Every instance of every scene; the reverse of the returned ratio is checked by the birth test below."""
    problem, state, _ = trained
    rng = np.random.default_rng(7)
    assert max(len(sc.instances) for sc in state.scenes) >= 2, "log n_m must be nonzero somewhere"
    for s, sc in enumerate(state.scenes):
        n_m = len(sc.instances)
        assert (I.propose_death(rng, problem, state, s) is None) == (n_m == 0)
        for j in range(n_m):
            edit = I.Edit(problem, state)
            inst = edit.detach(s, j)
            after = edit.finish()
            new, log_death = I.propose_death(rng, problem, state, s, j)
            _assert_same_instances(new.scenes[s].instances, after.scenes[s].instances)
            assert new.log_joint == pytest.approx(after.log_joint, abs=1e-9)
            log_qb = I.birth_log_q(problem, after, s, inst)
            assert np.isfinite(log_qb)
            assert log_death == pytest.approx(log_qb + math.log(n_m), abs=1e-9)
            edit = I.Edit(problem, after)  # putting C_j back at j restores the state and its joint
            edit.attach(s, inst, j)
            back = edit.finish()
            _assert_same_instances(back.scenes[s].instances, sc.instances)
            assert back.log_joint == pytest.approx(state.log_joint, abs=1e-8)


def _born(before, after):
    """(position, instance) of the one instance ``after`` has in addition to ``before`` (same order otherwise)."""
    for p, inst in enumerate(after):
        if tuple(after[:p]) + tuple(after[p + 1:]) == tuple(before):
            return p, inst
    raise AssertionError("not a single insertion")


def test_birth_ratio_is_the_reverse_death(trained):
    """propose_birth's returned log ratio is -log(n_m + 1) - log q_b(C) (the reverse death picks one of n_m + 1),
    and propose_death of the born instance, from the returned state, returns exactly minus it and restores the
    state. Births from scenes with instances (so that log(n_m + 1) is nonzero), with and without free objects."""
    problem, trained_state, _ = trained
    rng = np.random.default_rng(8)
    checked = 0
    for state in (trained_state, _freed(problem, trained_state)):
        for s in range(len(problem.data.scenes)):
            n_m = len(state.scenes[s].instances)
            if n_m == 0:
                continue
            for _ in range(6):
                new, log_birth = I.propose_birth(rng, problem, state, s)
                p, born = _born(state.scenes[s].instances, new.scenes[s].instances)
                expected = -math.log(n_m + 1) - I.birth_log_q(problem, state, s, born)
                assert np.isfinite(expected)
                assert log_birth == pytest.approx(expected, abs=1e-9)
                back, log_death = I.propose_death(rng, problem, new, s, p)
                _assert_same_instances(back.scenes[s].instances, state.scenes[s].instances)
                assert back.log_joint == pytest.approx(state.log_joint, abs=1e-8)
                assert log_death == pytest.approx(-log_birth, abs=1e-9)
                checked += 1
    assert checked >= 20


def test_shift_alone_keeps_the_pose_uniform():
    """Two instances without parts on a table without objects: their poses are a posteriori independent and
    uniform on the table x [-pi, pi], so shift moves alone (a symmetric random walk, off-table proposals
    rejected, angle wrapped) must keep exact uniform draws uniform. Independent chains start from uniform
    draws; their end poses are tested against the uniform (Kolmogorov-Smirnov, each coordinate, and z-scores
    of the first two moments). A biased or asymmetric walk piles the poses on one side."""
    w, d = 0.3, 0.2
    data = SceneData(("a",), (Scene("empty", w, d, np.zeros((0, 2)), np.zeros(0, dtype=np.int64)),))
    cfg = M.SceneConfig(shift_sd_theta=0.5)  # a broader angle step: many chains cross +-pi
    problem = I.make_problem(data, cfg)
    rng = np.random.default_rng(9)
    n_chains, n_sweeps = 600, 40
    start, end, counts = [], [], {}
    for _ in range(n_chains):
        poses = [(rng.uniform(-w / 2, w / 2), rng.uniform(-d / 2, d / 2), rng.uniform(-math.pi, math.pi))
                 for _ in range(2)]
        state = I.state_from_structure(problem, [[{"pose": p, "type": 0, "parts": {}} for p in poses]])
        for _ in range(n_sweeps):
            state = I.sweep(rng, problem, state, counts, moves=("shift",))
        start.extend(poses)
        end.extend(inst.pose for inst in state.scenes[0].instances)
    start, end = np.array(start), np.array(end)
    proposed, accepted = counts["shift"]
    assert proposed == 2 * n_chains * n_sweeps
    assert 0.6 < accepted / proposed < 0.98  # the walk moves, and off-table proposals are rejected
    moved = np.abs(end[:, 0] - start[:, 0])
    assert np.median(moved) > 2 * cfg.shift_sd_xy  # far enough from the start for the test to mean something
    n = len(end)
    for col, half in ((0, w / 2), (1, d / 2), (2, math.pi)):
        x = end[:, col] / half  # uniform on [-1, 1]: mean 0, variance 1 / 3
        assert np.all(np.abs(x) <= 1)
        assert stats.kstest(x, stats.uniform(-1, 2).cdf).pvalue > 1e-4, f"coordinate {col} not uniform"
        assert abs(x.mean()) / math.sqrt(1 / 3 / n) < 4, f"coordinate {col}: mean {x.mean():.3f}"
        assert abs(np.mean(x**2) - 1 / 3) / math.sqrt(4 / 45 / n) < 4, f"coordinate {col}: E x^2 {np.mean(x**2):.3f}"


def test_chains_are_reproducible_and_resume():
    full = sd.load(None)
    data = SceneData(full.labels, full.scenes[:2])
    problem = I.make_problem(data, M.SceneConfig())
    a = I.run_chains(problem, chains=2, draws=3, warmup=1, seed=4, progress=False)
    b = I.run_chains(problem, chains=2, draws=3, warmup=1, seed=4, progress=False)
    np.testing.assert_array_equal(a.draws["log_joint"], b.draws["log_joint"])
    assert a.draws["cover_of"].shape == (2, 3, data.n_objects)
    resumed = [I.state_from_structure(problem, I.structure_of(s)) for s in a.final_states]  # as ``resume`` does
    assert [r.log_joint for r in resumed] == pytest.approx([s.log_joint for s in a.final_states], abs=1e-8)
    c = I.run_chains(problem, chains=2, draws=2, warmup=0, seed=5, progress=False, init_states=resumed)
    assert c.draws["log_joint"].shape == (2, 2)
    with pytest.raises(ValueError, match="init_states"):
        I.run_chains(problem, chains=3, draws=1, warmup=0, seed=0, progress=False, init_states=resumed)


def test_keyboard_interrupt_keeps_the_draws():
    full = sd.load(None)
    problem = I.make_problem(SceneData(full.labels, full.scenes[:1]), M.SceneConfig())
    calls = []

    def stop(chain, state):
        calls.append(chain)
        if len(calls) == 7:
            raise KeyboardInterrupt

    res = I.run_chains(problem, chains=2, draws=10, warmup=0, seed=0, progress=False, on_sweep=stop)
    assert res.interrupted and res.draws["log_joint"].shape == (2, 3)
