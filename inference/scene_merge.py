r"""Type-level moves of the exact scene sampler: merge / split of two cover types and the shift of a type's frame.

The thesis' moves (5.17-5.21) change one instance at a time, so a type that the sampler created twice cannot
become one: moving a single instance into the other copy must create that copy's missing parts and pays the
CRP / IBP terms of 5.12-5.14 at once (12-16 nats on the default tables). Thesis Sec. 6.1.3 proposes the two
global moves implemented here.

Frame transforms
----------------
A type's parts live in its cover frame, u = R(theta)^T (x - c) (5.15). A transform g = (phi, t) maps type B's
frame into type A's, u_A = R(phi) u_B + t; the object locations stay, so every instance of B gets the pose
theta' = theta - phi, c' = c - R(theta') t (``_forward``), a bijection of the poses with unit Jacobian. The
part statistics follow in closed form (sx' = R sx + n t, ...; ``_moved``), so a proposal's log joint needs only
the CRP, IBP and part marginals (``_log_joint_with``); the proposed state (``scene.Deferred``) is built, every
instance re-typed, only when the move is accepted.

Type frame (``propose_type_frame``, the first idea of Sec. 6.1.3): one type's frame moves by a Gaussian
g = (phi, t), phi ~ N(0, frame_sd_theta^2), t ~ N(0, frame_sd_xy^2 I). The inverse (-phi, -R(-phi) t) has the
same density, so the move is symmetric: log ratio 0. It moves all instances of a type together along the
direction that single shifts (5.19) cannot take, since every instance is held by the others' parts.

Merge / split (Sec. 6.1.3's second idea; sequentially allocated, Dahl 2003, Jain & Neal 2004)
------------------------------------------------------------------------------------------------------
Pick an ordered pair of distinct instances (i, j) uniformly among all instances, and a uniform order sigma of
the other instances of their type(s). If t_i != t_j, *merge*: type B = t_j joins type A = t_i. If t_i = t_j,
*split*: i's group keeps the type, j's group becomes a new type.

Merge from the split state S: (1) a part matching m: B's parts, in a canonical order (by their first object),
each choose a free part of A or none, with probability q_m(m | S) proportional to label agreement
sum_l p_a(l) p_b(l) (5.16 predictives) and agreement of the parts' distances from their type's centroid;
(2) g ~ q_g(g | S, m): phi ~ vonMises(phi_hat, kappa) around the weighted Procrustes rotation of B's matched
part means onto A's (uniform when fewer than two matched parts fix it), t ~ N(t_hat(phi), sigma_t^2 I) with
t_hat aligning the matched centroids; (3) B's instances get the transformed poses and matched parts join A's.

Split from the merged state M: (1) i's instances seed group 0, j's group 1, and the other instances are
allocated in the order sigma, each with probability q_a proportional to (group size) x (activation
predictive of its parts) x (5.15-5.16 predictives of its objects under the group's parts so far); (2) g =
(phi, t): phi ~ U(-pi, pi), t ~ N(c_1, split_frame_sd^2 I), c_1 the mean relative position (M's frame) of group
1's objects; (3) group 1's instances get the inverse-transformed poses and a new type, each merged part
splitting into the parts of the two groups.

The reverse of a split with (i, j, sigma, g) is the merge with the same (i, j, sigma, g) and the matching
that the split implies (a B part is matched with the A part it was split from), and conversely. The pair and
sigma have the same probability in both directions, the pose map has unit Jacobian, so

    log r_merge = log p(M) - log p(S) + log q_a(groups | M, sigma) + log q_s(g | M, groups)
                  - log q_m(m | S) - log q_g(g | S, m),

and log r_split = -log r_merge for the same pair of states. Both directions evaluate every density on the
statistics of both states: a merge scores q_a and q_s on M's relative positions (B's mapped by g) and its parts,
a split q_m and q_g on S's parts (group 1's statistics taken out of M's parts and mapped by g^-1), without
building the other state. The moves need every scene to be movable (a parse holds the training scenes fixed;
there they are not proposed).
"""

import functools
import math
from typing import NamedTuple

import numpy as np

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M
from spatialzoo.numeric import wrap_angle

