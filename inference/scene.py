"""The exact Metropolis-Hastings sampler of thesis Sec. 5.1.2 for the scene model of models/scene.py.

State: per scene the instances (pose, type, part -> object) and the noise objects; per type the instance count
and, per part, the sufficient statistics (n, sum u, sum u u^T, label counts) of the relative positions of its
objects with their cached log marginal. The state is immutable: a move builds the next state with an ``_Edit``
that copies only the scenes, types and parts it touches and updates the joint incrementally, so a move costs
work proportional to the objects it touches.

Moves (each a proposal returning (new state, log proposal ratio), all fed to ``accept``):
death / birth (5.17), switch (5.18), shift (5.19), association with an existing part (Gibbs, 5.20) and with new
parts (MH +/-, 5.21). The birth proposal q_b (Sec. 5.1.2.7) mixes a uniform mode, the object mode and the
matching mode (5.22) for pose and type, then offers the scene's noise objects to the new instance in order of
distance to its proposed centre (a deterministic order, so q_b is evaluated exactly: the mixture over modes,
chosen objects and part pairs is summed in closed form).
"""

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.special import gammaln, i0e
from tqdm.auto import tqdm

from spatialzoo.data.scene import SceneData
from spatialzoo.models import scene as M

NEW = -1  # a proposed instance's type (or part) that does not exist yet
MOVES = ("birth", "death", "switch", "shift", "assoc_existing", "assoc_new")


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
    arrays: tuple  # ``_stack_parts``: the parts' statistics stacked for vectorized predictives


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

def _part_log_ml(n, sx, sxx, counts, config) -> float:
    """Scalar log NW marginal (``M.nw_log_marginal_2d``) plus log Dirichlet-multinomial marginal of one part."""
    k0, v0, t0, beta = config.nw_kappa0, config.nw_nu0, config.nw_t0, config.label_beta
    kn = k0 + n
    m0, m1 = sx[0] / kn, sx[1] / kn
    a = sxx[0, 0] - kn * m0 * m0 + t0
    b = sxx[0, 1] - kn * m0 * m1
    d = sxx[1, 1] - kn * m1 * m1 + t0
    nw = (-n * M.LOG_PI + M._nw_gamma_table(float(v0))[n] + v0 * math.log(t0) - 0.5 * (v0 + n) * math.log(a * d - b * b)
          + math.log(k0) - math.log(kn))
    lb = math.lgamma(beta)
    lab = sum(math.lgamma(beta + c) - lb for c in counts.tolist() if c > 0)
    return nw + math.lgamma(len(counts) * beta) - math.lgamma(len(counts) * beta + n) + lab


def _scene_factor(problem: Problem, s: int, instances, noise) -> float:
    """The scene's factor of the joint; -inf when a pose or a noise object lies off the table (zero prior)."""
    scene = problem.data.scenes[s]
    if any(not M.pose_on_table(inst.pose, scene) for inst in instances):
        return -math.inf
    off = problem.off_table[s]
    if off and not off.isdisjoint(noise):
        return -math.inf
    return (M.scene_log_factor(len(noise), len(instances), scene.area, problem.n_labels, problem.config)
            - float(gammaln(scene.n_objects + 1)))


