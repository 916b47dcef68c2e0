r"""numpyro inference for the truncated twin of the Chapter 5 scene model (thesis Sec. 5.1, Eqs. 5.1-5.16).

Target: ``models.scene_twin.scene_twin_relaxed``, the truncated stick-breaking twin (K types, P parts per type,
M cover slots per scene) whose objects are observed through the Poisson-process relaxation: part k of cover j
emits a Poisson(pi_{t_j k}) number of objects, noise is a Poisson process of mass alpha_eps, so a scene's set
density is exp(-Lambda) prod_i lambda(z_i) with every object-to-source correspondence summed out exactly. The
exact "at most one object per part" model stays the hand-written sampler's (``inference.scene``).

Kernel: numpyro ``HMCGibbs``
----------------------------
* NUTS moves every continuous site jointly: ``type_stick``, ``part_prob``, ``part_precision``, ``part_mean``,
  ``part_label_probs`` (5.12-5.16) and the cover poses (5.4) ``cover_x_unit``, ``cover_y_unit`` and
  ``cover_theta_unwrapped`` (below).
* ``gibbs_fn`` (``gibbs_update``) draws the discrete sites from their exact full conditionals, vectorized over
  scenes: first ``n_covers[s]`` from its M + 1 options (the truncated Poisson prior 5.2 times the set likelihood
  with the first n slots existing; the likelihoods of all n come from one cumulative log-sum-exp over the slots,
  ``n_covers_logits``), then ``cover_type[s, m]`` slot by slot in a ``lax.scan`` (type weights times the set
  likelihood with the other slots fixed, K options, ``type_logits``). Both use the per-object, per-slot,
  per-type source intensities ``slot_type_terms`` computed once per call.
Why HMCGibbs and not enumeration: the discrete sites do not factorize given the continuous ones -- every slot's
type and the cover count enter the same log lambda(z_i) of every object -- so numpyro's parallel enumeration
would have to sum over (M + 1) K^M configurations per scene. ``MixedHMC`` would instead move them by random-walk
proposals inside a trajectory. A Gibbs update is exact and costs O(N M (K + P K)) per scene.

Cover angles: NUTS cannot wrap a Uniform(-pi, pi) site (its sigmoid transform puts a wall at +-pi, and the
breakfast covers face the table centre, often at theta = +-pi). ``cover_theta`` is reparameterized
(``CircularEnvelope``) as theta = wrap(x) with x on the real line with density
f(x) = [Phi((x + pi) / s) - Phi((x - pi) / s)] / (2 pi), the uniform on [-pi, pi] convolved with N(0, s^2). Its
wrapped density is exactly uniform (the wrapped sum of a period-uniform convolved with anything is uniform), so
the target is unchanged, and unlike VonMises(0, 0) with numpyro's ``CircularReparam`` (flat on the real line) it
is proper, so the angle of an unused slot does not drift. A mode near +-pi appears at both x ~ pi and x ~ -pi,
each with its share of the envelope; either copy is the same theta. The model's cover-slot priors are unmasked
for the same reason (``models.scene_twin``: unused slots carry their prior as pseudo-prior). The centres are
sampled as ``cover_x_unit``, ``cover_y_unit`` ~ Uniform(0, 1) scaled to the table (``UnitInterval``; numpyro's
Gibbs refuses interval supports with array-valued bounds), which changes the joint by a constant only.

Start: per chain, the first ceil(N_s / 3) slots of each scene exist, centred on randomly chosen objects of the
scene with random angles and types; part means N(0, 0.1^2), part spread 5 cm, part rates 0.3, uniform labels.
Chains run vectorized (``jax.vmap`` over the kernel's ``sample``), in blocks of ``block`` iterations compiled
once (``compile_seconds``, ahead of time) by the zoo's shared driver ``inference.runner.run_kernel``; a
KeyboardInterrupt keeps the finished blocks. Its statistics carry az.from_numpyro's names.

From a draw to the exact model
------------------------------
Per draw and scene the correspondences are sampled from their conditional given the draw: objects in a random
order, each takes a source with probability proportional to its term of lambda(z_i) (noise, or part k of an
existing cover j) among the sources still free -- a part of a cover already given an object is removed and the
object's probabilities renormalize over the rest (sequential sampling without replacement), which makes the
structure valid for the exact model (at most one object per part per cover). Covers that end up with no
object are dropped: ``n_covers`` counts covers owning >= 1 object (the twin's raw count is in ``samples``).
Types and parts are relabelled canonically by ``inference.scene.state_from_structure``; ``summarize`` of that
state gives n_covers, n_types, n_parts, cover_of, part_of and log_joint -- the exact model's joint
(``models.scene.log_joint``) of the converted structure. An object off its table whose parts are all taken can
only be noise and gives log_joint = -inf.
"""

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import log_ndtr, logsumexp
from numpyro import handlers
from numpyro.infer import NUTS, HMCGibbs
from numpyro.infer.reparam import Reparam
from numpyro.infer.util import unconstrain_fn