MATCH_NONE_LOG_WEIGHT = math.log(0.1)  # log weight of leaving a B part unmatched (a label match has ~0.8)
MATCH_RADIUS_SD = 0.05  # m: tolerance of the parts' distances from their type's centroid
ACTIVATION_PSEUDO = 0.5  # pseudo-counts of the allocation's activation predictive


def _forward(pose, g):
    """Pose of an instance whose type's frame is mapped by g = (phi, t): u' = R(phi) u + t."""
    phi, t = g
    theta = float(wrap_angle(pose[2] - phi))
    c = np.asarray(pose[:2]) - M.rotation(theta) @ t
    return (float(c[0]), float(c[1]), theta)


def _backward(pose, g):
    """Inverse of ``_forward``."""
    phi, t = g
    c = np.asarray(pose[:2]) + M.rotation(pose[2]) @ t
    return (float(c[0]), float(c[1]), float(wrap_angle(pose[2] + phi)))


def _refs(state: I.State, types=None):
    """(scene, position) of every instance (of ``types`` when given), in canonical order."""
    return [(s, j) for s, sc in enumerate(state.scenes) for j, inst in enumerate(sc.instances)
            if types is None or inst.type in types]


# --- type frame ---------------------------------------------------------------------------------------------

def propose_type_frame(rng, problem: I.Problem, state: I.State, t):
    """Move the frame of type t by a symmetric Gaussian g (all its instances' poses move together). The new log
    joint comes from the moved part statistics (``_moved``); the state (``I.Deferred``) is built if accepted."""
    cfg = problem.config
    g = (float(rng.normal(0, cfg.frame_sd_theta)), rng.normal(0, cfg.frame_sd_xy, 2))
    ts, refs = state.types[t], _refs(state, {t})
    parts = {k: I.part_with_stats(problem, q.n, *_moved(q.n, q.sx, q.sxx, g), q.counts) for k, q in ts.parts.items()}
    log_joint = _log_joint_with(problem, state, {t: (ts.n_instances, parts)},
                                {r: _forward(_pose(state, r), g) for r in refs})
    build = lambda: _Renamer(problem, state, t).retype(refs, lambda p: _forward(p, g), lambda k: k)
    return I.Deferred(log_joint, build), 0.0


# --- the pieces of the merge / split proposal -----------------------------------------------------------------

def _objects(problem, state, ref):
    """(part ids, relative positions (n, 2), labels) of the objects of the instance at ``ref``."""
    s, j = ref
    inst = state.scenes[s].instances[j]
    return _objects_at(problem, s, inst.parts, inst.pose)


def _objects_at(problem, s, parts, pose):
    """``_objects`` of an instance of scene s with these (part, object) pairs at ``pose``."""
    scene = problem.data.scenes[s]
    idx = [i for _, i in parts]
    return [k for k, _ in parts], K.cover_frame(scene.xy[idx], *pose), scene.labels[idx]  # ``M.to_cover_frame``


def _allocation(problem, objects, part_ids, i, j, order, rng=None, target=None):
    """Sequential allocation of a type's instances to group 0 (seeded by i) and 1 (seeded by j), in ``order``,
    each with probability proportional to (group size) x (activation predictive of its parts) x (5.15-5.16
    predictives of its objects under the group's parts so far; compiled: ``_scene_kernels.allocation``):
    samples (rng) or scores ``target`` (ref -> group). ``objects(ref)`` gives an instance's ``_objects`` and
    ``part_ids`` the type's parts. Returns (ref -> group, log q_a)."""
    col = {k: c for c, k in enumerate(sorted(part_ids))}
    refs = [i, j, *order]
    objs = [objects(ref) for ref in refs]
    start = np.cumsum([0] + [len(ks) for ks, _, _ in objs])
    cols = np.array([col[k] for ks, _, _ in objs for k in ks], dtype=np.int64)
    u = np.concatenate([o[1] for o in objs]) if start[-1] else np.zeros((0, 2))
    labels = np.concatenate([o[2] for o in objs]).astype(np.int64) if start[-1] else np.zeros(0, np.int64)
    if rng is not None:
        uniforms, fixed = rng.random(len(order)), np.full(len(refs), -1)
    else:
        uniforms, fixed = np.zeros(len(order)), np.array([0, 1] + [target[ref] for ref in order])
    groups, log_q = K.allocation(cols, u.reshape(-1, 2), labels, start, len(col), problem.n_labels, uniforms, fixed,
                                 ACTIVATION_PSEUDO, I.nw_args(problem.config))
    return dict(zip(refs, groups.tolist())), float(log_q)


