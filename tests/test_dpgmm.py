"""Correctness of the DP Gaussian mixture's collapsed Gibbs and NUTS samplers (thesis Sec. 2.5.1); the
sub-cluster sampler's are in test_dpgmm_subcluster.py and share this module's enumeration check.

The six-point problem runs at alpha = 1.7: at alpha = 1, log(alpha) = 0 and a sampler that drops alpha from the
new-cluster weight would pass.

Bounds: an empirical frequency p_hat of an event with exact probability p, estimated from a chain whose
indicator has effective sample size ESS (arviz), has standard error sqrt(p (1 - p) / ESS). Each comparison
allows Z = 4.5 standard errors plus a 0.005 floor (for events so rare that the ESS estimate is unreliable); over
the ~100 comparisons of a test the family-wise false-alarm rate of a correct sampler is below 1e-3 under the
normal approximation, while the negative controls show that the same bounds reject a wrong sampler.
"""

import dataclasses

import arviz as az
import numpy as np
import pytest
from scipy import stats

from spatialzoo.inference import dpgmm as inference
from spatialzoo.models import conjugate
from spatialzoo.models import dpgmm as model
from spatialzoo.models.conjugate import nw_log_predictive, nw_predictive
from spatialzoo.models.processes import crp_n_tables_pmf, crp_sample, set_partitions

Z = 4.5
FLOOR = 0.005

X6 = np.array([[-0.03, -0.02], [-0.02, -0.005], [-0.01, -0.03], [0.03, 0.02], [0.02, 0.035], [0.005, 0.005]])
CONFIG6 = model.load_config(
    {"alpha": 1.7, "kappa0": 0.2, "nu0": 3.0, "T0": [[0.0004, 0.0], [0.0, 0.0004]], "truncation": 12}
)


def exact_partition_posterior(x, config):
    """Every set partition of x and its exact posterior probability (CRP prior x NW marginal likelihoods)."""
    parts = np.array(list(set_partitions(len(x))))
    log_joint = np.asarray(model.log_joint(x, parts, config))
    probs = np.exp(log_joint - log_joint.max())
    return parts, probs / probs.sum()


