r"""Data-driven proposals for a given set of objects: re-typing an instance, and shedding part of it as a new
instance (issue 10, items 2 and 3; thesis Sec. 5.1.2 moves, Sec. 6.1.3 outlook).

``_typed`` proposes an instance that owns exactly the objects D of a scene, from the state without them:
(1) a type t among the existing types and a new one, with probability proportional to its CRP weight (5.12)
times how well its parts' labels (5.16 predictives) explain D's labels; (2) an association of every object of
D (in index order) with a free part of t or a new part, proportional to the part's activation (5.13), label
predictive and the agreement of the object's distances to the objects already placed with the distances of
their parts' means; (3) a pose from the Laplace fit of ``scene_pose`` onto the predictives (5.15) of the chosen
parts (new parts: the prior predictive), the angle uniform when the fit does not fix it. Every step is scored
exactly by running it with a target instead of a random generator.

Moves (each returns (new state, log proposal ratio) for the shared ``accept``):

* ``propose_retype`` (item 2): instance j is replaced by a draw of ``_typed`` for its own objects on the state
  without j; its reverse is the same move, so log r = log p(new) - log p(old) + log q(old) - log q(new).
* ``propose_shed`` / ``propose_absorb`` (a composite instance that covers two real covers): a uniform instance
  j (1 / n_m) and a uniform seed object o of its m objects choose D(o) = {objects of j nearer to o than to j's
  centre} (a proper subset holding o); D leaves j and becomes the new last instance C ~ ``_typed``. The
  reverse absorbs the last instance's objects into the instance at a uniform position j < n_m - 1, each object
  joining a free part of j's type or a new part (``absorb_objects``) at j's unchanged pose. With k_D the seeds of j
  whose D(o) is D, on ordered instance lists (the joint / n_m!)

      log r_shed = log p(new) - log p(old) - log(n_m + 1) + log q_absorb(d_D | S0) - log(k_D / m) - log q(C | S0).

* ``propose_divide`` / ``propose_unite`` (a composite instance that covers two real covers of *other* types):
  a uniform instance j (1 / n_m) and a uniform seed o choose D(o) as for the shed; j's objects are released
  (state S0), the rest A = objects(j) - D becomes C1 ~ ``_typed`` at position j, then D becomes the new last
  instance C2 ~ ``_typed`` on the state with C1. Unlike the shed, neither part keeps j's pose or type, so a
  plate-plus-cereal instance of a composite type becomes a plate cover and a cereal cover of the big types in
  one step. The reverse unites the last instance with the instance at a uniform position j < n_m - 1: both are
  released and their objects U become C ~ ``_typed`` at j. The choices of j cancel (1 / n_m both ways), so

      log r_divide = log p(new) - log p(old) - log(n_m + 1) + log q(j_old | S0) - log(k_D / m)
                     - log q(C1 | S0) - log q(C2 | S0 + C1),

  and log r_unite is its negative for the same pair of states (k_D and m read at C's pose).
* ``propose_single_birth`` / ``propose_single_death`` (clutter as noise or as a cover of its own, issue 10): a
  uniform one of the N noise objects o becomes the instance C ~ ``_typed({o})`` at a uniform one of the n_m + 1
  positions; the reverse removes a uniform one of the N1' single-object instances. The uniform insertion
  cancels the ordered list's 1 / (n_m + 1), so

      log r_birth = log p(new) - log p(old) + log N - log N1' - log q(C | S),

  and log r_death is its negative with the N and N1' of the state without C. Unlike the thesis' birth (5.17),
  whose pose proposal is built for covers of several objects, C's pose comes from the fit onto its part's
  predictive, so an object's two explanations swap often.
"""

import functools
import math

import numpy as np

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_pose as P
from spatialzoo.models import scene as M

GEOMETRY_SD = 0.03  # m: tolerance of the distances between objects against those between their parts' means