def _part_first_object(state, t):
    """Part id -> its first object (scene, object index), a canonical order of a type's parts."""
    return _first_objects((s, state.scenes[s].instances[j]) for s, j in _refs(state, {t}))


def _first_objects(instances_by_scene, rename=None):
    """``_part_first_object`` over (scene, instance) pairs, their part ids mapped by ``rename`` when given."""
    first = {}
    for s, inst in instances_by_scene:
        for k, i in inst.parts:
            k = k if rename is None else rename[k]
            first[k] = min(first.get(k, (s, i)), (s, i))
    return first


def _part_summary(problem, parts: dict):
    """Part id -> (mean relative position, label predictive (5.16), count), and the type's centroid."""
    cfg = problem.config
    out = {k: (q.sx / q.n, (q.counts + cfg.label_beta) / (q.n + problem.n_labels * cfg.label_beta), q.n)
           for k, q in parts.items()}
    total = sum(q.n for q in parts.values())
    centroid = sum(q.sx for q in parts.values()) / total if total else np.zeros(2)
    return out, centroid


def _matching(problem, parts_a: dict, parts_b: dict, first_b: dict, rng=None, target=None):
    """B's parts (in the order of their first objects ``first_b``) each choose a free part of A or none: samples
    (rng) or scores ``target`` (B part -> A part or None). Returns (B part -> A part or None, log q_m)."""
    a_sum, a_cen = _part_summary(problem, parts_a)
    b_sum, b_cen = _part_summary(problem, parts_b)
    free = sorted(a_sum)
    radius_a = {a: float(np.linalg.norm(a_sum[a][0] - a_cen)) for a in free}
    matching, log_q = {}, 0.0
    for b in sorted(b_sum, key=first_b.get):
        mu_b, lab_b, _ = b_sum[b]
        r_b = float(np.linalg.norm(mu_b - b_cen))
        options = [None] + free
        logw = np.array([MATCH_NONE_LOG_WEIGHT] + [
            math.log(float(a_sum[a][1] @ lab_b)) - 0.5 * ((radius_a[a] - r_b) / MATCH_RADIUS_SD) ** 2
            for a in free])
        logw -= I.logsumexp(logw)
        c = I.categorical(rng, logw) if rng is not None else options.index(target[b])
        log_q += logw[c]
        matching[b] = options[c]
        if options[c] is not None:
            free.remove(options[c])
    return matching, float(log_q)


class _FrameFit(NamedTuple):
    """q_g(g | S, m): phi ~ vonMises(phi_hat, kappa) (uniform when phi_hat is None), t ~ N(a - R(phi) b, sd^2 I)."""

    phi_hat: float | None
    kappa: float
    a: np.ndarray
    b: np.ndarray
    sd: float


