"""The Dirichlet-process Gaussian mixture of thesis Sec. 2.5.1 (Fig. 2.5), twice.

Exact model (restaurant form, Sec. 2.5.1.6). With the DP draw G and the cluster Gaussians integrated out, the
joint of data x and assignments c is

    log p(x, c) = log CRP(c | alpha) + sum_k log p(x[k] | NW),                                      (collapsed)

where CRP(c | alpha) is the product of the seating probabilities of Eq. 2.81 and p(x[k] | NW) the marginal
likelihood of cluster k's points under the normal-inverse-Wishart prior of Appendix A.1 (the product of the
Eq. A.7 predictives). This is the density the collapsed Gibbs sampler of ``spatialzoo.inference.dpgmm`` targets
(its conditionals are Eq. 2.82) and the scale on which every sampler reports ``log_joint``.

Declarative twin (``dpgmm``). The DP is truncated at ``truncation`` atoms by stick-breaking (Eqs. 2.86-2.88,
Beta(1, alpha) sticks, the last stick set to one), each atom a Gaussian with precision Lambda ~ Wishart(nu0, T0^-1)
(so Sigma ~ InvWishart(T0, nu0)) and mean mu | Lambda ~ N(mu0, (kappa0 Lambda)^-1) (Eq. 2.92-2.94). The
assignments are summed out in the likelihood (a MixtureSameFamily), so NUTS sees only continuous sites; the
assignments are then drawn from their exact conditional for every posterior draw (``assignment_log_probs``).
"""

from collections.abc import Mapping
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import gammaln

from spatialzoo.models import processes
from spatialzoo.models.conjugate import NormalWishart, nw_log_marginal, nw_log_predictive, nw_posterior

CONFIG_KEYS = ("alpha", "mu0", "kappa0", "nu0", "T0", "truncation")


@dataclass(frozen=True)
class DPGMMConfig:
    """Hyperparameters; defaults are those of Fig. 2.5. ``mu0``/``T0`` of None mean zeros / 0.0025 I."""

    alpha: float = 1.0
    mu0: tuple | None = None
    kappa0: float = 0.2
    nu0: float = 5.0
    T0: tuple | None = None
    truncation: int = 20

    def prior(self, dim: int) -> NormalWishart:
        """The normal-Wishart prior for d = ``dim`` data; ValueError when mu0, T0 or nu0 do not fit d."""
        mu0 = np.zeros(dim) if self.mu0 is None else np.asarray(self.mu0, dtype=float)
        T0 = 0.0025 * np.eye(dim) if self.T0 is None else np.asarray(self.T0, dtype=float)
        if mu0.shape != (dim,):
            raise ValueError(f"mu0 must have length {dim} (the data dimension), got shape {mu0.shape}")
        if T0.shape != (dim, dim):
            raise ValueError(f"T0 must be a {dim} x {dim} matrix (the data dimension), got shape {T0.shape}")
        if not self.nu0 > dim - 1:
            raise ValueError(f"nu0 must exceed d - 1 = {dim - 1} for d = {dim}, got {self.nu0}")
        return NormalWishart(jnp.asarray(mu0), float(self.kappa0), float(self.nu0), jnp.asarray(T0))


def load_config(raw: Mapping | None) -> DPGMMConfig:
    """Validate a config mapping (every key optional) into a DPGMMConfig; ValueError naming the bad key."""
    raw = dict(raw or {})
    unknown = sorted(set(raw) - set(CONFIG_KEYS))
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; allowed: {list(CONFIG_KEYS)}")
    for key in ("alpha", "kappa0", "nu0"):
        if key in raw:
            value = raw[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"{key} must be a finite number, got {value!r}")
    for key in ("alpha", "kappa0"):
        if key in raw and raw[key] <= 0:
            raise ValueError(f"{key} must be > 0, got {raw[key]!r}")
    if "truncation" in raw:
        t = raw["truncation"]
        if isinstance(t, bool) or not isinstance(t, int) or t < 2:
            raise ValueError(f"truncation must be an integer >= 2, got {t!r}")
    if "mu0" in raw:
        mu0 = np.asarray(raw["mu0"], dtype=object)
        if mu0.ndim != 1 or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in mu0):
            raise ValueError(f"mu0 must be a list of finite numbers, got {raw['mu0']!r}")
        raw["mu0"] = tuple(float(v) for v in mu0)
    if "T0" in raw:
        try:
            T0 = np.asarray(raw["T0"], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"T0 must be a square list of lists of numbers, got {raw['T0']!r}") from None
        if T0.ndim != 2 or T0.shape[0] != T0.shape[1] or not np.all(np.isfinite(T0)):
            raise ValueError(f"T0 must be a finite square matrix, got shape {T0.shape}")
        if not np.allclose(T0, T0.T):
            raise ValueError("T0 must be symmetric positive definite; it is not symmetric")
        if np.linalg.eigvalsh(T0).min() <= 0:
            raise ValueError("T0 must be symmetric positive definite; it has a non-positive eigenvalue")
        raw["T0"] = tuple(map(tuple, T0.tolist()))
    config = DPGMMConfig(**raw)
    if "mu0" in raw and "T0" in raw and len(config.mu0) != len(config.T0):
        raise ValueError(f"mu0 has length {len(config.mu0)} but T0 is {len(config.T0)} x {len(config.T0)}")
    if "nu0" in raw and "T0" in raw:
        config.prior(len(config.T0))
    return config