def _typed(problem, state, s, objects, rng=None, target=None):
    """q(type, association, pose | objects) on ``state`` (which holds them as noise). Samples (rng) or scores
    ``target`` = (type id or NEW, {object: part id or NEW}, pose). Returns (Instance with NEW markers, log q)."""
    cfg = problem.config
    labels = problem.data.scenes[s].labels[objects]
    types = sorted(state.types)
    total = sum(ts.n_instances for ts in state.types.values())
    logw = []
    for t in types:
        ts = state.types[t]
        best = _log_best_label(problem, ts)
        fit = float(best[labels].sum()) if best is not None else -len(objects) * math.log(problem.n_labels)
        logw.append(math.log(ts.n_instances) + fit)
    logw.append(math.log(cfg.alpha_t) - len(objects) * math.log(problem.n_labels))
    logw = np.array(logw) - math.log(cfg.alpha_t + total)
    logw -= I.logsumexp(logw)
    options = types + [I.NEW]
    c = I.categorical(rng, logw) if rng is not None else options.index(target[0])
    inst, log_q = typed_as(problem, state, s, objects, options[c], rng=rng, target=target)
    return inst, float(logw[c]) + log_q


def typed_as(problem, state, s, objects, t, rng=None, target=None):
    """Steps (2) and (3) of ``_typed`` for a given type t (an id of ``state`` or NEW): q(association, pose | t,
    objects). ``target`` as for ``_typed`` (its type is not read). Returns (Instance with NEW markers, log q)."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    labels = scene.labels[objects]
    ts = state.types.get(t)
    n_t = ts.n_instances if ts is not None else 0
    ids, n, sx, _, counts = I.type_arrays(problem, ts) if ts is not None else ([], np.zeros(0), None, None, None)
    if len(ids):
        means = sx / n[:, None]
        base = np.log(n / (n_t + cfg.c_p))[None] + np.log(
            (counts[:, labels].T + cfg.label_beta) / (n + problem.n_labels * cfg.label_beta)[None])
    else:
        means, base = np.zeros((0, 2)), np.zeros((len(objects), 0))
    log_new = math.log(cfg.c_p * cfg.alpha_p / (n_t + cfg.c_p)) - math.log(problem.n_labels)
    if rng is not None:
        uniforms, fixed = rng.random(len(objects)), np.full(len(objects), -1)
    else:
        uniforms = np.zeros(len(objects))
        fixed = np.array([0 if target[1][o] == I.NEW else 1 + ids.index(target[1][o]) for o in objects])
    choices, log_q = K.typed_association(np.ascontiguousarray(base), log_new, np.ascontiguousarray(means),
                                         scene.xy[objects], uniforms, fixed, GEOMETRY_SD)
    parts = [(I.NEW if c == 0 else ids[c - 1], o) for c, o in zip(choices.tolist(), objects)]
    x = scene.xy[objects]
    mu, prec = _gaussians(problem, ts, choices)
    theta = float(rng.uniform(-math.pi, math.pi)) if rng is not None else target[2][2]
    lap = P.Laplace(x, mu, prec, theta)  # without a fitted angle: theta uniform, the centre given theta
    pose = lap.draw(rng, theta) if rng is not None else target[2]
    log_q += lap.log_q(pose) - (0.0 if lap.full else math.log(2 * math.pi))
    return I.Instance(tuple(pose), t, tuple(parts)), log_q


def _log_best_label(problem, ts: I.TypeState):
    """Per label the log of its largest label predictive (5.16) over the parts of ``ts`` (None without parts),
    computed once per TypeState."""
    if "log_best_label" not in ts.arrays:
        _, n, _, _, counts = I.type_arrays(problem, ts)
        cfg = problem.config
        ts.arrays["log_best_label"] = (np.log(np.max((counts + cfg.label_beta)
                                                     / (n + problem.n_labels * cfg.label_beta)[:, None], axis=0))
                                       if len(n) else None)
    return ts.arrays["log_best_label"]


def _gaussians(problem, ts: I.TypeState | None, choices):
    """``scene_pose.predictive_gaussians`` of the chosen parts (choices: 0 a new part, c the c-th of
    ``type_arrays``): the existing parts' computed once per TypeState, a new part's (the prior predictive) once."""
    cfg = problem.config
    if ts is not None and "gauss" not in ts.arrays:
        _, n, sx, sxx, _ = I.type_arrays(problem, ts)
        new_mu, new_prec = _new_part_gaussian(cfg)
        mu, prec = P.predictive_gaussians(cfg, n, sx, sxx)
        ts.arrays["gauss"] = np.concatenate([new_mu, mu]), np.concatenate([new_prec, prec])
    mu, prec = ts.arrays["gauss"] if ts is not None else _new_part_gaussian(cfg)
    return mu[choices], prec[choices]


@functools.lru_cache(maxsize=16)
def _new_part_gaussian(cfg):
    """``scene_pose.predictive_gaussians`` of a new part (the prior predictive)."""
    return P.predictive_gaussians(cfg, np.zeros(1), np.zeros((1, 2)), np.zeros((1, 2, 2)))


def _target(state, inst: I.Instance):
    """``_typed``'s target for an instance removed from ``state``: ids absent from the state count as new."""
    ts = state.types.get(inst.type)
    t = inst.type if ts is not None else I.NEW
    parts = {i: (k if ts is not None and k in ts.parts else I.NEW) for k, i in inst.parts}
    return t, parts, inst.pose