def z_scores(indicators: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """|p_hat - p| / (sqrt(p(1-p)/ESS) + FLOOR / Z) per event; indicators are (chain, draw, event)."""
    p_hat = indicators.mean(axis=(0, 1))
    scores = []
    for j, p in enumerate(probs):
        series = indicators[..., j].astype(float)
        ess = az.ess(series) if 0 < series.mean() < 1 else series.size
        ess = series.size if not np.isfinite(ess) else ess
        scores.append(abs(p_hat[j] - p) / (np.sqrt(p * (1 - p) / ess) + FLOOR / Z))
    return np.array(scores)


def co_assignment_indicators(assignment):
    n = assignment.shape[-1]
    i, j = np.triu_indices(n, k=1)
    return assignment[..., i] == assignment[..., j], (i, j)


def check_against_enumeration(assignment, x, config):
    """The three comparisons the issue asks for; returns the largest z-score of each."""
    parts, probs = exact_partition_posterior(x, config)
    index = {tuple(p): k for k, p in enumerate(parts)}
    drawn = np.vectorize(lambda *a: index[a], signature="(),(),(),(),(),()->()")(*np.moveaxis(assignment, -1, 0))
    partition_ind = drawn[..., None] == np.arange(len(parts))
    k_exact = np.bincount(parts.max(axis=1), weights=probs, minlength=len(x))
    k_drawn = assignment.max(axis=-1)[..., None] == np.arange(len(x))
    pair_ind, (i, j) = co_assignment_indicators(assignment)
    pair_exact = np.array([probs[parts[:, a] == parts[:, b]].sum() for a, b in zip(i, j)])
    return {
        "partition": z_scores(partition_ind, probs).max(),
        "n_clusters": z_scores(k_drawn, k_exact).max(),
        "co_assignment": z_scores(pair_ind, pair_exact).max(),
    }


def test_log_joint_is_the_chain_rule_of_crp_and_predictives():
    """log p(x, c) from sufficient statistics equals sum_i [log p(c_i | c_<i) + log t(x_i | x_<i in c_i)]."""
    rng = np.random.default_rng(1)
    x = rng.normal(scale=0.03, size=(7, 2))
    c = np.array([0, 0, 1, 0, 2, 1, 1])
    prior = CONFIG6.prior(2)
    total = 0.0
    for i in range(len(x)):
        members = x[:i][c[:i] == c[i]]
        n_k = len(members)
        seat = n_k if n_k else CONFIG6.alpha
        total += np.log(seat / (CONFIG6.alpha + i))
        total += float(nw_log_predictive(prior, x[i], n_k, members.sum(axis=0), members.T @ members))
    assert np.isclose(float(model.log_joint(x, c, CONFIG6)), total, rtol=0, atol=1e-9)


def test_cached_predictives_are_eq_a_7():
    """The factored t densities of the samplers, per slot and per point, equal scipy's t with the Eq. A.7
    parameters."""
    rng = np.random.default_rng(2)
    x = rng.normal(scale=0.03, size=(9, 2))
    prior = CONFIG6.prior(2)
    counts, sx, sxx = model.cluster_stats(x, rng.integers(0, 3, size=9), 4)
    pred = inference.predictive_cache(prior, counts, sx, sxx)
    df, loc, scale = (np.asarray(a) for a in nw_predictive(prior, counts, sx, sxx))
    exact = np.stack([stats.multivariate_t(loc=loc[k], shape=scale[k], df=df[k]).logpdf(x) for k in range(4)], 1)
    assert np.allclose(inference.log_predictive_points(pred, x), exact, rtol=0, atol=1e-9)
    assert np.allclose(conjugate.factored_t_logpdf(pred, x[:, None, :]), exact, rtol=0, atol=1e-9)


def test_assignment_log_probs_are_the_mixture_joint():
    """assignment_log_probs is log w_k + log N(x_i | mu_k, Lambda_k^-1) (scipy), so its log-sum over k is the
    twin's likelihood of x_i, batched over leading parameter axes."""
    rng = np.random.default_rng(6)
    x = rng.normal(size=(5, 2))
    weights = rng.dirichlet(np.ones(3), size=2)
    mean = rng.normal(size=(2, 3, 2))
    tril = np.tril(rng.normal(size=(2, 3, 2, 2)), -1) + np.eye(2) * rng.uniform(0.5, 2.0, size=(2, 3, 1, 2))
    ours = np.asarray(model.assignment_log_probs(x, weights, mean, tril))
    assert ours.shape == (2, 5, 3)
    for b in range(2):
        for k in range(3):
            cov = np.linalg.inv(tril[b, k] @ tril[b, k].T)
            ref = np.log(weights[b, k]) + stats.multivariate_normal(mean[b, k], cov).logpdf(x)
            assert np.allclose(ours[b, :, k], ref, rtol=0, atol=1e-10)


def test_nw_posterior_sample_moments():
    """conjugate.nw_posterior_sample draws Lambda ~ Wishart(nu_n, T_n^-1) and mu | Lambda ~ N(mu_n,
    (kappa_n Lambda)^-1) (Eqs. A.3-A.6): E Lambda = nu_n T_n^-1, E mu = mu_n and E (mu - mu_n)(mu - mu_n)^T =
    T_n / (kappa_n (nu_n - d - 1)), each entry within Z standard errors over 20000 draws."""
    import jax

    rng = np.random.default_rng(7)
    x = rng.normal(scale=0.03, size=(4, 2))
    prior = CONFIG6.prior(2)
    n, sx, sxx = 4.0, x.sum(axis=0), x.T @ x
    mu_n, kappa_n, nu_n, T_n = (np.asarray(a) for a in conjugate.nw_posterior(prior, n, sx, sxx))
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    mean, tril = (np.asarray(a) for a in jax.vmap(lambda k: conjugate.nw_posterior_sample(k, prior, n, sx, sxx))(keys))
    assert np.allclose(np.triu(tril, 1), 0) and np.all(np.diagonal(tril, axis1=1, axis2=2) > 0)
    dev = mean - mu_n
    cases = [(tril @ np.swapaxes(tril, 1, 2), nu_n * np.linalg.inv(T_n)), (mean, mu_n),
             (dev[:, :, None] * dev[:, None, :], T_n / (kappa_n * (nu_n - 3)))]
    for draws, expected in cases:
        z = np.abs(draws.mean(axis=0) - expected) / (draws.std(axis=0) / np.sqrt(len(draws)))
        assert np.all(z < Z), (z, expected)


def test_point_conditional_is_eq_2_82():
    """The kernel's conditional for one point equals the normalized exact joint over its possible moves."""
    x = X6
    kernel = inference.build_kernel(CONFIG6, *x.shape)
    c = np.array([0, 0, 1, 1, 2, 0])
    state = kernel.init(x, c)
    for i in range(len(x)):
        log_cond = np.asarray(kernel.point_conditional(state, i))
        others = np.delete(c, i)
        options = sorted(set(others)) + [max(others.max(), c.max()) + 1]
        joint = []
        for k in options:
            trial = c.copy()
            trial[i] = k
            joint.append(float(model.log_joint(x, trial, CONFIG6)))
        joint = np.array(joint) - np.logaddexp.reduce(joint)
        slots = options[:-1] + [int(np.argmin(np.asarray(state.counts) - (np.arange(len(x)) == c[i]) > 0))]
        assert np.allclose(log_cond[slots], joint, atol=1e-9)
        assert np.isclose(np.exp(log_cond).sum(), 1.0)


@pytest.fixture(scope="module")
def gibbs_draws_x6():
    return inference.sample_gibbs(X6, CONFIG6, chains=4, draws=3000, warmup=100, seed=3, progress=False, block=500)


def test_gibbs_matches_exact_enumeration(gibbs_draws_x6):
    scores = check_against_enumeration(gibbs_draws_x6["assignment"], X6, CONFIG6)
    assert max(scores.values()) < Z, scores


def test_enumeration_check_rejects_a_wrong_posterior(gibbs_draws_x6):
    """Negative control: the same draws judged against the posterior of alpha = 3 must fail the bounds."""
    wrong = dataclasses.replace(CONFIG6, alpha=3.0)
    scores = check_against_enumeration(gibbs_draws_x6["assignment"], X6, wrong)
    assert scores["n_clusters"] > Z


def test_gibbs_log_joint_matches_its_assignments(gibbs_draws_x6):
    lj = np.asarray(model.log_joint(X6, gibbs_draws_x6["assignment"][:, :50], CONFIG6))
    assert np.allclose(lj, gibbs_draws_x6["log_joint"][:, :50], atol=1e-8)


def test_nuts_matches_exact_enumeration():
    draws = inference.sample_nuts(X6, CONFIG6, chains=4, draws=600, warmup=300, seed=4, progress=False)
    scores = check_against_enumeration(draws["assignment"], X6, CONFIG6)
    assert max(scores.values()) < Z, scores
    assert np.allclose(np.asarray(model.log_joint(X6, draws["assignment"][:, :20], CONFIG6)),
                       draws["log_joint"][:, :20], atol=1e-8)


# --- Joint-distribution test (Geweke 2004, "getting it right") --------------------------------------------------

def _regenerate(rng, assignment, config, d):
    """x ~ p(x | c): per chain and cluster Sigma ~ InvWishart(T0, nu0), mu ~ N(mu0, Sigma / kappa0), then points
    (scipy, independent of the package's own densities)."""
    prior = config.prior(d)
    chains, n = assignment.shape
    mu0, T0 = np.asarray(prior.mu0), np.asarray(prior.T0)
    sigma = stats.invwishart(df=prior.nu0, scale=T0).rvs(size=chains * n, random_state=rng)
    sigma = np.asarray(sigma).reshape(chains, n, d, d)
    chol = np.linalg.cholesky(sigma)
    mu = mu0 + np.einsum("cnij,cnj->cni", chol, rng.standard_normal((chains, n, d))) / np.sqrt(prior.kappa0)
    rows = np.arange(chains)[:, None]
    eps = np.einsum("cnij,cnj->cni", chol[rows, assignment], rng.standard_normal((chains, n, d)))
    return mu[rows, assignment] + eps


def geweke(sampler_config, prior_config, n=4, d=2, chains=200, iterations=150, seed=0, build_kernel=None):
    """Successive-conditional simulator: start each chain from the exact joint, then alternate a sweep of the
    kernel of ``build_kernel`` (default: collapsed Gibbs; with ``sampler_config``) and x ~ p(x | c) (with
    ``prior_config``). Returns n_clusters and x[0, 0] as (chain, iteration) arrays."""
    import jax

    rng = np.random.default_rng(seed)
    kernel = (build_kernel or inference.build_kernel)(sampler_config, n, d)
    assignment = np.stack([crp_sample(rng, n, prior_config.alpha) for _ in range(chains)])
    x = _regenerate(rng, assignment, prior_config, d)
    step = jax.jit(jax.vmap(lambda key, x, c: kernel.step(key, kernel.init(x, c))[0].assignment))
    keys = jax.random.split(jax.random.PRNGKey(seed), iterations * chains).reshape(iterations, chains, -1)
    n_clusters, x00 = [], []
    for it in range(iterations):
        assignment = np.asarray(step(keys[it], x, assignment))
        x = _regenerate(rng, assignment, prior_config, d)
        n_clusters.append([len(np.unique(row)) for row in assignment])
        x00.append(x[:, 0, 0])
    return np.array(n_clusters).T, np.array(x00).T


def geweke_scores(n_clusters, x00, config, n=4, d=2):
    pmf = crp_n_tables_pmf(n, config.alpha)[1:]
    k_scores = z_scores(n_clusters[..., None] == np.arange(1, n + 1), pmf)
    prior = config.prior(d)
    df, loc, scale = (np.asarray(a) for a in nw_predictive(prior, 0, np.zeros(d), np.zeros((d, d))))
    marginal = stats.t(df=df, loc=loc[0], scale=np.sqrt(scale[0, 0]))
    cuts = marginal.ppf([0.1, 0.25, 0.5, 0.75, 0.9])
    x_scores = z_scores(x00[..., None] < cuts, marginal.cdf(cuts))
    return k_scores.max(), x_scores.max()


def test_geweke_joint_distribution():
    config = model.load_config({"alpha": 1.5, "kappa0": 0.5, "nu0": 4.0, "T0": [[1.0, 0.3], [0.3, 0.5]]})
    k_score, x_score = geweke_scores(*geweke(config, config), config)
    assert k_score < Z and x_score < Z, (k_score, x_score)


def test_geweke_detects_a_wrong_sampler():
    """Negative control: a sampler that believes kappa0 is 10x smaller drifts away from the prior."""
    config = model.load_config({"alpha": 1.5, "kappa0": 0.5, "nu0": 4.0, "T0": [[1.0, 0.3], [0.3, 0.5]]})
    wrong = model.load_config({"alpha": 1.5, "kappa0": 0.05, "nu0": 4.0, "T0": [[1.0, 0.3], [0.3, 0.5]]})
    k_score, _ = geweke_scores(*geweke(wrong, config), config)
    assert k_score > Z


def test_capacity_does_not_change_the_draws(monkeypatch):
    """Two initial slots give the draws of 16 slots from the start: the runner repeats, with more slots, the
    blocks in which a point found no empty slot (here the first: from one cluster, two slots are full as soon as
    a chain holds two clusters)."""
    capacities = []  # the capacity of every block run
    compiled_block = inference._compiled_block

    def counting(*args):
        run = compiled_block(*args)
        return lambda *a: capacities.append(args[4]) or run(*a)

    monkeypatch.setattr(inference, "_compiled_block", counting)
    small = inference.sample_gibbs(X6, CONFIG6, chains=2, draws=40, warmup=0, seed=5, progress=False, block=10,
                                   initial_assignment=np.zeros((2, 6), int), capacity=2)
    assert capacities[0] == 2 and len(capacities) > 4  # 4 blocks, at least one of them repeated
    large = inference.sample_gibbs(X6, CONFIG6, chains=2, draws=40, warmup=0, seed=5, progress=False, block=10,
                                   initial_assignment=np.zeros((2, 6), int), capacity=16)
    assert small["capacity"] > 2 and large["capacity"] == 16
    assert np.array_equal(small["assignment"], large["assignment"])
    assert np.allclose(small["log_joint"], large["log_joint"], rtol=0, atol=1e-9)


def test_same_seed_same_draws():
    a = inference.sample_gibbs(X6, CONFIG6, chains=2, draws=30, warmup=5, seed=11, progress=False, block=10)
    b = inference.sample_gibbs(X6, CONFIG6, chains=2, draws=30, warmup=5, seed=11, progress=False, block=10)
    c = inference.sample_gibbs(X6, CONFIG6, chains=2, draws=30, warmup=5, seed=12, progress=False, block=10)
    assert np.array_equal(a["assignment"], b["assignment"])
    assert not np.array_equal(a["assignment"], c["assignment"])


def test_interrupt_keeps_the_draws_made(monkeypatch):
    """A KeyboardInterrupt during the third block returns the draws of the blocks finished before it."""
    from tqdm.auto import tqdm  # the progress bar of the shared block runner (inference.runner.run_blocks)

    calls = {"n": 0}
    original = tqdm.update

    def interrupting_update(self, k=1):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, k)

    monkeypatch.setattr(tqdm, "update", interrupting_update)
    draws = inference.sample_gibbs(X6, CONFIG6, chains=2, draws=100, warmup=0, seed=0, progress=False, block=10)
    assert draws["assignment"].shape == (2, 30, 6)
    assert draws["n_clusters"].shape == (2, 30)


def test_move_statistics_account_for_the_cluster_count(gibbs_draws_x6):
    """Per sweep, clusters opened minus clusters emptied is the change in occupied clusters, and a sweep that
    changes the partition reports at least one moved point."""
    d = gibbs_draws_x6
    delta = np.diff(d["n_clusters"], axis=1)
    assert np.array_equal(delta, (d["n_births"] - d["n_deaths"])[:, 1:])
    partition_changed = np.any(d["assignment"][:, 1:] != d["assignment"][:, :-1], axis=-1)
    assert np.all(d["n_changed"][:, 1:][partition_changed] > 0)
    assert np.all(d["n_changed"] <= X6.shape[0])
