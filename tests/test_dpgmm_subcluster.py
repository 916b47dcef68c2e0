"""Correctness of the sub-cluster split/merge sampler of the DP Gaussian mixture (after Chang & Fisher 2013).

The same six-point enumeration (alpha = 1.7) and Geweke checks as the collapsed Gibbs sampler, with the bounds
of test_dpgmm.py; the enumeration runs the restricted Gibbs and split/merge kernels alone (no collapsed Gibbs
visits), so their exactness is tested on its own.
"""

import jax
import numpy as np
import pytest
from test_dpgmm import CONFIG6, X6, Z, check_against_enumeration, geweke_scores
from test_dpgmm import geweke as dpgmm_geweke

from spatialzoo.inference import dpgmm as collapsed
from spatialzoo.inference import dpgmm_subcluster as subcluster
from spatialzoo.models import dpgmm as model

GEWEKE_CONFIG = model.load_config({"alpha": 1.5, "kappa0": 0.5, "nu0": 4.0, "T0": [[1.0, 0.3], [0.3, 0.5]]})


@pytest.fixture(scope="module")
def draws_x6():
    return subcluster.sample_subcluster(X6, CONFIG6, chains=4, draws=3000, warmup=100, seed=3, progress=False,
                                        block=500, gibbs_fraction=0.0)


def test_restricted_gibbs_and_split_merge_match_exact_enumeration(draws_x6):
    scores = check_against_enumeration(draws_x6["assignment"], X6, CONFIG6)
    assert max(scores.values()) < Z, scores
    assert draws_x6["n_splits"].sum() > 100 and draws_x6["n_merges"].sum() > 100


def test_log_joint_matches_its_assignments(draws_x6):
    lj = np.asarray(model.log_joint(X6, draws_x6["assignment"][:, :50], CONFIG6))
    assert np.allclose(lj, draws_x6["log_joint"][:, :50], atol=1e-8)


C3 = np.array([0, 0, 1, 1, 2, 0])  # a three-cluster state of the six points


@pytest.fixture(scope="module")
def proposals_c3():
    """400 split/merge proposals from the state C3 (8 slots)."""
    kernel = subcluster.build_kernel(CONFIG6, 6, 2, 8)
    state = kernel.init(X6, C3)
    return jax.jit(jax.vmap(kernel.propose, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), 400), state)


def test_split_and_merge_target_ratios_are_the_joint_ratios(proposals_c3):
    """For every proposal from a three-cluster state, log_target_ratio is log p(c') - log p(c) of the exact
    model, and the proposal ratio is the one of the module docstring: log 2 - log(K + 1) - log q for a split,
    log(K / 2) + log q for a merge, with 0 < q <= 1."""
    c, props = C3, proposals_c3
    valid = np.asarray(props.valid)
    is_split = np.asarray(props.is_split)
    assert valid[is_split].sum() > 20 and valid[~is_split].sum() > 20
    before = float(model.log_joint(X6, c, CONFIG6))
    after = np.asarray(model.log_joint(X6, np.asarray(props.assignment)[valid], CONFIG6))
    assert np.allclose(np.asarray(props.log_target_ratio)[valid], after - before, rtol=0, atol=1e-9)
    k = 3
    log_q = np.where(is_split, np.log(2) - np.log(k + 1) - np.asarray(props.log_proposal_ratio),
                     np.asarray(props.log_proposal_ratio) - np.log(k / 2))[valid]
    assert np.all(log_q <= 1e-12) and np.all(np.isfinite(log_q))
    counts = np.asarray(props.counts)[valid]
    assert np.array_equal(np.sum(counts > 0, axis=1), np.where(is_split[valid], k + 1, k - 1))


def test_proposal_statistics_are_those_of_its_assignment(proposals_c3):
    """A proposal takes the statistics of the clusters it splits or merges from the state and sums only its
    right part from the points; the result equals the statistics summed from the points of its assignment."""
    props = proposals_c3
    valid = np.asarray(props.valid)
    counts, sx, sxx = model.cluster_stats(X6, np.asarray(props.assignment)[valid], 8)
    for held, summed in ((props.counts, counts), (props.sx, sx), (props.sxx, sxx)):
        assert np.allclose(np.asarray(held)[valid], summed, rtol=0, atol=1e-15)


def launch_from_points(key, member, x, config, launch_sweeps=4, restarts=2, flip=1e-3):
    """The sub-cluster launch of build_kernel's defaults with both sub-clusters' statistics summed from their
    points in every sweep (the computation the kernel replaces by the member statistics minus one side's)."""
    import jax.numpy as jnp

    prior, alpha, n = config.prior(x.shape[1]), config.alpha, x.shape[0]

    def sides_stats(right):
        return model.cluster_stats(x, jnp.where(member, right.astype(int), 2), 3)

    def sweep(right):
        counts, sx, sxx = (a[:2] for a in sides_stats(right))
        pred = collapsed.predictive_cache(prior, counts, sx, sxx)
        scores = jnp.log(counts + alpha / 2) + collapsed.log_predictive_points(pred, x)
        return jnp.argmax(scores, axis=-1).astype(x.dtype)

    def one(key):
        g = jax.random.gumbel(key, (n,))
        first = jnp.argmax(jnp.where(member, g, -jnp.inf))
        second = jnp.argmax(jnp.where(member & (jnp.arange(n) != first), g, -jnp.inf))
        right = (jnp.sum((x - x[second]) ** 2, -1) < jnp.sum((x - x[first]) ** 2, -1)).astype(x.dtype)
        for _ in range(launch_sweeps):
            right = sweep(right)
        return right, jnp.sum(model.cluster_log_score(*(a[:2] for a in sides_stats(right)), alpha, prior))

    rights, scores = zip(*(one(k) for k in jax.random.split(key, restarts)))
    right = rights[int(np.argmax(scores))]
    return jnp.where(jnp.stack([1.0 - right, right], axis=-1) > 0, jnp.log1p(-flip), jnp.log(flip))