class _Edit:
    """Copy-on-write builder of the next state."""

    def __init__(self, problem: Problem, state: State):
        self.p, self.state = problem, state
        self.scenes: dict[int, tuple[list, set]] = {}
        self.types: dict[int, list] = {}  # id -> [n_instances, parts dict copy, next_part]
        self.touched_parts: set = set()
        self.next_type = state.next_type

    def _scene(self, s):
        if s not in self.scenes:
            sc = self.state.scenes[s]
            self.scenes[s] = (list(sc.instances), set(sc.noise))
        return self.scenes[s]

    def _type(self, t):
        if t not in self.types:
            if t in self.state.types:
                ts = self.state.types[t]
                self.types[t] = [ts.n_instances, dict(ts.parts), ts.next_part]
            else:
                self.types[t] = [0, {}, 0]
        return self.types[t]

    def _part_update(self, t, k, u, label, sign):
        parts = self._type(t)[1]
        old = parts.get(k)
        if old is None:
            n, sx, sxx = 0, np.zeros(2), np.zeros((2, 2))
            counts = np.zeros(self.p.n_labels)
        else:
            n, sx, sxx, counts = old.n, old.sx, old.sxx, old.counts
        counts = counts.copy()
        counts[label] += sign
        parts[k] = Part(n + sign, sx + sign * u, sxx + sign * np.outer(u, u), counts, 0.0)
        self.touched_parts.add((t, k))

    def _assoc(self, s, inst, k, i, sign):
        scene = self.p.data.scenes[s]
        u = M.to_cover_frame(scene.xy[i], inst.pose)
        self._part_update(inst.type, k, u, scene.labels[i], sign)
        noise = self._scene(s)[1]
        if sign > 0:
            noise.remove(i)
        else:
            noise.add(i)

    def detach(self, s, j) -> Instance:
        insts, _ = self._scene(s)
        inst = insts.pop(j)
        for k, i in inst.parts:
            self._assoc(s, inst, k, i, -1)
        self._type(inst.type)[0] -= 1
        return inst

    def attach(self, s, inst: Instance, position: int) -> Instance:
        """Insert ``inst``; a type of NEW gets a fresh id and part ids of NEW fresh part ids."""
        t = inst.type
        if t == NEW:
            t = self.next_type
            self.next_type += 1
        ty = self._type(t)
        parts = []
        for k, i in inst.parts:
            if k == NEW:
                k = ty[2]
                ty[2] += 1
            parts.append((k, i))
        inst = Instance(tuple(inst.pose), t, tuple(parts))
        for k, i in inst.parts:
            self._assoc(s, inst, k, i, +1)
        ty[0] += 1
        self._scene(s)[0].insert(position, inst)
        return inst

    def finish(self) -> State:
        old = self.state
        scenes = list(old.scenes)
        for s, (insts, noise) in self.scenes.items():
            factor = _scene_factor(self.p, s, insts, noise)
            scenes[s] = SceneState(tuple(insts), frozenset(noise), factor)
        types = dict(old.types)
        cfg = self.p.config
        for t, (n_inst, parts, next_part) in self.types.items():
            for tt, k in self.touched_parts:
                if tt == t:
                    part = parts[k]
                    if part.n == 0:
                        del parts[k]
                    else:
                        parts[k] = part._replace(log_ml=_part_log_ml(part.n, part.sx, part.sxx, part.counts, cfg))
            if n_inst == 0:
                types.pop(t, None)
                continue
            term = M.ibp_structure_term(n_inst, [q.n for q in parts.values()], cfg.alpha_p, cfg.c_p)
            term += sum(q.log_ml for q in parts.values())
            types[t] = TypeState(n_inst, parts, next_part, term, _stack_parts(self.p, parts))
        crp = M.crp_term([ts.n_instances for ts in types.values()], cfg.alpha_t) if self.types else old.crp
        total = math.fsum([sc.log_factor for sc in scenes] + [ts.log_term for ts in types.values()] + [crp])
        return State(tuple(scenes), types, self.next_type, crp, total)


def empty_state(problem: Problem) -> State:
    """The starting state of Sec. 5.1.2: every object assigned to its scene's noise process."""
    scenes = tuple(SceneState((), frozenset(range(sc.n_objects)), _scene_factor(problem, s, (), range(sc.n_objects)))
                   for s, sc in enumerate(problem.data.scenes))
    return State(scenes, {}, 0, 0.0, math.fsum(sc.log_factor for sc in scenes))


def state_from_structure(problem: Problem, structure) -> State:
    """Build a state (statistics and cached terms) from the plain structure format of models/scene.py."""
    state = empty_state(problem)
    edit = _Edit(problem, state)
    names: dict = {}
    part_names: dict = {}  # type id -> {part key -> part id}
    for s, sc in enumerate(structure):
        for inst in sc:
            t = names.setdefault(inst["type"], len(names))
            own = part_names.setdefault(t, {})
            parts = tuple((own.setdefault(k, len(own)), int(i)) for k, i in inst["parts"].items())
            edit._type(t)[2] = len(own)
            edit.attach(s, Instance(tuple(float(v) for v in inst["pose"]), t, parts), len(edit._scene(s)[0]))
    edit.next_type = len(names)
    return edit.finish()


