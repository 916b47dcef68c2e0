r"""A part of a type <-> a type of single-object covers (clutter explained two ways).

A clutter object (a vase beside cereal bowls) is explained either as a part of a big type, one object per
instance, or as its own cover of a type whose covers hold one object each. Both have similar posterior mass,
but moving one object at a time between them passes through a valley, so chains keep the explanation they
found first (issue 10: total_covers R-hat 1.8 with every other statistic close to agreement).

*Detach* (``propose_detach``): a uniform type t of the K types and a uniform part k of its P_t parts; each of
the m objects of k leaves its instance and becomes a new cover of one new type t' with one part, inserted at a
uniform position of its scene. Each new cover's angle is uniform and its centre c = x - R(theta) delta, with
the offsets delta_1..m jointly Gaussian around a common offset (delta = dbar + e, dbar ~ N(0, OFFSET_SD^2 I),
e ~ N(0, SPREAD_SD^2 I)), a unit-Jacobian map. It is proposed only where every object's instance is the
instance of t nearest to it in its scene, because that is where *attach* puts it back.

*Attach* (``propose_attach``): a uniform type t' of the K' types, if all its covers hold one object of its one
part, and a uniform other type t; every cover of t' is removed and its object joins, as one new part of t, the
nearest instance of t in its scene (not proposed where a scene has none, or two objects share one).

On ordered instance lists (the joint / prod n_s!) the uniform insertions cancel the list factor, so

    log r_detach = log p(new) - log p(old) - log(K + 1) - log K + log K + log P_t + m log(2 pi) - log q(delta)

and log r_attach is its reverse, with the K, P_t and delta of the detached state.

*Scale* (``propose_scale``): the poses of the m >= 2 covers of a single-object type, given the structure, follow
the part's collapsed normal-Wishart predictive (5.15) of their objects' relative positions u_i; its spread is
integrated out, so single-cover shifts meet a funnel (few members, a free spread) and the spread changes
slowly. The scale move draws log lambda ~ N(0, SCALE_SD^2) and moves every cover's centre (its angle and object
fixed) so that u_i' = ubar + lambda (u_i - ubar), ubar the mean of the u_i. The map keeps ubar and scales the
2(m - 1) other directions of the u's, and each cover's centre is an isometry of its u, so

    log r_scale = log p(new) - log p(old) + 2 (m - 1) log lambda,

its reverse being the same move with 1 / lambda (a symmetric draw of log lambda).

*Single-type birth / death* (``propose_single_type_birth`` / ``propose_single_type_death``): clutter as noise
or as the covers of a single-object type. Such a type grows and shrinks one cover at a time (single births,
deaths, sheds), and because each cover makes the next more likely (the CRP weight of its type, the tighter
predictive of its part), its size random-walks between 0 and ~20 covers over hundreds of sweeps (issue 10's
slowest statistic). This pair moves a whole type at once. Birth: a pool, uniform among the L_eps labels of the
noise objects and "any label" (1 / (L_eps + 1)), and each of the pool's n noise objects joining the set D
independently with probability ``GROUP_RHO`` (|D| >= 2, else no move); in (scene, object) order, each object of
D becomes a cover of one new type with one part: the angle uniform and the centre from the Laplace conditional
of ``scene_pose`` given the angle, onto the part's predictive (5.15) of the covers made so far (the first: the
prior predictive), inserted at a uniform position (which cancels the ordered list's factor, as in
``scene_retype.propose_single_birth``). D of one label l can come from both pools, so with N the noise objects
and n_l those of label l,

    q(D) = (rho^|D| (1 - rho)^(n_l - |D|) [D of one label l] + rho^|D| (1 - rho)^(N - |D|)) / (L_eps + 1).

Death: a uniform one of the K_1 single-object types of >= 2 covers; all its covers go, their objects becoming
noise. With q_pose the product of the covers' pose densities,

    log r_birth = log p(new) - log p(old) - log K_1' - log q(D) - log q_pose,

K_1' counted in the new state, and log r_death is its negative with the q(D) and q_pose of the state
without the type.
"""

