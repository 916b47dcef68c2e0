"""A parallel sub-cluster split/merge sampler for the DP Gaussian mixture (thesis Sec. 2.5.1), after Chang & Fisher
(2013), "Parallel sampling of DP mixture models using sub-cluster splits" (NIPS), made exact.

One iteration (``step``) is three kernels, each leaving the collapsed posterior p(c | x) of Eq. 2.82 invariant:

1. Restricted Gibbs over all points at once (C&F's restricted sampler). Given the partition, draw the weights of the
   occupied clusters (pi_1..pi_K, pi_rest) ~ Dir(n_1, ..., n_K, alpha) and each cluster's Gaussian from its
   normal-Wishart posterior (App. A.1, Eqs. A.3-A.6); then propose every c_i from pi_k N(x_i | mu_k, Lambda_k^-1)
   over the K occupied clusters (pi_rest only rescales the weights and drops out). With the weights and
   Gaussians as auxiliary variables, p(c, pi, theta) divided by this proposal depends on c only through the set
   of occupied clusters, so the proposal is accepted exactly when it empties no cluster. Accepting it always is
   not invariant on its own (from two singletons a K = 2 -> 1 move has no way back); here the points are split
   into ``blocks`` interleaved blocks, each accepted (Metropolis-Hastings, probability 1 or 0) in turn, so a
   dying cluster holds back only the block of its last point.
2. ``moves`` split/merge Metropolis-Hastings proposals (C&F Sec. 5.3). A uniformly chosen cluster is split, or a
   uniformly chosen pair merged (probability 1/2 each). The split comes from sub-clusters: the cluster's points
   (or, for a merge, the union of the pair) get two sub-clusters with Dir(alpha/2, alpha/2) weights, started at
   two random anchor points and refined by ``launch_sweeps`` sweeps of assignment to the likelier sub-cluster
   (weight (m_h + alpha/2) times the Eq. A.7 predictive), the best of ``restarts`` such launches kept; each point
   then takes its sub-cluster's side with probability p_i = 1 - ``flip``. The statistics of these points S are
   the state's (the cluster's, or the sum of the pair's): a launch sweep sums only its right sub-cluster's from
   the points (the left one's is the difference), and so does the proposal for its right part. The target ratio
   is C&F's Hastings ratio for a split (``models.dpgmm.cluster_log_score``; the marginals of App. A.1),

       H = alpha Gamma(n_A) p(x_A) Gamma(n_B) p(x_B) / (Gamma(n_S) p(x_S)),

   and its inverse for a merge. C&F's sub-clusters persist between iterations, which leaves the split
   proposal's density unknown; here they are rebuilt from S and fresh randomness for every proposal, so the
   density of a split {A, B} of S given the sub-clusters is q = prod_i p_i(A -> l, B -> r) + (A, B swapped), and
   the exact ratios (the pair chosen with probability 2 / (K (K - 1)), a cluster with 1 / K) are

       split of S into A, B among K clusters:    H * 2 / ((K + 1) q)
       merge of A, B into S among K clusters:    K q / (2 H)

   (Jain & Neal 2004's argument: the sub-clusters depend only on S, the same for a split and its reverse).
3. Collapsed Gibbs (Eq. 2.82) at ceil(``gibbs_fraction`` N) points (consecutive indices from a random start,
   chosen independently of the state): the only kernel that opens or closes clusters point by point, so
   singletons (outliers) can appear and vanish, which the restricted step forbids.

The state is the collapsed sampler's ``GibbsState`` and the runner is ``spatialzoo.inference.dpgmm.run_chains``:
``step`` first compacts the state (``dpgmm.compact``: occupied slots first, in their order), and every draw uses
per-slot keys or per-point uniforms, so the slots' capacity, and the runner's resizing of it, change no draw.
Chains start from one cluster holding every point; splits build the clusters (merges of fragments are rare: the
reverse split must recreate them).
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from spatialzoo import runs_in_x64
from spatialzoo.inference import dpgmm as collapsed
from spatialzoo.inference.dpgmm import GibbsState, categorical_inverse_cdf, uniform
from spatialzoo.models import conjugate
from spatialzoo.models import dpgmm as model


class SubclusterInfo(NamedTuple):
    n_moved: jnp.ndarray  # points the restricted Gibbs step moved to another cluster
    n_blocked: jnp.ndarray  # restricted Gibbs blocks refused because they would have emptied a cluster
    n_splits: jnp.ndarray  # accepted splits
    n_merges: jnp.ndarray  # accepted merges
    n_changed: jnp.ndarray  # points the collapsed Gibbs visits moved


class Proposal(NamedTuple):
    assignment: jnp.ndarray  # (N,) the proposed assignment (the current one where nothing is proposed)
    counts: jnp.ndarray  # (K,) and its statistics
    sx: jnp.ndarray
    sxx: jnp.ndarray
    log_target_ratio: jnp.ndarray  # log p(c' | x) - log p(c | x)
    log_proposal_ratio: jnp.ndarray  # log q(c | c') - log q(c' | c)
    is_split: jnp.ndarray  # () a split (else a merge) was proposed
    valid: jnp.ndarray  # () the proposal changes the partition


class SubclusterKernel(NamedTuple):
    init: Callable  # (x (N, d), assignment (N,)) -> GibbsState
    step: Callable  # (key, GibbsState) -> (GibbsState, SubclusterInfo): one iteration
    restricted_gibbs: Callable  # (key, GibbsState) -> (assignment, n_moved, n_blocked): kernel 1
    propose: Callable  # (key, GibbsState) -> Proposal: kernel 2's proposal with its Hastings terms
    launch: Callable  # (key, member (N,), member's (n, sx, sxx), x) -> (N, 2): kernel 2's sub-cluster sides


def build_kernel(config: model.DPGMMConfig, n: int, d: int, capacity: int | None = None, *, moves: int = 3,
                 gibbs_fraction: float = 0.05, blocks: int = 64, launch_sweeps: int = 4,
                 restarts: int = 2, flip: float = 1e-3) -> SubclusterKernel:
    """The sub-cluster kernel for N = ``n`` points in d = ``d`` dimensions over ``capacity`` slots (default n)."""
    capacity = n if capacity is None else capacity
    gibbs = collapsed.build_kernel(config, n, d, capacity)
    prior = config.prior(d)
    alpha = config.alpha
    n_blocks = min(blocks, n)
    block_of = np.arange(n) % n_blocks  # numpy constants: jnp would compile each operation on its own
    n_visits = int(np.ceil(gibbs_fraction * n))
    slots = np.arange(capacity)
    points = np.arange(n)

    def restricted_gibbs(key, state: GibbsState):
        key_theta, key_weight, key_u = jax.random.split(key, 3)

        def slot_draws(s, counts, sx, sxx):
            return conjugate.nw_posterior_sample(jax.random.fold_in(key_theta, s), prior, counts, sx, sxx)

        mean, tril = jax.vmap(slot_draws)(slots, state.counts, state.sx, state.sxx)
        # the Dirichlet weights unnormalized, Gamma(n_k, 1) each: the sum of one Exp(1) per point of cluster k
        # (n_k is an integer; empty slots get 0)
        weights = jax.ops.segment_sum(jax.random.exponential(key_weight, (n,)), state.assignment, capacity)
        logits = model.assignment_log_probs(state.x, weights, mean, tril)
        proposal = categorical_inverse_cdf(uniform(key_u, (n,)), logits)
        ones = jnp.ones(n)
        arrive = jax.ops.segment_sum(ones, block_of * capacity + proposal, n_blocks * capacity)
        leave = jax.ops.segment_sum(ones, block_of * capacity + state.assignment, n_blocks * capacity)

        def accept(counts, delta):
            new = counts + delta
            ok = jnp.all((counts == 0) | (new > 0))
            return jnp.where(ok, new, counts), ok

        _, ok = jax.lax.scan(accept, state.counts, (arrive - leave).reshape(n_blocks, capacity))
        assignment = jnp.where(ok[block_of], proposal, state.assignment)
        return assignment, jnp.sum(assignment != state.assignment), jnp.sum(~ok)

    def weighted_stats(w, x):
        return jnp.sum(w), w @ x, (x * w[:, None]).T @ x

    def launch(key, member, total, x):
        """log p_i(left), log p_i(right) (N, 2): each point of ``member`` on the side of its sub-cluster with
        probability 1 - ``flip``. Of ``restarts`` launches (two random anchors, then ``launch_sweeps`` sweeps of
        assignment to the likelier sub-cluster) the one with the highest sub-cluster joint is kept. ``total``:
        the statistics (n, sx, sxx) of ``member``, held by the state; each sweep sums the right sub-cluster's
        from its points and takes the left one's as the difference."""
        w = member.astype(x.dtype)

        def sides(right_stats):
            return tuple(jnp.stack([t - r, r]) for t, r in zip(total, right_stats))

        def sweep(_, carry):
            counts, sx, sxx = sides(carry[1])
            pred = collapsed.predictive_cache(prior, counts, sx, sxx)
            scores = jnp.log(counts + alpha / 2) + collapsed.log_predictive_points(pred, x)
            right = jnp.argmax(scores, axis=-1).astype(x.dtype)
            return right, weighted_stats(w * right, x)

        def one(key):
            g = jax.random.gumbel(key, (n,))
            first = jnp.argmax(jnp.where(member, g, -jnp.inf))
            second = jnp.argmax(jnp.where(member & (points != first), g, -jnp.inf))
            right = (jnp.sum((x - x[second]) ** 2, -1) < jnp.sum((x - x[first]) ** 2, -1)).astype(x.dtype)
            right, right_stats = jax.lax.fori_loop(0, launch_sweeps, sweep, (right, weighted_stats(w * right, x)))
            return right, jnp.sum(model.cluster_log_score(*sides(right_stats), alpha, prior))

        rights, scores = jax.vmap(one)(jax.random.split(key, restarts))
        right = rights[jnp.argmax(scores)]
        return jnp.where(jnp.stack([1.0 - right, right], axis=-1) > 0, jnp.log1p(-flip), jnp.log(flip))

    def propose(key, state: GibbsState) -> Proposal:
        key_pick, key_type, key_launch, key_side = jax.random.split(key, 4)
        x, assignment, counts = state.x, state.assignment, state.counts
        occupied = counts > 0
        k = jnp.sum(occupied)
        u = uniform(key_pick, (2,))
        rank = jnp.cumsum(occupied) - 1
        a = jnp.argmax(occupied & (rank == jnp.floor(u[0] * k)))
        b = jnp.argmax(occupied & (slots != a) & (rank - (slots > a) == jnp.floor(u[1] * (k - 1))))
        is_split = uniform(key_type) < 0.5
        in_a = assignment == a
        in_b = assignment == b
        member = jnp.where(is_split, in_a, in_a | in_b)
        # the statistics of S (cluster a, or a and b) are the state's; only the right part's are summed
        total = tuple(stat[a] + jnp.where(is_split, 0.0, stat[b]) for stat in (counts, state.sx, state.sxx))
        log_p = launch(key_launch, member, total, x)
        w = member.astype(x.dtype)
        # the split: each point of S takes a side with its sub-cluster probabilities; the merge's reverse split
        right = jnp.where(is_split, uniform(key_side, (n,)) < jnp.exp(log_p[:, 1]), in_b) & member
        q_lr = jnp.sum(w * jnp.where(right, log_p[:, 1], log_p[:, 0]))
        q_rl = jnp.sum(w * jnp.where(right, log_p[:, 0], log_p[:, 1]))
        log_q = jnp.logaddexp(q_lr, q_rl)
        right_stats = weighted_stats(right.astype(x.dtype), x)
        n_parts, sx_parts, sxx_parts = (jnp.stack([t - r, r, t]) for t, r in zip(total, right_stats))
        score_l, score_r, score_s = model.cluster_log_score(n_parts, sx_parts, sxx_parts, alpha, prior)
        log_h = score_l + score_r - score_s
        free = jnp.argmin(occupied)
        split_ok = is_split & (n_parts[0] > 0) & (n_parts[1] > 0)
        merge_ok = ~is_split & (k >= 2)
        # split: the right part moves to the first free slot; merge: b's points join a
        target = jnp.where(is_split, free, b)
        source_ok = jnp.where(is_split, split_ok, merge_ok)
        new_assignment = jnp.where(is_split, jnp.where(right, free, assignment),
                                   jnp.where(in_b, a, assignment)).astype(assignment.dtype)
        keep, move = jnp.where(is_split, 0, 2), jnp.where(is_split, 1, 2)

        def set_slots(stat, parts_stat):
            zero = jnp.zeros_like(parts_stat[0])
            updated = stat.at[a].set(parts_stat[keep])
            return updated.at[target].set(jnp.where(is_split, parts_stat[move], zero))

        new_stats = [set_slots(s, p) for s, p in ((counts, n_parts), (state.sx, sx_parts), (state.sxx, sxx_parts))]
        log_target = jnp.where(is_split, log_h, -log_h)
        log_proposal = jnp.where(is_split, jnp.log(2.0) - jnp.log(k + 1.0) - log_q, jnp.log(k / 2.0) + log_q)
        return Proposal(new_assignment, *new_stats, log_target, log_proposal, is_split, source_ok)

    def split_merge(key, state: GibbsState):
        key_propose, key_accept = jax.random.split(key)
        prop = propose(key_propose, state)
        overflow = prop.is_split & prop.valid & jnp.all(state.counts > 0)
        accept = prop.valid & (jnp.log(uniform(key_accept)) < prop.log_target_ratio + prop.log_proposal_ratio)
        chosen = [jnp.where(accept, new, old) for new, old in
                  zip(prop[:4], (state.assignment, state.counts, state.sx, state.sxx))]
        state = state._replace(assignment=chosen[0], counts=chosen[1], sx=chosen[2], sxx=chosen[3],
                               overflow=state.overflow | overflow)
        return state, accept & prop.is_split, accept & ~prop.is_split

    def step(key, state: GibbsState):
        key_restricted, key_moves, key_order, key_visit = jax.random.split(key, 4)
        state = collapsed.compact(state, prior)
        assignment, n_moved, n_blocked = restricted_gibbs(key_restricted, state)
        counts, sx, sxx = model.cluster_stats(state.x, assignment, capacity)
        state = state._replace(assignment=assignment, counts=counts, sx=sx, sxx=sxx)

        def one_move(i, carry):
            state, n_splits, n_merges = carry
            state, split, merge = split_merge(jax.random.fold_in(key_moves, i), state)
            return state, n_splits + split, n_merges + merge

        zero = jnp.zeros((), jnp.int32)
        state, n_splits, n_merges = jax.lax.fori_loop(0, moves, one_move, (state, zero, zero))
        state = state._replace(pred=collapsed.predictive_cache(prior, state.counts, state.sx, state.sxx))
        n_changed = zero
        if n_visits:
            order = (jax.random.randint(key_order, (), 0, n) + jnp.arange(n_visits)) % n
            state, visits = gibbs.visit(key_visit, state, order)
            n_changed = visits.n_changed
        return state, SubclusterInfo(n_moved.astype(jnp.int32), n_blocked.astype(jnp.int32), n_splits, n_merges,
                                     n_changed)

    return SubclusterKernel(gibbs.init, step, restricted_gibbs, propose, launch)


@runs_in_x64
def sample_subcluster(x, config: model.DPGMMConfig, *, chains=4, draws=1000, warmup=200, seed=0, progress=True,
                      block=25, initial_assignment=None, capacity=32, **options):
    """Run ``chains`` sub-cluster chains (vmapped) for ``warmup`` + ``draws`` iterations, from one cluster unless
    ``initial_assignment`` (chains, N) is given. Returns a ``runner.Draws`` as ``collapsed.sample_gibbs`` does
    (posterior assignment, n_clusters, log_joint on the same collapsed scale; attrs sampling_seconds,
    compile_seconds, interrupted, capacity; the final GibbsState as last_state) with the SubclusterInfo fields
    (n_moved, n_blocked, n_splits, n_merges, n_changed) as sample_stats."""
    x = np.asarray(x, dtype=float)
    if initial_assignment is None:
        initial_assignment = np.zeros((chains, x.shape[0]), dtype=np.int32)
    return collapsed.run_chains(build_kernel, x, config, initial_assignment, warmup=warmup, draws=draws,
                                seed=seed, block=block, capacity=capacity, progress=progress,
                                desc=f"sub-cluster split/merge ({chains} chains)",
                                options=tuple(sorted(options.items())))
