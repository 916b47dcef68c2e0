r"""Collective shed / absorb of a part group: every instance of a type that holds one part sheds the objects
around that part at once, into one other type (issue 10; thesis Sec. 5.1.2 moves, Sec. 6.1.3 outlook).

From the all-noise start a birth (5.17) may cover a plate setting together with the cereal set beside it. Once
a few such composite covers exist, their type owns bowl / spoon parts that hold them together: shedding one of
them alone (``scene_retype.propose_shed``) loses the support of the others (about e^-2.5 of posterior mass on
the default tables), while the state without any of them is tens of nats better. This move crosses that
valley in one step, and its reverse joins covers of one type into covers of another.

Shed from state S (``propose_group_shed``):
(1) a uniform type A (1 / n_T) and a uniform part k of A (1 / P_A); J = the instances of A holding k, in
    (scene, position) order, at most ``MAX_GROUP``; every j in J sheds D_j = ``scene_retype.shed_set`` seeded
    by its object of k, which must hold the seed and leave j at least one object. h = the parts k' of A that
    give the same J and D's (each is a way to propose this);
(2) a uniform target B among the other types and a new one (1 / n_T);
(3) S0 = S with every D_j released (each j keeps its pose); then, in J's order, the instance C_j ~
    ``scene_retype.typed_as`` (association and Laplace pose given B) on the state so far, inserted at a uniform
    position of its scene's list: 1 / (L + 1), which cancels the 1 / (L + 1) of the ordered list's joint
    (p / n_m!, as for ``scene_retype.propose_single_birth``).

Absorb from state S' (``propose_group_absorb``, the reverse):
(1) a uniform type A (1 / n_T') and a uniform other type B (1 / (n_T' - 1));
(2) E = the instances of B owning objects in scenes that hold an instance of A owning objects, in (scene,
    position) order; m ~ P(m) uniform on 1..min(``MAX_GROUP``, |E|), and a uniform m-subset of E
    (1 / C(|E|, m)), taken in E's order; each chosen c picks a uniform instance a of A in its scene not yet
    picked (1 / avail);
(3) in that order, c leaves and its objects join a's parts or new parts (``scene_retype.absorb_objects``, at a's
    pose), each on the state so far.

The absorb's result is a state the shed proposes when its chosen absorbers are exactly the holders of a part
of A whose D's are the absorbed objects (h > 0); otherwise it proposes nothing. With every density evaluated
on the states at hand (S0 built from S, the intermediate absorbs from S'),

    log r_shed = log p(S') - log p(S) + log q_absorb(S | S') - log q_shed(S' | S),

    log q_shed = -2 log n_T + log(h / P_A) + sum_j log q_typed(C_j | B),
    log q_absorb = -log n_T' - log(n_T' - 1) + log P(m) - log C(|E|, m) - sum log avail + sum log q_absorb(c),

and log r_absorb is the negative for the same pair of states (p the joint of ``models/scene.py``, whose
n_m! the insertions cancel). States equal up to the ids of types and parts are one state (as for the other
moves).
"""

import math
from typing import NamedTuple

import numpy as np

from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_retype as R

MAX_GROUP = 8  # most instances that one move sheds or absorbs


class _Shed(NamedTuple):
    """The shed's choices: type a, the groups [(s, j, D)] in J's order (``_groups``), the target type b (an id
    of the start state; an id it lacks, or NEW, makes a new type)."""

    a: int
    groups: list
    b: int


def _objects(inst) -> frozenset:
    return frozenset(i for _, i in inst.parts)


def _position(state, s, objects) -> int:
    """Position of the instance of scene s owning exactly ``objects`` (non-empty)."""
    return next(j for j, inst in enumerate(state.scenes[s].instances) if _objects(inst) == objects)


def _groups(problem, state, a, k):
    """J and the D's of part k of type a: [(s, j, D)] in (scene, position) order, or None when a D is not a
    proper subset holding its seed, or J is larger than ``MAX_GROUP``."""
    out = []
    for s, sc in enumerate(state.scenes):
        for j, inst in enumerate(sc.instances):
            if inst.type != a:
                continue
            seed = dict(inst.parts).get(k)
            if seed is None:
                continue
            d = R.shed_set(problem, s, inst, seed)
            if seed not in d or len(d) == len(inst.parts):
                return None
            out.append((s, j, d))
    return out if len(out) <= MAX_GROUP else None


def _log_part_choice(problem, state, a, groups) -> float:
    """log(h / P_a): the parts of type a whose J and D's are ``groups``. A part whose holders (J) differ from
    those of ``groups`` cannot give them, so only the parts held by exactly those instances are compared in
    full (their D's)."""
    parts = state.types[a].parts
    holders: dict = {k: [] for k in parts}  # part -> the (scene, position) of the instances of a holding it
    for s, sc in enumerate(state.scenes):
        for j, inst in enumerate(sc.instances):
            if inst.type == a:
                for k, _ in inst.parts:
                    holders[k].append((s, j))
    j_of_groups = [(s, j) for s, j, _ in groups]
    h = sum(holders[k] == j_of_groups and _groups(problem, state, a, k) == groups for k in parts)
    return math.log(h / len(parts)) if h else -math.inf


