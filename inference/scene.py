"""The exact Metropolis-Hastings sampler of thesis Sec. 5.1.2 for the scene model of models/scene.py.

State: per scene the instances (pose, type, part -> object) and the noise objects; per type the instance count
and, per part, the sufficient statistics (n, sum u, sum u u^T, label counts) of the relative positions of its
objects with their cached log marginal. The state is immutable: a move builds the next state with an ``Edit``
that copies only the scenes, types and parts it touches and updates the joint incrementally, so a move costs
work proportional to the objects it touches.

Moves (each a proposal returning (new state, log proposal ratio), all fed to ``accept``):
death / birth (5.17), switch (5.18), shift (5.19), association with an existing part (Gibbs, 5.20) and with new
parts (MH +/-, 5.21). The birth proposal q_b (Sec. 5.1.2.7) mixes a uniform mode, the object mode and the
matching mode (5.22) for pose and type, then offers the scene's noise objects to the new instance in order of
distance to its proposed centre (a deterministic order, so q_b is evaluated exactly: the mixture over modes,
chosen objects and part pairs is summed in closed form).
"""

import dataclasses
import functools
import math
import multiprocessing
import os
import signal
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import NamedTuple

import numpy as np
from scipy.special import i0e

from spatialzoo import enable_x64, runs_in_x64
from spatialzoo.config import WORKERS, check_values
from spatialzoo.data.scene import SceneData
from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference.runner import Draws, numpy_seeds, run_blocks
from spatialzoo.models import scene as M
from spatialzoo.numeric import wrap_angle

NEW = -1  # a proposed instance's type (or part) that does not exist yet
MOVES = ("birth", "death", "switch", "shift", "assoc_existing", "assoc_new", "pose", "merge", "split", "type_frame",
         "part_merge", "part_split", "cover_split", "cover_merge", "retype", "shed", "absorb",
         "detach", "attach", "single_birth", "single_death", "group_shed", "group_absorb", "divide", "unite",
         "single_scale", "single_type_birth", "single_type_death", "part_params")


class Instance(NamedTuple):
    pose: tuple  # (cx, cy, theta)
    type: int
    parts: tuple  # ((part id, object index), ...)


class SceneState(NamedTuple):
    instances: tuple
    noise: frozenset
    log_factor: float


class Part(NamedTuple):
    n: int
    sx: np.ndarray
    sxx: np.ndarray
    counts: np.ndarray
    log_ml: float


class TypeState(NamedTuple):
    n_instances: int
    parts: dict  # part id -> Part (never mutated)
    next_part: int
    log_term: float
    arrays: dict  # cache of functions of the parts, filled on demand (``type_arrays``, ``_match_rows``, scene_retype)


class State(NamedTuple):
    scenes: tuple
    types: dict  # type id -> TypeState (never mutated)
    next_type: int
    crp: float
    log_joint: float


class Problem(NamedTuple):
    """The data as the sampler uses it, with the config and the scenes the sampler may change."""

    data: SceneData
    config: M.SceneConfig
    movable: tuple
    off_table: tuple  # per scene, the objects outside the table (never noise: its density is zero there)

    @property
    def n_labels(self) -> int:
        return len(self.data.labels)


def make_problem(data: SceneData, config: M.SceneConfig, movable=None) -> Problem:
    movable = tuple(range(len(data.scenes))) if movable is None else tuple(movable)
    off = tuple(frozenset(np.flatnonzero(np.any(np.abs(sc.xy) > np.array([sc.width, sc.depth]) / 2, axis=1)).tolist())
                for sc in data.scenes)
    return Problem(data, config, movable, off)


# --- building states ------------------------------------------------------------------------------------------

def nw_args(config: M.SceneConfig) -> tuple:
    """The kernels' prior argument: (kappa0, nu0, t0, beta, the NW gamma table of models/scene.py), made once per
    config object (remembered by identity: hashing the config would cost more than building the tuple)."""
    held = _NW_ARGS.get(id(config))
    if held is None or held[0] is not config:
        if len(_NW_ARGS) >= _NW_ARGS_HELD:
            _NW_ARGS.clear()  # a run uses a few configs (``NoiseAnnealing`` makes one a sweep while it cools)
        v0 = float(config.nw_nu0)
        held = _NW_ARGS[id(config)] = (config, (float(config.nw_kappa0), v0, float(config.nw_t0),
                                                float(config.label_beta), M.nw_gamma_table(v0)))
    return held[1]


_NW_ARGS: dict = {}  # id(config) -> (config, nw_args); the config is kept so that its id is not reused
_NW_ARGS_HELD = 256


def _part_log_ml(n, sx, sxx, counts, config) -> float:
    """log NW marginal (5.15) plus log Dirichlet-multinomial marginal (5.16) of one part's statistics."""
    return K.part_log_ml(float(n), np.asarray(sx, dtype=float), np.asarray(sxx, dtype=float),
                         np.asarray(counts, dtype=float), nw_args(config))


def _scene_factor(problem: Problem, s: int, instances, noise) -> float:
    """The scene's factor of the joint; -inf when a pose or a noise object lies off the table (zero prior)."""
    scene = problem.data.scenes[s]
    if any(not M.pose_on_table(inst.pose, scene) for inst in instances):
        return -math.inf
    off = problem.off_table[s]
    if off and not off.isdisjoint(noise):
        return -math.inf
    cfg = problem.config
    return _scene_counts_factor(len(noise), len(instances), scene.area, problem.n_labels, scene.n_objects,
                                cfg.alpha_eps, cfg.alpha_c)


@functools.lru_cache(maxsize=1 << 16)
def _scene_counts_factor(n_eps, n_m, area, n_labels, n_objects, alpha_eps, alpha_c) -> float:
    """The scene factor (5.10, ``models.scene.scene_log_factor``) of a scene with these counts, less
    log n_objects! (its poses on the table), remembered."""
    return M.scene_log_factor(n_eps, n_m, area, n_labels, alpha_eps, alpha_c) - math.lgamma(n_objects + 1)


@functools.lru_cache(maxsize=1 << 16)
def _ibp_term(n_instances: int, part_counts: tuple, alpha_p: float, c_p: float) -> float:
    """``models.scene.ibp_structure_term``, remembered: most moves leave a type's counts as they were."""
    return M.ibp_structure_term(n_instances, part_counts, alpha_p, c_p)


@functools.lru_cache(maxsize=1 << 16)
def _crp_term(type_sizes: tuple, alpha_t: float) -> float:
    """``models.scene.crp_term``, remembered."""
    return M.crp_term(type_sizes, alpha_t)