def _frame_fit(problem, parts_a: dict, parts_b: dict, matching) -> _FrameFit:
    """Weighted Procrustes fit of B's matched part means onto A's (parts ``parts_a``, ``parts_b``), with scales
    from the parts' spreads."""
    cfg = problem.config
    pairs = [(a, b) for b, a in matching.items() if a is not None]
    if not pairs:
        _, a_cen = _part_summary(problem, parts_a)
        _, b_cen = _part_summary(problem, parts_b)
        return _FrameFit(None, 0.0, a_cen, b_cen, cfg.split_frame_sd)
    pa = np.array([parts_a[a].sx / parts_a[a].n for a, _ in pairs])
    pb = np.array([parts_b[b].sx / parts_b[b].n for _, b in pairs])
    na = np.array([parts_a[a].n for a, _ in pairs], dtype=float)
    nb = np.array([parts_b[b].n for _, b in pairs], dtype=float)
    w = na * nb / (na + nb)
    a_bar, b_bar = w @ pa / w.sum(), w @ pb / w.sum()
    spread = [(np.trace(q.sxx) - q.sx @ q.sx / q.n + 2 * cfg.nw_t0) / (2 * (q.n + 1))
              for q in [parts_a[a] for a, _ in pairs] + [parts_b[b] for _, b in pairs]]
    sd = float(np.clip(math.sqrt(np.mean(spread) * (1 / na.sum() + 1 / nb.sum())), 0.002, cfg.split_frame_sd))
    db, da = pb - b_bar, pa - a_bar
    rms = math.sqrt(float(w @ np.sum(db**2, axis=1)) / w.sum())
    if len(pairs) < 2 or rms < 0.01:
        return _FrameFit(None, 0.0, a_bar, b_bar, sd)
    phi_hat = math.atan2(float(w @ (db[:, 0] * da[:, 1] - db[:, 1] * da[:, 0])),
                         float(w @ (db[:, 0] * da[:, 0] + db[:, 1] * da[:, 1])))
    phi_sd = min(max(sd / rms, 0.005), 1.0)
    return _FrameFit(phi_hat, 1.0 / phi_sd**2, a_bar, b_bar, sd)


def _frame_draw(rng, fit: _FrameFit):
    phi = rng.uniform(-math.pi, math.pi) if fit.phi_hat is None else wrap_angle(rng.vonmises(fit.phi_hat, fit.kappa))
    t = fit.a - M.rotation(phi) @ fit.b + rng.normal(0, fit.sd, 2)
    return float(phi), t


def _frame_log_q(fit: _FrameFit, g) -> float:
    phi, t = g
    log_phi = (-math.log(2 * math.pi) if fit.phi_hat is None
               else float(I.log_vonmises(phi, fit.phi_hat, fit.kappa)))
    d = t - (fit.a - M.rotation(phi) @ fit.b)
    return log_phi - 0.5 * float(d @ d) / fit.sd**2 - math.log(2 * math.pi * fit.sd**2)


def _group_centre(objects, refs) -> np.ndarray:
    """Mean relative position of the objects of ``refs`` (``objects`` as for ``_allocation``; zero without any)."""
    u = [objects(r)[1] for r in refs]
    u = np.concatenate(u) if u else np.zeros((0, 2))
    return u.mean(axis=0) if len(u) else np.zeros(2)


def _split_frame_log_q(problem, centre, g) -> float:
    """log q_s(g | M, groups): phi uniform, t ~ N(c_1, split_frame_sd^2 I), c_1 = ``centre`` of group 1."""
    sd = problem.config.split_frame_sd
    d = g[1] - centre
    return -math.log(2 * math.pi) - 0.5 * float(d @ d) / sd**2 - math.log(2 * math.pi * sd**2)


# --- the log joint of a re-typed state in closed form ---------------------------------------------------------

def _moved(n, sx, sxx, g):
    """(sx', sxx') of n relative positions mapped to u' = R(phi) u + t (g = (phi, t)): sx' = R sx + n t and
    sxx' = R sxx R^T + R sx t^T + t sx^T R^T + n t t^T (issue 10, item 1)."""
    phi, t = g
    r = M.rotation(phi)
    rs = r @ sx
    return rs + n * t, r @ sxx @ r.T + np.outer(rs, t) + np.outer(t, rs) + n * np.outer(t, t)


def _inverse(g):
    """The frame map undoing g: u = R(-phi) (u' - t)."""
    phi, t = g
    return -phi, -(M.rotation(-phi) @ t)


def _stats(problem, u, labels) -> tuple:
    """(n, sx, sxx, counts) of relative positions u (n, 2) with these labels."""
    return len(u), u.sum(axis=0), u.T @ u, np.bincount(labels, minlength=problem.n_labels).astype(float)


def _stats_by_part(problem, objs) -> dict:
    """Part id -> ``_stats`` of the relative positions in ``objs`` (``_objects`` triples)."""
    ks = np.array([k for o in objs for k in o[0]], dtype=np.int64)
    if not len(ks):
        return {}
    u = np.concatenate([o[1] for o in objs])
    labels = np.concatenate([o[2] for o in objs]).astype(np.int64)
    return {k: _stats(problem, u[ks == k], labels[ks == k]) for k in np.unique(ks).tolist()}