def structure_of(state: State) -> list:
    """The plain structure (JSON-able) of a state: per scene [{"pose", "type", "parts"}]."""
    return [[{"pose": [float(v) for v in inst.pose], "type": int(inst.type),
              "parts": {int(k): int(i) for k, i in inst.parts}} for inst in sc.instances] for sc in state.scenes]


# --- predictive pieces --------------------------------------------------------------------------------------

def _stack_parts(problem: Problem, parts: dict) -> tuple:
    """(ids, n, sx, sxx, counts) of a type's parts, plus the matching-mode pieces (5.22) of its ordered part
    pairs: (pair ids a, pair ids b, predictive means of a and b, log label predictives of a and b)."""
    if not parts:
        return [], np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, problem.n_labels)), None
    cfg = problem.config
    ids = list(parts)
    qs = [parts[k] for k in ids]
    n = np.array([q.n for q in qs], dtype=float)
    sx, counts = np.array([q.sx for q in qs]), np.array([q.counts for q in qs])
    pairs = None
    if len(ids) >= 2:
        mu = sx / (cfg.nw_kappa0 + n)[:, None]
        logm = np.log(counts + cfg.label_beta) - np.log(n + problem.n_labels * cfg.label_beta)[:, None]
        a, b = np.nonzero(~np.eye(len(ids), dtype=bool))
        pairs = (np.asarray(ids)[a], np.asarray(ids)[b], mu[a], mu[b], logm[a], logm[b])
    return ids, n, sx, np.array([q.sxx for q in qs]), counts, pairs


def _type_arrays(problem: Problem, ts: TypeState | None):
    return (_stack_parts(problem, {}) if ts is None else ts.arrays)[:5]


def _log_pred(problem: Problem, u, labels, n, sx, sxx, counts):
    """log p(u_o, omega_o | part) for objects o (rows) and parts (columns): (5.15) x (5.16)."""
    cfg = problem.config
    u = np.asarray(u).reshape(-1, 1, 2)
    uu = u[..., :, None] * u[..., None, :]
    lp = M.nw_log_marginal_2d(n + 1, sx + u, sxx + uu, cfg) - M.nw_log_marginal_2d(n, sx, sxx, cfg)
    nl = problem.n_labels
    lab = counts[:, np.asarray(labels, dtype=np.int64)].T if len(n) else np.zeros((len(labels), 0))
    return lp + np.log(lab + cfg.label_beta) - np.log(n + nl * cfg.label_beta)


def _log_pred_new(problem: Problem, u):
    u = np.asarray(u).reshape(-1, 2)
    return (M.nw_log_marginal_2d(np.ones(len(u)), u, u[:, :, None] * u[:, None, :], problem.config)
            - math.log(problem.n_labels))


def _log_noise_weight(problem: Problem, s: int) -> float:
    """log of p(n_eps) / p(n_eps - 1) = log(alpha_eps / (L |A_s|)) (5.10)."""
    return math.log(problem.config.alpha_eps / (problem.n_labels * problem.data.scenes[s].area))


