"""Posterior inference for the DP Gaussian mixture (thesis Sec. 2.5.1): the hand-written collapsed Gibbs sampler
over the Chinese-restaurant representation, and NUTS on the truncated stick-breaking twin. The sub-cluster
split/merge sampler lives in ``spatialzoo.inference.dpgmm_subcluster`` and shares this module's state and runner.

Collapsed Gibbs (Eq. 2.82). A sweep visits the points in a random order; point i leaves its cluster and rejoins
an occupied cluster k with probability proportional to n_k t(x_i | x[k]) or a new one with probability
proportional to alpha t(x_i | prior), the t densities being the normal-Wishart predictives of Eq. A.7. The state
keeps, per cluster slot, the sufficient statistics (n, sum x, sum x x^T) and the inverse Cholesky factor of
the predictive scale, so moving a point refreshes two slots (O(d^3)) and evaluates every slot in one vectorized
matrix-vector product: a point costs O(capacity d^2). Empty slots carry the prior predictive and only the first
empty one is offered as "the new cluster"; a cluster opened during a sweep takes the lowest empty slot.

Slots (``compact``, ``run_chains``). Every sweep starts by compacting the state: the occupied slots move to the
front in their slot order and every empty slot is reset to zero statistics and the prior predictive. A sweep
therefore never uses more slots than the most clusters it holds at once plus the new-cluster slot, and between
blocks the runner keeps the capacity near the occupied count (never below the ``capacity`` asked for): it
shrinks the slots (``slots_for``: room for a few more clusters, a power of two) when the clusters have died out,
grows them when they no longer fit, and repeats a block, from the same keys with more slots, in which a point
found no empty slot (the state's ``overflow``). Each point's draw inverts the CDF of its conditional, over the
slots in slot order, with one uniform; compaction keeps the clusters' order and empty slots past the
new-cluster slot weigh nothing, so a sweep's draws depend on the partition and the order of its clusters only,
not on the capacity or on where the empty slots were: growing, shrinking or repeating a block changes no draw,
and the kernel stays exact.

The sampler follows blackjax's shape: ``build_kernel(config, n, d, capacity)`` returns ``init(x, assignment) ->
GibbsState`` and ``step(key, state) -> (GibbsState, GibbsInfo)``; chains are vmapped and sweeps run in jitted
blocks (``run_chains``, compiled ahead of time so that ``compile_seconds``, the seconds a run spends compiling,
is reported apart).
"""

import functools
import os
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from numpyro.infer import NUTS

from spatialzoo import runs_in_x64
from spatialzoo.inference.runner import Draws, run_blocks, run_kernel
from spatialzoo.models import conjugate
from spatialzoo.models import dpgmm as model
from spatialzoo.models.conjugate import FactoredT, NormalWishart
from spatialzoo.models.processes import crp_sample, relabel_by_first_appearance


def predictive_cache(prior: NormalWishart, counts, sx, sxx) -> FactoredT:
    """The A.7 predictive t of clusters with statistics (counts, sx, sxx), factored for repeated evaluation
    (``conjugate.factor_t``; batched over leading axes: slots)."""
    return conjugate.factor_t(*conjugate.nw_predictive(prior, counts, sx, sxx))


def log_predictive_points(pred: FactoredT, x):
    """log t(x_n | cluster k) (Eq. A.8) of every point x (N, d) under every cluster of ``pred`` (K,): (N, K), the
    whitening done as one matrix product."""
    white = jnp.einsum("nj,kij->nki", x, pred.whiten) - jnp.einsum("kij,kj->ki", pred.whiten, pred.loc)
    return conjugate.t_logpdf_whitened(pred, white)


def categorical_inverse_cdf(u, logits):
    """The category k whose CDF interval holds u in (0, 1), for unnormalized ``logits`` (batched over leading
    axes). Slots of weight zero (-inf) appended at the end change no draw."""
    weights = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    cdf = jnp.cumsum(weights, axis=-1)
    return jnp.sum(cdf < u[..., None] * cdf[..., -1:], axis=-1).astype(jnp.int32)


def uniform(key, shape=()):
    """Uniform draws in (0, 1), as ``categorical_inverse_cdf`` needs."""
    return jax.random.uniform(key, shape, minval=jnp.finfo(jnp.float64).tiny)