def _log_joint_with(problem, state, changed: dict, poses) -> float:
    """log p of ``state`` with the types in ``changed`` (id -> (instances, parts); 0 instances: the type is gone)
    replaced and some instances at new ``poses`` ((scene, position) -> pose). Only the types' terms (5.13-5.16)
    and the CRP term (5.12) change: the scene factors (5.10) keep their numbers of instances and noise objects,
    and are zero (-inf) where a moved pose leaves its table. ``state``'s log joint must be finite (every state a
    chain visits is)."""
    if not all(M.pose_on_table(p, problem.data.scenes[s]) for (s, _), p in poses.items()):
        return -math.inf
    cfg = problem.config
    sizes = {t: ts.n_instances for t, ts in state.types.items()}
    delta = 0.0
    for t, (n, parts) in changed.items():
        if t in state.types:
            delta -= state.types[t].log_term
        if n:
            delta += I.type_log_term(cfg, n, parts)
            sizes[t] = n
        else:
            sizes.pop(t, None)
    return state.log_joint + delta + M.crp_term(list(sizes.values()), cfg.alpha_t) - state.crp


def _pose(state, ref):
    return state.scenes[ref[0]].instances[ref[1]].pose


# --- the moves ------------------------------------------------------------------------------------------------

class MergeSplit(NamedTuple):
    """The choices shared by a merge / split and its reverse: the ordered pair of instances (scene, position)
    and the order in which the other instances of their type(s) are allocated."""

    i: tuple
    j: tuple
    order: list


def _choose(rng, state) -> MergeSplit | None:
    refs = _refs(state)
    if len(refs) < 2:
        return None
    a = int(rng.integers(len(refs)))
    b = int(rng.integers(len(refs) - 1))
    i, j = refs[a], refs[b + (b >= a)]
    types = {state.scenes[s].instances[p].type for s, p in (i, j)}
    others = [r for r in _refs(state, types) if r not in (i, j)]
    return MergeSplit(i, j, [others[k] for k in rng.permutation(len(others))])


def _type_of(state, ref):
    return state.scenes[ref[0]].instances[ref[1]].type


class Move(NamedTuple):
    """A merge or split (of types or of parts): the proposed state (deferred), log q of the forward choices, log q
    of the reverse move's choices, the frame g and what the reverse move must choose (the groups for a split, the
    matching for a merge)."""

    proposed: I.Deferred
    log_fwd: float
    log_rev: float
    g: tuple
    reverse: dict

    @property
    def state(self) -> I.State:
        """The proposed state, built (once) on first use."""
        return self.proposed.state()


def merge(rng, problem, split_state, choice: MergeSplit, matching=None, g=None) -> Move:
    """Merge type t_j into t_i, sampling the matching and the frame unless given. The merged state's log joint
    comes from the moved part statistics (``_moved``, ``_log_joint_with``); the state is built (every instance
    of t_j re-typed) only when the move is accepted."""
    ta, tb = _type_of(split_state, choice.i), _type_of(split_state, choice.j)
    a_type, b_type = split_state.types[ta], split_state.types[tb]
    first_b = _part_first_object(split_state, tb)
    if matching is None:
        matching, log_m = _matching(problem, a_type.parts, b_type.parts, first_b, rng=rng)
    else:
        _, log_m = _matching(problem, a_type.parts, b_type.parts, first_b, target=matching)
    fit = _frame_fit(problem, a_type.parts, b_type.parts, matching)
    g = _frame_draw(rng, fit) if g is None else g
    log_g = _frame_log_q(fit, g)
    group1 = _refs(split_state, {tb})
    next_part = a_type.next_part
    rename = {}
    for b, a in sorted(matching.items()):
        rename[b] = a if a is not None else next_part
        next_part += a is None
    parts = dict(a_type.parts)
    for b, k in rename.items():
        q, old = b_type.parts[b], parts.get(k)
        sx, sxx = _moved(q.n, q.sx, q.sxx, g)
        if old is not None:
            sx, sxx = old.sx + sx, old.sxx + sxx
        parts[k] = I.part_with_stats(problem, q.n + (old.n if old else 0), sx, sxx,
                                     q.counts + (old.counts if old else 0.0))
    poses = {r: _forward(_pose(split_state, r), g) for r in group1}
    log_joint = _log_joint_with(problem, split_state, {ta: (a_type.n_instances + b_type.n_instances, parts),
                                                       tb: (0, {})}, poses)

    @functools.cache
    def objects(ref):
        if ref not in poses:
            return _objects(problem, split_state, ref)
        inst = split_state.scenes[ref[0]].instances[ref[1]]
        return _objects_at(problem, ref[0], [(rename[k], i) for k, i in inst.parts], poses[ref])

    def build():
        edit = _Renamer(problem, split_state, ta)
        edit.ty[2] = next_part
        return edit.retype(group1, lambda p: _forward(p, g), rename.get)

    target = {r: int(r in poses) for r in choice.order}
    _, log_a = _allocation(problem, objects, parts, choice.i, choice.j, choice.order, target=target)
    groups = target | {choice.i: 0, choice.j: 1}
    log_s = _split_frame_log_q(problem, _group_centre(objects, group1), g)
    return Move(I.Deferred(log_joint, build), log_m + log_g, log_a + log_s, g, groups)