def _objects_of(inst: I.Instance):
    return sorted(i for _, i in inst.parts)


def propose_retype(rng, problem: I.Problem, state: I.State, s: int, j: int):
    """Replace instance j by a ``_typed`` draw for its own objects (None for an instance without objects)."""
    inst = state.scenes[s].instances[j]
    objects = _objects_of(inst)
    if not objects:
        return None
    _, mid = I.detached(problem, state, s, j)
    new, log_new = _typed(problem, mid, s, objects, rng=rng)
    _, log_old = _typed(problem, mid, s, objects, target=_target(mid, inst))
    return I.attached(problem, mid, s, new, j), log_old - log_new


def absorb_objects(problem, state, s, j, objects, rng=None, target=None):
    """Associations of ``objects`` (noise in ``state``) with free parts of instance j's type or new parts, at j's
    pose: each in index order, proportional to activation (5.13) x location and label predictives (5.15, 5.16).
    Samples (rng) or scores ``target`` (object -> part id or NEW). Returns (object -> part, log q)."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    inst = state.scenes[s].instances[j]
    ts = state.types[inst.type]
    others = ts.n_instances - 1
    free = sorted(set(ts.parts) - {k for k, _ in inst.parts})
    ids, n, sx, sxx, counts = I.type_arrays(problem, ts)
    col = {k: c for c, k in enumerate(ids)}
    u = M.to_cover_frame(scene.xy[objects], inst.pose).reshape(-1, 2)
    lab = scene.labels[objects]
    lp = I.log_pred(problem, u, lab, n, sx, sxx, counts) if ids else np.zeros((len(objects), 0))
    lp_new = I.log_pred_new(problem, u) + math.log(cfg.c_p * cfg.alpha_p / (others + cfg.c_p))
    out, log_q = {}, 0.0
    for r, o in enumerate(objects):
        w = np.array([lp_new[r]] + [lp[r, col[k]] + math.log(n[col[k]] / (others + cfg.c_p)) for k in free])
        w -= I.logsumexp(w)
        opts = [I.NEW] + free
        c = I.categorical(rng, w) if rng is not None else opts.index(target[o])
        log_q += float(w[c])
        out[o] = opts[c]
        if opts[c] != I.NEW:
            free.remove(opts[c])
    return out, log_q


def shed_set(problem, s, inst: I.Instance, seed: int) -> frozenset:
    """D(seed): the objects of ``inst`` nearer to the seed object than to the instance's centre."""
    xy = problem.data.scenes[s].xy
    c = np.asarray(inst.pose[:2])
    return frozenset(i for _, i in inst.parts
                     if np.sum((xy[i] - xy[seed]) ** 2) < np.sum((xy[i] - c) ** 2))