from spatialzoo import runs_in_x64
from spatialzoo.config import check_values, count, number
from spatialzoo.data.scene import SceneData
from spatialzoo.inference import runner
from spatialzoo.inference import scene as I
from spatialzoo.models import processes
from spatialzoo.models import scene as M
from spatialzoo.models import scene_twin as tw
from spatialzoo.numeric import wrap_angle

GIBBS_SITES = ("n_covers", "cover_type")
ENVELOPE_SD = 1.0


class Truncation(NamedTuple):
    """K types, P parts per type, M cover slots per scene: the training scenes have at most 6 covers, and the
    exact sampler's posterior on them uses 5-9 types and about 24 parts in all (so K = 5 would bind); E noise
    slots belong to the generative twin only -- the relaxation's noise is an untruncated Poisson process."""

    K: int = 10
    P: int = 6
    M: int = 8
    E: int = 6


DEFAULT_TRUNCATION = Truncation()


class TwinResult(I.SceneDraws):
    """``run_twin``'s result, a ``runner.Draws``: posterior = each kept draw converted to the exact model's
    variables (``inference.scene.summarize``), sample_stats = the NUTS statistics as az.from_numpyro names them
    (``runner.numpyro_stats``: acceptance_rate, step_size, tree_depth, n_steps, diverging, energy, lp), attrs =
    sampling_seconds (warm-up and kept draws, without compilation), warmup_seconds (its part up to the end of
    the block in which warm-up ends), compile_seconds (initial states and ahead-of-time compilation) and
    interrupted, last_state = the exact ``State`` of each chain's last draw, extra = {"samples": the numpyro sites
    (constrained, (chain, draw, ...)), "final_structures": per chain the last draw's structure in the twin's
    labels (type k, part p)}."""

    __slots__ = ()

    @property
    def stats(self) -> dict:
        return self.sample_stats

    @property
    def samples(self) -> dict:
        return self.extra["samples"]

    @property
    def final_structures(self) -> list:
        return self.extra["final_structures"]

    @property
    def warmup_seconds(self) -> float:
        return self.attrs["warmup_seconds"]

    @property
    def compile_seconds(self) -> float:
        return self.attrs["compile_seconds"]


# --- the circular angle ----------------------------------------------------------------------------------

class _Envelope(dist.Distribution):
    """Uniform(-pi, pi) convolved with N(0, s^2) on the real line; wrapped, exactly uniform."""

    support = dist.constraints.real

    def __init__(self, batch_shape=(), sd=ENVELOPE_SD):
        self.sd = sd
        super().__init__(batch_shape=batch_shape)

    def sample(self, key, sample_shape=()):
        k1, k2 = jax.random.split(key)
        shape = sample_shape + self.batch_shape
        return jax.random.uniform(k1, shape, minval=-math.pi, maxval=math.pi) + self.sd * jax.random.normal(k2, shape)

    def log_prob(self, value):
        y = -jnp.abs(value)  # f is even; this side keeps both tails of the difference accurate
        a, b = log_ndtr((y + math.pi) / self.sd), log_ndtr((y - math.pi) / self.sd)
        return a + jnp.log1p(-jnp.exp(b - a)) - math.log(2 * math.pi)


wrap = wrap_angle  # theta = wrap(x): the angle of the real-line site x


def _uniform_base(name, fn, obs, reparam: str) -> dist.Uniform:
    """The Uniform behind a latent site (possibly expanded); ValueError for observed or non-uniform sites."""
    if obs is not None:
        raise ValueError(f"{name}: {reparam} does not support observed sites")
    base = fn.base_dist if isinstance(fn, dist.ExpandedDistribution) else fn
    if not isinstance(base, dist.Uniform):
        raise ValueError(f"{name}: {reparam} needs a Uniform site, got {type(base).__name__}")
    return base