import math

import numpy as np

from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_pose as P
from spatialzoo.models import scene as M

OFFSET_SD = 0.05  # m: the common offset of the objects from their new covers' centres
SPREAD_SD = 0.01  # m: the offsets' spread around it
SCALE_SD = 0.5  # sd of log lambda in the scale move
GROUP_RHO = 0.5  # probability that a noise object of the chosen label joins a single-type birth


def _log_q_offsets(deltas: np.ndarray) -> float:
    """log density of (m, 2) offsets: per coordinate N(0, SPREAD_SD^2 I + OFFSET_SD^2 11^T)."""
    m = len(deltas)
    a, b = SPREAD_SD**2, OFFSET_SD**2
    sq, total = np.sum(deltas**2, axis=0), np.sum(deltas, axis=0)
    quad = (sq - b / (a + m * b) * total**2) / a
    return float(-0.5 * np.sum(quad) - (m * math.log(2 * math.pi) + (m - 1) * math.log(a) + math.log(a + m * b)))


def _nearest(problem, state, s, t, i):
    """Position of the instance of type t in scene s whose centre is nearest to object i (None: no instance)."""
    x = problem.data.scenes[s].xy[i]
    best = [(float(np.sum((np.asarray(inst.pose[:2]) - x) ** 2)), j)
            for j, inst in enumerate(state.scenes[s].instances) if inst.type == t]
    return min(best)[1] if best else None


def _is_singleton(ts: I.TypeState) -> bool:
    return len(ts.parts) == 1 and next(iter(ts.parts.values())).n == ts.n_instances


def detach(rng, problem, state, t, k):
    """Detach part k of type t (see the module docstring): (new state, log proposal ratio) or None."""
    members = sorted((s, j, i) for s, sc in enumerate(state.scenes) for j, inst in enumerate(sc.instances)
                     if inst.type == t for kk, i in inst.parts if kk == k)
    if any(_nearest(problem, state, s, t, i) != j for s, j, i in members):
        return None
    n_types, n_parts, m = len(state.types), len(state.types[t].parts), len(members)
    deltas = rng.normal(0, OFFSET_SD, 2) + rng.normal(0, SPREAD_SD, (m, 2))
    thetas = rng.uniform(-math.pi, math.pi, m)
    edit = I.Edit(problem, state)
    for s, j, _ in members:
        inst = state.scenes[s].instances[j]
        edit.detach(s, j)
        edit.attach(s, inst._replace(parts=tuple(p for p in inst.parts if p[0] != k)), j)
    new_type = edit.next_type
    edit.next_type += 1
    edit.type_entry(new_type)[2] = 1  # its one part is part 0
    for (s, _, i), d, th in zip(members, deltas, thetas):
        c = problem.data.scenes[s].xy[i] - M.rotation(th) @ d
        edit.attach(s, I.Instance((float(c[0]), float(c[1]), float(th)), new_type, ((0, i),)),
                    int(rng.integers(len(edit.scene_entry(s)[0]) + 1)))
    log_rev = -math.log(n_types + 1) - math.log(n_types)
    log_fwd = -math.log(n_types) - math.log(n_parts) - m * math.log(2 * math.pi) + _log_q_offsets(deltas)
    return edit.finish(), log_rev - log_fwd