class Edit:
    """Copy-on-write builder of the next state."""

    def __init__(self, problem: Problem, state: State):
        self.p, self.state = problem, state
        self.scenes: dict[int, tuple[list, set]] = {}
        self.types: dict[int, list] = {}  # id -> [n_instances, parts dict copy, next_part]
        self.touched_parts: set = set()
        self.next_type = state.next_type

    def scene_entry(self, s):
        """The edited [instances list, noise set] of scene s (copied from the state on first use)."""
        if s not in self.scenes:
            sc = self.state.scenes[s]
            self.scenes[s] = (list(sc.instances), set(sc.noise))
        return self.scenes[s]

    def type_entry(self, t):
        """The edited [n_instances, parts dict, next part id] of type t (copied, or new, on first use)."""
        if t not in self.types:
            if t in self.state.types:
                ts = self.state.types[t]
                self.types[t] = [ts.n_instances, dict(ts.parts), ts.next_part]
            else:
                self.types[t] = [0, {}, 0]
        return self.types[t]

    def _part_update(self, t, k, u, label, sign):
        parts = self.type_entry(t)[1]
        old = parts.get(k)
        if old is None:
            n, sx, sxx = 0, np.zeros(2), np.zeros((2, 2))
            counts = np.zeros(self.p.n_labels)
        else:
            n, sx, sxx, counts = old.n, old.sx, old.sxx, old.counts
        parts[k] = Part(n + sign, *K.stats_add(sx, sxx, counts, u, label, sign), 0.0)
        self.touched_parts.add((t, k))

    def _objects(self, s, inst, sign):
        """Add (sign 1) or remove (-1) the relative positions of ``inst``'s objects to / from its parts, taking
        them from / giving them to the scene's noise."""
        if not inst.parts:
            return
        scene = self.p.data.scenes[s]
        idx = [i for _, i in inst.parts]
        u = K.cover_frame(scene.xy[idx], *inst.pose)  # ``M.to_cover_frame``
        noise = self.scene_entry(s)[1]
        for (k, i), row in zip(inst.parts, u):
            self._part_update(inst.type, k, row, scene.labels[i], sign)
            if sign > 0:
                noise.remove(i)
            else:
                noise.add(i)

    def detach(self, s, j) -> Instance:
        insts, _ = self.scene_entry(s)
        inst = insts.pop(j)
        self._objects(s, inst, -1)
        self.type_entry(inst.type)[0] -= 1
        return inst

    def attach(self, s, inst: Instance, position: int) -> Instance:
        """Insert ``inst``; a type of NEW gets a fresh id and part ids of NEW fresh part ids."""
        t = inst.type
        if t == NEW:
            t = self.next_type
            self.next_type += 1
        ty = self.type_entry(t)
        parts = []
        for k, i in inst.parts:
            if k == NEW:
                k = ty[2]
                ty[2] += 1
            parts.append((k, i))
        inst = Instance(tuple(inst.pose), t, tuple(parts))
        self._objects(s, inst, +1)
        ty[0] += 1
        self.scene_entry(s)[0].insert(position, inst)
        return inst

    def replace(self, s, j, inst: Instance) -> Instance:
        """Replace instance j of scene s by ``inst`` at the same position (``detach`` then ``attach``). When only
        the pose changes, each object's statistics move in one step (``_scene_kernels.stats_move``, the same
        arithmetic as removing and adding it) and the label counts stay."""
        old = self.scene_entry(s)[0][j]
        if inst.type != old.type or inst.parts != old.parts or not old.parts:
            self.detach(s, j)
            return self.attach(s, inst, j)
        inst = Instance(tuple(inst.pose), inst.type, inst.parts)
        xy = self.p.data.scenes[s].xy[[i for _, i in old.parts]]
        u_old, u_new = K.cover_frame(xy, *old.pose), K.cover_frame(xy, *inst.pose)
        parts = self.type_entry(old.type)[1]
        for (k, _), a, b in zip(old.parts, u_old, u_new):
            q = parts[k]
            parts[k] = Part(q.n, *K.stats_move(q.sx, q.sxx, a, b), q.counts, 0.0)
            self.touched_parts.add((old.type, k))
        self.scene_entry(s)[0][j] = inst
        return inst

    def finish(self) -> State:
        old = self.state
        scenes = list(old.scenes)
        for s, (insts, noise) in self.scenes.items():
            factor = _scene_factor(self.p, s, insts, noise)
            scenes[s] = SceneState(tuple(insts), frozenset(noise), factor)
        types = dict(old.types)
        cfg = self.p.config
        nw = nw_args(cfg)
        for t, (n_inst, parts, next_part) in self.types.items():
            for tt, k in self.touched_parts:
                if tt == t:
                    part = parts[k]
                    if part.n == 0:
                        del parts[k]
                    else:  # ``_part_log_ml`` on statistics that are float arrays already (``_part_update``)
                        log_ml = K.part_log_ml(float(part.n), part.sx, part.sxx, part.counts, nw)
                        parts[k] = Part(part.n, part.sx, part.sxx, part.counts, log_ml)
            if n_inst == 0:
                types.pop(t, None)
                continue
            types[t] = TypeState(n_inst, parts, next_part, type_log_term(cfg, n_inst, parts), {})
        crp = _crp_term(tuple([ts.n_instances for ts in types.values()]), cfg.alpha_t) if self.types else old.crp
        return State(tuple(scenes), types, self.next_type, crp, _total(scenes, types, crp))


def _total(scenes, types: dict, crp: float) -> float:
    """The log joint of a state: its scene factors, type terms and CRP term, summed exactly."""
    return math.fsum([sc.log_factor for sc in scenes] + [ts.log_term for ts in types.values()] + [crp])


def type_log_term(config: M.SceneConfig, n_instances: int, parts: dict) -> float:
    """A type's factor of the joint: its IBP structure term (5.13, 5.14) plus its parts' log marginals."""
    term = _ibp_term(n_instances, tuple([q.n for q in parts.values()]), config.alpha_p, config.c_p)
    return term + sum(q.log_ml for q in parts.values())


def part_with_stats(problem: Problem, n: int, sx, sxx, counts) -> Part:
    """A part of these statistics with its log marginal (5.15, 5.16)."""
    return Part(n, sx, sxx, counts, _part_log_ml(n, sx, sxx, counts, problem.config))


class Deferred:
    """A proposed state known by its log joint alone, built (``state()``, once) only when ``accept`` takes it:
    for the type and part merge / split moves and the type frame (``scene_merge``), whose log joint follows from
    the part statistics in closed form while building the state re-types every instance they move."""

    __slots__ = ("_build", "_state", "log_joint")

    def __init__(self, log_joint: float, build: Callable[[], State]):
        self.log_joint, self._build, self._state = log_joint, build, None

    def state(self) -> State:
        if self._state is None:
            self._state = self._build()
        return self._state


def empty_state(problem: Problem) -> State:
    """The starting state of Sec. 5.1.2: every object assigned to its scene's noise process."""
    scenes = tuple(SceneState((), frozenset(range(sc.n_objects)), _scene_factor(problem, s, (), range(sc.n_objects)))
                   for s, sc in enumerate(problem.data.scenes))
    return State(scenes, {}, 0, 0.0, math.fsum(sc.log_factor for sc in scenes))