def _eligible(state, a, b) -> list:
    """E: (s, j) of the instances of b owning objects in scenes holding an instance of a owning objects."""
    out = []
    for s, sc in enumerate(state.scenes):
        if any(inst.type == a and inst.parts for inst in sc.instances):
            out.extend((s, j) for j, inst in enumerate(sc.instances) if inst.type == b and inst.parts)
    return out


def _log_size(m: int, n_max: int) -> float:
    """log P(m), P uniform on 1..n_max (large groups, e.g. a clutter part held by many covers, stay likely)."""
    return -math.log(n_max) if 1 <= m <= n_max else -math.inf


def _shed_path(problem, state, shed: _Shed, rng=None, target=None):
    """Step (3) of the shed from S = ``state``: returns (S', log q of the C's). Samples (rng), or
    scores ``target`` = {(scene, objects D): (the C instance owning them in S', its position there)}, S' then
    rebuilt in the target's order."""
    cur = R.without(problem, state, shed.groups)  # S0: every D released, holders kept in place
    b, log_q = shed.b, 0.0
    fresh = b not in cur.types  # then every part of b is created anew, and ids of ``target`` mean nothing here
    ids = {}  # part ids of b in ``target`` -> ids in the state being built
    for s, _, d in shed.groups:
        objects = sorted(d)
        if rng is not None:
            inst, lq = R.typed_as(problem, cur, s, objects, b, rng=rng)
            pos = int(rng.integers(len(cur.scenes[s].instances) + 1))
        else:
            c = target[s, d][0]
            parts = {i: ids.get(k, k if not fresh and k in cur.types[b].parts else I.NEW) for k, i in c.parts}
            inst, lq = R.typed_as(problem, cur, s, objects, b if b in cur.types else I.NEW,
                                   target=(None, parts, c.pose))
            pos = len(cur.scenes[s].instances)
        log_q += lq
        edit = I.Edit(problem, cur)
        placed = edit.attach(s, inst, pos)
        cur = edit.finish()
        if target is not None:
            ids.update((k, k2) for (k, _), (k2, _) in zip(sorted(c.parts, key=lambda p: p[1]),
                                                          sorted(placed.parts, key=lambda p: p[1])))
        b = placed.type
    if target is not None:
        cur = _in_target_order(cur, shed.groups, target)
    return cur, log_q


def _in_target_order(state, groups, target):
    """``state`` (the C's of ``groups`` last in their scenes, in J's order) with each C moved to its position
    in ``target`` (the others keep their order; the joint does not depend on it)."""
    scenes = list(state.scenes)
    for s in {s for s, _, _ in groups}:
        mine = [(target[s, d][1], d) for s2, _, d in groups if s2 == s]
        insts = list(scenes[s].instances)
        tail = insts[len(insts) - len(mine):]  # the C's, in J's order
        insts = insts[: len(insts) - len(mine)]
        by_objects = {_objects(inst): inst for inst in tail}
        for pos, d in sorted(mine):
            insts.insert(pos, by_objects[d])
        scenes[s] = scenes[s]._replace(instances=tuple(insts))
    return state._replace(scenes=tuple(scenes))


def _absorb_path(problem, state, a, pairs, rng=None, target=None):
    """Step (3) of the absorb from S' = ``state``: pairs [(s, objects of c, objects of a)] in order; returns (S,
    log q). Samples (rng), or scores ``target`` = {(scene, object): its part id in S} (ids absent from the state
    being built, or created by an earlier absorb of this move, are followed)."""
    cur, log_q, ids = state, 0.0, {}
    for s, c_obj, a_obj in pairs:
        _, cur = I.detached(problem, cur, s, _position(cur, s, c_obj))
        ja = _position(cur, s, a_obj)
        objects = sorted(c_obj)
        if target is not None:
            parts_a = cur.types[a].parts
            want = {o: ids.get(target[s, o], target[s, o] if target[s, o] in parts_a else I.NEW) for o in objects}
            joined, lq = R.absorb_objects(problem, cur, s, ja, objects, target=want)
        else:
            joined, lq = R.absorb_objects(problem, cur, s, ja, objects, rng=rng)
        log_q += lq
        inst = cur.scenes[s].instances[ja]
        edit = I.Edit(problem, cur)
        edit.detach(s, ja)
        placed = edit.attach(s, inst._replace(parts=inst.parts + tuple((k, o) for o, k in joined.items())), ja)
        cur = edit.finish()
        if target is not None:
            ids.update((target[s, o], k) for k, o in placed.parts if o in c_obj)
    return cur, log_q