def attach(problem, state, singles, t):
    """Attach the covers of the single-object type ``singles`` to type t: (new state, log ratio) or None."""
    covers = sorted((s, j, inst.parts[0][1], inst) for s, sc in enumerate(state.scenes)
                    for j, inst in enumerate(sc.instances) if inst.type == singles)
    targets = [(s, _nearest(problem, state, s, t, i)) for s, _, i, _ in covers]
    if any(j is None for _, j in targets) or len(set(targets)) < len(targets):
        return None
    deltas = np.array([M.to_cover_frame(problem.data.scenes[s].xy[i], inst.pose) for s, _, i, inst in covers])
    n_types, n_parts, m = len(state.types), len(state.types[t].parts), len(covers)
    edit = I.Edit(problem, state)
    for s, j, _, _ in sorted(covers, reverse=True):
        edit.detach(s, j)
    ty = edit.type_entry(t)
    k_new = ty[2]
    ty[2] += 1
    for (s, _, i, _), (_, j) in zip(covers, targets):
        shift = sum(1 for s2, j2, _, _ in covers if s2 == s and j2 < j)
        inst = state.scenes[s].instances[j]
        edit.detach(s, j - shift)
        edit.attach(s, inst._replace(parts=inst.parts + ((k_new, i),)), j - shift)
    log_fwd = -math.log(n_types) - math.log(n_types - 1)
    log_rev = (-math.log(n_types - 1) - math.log(n_parts + 1) - m * math.log(2 * math.pi)
               + _log_q_offsets(deltas))
    return edit.finish(), log_rev - log_fwd


def propose_detach_attach(rng, problem: I.Problem, state: I.State):
    """With probability 1/2 a detach of a uniform part of a uniform type, else an attach of a uniform type to
    a uniform other type: (move name, (new state, log ratio) or None)."""
    types = sorted(state.types)
    if rng.random() < 0.5:
        if not types:
            return None, None
        t = types[int(rng.integers(len(types)))]
        parts = sorted(state.types[t].parts)
        if not parts:
            return "detach", None
        return "detach", detach(rng, problem, state, t, parts[int(rng.integers(len(parts)))])
    if len(types) < 2:
        return None, None
    singles = types[int(rng.integers(len(types)))]
    others = [t for t in types if t != singles]
    t = others[int(rng.integers(len(others)))]
    if not _is_singleton(state.types[singles]):
        return "attach", None
    return "attach", attach(problem, state, singles, t)


def propose_scale(rng, problem: I.Problem, state: I.State, t):
    """Scale the relative positions of the covers of single-object type t about their mean (see the module
    docstring): (new state, log ratio), or None where t is not a single-object type of >= 2 covers."""
    ts = state.types[t]
    if ts.n_instances < 2 or not _is_singleton(ts):
        return None
    members = [(s, j, inst) for s, sc in enumerate(state.scenes) for j, inst in enumerate(sc.instances)
               if inst.type == t]
    xy = np.array([problem.data.scenes[s].xy[inst.parts[0][1]] for s, _, inst in members])
    u = np.array([M.to_cover_frame(x, inst.pose) for x, (_, _, inst) in zip(xy, members)])
    log_lam = float(rng.normal(0.0, SCALE_SD))
    ubar = u.mean(axis=0)
    u_new = ubar + math.exp(log_lam) * (u - ubar)
    edit = I.Edit(problem, state)
    for (s, j, inst), x, v in zip(members, xy, u_new):
        c = x - M.rotation(inst.pose[2]) @ v
        edit.replace(s, j, inst._replace(pose=(float(c[0]), float(c[1]), inst.pose[2])))
    return edit.finish(), 2 * (len(members) - 1) * log_lam


def _label(problem, s, i) -> int:
    return int(problem.data.scenes[s].labels[i])


def _group_types(state: I.State) -> list:
    """The single-object types of >= 2 covers (what a single-type death takes)."""
    return [t for t in sorted(state.types) if state.types[t].n_instances >= 2 and _is_singleton(state.types[t])]


def _noise_of_label(problem, state: I.State) -> dict:
    """label -> the noise objects [(scene, object)] of that label, in (scene, object) order."""
    out: dict = {}
    for s, sc in enumerate(state.scenes):
        for i in sorted(sc.noise):
            out.setdefault(_label(problem, s, i), []).append((s, i))
    return out