def state_from_structure(problem: Problem, structure) -> State:
    """Build a state (statistics and cached terms) from the plain structure format of models/scene.py."""
    state = empty_state(problem)
    edit = Edit(problem, state)
    names: dict = {}
    part_names: dict = {}  # type id -> {part key -> part id}
    for s, sc in enumerate(structure):
        for inst in sc:
            t = names.setdefault(inst["type"], len(names))
            own = part_names.setdefault(t, {})
            parts = tuple((own.setdefault(k, len(own)), int(i)) for k, i in inst["parts"].items())
            edit.type_entry(t)[2] = len(own)
            edit.attach(s, Instance(tuple(float(v) for v in inst["pose"]), t, parts), len(edit.scene_entry(s)[0]))
    edit.next_type = len(names)
    return edit.finish()


def structure_of(state: State) -> list:
    """The plain structure (JSON-able) of a state: per scene [{"pose", "type", "parts"}]."""
    return [[{"pose": [float(v) for v in inst.pose], "type": int(inst.type),
              "parts": {int(k): int(i) for k, i in inst.parts}} for inst in sc.instances] for sc in state.scenes]


# --- predictive pieces --------------------------------------------------------------------------------------

def _stack_parts(problem: Problem, parts: dict) -> tuple:
    """(ids, n, sx, sxx, counts) of a type's parts, stacked (part = leading axis)."""
    if not parts:
        return [], np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, problem.n_labels))
    ids = list(parts)
    qs = [parts[k] for k in ids]
    return (ids, np.array([q.n for q in qs], dtype=float), np.array([q.sx for q in qs]),
            np.array([q.sxx for q in qs]), np.array([q.counts for q in qs], dtype=float))


def type_arrays(problem: Problem, ts: TypeState | None):
    """``_stack_parts`` of a type (none: no parts), computed once per TypeState."""
    if ts is None:
        return _stack_parts(problem, {})
    if "stack" not in ts.arrays:
        ts.arrays["stack"] = _stack_parts(problem, ts.parts)
    return ts.arrays["stack"]


def _match_rows(problem: Problem, t, ts: TypeState) -> np.ndarray:
    """``K.match``'s rows of type t: (t, part id, n, sx, counts) per part, computed once per TypeState."""
    if "match" not in ts.arrays:
        ids, n, sx, _, counts = type_arrays(problem, ts)
        ts.arrays["match"] = np.column_stack([np.full(len(ids), t), ids, n, sx, counts]).astype(float)
    return ts.arrays["match"]


def log_pred(problem: Problem, u, labels, n, sx, sxx, counts):
    """log p(u_o, omega_o | part) for objects o (rows) and parts (columns): (5.15) x (5.16)."""
    u, n, sx, sxx, counts = (np.asarray(a, dtype=float) for a in (u, n, sx, sxx, counts))
    return K.log_pred(u.reshape(-1, 2), np.asarray(labels, dtype=np.int64).reshape(-1), n, sx, sxx, counts,
                      nw_args(problem.config))


def log_pred_new(problem: Problem, u):
    """log p(u_o, omega_o | a new part) (5.15, labels uniform)."""
    u = np.asarray(u, dtype=float).reshape(-1, 2)
    return K.log_pred_new(u, nw_args(problem.config)) - math.log(problem.n_labels)


def _log_noise_weight(problem: Problem, s: int) -> float:
    """log of p(n_eps) / p(n_eps - 1) = log(alpha_eps / (L |A_s|)) (5.10)."""
    return math.log(problem.config.alpha_eps / (problem.n_labels * problem.data.scenes[s].area))


def logsumexp(x) -> float:
    """log sum exp over all entries (compiled); -inf when empty."""
    return K.logsumexp(np.asarray(x, dtype=float).ravel())


def categorical(rng, logw) -> int:
    """Index drawn with probabilities proportional to exp(logw)."""
    return K.categorical(np.asarray(logw, dtype=float).ravel(), rng.random())


@functools.lru_cache(maxsize=64)
def _log_vonmises_norm(kappa: float) -> float:
    return math.log(2 * math.pi * i0e(kappa))


def log_vonmises(x, mu, kappa):
    return kappa * (np.cos(x - mu) - 1.0) - _log_vonmises_norm(float(kappa))


# --- the birth proposal q_b (Sec. 5.1.2.7) ------------------------------------------------------------------

class _BirthContext(NamedTuple):
    noise: np.ndarray  # noise object indices (sorted)
    mode_logw: dict  # mode -> log weight (normalised over the available modes)
    crp_log: dict  # type id or NEW -> log CRP predictive (5.12)
    match: tuple | None  # (pair type ids (Q,), part ids a, b (Q,), logpm (E, Q), centres (E, Q, 2), thetas (E, Q))


def _birth_context(problem: Problem, state: State, s: int) -> _BirthContext:
    cfg = problem.config
    scene = problem.data.scenes[s]
    noise = np.array(sorted(state.scenes[s].noise), dtype=np.int64)
    total = sum(ts.n_instances for ts in state.types.values())
    crp_log = {t: math.log(ts.n_instances / (cfg.alpha_t + total)) for t, ts in state.types.items()}
    crp_log[NEW] = math.log(cfg.alpha_t / (cfg.alpha_t + total))
    weights = {"uniform": cfg.birth_w_uniform}
    if len(noise) >= 1:
        weights["object"] = cfg.birth_w_object
    match = None
    rows = [_match_rows(problem, t, ts) for t, ts in state.types.items() if len(ts.parts) >= 2] \
        if len(noise) >= 2 else []
    if rows:  # the matching mode (5.22) over the ordered part pairs of each type
        match = K.match(scene.xy[noise], scene.labels[noise], np.concatenate(rows), float(cfg.nw_kappa0),
                        float(cfg.label_beta), float(cfg.match_sigma))
        weights["match"] = cfg.birth_w_match
    z = sum(weights.values())
    return _BirthContext(noise, {k: math.log(v / z) for k, v in weights.items()}, crp_log, match)