def _log_pairs(state, a, b, pairs) -> float:
    """log q of absorb steps (1)-(2) choosing ``pairs`` [(s, objects of c, objects of a)] on S' = ``state``."""
    types = len(state.types)
    e = _eligible(state, a, b)
    n_max = min(MAX_GROUP, len(e))
    log_q = -math.log(types) - math.log(types - 1) + _log_size(len(pairs), n_max)
    log_q -= math.lgamma(len(e) + 1) - math.lgamma(len(pairs) + 1) - math.lgamma(len(e) - len(pairs) + 1)
    taken: set = set()
    for s, _, a_obj in pairs:
        avail = [inst for inst in state.scenes[s].instances
                 if inst.type == a and inst.parts and (s, _objects(inst)) not in taken]
        log_q -= math.log(len(avail))
        taken.add((s, a_obj))
    return log_q


def _pairs_in_order(state, pairs) -> list:
    """``pairs`` sorted as the absorb takes them: by the position of c in E ((scene, position) order)."""
    return sorted(pairs, key=lambda p: (p[0], _position(state, p[0], p[1])))


def propose_group_shed(rng, problem: I.Problem, state: I.State):
    """The collective shed (see the module docstring); (S', log r) or None."""
    types = sorted(state.types)
    if not types:
        return None
    a = types[int(rng.integers(len(types)))]
    parts = sorted(state.types[a].parts)
    if not parts:
        return None
    groups = _groups(problem, state, a, parts[int(rng.integers(len(parts)))])
    if not groups:
        return None
    others = [t for t in types if t != a] + [I.NEW]
    return _shed_move(problem, state, _Shed(a, groups, others[int(rng.integers(len(others)))]), rng=rng)


def _shed_move(problem, state, shed: _Shed, rng=None, target=None):
    """Shed step (3) and the ratio, for the choices of steps (1)-(2); samples the C's (rng) or takes them from
    ``target`` (as ``_shed_path``)."""
    a, groups = shed.a, shed.groups
    new, log_fwd = _shed_path(problem, state, shed, rng=rng, target=target)
    log_fwd += -2 * math.log(len(state.types)) + _log_part_choice(problem, state, a, groups)
    b = next(inst.type for inst in new.scenes[groups[0][0]].instances if _objects(inst) == groups[0][2])
    pairs = _pairs_in_order(new, [(s, d, _objects(state.scenes[s].instances[j]) - d) for s, j, d in groups])
    parts_in_s = {(s, i): k for s, j, _ in groups for k, i in state.scenes[s].instances[j].parts}
    _, log_abs = _absorb_path(problem, new, a, pairs, target=parts_in_s)
    return new, _log_pairs(new, a, b, pairs) + log_abs - log_fwd


def propose_group_absorb(rng, problem: I.Problem, state: I.State):
    """The collective absorb, reverse of ``propose_group_shed``; (S, log r) or None."""
    types = sorted(state.types)
    if len(types) < 2:
        return None
    a = types[int(rng.integers(len(types)))]
    others = [t for t in types if t != a]
    b = others[int(rng.integers(len(others)))]
    e = _eligible(state, a, b)
    n_max = min(MAX_GROUP, len(e))
    if n_max == 0:
        return None
    m = int(rng.integers(1, n_max + 1))  # ``_log_size``
    chosen = sorted(rng.choice(len(e), size=m, replace=False))
    pairs, taken = [], set()
    for idx in chosen:
        s, jc = e[idx]
        avail = [inst for inst in state.scenes[s].instances
                 if inst.type == a and inst.parts and (s, _objects(inst)) not in taken]
        if not avail:
            return None
        a_obj = _objects(avail[int(rng.integers(len(avail)))])
        taken.add((s, a_obj))
        pairs.append((s, _objects(state.scenes[s].instances[jc]), a_obj))
    return _absorb_move(problem, state, a, b, pairs, rng=rng)


def _absorb_move(problem, state, a, b, pairs, rng=None, target=None):
    """Absorb step (3) and the ratio, for the choices (a, b, pairs) of steps (1)-(2); samples the parts (rng)
    or takes them from ``target`` (as ``_absorb_path``)."""
    new, log_abs = _absorb_path(problem, state, a, pairs, rng=rng, target=target)
    log_rev = _log_pairs(state, a, b, pairs) + log_abs
    groups = sorted((s, _position(new, s, a_obj | c_obj), c_obj) for s, c_obj, a_obj in pairs)
    log_choice = _log_part_choice(problem, new, a, groups)
    if not np.isfinite(log_choice):
        return None  # the shed could not propose this state back
    c_of = {(s, c_obj): (state.scenes[s].instances[_position(state, s, c_obj)], _position(state, s, c_obj))
            for s, c_obj, _ in pairs}
    _, log_fwd = _shed_path(problem, new, _Shed(a, groups, b), target=c_of)
    log_fwd += -2 * math.log(len(new.types)) + log_choice
    return new, log_fwd - log_rev
