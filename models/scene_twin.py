r"""Truncated stick-breaking twin of the Chapter 5 scene model (thesis Sec. 5.1, Eqs. 5.1-5.7), in numpyro.

``models.scene`` holds the exact model (restaurant representation: a type CRP, per-type two-parameter IBPs,
parts integrated out) with its resolved joint and its forward simulator ``sample_prior``. This module writes the
same generative story declaratively, with every process replaced by a finite, fixed-shape approximation, so that
numpyro's machinery (``Predictive`` here; NUTS/HMCGibbs later) can run it. Hyperparameters come from
``SceneConfig`` unchanged (alpha_t, alpha_c, alpha_p, c_p, alpha_eps, nw_kappa0, nw_nu0, nw_t0, label_beta).

The generative model, site by site
----------------------------------
* Types (5.1, 5.12): ``type_stick[k] ~ Beta(1, alpha_t)`` for k < K - 1, the K-th weight takes the remaining
  stick, ``type_weights`` = stick-breaking weights (Eq. 2.88) -- a truncated DP(alpha_t) shared by all scenes.
* Parts of each type (5.3, 5.13-5.16): ``part_prob[k, p] ~ Beta(c_p alpha_p / P, c_p (1 - 1/P))``, the finite
  approximation of the two-parameter beta process BP(c_p, alpha_p); each part has
  ``part_precision ~ Wishart(nw_nu0, rate T0 = nw_t0 I)`` (so Sigma = precision^-1 ~ IW(nu0, T0), exactly the
  covariance prior of ``sample_prior``), ``part_mean ~ N(0, Sigma / nw_kappa0)`` (5.15) and
  ``part_label_probs ~ Dir(label_beta)`` (5.16).
* Scenes (5.2, 5.4, 5.5): ``n_covers[s]`` ~ Pois(alpha_c |A_s|) conditioned on n <= M (a categorical over 0..M);
  slots m < n_covers exist. Each slot has ``cover_x``, ``cover_y`` uniform on the table and ``cover_theta``
  uniform on [-pi, pi], ``cover_type ~ Cat(type_weights)``, ``part_active[s, m, p] ~ Bernoulli(part_prob[type, p])``.
* Objects (5.5): every active part of an existing slot emits one object, ``part_xy ~ N(c + R(theta) mu,
  R(theta) Sigma R(theta)^T)`` (u = R^T (x - c) ~ N(mu, Sigma)) and ``part_label ~ Cat(part_label_probs)``.
* Noise (5.6, 5.10): ``n_noise[s]`` ~ Pois(alpha_eps) conditioned on n <= E; ``noise_xy`` uniform on the table,
  ``noise_label`` uniform over the L labels.

Sites of slots that do not exist (m >= n_covers, e >= n_noise) or parts that are not active are still drawn
(fixed shapes). The pose and type of a cover slot keep their prior density whether the slot exists or not (a
pseudo-prior equal to the prior, so the joint over the fixed-shape space is proper and the marginal of the
existing slots is unchanged); the other unused sites are masked out of the log density.

How it differs from the exact model
-----------------------------------
1. Types: at most K distinct types across all scenes (the exact CRP has unboundedly many). The truncation error
   of the DP is the leftover stick, E[prod_{k<K}(1 - v_k)] = (alpha_t / (1 + alpha_t))^(K-1).
2. Parts: at most P parts per type, and the finite beta approximation is biased at finite P: a cover activates
   on average P alpha_p / (alpha_p + P - 1) parts instead of alpha_p (Poisson(alpha_p) in the exact IBP), a
   relative shortfall of (alpha_p - 1) / (alpha_p + P - 1). It converges to the two-parameter IBP as P grows.
3. Covers and noise: Pois(alpha_c |A_s|) and Pois(alpha_eps) are conditioned on at most M covers and E noise
   objects per scene.
4. Representation: the twin keeps explicit, *labelled* slots, types and parts (stick order) and explicit part
   parameters, where the exact joint is over canonical (label-free) structures with the parameters integrated out;
   the exact joint's combinatorial factors (n_m!, n_eps!, 1 / N_s!, the n_+! of new parts) are the sums over
   these labellings. Objects here are listed by slot and part rather than in random order, which does not change
   any count.
As K, P, M, E -> infinity the twin's prior predictive over the canonical scene statistics tends to the exact
model's; ``tests/test_scene_twin.py`` checks that in distribution (``prior_predictive``, ``twin_prior_summary``,
``exact_prior_summary``).

A tractable likelihood for inference: the Poisson-process relaxation
---------------------------------------------------------------------
Given the objects as an unordered set, "each active part emits exactly one object" makes the likelihood a sum over
matchings (a permanent). ``scene_twin_relaxed`` replaces it: part k of an existing cover j emits a
Poisson(pi_{t_j k}) number of objects (instead of Bernoulli(pi) activation and one object), noise is a Poisson
process of mass alpha_eps, so a scene's objects are one Poisson process whose set density exp(-Lambda)
prod_i lambda(z_i) (``relaxed_log_likelihood``) sums every object-to-source correspondence out exactly. The
activations and the noise count disappear; the other sites are those of ``scene_twin``. It differs from the exact
model in allowing a part to emit zero, one or several objects per cover (the exact model keeps at most one, which
stays the hand-written sampler's model). ``tests/test_scene_twin_relaxed.py`` checks the factor against a
brute-force sum over assignments. The discrete sites ``n_covers`` and ``cover_type`` remain; ``inference.scene_twin``
samples them inside numpyro's HMCGibbs.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.infer import Predictive

from spatialzoo.config import check_values, integer
from spatialzoo.models import processes
from spatialzoo.models.scene import SceneConfig, sample_prior

DEFAULT_CONFIG = SceneConfig()
SUMMARY_STATS = ("covers", "objects", "noise", "types", "parts")


TRUNCATION_RULES = {"K": integer(low=1), "P": integer(low=1), "M": integer(low=1), "E": integer(low=0)}


def check_truncation(K: int, P: int, M: int, E: int):
    """K types, P parts per type, M cover slots and E noise slots per scene (``TRUNCATION_RULES``)."""
    check_values({"K": K, "P": P, "M": M, "E": E}, TRUNCATION_RULES)


def _tables_array(tables) -> np.ndarray:
    arr = np.asarray(tables, dtype=float).reshape(-1, 2)
    if arr.shape[0] == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"tables: need one or more (width, depth) pairs of positive numbers, got {tables!r}")
    return arr


def truncated_poisson(rate, n_max: int) -> dist.Categorical:
    """Pois(rate) conditioned on n <= n_max, as a categorical over 0..n_max (broadcasts over ``rate``)."""
    n = jnp.arange(n_max + 1)
    logits = dist.Poisson(jnp.asarray(rate)[..., None]).log_prob(n)
    return dist.Categorical(logits=logits)


def rotation(theta):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def _global_sites(n_labels: int, config: SceneConfig, K: int, P: int):
    """Type weights (5.1) and the part parameters of every type (5.3, 5.13-5.16), shared by all scenes."""
    if K > 1:
        with numpyro.plate("type_sticks", K - 1):
            v = numpyro.sample("type_stick", dist.Beta(1.0, config.alpha_t))
    else:
        v = jnp.zeros(0)
    type_weights = numpyro.deterministic("type_weights", processes.truncated_stick_breaking_weights(v, jnp))
    # finite beta-process approximation, normal-Wishart positions, Dirichlet labels
    with numpyro.plate("types", K, dim=-2), numpyro.plate("parts", P, dim=-1):
        part_prob = numpyro.sample("part_prob", dist.Beta(config.c_p * config.alpha_p / P,
                                                          config.c_p * (1.0 - 1.0 / P)))
        precision = numpyro.sample("part_precision", dist.Wishart(config.nw_nu0,
                                                                  rate_matrix=config.nw_t0 * jnp.eye(2)))
        cov = jnp.linalg.inv(precision)
        mean = numpyro.sample("part_mean", dist.MultivariateNormal(jnp.zeros(2), cov / config.nw_kappa0))
        label_probs = numpyro.sample("part_label_probs", dist.Dirichlet(jnp.full(n_labels, config.label_beta)))
    return type_weights, part_prob, mean, cov, label_probs


def _cover_sites(width, depth, type_weights, config: SceneConfig, M: int):
    """Per scene the truncated Poisson number of covers (5.2) and per slot a uniform pose (5.4) and a type."""
    S = width.shape[0]
    with numpyro.plate("scenes", S, dim=-1):
        n_covers = numpyro.sample("n_covers", truncated_poisson(config.alpha_c * width * depth, M))
    exists = jnp.arange(M)[None, :] < n_covers[:, None]  # (S, M)
    w2, d2 = width[:, None] / 2, depth[:, None] / 2
    # every slot's pose and type carry their prior density, used or not (a pseudo-prior): the fixed-shape joint
    # is then proper, as NUTS needs, and the marginal of the existing slots is unchanged
    with numpyro.plate("scenes_m", S, dim=-2), numpyro.plate("slots", M, dim=-1):
        cx = numpyro.sample("cover_x", dist.Uniform(-w2, w2))
        cy = numpyro.sample("cover_y", dist.Uniform(-d2, d2))
        theta = numpyro.sample("cover_theta", dist.Uniform(-math.pi, math.pi))
        t = numpyro.sample("cover_type", dist.Categorical(probs=type_weights))
    return exists, cx, cy, theta, t


def _check_args(tables, n_labels, K, P, M, E):
    check_truncation(K, P, M, E)
    tables = _tables_array(tables)
    if isinstance(n_labels, bool) or not isinstance(n_labels, (int, np.integer)) or n_labels < 1:
        raise ValueError(f"n_labels: must be an integer >= 1, got {n_labels!r}")
    return jnp.asarray(tables[:, 0]), jnp.asarray(tables[:, 1])


def scene_twin(tables, n_labels: int, config: SceneConfig = DEFAULT_CONFIG, K: int = 20, P: int = 20, M: int = 8,
               E: int = 6):
    """The declarative twin: ``tables`` is a sequence of (width, depth), one per scene; K types, P parts per type,
    M cover slots and E noise slots per scene. Sites are described in the module docstring."""
    width, depth = _check_args(tables, n_labels, K, P, M, E)
    S = width.shape[0]
    w2, d2 = width[:, None] / 2, depth[:, None] / 2
    type_weights, part_prob, mean, cov, label_probs = _global_sites(n_labels, config, K, P)
    exists, cx, cy, theta, t = _cover_sites(width, depth, type_weights, config, M)
    with numpyro.plate("scenes_noise", S, dim=-1):
        n_noise = numpyro.sample("n_noise", truncated_poisson(jnp.full(S, config.alpha_eps), E))
    with numpyro.plate("scenes_mp", S, dim=-3), numpyro.plate("slots_p", M, dim=-2), \
            numpyro.plate("parts_p", P, dim=-1):
        with numpyro.handlers.mask(mask=exists[..., None]):
            active = numpyro.sample("part_active", dist.Bernoulli(part_prob[t]))
        # objects: transformed part Gaussians (5.5)
        rot = rotation(theta)[:, :, None]  # (S, M, 1, 2, 2)
        loc = jnp.stack([cx, cy], -1)[:, :, None, :] + (rot @ mean[t][..., None])[..., 0]
        tril = rot @ jnp.linalg.cholesky(cov[t])
        emits = exists[..., None] & (active > 0)
        with numpyro.handlers.mask(mask=emits):
            numpyro.sample("part_xy", dist.MultivariateNormal(loc, scale_tril=tril))
            numpyro.sample("part_label", dist.Categorical(probs=label_probs[t]))

    # noise objects (5.6)
    noisy = jnp.arange(E)[None, :] < n_noise[:, None]
    if E > 0:
        with numpyro.plate("scenes_e", S, dim=-2), numpyro.plate("noise_slots", E, dim=-1), \
                numpyro.handlers.mask(mask=noisy):
            nx = numpyro.sample("noise_x", dist.Uniform(-w2, w2))
            ny = numpyro.sample("noise_y", dist.Uniform(-d2, d2))
            numpyro.deterministic("noise_xy", jnp.stack([nx, ny], -1))
            numpyro.sample("noise_label", dist.Categorical(logits=jnp.zeros(n_labels)))


# --- the Poisson-process relaxation: a tractable set likelihood --------------------------------------------

def pad_objects(data) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``SceneData``'s objects as fixed-shape arrays: xy (S, N, 2), labels (S, N), mask (S, N), N = max N_s."""
    n_max = max(1, max(sc.n_objects for sc in data.scenes))
    S = len(data.scenes)
    xy, labels, mask = np.zeros((S, n_max, 2)), np.zeros((S, n_max), dtype=np.int64), np.zeros((S, n_max), bool)
    for s, sc in enumerate(data.scenes):
        xy[s, :sc.n_objects], labels[s, :sc.n_objects], mask[s, :sc.n_objects] = sc.xy, sc.labels, True
    return xy, labels, mask