class CircularEnvelope(Reparam):
    """Replace a Uniform(-pi, pi) site ``name`` by ``name_unwrapped`` ~ ``_Envelope`` and theta = wrap(x)."""

    def __call__(self, name, fn, obs):
        _uniform_base(name, fn, obs, "CircularEnvelope")
        x = numpyro.sample(f"{name}_unwrapped", _Envelope(fn.batch_shape))
        return None, wrap(x)


# --- the problem as arrays ---------------------------------------------------------------------------------

class _Arrays(NamedTuple):
    xy: jnp.ndarray  # (S, N, 2)
    labels: jnp.ndarray  # (S, N)
    mask: jnp.ndarray  # (S, N)
    width: jnp.ndarray  # (S,)
    depth: jnp.ndarray
    log_noise: jnp.ndarray  # (S, N): log noise intensity, -inf off the table
    cover_prior: jnp.ndarray  # (S, M + 1): log truncated Poisson of n_covers (5.2)


class UnitInterval(Reparam):
    """Replace a Uniform(low, high) site ``name`` by ``name_unit`` ~ Uniform(0, 1) and x = low + (high - low) u
    (numpyro's Gibbs refuses array-valued interval bounds as possibly value-dependent supports)."""

    def __call__(self, name, fn, obs):
        base = _uniform_base(name, fn, obs, "UnitInterval")
        u = numpyro.sample(f"{name}_unit", dist.Uniform(0.0, 1.0).expand(fn.batch_shape))
        return None, base.low + (base.high - base.low) * u


def _arrays(data: SceneData, config: M.SceneConfig, trunc: Truncation) -> _Arrays:
    xy, labels, mask = tw.pad_objects(data)
    width = np.array([sc.width for sc in data.scenes])
    depth = np.array([sc.depth for sc in data.scenes])
    on = (np.abs(xy[..., 0]) <= width[:, None] / 2) & (np.abs(xy[..., 1]) <= depth[:, None] / 2)
    log_noise = np.where(on, np.log(config.alpha_eps / (len(data.labels) * width * depth))[:, None], -np.inf)
    prior = tw.truncated_poisson(config.alpha_c * width * depth, trunc.M)
    return _Arrays(jnp.asarray(xy), jnp.asarray(labels), jnp.asarray(mask), jnp.asarray(width), jnp.asarray(depth),
                   jnp.asarray(log_noise), prior.logits - logsumexp(prior.logits, -1, keepdims=True))


def _model(data: SceneData, config: M.SceneConfig, trunc: Truncation):
    """``scene_twin_relaxed`` on ``data`` with the circular angle; no arguments."""
    xy, labels, mask = tw.pad_objects(data)
    tables = [(sc.width, sc.depth) for sc in data.scenes]
    model = partial(tw.scene_twin_relaxed, tables, len(data.labels), xy, labels, mask, config, K=trunc.K,
                    P=trunc.P, M=trunc.M)
    return handlers.reparam(model, config={"cover_theta": CircularEnvelope(), "cover_x": UnitInterval(),
                                           "cover_y": UnitInterval()})


def type_weights(type_stick):
    """Stick-breaking weights (Eq. 2.88) of the K - 1 sticks, as ``models.scene_twin``."""
    return processes.truncated_stick_breaking_weights(type_stick, jnp)


def poses(arr: _Arrays, sites: dict):
    """Cover centres and angles (S, M) from the reparameterized sites (``UnitInterval``, ``CircularEnvelope``)."""
    return ((sites["cover_x_unit"] - 0.5) * arr.width[:, None], (sites["cover_y_unit"] - 0.5) * arr.depth[:, None],
            wrap(sites["cover_theta_unwrapped"]))


def _params(arr: _Arrays, sites: dict, K: int):
    """(log type weights, pi, mu, Sigma, gamma, cx, cy, theta) from constrained continuous sites."""
    w = type_weights(sites["type_stick"]) if K > 1 else jnp.ones(1)
    return (jnp.log(w), sites["part_prob"], sites["part_mean"], jnp.linalg.inv(sites["part_precision"]),
            sites["part_label_probs"], *poses(arr, sites))