def logsumexp(x, axis=None, keepdims=False):
    """log sum exp along ``axis`` (numpy; scipy's is slow on the tiny arrays used here); -inf when empty."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return -math.inf if axis is None else np.full(np.delete(x.shape, axis), -np.inf)
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return out if keepdims else (float(out.reshape(())) if axis is None else np.squeeze(out, axis=axis))


def _categorical(rng, logw) -> int:
    """Index drawn with probabilities proportional to exp(logw)."""
    w = np.exp(np.asarray(logw) - np.max(logw))
    return int(min(np.searchsorted(np.cumsum(w), rng.random() * w.sum(), side="right"), len(w) - 1))


def _wrap(theta):
    return (theta + math.pi) % (2 * math.pi) - math.pi


def _log_vonmises(x, mu, kappa):
    return kappa * (np.cos(x - mu) - 1.0) - math.log(2 * math.pi * i0e(kappa))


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
    if len(noise) >= 2:
        pair_t, pa, pb, mu_a, mu_b, lab_a, lab_b = [], [], [], [], [], [], []
        for t, ts in state.types.items():
            pairs = ts.arrays[5]
            if pairs is None:
                continue
            pair_t.append(np.full(len(pairs[0]), t))
            for out, part in zip((pa, pb, mu_a, mu_b, lab_a, lab_b), pairs):
                out.append(part)
        if pair_t:  # a list of arrays until concatenated
            xy, labels = scene.xy[noise], scene.labels[noise]
            dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
            np.fill_diagonal(dist, np.inf)
            nn = np.argmin(dist, axis=1)  # nearest noise neighbour (ties: lowest index)
            pair_t, pa, pb = np.concatenate(pair_t), np.concatenate(pa), np.concatenate(pb)
            mu_a, mu_b = np.concatenate(mu_a), np.concatenate(mu_b)
            lab_a, lab_b = np.concatenate(lab_a), np.concatenate(lab_b)
            dx = xy[nn] - xy  # (E, 2)
            dmu = mu_b - mu_a  # (Q, 2)
            resid = np.linalg.norm(dx, axis=1)[:, None] - np.linalg.norm(dmu, axis=1)[None]
            logpm = -0.5 * (resid / cfg.match_sigma) ** 2 + lab_a[:, labels].T + lab_b[:, labels[nn]].T
            logpm -= logsumexp(logpm, axis=1, keepdims=True)
            theta = _wrap(np.arctan2(dx[:, 1], dx[:, 0])[:, None] - np.arctan2(dmu[:, 1], dmu[:, 0])[None])
            mid_x = 0.5 * (xy + xy[nn])  # (E, 2)
            mid_mu = 0.5 * (mu_a + mu_b)  # (Q, 2)
            c, sn = np.cos(theta), np.sin(theta)
            centre = np.stack([mid_x[:, None, 0] - (c * mid_mu[None, :, 0] - sn * mid_mu[None, :, 1]),
                               mid_x[:, None, 1] - (sn * mid_mu[None, :, 0] + c * mid_mu[None, :, 1])], axis=-1)
            match = (pair_t, pa, pb, logpm, centre, theta)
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
    if "object" in ctx.mode_logw and t in ctx.crp_log:
        d2 = np.sum((scene.xy[ctx.noise] - np.asarray(pose[:2])) ** 2, axis=1)
        g = -0.5 * d2 / cfg.birth_object_sd**2 - math.log(2 * math.pi * cfg.birth_object_sd**2)
        terms.append(ctx.mode_logw["object"] + ctx.crp_log[t] - math.log(2 * math.pi) + logsumexp(g)
                     - math.log(len(ctx.noise)))
    if ctx.match is not None and t != NEW:
        pair_t, _, _, logpm, centre, theta = ctx.match
        sel = pair_t == t
        if sel.any():
            d2 = np.sum((np.asarray(pose[:2]) - centre[:, sel]) ** 2, axis=-1)
            g = (-0.5 * d2 / cfg.birth_match_sd**2 - math.log(2 * math.pi * cfg.birth_match_sd**2)
                 + _log_vonmises(pose[2], theta[:, sel], cfg.birth_match_kappa))
            terms.append(ctx.mode_logw["match"] + logsumexp(logpm[:, sel] + g) - math.log(len(ctx.noise)))
    return float(logsumexp(terms)) if terms else -math.inf


def _sample_pose_type(rng, problem: Problem, s: int, ctx: _BirthContext):
    cfg = problem.config
    scene = problem.data.scenes[s]
    modes = list(ctx.mode_logw)
    mode = modes[_categorical(rng, [ctx.mode_logw[m] for m in modes])]
    keys = list(ctx.crp_log)
    if mode == "uniform":
        t = keys[_categorical(rng, list(ctx.crp_log.values()))]
        pose = (rng.uniform(-scene.width / 2, scene.width / 2), rng.uniform(-scene.depth / 2, scene.depth / 2),
                rng.uniform(-math.pi, math.pi))
    elif mode == "object":
        t = keys[_categorical(rng, list(ctx.crp_log.values()))]
        c = scene.xy[ctx.noise[rng.integers(len(ctx.noise))]] + rng.normal(0, cfg.birth_object_sd, 2)
        pose = (c[0], c[1], rng.uniform(-math.pi, math.pi))
    else:
        pair_t, _, _, logpm, centre, theta = ctx.match
        e = rng.integers(len(ctx.noise))
        q = _categorical(rng, logpm[e])
        t = int(pair_t[q])
        c = centre[e, q] + rng.normal(0, cfg.birth_match_sd, 2)
        pose = (c[0], c[1], _wrap(rng.vonmises(theta[e, q], cfg.birth_match_kappa)))
    return tuple(float(v) for v in pose), t


def _associations(problem: Problem, state: State, s: int, ctx: _BirthContext, pose, t, rng=None, target=None):
    """Offer the noise objects, nearest to the pose first, to (a) a free existing part of type t, (b) a new part,
    (c) the noise process. Samples (rng) or scores ``target`` (object -> part id, NEW, or absent = noise).
    Returns (parts tuple, log probability)."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    if len(ctx.noise) == 0:
        return (), 0.0
    xy = scene.xy[ctx.noise]
    order = np.lexsort((ctx.noise, np.sum((xy - np.asarray(pose[:2])) ** 2, axis=1)))
    u = M.to_cover_frame(xy, pose)
    ts = state.types.get(t)
    ids, n, sx, sxx, counts = _type_arrays(problem, ts)
    n_t = ts.n_instances if ts is not None else 0
    base = np.empty((len(ctx.noise), len(ids) + 2))
    if ids:
        base[:, : len(ids)] = np.log(n / (n_t + cfg.c_p)) + _log_pred(problem, u, scene.labels[ctx.noise], n, sx,
                                                                      sxx, counts)
    base[:, len(ids)] = math.log(cfg.c_p * cfg.alpha_p / (n_t + cfg.c_p)) + _log_pred_new(problem, u)
    base[:, len(ids) + 1] = _log_noise_weight(problem, s)
    free = np.ones(len(ids) + 2, dtype=bool)
    index = {k: a for a, k in enumerate(ids)}
    parts, log_q = [], 0.0
    for o in order:
        w = np.where(free, base[o], -np.inf)
        w -= logsumexp(w)
        obj = int(ctx.noise[o])
        if rng is not None:
            choice = _categorical(rng, w)
        else:
            k = target.get(obj, None)
            choice = len(ids) + 1 if k is None else (len(ids) if k == NEW else index[k])
        log_q += w[choice]
        if choice < len(ids):
            free[choice] = False
            parts.append((ids[choice], obj))
        elif choice == len(ids):
            parts.append((NEW, obj))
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
    edit = _Edit(problem, state)
    edit.attach(s, inst, int(rng.integers(n_m + 1)))
    return edit.finish(), -math.log(n_m + 1) - log_qb