def _pose_type_log_q(problem: Problem, s: int, ctx: _BirthContext, pose, t) -> float:
    """log q(T, t) of the birth proposal, summed over its modes, chosen objects and part pairs (5.22)."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    terms = []
    if t in ctx.crp_log and M.pose_on_table(pose, scene):
        terms.append(ctx.mode_logw["uniform"] + ctx.crp_log[t] - math.log(scene.area * 2 * math.pi))
    cx, cy, th = map(float, pose)
    if "object" in ctx.mode_logw and t in ctx.crp_log:
        var = cfg.birth_object_sd**2
        lse = K.object_log_q(scene.xy[ctx.noise], cx, cy, var, math.log(2 * math.pi * var))
        terms.append(ctx.mode_logw["object"] + ctx.crp_log[t] - math.log(2 * math.pi) + lse
                     - math.log(len(ctx.noise)))
    if ctx.match is not None and t != NEW and t in ctx.match[0]:
        var, kappa = cfg.birth_match_sd**2, float(cfg.birth_match_kappa)
        pair_t, _, _, logpm, centre, theta = ctx.match
        lse = K.match_log_q(pair_t, logpm, centre, theta, t, cx, cy, th, var, math.log(2 * math.pi * var), kappa,
                            _log_vonmises_norm(kappa))
        terms.append(ctx.mode_logw["match"] + lse - math.log(len(ctx.noise)))
    return float(logsumexp(terms)) if terms else -math.inf


def _sample_pose_type(rng, problem: Problem, s: int, ctx: _BirthContext):
    cfg = problem.config
    scene = problem.data.scenes[s]
    modes = list(ctx.mode_logw)
    mode = modes[categorical(rng, [ctx.mode_logw[m] for m in modes])]
    keys = list(ctx.crp_log)
    if mode == "uniform":
        t = keys[categorical(rng, list(ctx.crp_log.values()))]
        pose = (rng.uniform(-scene.width / 2, scene.width / 2), rng.uniform(-scene.depth / 2, scene.depth / 2),
                rng.uniform(-math.pi, math.pi))
    elif mode == "object":
        t = keys[categorical(rng, list(ctx.crp_log.values()))]
        c = scene.xy[ctx.noise[rng.integers(len(ctx.noise))]] + rng.normal(0, cfg.birth_object_sd, 2)
        pose = (c[0], c[1], rng.uniform(-math.pi, math.pi))
    else:
        pair_t, _, _, logpm, centre, theta = ctx.match
        e = rng.integers(len(ctx.noise))
        q = categorical(rng, logpm[e])
        t = int(pair_t[q])
        c = centre[e, q] + rng.normal(0, cfg.birth_match_sd, 2)
        pose = (c[0], c[1], wrap_angle(rng.vonmises(theta[e, q], cfg.birth_match_kappa)))
    return tuple(float(v) for v in pose), t


def _associations(problem: Problem, state: State, s: int, ctx: _BirthContext, pose, t, rng=None, target=None):
    """Offer the noise objects, nearest to the pose first, to (a) a free existing part of type t, (b) a new part,
    (c) the noise process. Samples (rng) or scores ``target`` (object -> part id, NEW, or absent = noise).
    Returns (parts tuple, log probability)."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    e = len(ctx.noise)
    if e == 0:
        return (), 0.0
    ts = state.types.get(t)
    ids, n, sx, sxx, counts = type_arrays(problem, ts)
    n_t = ts.n_instances if ts is not None else 0
    base, order = K.birth_table(scene.xy[ctx.noise], scene.labels[ctx.noise], *map(float, pose), n, sx, sxx, counts,
                                float(n_t), float(cfg.c_p), math.log(cfg.c_p * cfg.alpha_p / (n_t + cfg.c_p)),
                                math.log(problem.n_labels), _log_noise_weight(problem, s), nw_args(cfg))
    objs = ctx.noise[order].tolist()
    if rng is not None:
        r, fixed = rng.random(e), np.full(e, -1)  # the uniforms of the e draws in turn
    else:
        index = {k: a for a, k in enumerate(ids)} | {NEW: len(ids), None: len(ids) + 1}  # None: noise
        r, fixed = np.zeros(e), np.array([index[target.get(obj)] for obj in objs], dtype=np.int64)
    choices, log_q = K.assoc_walk(base, order, r, fixed)
    parts = [(ids[c] if c < len(ids) else NEW, obj) for c, obj in zip(choices.tolist(), objs) if c <= len(ids)]
    return tuple(parts), float(log_q)


def birth_sample(rng, problem: Problem, state: State, s: int, ctx: _BirthContext | None = None):
    """Draw a new instance C = (T, t, d) from q_b on ``state``: (Instance with NEW markers, log q_b(C)).
    ``ctx`` (``_birth_context`` of the same state and scene) may be passed to avoid recomputing it."""
    ctx = _birth_context(problem, state, s) if ctx is None else ctx
    pose, t = _sample_pose_type(rng, problem, s, ctx)
    parts, log_qd = _associations(problem, state, s, ctx, pose, t, rng=rng)
    return Instance(pose, t, parts), _pose_type_log_q(problem, s, ctx, pose, t) + log_qd


def birth_log_q(problem: Problem, state: State, s: int, inst: Instance, ctx: _BirthContext | None = None) -> float:
    """log q_b(C) of proposing ``inst`` from ``state`` (which must not contain it): parts and types of ``inst``
    absent from ``state`` count as new ones."""
    ctx = _birth_context(problem, state, s) if ctx is None else ctx
    t = inst.type if inst.type in state.types else NEW
    ts = state.types.get(t)
    target = {i: (k if ts is not None and k in ts.parts else NEW) for k, i in inst.parts}
    _, log_qd = _associations(problem, state, s, ctx, inst.pose, t, target=target)
    return _pose_type_log_q(problem, s, ctx, inst.pose, t) + log_qd


# --- the moves -------------------------------------------------------------------------------------------------

def propose_birth(rng, problem, state, s):
    """Birth (reverse of 5.17): log ratio = log q_d - log q_b, q_d = 1 / (n_m + 1)."""
    n_m = len(state.scenes[s].instances)
    inst, log_qb = birth_sample(rng, problem, state, s)
    edit = Edit(problem, state)
    edit.attach(s, inst, int(rng.integers(n_m + 1)))
    return edit.finish(), -math.log(n_m + 1) - log_qb


def propose_death(rng, problem, state, s, j=None):
    """Death (5.17): remove instance j (uniformly chosen unless given); log ratio = log q_b(C_j) - log(1 / n_m)."""
    n_m = len(state.scenes[s].instances)
    if n_m == 0:
        return None
    edit = Edit(problem, state)
    inst = edit.detach(s, int(rng.integers(n_m)) if j is None else j)
    new = edit.finish()
    return new, birth_log_q(problem, new, s, inst) + math.log(n_m)


def detached(problem, state, s, j):
    """(instance j of scene s, the state without it)."""
    edit = Edit(problem, state)
    inst = edit.detach(s, j)
    return inst, edit.finish()


def attached(problem, state, s, inst, j):
    """The state with ``inst`` inserted at position j of scene s (NEW markers get fresh ids)."""
    edit = Edit(problem, state)
    edit.attach(s, inst, j)
    return edit.finish()


def propose_cover_split(rng, problem, state, s, j=None):
    """Replace instance j (uniform unless given) by two fresh draws of q_b: C1 on the state without j, put at
    j's position, then C2 on that state, put last. Its reverse is ``propose_cover_merge`` of the instance at j
    with the last one. On ordered instance lists (the joint / n_m!, as birth and death treat them)

        log r = log p(new) - log p(old) - log(n_m + 1) + log q_b(C_j | S0) - log q_b(C1 | S0) - log q_b(C2 | S1),

    the choices of j (1 / n_m in both directions) cancelling. It splits an instance that covers two real
    covers, which single births and deaths cannot do without a deep valley in between."""
    n_m = len(state.scenes[s].instances)
    if n_m == 0:
        return None
    j = int(rng.integers(n_m)) if j is None else j
    old, s0 = detached(problem, state, s, j)
    c1, log_q1 = birth_sample(rng, problem, s0, s)
    s1 = attached(problem, s0, s, c1, j)
    c2, log_q2 = birth_sample(rng, problem, s1, s)
    new = attached(problem, s1, s, c2, n_m)
    return new, birth_log_q(problem, s0, s, old) - log_q1 - log_q2 - math.log(n_m + 1)


