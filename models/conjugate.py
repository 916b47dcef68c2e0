"""Conjugate predictive densities used by the collapsed samplers (thesis Appendix A.1, Eq. 5.16).

Normal-Wishart (Appendix A.1). The prior over a Gaussian's mean and covariance is

    Sigma ~ InvWishart(T0, nu0),    mu | Sigma ~ N(mu0, Sigma / kappa0),

so T0 is the inverse-Wishart scale (a prior *covariance* scale, as the thesis says). Given n points with sum
``sx`` and sum of outer products ``sxx`` the posterior parameters are Eqs. A.3-A.6 and the posterior predictive
of a new point is the multivariate t of Eq. A.7 with density A.8. All functions take sufficient statistics, not
points, so a sampler can keep them incrementally; leading axes broadcast (one set of statistics per cluster).
A t density evaluated many times is factored once (``factor_t``: the inverse Cholesky factor of its scale and
its x-independent terms), so each evaluation costs O(d^2); ``nw_posterior_sample`` draws a Gaussian from the
posterior.

Dirichlet-multinomial (Eq. 5.16): a categorical label distribution with a symmetric or general Dirichlet prior,
integrated out, predicts label ``l`` with probability (n_l + beta_l) / (n + sum(beta)).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro.distributions as dist
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import gammaln, multigammaln


class NormalWishart(NamedTuple):
    """Normal-inverse-Wishart hyperparameters (mu0, kappa0, nu0, T0) of Appendix A.1."""

    mu0: jnp.ndarray
    kappa0: float
    nu0: float
    T0: jnp.ndarray

    @property
    def dim(self) -> int:
        return self.mu0.shape[-1]


def nw_posterior(prior: NormalWishart, n, sx, sxx):
    """Posterior parameters (mu_n, kappa_n, nu_n, T_n) of Eqs. A.1-A.6 from sufficient statistics.

    n: (...,) counts; sx: (..., d) sums; sxx: (..., d, d) sums of outer products x x^T.
    The scatter matrix S of A.2 and the (mu0 - xbar) term of A.4 are combined into the algebraically equal
    ``sxx + kappa0 mu0 mu0^T - kappa_n mu_n mu_n^T``, which stays defined at n = 0.
    """
    n = jnp.asarray(n, dtype=sx.dtype)
    kappa_n = prior.kappa0 + n
    nu_n = prior.nu0 + n
    mu_n = (prior.kappa0 * prior.mu0 + sx) / kappa_n[..., None]
    T_n = (
        prior.T0
        + sxx
        + prior.kappa0 * jnp.outer(prior.mu0, prior.mu0)
        - kappa_n[..., None, None] * mu_n[..., :, None] * mu_n[..., None, :]
    )
    return mu_n, kappa_n, nu_n, T_n


def nw_predictive(prior: NormalWishart, n, sx, sxx):
    """Parameters (df, loc, scale) of the posterior predictive t distribution, Eq. A.7."""
    d = prior.dim
    mu_n, kappa_n, nu_n, T_n = nw_posterior(prior, n, sx, sxx)
    df = nu_n - d + 1
    scale = T_n * ((kappa_n + 1) / (kappa_n * df))[..., None, None]
    return df, mu_n, scale


class FactoredT(NamedTuple):
    """The d-variate t density t_df(loc, scale) of Eq. A.8, factored for repeated evaluation (leading axes
    batch)."""

    df: jnp.ndarray  # degrees of freedom
    loc: jnp.ndarray  # (..., d) location
    whiten: jnp.ndarray  # (..., d, d) inverse Cholesky factor W of the scale: Mahalanobis |W (x - loc)|^2
    log_norm: jnp.ndarray  # the x-independent part of log t (Eq. A.8)


def factor_t(df, loc, scale) -> FactoredT:
    """``FactoredT`` of t_df(loc, scale) (Eq. A.8), batched over leading axes: one Cholesky factorization."""
    d = loc.shape[-1]
    chol = jnp.linalg.cholesky(scale)
    whiten = solve_triangular(chol, jnp.broadcast_to(jnp.eye(d), chol.shape), lower=True)
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    log_norm = gammaln((df + d) / 2) - gammaln(df / 2) - half_logdet - 0.5 * d * jnp.log(df * jnp.pi)
    return FactoredT(df, loc, whiten, log_norm)


def t_logpdf_whitened(t: FactoredT, white):
    """log t(x) (Eq. A.8) from the whitened residual ``white`` = W (x - loc) (..., d)."""
    d = t.loc.shape[-1]
    return t.log_norm - 0.5 * (t.df + d) * jnp.log1p(jnp.sum(white**2, axis=-1) / t.df)


def factored_t_logpdf(t: FactoredT, x):
    """log t(x) (Eq. A.8) for x broadcasting against ``t.loc``: O(d^2) per evaluation."""
    return t_logpdf_whitened(t, jnp.einsum("...ij,...j->...i", t.whiten, x - t.loc))


def mvt_logpdf(x, df, loc, scale):
    """Log-density of the d-variate t distribution t_df(loc, scale), Eq. A.8 (batched over leading axes)."""
    return factored_t_logpdf(factor_t(df, loc, scale), x)


def nw_log_predictive(prior: NormalWishart, x, n, sx, sxx):
    """log p(x | points with statistics (n, sx, sxx)) under the normal-Wishart prior (Eqs. A.7-A.8)."""
    df, loc, scale = nw_predictive(prior, n, sx, sxx)
    return mvt_logpdf(x, df, loc, scale)


def nw_log_marginal(prior: NormalWishart, n, sx, sxx):
    """log p(x_1, ..., x_n) with the Gaussian integrated out (the product of the A.7 predictives).

    Closed form: -n d/2 log(pi) + log Gamma_d(nu_n/2) - log Gamma_d(nu0/2) + nu0/2 log|T0| - nu_n/2 log|T_n|
    + d/2 (log kappa0 - log kappa_n). Equals 0 for n = 0.
    """
    d = prior.dim
    _, kappa_n, nu_n, T_n = nw_posterior(prior, n, sx, sxx)
    n = jnp.asarray(n, dtype=sx.dtype)
    _, logdet_n = jnp.linalg.slogdet(T_n)
    _, logdet_0 = jnp.linalg.slogdet(prior.T0)
    return (
        -0.5 * n * d * jnp.log(jnp.pi)
        + multigammaln(nu_n / 2, d)
        - multigammaln(jnp.asarray(prior.nu0 / 2, dtype=sx.dtype), d)
        + 0.5 * prior.nu0 * logdet_0
        - 0.5 * nu_n * logdet_n
        + 0.5 * d * (jnp.log(prior.kappa0) - jnp.log(kappa_n))
    )


def normal_from_precision_tril(tril, z):
    """L^-T z for lower-triangular L (batched): a draw of N(0, (L L^T)^-1) from a standard normal z."""
    return solve_triangular(jnp.swapaxes(tril, -1, -2), z[..., None], lower=False)[..., 0]


def nw_posterior_sample(key, prior: NormalWishart, n, sx, sxx):
    """One draw (mean, precision_tril) of the Gaussian of points with statistics (n, sx, sxx) from its
    normal-Wishart posterior (Eqs. A.3-A.6), batched over leading axes: the precision Lambda = L L^T ~
    Wishart(nu_n, T_n^-1) (numpyro's ``WishartCholesky``, Bartlett's decomposition; L is returned) and
    mu | Lambda ~ N(mu_n, (kappa_n Lambda)^-1)."""
    mu_n, kappa_n, nu_n, T_n = nw_posterior(prior, n, sx, sxx)
    key_w, key_z = jax.random.split(key)
    tril = dist.WishartCholesky(nu_n, rate_matrix=T_n, validate_args=False).sample(key_w)  # checked by callers
    z = jax.random.normal(key_z, mu_n.shape, dtype=mu_n.dtype)
    return mu_n + normal_from_precision_tril(tril, z) / jnp.sqrt(kappa_n)[..., None], tril


def dirmult_log_predictive(counts, beta):
    """log p(next label = l | label counts) for every label l (Eq. 5.16), shape of ``counts``."""
    counts = jnp.asarray(counts)
    beta = jnp.broadcast_to(jnp.asarray(beta, dtype=jnp.result_type(float)), counts.shape)
    total = jnp.sum(counts + beta, axis=-1, keepdims=True)
    return jnp.log(counts + beta) - jnp.log(total)


def dirmult_log_marginal(counts, beta):
    """log p(a particular label sequence with these counts) under a Dirichlet(beta) prior, integrated out."""
    counts = jnp.asarray(counts)
    beta = jnp.broadcast_to(jnp.asarray(beta, dtype=jnp.result_type(float)), counts.shape)
    return (
        gammaln(jnp.sum(beta, axis=-1))
        - gammaln(jnp.sum(beta + counts, axis=-1))
        + jnp.sum(gammaln(beta + counts) - gammaln(beta), axis=-1)
    )