def split(rng, problem, merged_state, choice: MergeSplit, groups=None, g=None) -> Move:
    """Split type t_i = t_j, sampling the allocation and the frame unless given. As for ``merge``, the split
    state's log joint comes from the part statistics (group 1's subtracted from the merged parts and moved into
    the new type's frame); the state is built only when the move is accepted."""
    t = _type_of(merged_state, choice.i)
    merged_type = merged_state.types[t]
    objects = functools.cache(functools.partial(_objects, problem, merged_state))
    groups, log_a = _allocation(problem, objects, merged_type.parts, choice.i, choice.j, choice.order,
                                rng=rng if groups is None else None, target=groups)
    group1 = [r for r in _refs(merged_state, {t}) if groups[r] == 1]
    centre = _group_centre(objects, group1)
    if g is None:
        g = (float(rng.uniform(-math.pi, math.pi)), centre + rng.normal(0, problem.config.split_frame_sd, 2))
    log_s = _split_frame_log_q(problem, centre, g)
    tb = merged_state.next_type
    insts1 = [(s, merged_state.scenes[s].instances[p]) for s, p in group1]
    rename = {k: c for c, k in enumerate(sorted({k for _, inst in insts1 for k, _ in inst.parts}))}
    kept, new_parts, inverse = dict(merged_type.parts), {}, _inverse(g)
    for k, (n, sx, sxx, counts) in _stats_by_part(problem, [objects(r) for r in group1]).items():
        q = kept.pop(k)
        if q.n > n:
            kept[k] = I.part_with_stats(problem, q.n - n, q.sx - sx, q.sxx - sxx, q.counts - counts)
        new_parts[rename[k]] = I.part_with_stats(problem, n, *_moved(n, sx, sxx, inverse), counts)
    poses = {r: _backward(inst.pose, g) for r, (_, inst) in zip(group1, insts1)}
    log_joint = _log_joint_with(problem, merged_state, {t: (merged_type.n_instances - len(group1), kept),
                                                        tb: (len(group1), new_parts)}, poses)
    matching = {b: (k if k in kept else None) for k, b in rename.items()}
    _, log_m = _matching(problem, kept, new_parts, _first_objects(insts1, rename), target=matching)
    log_g = _frame_log_q(_frame_fit(problem, kept, new_parts, matching), g)

    def build():
        edit = _Renamer(problem, merged_state, tb, new_type=True)
        edit.ty[2] = len(rename)
        return edit.retype(group1, lambda p: _backward(p, g), rename.get)

    return Move(I.Deferred(log_joint, build), log_a + log_s, log_m + log_g, g, matching)