def propose_cover_merge(rng, problem, state, s, j=None):
    """Reverse of ``propose_cover_split``: replace the instance at j (uniform among all but the last unless
    given) and the last one by one draw C of q_b on the state without both, put at j;
    log r = log p(new) - log p(old) + log(n_m) + log q_b(C1 | S0) + log q_b(C2 | S1) - log q_b(C | S0)."""
    n_m = len(state.scenes[s].instances)
    if n_m < 2:
        return None
    j = int(rng.integers(n_m - 1)) if j is None else j
    c2, s1 = detached(problem, state, s, n_m - 1)
    c1, s0 = detached(problem, s1, s, j)
    inst, log_q = birth_sample(rng, problem, s0, s)
    new = attached(problem, s0, s, inst, j)
    return new, birth_log_q(problem, s0, s, c1) + birth_log_q(problem, s1, s, c2) - log_q + math.log(n_m)


def propose_switch(rng, problem, state, s, j=None):
    """Switch (5.18): replace instance j (uniformly chosen unless given) by a fresh draw of q_b on the state
    without j; the instance keeps its position, so the death and birth choices cancel."""
    n_m = len(state.scenes[s].instances)
    if n_m == 0:
        return None
    j = int(rng.integers(n_m)) if j is None else j
    edit = Edit(problem, state)
    old = edit.detach(s, j)
    mid = edit.finish()
    ctx = _birth_context(problem, mid, s)
    inst, log_q_new = birth_sample(rng, problem, mid, s, ctx)
    log_q_old = birth_log_q(problem, mid, s, old, ctx)
    edit = Edit(problem, mid)
    edit.attach(s, inst, j)
    return edit.finish(), log_q_old - log_q_new


def propose_shift(rng, problem, state, s, j):
    """Shift (5.19): Gaussian random walk on the pose (wrapped angle), symmetric."""
    cfg = problem.config
    inst = state.scenes[s].instances[j]
    c = np.asarray(inst.pose[:2]) + rng.normal(0, cfg.shift_sd_xy, 2)
    pose = (float(c[0]), float(c[1]), float(wrap_angle(inst.pose[2] + rng.normal(0, cfg.shift_sd_theta))))
    edit = Edit(problem, state)
    edit.replace(s, j, inst._replace(pose=pose))
    return edit.finish(), 0.0