def relaxed_log_likelihood(xy, labels, mask, width, depth, exists, cx, cy, theta, cover_type, part_prob, part_mean,
                           part_cov, part_label_probs, alpha_eps: float):
    r"""Per-scene log set-likelihood of the Poisson-process relaxation, shape (S,).

    Relaxation: instead of "each part of a cover is active with probability pi and then emits exactly one object",
    part k of cover j emits a Poisson(pi_{t_j k}) number of objects from its transformed Gaussian and label
    distribution, and the noise is a Poisson process of mass alpha_eps, uniform on the table x labels (as 5.6). The
    objects of a scene are then one Poisson process with intensity

        lambda(x, omega) = alpha_eps / (L |A_s|) 1[x in A_s]
                           + sum_{j < n_covers} sum_k pi_{t_j k} N(R_j^T (x - c_j); mu_{t_j k}, Sigma_{t_j k})
                                                                 gamma_{t_j k}(omega)

    and total mass Lambda = alpha_eps + sum_j sum_k pi_{t_j k}; the density of the unordered set is
    exp(-Lambda) prod_i lambda(z_i), with every object-to-source correspondence summed out exactly (the
    correspondence posterior is p(source | z_i) proportional to the terms of lambda(z_i)). The density of the
    objects *listed in random order*, the convention of ``models.scene.log_joint``, is this minus log N_s!.

    Shapes: xy (S, N, 2), labels and mask (S, N); width, depth (S,); exists, cx, cy, theta, cover_type (S, M);
    part_prob (K, P), part_mean (K, P, 2), part_cov (K, P, 2, 2), part_label_probs (K, P, L)."""
    xy, labels, mask = jnp.asarray(xy), jnp.asarray(labels), jnp.asarray(mask)
    width, depth = jnp.asarray(width), jnp.asarray(depth)
    n_labels = part_label_probs.shape[-1]
    rot = rotation(theta)  # (S, M, 2, 2)
    rel = xy[:, :, None, :] - jnp.stack([cx, cy], -1)[:, None, :, :]  # (S, N, M, 2)
    u = jnp.einsum("smji,snmj->snmi", rot, rel)  # R^T (x - c)
    gauss = dist.MultivariateNormal(part_mean[cover_type][:, None], part_cov[cover_type][:, None])
    log_gauss = gauss.log_prob(u[..., None, :])  # (S, N, M, P)
    log_lab = jnp.log(part_label_probs[cover_type])  # (S, M, P, L)
    log_lab = jnp.take_along_axis(log_lab[:, None], labels[:, :, None, None, None], axis=-1)[..., 0]
    pi = part_prob[cover_type]  # (S, M, P)
    log_parts = jnp.log(pi)[:, None] + log_gauss + log_lab
    log_parts = jnp.where(exists[:, None, :, None], log_parts, -jnp.inf)
    on_table = (jnp.abs(xy[..., 0]) <= width[:, None] / 2) & (jnp.abs(xy[..., 1]) <= depth[:, None] / 2)
    log_noise = jnp.where(on_table, jnp.log(alpha_eps / (n_labels * width * depth))[:, None], -jnp.inf)
    S, N = mask.shape
    terms = jnp.concatenate([log_noise[..., None], log_parts.reshape(S, N, -1)], axis=-1)
    log_lambda = jax.scipy.special.logsumexp(terms, axis=-1)
    mass = alpha_eps + jnp.sum(jnp.where(exists[..., None], pi, 0.0), axis=(-1, -2))
    return -mass + jnp.sum(jnp.where(mask, log_lambda, 0.0), axis=-1)