class GibbsState(NamedTuple):
    x: jnp.ndarray  # (N, d) the data
    assignment: jnp.ndarray  # (N,) cluster slot of each point
    counts: jnp.ndarray  # (K,) points per slot
    sx: jnp.ndarray  # (K, d) sum of points per slot
    sxx: jnp.ndarray  # (K, d, d) sum of outer products per slot
    pred: FactoredT  # the Eq. A.7 predictive per slot
    overflow: jnp.ndarray  # () a point found no empty slot: the block must be repeated with more slots


class GibbsInfo(NamedTuple):
    n_changed: jnp.ndarray  # points that moved to another cluster during the sweep (partition changes)
    n_births: jnp.ndarray  # new clusters opened
    n_deaths: jnp.ndarray  # clusters emptied


class GibbsKernel(NamedTuple):
    init: Callable  # (x (N, d), assignment (N,)) -> GibbsState
    step: Callable  # (key, GibbsState) -> (GibbsState, GibbsInfo): one sweep in random order
    point_conditional: Callable  # (GibbsState, i) -> normalized log p(c_i = slot | c_-i, x) of Eq. 2.82
    visit: Callable  # (key, GibbsState, order (M,)) -> (GibbsState, GibbsInfo): Eq. 2.82 for the points in order


def empty_slots(prior: NormalWishart, shape: tuple) -> tuple:
    """(counts, sx, sxx, pred) of empty slots, batch shape ``shape``: zero statistics and the prior predictive."""
    d = prior.dim
    counts, sx, sxx = jnp.zeros(shape), jnp.zeros(shape + (d,)), jnp.zeros(shape + (d, d))
    return counts, sx, sxx, predictive_cache(prior, counts, sx, sxx)


def compact(state: GibbsState, prior: NormalWishart) -> GibbsState:
    """The same partition with its occupied slots first, in their slot order (a stable compaction), and every
    empty slot reset to zero statistics and the prior predictive (a slot emptied by removing points keeps
    round-off in its sums). O(N + K d^2); the order of the clusters, which is all a sweep's draws depend on
    besides the keys, is unchanged."""
    occupied = state.counts > 0
    order = jnp.argsort(~occupied, stable=True)  # occupied slots, then empty ones, each in slot order
    slot_of = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0]))
    keep = occupied[order]
    empty = empty_slots(prior, ())

    def pack(a, e):
        return jnp.where(keep.reshape(keep.shape + (1,) * (a.ndim - 1)), a[order], e)

    counts, sx, sxx = (pack(a, e) for a, e in zip((state.counts, state.sx, state.sxx), empty[:3]))
    pred = jax.tree_util.tree_map(pack, state.pred, empty[3])
    return state._replace(assignment=slot_of[state.assignment].astype(state.assignment.dtype), counts=counts,
                          sx=sx, sxx=sxx, pred=pred)


def build_kernel(config: model.DPGMMConfig, n: int, d: int, capacity: int | None = None) -> GibbsKernel:
    """The collapsed Gibbs kernel of Eq. 2.82 for N = ``n`` points in d = ``d`` dimensions over ``capacity``
    cluster slots (default n: never overflows). ``step`` compacts the state (``compact``), then sweeps;
    ``visit`` and ``point_conditional`` take the slots as they are. The data live in the state, so a
    joint-distribution test can regenerate them between sweeps."""
    capacity = n if capacity is None else capacity
    prior = config.prior(d)
    log_alpha = jnp.log(config.alpha)

    def init(x, assignment) -> GibbsState:
        x = jnp.asarray(x, dtype=jnp.float64)
        assignment = jnp.asarray(assignment, dtype=jnp.int32)
        counts, sx, sxx = model.cluster_stats(x, assignment, capacity)
        return GibbsState(x, assignment, counts, sx, sxx, predictive_cache(prior, counts, sx, sxx),
                          jnp.asarray(False))

    def refresh(state: GibbsState, k, sign, xi) -> GibbsState:
        counts = state.counts.at[k].add(sign)
        sx = state.sx.at[k].add(sign * xi)
        sxx = state.sxx.at[k].add(sign * jnp.outer(xi, xi))
        slot = predictive_cache(prior, counts[k], sx[k], sxx[k])
        pred = jax.tree_util.tree_map(lambda a, v: a.at[k].set(v), state.pred, slot)
        return state._replace(counts=counts, sx=sx, sxx=sxx, pred=pred)

    def conditional_logits(state: GibbsState, xi):
        """Unnormalized log p(c_i = k | c_-i, x) of Eq. 2.82 over all slots (state without point i)."""
        occupied = state.counts > 0
        first_empty = jnp.argmin(occupied)
        prior_term = jnp.where(occupied, jnp.log(jnp.maximum(state.counts, 1.0)), -jnp.inf)
        prior_term = prior_term.at[first_empty].set(log_alpha)
        return prior_term + conjugate.factored_t_logpdf(state.pred, xi)

    def update_point(i, carry):
        state, key, info = carry
        key, sub = jax.random.split(key)
        xi = state.x[i]
        old = state.assignment[i]
        state = refresh(state, old, -1.0, xi)
        full = jnp.all(state.counts > 0)
        died = state.counts[old] == 0
        new = categorical_inverse_cdf(uniform(sub), conditional_logits(state, xi))
        born = state.counts[new] == 0
        state = refresh(state, new, 1.0, xi)
        state = state._replace(assignment=state.assignment.at[i].set(new), overflow=state.overflow | full)
        # a singleton re-seated alone in another empty slot keeps the partition: a relabelling, not a move
        moved = (new != old) & ~(died & born)
        info = GibbsInfo(info.n_changed + moved, info.n_births + (born & moved), info.n_deaths + (died & moved))
        return state, key, info

    def point_conditional(state: GibbsState, i):
        removed = refresh(state, state.assignment[i], -1.0, state.x[i])
        logits = conditional_logits(removed, state.x[i])
        return logits - jax.scipy.special.logsumexp(logits)

    def visit(key, state: GibbsState, order):
        zero = jnp.zeros((), dtype=jnp.int32)

        def body(j, carry):
            return update_point(order[j], carry)

        state, _, info = jax.lax.fori_loop(0, order.shape[0], body, (state, key, GibbsInfo(zero, zero, zero)))
        return state, info

    def step(key, state: GibbsState):
        key_order, key_points = jax.random.split(key)
        return visit(key_points, compact(state, prior), jax.random.permutation(key_order, n))

    return GibbsKernel(init, step, point_conditional, visit)