def propose_death(rng, problem, state, s):
    """Death (5.17): remove a uniformly chosen instance; log ratio = log q_b(C_j) - log(1 / n_m)."""
    n_m = len(state.scenes[s].instances)
    if n_m == 0:
        return None
    edit = _Edit(problem, state)
    inst = edit.detach(s, int(rng.integers(n_m)))
    new = edit.finish()
    return new, birth_log_q(problem, new, s, inst) + math.log(n_m)


def propose_switch(rng, problem, state, s, j=None):
    """Switch (5.18): replace instance j (uniformly chosen unless given) by a fresh draw of q_b on the state
    without j; the instance keeps its position, so the death and birth choices cancel."""
    n_m = len(state.scenes[s].instances)
    if n_m == 0:
        return None
    j = int(rng.integers(n_m)) if j is None else j
    edit = _Edit(problem, state)
    old = edit.detach(s, j)
    mid = edit.finish()
    ctx = _birth_context(problem, mid, s)
    inst, log_q_new = birth_sample(rng, problem, mid, s, ctx)
    log_q_old = birth_log_q(problem, mid, s, old, ctx)
    edit = _Edit(problem, mid)
    edit.attach(s, inst, j)
    return edit.finish(), log_q_old - log_q_new


def propose_shift(rng, problem, state, s, j):
    """Shift (5.19): Gaussian random walk on the pose (wrapped angle), symmetric."""
    cfg = problem.config
    inst = state.scenes[s].instances[j]
    c = np.asarray(inst.pose[:2]) + rng.normal(0, cfg.shift_sd_xy, 2)
    pose = (float(c[0]), float(c[1]), float(_wrap(inst.pose[2] + rng.normal(0, cfg.shift_sd_theta))))
    edit = _Edit(problem, state)
    edit.detach(s, j)
    edit.attach(s, inst._replace(pose=pose), j)
    return edit.finish(), 0.0