def scene_twin_relaxed(tables, n_labels: int, xy, labels, mask, config: SceneConfig = DEFAULT_CONFIG, K: int = 20,
                       P: int = 20, M: int = 8):
    """The twin's priors on types, parts, covers and poses (sites as in ``scene_twin``) with the objects observed
    through ``relaxed_log_likelihood`` (numpyro factor ``objects``); part activations and noise counts are
    marginalised by the relaxation. ``xy, labels, mask`` as from ``pad_objects``."""
    width, depth = _check_args(tables, n_labels, K, P, M, 0)
    if np.shape(xy)[:2] != np.shape(mask) or np.shape(labels) != np.shape(mask) or np.shape(mask)[0] != width.shape[0]:
        raise ValueError(f"xy: shapes {np.shape(xy)}, {np.shape(labels)}, {np.shape(mask)} do not match "
                         f"{width.shape[0]} scenes (use pad_objects)")
    type_weights, part_prob, mean, cov, label_probs = _global_sites(n_labels, config, K, P)
    exists, cx, cy, theta, t = _cover_sites(width, depth, type_weights, config, M)
    numpyro.factor("objects", relaxed_log_likelihood(xy, labels, mask, width, depth, exists, cx, cy, theta, t,
                                                     part_prob, mean, cov, label_probs, config.alpha_eps))