def cluster_log_score(counts, sx, sxx, alpha, prior: NormalWishart):
    """Each cluster's factor of the collapsed joint, log alpha + log Gamma(n_k) + log p(x[k] | NW) (the CRP of
    Eq. 2.81 and the marginal likelihood of App. A.1); 0 for empty slots. log p(x, c) is their sum plus
    log Gamma(alpha) - log Gamma(alpha + N), so a split or merge changes only the clusters it touches."""
    counts = jnp.asarray(counts)
    per_cluster = jnp.log(alpha) + gammaln(jnp.maximum(counts, 1)) + nw_log_marginal(prior, counts, sx, sxx)
    return jnp.where(counts > 0, per_cluster, 0.0)


def log_joint_from_stats(counts, sx, sxx, alpha, prior: NormalWishart):
    """Collapsed log p(x, c) from per-cluster sufficient statistics (leading axes batch; axis -1 of counts is
    the cluster slot). Empty slots contribute nothing (their marginal likelihood is 1)."""
    n = jnp.sum(counts, axis=-1)
    return jnp.sum(cluster_log_score(counts, sx, sxx, alpha, prior), axis=-1) + gammaln(alpha) - gammaln(alpha + n)


def cluster_stats(x, assignment, n_slots: int):
    """(counts, sums, sums of outer products) per cluster slot for integer ``assignment`` (..., N) < n_slots,
    as segment sums: O(N d^2) whatever the number of slots."""
    assignment = jnp.asarray(assignment)
    outer = x[:, :, None] * x[:, None, :]

    def one(labels):
        counts = jax.ops.segment_sum(jnp.ones(labels.shape, x.dtype), labels, n_slots)
        return counts, jax.ops.segment_sum(x, labels, n_slots), jax.ops.segment_sum(outer, labels, n_slots)

    stats = jax.vmap(one)(assignment.reshape((-1, assignment.shape[-1])))
    return tuple(s.reshape(assignment.shape[:-1] + s.shape[1:]) for s in stats)


def log_joint(x, assignment, config: DPGMMConfig):
    """Collapsed log p(x, c) of the exact model for assignments (..., N) (any integer labels >= 0)."""
    x = jnp.asarray(x, dtype=jnp.float64)
    assignment = jnp.asarray(assignment)
    prior = config.prior(x.shape[-1])
    counts, sx, sxx = cluster_stats(x, assignment, int(assignment.max()) + 1)
    return log_joint_from_stats(counts, sx, sxx, config.alpha, prior)


def nw_posterior_sample(key, prior: NormalWishart, counts, sx, sxx, shape_extra=None):
    """One draw (mean, precision_tril) of a cluster's Gaussian from its normal-Wishart posterior (Eqs. A.3-A.6):
    Lambda ~ Wishart(nu_n, T_n^-1) (the ``precision_tril`` site of ``dpgmm`` with T_n for T0), by Bartlett's
    decomposition Lambda = (C A)(C A)^T with C C^T = T_n^-1, A lower triangular, A_jj^2 ~ chi^2(nu_n - j) and
    standard normals below the diagonal; and mu | Lambda ~ N(mu_n, (kappa_n Lambda)^-1). One cluster (vmap it).

    ``shape_extra``: further Gamma(shape, 1) variates drawn in the same call (a sampler's Dirichlet weights),
    returned third; one gamma call site keeps compilation short."""
    mu_n, kappa_n, nu_n, T_n = nw_posterior(prior, counts, sx, sxx)
    d = prior.dim
    key_g, key_a, key_z = jax.random.split(key, 3)
    extra = jnp.zeros((0,)) if shape_extra is None else jnp.atleast_1d(shape_extra)
    gammas = jax.random.gamma(key_g, jnp.concatenate([(nu_n - jnp.arange(d)) / 2, extra]))
    below = jnp.tril(jax.random.normal(key_a, (d, d), dtype=mu_n.dtype), -1)
    bartlett = below + jnp.diag(jnp.sqrt(2 * gammas[:d]))
    tril = jnp.linalg.cholesky(jnp.linalg.inv(T_n)) @ bartlett
    z = jax.random.normal(key_z, mu_n.shape, dtype=mu_n.dtype)
    mean = mu_n + _solve_upper(tril, z) / jnp.sqrt(kappa_n)
    return (mean, tril) if shape_extra is None else (mean, tril, gammas[d:])


