"""Posterior inference for the DP Gaussian mixture (thesis Sec. 2.5.1): the hand-written collapsed Gibbs sampler
over the Chinese-restaurant representation, and NUTS on the truncated stick-breaking twin.

Collapsed Gibbs (Eq. 2.82). A sweep visits the points in a random order; point i leaves its cluster and rejoins
an occupied cluster k with probability proportional to n_k t(x_i | x[k]) or a new one with probability
proportional to alpha t(x_i | prior), the t densities being the normal-Wishart predictives of Eq. A.7. The state
keeps, per cluster slot, the sufficient statistics (n, sum x, sum x x^T) and the inverse Cholesky factor of
the predictive scale, so moving a point refreshes two slots (O(d^3)) and evaluates all slots in one vectorized
matrix-vector product. There are N slots, so a new cluster always has room and the kernel is exact. Empty slots all carry
the prior predictive; only the first empty slot is offered as "the new cluster".

The sampler follows blackjax's shape: ``build_kernel(config, n, d)`` returns ``init(x, assignment) -> GibbsState``
and ``step(key, state) -> (GibbsState, GibbsInfo)``; chains are vmapped and sweeps run in jitted blocks.
"""

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import gammaln
from numpyro.infer import MCMC, NUTS
from tqdm.auto import tqdm

from spatialzoo.models import dpgmm as model
from spatialzoo.models.conjugate import nw_predictive
from spatialzoo.models.processes import crp_sample, relabel_by_first_appearance


class GibbsState(NamedTuple):
    x: jnp.ndarray  # (N, d) the data
    assignment: jnp.ndarray  # (N,) cluster slot of each point
    counts: jnp.ndarray  # (K,) points per slot
    sx: jnp.ndarray  # (K, d) sum of points per slot
    sxx: jnp.ndarray  # (K, d, d) sum of outer products per slot
    df: jnp.ndarray  # (K,) predictive degrees of freedom (Eq. A.7)
    loc: jnp.ndarray  # (K, d) predictive location
    whiten: jnp.ndarray  # (K, d, d) inverse Cholesky factor W of the predictive scale: maha = |W (x - loc)|^2
    log_norm: jnp.ndarray  # (K,) the x-independent part of log t (Eq. A.8)


class GibbsInfo(NamedTuple):
    n_changed: jnp.ndarray  # points that moved to another cluster during the sweep (partition changes)
    n_births: jnp.ndarray  # new clusters opened
    n_deaths: jnp.ndarray  # clusters emptied


class GibbsKernel(NamedTuple):
    init: callable  # (x (N, d), assignment (N,)) -> GibbsState
    step: callable  # (key, GibbsState) -> (GibbsState, GibbsInfo): one sweep in random order
    point_conditional: callable  # (GibbsState, i) -> normalized log p(c_i = slot | c_-i, x) of Eq. 2.82