def _part_terms(arr: _Arrays, pi, mu, cov, gamma, cx, cy, theta):
    """log pi_kp + log N(u_snm; mu_kp, Sigma_kp) + log gamma_kp(omega_sn), shape (S, N, M, K, P) (5.5)."""
    rot = tw.rotation(theta)  # (S, M, 2, 2)
    rel = arr.xy[:, :, None, :] - jnp.stack([cx, cy], -1)[:, None]
    u = jnp.einsum("smji,snmj->snmi", rot, rel)  # R^T (x - c)
    log_gauss = dist.MultivariateNormal(mu, scale_tril=jnp.linalg.cholesky(cov)).log_prob(u[..., None, None, :])
    log_lab = jnp.moveaxis(jnp.log(gamma)[:, :, arr.labels], (2, 3), (0, 1))[:, :, None]  # (S, N, 1, K, P)
    return jnp.log(pi) + log_gauss + log_lab


def slot_type_terms(arr: _Arrays, pi, mu, cov, gamma, cx, cy, theta):
    """A[s, n, m, k] = log sum_p pi_kp N(u; mu_kp, Sigma_kp) gamma_kp(omega): the intensity at object n of slot
    m if it had type k; and the masses sum_p pi_kp (K,)."""
    return logsumexp(_part_terms(arr, pi, mu, cov, gamma, cx, cy, theta), -1), jnp.sum(pi, -1)


def n_covers_logits(A, mass, log_noise, mask, t, prior_logits, alpha_eps):
    """One scene: log p(n_covers = n | rest) + const for n = 0..M: prior (5.2) plus the relaxed set likelihood
    with slots 0..n-1 existing, from a cumulative log-sum-exp over the slots. A (N, M, K), t (M,)."""
    B = jnp.take_along_axis(A, t[None, :, None], -1)[..., 0]  # (N, M)
    cum = jax.lax.cumlogsumexp(jnp.concatenate([log_noise[:, None], B], 1), axis=1)  # (N, M + 1)
    masses = jnp.concatenate([jnp.zeros(1), jnp.cumsum(mass[t])])
    return prior_logits - alpha_eps - masses + jnp.sum(jnp.where(mask[:, None], cum, 0.0), 0)


def type_logits(A, mass, log_noise, mask, exists, t, m, log_w):
    """One scene: log p(cover_type[m] = k | rest) + const for k = 0..K-1 (5.12 weights times the likelihood
    with the other slots fixed; the prior alone for a slot that does not exist)."""
    B = jnp.where(exists[None, :], jnp.take_along_axis(A, t[None, :, None], -1)[..., 0], -jnp.inf)
    B = B.at[:, m].set(-jnp.inf)
    others = logsumexp(jnp.concatenate([log_noise[:, None], B], 1), 1)  # (N,)
    ll = jnp.sum(jnp.where(mask[:, None], jnp.logaddexp(others[:, None], A[:, m, :]), 0.0), 0) - mass
    return log_w + jnp.where(exists[m], ll, 0.0)


def _sweep_types(key, A, mass, log_noise, mask, exists, t, log_w):
    def body(t, inp):
        m, k = inp
        return t.at[m].set(jax.random.categorical(k, type_logits(A, mass, log_noise, mask, exists, t, m, log_w))), None

    n_slots = t.shape[0]
    t, _ = jax.lax.scan(body, t, (jnp.arange(n_slots), jax.random.split(key, n_slots)))
    return t


def gibbs_update(rng_key, gibbs_sites, hmc_sites, arr: _Arrays, alpha_eps: float, K: int):
    """The ``gibbs_fn``: n_covers per scene from its exact conditional, then every slot's type in turn."""
    log_w, pi, mu, cov, gamma, cx, cy, theta = _params(arr, hmc_sites, K)
    A, mass = slot_type_terms(arr, pi, mu, cov, gamma, cx, cy, theta)
    t = gibbs_sites["cover_type"]
    S, n_slots = t.shape
    kn, kt = jax.random.split(rng_key)
    logits = jax.vmap(n_covers_logits, (0, None, 0, 0, 0, 0, None))(A, mass, arr.log_noise, arr.mask, t,
                                                                  arr.cover_prior, alpha_eps)
    n = jax.random.categorical(kn, logits, axis=-1)
    exists = jnp.arange(n_slots)[None, :] < n[:, None]
    t = jax.vmap(_sweep_types, (0, 0, None, 0, 0, 0, 0, None))(jax.random.split(kt, S), A, mass, arr.log_noise,
                                                             arr.mask, exists, t, log_w)
    return {"n_covers": n.astype(gibbs_sites["n_covers"].dtype), "cover_type": t.astype(gibbs_sites["cover_type"].dtype)}