# --- prior-predictive summaries ------------------------------------------------------------------------------

def _count_distinct(keys: np.ndarray) -> np.ndarray:
    """Distinct non-negative values along the last axis (negative = unused)."""
    s = np.sort(keys, axis=-1)
    first = np.concatenate([np.ones_like(s[..., :1], dtype=bool), s[..., 1:] != s[..., :-1]], axis=-1)
    return np.sum(first & (s >= 0), axis=-1)


def twin_summary(draws: dict, P: int) -> dict:
    """Per-draw, per-scene covers, objects, noise objects, types in use and parts in use from Predictive draws
    of ``n_covers``, ``n_noise``, ``cover_type`` and ``part_active``; arrays of shape (draws, scenes), plus
    ``types_total`` and ``parts_total`` (distinct over all scenes of a draw, shape (draws,))."""
    n_covers = np.asarray(draws["n_covers"])
    n_noise = np.asarray(draws["n_noise"])
    t = np.asarray(draws["cover_type"])
    active = np.asarray(draws["part_active"]) > 0
    M = t.shape[-1]
    exists = np.arange(M) < n_covers[..., None]
    emits = exists[..., None] & active
    type_key = np.where(exists, t, -1)
    part_key = np.where(emits, t[..., None] * P + np.arange(P), -1)
    n_draws, S = n_covers.shape
    return {
        "covers": n_covers,
        "objects": emits.sum((-1, -2)) + n_noise,
        "noise": n_noise,
        "types": _count_distinct(type_key),
        "parts": _count_distinct(part_key.reshape(n_draws, S, -1)),
        "types_total": _count_distinct(type_key.reshape(n_draws, -1)),
        "parts_total": _count_distinct(part_key.reshape(n_draws, -1)),
    }


