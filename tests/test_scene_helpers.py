"""Small hand-made scene problems shared by the scene sampler tests."""

import itertools
import math

import numpy as np

from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.models import scene as M


def association_problem():
    """Scene 0 (held fixed): two instances of type 0 with parts 0 (label a) and 1 (label b). Scene 1: one
    instance of type 0 at a fixed pose and three objects whose associations are enumerated."""
    s0 = Scene("train", 1.0, 1.0, np.array([[-0.25, 0.0], [-0.15, 0.0], [0.25, 0.0], [0.36, 0.01]]),
               np.array([0, 1, 0, 1]))
    s1 = Scene("test", 1.0, 1.0, np.array([[0.02, 0.0], [0.1, 0.03], [0.04, 0.1]]), np.array([0, 1, 0]))
    data = SceneData(("a", "b"), (s0, s1))
    structure = [[{"pose": (-0.25, 0.0, 0.0), "type": 0, "parts": {0: 0, 1: 1}},
                  {"pose": (0.25, 0.0, 0.0), "type": 0, "parts": {0: 2, 1: 3}}],
                 [{"pose": (0.0, 0.0, 0.0), "type": 0, "parts": {}}]]
    cfg = M.SceneConfig(alpha_eps=3.0, alpha_p=1.0, c_p=1.0, nw_t0=0.004, nw_kappa0=0.5)
    return data, structure, cfg


def enumerate_associations(data, structure, cfg):
    """Every association of scene 1's three objects to {noise, part 0, part 1, a new part} with the exact
    posterior probability from the reference joint; keys are tuples of roles per object."""
    keys, logp = [], []
    for roles in itertools.product(("noise", 0, 1, "new"), repeat=3):
        if roles.count(0) > 1 or roles.count(1) > 1:
            continue
        parts = {}
        for i, r in enumerate(roles):
            if r != "noise":
                parts[r if r != "new" else f"new{i}"] = i
        st = [structure[0], [{**structure[1][0], "parts": parts}]]
        keys.append(roles)
        logp.append(M.log_joint(st, data, cfg))
    logp = np.array(logp)
    p = np.exp(logp - logp.max())
    return dict(zip(keys, p / p.sum()))


def roles_of(state, s=1, j=0):
    inst = state.scenes[s].instances[j]
    ts = state.types[inst.type]
    roles = ["noise"] * 3
    for k, i in inst.parts:
        roles[i] = "new" if ts.parts[k].n == 1 else k
    return tuple(roles)


def empty_scene_exact(area, cfg, n_max=9):
    """Exact p(n_m, n_types) for a scene without objects: Pois(n | alpha_c A) x sum over set partitions of
    CRP(partition) x prod_types exp(-alpha_p sum_i c / (i - 1 + c)), normalised (the IBP's no-part chance)."""
    from spatialzoo.models import processes

    def partitions(items):
        if not items:
            yield []
            return
        first, rest = items[0], items[1:]
        for part in partitions(rest):
            for b in range(len(part)):
                yield part[:b] + [[first] + part[b]] + part[b + 1:]
            yield [[first]] + part

    table = {}
    lam = cfg.alpha_c * area
    for n in range(n_max + 1):
        logpois = n * math.log(lam) - lam - math.lgamma(n + 1)
        for part in partitions(list(range(n))):
            assignment = np.zeros(n, dtype=int)
            for b, block in enumerate(part):
                assignment[block] = b
            lp = logpois + (processes.crp_log_prob(assignment, cfg.alpha_t) if n else 0.0)
            for block in part:
                i = np.arange(len(block))
                lp -= cfg.alpha_p * np.sum(cfg.c_p / (i + cfg.c_p))
            key = (n, len(part))
            table[key] = table.get(key, 0.0) + math.exp(lp)
    z = sum(table.values())
    return {k: v / z for k, v in table.items()}


def trained_state(n_scenes: int, sweeps: int, moves=None):
    """(problem, state) of the first ``n_scenes`` default scenes after ``sweeps`` sweeps from all-noise (seed 0)."""
    from spatialzoo.data import scene as sd
    from spatialzoo.inference import scene as I

    full = sd.load(None)
    problem = I.make_problem(SceneData(full.labels, full.scenes[:n_scenes]), M.SceneConfig())
    rng = np.random.default_rng(0)
    state = I.empty_state(problem)
    for _ in range(sweeps):
        state = I.sweep(rng, problem, state, moves=I.MOVES if moves is None else moves)
    return problem, state