# --- conversion to the exact model ------------------------------------------------------------------------

def _source_terms(arr: _Arrays, sites: dict, K: int):
    """Per scene and object the log terms of lambda(z_i): column 0 noise, 1 + m P + p part p of slot m."""
    _, pi, mu, cov, gamma, cx, cy, theta = _params(arr, sites, K)
    t = sites["cover_type"]
    terms = _part_terms(arr, pi, mu, cov, gamma, cx, cy, theta)  # (S, N, M, K, P)
    terms = jnp.take_along_axis(terms, t[:, None, :, None, None], 3)[:, :, :, 0]  # (S, N, M, P)
    exists = jnp.arange(t.shape[1])[None, :] < sites["n_covers"][:, None]
    terms = jnp.where(exists[:, None, :, None], terms, -jnp.inf)
    S, N = arr.mask.shape
    return jnp.concatenate([arr.log_noise[..., None], terms.reshape(S, N, -1)], -1)


def _scene_correspondence(key, terms, mask):
    """Objects in random order each take a free source with probability proportional to its term: (N,) with
    -1 = noise (and padding), else slot m * P + part p."""
    k_order, k_pick = jax.random.split(key)
    N, n_src = terms.shape
    order = jax.random.permutation(k_order, N)

    def body(taken, inp):
        i, k = inp
        c = jax.random.categorical(k, jnp.where(taken, -jnp.inf, terms[i]))
        return taken.at[c].set(taken[c] | ((c > 0) & mask[i])), jnp.where(mask[i], c - 1, -1)

    _, choice = jax.lax.scan(body, jnp.zeros(n_src, bool), (order, jax.random.split(k_pick, N)))
    return jnp.zeros(N, jnp.int64).at[order].set(choice)


@partial(jax.jit, static_argnums=3)
def _correspondences(key, arr: _Arrays, sites: dict, K: int):
    terms = _source_terms(arr, sites, K)
    keys = jax.random.split(key, terms.shape[0])
    return jax.vmap(_scene_correspondence)(keys, terms, arr.mask)


def sample_correspondences(key, data: SceneData, config: M.SceneConfig, trunc: Truncation, sites: dict):
    """Correspondences of one draw, given as the sites the kernel samples (``n_covers``, ``cover_type``,
    ``cover_x_unit``, ``cover_y_unit``, ``cover_theta_unwrapped``, the part sites and ``type_stick``): per scene
    an (N,) array, -1 noise, else slot m * P + part p."""
    arr = _arrays(data, config, trunc)
    return np.asarray(_correspondences(key, arr, {k: jnp.asarray(v) for k, v in sites.items()}, trunc.K))