def _association_weights(problem, state, s, j, k):
    """Gibbs weights (5.20) of part k of instance j: option 0 = inactive, then each free noise object."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    inst = state.scenes[s].instances[j]
    ts = state.types[inst.type]
    current = dict(inst.parts).get(k)
    part = ts.parts[k]
    n = part.n - (current is not None)
    free = sorted(state.scenes[s].noise | ({current} if current is not None else set()))
    others = ts.n_instances - 1
    logw = np.empty(len(free) + 1)
    logw[0] = 0.0
    if current is not None and current in problem.off_table[s]:
        logw[:] = -np.inf  # freeing an object that lies off the table has zero probability
        logw[1 + free.index(current)] = 0.0
        return [None] + free, logw, current
    if free:
        drop = free.index(current) if current is not None else -1  # the part's statistics without it
        lp = K.gibbs_pred(scene.xy[free], scene.labels[free], *map(float, inst.pose), drop, float(part.n), part.sx,
                          part.sxx, part.counts, nw_args(cfg))
        logw[1:] = -_log_noise_weight(problem, s) + math.log(n / (others - n + cfg.c_p)) + lp
    return [None] + free, logw, current


def propose_assoc_existing(rng, problem, state, s, j, k):
    """Association with existing part k (Gibbs, 5.20); the log ratio makes the MH acceptance exactly one."""
    options, logw, current = _association_weights(problem, state, s, j, k)
    choice = categorical(rng, logw)
    new_obj = options[choice]
    if new_obj == current:
        return state, 0.0
    inst = state.scenes[s].instances[j]
    parts = tuple((kk, i) for kk, i in inst.parts if kk != k) + (((k, new_obj),) if new_obj is not None else ())
    edit = Edit(problem, state)
    edit.detach(s, j)
    edit.attach(s, inst._replace(parts=parts), j)
    return edit.finish(), float(logw[options.index(current)] - logw[choice])


def _singleton_parts(state, s, j):
    inst = state.scenes[s].instances[j]
    ts = state.types[inst.type]
    return [(k, i) for k, i in inst.parts if ts.parts[k].n == 1]


def propose_assoc_new(rng, problem, state, s, j):
    """Association with new parts (5.21): +1 new part from a uniform noise object, or -1 of the n_+ parts only
    instance j uses; q_+ = 1 / n_eps, q_- = 1 / n_+."""
    inst = state.scenes[s].instances[j]
    noise = sorted(state.scenes[s].noise)
    single = _singleton_parts(state, s, j)
    if rng.random() < 0.5:
        if not noise:
            return None
        obj = noise[rng.integers(len(noise))]
        parts = inst.parts + ((NEW, obj),)
        log_q = -math.log(len(single) + 1) + math.log(len(noise))
    else:
        if not single:
            return None
        k, _ = single[rng.integers(len(single))]
        parts = tuple(p for p in inst.parts if p[0] != k)
        log_q = -math.log(len(noise) + 1) + math.log(len(single))
    edit = Edit(problem, state)
    edit.detach(s, j)
    edit.attach(s, inst._replace(parts=parts), j)
    return edit.finish(), log_q


def accept(rng, state: State, proposal) -> tuple[State, bool]:
    """The shared Metropolis-Hastings step: accept (new, log q ratio) with prob min(1, p(new)/p(old) q-ratio);
    a ``Deferred`` new state is built only when accepted."""
    if proposal is None:
        return state, False
    new, log_q = proposal
    if mh_accept(rng, new.log_joint - state.log_joint + log_q):
        return (new.state() if isinstance(new, Deferred) else new), True
    return state, False


def mh_accept(rng, log_a: float) -> bool:
    """The Metropolis-Hastings decision for log acceptance ratio ``log_a`` (no draw where it is not finite)."""
    return bool(np.isfinite(log_a) and math.log(rng.random() + 1e-300) < log_a)


MERGE_SPLIT_PER_INSTANCES = 10
SWITCH_FRACTION = 0.25  # of the instances get a switch (5.18) each sweep; every one gets a re-typing
# Tries of the clutter moves: single-object birth-or-death per scene and sweep, single-type birth-or-death per
# global round. Raised to 4 and 2, they showed no clear gain in how soon chains leave the clutter-as-covers state
# (``scripts/bench_scene_regimes.py``, README), so each runs once.
SINGLE_TRIES = 1
SINGLE_TYPE_TRIES = 1


def sweep(rng, problem: Problem, state: State, counts: dict | None = None, moves=MOVES) -> State:
    """One iteration of every move, each fed to ``accept``. Per movable scene: two birth-or-death moves (5.17),
    a cover split-or-merge, a divide-or-unite, ``SINGLE_TRIES`` single-object birth-or-death moves and a
    shed-or-absorb (``scene_retype``). Per instance: a switch (5.18) for a ``SWITCH_FRACTION`` of them, a data-driven
    re-typing (``scene_retype``), a shift (5.19), a Laplace pose proposal (``scene_pose``), the Gibbs
    association of every existing part (5.20) and a new-part +/- move (5.21). Then one blocked pose update of
    every instance of the movable scenes through explicit part parameters (``scene_part_params``). Then, only
    when every scene is movable (a parse holds scenes fixed), one type merge-or-split and one part
    merge-or-split, one part detach-or-attach and ``SINGLE_TYPE_TRIES`` single-type birth-or-death moves
    (``scene_singletons``) and one collective group shed-or-absorb (``scene_groups``) per
    ``MERGE_SPLIT_PER_INSTANCES`` instances (at least one; "merge" and "split" name one move, as do "part_merge"
    and "part_split", "detach" and "attach") and a frame move of every type (``scene_merge``) and a scale move
    of every single-object type (``scene_singletons``). ``counts`` accumulates [proposed, accepted] per move."""
    from spatialzoo.inference import (  # built on this module
        scene_groups,
        scene_merge,
        scene_part_params,
        scene_pose,
        scene_retype,
        scene_singletons,
    )

    counts = {} if counts is None else counts

    def run(name, proposal):
        nonlocal state
        if proposal is None:
            return
        state, ok = accept(rng, state, proposal)
        c = counts.setdefault(name, [0, 0])
        c[0] += 1
        c[1] += ok

    def either(first, propose_first, second, propose_second, *args):
        """One move of a pair, each with probability 1/2, proposed as propose(rng, problem, state, *args); no
        draw when neither is in ``moves`` (so that the other move sets keep their draws)."""
        if first in moves or second in moves:
            if rng.random() < 0.5:
                if first in moves:
                    run(first, propose_first(rng, problem, state, *args))
            elif second in moves:
                run(second, propose_second(rng, problem, state, *args))

    for s in problem.movable:
        for _ in range(2):
            if rng.random() < 0.5:
                if "birth" in moves:
                    run("birth", propose_birth(rng, problem, state, s))
            elif "death" in moves:
                run("death", propose_death(rng, problem, state, s))
        if rng.random() < 0.5:
            if "cover_split" in moves:
                run("cover_split", propose_cover_split(rng, problem, state, s))
        elif "cover_merge" in moves:
            run("cover_merge", propose_cover_merge(rng, problem, state, s))
        either("divide", scene_retype.propose_divide, "unite", scene_retype.propose_unite, s)
        for _ in range(SINGLE_TRIES):
            either("single_birth", scene_retype.propose_single_birth, "single_death",
                   scene_retype.propose_single_death, s)
        if rng.random() < 0.5:
            if "shed" in moves:
                run("shed", scene_retype.propose_shed(rng, problem, state, s))
        elif "absorb" in moves:
            run("absorb", scene_retype.propose_absorb(rng, problem, state, s))
        j = 0
        while j < len(state.scenes[s].instances):
            if "switch" in moves and rng.random() < SWITCH_FRACTION:
                run("switch", propose_switch(rng, problem, state, s, j))
            if "retype" in moves:
                run("retype", scene_retype.propose_retype(rng, problem, state, s, j))
            if "shift" in moves:
                run("shift", propose_shift(rng, problem, state, s, j))
            if "pose" in moves:
                run("pose", scene_pose.propose_pose(rng, problem, state, s, j))
            if "assoc_existing" in moves:
                t = state.scenes[s].instances[j].type
                for k in list(state.types[t].parts):
                    inst = state.scenes[s].instances[j]
                    ts = state.types[inst.type]
                    if k in ts.parts and ts.parts[k].n - (k in dict(inst.parts)) >= 1:
                        run("assoc_existing", propose_assoc_existing(rng, problem, state, s, j, k))
            if "assoc_new" in moves:
                run("assoc_new", propose_assoc_new(rng, problem, state, s, j))
            j += 1
    if "part_params" in moves:
        run("part_params", scene_part_params.propose_part_params(rng, problem, state))
    if len(problem.movable) < len(problem.data.scenes):
        return state  # the type-level moves would change the scenes held fixed
    n_global = max(1, sum(len(sc.instances) for sc in state.scenes) // MERGE_SPLIT_PER_INSTANCES)
    for _ in range(n_global):
        if "merge" in moves or "split" in moves:
            run(*scene_merge.propose_merge_split(rng, problem, state))
        if "part_merge" in moves or "part_split" in moves:
            run(*scene_merge.propose_part_merge_split(rng, problem, state))
        if "detach" in moves or "attach" in moves:
            run(*scene_singletons.propose_detach_attach(rng, problem, state))
        for _ in range(SINGLE_TYPE_TRIES):
            either("single_type_birth", scene_singletons.propose_single_type_birth,
                   "single_type_death", scene_singletons.propose_single_type_death)
        either("group_shed", scene_groups.propose_group_shed, "group_absorb", scene_groups.propose_group_absorb)
    if "type_frame" in moves:
        for t in sorted(state.types):
            run("type_frame", scene_merge.propose_type_frame(rng, problem, state, t))
    if "single_scale" in moves:
        for t in sorted(state.types):
            run("single_scale", scene_singletons.propose_scale(rng, problem, state, t))
    return state


# --- summaries of a state -----------------------------------------------------------------------------------

def summarize(state: State, problem: Problem) -> dict:
    """Per-draw variables: n_covers (scene), n_types, n_parts, log_joint, cover_of, part_of and type_of (object).

    cover_of: the instance's rank within its scene by its lowest object index (-1 for noise); part_of: a
    (type, part) id and type_of: the type id of the object's cover, both numbered by first appearance over the
    objects in file order (-1 for noise), so that they do not depend on the sampler's arbitrary labels."""
    objects = {"cover_of": [], "part_of": [], "type_of": []}
    keys: dict = {}
    type_keys: dict = {}
    for s, sc in enumerate(state.scenes):
        n = problem.data.scenes[s].n_objects
        cv, pt, ty = (np.full(n, -1, dtype=np.int64) for _ in range(3))
        ranked = sorted((inst for inst in sc.instances if inst.parts), key=lambda inst: min(i for _, i in inst.parts))
        lookup = {}
        for r, inst in enumerate(ranked):
            for k, i in inst.parts:
                cv[i] = r
                lookup[i] = (inst.type, k)
        for i in sorted(lookup):
            pt[i] = keys.setdefault(lookup[i], len(keys))
            ty[i] = type_keys.setdefault(lookup[i][0], len(type_keys))
        for name, values in zip(objects, (cv, pt, ty)):
            objects[name].append(values)
    return {
        "n_covers": np.array([len(sc.instances) for sc in state.scenes], dtype=np.int64),
        "n_types": len(state.types),
        "n_parts": sum(len(ts.parts) for ts in state.types.values()),
        "log_joint": state.log_joint,
        **{name: np.concatenate(v) if v else np.zeros(0, np.int64) for name, v in objects.items()},
    }