def log_joint_of_state(state: GibbsState, config: model.DPGMMConfig):
    """Collapsed log p(x, c) at a state, from its statistics."""
    prior = config.prior(state.sx.shape[-1])
    return model.log_joint_from_stats(state.counts, state.sx, state.sxx, config.alpha, prior)


def slots_for(k: int, minimum: int) -> int:
    """The capacity the runner keeps for ``k`` occupied clusters: the smallest power of two that holds k +
    max(4, k // 4) slots (the new-cluster slot and room for clusters opened during a block), at least
    ``minimum``."""
    return max(minimum, 1 << (k + max(4, k // 4) - 1).bit_length())


def _shapes(build: Callable, config: model.DPGMMConfig, n: int, d: int, capacity: int, chains: int,
            options: tuple):
    """The kernel of ``build``, and the shapes of the data, of (chains, N) assignments and of the chain-batched
    state that its ``init`` makes from them."""
    kernel = build(config, n, d, capacity, **dict(options))
    x = jax.ShapeDtypeStruct((n, d), jnp.float64)
    assignment = jax.ShapeDtypeStruct((chains, n), jnp.int32)
    return kernel, x, assignment, jax.eval_shape(jax.vmap(kernel.init, in_axes=(None, 0)), x, assignment)


@functools.lru_cache(maxsize=16)
def _compiled_block(build: Callable, config: model.DPGMMConfig, n: int, d: int, capacity: int, block: int,
                    chains: int, options: tuple):
    """The function running ``block`` iterations of every chain of the kernel ``build(config, n, d, capacity,
    **options)``, compiled ahead of time (cached: a repeated run with the same shapes compiles nothing; warm-up
    and kept draws run the same compiled block)."""
    kernel, _, _, states = _shapes(build, config, n, d, capacity, chains, options)

    def one_iteration(carry, _):
        key, state = carry
        key, sub = jax.random.split(key)
        state, info = kernel.step(sub, state)
        record = (state.assignment, jnp.sum(state.counts > 0), log_joint_of_state(state, config), info)
        return (key, state), record

    def run_block(keys, states):
        def per_chain(key, state):
            return jax.lax.scan(one_iteration, (key, state), None, length=block)

        (keys, states), records = jax.vmap(per_chain)(keys, states)
        return keys, states, records

    keys = jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(0), chains))
    # numpyro's argument checks of the distributions a kernel builds (the sub-cluster sampler's Wishart draws)
    # cannot act on traced values, but would run their own constant operations eagerly, each compiled apart
    with numpyro.validation_enabled(False):
        lowered = jax.jit(run_block).lower(keys, states)
    return lowered.compile()


@functools.lru_cache(maxsize=16)
def _compiled_init(build: Callable, config: model.DPGMMConfig, n: int, d: int, capacity: int, chains: int,
                   options: tuple):
    """The kernel's ``init`` batched over chains ((N, d) data, (chains, N) assignments), compiled ahead of time
    (cached)."""
    kernel, x, assignment, _ = _shapes(build, config, n, d, capacity, chains, options)
    return jax.jit(jax.vmap(kernel.init, in_axes=(None, 0))).lower(x, assignment).compile()


@functools.lru_cache(maxsize=16)
def _empty_slot(config: model.DPGMMConfig, d: int):
    """``empty_slots`` of one slot as numpy arrays, computed by a compiled function (cached)."""
    return tuple(np.asarray(a) for a in jax.tree_util.tree_leaves(
        jax.jit(lambda: empty_slots(config.prior(d), ()))()))


def resize(states: GibbsState, new: int, empty: tuple) -> GibbsState:
    """Chain-batched states with their occupied slots first, in slot order (as ``compact`` orders them), cut or
    padded to ``new`` slots (which must hold every chain's clusters); the slots past the clusters get the empty
    slot ``empty`` (``_empty_slot``'s leaves). Plain numpy on the host: O(chains (N + slots d^2)), nothing to
    compile. A kernel's step compacts its state first, so resizing changes no draw."""
    counts = np.asarray(states.counts)
    chains, old = counts.shape
    order = np.argsort(counts <= 0, axis=1, kind="stable")  # occupied slots, then empty ones, each in slot order
    slot_of = np.argsort(order, axis=1)
    m = min(old, new)
    keep = np.take_along_axis(counts > 0, order[:, :m], axis=1)
    rows = np.arange(chains)[:, None]

    def pack(a, e):
        a = np.asarray(a)[rows, order[:, :m]]
        e = np.broadcast_to(e, (chains, new) + a.shape[2:])
        return jnp.asarray(np.concatenate([np.where(keep.reshape(keep.shape + (1,) * (a.ndim - 2)), a,
                                                    e[:, :m]), e[:, m:]], axis=1))

    stats = jax.tree_util.tree_leaves((states.counts, states.sx, states.sxx, states.pred))
    leaves = [pack(a, e) for a, e in zip(stats, empty)]
    pred = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(states.pred), leaves[3:])
    assignment = jnp.asarray(slot_of[rows, np.asarray(states.assignment)].astype(np.int32))
    return states._replace(assignment=assignment, counts=leaves[0], sx=leaves[1], sxx=leaves[2], pred=pred)


