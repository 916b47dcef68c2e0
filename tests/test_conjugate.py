"""Tests of the conjugate predictive densities (thesis Appendix A.1 and Eq. 5.16, models/conjugate.py).

The normal-Wishart prior is Sigma ~ InvWishart(T0, nu0), mu | Sigma ~ N(mu0, Sigma / kappa0). The t-density is
checked against scipy's multivariate_t, the predictive against ratios of marginals and against brute-force Monte
Carlo integration over (mu, Sigma) drawn with scipy's invwishart; Monte Carlo estimates must lie within 4.5
standard errors of the closed form, and the standard error is required to be small enough that a wrong scale
(e.g. T0 read as a Wishart scale or the (kappa + 1) / kappa factor of Eq. A.7 left out) would be rejected.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

from spatialzoo.models import conjugate as C

Z_MAX = 4.5


def make_prior(d: int) -> C.NormalWishart:
    rng = np.random.default_rng(d)
    a = rng.normal(size=(d, d))
    return C.NormalWishart(
        mu0=jnp.asarray(rng.normal(size=d)),
        kappa0=0.6,
        nu0=d + 2.5,
        T0=jnp.asarray(a @ a.T + 0.5 * np.eye(d)),
    )


def stats_of(x):
    """Sufficient statistics (n, sum x, sum x x^T) of the rows of x (n >= 0)."""
    x = jnp.asarray(x, dtype=float)
    return x.shape[0], x.sum(axis=0), x.T @ x


def gaussian_logpdf(x, mu, sigma):
    """log N(x | mu_m, Sigma_m) for a batch m of means (M, d) and covariances (M, d, d), by Cholesky."""
    d = x.shape[-1]
    chol = np.linalg.cholesky(sigma)
    sol = np.linalg.solve(chol, (x - mu)[..., None])[..., 0]
    return (
        -0.5 * np.sum(sol**2, axis=-1)
        - np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)
        - 0.5 * d * np.log(2 * np.pi)
    )


def draw_niw(rng, mu, kappa, nu, T, m):
    """m draws Sigma ~ InvWishart(df=nu, scale=T) (scipy), mu | Sigma ~ N(mu, Sigma / kappa)."""
    d = len(mu)
    sigma = stats.invwishart(df=nu, scale=np.asarray(T)).rvs(size=m, random_state=rng).reshape(m, d, d)
    chol = np.linalg.cholesky(sigma / kappa)
    means = np.asarray(mu) + np.einsum("mij,mj->mi", chol, rng.normal(size=(m, d)))
    return means, sigma


def mc_log_mean(log_w):
    """log of the Monte Carlo mean of exp(log_w) and the standard error of that log (delta method)."""
    log_mean = logsumexp(log_w) - math.log(len(log_w))
    ratio = np.exp(log_w - log_mean)
    return float(log_mean), float(ratio.std(ddof=1) / math.sqrt(len(log_w)))


def textbook_posterior(prior, x):
    """Eqs. A.1-A.6 written out with the sample mean and scatter matrix."""
    x = np.asarray(x)
    n = len(x)
    mu0, kappa0, nu0, T0 = (np.asarray(p) for p in prior)
    xbar = x.mean(axis=0)
    S = (x - xbar).T @ (x - xbar)
    mu_n = (kappa0 * mu0 + n * xbar) / (kappa0 + n)
    T_n = T0 + S + kappa0 * n / (kappa0 + n) * np.outer(mu0 - xbar, mu0 - xbar)
    return mu_n, kappa0 + n, nu0 + n, T_n


# ------------------------------------------------------------------------------------------- t density


@pytest.mark.parametrize("d, df", [(1, 0.7), (2, 3.5), (3, 12.0)])
def test_mvt_logpdf_matches_scipy(d, df):
    rng = np.random.default_rng(10 + d)
    a = rng.normal(size=(d, d))
    scale = a @ a.T + 0.3 * np.eye(d)
    loc = rng.normal(size=d)
    x = loc + 2.0 * rng.normal(size=(7, d))
    ours = np.asarray(C.mvt_logpdf(jnp.asarray(x), df, jnp.asarray(loc), jnp.asarray(scale)))
    ref = stats.multivariate_t(loc=loc, shape=scale, df=df).logpdf(x)
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-10)


def test_mvt_logpdf_batched_parameters():
    rng = np.random.default_rng(1)
    k, d = 4, 2
    a = rng.normal(size=(k, d, d))
    scale = a @ np.swapaxes(a, -1, -2) + 0.2 * np.eye(d)
    loc = rng.normal(size=(k, d))
    df = np.array([1.5, 2.0, 5.0, 30.0])
    x = rng.normal(size=(3, k, d))  # extra leading axis broadcast against the k parameter sets
    ours = np.asarray(C.mvt_logpdf(jnp.asarray(x), jnp.asarray(df), jnp.asarray(loc), jnp.asarray(scale)))
    assert ours.shape == (3, k)
    for j in range(k):
        ref = stats.multivariate_t(loc=loc[j], shape=scale[j], df=df[j]).logpdf(x[:, j])
        np.testing.assert_allclose(ours[:, j], ref, rtol=1e-10)


# ------------------------------------------------------------------------------------- normal-Wishart


@pytest.mark.parametrize("d", [1, 2, 3])
def test_nw_posterior_matches_appendix_a(d):
    prior = make_prior(d)
    x = np.random.default_rng(5).normal(size=(6, d))
    ours = C.nw_posterior(prior, *stats_of(x))
    for got, want in zip(ours, textbook_posterior(prior, x)):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_nw_predictive_is_ratio_of_marginals(d):
    prior = make_prior(d)
    x = np.random.default_rng(20 + d).normal(size=(6, d))
    log_marg = [float(C.nw_log_marginal(prior, *stats_of(x[:n]))) for n in range(7)]
    assert log_marg[0] == pytest.approx(0.0, abs=1e-12)
    for n in range(6):
        lp = float(C.nw_log_predictive(prior, jnp.asarray(x[n]), *stats_of(x[:n])))
        assert lp == pytest.approx(log_marg[n + 1] - log_marg[n], abs=1e-10)
    # So the marginal is the product of the sequential predictives, whatever the order of the points.
    rev = x[::-1]
    lp_rev = sum(float(C.nw_log_predictive(prior, jnp.asarray(rev[n]), *stats_of(rev[:n]))) for n in range(6))
    assert lp_rev == pytest.approx(log_marg[6], abs=1e-10)


def test_nw_log_marginal_of_no_points_is_zero():
    prior = make_prior(2)
    assert float(C.nw_log_marginal(prior, 0, jnp.zeros(2), jnp.zeros((2, 2)))) == pytest.approx(
        0.0, abs=1e-12
    )
    batched = C.nw_log_marginal(prior, jnp.zeros(3), jnp.zeros((3, 2)), jnp.zeros((3, 2, 2)))
    np.testing.assert_allclose(np.asarray(batched), 0.0, atol=1e-12)


def test_nw_prior_predictive_matches_monte_carlo():
    # n = 0: p(x) = E[N(x | mu, Sigma)] with Sigma ~ IW(T0, nu0), mu | Sigma ~ N(mu0, Sigma / kappa0).
    d = 2
    prior = make_prior(d)
    rng = np.random.default_rng(123)
    mu, sigma = draw_niw(rng, prior.mu0, prior.kappa0, prior.nu0, prior.T0, 200_000)
    xs = np.asarray(prior.mu0) + np.array([[0.0, 0.0], [1.0, -0.5], [-2.0, 1.5]])
    stats0 = stats_of(np.zeros((0, d)))
    df, loc, scale = C.nw_predictive(prior, *stats0)
    wishart_reading = prior._replace(T0=jnp.linalg.inv(prior.T0))
    for x in xs:
        est, se = mc_log_mean(gaussian_logpdf(x, mu, sigma))
        exact = float(C.nw_log_predictive(prior, jnp.asarray(x), *stats0))
        assert se < 0.02
        assert abs(est - exact) < Z_MAX * se, (x, est, exact, se)
        # Power: T0 read as a Wishart (precision) scale, or Eq. A.7 without its (kappa + 1) / kappa factor,
        # would be far outside the error bars.
        wrong_scale = float(C.mvt_logpdf(jnp.asarray(x), df, loc, scale * prior.kappa0 / (prior.kappa0 + 1)))
        wrong_t0 = float(C.nw_log_predictive(wishart_reading, jnp.asarray(x), *stats0))
        assert min(abs(est - wrong_scale), abs(est - wrong_t0)) > 10 * se


def test_nw_posterior_predictive_matches_monte_carlo():
    # Posterior parameters from the textbook form of A.3-A.6, Sigma ~ scipy invwishart(nu_n, T_n).
    d = 2
    prior = make_prior(d)
    rng = np.random.default_rng(321)
    data = np.asarray(prior.mu0) + rng.normal(size=(4, d))
    mu_n, kappa_n, nu_n, T_n = textbook_posterior(prior, data)
    mu, sigma = draw_niw(rng, mu_n, kappa_n, nu_n, T_n, 200_000)
    for x in [data.mean(axis=0), data[0] + 1.0]:
        est, se = mc_log_mean(gaussian_logpdf(x, mu, sigma))
        exact = float(C.nw_log_predictive(prior, jnp.asarray(x), *stats_of(data)))
        assert se < 0.01
        assert abs(est - exact) < Z_MAX * se, (x, est, exact, se)


def test_nw_log_marginal_matches_monte_carlo_over_the_prior():
    # p(x_1, x_2) = E_prior[N(x_1 | mu, Sigma) N(x_2 | mu, Sigma)]: independent of the posterior formulas.
    d = 2
    prior = make_prior(d)
    rng = np.random.default_rng(99)
    mu, sigma = draw_niw(rng, prior.mu0, prior.kappa0, prior.nu0, prior.T0, 200_000)
    data = np.asarray(prior.mu0) + np.array([[0.3, -0.2], [-0.4, 0.6]])
    log_w = gaussian_logpdf(data[0], mu, sigma) + gaussian_logpdf(data[1], mu, sigma)
    est, se = mc_log_mean(log_w)
    exact = float(C.nw_log_marginal(prior, *stats_of(data)))
    assert se < 0.01
    assert abs(est - exact) < Z_MAX * se, (est, exact, se)


def test_nw_functions_batch_over_clusters():
    d, k = 2, 3
    prior = make_prior(d)
    rng = np.random.default_rng(4)
    clusters = [rng.normal(size=(m, d)) for m in (0, 1, 5)]
    per = [stats_of(c) for c in clusters]
    n = jnp.asarray([p[0] for p in per], dtype=float)
    sx = jnp.stack([p[1] for p in per])
    sxx = jnp.stack([p[2] for p in per])
    x = jnp.asarray(rng.normal(size=d))
    batched = np.asarray(C.nw_log_predictive(prior, x, n, sx, sxx))
    assert batched.shape == (k,)
    xs = jnp.asarray(rng.normal(size=(2, k, d)))  # several points against every cluster at once
    grid = np.asarray(C.nw_log_predictive(prior, xs, n, sx, sxx))
    assert grid.shape == (2, k)
    marg = np.asarray(C.nw_log_marginal(prior, n, sx, sxx))
    for j, p in enumerate(per):
        assert batched[j] == pytest.approx(float(C.nw_log_predictive(prior, x, *p)), abs=1e-12)
        for i in range(2):
            assert grid[i, j] == pytest.approx(float(C.nw_log_predictive(prior, xs[i, j], *p)), abs=1e-12)
        assert marg[j] == pytest.approx(float(C.nw_log_marginal(prior, *p)), abs=1e-12)


# -------------------------------------------------------------------------------- Dirichlet-multinomial


@pytest.mark.parametrize("beta", [0.5, [0.2, 1.0, 3.0, 0.7]])
def test_dirmult_predictive_sums_to_one_and_is_ratio_of_marginals(beta):
    counts = np.array([[0, 0, 0, 0], [3, 0, 1, 7], [1, 1, 1, 1]])
    lp = np.asarray(C.dirmult_log_predictive(counts, beta))
    assert lp.shape == counts.shape
    np.testing.assert_allclose(np.exp(lp).sum(axis=-1), 1.0, rtol=1e-12)
    base = np.asarray(C.dirmult_log_marginal(counts, beta))
    assert base.shape == (3,)
    for label in range(4):
        more = counts.copy()
        more[:, label] += 1
        np.testing.assert_allclose(
            lp[:, label], np.asarray(C.dirmult_log_marginal(more, beta)) - base, atol=1e-12
        )
    b = np.broadcast_to(np.asarray(beta, dtype=float), (4,))
    np.testing.assert_allclose(np.exp(lp[1]), (counts[1] + b) / (counts[1] + b).sum(), rtol=1e-12)


def test_dirmult_marginal_is_product_of_predictives_and_zero_without_labels():
    beta = np.array([0.4, 2.0, 1.1])
    assert float(C.dirmult_log_marginal(np.zeros(3, dtype=int), beta)) == pytest.approx(0.0, abs=1e-12)
    labels = [2, 0, 0, 1, 2, 2, 0]
    counts, total = np.zeros(3, dtype=int), 0.0
    for lab in labels:
        total += float(C.dirmult_log_predictive(counts, beta)[lab])
        counts[lab] += 1
    assert float(C.dirmult_log_marginal(counts, beta)) == pytest.approx(total, abs=1e-12)


def test_dirmult_marginal_matches_monte_carlo():
    # p(sequence) = E_{theta ~ Dir(beta)} prod_l theta_l^{n_l}.
    beta = np.array([0.8, 1.5, 2.5])
    counts = np.array([2, 0, 3])
    theta = np.random.default_rng(2).dirichlet(beta, size=200_000)
    est, se = mc_log_mean(np.sum(counts * np.log(theta), axis=-1))
    exact = float(C.dirmult_log_marginal(counts, beta))
    assert se < 0.01
    assert abs(est - exact) < Z_MAX * se