def predictive_grid(x, assignment, config: DPGMMConfig, points):
    """Posterior predictive of a new point given (x, c) at ``points`` (M, d) (Eq. 2.68 with the CRP weights):
    returns (log density (M,), most likely cluster (M,)), where the most likely cluster is -1 for "a new
    cluster" (the red area of Fig. 2.5)."""
    x = jnp.asarray(x, dtype=jnp.float64)
    assignment = np.asarray(assignment)
    prior = config.prior(x.shape[-1])
    n_slots = int(assignment.max()) + 1
    counts, sx, sxx = cluster_stats(x, jnp.asarray(assignment), n_slots)
    points = jnp.asarray(points, dtype=jnp.float64)
    log_pred = nw_log_predictive(prior, points[:, None, :], counts, sx, sxx)  # (M, K)
    log_new = nw_log_predictive(prior, points, 0, jnp.zeros_like(sx[0]), jnp.zeros_like(sxx[0]))
    n = x.shape[0]
    terms = jnp.concatenate(
        [jnp.where(counts > 0, jnp.log(jnp.maximum(counts, 1)) + log_pred, -jnp.inf),
         (jnp.log(config.alpha) + log_new)[:, None]], axis=1
    ) - jnp.log(config.alpha + n)
    best = jnp.argmax(terms, axis=1)
    return jax.scipy.special.logsumexp(terms, axis=1), jnp.where(best == n_slots, -1, best)


def dpgmm(x, *, alpha, prior: NormalWishart, truncation):
    """The truncated stick-breaking DP Gaussian mixture (numpyro model; assignments summed out).

    Sites: ``sticks`` (T-1 Beta(1, alpha) breaks, Eq. 2.87), ``weights`` (deterministic, Eq. 2.88),
    ``precision_tril`` (Cholesky factor of each component precision, Wishart(nu0, T0^-1)), ``mean_std`` and the
    deterministic ``mean`` ~ N(mu0, (kappa0 Lambda)^-1) (non-centred, so NUTS does not meet the funnel between
    an empty component's mean and precision), and the observed ``x``.
    """
    with numpyro.plate("sticks_plate", truncation - 1):
        sticks = numpyro.sample("sticks", dist.Beta(1.0, alpha))
    weights = numpyro.deterministic("weights", processes.truncated_stick_breaking_weights(sticks, jnp))
    d = prior.mu0.shape[-1]
    with numpyro.plate("components", truncation):
        precision_tril = numpyro.sample("precision_tril", dist.WishartCholesky(prior.nu0, rate_matrix=prior.T0))
        # mu | Lambda ~ N(mu0, (kappa0 Lambda)^-1), non-centred: mu = mu0 + L^-T z / sqrt(kappa0), z ~ N(0, I).
        mean_std = numpyro.sample("mean_std", dist.Normal(jnp.zeros(d), 1.0).to_event(1))
    mean = numpyro.deterministic("mean", prior.mu0 + _solve_upper(precision_tril, mean_std) / jnp.sqrt(prior.kappa0))
    precision = precision_tril @ jnp.swapaxes(precision_tril, -1, -2)
    components = dist.MultivariateNormal(mean, precision_matrix=precision)
    with numpyro.plate("points", x.shape[0]):
        numpyro.sample("x", dist.MixtureSameFamily(dist.Categorical(probs=weights), components), obs=x)


def _solve_upper(tril, z):
    """L^-T z for lower-triangular L (batched): a draw of N(0, (L L^T)^-1) from a standard normal z."""
    return jax.scipy.linalg.solve_triangular(jnp.swapaxes(tril, -1, -2), z[..., None], lower=False)[..., 0]


def assignment_log_probs(x, weights, mean, precision_tril):
    """log p(c_i = k | weights, means, precisions, x_i), normalized over k: shape (..., N, T) for parameter
    arrays with leading batch axes (...,). With Lambda = L L^T, log N(x | mu, Lambda^-1) = sum_j log L_jj
    - |L^T (x - mu)|^2 / 2 + const (the constant cancels in the normalization)."""
    white = (jnp.einsum("nj,...kji->...nki", x, precision_tril)
             - jnp.einsum("...kj,...kji->...ki", mean, precision_tril)[..., None, :, :])
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(precision_tril, axis1=-2, axis2=-1)), axis=-1)
    logits = jnp.log(weights)[..., None, :] + half_logdet[..., None, :] - 0.5 * jnp.sum(white**2, axis=-1)
    return logits - jax.scipy.special.logsumexp(logits, axis=-1, keepdims=True)