# --- chains ---------------------------------------------------------------------------------------------------

class SceneDraws(Draws):
    """A scene sampler's ``runner.Draws`` with read-only properties in the chapter's names: ``draws`` (the
    posterior: ``summarize``'s variables), ``final_states`` (last_state: each chain's final ``State``),
    ``sampling_seconds`` and ``interrupted`` (attrs)."""

    __slots__ = ()

    @property
    def draws(self) -> dict:
        return self.posterior

    @property
    def final_states(self) -> list:
        return self.last_state

    @property
    def sampling_seconds(self) -> float:
        return self.attrs["sampling_seconds"]

    @property
    def interrupted(self) -> bool:
        return bool(self.attrs["interrupted"])


class ChainResult(SceneDraws):
    """``run_chains``' result: posterior = ``summarize``'s variables, sample_stats = ``lp`` (the log joint) and
    per move ``proposed_<move>`` / ``accepted_<move>`` counts per draw, attrs = sampling_seconds,
    compile_seconds (0: nothing is compiled ahead) and interrupted, last_state = each chain's final ``State``,
    extra["kept"] = per chain ``keep(state, problem)`` of each kept draw (None without ``keep``)."""

    __slots__ = ()

    @property
    def counts(self) -> dict:
        """move -> (proposed (chain, draw), accepted (chain, draw))."""
        return {m: (self.sample_stats[f"proposed_{m}"], self.sample_stats[f"accepted_{m}"]) for m in MOVES}

    @property
    def kept(self) -> list | None:
        return self.extra.get("kept")


class NoiseAnnealing(NamedTuple):
    r"""A warm start of the chains from the all-noise state (not in the thesis; issue 10): for the first ``hot``
    sweeps the noise rate alpha_eps (5.6, 5.10) is raised to ``start``, then it falls geometrically to the
    config's value over ``cool`` sweeps,

        alpha_i = start                                                  (i < hot),
        alpha_i = start^(1 - f) alpha_eps^f,  f = (i - hot + 1) / cool   (hot <= i < hot + cool),

    so that the last cooling sweep and every later one target the model itself.

    Why: from the all-noise start, p(n_eps) = Pois(n_eps; alpha_eps) makes a table's tens of noise objects so
    improbable that any cover taking objects away is accepted, however far apart they lie. On tables of many
    covers (scripts/banquet_scene_generator.py) the first covers then span two or more place settings, and their
    types held the chains 300-500 nats below the truth through all the 600 sweeps measured. At a noise rate near
    a table's number of objects, covers form only where their parts explain objects well. Each sweep i is an
    exact MH sweep for the model at alpha_i; only the sweeps after the schedule (the kept draws of
    ``run_chains``, whose schedule ends within the first half of the warm-up) are read as posterior draws."""

    hot: int
    cool: int
    start: float

    @classmethod
    def for_warmup(cls, problem: Problem, warmup: int) -> "NoiseAnnealing | None":
        """``run_chains``' schedule: ``warmup // 4`` sweeps hot and as many cooling, from the mean number of
        objects per movable table (None where that is not above alpha_eps or the warm-up is under 4 sweeps)."""
        n = warmup // 4
        start = np.mean([problem.data.scenes[s].n_objects for s in problem.movable]) if problem.movable else 0.0
        return cls(n, n, float(start)) if n > 0 and start > problem.config.alpha_eps else None

    def alpha_at(self, i: int, alpha_eps: float) -> float:
        """The noise rate of sweep i (the config's ``alpha_eps`` before sweep 0 and after the schedule)."""
        if i < 0 or i >= self.hot + self.cool:
            return alpha_eps
        if i < self.hot:
            return self.start
        f = (i - self.hot + 1) / self.cool
        return alpha_eps if f >= 1 else math.exp((1 - f) * math.log(self.start) + f * math.log(alpha_eps))


def rescored(problem: Problem, state: State) -> State:
    """``state`` with its scene factors (the only terms that read alpha_eps or alpha_c) and its log joint
    recomputed for ``problem``'s config."""
    scenes = tuple(sc._replace(log_factor=_scene_factor(problem, s, sc.instances, sc.noise))
                   for s, sc in enumerate(state.scenes))
    return state._replace(scenes=scenes, log_joint=_total(scenes, state.types, state.crp))


def annealed(problem: Problem, state: State, i: int, anneal: NoiseAnnealing | None) -> tuple[Problem, State]:
    """(the problem of sweep i under ``anneal``, ``state`` scored for it), ``state`` being scored for sweep i - 1's
    problem (as a chain's state is between its sweeps)."""
    if anneal is None:
        return problem, state
    base = problem.config.alpha_eps
    now, before = anneal.alpha_at(i, base), anneal.alpha_at(i - 1, base)
    if now == base and before == base:
        return problem, state
    here = problem if now == base else problem._replace(config=dataclasses.replace(problem.config, alpha_eps=now))
    return here, (rescored(here, state) if now != before else state)


class _Chain(NamedTuple):
    """One chain between blocks: its generator and state."""

    rng: np.random.Generator
    state: State


def _sweeps(problem, chain: _Chain, first: int, n: int, keep_from: int, keep, anneal=None, on_sweep=None,
            stop=None) -> tuple:
    """Sweeps ``first`` .. ``first + n - 1`` of one chain (under ``anneal``, see ``annealed``) -> (chain,
    records): per sweep ``summarize``'s variables, the [proposed, accepted] counts of every move (MOVES order)
    and, from sweep ``keep_from`` of the block on, ``keep(state, problem)`` (None before, or without ``keep``).
    ``on_sweep(state)`` is called after each sweep; ``stop`` (an event) set ends the block early (its records
    are then discarded by the caller)."""
    rng, state = chain
    out, counts, kept = [], [], []
    for i in range(n):
        if stop is not None and stop.is_set():
            break
        c: dict = {}
        here, state = annealed(problem, state, first + i, anneal)
        state = sweep(rng, here, state, c)
        out.append(summarize(state, here))
        counts.append([c.get(m, [0, 0]) for m in MOVES])
        kept.append(keep(state, problem) if keep is not None and i >= keep_from else None)
        if on_sweep is not None:
            on_sweep(state)
    records = {"summary": {k: np.array([o[k] for o in out]) for k in out[0]} if out else {},
               "counts": np.array(counts, dtype=np.int64).reshape(len(out), len(MOVES), 2),
               "kept": _objects_array(kept)}
    return _Chain(rng, state), records