def check_initial_assignment(initial_assignment, n: int) -> np.ndarray:
    """``initial_assignment`` as a (chains, N) int32 array; ValueError unless it is one, with labels >= 0."""
    a = np.asarray(initial_assignment)
    if a.ndim != 2 or a.shape[1] != n or a.shape[0] < 1:
        raise ValueError(f"initial_assignment: must be a (chains, {n}) array (a label per chain and point), got "
                         f"shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer) or a.min() < 0:
        raise ValueError("initial_assignment: must hold integer cluster labels >= 0")
    return a.astype(np.int32)


@runs_in_x64
def run_chains(build: Callable, x, config: model.DPGMMConfig, initial_assignment, *, warmup: int, draws: int,
               seed: int, block: int, capacity: int, progress: bool, desc: str, options: tuple = ()):
    """Run the chains of the kernel ``build`` makes (from ``initial_assignment`` (chains, N)) for ``warmup`` +
    ``draws`` iterations in blocks. The chains start with max(``capacity``, largest label + 2) cluster slots;
    after each block the slots are resized (``resize``) to ``slots_for`` the most
    clusters a chain holds, at least ``capacity``, when the clusters no longer fit or when fewer than half the
    slots would hold them (a cluster count that wavers does not resize every block), and a block in which a
    point found no empty slot is repeated from its start, with the same keys, with more. The kernel's step must
    compact its state first, so that none of this changes a draw.

    Returns a ``runner.Draws``: posterior assignment (relabelled by first appearance), n_clusters and log_joint,
    sample_stats the kernel's info fields, (chain, draw, ...) numpy arrays; attrs sampling_seconds,
    compile_seconds (the seconds this run spent compiling: 0 for the functions an earlier run in this process
    compiled, the resized blocks included), interrupted and the final capacity; last_state the chain-batched
    state after the last block run (slots not relabelled; a last block that runs past ``draws`` has its surplus
    iterations dropped from the draws, not from the state) and ``extra["rng_key"]`` the per-chain keys that
    continue from it. A KeyboardInterrupt stops at the end of the current block and keeps the draws made.
    """
    x = jnp.asarray(x, dtype=jnp.float64)
    n, d = x.shape
    initial_assignment = check_initial_assignment(initial_assignment, n)
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
        raise ValueError(f"capacity: must be an integer >= 1, got {capacity!r}")
    chains = initial_assignment.shape[0]
    minimum = int(capacity)
    capacity = max(minimum, int(initial_assignment.max()) + 2)
    spent = {"compiling": 0.0}  # seconds spent getting compiled functions (nothing when cached)

    def compiled(get, *args):
        start = time.perf_counter()
        function = get(*args)
        spent["compiling"] += time.perf_counter() - start
        return function

    init = compiled(_compiled_init, build, config, n, d, capacity, chains, options)
    current = {"run": compiled(_compiled_block, build, config, n, d, capacity, block, chains, options)}
    compile_seconds = spent["compiling"]
    states = init(x, jnp.asarray(initial_assignment))
    keys = jax.random.split(jax.random.PRNGKey(seed), chains)

    def resized(states: GibbsState, new: int) -> GibbsState:
        empty = compiled(_empty_slot, config, d)
        current["run"] = compiled(_compiled_block, build, config, n, d, new, block, chains, options)
        return resize(states, new, empty)

    def advance(carry):
        keys, states = carry
        while True:
            new_keys, new_states, records = current["run"](keys, states)
            slots = states.counts.shape[1]
            n_clusters = np.asarray(records[1])  # (chains, block), read on the host
            if np.any(np.asarray(new_states.overflow)):  # repeat the block from its start, same keys, more slots
                states = resized(states, slots_for(max(int(n_clusters.max()), slots), minimum))
                continue
            target = slots_for(int(n_clusters[:, -1].max()), minimum)
            if target > slots or 2 * target < slots:
                new_states = resized(new_states, target)
            return (new_keys, new_states), records

    out = run_blocks(advance, (keys, states), warmup=warmup, draws=draws, block=block, desc=desc, unit="iteration",
                     progress=progress)
    assignment, n_clusters, log_joint, info = out.records
    keys, states = out.state
    recompiling = spent["compiling"] - compile_seconds
    posterior = {"assignment": relabel_by_first_appearance(assignment), "n_clusters": n_clusters,
                 "log_joint": log_joint}
    attrs = {"sampling_seconds": float(out.seconds - recompiling), "compile_seconds": float(spent["compiling"]),
             "interrupted": int(out.interrupted), "capacity": int(states.counts.shape[1])}
    return Draws(posterior, info._asdict(), attrs, last_state=states, extra={"rng_key": keys})


@runs_in_x64
def sample_gibbs(x, config: model.DPGMMConfig, *, chains=4, draws=1000, warmup=200, seed=0, progress=True,
                 block=25, initial_assignment=None, capacity=32):
    """Run ``chains`` collapsed Gibbs chains (vmapped) for ``warmup`` + ``draws`` sweeps (``run_chains``).

    Chains start from independent CRP(alpha) draws (over-dispersed starts for R-hat) unless
    ``initial_assignment`` (chains, N) is given; ``capacity`` is the fewest cluster slots kept. Returns a
    ``runner.Draws`` (``run_chains``): posterior assignment (relabelled by first appearance), n_clusters,
    log_joint; sample_stats the GibbsInfo fields; attrs sampling_seconds, compile_seconds, interrupted,
    capacity; the final GibbsState as last_state.
    """
    x = np.asarray(x, dtype=float)
    if initial_assignment is None:
        rng = np.random.default_rng(seed)
        initial_assignment = np.stack([crp_sample(rng, x.shape[0], config.alpha) for _ in range(chains)])
    return run_chains(build_kernel, x, config, initial_assignment, warmup=warmup, draws=draws, seed=seed,
                      block=block, capacity=capacity, progress=progress,
                      desc=f"collapsed Gibbs ({chains} chains)")


MEMORY_SLOTS = 64  # the cluster slots ``memory_bytes_needed`` allows for (the samplers start at 32 and grow)


def memory_bytes_needed(sampler: str, n: int, d: int, chains: int, draws: int, truncation: int) -> int:
    """A rough upper estimate of the memory a run needs: the kept assignments (int64, and their relabelled
    copy), and the largest per-iteration arrays (N x ``MEMORY_SLOTS`` log-densities for the sub-cluster
    sampler, the (chain, draw, N, T) assignment conditionals for NUTS)."""
    capacity = MEMORY_SLOTS
    kept = 2 * 8 * chains * draws * n
    state = 8 * chains * (n * d + capacity * d * d * 3)
    work = {
        "exact": 0,
        "subcluster": 8 * chains * n * (4 * capacity + 3 * d * d),
        "numpyro": 8 * 3 * chains * draws * n * truncation,
    }[sampler]
    return kept + state + work


def memory_bytes_available() -> int:
    """Physical memory of this machine."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(sampler: str, n: int, d: int, chains: int, draws: int, truncation: int) -> None:
    """ValueError, before any sampling, when ``memory_bytes_needed`` exceeds 80 % of the machine's memory."""
    need, have = memory_bytes_needed(sampler, n, d, chains, draws, truncation), memory_bytes_available()
    if need > 0.8 * have:
        raise ValueError(f"data: {n} points in {d} dimensions with {chains} chains and {draws} draws need about "
                         f"{need / 2**30:.1f} GiB for sampler {sampler!r}, more than this machine's "
                         f"{have / 2**30:.1f} GiB allow; use fewer chains or draws, or a subset of the points")


NUTS_MAX_TREE_DEPTH = (6, 10)
"""NUTS' largest tree depth during warm-up and after it. Until warm-up's first mass-matrix window closes the
mass matrix is the identity, and the coordinates of occupied and empty components differ in posterior scale by
one to two orders of magnitude, so uncapped trees take hundreds of leapfrog steps (up to 2^10) per iteration for
draws that are discarded. Capped at 2^6 (63 steps) the warm-up still adapts: on the default data the kept
draws then take 30-50 steps on average, at numpyro's default depth limit of 10."""


@runs_in_x64
def sample_nuts(x, config: model.DPGMMConfig, *, chains=4, draws=1000, warmup=500, seed=0, progress=True,
                block=50):
    """NUTS on the truncated stick-breaking model (``runner.run_kernel``: chains vectorized, blocks of ``block``
    iterations compiled ahead of time, a KeyboardInterrupt keeps the finished blocks; trees as deep as
    ``NUTS_MAX_TREE_DEPTH``), then the assignments from their conditional per draw. Returns a ``runner.Draws``:
    posterior the twin's sites (sticks, weights, precision_std, mean_std, precision_tril, mean) followed by the
    variables of ``sample_gibbs`` (assignment, n_clusters, log_joint on the exact collapsed scale); sample_stats
    NUTS' own statistics as ``az.from_numpyro`` names them (``runner.numpyro_stats``): acceptance_rate,
    step_size, tree_depth, n_steps, diverging, energy and lp; attrs sampling_seconds (the conditional
    assignments included), warmup_seconds, compile_seconds, interrupted.
    """
    x = jnp.asarray(x, dtype=jnp.float64)
    _n, d = x.shape
    prior = config.prior(d)
    key_assign = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    out = run_kernel(NUTS(model.dpgmm, max_tree_depth=NUTS_MAX_TREE_DEPTH), chains=chains, draws=draws,
                     warmup=warmup, seed=seed, model_args=(x,),
                     model_kwargs={"alpha": config.alpha, "prior": prior, "truncation": config.truncation},
                     progress=progress, block=block, desc=f"NUTS ({chains} chains)")
    start = time.perf_counter()
    assignment, n_clusters, log_joint = (np.asarray(a) for a in
                                         _conditional_assignments(key_assign, x, out.posterior, config))
    posterior = {**out.posterior, "assignment": relabel_by_first_appearance(assignment), "n_clusters": n_clusters,
                 "log_joint": log_joint}
    attrs = {**out.attrs, "sampling_seconds": out.attrs["sampling_seconds"] + time.perf_counter() - start}
    return out._replace(posterior=posterior, attrs=attrs)


@functools.partial(jax.jit, static_argnums=3)
def _conditional_assignments(key, x, samples, config: model.DPGMMConfig):
    """Per draw of the twin's parameters: the assignments drawn from their conditional, the occupied clusters
    and the collapsed log p(x, c) of the exact model."""
    logp = model.assignment_log_probs(x, samples["weights"], samples["mean"], samples["precision_tril"])
    assignment = jax.random.categorical(key, logp, axis=-1)
    counts, sx, sxx = model.cluster_stats(x, assignment, config.truncation)
    prior = config.prior(x.shape[-1])
    return assignment, jnp.sum(counts > 0, axis=-1), model.log_joint_from_stats(counts, sx, sxx, config.alpha, prior)