def to_structure(assign, cx, cy, theta, cover_type, data: SceneData, P: int) -> list:
    """The exact model's structure (``models.scene.log_joint`` format) of one draw, its poses and types (S, M)
    and its correspondences (S, N); covers that own no object are dropped."""
    structure = []
    for s, scene in enumerate(data.scenes):
        by_slot: dict = {}
        for i in range(scene.n_objects):
            a = int(assign[s, i])
            if a >= 0:
                by_slot.setdefault(a // P, {})[a % P] = i
        structure.append([{"pose": (float(cx[s, m]), float(cy[s, m]), float(theta[s, m])),
                           "type": int(cover_type[s, m]), "parts": dict(sorted(by_slot[m].items()))}
                          for m in sorted(by_slot)])
    return structure


# --- running ------------------------------------------------------------------------------------------------

RUN_RULES = {"chains": count(1), "draws": count(1), "warmup": count(0), "seed": count(0), "block": count(1),
             "max_tree_depth": count(1), "target_accept": number(0, 1, low_open=True, high_open=True)}


def _check(data: SceneData, trunc, **run):
    """The twin's arguments (``RUN_RULES``, ``models.scene_twin.TRUNCATION_RULES``)."""
    if not isinstance(trunc, Truncation):
        raise ValueError(f"truncation: expected a Truncation, got {type(trunc).__name__}")
    tw.check_truncation(*(trunc.K, trunc.P, trunc.M, trunc.E))
    check_values(run, RUN_RULES, sep=" ")  # the wording of RunSettings: "chains must be a positive integer"
    if not data.scenes:
        raise ValueError("data: no scenes")


def _init_values(rng: np.random.Generator, data: SceneData, trunc: Truncation) -> tuple[dict, dict]:
    """A chain's start (module docstring): constrained continuous sites and the Gibbs sites."""
    K, P, Mx, L = trunc.K, trunc.P, trunc.M, len(data.labels)
    S = len(data.scenes)
    width, depth = np.array([sc.width for sc in data.scenes]), np.array([sc.depth for sc in data.scenes])
    n = np.zeros(S, np.int64)
    cx, cy = np.zeros((S, Mx)), np.zeros((S, Mx))
    for s, sc in enumerate(data.scenes):
        n[s] = min(Mx, math.ceil(sc.n_objects / 3))
        cx[s] = rng.uniform(-sc.width / 2, sc.width / 2, Mx) * 0.99
        cy[s] = rng.uniform(-sc.depth / 2, sc.depth / 2, Mx) * 0.99
        picks = rng.permutation(sc.n_objects)[:n[s]]
        cx[s, :len(picks)] = np.clip(sc.xy[picks, 0], -0.495 * sc.width, 0.495 * sc.width)
        cy[s, :len(picks)] = np.clip(sc.xy[picks, 1], -0.495 * sc.depth, 0.495 * sc.depth)
    values = {"part_prob": np.full((K, P), 0.3), "part_precision": np.broadcast_to(np.eye(2) / 0.05 ** 2, (K, P, 2, 2)),
              "part_mean": rng.normal(0, 0.1, (K, P, 2)), "part_label_probs": np.full((K, P, L), 1 / L),
              "cover_x_unit": cx / width[:, None] + 0.5, "cover_y_unit": cy / depth[:, None] + 0.5,
              "cover_theta_unwrapped": rng.uniform(-math.pi, math.pi, (S, Mx))}
    if K > 1:
        values["type_stick"] = np.full(K - 1, 0.5)
    gibbs = {"n_covers": n, "cover_type": rng.integers(K, size=(S, Mx))}
    return {k: jnp.asarray(v) for k, v in values.items()}, {k: jnp.asarray(v) for k, v in gibbs.items()}


def _kernel(data, config, trunc, max_tree_depth, target_accept):
    model = _model(data, config, trunc)
    arr = _arrays(data, config, trunc)
    fn = partial(gibbs_update, arr=arr, alpha_eps=config.alpha_eps, K=trunc.K)
    nuts = NUTS(model, max_tree_depth=max_tree_depth, target_accept_prob=target_accept)
    return model, HMCGibbs(nuts, gibbs_fn=fn, gibbs_sites=list(GIBBS_SITES))


@runs_in_x64
def run_twin(data: SceneData, config: M.SceneConfig, chains: int, draws: int, warmup: int, seed: int,
             progress: bool = True, truncation: Truncation = DEFAULT_TRUNCATION, *, block: int = 10,
             max_tree_depth: int = 8, target_accept: float = 0.8) -> TwinResult:
    """HMCGibbs on ``scene_twin_relaxed``: ``chains`` vectorized chains of ``warmup`` adaptation and ``draws``
    kept iterations (``inference.runner.run_kernel``); each kept draw is converted to the exact model's structure
    (module docstring)."""
    _check(data, truncation, chains=chains, draws=draws, warmup=warmup, seed=seed, block=block,
           max_tree_depth=max_tree_depth, target_accept=target_accept)
    model, kernel = _kernel(data, config, truncation, max_tree_depth, target_accept)
    rng = np.random.default_rng(seed)
    inits = [_init_values(rng, data, truncation) for _ in range(chains)]
    start = tuple(jax.tree.map(lambda *x: jnp.stack(x), *(v[i] for v in inits)) for i in (0, 1))

    def init(k, values):
        cont, gibbs = values
        unc = unconstrain_fn(handlers.condition(model, gibbs), (), {}, cont)
        return kernel.init(k, warmup, {**unc, **gibbs}, (), {})

    run = runner.run_kernel(kernel, chains=chains, draws=draws, warmup=warmup, seed=seed, init_params=start,
                            init=init, progress=progress, block=block,
                            desc=f"scene twin HMCGibbs ({chains} chains)")
    draws_out, finals, structures = _convert(jax.random.fold_in(jax.random.PRNGKey(seed), chains), data, config,
                                             truncation, run.posterior)
    return TwinResult(draws_out, run.sample_stats, dict(run.attrs), finals,
                      {"samples": run.posterior, "final_structures": structures})


def _convert(key, data, config, trunc, samples):
    """Per chain and draw: correspondences, the exact structure and ``inference.scene.summarize`` of it."""
    arr = _arrays(data, config, trunc)
    names = ["n_covers", "cover_type", "cover_x_unit", "cover_y_unit", "cover_theta_unwrapped", "part_prob", "part_mean",
             "part_precision", "part_label_probs"] + (["type_stick"] if trunc.K > 1 else [])
    sites = {k: jnp.asarray(samples[k]) for k in names}
    n_chains, n_draws = samples["n_covers"].shape[:2]
    keys = jax.random.split(key, n_chains * n_draws).reshape(n_chains, n_draws, -1)
    assign = np.asarray(jax.vmap(jax.vmap(lambda k, s: _correspondences(k, arr, s, trunc.K)))(keys, sites))
    cx, cy, theta = (np.asarray(v) for v in poses(arr, sites))
    problem = I.make_problem(data, config)
    out, finals, structures = [], [], []
    for c in range(n_chains):
        rows = []
        for d in range(n_draws):
            structure = to_structure(assign[c, d], cx[c, d], cy[c, d], theta[c, d], samples["cover_type"][c, d],
                                     data, trunc.P)
            state = I.state_from_structure(problem, structure)
            rows.append(I.summarize(state, problem))
        out.append(rows)
        finals.append(state)
        structures.append(structure)
    draws = {k: np.array([[r[k] for r in rows] for rows in out]) for k in out[0][0]}
    return draws, finals, structures


# --- completion -------------------------------------------------------------------------------------------

def completion_entries(res: TwinResult, data: SceneData, first_scene: int) -> list[dict]:
    """``spatialzoo.zoo.scene.completion``'s entries from the twin's parameters at each chain's final draw: for
    every cover of scenes ``first_scene..`` (ranked by lowest object index) and every part of its type (all P
    of the twin) it does not use, p_missing = part_prob (the part's Poisson rate), the part's label
    probabilities (5.16) and its Gaussian (5.15) mapped by the cover pose. ``type`` is the canonical type id of
    the final state (``state_from_structure`` numbers types by first appearance), ``part`` the twin's index."""
    out = []
    for chain, structure in enumerate(res.final_structures):
        last = {k: v[chain, -1] for k, v in res.samples.items()}
        cov = np.linalg.inv(last["part_precision"])
        canon: dict = {}
        for sc in structure:
            for inst in sc:
                canon.setdefault(inst["type"], len(canon))
        for s in range(first_scene, len(data.scenes)):
            ranked = sorted(structure[s], key=lambda inst: min(inst["parts"].values()))
            for rank, inst in enumerate(ranked):
                k, pose = inst["type"], inst["pose"]
                r = M.rotation(pose[2])
                for p in range(len(last["part_prob"][k])):
                    if p in inst["parts"]:
                        continue
                    out.append({
                        "scene": data.scenes[s].id, "chain": chain, "instance": rank, "type": canon[k],
                        "part": p, "p_missing": float(last["part_prob"][k, p]),
                        "label_probabilities": {lab: float(q) for lab, q in zip(data.labels,
                                                                                last["part_label_probs"][k, p])},
                        "mean": M.to_scene_frame(last["part_mean"][k, p][None], pose)[0].tolist(),
                        "cov": (r @ cov[k, p] @ r.T).tolist(),
                    })
    return out


@runs_in_x64
def complete_twin(train: SceneData, new: SceneData, config: M.SceneConfig, chains: int, draws: int, warmup: int,
                  seed: int, progress: bool = True, truncation: Truncation = DEFAULT_TRUNCATION, **kwargs):
    """Fit the twin jointly on ``train`` and ``new`` scenes (the twin has no parse with the training scenes held
    fixed: its types are global parameters learned from all scenes) and return (TwinResult over train + new,
    ``completion_entries`` of the new scenes)."""
    if tuple(train.labels) != tuple(new.labels):
        raise ValueError(f"labels: the new scenes' labels {list(new.labels)} differ from the training labels "
                         f"{list(train.labels)}")
    combined = SceneData(train.labels, train.scenes + new.scenes)
    res = run_twin(combined, config, chains, draws, warmup, seed, progress, truncation, **kwargs)
    return res, completion_entries(res, combined, len(train.scenes))
