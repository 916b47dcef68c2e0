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
assignments are summed out in the likelihood (the log-sum over components of ``assignment_log_probs``), so NUTS
sees only continuous sites; the assignments are then drawn from their exact conditional for every posterior
draw (from the same ``assignment_log_probs``).
"""

import functools
from collections.abc import Mapping
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import gammaln
from numpyro.distributions.util import cholesky_of_inverse

from spatialzoo.config import Constraint, check_values, integer, load_dataclass, number
from spatialzoo.models import conjugate, processes
from spatialzoo.models.conjugate import NormalWishart, nw_log_marginal, nw_log_predictive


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


def _numbers(raw) -> tuple:
    """A JSON list of numbers as a tuple of floats (ValueError for anything else: a string, booleans)."""
    if not isinstance(raw, (list, tuple)) or not all(_is_number(v) for v in raw):
        raise ValueError("not a list of numbers")
    return tuple(float(v) for v in raw)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _rows(raw) -> tuple:
    """A JSON list of lists of numbers as a tuple of tuples of floats."""
    if not isinstance(raw, (list, tuple)):
        raise ValueError("not a list of lists")
    return tuple(_numbers(row) for row in raw)


def _finite(values) -> bool:
    return bool(np.all(np.isfinite(np.asarray(values, dtype=float))))


def _square(rows) -> bool:
    return len(rows) >= 1 and all(len(row) == len(rows) for row in rows) and _finite(rows)


def _symmetric(rows) -> bool:
    T0 = np.asarray(rows, dtype=float)
    return bool(np.allclose(T0, T0.T))


def _positive_definite(rows) -> bool:
    return bool(np.linalg.eigvalsh(np.asarray(rows, dtype=float)).min() > 0)


def _optional(check):
    """``check`` for a value that may also be None (the default: zeros / 0.0025 I in the data's dimension)."""
    return lambda v: v is None or check(v)


CONSTRAINTS = {
    "alpha": number(0, low_open=True),
    "mu0": Constraint(_optional(lambda v: len(v) >= 1 and _finite(v)), "a list of finite numbers", _numbers),
    "kappa0": number(0, low_open=True),
    "nu0": number(0, low_open=True),  # and > d - 1: against T0 or mu0 here, the data in DPGMMConfig.prior
    "T0": Constraint(_optional(_square), "a square matrix: a list of d lists of d finite numbers", _rows),
    "truncation": integer(low=2),
}
"""One constraint per DPGMMConfig field (``spatialzoo.config.load_dataclass``); mu0 and T0 arrive as JSON lists
and are kept as tuples (the config is hashable: jitted functions take it as a static argument)."""

MATRIX_CHECKS = (
    ("T0", Constraint(_optional(_symmetric), "symmetric (and positive definite)")),
    ("T0", Constraint(_optional(_positive_definite), "positive definite (all eigenvalues > 0)")),
)
"""Checks of a field already known to be a square matrix, one problem each, in order."""


def load_config(raw: Mapping | None) -> DPGMMConfig:
    """A DPGMMConfig from a JSON object (every key optional): ``load_dataclass`` with ``CONSTRAINTS``, then
    ``MATRIX_CHECKS`` and the checks between fields (mu0's length and nu0 against T0's size). Every refusal is
    a ValueError "config.NAME: must be ..., got VALUE"; mu0 / T0 / nu0 against the data's dimension are checked
    by ``DPGMMConfig.prior`` (the zoo adapter's ``check``)."""
    config = load_dataclass(DPGMMConfig, raw, CONSTRAINTS)
    for name, rule in MATRIX_CHECKS:
        check_values({name: getattr(config, name)}, {name: rule}, "config")
    if config.T0 is not None:
        d = len(config.T0)
        if config.mu0 is not None and len(config.mu0) != d:
            raise ValueError(f"config.mu0: must have the length of T0 ({d} x {d}), got {config.mu0!r}")
        if not config.nu0 > d - 1:
            raise ValueError(f"config.nu0: must exceed d - 1 = {d - 1} for the {d} x {d} T0, got {config.nu0!r}")
    elif config.mu0 is not None and not config.nu0 > len(config.mu0) - 1:
        d = len(config.mu0)
        raise ValueError(f"config.nu0: must exceed d - 1 = {d - 1} for the length-{d} mu0, got {config.nu0!r}")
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


def predictive_grid(x, assignment, config: DPGMMConfig, points):
    """Posterior predictive of a new point given (x, c) at ``points`` (M, d) (Eq. 2.68 with the CRP weights):
    returns (log density (M,), most likely cluster (M,)), where the most likely cluster is -1 for "a new
    cluster" (the red area of Fig. 2.5)."""
    assignment = np.asarray(assignment)
    return _predictive_grid(jnp.asarray(x, dtype=jnp.float64), jnp.asarray(assignment),
                            jnp.asarray(points, dtype=jnp.float64), config, int(assignment.max()) + 1)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _predictive_grid(x, assignment, points, config: DPGMMConfig, n_slots: int):
    prior = config.prior(x.shape[-1])
    counts, sx, sxx = cluster_stats(x, assignment, n_slots)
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

    Sites: ``sticks`` (T-1 Beta(1, alpha) breaks, Eq. 2.87), ``weights`` (deterministic, Eq. 2.88), each
    component's precision Lambda = L L^T ~ Wishart(nu0, T0^-1) (Eqs. 2.92-2.94) as the deterministic Cholesky
    factor ``precision_tril`` L = C A, where C C^T = T0^-1 and ``precision_std`` A ~ WishartCholesky(nu0, I)
    (Bartlett's factor of a standard Wishart: NUTS' unconstrained coordinates are on the unit scale whatever
    T0 is), ``mean_std`` and the deterministic ``mean`` ~ N(mu0, (kappa0 Lambda)^-1) (non-centred, so NUTS does
    not meet the funnel between an empty component's mean and precision), and the observed ``x`` (a factor: the
    mixture likelihood, the log-sum over components of ``assignment_log_probs``).
    """
    with numpyro.plate("sticks_plate", truncation - 1):
        sticks = numpyro.sample("sticks", dist.Beta(1.0, alpha))
    weights = numpyro.deterministic("weights", processes.truncated_stick_breaking_weights(sticks, jnp))
    d = prior.mu0.shape[-1]
    with numpyro.plate("components", truncation):
        precision_std = numpyro.sample("precision_std", dist.WishartCholesky(prior.nu0, scale_tril=jnp.eye(d)))
        # mu | Lambda ~ N(mu0, (kappa0 Lambda)^-1), non-centred: mu = mu0 + L^-T z / sqrt(kappa0), z ~ N(0, I).
        mean_std = numpyro.sample("mean_std", dist.Normal(jnp.zeros(d), 1.0).to_event(1))
    precision_tril = numpyro.deterministic("precision_tril", cholesky_of_inverse(prior.T0) @ precision_std)
    mean_offset = conjugate.normal_from_precision_tril(precision_tril, mean_std) / jnp.sqrt(prior.kappa0)
    mean = numpyro.deterministic("mean", prior.mu0 + mean_offset)
    log_lik = jax.scipy.special.logsumexp(assignment_log_probs(x, weights, mean, precision_tril), axis=-1)
    numpyro.factor("x", jnp.sum(log_lik))


def assignment_log_probs(x, weights, mean, precision_tril):
    """log p(x_i, c_i = k | weights, means, precisions) = log w_k + log N(x_i | mu_k, Lambda_k^-1), shape
    (..., N, T) for parameter arrays with leading batch axes (...,): unnormalized over k, which is all a
    categorical draw of c_i needs; its log-sum over k is log p(x_i | parameters). With Lambda = L L^T,
    log N(x | mu, Lambda^-1) = sum_j log L_jj - |L^T (x - mu)|^2 / 2 - d / 2 log(2 pi)."""
    white = (jnp.einsum("nj,...kji->...nki", x, precision_tril)
             - jnp.einsum("...kj,...kji->...ki", mean, precision_tril)[..., None, :, :])
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(precision_tril, axis1=-2, axis2=-1)), axis=-1)
    log_norm = jnp.log(weights) + half_logdet - 0.5 * x.shape[-1] * jnp.log(2 * jnp.pi)
    return log_norm[..., None, :] - 0.5 * jnp.sum(white**2, axis=-1)