def _association_weights(problem, state, s, j, k):
    """Gibbs weights (5.20) of part k of instance j: option 0 = inactive, then each free noise object."""
    cfg = problem.config
    scene = problem.data.scenes[s]
    inst = state.scenes[s].instances[j]
    ts = state.types[inst.type]
    current = dict(inst.parts).get(k)
    part = ts.parts[k]
    n, sx, sxx, counts = part.n, part.sx, part.sxx, part.counts
    if current is not None:
        u0 = M.to_cover_frame(scene.xy[current], inst.pose)
        n, sx, sxx = n - 1, sx - u0, sxx - np.outer(u0, u0)
        counts = counts.copy()
        counts[scene.labels[current]] -= 1
    free = sorted(state.scenes[s].noise | ({current} if current is not None else set()))
    others = ts.n_instances - 1
    logw = np.empty(len(free) + 1)
    logw[0] = 0.0
    if current is not None and current in problem.off_table[s]:
        logw[:] = -np.inf  # freeing an object that lies off the table has zero probability
        logw[1 + free.index(current)] = 0.0
        return [None] + free, logw, current
    if free:
        u = M.to_cover_frame(scene.xy[free], inst.pose)
        lp = _log_pred(problem, u, scene.labels[free], np.array([n], float), sx[None], sxx[None], counts[None])[:, 0]
        logw[1:] = -_log_noise_weight(problem, s) + math.log(n / (others - n + cfg.c_p)) + lp
    return [None] + free, logw, current


def propose_assoc_existing(rng, problem, state, s, j, k):
    """Association with existing part k (Gibbs, 5.20); the log ratio makes the MH acceptance exactly one."""
    options, logw, current = _association_weights(problem, state, s, j, k)
    choice = _categorical(rng, logw)
    new_obj = options[choice]
    if new_obj == current:
        return state, 0.0
    inst = state.scenes[s].instances[j]
    parts = tuple((kk, i) for kk, i in inst.parts if kk != k) + (((k, new_obj),) if new_obj is not None else ())
    edit = _Edit(problem, state)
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
    edit = _Edit(problem, state)
    edit.detach(s, j)
    edit.attach(s, inst._replace(parts=parts), j)
    return edit.finish(), log_q


def accept(rng, state: State, proposal) -> tuple[State, bool]:
    """The shared Metropolis-Hastings step: accept (new, log q ratio) with prob min(1, p(new)/p(old) q-ratio)."""
    if proposal is None:
        return state, False
    new, log_q = proposal
    log_a = new.log_joint - state.log_joint + log_q
    if np.isfinite(log_a) and math.log(rng.random() + 1e-300) < log_a:
        return new, True
    return state, False


def sweep(rng, problem: Problem, state: State, counts: dict | None = None, moves=MOVES) -> State:
    """One iteration: per movable scene two birth-or-death moves; per instance a switch, a shift, the Gibbs
    association of every existing part and a new-part +/- move. ``counts`` accumulates [proposed, accepted] per move."""
    counts = {} if counts is None else counts

    def run(name, proposal):
        nonlocal state
        if proposal is None:
            return
        state, ok = accept(rng, state, proposal)
        c = counts.setdefault(name, [0, 0])
        c[0] += 1
        c[1] += ok

    for s in problem.movable:
        for _ in range(2):
            if rng.random() < 0.5:
                if "birth" in moves:
                    run("birth", propose_birth(rng, problem, state, s))
            elif "death" in moves:
                run("death", propose_death(rng, problem, state, s))
        j = 0
        while j < len(state.scenes[s].instances):
            if "switch" in moves:
                run("switch", propose_switch(rng, problem, state, s, j))
            if "shift" in moves:
                run("shift", propose_shift(rng, problem, state, s, j))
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
    return state


# --- summaries of a state -----------------------------------------------------------------------------------