def test_launch_equals_the_launch_from_points():
    """The launch from the member's held statistics sets the same sub-clusters as sums over the points would,
    for splits of one cluster and of the union of two, on data where every launch matters (30 points)."""
    rng = np.random.default_rng(8)
    x = np.concatenate([rng.normal(loc, 0.01, size=(10, 2)) for loc in (-0.04, 0.0, 0.04)])
    c = np.repeat([0, 1, 2], 10)
    kernel = subcluster.build_kernel(CONFIG6, 30, 2, 8)
    state = kernel.init(x, c)
    launch = jax.jit(kernel.launch)
    sides = set()
    for i, member in enumerate([c == 0, c == 1, (c == 0) | (c == 1), (c == 1) | (c == 2), c >= 0]):
        total = tuple(np.sum(np.asarray(stat)[np.unique(c[member])], axis=0)
                      for stat in (state.counts, state.sx, state.sxx))
        for key in jax.random.split(jax.random.PRNGKey(i), 5):
            ours = np.asarray(launch(key, member, total, state.x))
            assert np.array_equal(ours, np.asarray(launch_from_points(key, member, state.x, CONFIG6)))
            sides.add(tuple(ours[member, 1] > ours[member, 0]))
    assert len(sides) > 5


def test_restricted_gibbs_keeps_every_cluster_and_moves_points():
    """The restricted step never empties or opens a cluster; it refuses exactly the blocks that would."""
    kernel = subcluster.build_kernel(CONFIG6, 6, 2, 8, blocks=2)
    c = np.array([0, 0, 1, 1, 3, 0])
    state = kernel.init(X6, c)
    out, n_moved, n_blocked = jax.jit(jax.vmap(kernel.restricted_gibbs, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(1), 300), state)
    out = np.asarray(out)
    assert np.all(np.isin(out, [0, 1, 3]))
    assert all(set(row) == {0, 1, 3} for row in out)
    assert np.array_equal(np.asarray(n_moved), np.sum(out != c, axis=1))
    assert np.asarray(n_moved).sum() > 0 and np.asarray(n_blocked).sum() > 0


def test_capacity_does_not_change_the_trajectory():
    """A kernel with 6 slots and one with 12 (empty slots appended) take the same steps from the same keys."""
    small, large = (subcluster.build_kernel(CONFIG6, 6, 2, cap) for cap in (6, 12))
    states = [k.init(X6, np.zeros(6, int)) for k in (small, large)]
    steps = [jax.jit(k.step) for k in (small, large)]
    most = 1
    for i in range(30):
        key = jax.random.PRNGKey(i)
        states = [step(key, s)[0] for step, s in zip(steps, states)]
        assert np.array_equal(states[0].assignment, states[1].assignment)
        most = max(most, len(np.unique(states[0].assignment)))
    assert most > 2


def test_same_seed_same_draws(draws_x6):
    """The fixture's first 400 draws again (same compiled block), and other draws for another seed."""
    again, other = (subcluster.sample_subcluster(X6, CONFIG6, chains=4, draws=400, warmup=100, seed=seed,
                                                 progress=False, block=500, gibbs_fraction=0.0) for seed in (3, 4))
    assert np.array_equal(again["assignment"], draws_x6["assignment"][:, :400])
    assert not np.array_equal(other["assignment"], draws_x6["assignment"][:, :400])


def geweke(sampler_config, prior_config, **kwargs):
    """test_dpgmm.geweke with the sub-cluster kernel (collapsed visits included): n_clusters and x[0, 0]."""
    return dpgmm_geweke(sampler_config, prior_config, build_kernel=subcluster.build_kernel, **kwargs)


def test_geweke_joint_distribution():
    k_score, x_score = geweke_scores(*geweke(GEWEKE_CONFIG, GEWEKE_CONFIG), GEWEKE_CONFIG)
    assert k_score < Z and x_score < Z, (k_score, x_score)


@pytest.mark.slow
def test_geweke_detects_a_wrong_sampler():
    """Negative control: a sampler that believes alpha is 4x smaller drifts away from the prior."""
    wrong = model.load_config({"alpha": 1.5 / 4, "kappa0": 0.5, "nu0": 4.0, "T0": [[1.0, 0.3], [0.3, 0.5]]})
    k_score, _ = geweke_scores(*geweke(wrong, GEWEKE_CONFIG), GEWEKE_CONFIG)
    assert k_score > Z


def test_memory_estimate_refuses_a_run_too_large(monkeypatch):
    monkeypatch.setattr(collapsed, "memory_bytes_available", lambda: 2**30)
    collapsed.check_memory("subcluster", 1000, 2, 4, 1000, 20)
    with pytest.raises(ValueError, match="GiB"):
        collapsed.check_memory("subcluster", 100_000, 2, 4, 1000, 20)