def _grow(problem, state: I.State, objects, rng=None, poses=None):
    """Make each (scene, object) of ``objects`` (noise of ``state``), in order, a cover of one new single-object
    type: angle uniform, centre from ``scene_pose.Laplace`` given the angle on the predictive of the type's part
    so far. Samples (rng; uniform insertion positions) or scores ``poses`` (appended at the ends). Returns
    (state, log q of the poses)."""
    log_q, t = 0.0, I.NEW
    cfg = problem.config
    for r, (s, o) in enumerate(objects):
        ts = state.types.get(t)
        q = next(iter(ts.parts.values())) if ts is not None else None
        n, sx, sxx = (q.n, q.sx, q.sxx) if q is not None else (0, np.zeros(2), np.zeros((2, 2)))
        mu, prec = P.predictive_gaussians(cfg, [n], [sx], [sxx])
        theta = float(rng.uniform(-math.pi, math.pi)) if rng is not None else poses[r][2]
        lap = P.Laplace(problem.data.scenes[s].xy[[o]], mu, prec, theta)
        pose = lap.draw(rng, theta) if rng is not None else tuple(poses[r])
        log_q += lap.log_q(pose) - math.log(2 * math.pi)
        at = int(rng.integers(len(state.scenes[s].instances) + 1)) if rng is not None \
            else len(state.scenes[s].instances)
        edit = I.Edit(problem, state)
        inst = edit.attach(s, I.Instance(pose, t, ((I.NEW if t == I.NEW else 0, o),)), at)
        state, t = edit.finish(), inst.type
    return state, log_q


def propose_single_type_birth(rng, problem: I.Problem, state: I.State, target=None):
    """Noise objects (of one label, or any) become the covers of a new single-object type (module docstring):
    (new state, log ratio) or None. ``target`` = (objects [(scene, object)] in order, their poses) scores that birth instead
    of drawing one (its covers appended at the ends of their scenes' lists)."""
    by_label = _noise_of_label(problem, state)
    if not by_label:
        return None
    noise = sorted(c for pool in by_label.values() for c in pool)
    if target is None:
        pools = [by_label[lab] for lab in sorted(by_label)] + [noise]
        pool = pools[int(rng.integers(len(pools)))]
        objects = [c for c, take in zip(pool, rng.random(len(pool)) < GROUP_RHO) if take]
        if len(objects) < 2:
            return None
        new, log_q = _grow(problem, state, objects, rng=rng)
    else:
        objects, poses = target
        new, log_q = _grow(problem, state, objects, poses=poses)
    labels = {_label(problem, *c) for c in objects}
    sizes = [len(noise)] + ([len(by_label[labels.pop()])] if len(labels) == 1 else [])
    log_choice = -math.log(len(by_label) + 1) + I.logsumexp(
        [len(objects) * math.log(GROUP_RHO) + (n - len(objects)) * math.log(1 - GROUP_RHO) for n in sizes])
    return new, -math.log(len(_group_types(new))) - log_choice - log_q


def propose_single_type_death(rng, problem: I.Problem, state: I.State, t=None):
    """All covers of a uniform (or the given) single-object type of >= 2 covers go to noise (reverse of
    ``propose_single_type_birth``, whose scored ratio it negates): (new state, log ratio) or None."""
    types = _group_types(state)
    if not types:
        return None
    t = types[int(rng.integers(len(types)))] if t is None else t
    if t not in types:
        raise ValueError(f"t: type {t} is not a single-object type of >= 2 covers")
    covers = sorted((s, inst.parts[0][1], j, inst.pose) for s, sc in enumerate(state.scenes)
                    for j, inst in enumerate(sc.instances) if inst.type == t)
    edit = I.Edit(problem, state)
    for s, _, j, _ in sorted(covers, key=lambda c: (c[0], -c[2])):
        edit.detach(s, j)
    dead = edit.finish()
    _, log_r = propose_single_type_birth(None, problem, dead, target=([(s, o) for s, o, _, _ in covers],
                                                                      [pose for *_, pose in covers]))
    return dead, -log_r