def prior_predictive(rng_key, tables, n_labels: int, config: SceneConfig = DEFAULT_CONFIG, n_draws: int = 1000,
                     K: int = 20, P: int = 20, M: int = 8, E: int = 6, return_sites=None) -> dict:
    """``n_draws`` prior-predictive draws of the twin with numpyro's ``Predictive`` (drawn one at a time under
    ``lax.map``, so memory does not grow with K P n_draws); ``return_sites`` as in ``Predictive``."""
    if isinstance(n_draws, bool) or not isinstance(n_draws, (int, np.integer)) or n_draws < 1:
        raise ValueError(f"n_draws: must be an integer >= 1, got {n_draws!r}")
    sites = return_sites if return_sites is not None else ["n_covers", "n_noise", "cover_type", "part_active"]
    pred = Predictive(scene_twin, num_samples=n_draws, return_sites=sites, parallel=False)
    return pred(rng_key, tables, n_labels, config, K=K, P=P, M=M, E=E)


def twin_prior_summary(seed: int, tables, n_labels: int, config: SceneConfig = DEFAULT_CONFIG, n_draws: int = 1000,
                       K: int = 20, P: int = 20, M: int = 8, E: int = 6) -> dict:
    """``twin_summary`` of ``prior_predictive`` draws (see there for the keys)."""
    draws = prior_predictive(jax.random.PRNGKey(seed), tables, n_labels, config, n_draws, K, P, M, E)
    return twin_summary(draws, P)


def exact_prior_summary(seed: int, tables, labels, config: SceneConfig = DEFAULT_CONFIG, n_draws: int = 1000) -> dict:
    """The same statistics from ``n_draws`` independent runs of the exact ``models.scene.sample_prior``."""
    rng = np.random.default_rng(seed)
    tables = [tuple(map(float, t)) for t in _tables_array(tables)]
    out = {k: [] for k in SUMMARY_STATS + ("types_total", "parts_total")}
    for _ in range(n_draws):
        data, structure = sample_prior(rng, tables, labels, config)
        row = {k: [] for k in SUMMARY_STATS}
        for scene, insts in zip(data.scenes, structure):
            n_assoc = sum(len(inst["parts"]) for inst in insts)
            row["covers"].append(len(insts))
            row["objects"].append(scene.n_objects)
            row["noise"].append(scene.n_objects - n_assoc)
            row["types"].append(len({inst["type"] for inst in insts}))
            row["parts"].append(len({(inst["type"], k) for inst in insts for k in inst["parts"]}))
        for k in SUMMARY_STATS:
            out[k].append(row[k])
        out["types_total"].append(len({inst["type"] for sc in structure for inst in sc}))
        out["parts_total"].append(len({(inst["type"], k) for sc in structure for inst in sc for k in inst["parts"]}))
    return {k: np.asarray(v) for k, v in out.items()}