class _Renamer:
    """Moves instances into one type, allocating that type's new part ids (and the type id when new)."""

    def __init__(self, problem, state, t, new_type=False):
        self.problem, self.state, self.t = problem, state, t
        self.edit = I.Edit(problem, state)
        if new_type:
            self.edit.next_type += 1
        self.ty = self.edit.type_entry(t)

    def new_part(self) -> int:
        k = self.ty[2]
        self.ty[2] += 1
        return k

    def retype(self, refs, pose_map, part_map) -> I.State:
        for s, j in refs:
            inst = self.state.scenes[s].instances[j]
            parts = tuple((part_map(k), i) for k, i in inst.parts)
            self.edit.replace(s, j, I.Instance(pose_map(inst.pose), self.t, parts))
        return self.edit.finish()


def propose_merge_split(rng, problem: I.Problem, state: I.State):
    """One merge or split proposal: ("merge" or "split", (new state, log proposal ratio)), or (None, None) when
    fewer than two instances exist or some scene is held fixed. The new state is deferred (``I.Deferred``)."""
    if len(problem.movable) != len(problem.data.scenes):
        return None, None
    choice = _choose(rng, state)
    if choice is None:
        return None, None
    kind, move = ("merge", merge) if _type_of(state, choice.i) != _type_of(state, choice.j) else ("split", split)
    m = move(rng, problem, state, choice)
    return kind, (m.proposed, m.log_rev - m.log_fwd)


# --- merge / split of two parts of one type ---------------------------------------------------------------------

def _members(problem, state, t):
    """Every association of type t as (scene, position, part, object, u, label), in canonical order."""
    out = []
    for s, sc in enumerate(state.scenes):
        for j, inst in enumerate(sc.instances):
            if inst.type == t and inst.parts:
                ks, u, labels = _objects_at(problem, s, inst.parts, inst.pose)
                out.extend((s, j, k, i, row, int(label)) for k, (_, i), row, label in zip(ks, inst.parts, u, labels))
    return out


def _key(m):
    """A member's identity that survives renaming its part: (scene, position, object)."""
    return m[0], m[1], m[3]


def _part_allocation(problem, a, b, order, rng=None, target=None):
    """Sequential allocation of a part's members to group 0 (seeded by member a) and 1 (by b), in ``order``,
    each with probability proportional to (group size) x its 5.15-5.16 predictive under the group: samples (rng)
    or scores ``target`` (member key -> group). Returns (member key -> group, log q)."""
    n, sx = np.zeros(2), np.zeros((2, 2))
    sxx, counts = np.zeros((2, 2, 2)), np.zeros((2, problem.n_labels))
    groups, log_q = {}, 0.0

    def add(m, g):
        u = m[4]
        n[g] += 1
        sx[g] += u
        sxx[g] += np.outer(u, u)
        counts[g, m[5]] += 1
        groups[_key(m)] = g

    add(a, 0)
    add(b, 1)
    for m in order:
        logw = np.log(n) + I.log_pred(problem, m[4][None], [m[5]], n, sx, sxx, counts)[0]
        logw -= I.logsumexp(logw)
        g = I.categorical(rng, logw) if rng is not None else target[_key(m)]
        log_q += logw[g]
        add(m, g)
    return groups, float(log_q)


def _part_selection(n_parts, n_a, n_b):
    """log q of choosing a merge of two given parts with n_a and n_b members (and a member of each) out of
    n_parts parts, and of choosing the reverse split of the merged part (and the same two members)."""
    n = n_a + n_b
    merge = math.log(0.5) - math.log(n_parts * (n_parts - 1) * n_a * n_b)
    split = math.log(0.5) - math.log((n_parts - 1) * n * (n - 1))
    return merge, split


def part_merge(problem, state, t, a, b, order) -> Move:
    """Merge b's part into a's (``order``: the other members of both parts); None where an instance uses both."""
    ka, kb = a[2], b[2]
    members = order + [a, b]
    if {m[:2] for m in members if m[2] == ka} & {m[:2] for m in members if m[2] == kb}:
        return None
    target = {_key(m): int(m[2] == kb) for m in order}
    groups, log_q = _part_allocation(problem, a, b, order, target=target)
    moved = sorted(m[:2] for m in members if m[2] == kb)
    ts = state.types[t]
    parts = dict(ts.parts)
    qa, qb = parts[ka], parts.pop(kb)
    parts[ka] = I.part_with_stats(problem, qa.n + qb.n, qa.sx + qb.sx, qa.sxx + qb.sxx, qa.counts + qb.counts)
    log_joint = _log_joint_with(problem, state, {t: (ts.n_instances, parts)}, {})

    def build():
        return _Renamer(problem, state, t).retype(moved, lambda p: p, lambda k: ka if k == kb else k)

    sel_merge, sel_split = _part_selection(len(ts.parts), len(moved), len(order) + 2 - len(moved))
    return Move(I.Deferred(log_joint, build), sel_merge, sel_split + log_q, None, groups)