def _shed_log_choice(problem, s, inst: I.Instance, objects) -> float:
    """log of (seeds o of ``inst`` with D(o) = objects) / m: the probability of choosing this D."""
    target = frozenset(objects)
    ids = [i for _, i in inst.parts]
    xy = problem.data.scenes[s].xy[ids]
    # near[o, i]: object i is nearer to seed o than to the centre (``shed_set`` of every seed at once)
    near = np.sum((xy[None] - xy[:, None]) ** 2, axis=2) < np.sum((xy - np.asarray(inst.pose[:2])) ** 2, axis=1)
    mask = np.array([i in target for i in ids])
    hits = int(np.sum(mask & np.all(near == mask, axis=1)))
    return math.log(hits / len(inst.parts)) if hits else -math.inf


def without(problem, state, releases):
    """The state with, for each (s, j, objects) of ``releases``, ``objects`` released from instance j of scene s
    (kept at its position, pose and type)."""
    edit = I.Edit(problem, state)
    for s, j, objects in releases:
        inst = edit.detach(s, j)
        edit.attach(s, inst._replace(parts=tuple((k, i) for k, i in inst.parts if i not in objects)), j)
    return edit.finish()


def _choose_shed(rng, problem, state: I.State, s: int):
    """The shed's and the divide's first steps: a uniform instance j of scene s and a uniform seed o of its
    objects; (j, D(o)), or None where j has fewer than two objects or D(o) would take them all."""
    insts = state.scenes[s].instances
    if not insts:
        return None
    j = int(rng.integers(len(insts)))
    inst = insts[j]
    if len(inst.parts) < 2:
        return None
    seed = inst.parts[int(rng.integers(len(inst.parts)))][1]
    shed = shed_set(problem, s, inst, seed)
    if seed not in shed or len(shed) == len(inst.parts):
        return None
    return j, shed


def propose_shed(rng, problem: I.Problem, state: I.State, s: int):
    """Shed D(o) from a uniform instance as a new last instance (see the module docstring)."""
    choice = _choose_shed(rng, problem, state, s)
    if choice is None:
        return None
    j, shed = choice
    n_m, inst = len(state.scenes[s].instances), state.scenes[s].instances[j]
    objects = sorted(shed)
    s0 = without(problem, state, [(s, j, shed)])
    new, log_q = _typed(problem, s0, s, objects, rng=rng)
    ts = s0.types[inst.type]
    back = {i: (k if k in ts.parts else I.NEW) for k, i in inst.parts if i in shed}
    _, log_absorb = absorb_objects(problem, s0, s, j, objects, target=back)
    return (I.attached(problem, s0, s, new, n_m), log_absorb - _shed_log_choice(problem, s, inst, objects) - log_q
            - math.log(n_m + 1))


def _choose_join(rng, state: I.State, s: int):
    """The absorb's and the unite's first step: the last instance of scene s and one at a uniform earlier
    position j; (j, instance j, last), or None where the scene has fewer than two instances or either owns no
    object."""
    insts = state.scenes[s].instances
    if len(insts) < 2:
        return None
    j = int(rng.integers(len(insts) - 1))
    if not insts[-1].parts or not insts[j].parts:
        return None
    return j, insts[j], insts[-1]


def propose_absorb(rng, problem: I.Problem, state: I.State, s: int):
    """Absorb the last instance's objects into the instance at a uniform earlier position (reverse of
    ``propose_shed``); log r = log p(new) - log p(old) + log n_m + log(k_D / m) + log q(C | S0) - log q_absorb."""
    choice = _choose_join(rng, state, s)
    if choice is None:
        return None
    j, inst, last = choice
    n_m, objects = len(state.scenes[s].instances), _objects_of(last)
    _, s0 = I.detached(problem, state, s, n_m - 1)
    parts, log_absorb = absorb_objects(problem, s0, s, j, objects, rng=rng)
    joined = inst._replace(parts=inst.parts + tuple((k, o) for o, k in parts.items()))
    log_choice = _shed_log_choice(problem, s, joined, objects)
    if not np.isfinite(log_choice):
        return None  # the shed could not propose this D from the joined instance
    _, log_q = _typed(problem, s0, s, objects, target=_target(s0, last))
    edit = I.Edit(problem, s0)
    edit.detach(s, j)
    edit.attach(s, joined, j)
    return edit.finish(), log_choice + log_q - log_absorb + math.log(n_m)