def build_kernel(config: model.DPGMMConfig, n: int, d: int) -> GibbsKernel:
    """The collapsed Gibbs kernel of Eq. 2.82 for N = ``n`` points in d = ``d`` dimensions (the data live in
    the state, so a joint-distribution test can regenerate them between sweeps)."""
    prior = config.prior(d)
    log_alpha = jnp.log(config.alpha)

    def predictive_cache(counts, sx, sxx):
        df, loc, scale = nw_predictive(prior, counts, sx, sxx)
        chol = jnp.linalg.cholesky(scale)
        eye = jnp.broadcast_to(jnp.eye(d), chol.shape)
        whiten = solve_triangular(chol, eye, lower=True)
        half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
        log_norm = gammaln((df + d) / 2) - gammaln(df / 2) - half_logdet - 0.5 * d * jnp.log(df * jnp.pi)
        return df, loc, whiten, log_norm

    def init(x, assignment) -> GibbsState:
        x = jnp.asarray(x, dtype=jnp.float64)
        assignment = jnp.asarray(assignment, dtype=jnp.int32)
        counts, sx, sxx = model.cluster_stats(x, assignment, n)
        return GibbsState(x, assignment, counts, sx, sxx, *predictive_cache(counts, sx, sxx))

    def refresh(state: GibbsState, k, sign, xi) -> GibbsState:
        counts = state.counts.at[k].add(sign)
        sx = state.sx.at[k].add(sign * xi)
        sxx = state.sxx.at[k].add(sign * jnp.outer(xi, xi))
        df, loc, whiten, log_norm = predictive_cache(counts[k], sx[k], sxx[k])
        return state._replace(counts=counts, sx=sx, sxx=sxx, df=state.df.at[k].set(df),
                              loc=state.loc.at[k].set(loc), whiten=state.whiten.at[k].set(whiten),
                              log_norm=state.log_norm.at[k].set(log_norm))

    def log_predictive(state: GibbsState, xi):
        white = jnp.einsum("kij,kj->ki", state.whiten, xi - state.loc)
        maha = jnp.sum(white**2, axis=-1)
        return state.log_norm - 0.5 * (state.df + d) * jnp.log1p(maha / state.df)

    def conditional_logits(state: GibbsState, xi):
        """Unnormalized log p(c_i = k | c_-i, x) of Eq. 2.82 over all slots (state without point i)."""
        occupied = state.counts > 0
        first_empty = jnp.argmin(occupied)
        prior_term = jnp.where(occupied, jnp.log(jnp.maximum(state.counts, 1.0)), -jnp.inf)
        prior_term = prior_term.at[first_empty].set(log_alpha)
        return prior_term + log_predictive(state, xi)

    def update_point(i, carry):
        state, key, info = carry
        key, sub = jax.random.split(key)
        xi = state.x[i]
        old = state.assignment[i]
        state = refresh(state, old, -1.0, xi)
        died = state.counts[old] == 0
        logits = conditional_logits(state, xi)
        new = jax.random.categorical(sub, logits).astype(state.assignment.dtype)
        born = state.counts[new] == 0
        state = refresh(state, new, 1.0, xi)
        state = state._replace(assignment=state.assignment.at[i].set(new))
        # a singleton re-seated alone in another empty slot keeps the partition: a relabelling, not a move
        moved = (new != old) & ~(died & born)
        info = GibbsInfo(info.n_changed + moved, info.n_births + (born & moved), info.n_deaths + (died & moved))
        return state, key, info

    def point_conditional(state: GibbsState, i):
        removed = refresh(state, state.assignment[i], -1.0, state.x[i])
        logits = conditional_logits(removed, state.x[i])
        return logits - jax.scipy.special.logsumexp(logits)

    def step(key, state: GibbsState):
        key_order, key_points = jax.random.split(key)
        order = jax.random.permutation(key_order, n)
        zero = jnp.zeros((), dtype=jnp.int32)

        def body(j, carry):
            return update_point(order[j], carry)

        state, _, info = jax.lax.fori_loop(0, n, body, (state, key_points, GibbsInfo(zero, zero, zero)))
        return state, info

    return GibbsKernel(init, step, point_conditional)


def log_joint_of_state(state: GibbsState, config: model.DPGMMConfig):
    """Collapsed log p(x, c) at a Gibbs state, from its incremental statistics."""
    prior = config.prior(state.sx.shape[-1])
    return model.log_joint_from_stats(state.counts, state.sx, state.sxx, config.alpha, prior)


def _n_clusters(state: GibbsState):
    return jnp.sum(state.counts > 0)


@functools.lru_cache(maxsize=8)
def _block_runner(config: model.DPGMMConfig, n: int, d: int, block: int):
    """The kernel and a jitted function running ``block`` sweeps of every chain (cached: repeated runs on data
    of the same shape do not recompile)."""
    kernel = build_kernel(config, n, d)

    def one_sweep(carry, _):
        key, state = carry
        key, sub = jax.random.split(key)
        state, info = kernel.step(sub, state)
        record = (state.assignment, _n_clusters(state), log_joint_of_state(state, config), info)
        return (key, state), record

    @jax.jit
    def run_block(keys, states):
        def per_chain(key, state):
            return jax.lax.scan(one_sweep, (key, state), None, length=block)

        (keys, states), records = jax.vmap(per_chain)(keys, states)
        return keys, states, records

    return kernel, run_block