def part_split(rng, problem, state, t, a, b, order, groups=None) -> Move:
    """Split the part shared by members a and b, allocating ``order`` (sampled unless ``groups`` is given)."""
    groups, log_q = _part_allocation(problem, a, b, order, rng=rng if groups is None else None, target=groups)
    group1 = [m for m in order + [b] if groups[_key(m)] == 1]
    moved = sorted(m[:2] for m in group1)
    ts = state.types[t]
    n, sx, sxx, counts = _stats(problem, np.array([m[4] for m in group1]), np.array([m[5] for m in group1]))
    q = ts.parts[a[2]]
    parts = dict(ts.parts)
    parts[a[2]] = I.part_with_stats(problem, q.n - n, q.sx - sx, q.sxx - sxx, q.counts - counts)
    parts[ts.next_part] = I.part_with_stats(problem, n, sx, sxx, counts)
    log_joint = _log_joint_with(problem, state, {t: (ts.n_instances, parts)}, {})

    def build():
        edit = _Renamer(problem, state, t)
        k_new = edit.new_part()
        return edit.retype(moved, lambda p: p, lambda k: k_new if k == a[2] else k)

    sel_merge, sel_split = _part_selection(len(ts.parts) + 1, len(order) + 2 - len(moved), len(moved))
    return Move(I.Deferred(log_joint, build), sel_split + log_q, sel_merge, None, {})


def propose_part_merge_split(rng, problem: I.Problem, state: I.State):
    """Merge or split of parts within one type (the object-level analogue of the type moves; poses unchanged).

    A uniform type t; then with probability 1/2 a merge: an ordered pair of its P parts (k_a, k_b) and a
    uniform member a of k_a and b of k_b (not proposed where an instance uses both parts); else a split: a
    uniform part and an ordered pair (a, b) of its n members, a seeding group 0 (it keeps the part), b group 1
    (a new part), the other members allocated in a uniform order by ``_part_allocation``. With P the parts
    before a merge and n = n_a + n_b the merged part's members,

        log r_merge = log p(merged) - log p(split) + log q(groups | merged)
                      + log(P (P - 1) n_a n_b) - log((P - 1) n (n - 1)),

    and log r_split is its reverse (``_part_selection``)."""
    if not state.types:
        return None, None
    types = sorted(state.types)
    t = types[int(rng.integers(len(types)))]
    parts = sorted(state.types[t].parts)
    members = _members(problem, state, t)
    if rng.random() < 0.5:
        if len(parts) < 2:
            return None, None
        x, y = int(rng.integers(len(parts))), int(rng.integers(len(parts) - 1))
        ka, kb = parts[x], parts[y + (y >= x)]
        in_a, in_b = [m for m in members if m[2] == ka], [m for m in members if m[2] == kb]
        a, b = in_a[int(rng.integers(len(in_a)))], in_b[int(rng.integers(len(in_b)))]
        kind, move = "part_merge", part_merge
    else:
        k = parts[int(rng.integers(len(parts)))] if parts else None
        inside = [m for m in members if m[2] == k]
        if len(inside) < 2:
            return None, None
        x, y = int(rng.integers(len(inside))), int(rng.integers(len(inside) - 1))
        a, b = inside[x], inside[y + (y >= x)]
        kind, move = "part_split", (lambda *args: part_split(rng, *args))
    others = [m for m in members if m[2] in (a[2], b[2]) and m is not a and m is not b]
    order = [others[p] for p in rng.permutation(len(others))]
    m = move(problem, state, t, a, b, order)
    return kind, (None if m is None else (m.proposed, m.log_rev - m.log_fwd))