def _objects_array(values) -> np.ndarray:
    """A 1-D object array of ``values`` (numpy would nest lists of equal length)."""
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        out[i] = v
    return out


_WORKER: dict = {}  # in a worker process: the problem and the stop event (``_init_worker``)


def _init_worker(problem, stop) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it sets ``stop``
    enable_x64()  # as in the parent (``run_chains`` runs in 64-bit floats)
    _WORKER.update(problem=problem, stop=stop)


def _worker_sweeps(chain, first, n, keep_from, keep, anneal):
    return _sweeps(_WORKER["problem"], chain, first, n, keep_from, keep, anneal, stop=_WORKER["stop"])


class _Pipeline:
    """``runner.run_blocks``' ``advance`` for chains in worker processes: each chain's blocks are separate tasks,
    and a chain's next block is submitted as soon as its last one returns, so the chains never wait for each
    other; ``advance`` returns when every chain has finished the next block."""

    def __init__(self, pool, block, warmup, total, keep, anneal):
        self.pool, self.block, self.warmup, self.total, self.keep = pool, block, warmup, total, keep
        self.anneal = anneal
        self.pending: dict = {}  # chain -> future of its next block
        self.done = 0  # sweeps per chain that ``advance`` has returned

    def _submit(self, c, chain, start):
        n = min(self.block, self.total - start)
        if n > 0:
            self.pending[c] = self.pool.submit(_worker_sweeps, chain, start, n, max(self.warmup - start, 0),
                                               self.keep, self.anneal)

    def __call__(self, chains):
        if not self.pending:
            for c, chain in enumerate(chains):
                self._submit(c, chain, self.done)
        results = {}
        while len(results) < len(chains):
            finished, _ = wait([f for c, f in self.pending.items() if c not in results], return_when=FIRST_COMPLETED)
            for c in [c for c, f in self.pending.items() if f in finished]:
                results[c] = self.pending.pop(c).result()
                self._submit(c, results[c][0], self.done + self.block)
        self.done += self.block
        return _stack_chains([results[c] for c in range(len(chains))])


def _stack_chains(results) -> tuple:
    """(chains, records with a leading chain axis) from per-chain ``_sweeps`` results."""
    chains = [c for c, _ in results]
    recs = [r for _, r in results]
    return chains, {"summary": {k: np.stack([r["summary"][k] for r in recs]) for k in recs[0]["summary"]},
                    "counts": np.stack([r["counts"] for r in recs]), "kept": np.stack([r["kept"] for r in recs])}


def _pool(problem, workers, keep):
    """A process pool whose processes come from a forkserver that preloads this module and the one of ``keep``
    when it starts, on the first call (forking a process in which jax may have started threads is unsafe;
    spawning re-imports everything per process); and the stop event its tasks check between sweeps."""
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        extra = [getattr(keep, "func", keep).__module__] if keep is not None else []
        ctx.set_forkserver_preload(["__main__", __name__, *extra])
    stop = ctx.Event()
    return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(problem, stop)), stop


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


PARALLEL_BLOCK = 5  # sweeps per chain in one task of a worker process (the granularity of progress and interrupts)


@runs_in_x64
def run_chains(problem: Problem, chains: int, draws: int, warmup: int, seed: int, progress: bool = True,
               init_states: list | None = None, on_sweep: Callable | None = None, workers: int | None = None,
               keep: Callable | None = None) -> ChainResult:
    """Run ``chains`` chains of ``warmup`` + ``draws`` sweeps, keeping the last ``draws``, from the all-noise
    state unless ``init_states`` (one per chain) are given, through the shared block runner
    (``runner.run_blocks``: progress bar, interrupts). Chain c draws from ``SeedSequence(seed).spawn(chains)[c]``,
    so the draws do not depend on ``workers``, the number of processes (default: one per chain, at most one per
    available core; a script using several needs the ``if __name__ == "__main__":`` guard of multiprocessing).
    With several, each chain's blocks of ``PARALLEL_BLOCK`` sweeps are tasks of a process pool (the chains do not
    wait for each other); with one, or with ``on_sweep(chain, state)`` (called after every sweep), the chains run
    round-robin in this process, one sweep a block. ``keep(state, problem)`` (picklable) is evaluated on every
    kept draw into ``ChainResult.kept``. A KeyboardInterrupt keeps the draws of every finished block. Chains from
    the all-noise state warm up under ``NoiseAnnealing.for_warmup`` (its sweeps end within the warm-up's first
    half); chains from ``init_states`` (a resume, a parse) run the model throughout."""
    check_values({"workers": workers}, {"workers": WORKERS}, sep=" ")
    rngs = [np.random.default_rng(ss) for ss in numpy_seeds(seed, chains)]
    anneal = NoiseAnnealing.for_warmup(problem, warmup) if init_states is None else None
    states = list(init_states) if init_states is not None else [empty_state(problem)] * chains
    if len(states) != chains:
        raise ValueError(f"init_states: expected {chains} states, got {len(states)}")
    workers = min(chains, workers or _cores())
    parallel = on_sweep is None and workers > 1
    start = [_Chain(r, s) for r, s in zip(rngs, states)]
    def run_with(advance, block):
        return run_blocks(advance, start, warmup=warmup, draws=draws, block=block, axis=1, progress=progress,
                          unit="sweep", desc=f"scene exact ({chains} chains, {workers if parallel else 1} processes)",
                          postfix=lambda rec: {"log_joint": f"{rec['summary']['log_joint'][0, -1]:.1f}",
                                               "types": int(rec["summary"]["n_types"][0, -1])})

    if parallel:
        pool, stop = _pool(problem, workers, keep)
        try:
            run = run_with(_Pipeline(pool, PARALLEL_BLOCK, warmup, warmup + draws, keep, anneal), PARALLEL_BLOCK)
        finally:
            stop.set()  # tasks still running (after an interrupt or a failure) end at their next sweep
            pool.shutdown(wait=True, cancel_futures=True)
    else:
        done = [0]

        def advance(chains_now):
            results = [_sweeps(problem, ch, done[0], 1, max(warmup - done[0], 0), keep, anneal,
                               None if on_sweep is None else functools.partial(on_sweep, c))
                       for c, ch in enumerate(chains_now)]
            done[0] += 1
            return _stack_chains(results)

        run = run_with(advance, 1)
    rec = run.records
    draws_out = dict(rec["summary"])
    stats = {"lp": draws_out["log_joint"]}
    for i, m in enumerate(MOVES):
        stats[f"proposed_{m}"], stats[f"accepted_{m}"] = rec["counts"][:, :, i, 0], rec["counts"][:, :, i, 1]
    attrs = {"sampling_seconds": float(run.seconds), "compile_seconds": 0.0, "interrupted": int(run.interrupted)}
    kept = [list(k) for k in rec["kept"]] if keep is not None else None
    return ChainResult(draws_out, stats, attrs, [c.state for c in run.state], {"kept": kept})