def summarize(state: State, problem: Problem) -> dict:
    """Per-draw variables: n_covers (scene), n_types, n_parts, log_joint, cover_of and part_of (object).

    cover_of: the instance's rank within its scene by its lowest object index (-1 for noise); part_of: a
    (type, part) id numbered by first appearance over the objects in file order (-1 for noise)."""
    cover, part_of = [], []
    keys: dict = {}
    for s, sc in enumerate(state.scenes):
        n = problem.data.scenes[s].n_objects
        cv, pt = np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)
        ranked = sorted((inst for inst in sc.instances if inst.parts), key=lambda inst: min(i for _, i in inst.parts))
        lookup = {}
        for r, inst in enumerate(ranked):
            for k, i in inst.parts:
                cv[i] = r
                lookup[i] = (inst.type, k)
        for i in sorted(lookup):
            pt[i] = keys.setdefault(lookup[i], len(keys))
        cover.append(cv)
        part_of.append(pt)
    return {
        "n_covers": np.array([len(sc.instances) for sc in state.scenes], dtype=np.int64),
        "n_types": len(state.types),
        "n_parts": sum(len(ts.parts) for ts in state.types.values()),
        "log_joint": state.log_joint,
        "cover_of": np.concatenate(cover) if cover else np.zeros(0, np.int64),
        "part_of": np.concatenate(part_of) if part_of else np.zeros(0, np.int64),
    }


# --- chains ---------------------------------------------------------------------------------------------------

class ChainResult(NamedTuple):
    draws: dict  # name -> (chain, draw, ...)
    counts: dict  # move -> (proposed (chain, draw), accepted (chain, draw))
    final_states: list
    sampling_seconds: float
    interrupted: bool


def run_chains(problem: Problem, chains: int, draws: int, warmup: int, seed: int, progress: bool = True,
               init_states: list | None = None, on_sweep: Callable | None = None) -> ChainResult:
    """Run ``chains`` chains round-robin (so an interrupt leaves them equally long), keeping ``draws`` sweeps
    after ``warmup``. Starts from the all-noise state unless ``init_states`` (one per chain) are given. A
    KeyboardInterrupt keeps every completed draw."""
    rngs = [np.random.default_rng(ss) for ss in np.random.SeedSequence(seed).spawn(chains)]
    states = list(init_states) if init_states is not None else [empty_state(problem)] * chains
    if len(states) != chains:
        raise ValueError(f"init_states: expected {chains} states, got {len(states)}")
    out = [[] for _ in range(chains)]
    cnt = [[] for _ in range(chains)]
    interrupted = False
    start = time.perf_counter()
    bar = tqdm(total=(warmup + draws) * chains, disable=not progress, desc="scene exact", unit="sweep")
    try:
        for it in range(warmup + draws):
            for c in range(chains):
                counts: dict = {}
                states[c] = sweep(rngs[c], problem, states[c], counts)
                if it >= warmup:
                    out[c].append(summarize(states[c], problem))
                    cnt[c].append(counts)
                if on_sweep is not None:
                    on_sweep(c, states[c])
                bar.update(1)
            if it >= warmup:
                bar.set_postfix(log_joint=f"{states[0].log_joint:.1f}", types=len(states[0].types))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    n = min(len(o) for o in out)
    if n == 0:
        raise KeyboardInterrupt("interrupted before the first kept draw")
    draws_out = {k: np.array([[d[k] for d in o[:n]] for o in out]) for k in out[0][0]}
    counts_out = {m: (np.array([[cc.get(m, [0, 0])[0] for cc in c[:n]] for c in cnt]),
                      np.array([[cc.get(m, [0, 0])[1] for cc in c[:n]] for c in cnt])) for m in MOVES}
    return ChainResult(draws_out, counts_out, states, seconds, interrupted)


def save_states(path, problem: Problem, states: list) -> Path:
    """Write chain states (their structures) as JSON so that a later run can resume from them."""
    path = Path(path)
    path.write_text(json.dumps({"n_scenes": len(problem.data.scenes), "states": [structure_of(s) for s in states]}))
    return path


def load_states(path, problem: Problem) -> list:
    """States saved by ``save_states``, rebuilt on ``problem`` (which must hold the same scenes)."""
    raw = json.loads(Path(path).read_text())
    if raw.get("n_scenes") != len(problem.data.scenes):
        raise ValueError(f"states: saved for {raw.get('n_scenes')} scenes, data has {len(problem.data.scenes)}")
    return [state_from_structure(problem, [[{**inst, "parts": {int(k): i for k, i in inst["parts"].items()}}
                                            for inst in sc] for sc in st]) for st in raw["states"]]