def log_integrated_single_cover(problem, state, obj: int, ref_pose) -> float:
    """log of ``state``'s joint with the pose of its cover holding only object ``obj`` of scene 0 (a new part
    of its own type, at ``ref_pose`` in ``state``) integrated over the table on a grid."""
    return state.log_joint + log_pose_integral(problem, [obj], ref_pose)


def log_pose_integral(problem, objects, ref_pose) -> float:
    """log of the integral over the pose of a cover of scene 0 holding ``objects``, each the only member of a
    part of the cover's type (its own type), of the joint's ratio to the joint at ``ref_pose``; on a grid."""
    from spatialzoo.inference import scene as I

    scene = problem.data.scenes[0]
    w, d = scene.width, scene.depth
    gx, gy, gt = np.meshgrid(np.linspace(-w / 2, w / 2, 121), np.linspace(-d / 2, d / 2, 101),
                             np.linspace(-math.pi, math.pi, 36, endpoint=False), indexing="ij")
    poses = np.stack([gx.ravel(), gy.ravel(), gt.ravel()], 1)

    def log_pred(p):
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        out = 0.0
        for obj in objects:
            off = scene.xy[obj] - p[:, :2]
            out = out + I.log_pred_new(problem, np.stack([c * off[:, 0] + s * off[:, 1],
                                                           -s * off[:, 0] + c * off[:, 1]], 1))
        return out

    delta = log_pred(poses) - log_pred(np.array([ref_pose]))[0]
    cell = (w / 120) * (d / 100) * (2 * math.pi / 36)
    return I.logsumexp(delta) + math.log(cell)


def one_or_two_covers(b_xy, moves, seed: int, sweeps: int = 20000):
    """Object a at the origin and b at ``b_xy`` on a 0.6 x 0.5 table, as one cover of two parts (A) or as two
    covers of their own types (B), every pose integrated on a grid; a chain of ``moves`` from A. Returns the
    chain's hits (1 in A, 2 in B, 0 elsewhere, e.g. two covers of one type), the exact log odds of A against B
    (for ``assert_time_odds``) and the moves' [proposed, accepted] counts."""
    from spatialzoo.inference import scene as I

    cfg = M.SceneConfig(nw_t0=0.004, nw_kappa0=0.5, alpha_p=1.0, c_p=1.0, label_beta=0.5)
    data = SceneData(("a", "b"), (Scene("s", 0.6, 0.5, np.array([[0.0, 0.0], b_xy]), np.array([0, 1])),))
    problem = I.make_problem(data, cfg)
    pose_a, pose_b = (b_xy[0] / 2, 0.02, 0.3), ((0.01, 0.0, 0.2), (b_xy[0], 0.04, -0.5))
    state_a = I.state_from_structure(problem, [[{"pose": pose_a, "type": 0, "parts": {0: 0, 1: 1}}]])
    state_b = I.state_from_structure(problem, [[{"pose": pose_b[0], "type": 0, "parts": {0: 0}},
                                                 {"pose": pose_b[1], "type": 1, "parts": {0: 1}}]])
    log_a = state_a.log_joint + log_pose_integral(problem, [0, 1], pose_a)
    log_b = state_b.log_joint + log_pose_integral(problem, [0], pose_b[0]) + log_pose_integral(problem, [1], pose_b[1])
    rng = np.random.default_rng(seed)
    state, hits, counts = state_a, [], {}
    for _ in range(sweeps):
        state = I.sweep(rng, problem, state, counts, moves=moves)
        insts = state.scenes[0].instances
        sizes = sorted(len(inst.parts) for inst in insts)
        hits.append(1 if sizes == [2] else (2 if sizes == [1, 1] and len({i.type for i in insts}) == 2 else 0))
    return hits, log_a - log_b, counts


def assert_time_odds(hits, log_odds: float, blocks: int = 20):
    """The chain's time in set A (hits == 1) against set B (hits == 2) has the exact odds exp(log_odds), judged
    over ``blocks`` batches (4 standard errors plus 0.01)."""
    hits = np.asarray(hits)
    in_a = np.array([np.mean(b == 1) for b in np.array_split(hits, blocks)])
    in_b = np.array([np.mean(b == 2) for b in np.array_split(hits, blocks)])
    p_a = 1 / (1 + math.exp(-log_odds))
    frac = in_a / (in_a + in_b)
    se = frac.std(ddof=1) / math.sqrt(blocks)
    assert abs(frac.mean() - p_a) < 4 * se + 0.01, f"P(A | A or B) {frac.mean():.3f} vs exact {p_a:.3f} (se {se:.3f})"