def propose_divide(rng, problem: I.Problem, state: I.State, s: int):
    """Divide a uniform instance j at D(seed) into two re-typed instances (see the module docstring; None where
    ``_choose_shed`` proposes nothing)."""
    choice = _choose_shed(rng, problem, state, s)
    if choice is None:
        return None
    j, shed = choice
    n_m, inst = len(state.scenes[s].instances), state.scenes[s].instances[j]
    objects, rest = sorted(shed), sorted(set(_objects_of(inst)) - shed)
    _, s0 = I.detached(problem, state, s, j)
    first, log_q1 = _typed(problem, s0, s, rest, rng=rng)
    s1 = I.attached(problem, s0, s, first, j)
    second, log_q2 = _typed(problem, s1, s, objects, rng=rng)
    _, log_old = _typed(problem, s0, s, _objects_of(inst), target=_target(s0, inst))
    return (I.attached(problem, s1, s, second, n_m), log_old - _shed_log_choice(problem, s, inst, objects)
            - log_q1 - log_q2 - math.log(n_m + 1))


def propose_unite(rng, problem: I.Problem, state: I.State, s: int):
    """Unite the last instance with the instance at a uniform position j < n_m - 1 into one re-typed instance
    (reverse of ``propose_divide``; None where the divide could not propose the pair)."""
    choice = _choose_join(rng, state, s)
    if choice is None:
        return None
    j, inst, last = choice
    n_m = len(state.scenes[s].instances)
    _, s1 = I.detached(problem, state, s, n_m - 1)
    _, s0 = I.detached(problem, s1, s, j)
    united, log_q = _typed(problem, s0, s, sorted(_objects_of(inst) + _objects_of(last)), rng=rng)
    log_choice = _shed_log_choice(problem, s, united, _objects_of(last))
    if not np.isfinite(log_choice):
        return None
    _, log_q1 = _typed(problem, s0, s, _objects_of(inst), target=_target(s0, inst))
    _, log_q2 = _typed(problem, s1, s, _objects_of(last), target=_target(s1, last))
    return I.attached(problem, s0, s, united, j), log_choice + log_q1 + log_q2 - log_q + math.log(n_m)


def _singles(state: I.State, s: int) -> list:
    """Positions of the single-object instances of scene s."""
    return [j for j, inst in enumerate(state.scenes[s].instances) if len(inst.parts) == 1]


def propose_single_birth(rng, problem: I.Problem, state: I.State, s: int):
    """A uniform noise object o becomes a cover of its own: ``_typed`` for {o}, inserted at a uniform position
    (see the module docstring for the ratio)."""
    noise = sorted(state.scenes[s].noise)
    if not noise:
        return None
    o = noise[int(rng.integers(len(noise)))]
    inst, log_q = _typed(problem, state, s, [o], rng=rng)
    new = I.attached(problem, state, s, inst, int(rng.integers(len(state.scenes[s].instances) + 1)))
    return new, math.log(len(noise)) - math.log(len(_singles(new, s))) - log_q


def propose_single_death(rng, problem: I.Problem, state: I.State, s: int, j=None):
    """A uniform (or the given) single-object instance j is removed, its object becoming noise (reverse of
    ``propose_single_birth``)."""
    singles = _singles(state, s)
    if not singles:
        return None
    j = singles[int(rng.integers(len(singles)))] if j is None else j
    if j not in singles:
        raise ValueError(f"j: instance {j} of scene {s} does not hold exactly one object")
    inst, mid = I.detached(problem, state, s, j)
    _, log_q = _typed(problem, mid, s, _objects_of(inst), target=_target(mid, inst))
    return mid, log_q + math.log(len(singles)) - math.log(len(mid.scenes[s].noise))