def sample_gibbs(x, config: model.DPGMMConfig, *, chains=4, draws=1000, warmup=200, seed=0, progress=True,
                 block=25, initial_assignment=None):
    """Run ``chains`` collapsed Gibbs chains (vmapped) for ``warmup`` + ``draws`` sweeps.

    Chains start from independent CRP(alpha) draws (over-dispersed starts for R-hat) unless
    ``initial_assignment`` (chains, N) is given. Returns a dict of (chain, draw, ...) numpy arrays:
    assignment (relabelled by first appearance), n_clusters, log_joint, and the GibbsInfo fields; plus
    ``sampling_seconds``. A KeyboardInterrupt stops at the end of the current block and keeps the draws made.
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    kernel, run_block = _block_runner(config, n, x.shape[1], block)
    rng = np.random.default_rng(seed)
    if initial_assignment is None:
        initial_assignment = np.stack([crp_sample(rng, n, config.alpha) for _ in range(chains)])
    states = jax.vmap(kernel.init, in_axes=(None, 0))(jnp.asarray(x), jnp.asarray(initial_assignment))
    keys = jax.random.split(jax.random.PRNGKey(seed), chains)
    total = warmup + draws
    kept = []
    start = time.perf_counter()
    bar = tqdm(total=total, desc=f"collapsed Gibbs ({chains} chains)", unit="sweep", disable=not progress)
    done = 0
    try:
        while done < total:
            keys, states, records = run_block(keys, states)
            records = jax.tree_util.tree_map(np.asarray, records)
            first_kept = max(warmup - done, 0)
            if first_kept < block:
                kept.append(jax.tree_util.tree_map(lambda a, s=first_kept: a[:, s:], records))
            bar.update(min(block, total - done))
            done += block
    except KeyboardInterrupt:
        bar.write("interrupted: keeping the draws made so far")
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    if not kept:
        raise KeyboardInterrupt("interrupted before the first draw after warm-up")
    assignment, n_clusters, log_joint, info = jax.tree_util.tree_map(
        lambda *parts: np.concatenate(parts, axis=1)[:, :draws], *kept
    )
    return {
        "assignment": relabel_by_first_appearance(assignment),
        "n_clusters": n_clusters,
        "log_joint": log_joint,
        **info._asdict(),
        "sampling_seconds": seconds,
    }


def sample_nuts(x, config: model.DPGMMConfig, *, chains=4, draws=1000, warmup=500, seed=0, progress=True,
                chunk=None):
    """NUTS on the truncated stick-breaking model, then the assignments from their conditional per draw.

    Chains run vectorized; after warm-up the draws are taken in chunks (a KeyboardInterrupt keeps the finished
    chunks). Returns the same variables as ``sample_gibbs`` (log_joint on the exact collapsed scale) plus
    NUTS' own statistics: diverging, n_steps, acceptance_rate, energy, step_size.
    """
    x = jnp.asarray(x, dtype=jnp.float64)
    _n, d = x.shape
    prior = config.prior(d)
    kernel = NUTS(model.dpgmm)
    chunk = chunk or max(1, min(draws, 250))
    mcmc = MCMC(kernel, num_warmup=warmup, num_samples=chunk, num_chains=chains, chain_method="vectorized",
                progress_bar=progress)
    kwargs = {"alpha": config.alpha, "prior": prior, "truncation": config.truncation}
    fields = ("diverging", "num_steps", "accept_prob", "energy", "adapt_state.step_size")
    key, key_assign = jax.random.split(jax.random.PRNGKey(seed))
    start = time.perf_counter()
    mcmc.warmup(key, x, extra_fields=fields, **kwargs)
    samples, extras = [], []
    bar = tqdm(total=draws, desc=f"NUTS draws ({chains} chains)", unit="draw", disable=not progress)
    try:
        taken = 0
        while taken < draws:
            mcmc.num_samples = min(chunk, draws - taken)
            mcmc.run(mcmc.post_warmup_state.rng_key, x, extra_fields=fields, **kwargs)
            mcmc.post_warmup_state = mcmc.last_state
            samples.append(mcmc.get_samples(group_by_chain=True))
            extras.append(mcmc.get_extra_fields(group_by_chain=True))
            taken += mcmc.num_samples
            bar.update(mcmc.num_samples)
    except KeyboardInterrupt:
        bar.write("interrupted: keeping the draws made so far")
    finally:
        bar.close()
    if not samples:
        raise KeyboardInterrupt("interrupted before the first NUTS draw")
    samples = {k: jnp.concatenate([s[k] for s in samples], axis=1) for k in samples[0]}
    extras = {k: np.concatenate([np.asarray(e[k]) for e in extras], axis=1) for k in extras[0]}
    assignment = np.asarray(_conditional_assignments(key_assign, x, samples))
    seconds = time.perf_counter() - start
    counts, sx, sxx = model.cluster_stats(x, jnp.asarray(assignment), config.truncation)
    log_joint = model.log_joint_from_stats(counts, sx, sxx, config.alpha, prior)
    return {
        "assignment": relabel_by_first_appearance(assignment),
        "n_clusters": np.asarray(jnp.sum(counts > 0, axis=-1)),
        "log_joint": np.asarray(log_joint),
        "diverging": extras["diverging"],
        "n_steps": extras["num_steps"],
        "acceptance_rate": extras["accept_prob"],
        "energy": extras["energy"],
        "step_size": extras["adapt_state.step_size"],
        "sampling_seconds": seconds,
    }


@jax.jit
def _conditional_assignments(key, x, samples):
    logp = model.assignment_log_probs(x, samples["weights"], samples["mean"], samples["precision_tril"])
    return jax.random.categorical(key, logp, axis=-1)
