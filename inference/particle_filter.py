"""A generic, vectorized sequential-importance-resampling (SIR) particle filter (thesis Secs. 3.3-3.4).

In the style of N. Chopin's ``particles``: a state-space model is a small class with an initial law, a
transition kernel and an observation log-density; the filter knows nothing else about it. Particles are arrays
of shape (B, N, d): B independent filters (e.g. one per RFID tag) of N particles each, all advanced together.

- Resampling happens per filter when the effective sample size n_eff = 1 / sum_i w_i^2 (Eq. 3.5) falls below
  ``ess_fraction * N`` (the thesis: half the particles), by systematic resampling.
- For static states (``model.static``) the resampled particles are moved by the Liu-West kernel shrinkage
  (Eqs. 3.6-3.10): l_i ~ N(a l_i + (1 - a) mu, h^2 Sigma), a = (3 gamma - 1) / (2 gamma), h^2 = 1 - a^2, which
  keeps the particle mean and covariance while restoring diversity.

``run`` also returns the log-evidence estimate log p(y_{0:T-1}) = sum_t log sum_i W_{t-1,i} g_t(x_{t,i}), and,
with ``trace``, the genealogy of the particles, from which ``ancestral_path`` reads the path of any final
particle (the smoothed trajectory of the thesis' "most likely particle", Sec. 3.5.2).
"""

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

from spatialzoo.numeric import logsumexp


class StateSpaceModel(ABC):
    """Abstract base class of a state-space model for ``run``.

    Subclasses set ``n_steps`` and implement ``initial`` and ``log_observation``; ``transition`` defaults to
    the identity, which together with ``static = True`` gives a static-parameter filter (Liu-West moves).
    """

    n_steps: int = 0
    static: bool = False

    @abstractmethod
    def initial(self, rng: np.random.Generator, n_particles: int) -> np.ndarray:
        """Draws (B, N, d) from the initial law p(x_0)."""

    def transition(self, rng: np.random.Generator, t: int, x: np.ndarray) -> np.ndarray:
        """Draws x_t ~ p(x_t | x_{t-1}) for all particles (t >= 1); the identity by default."""
        return x

    @abstractmethod
    def log_observation(self, t: int, x: np.ndarray) -> np.ndarray:
        """log p(y_t | x_t) of shape (B, N); zero rows mean 'no observation for that filter at t'."""


class FilterOutput(NamedTuple):
    particles: np.ndarray  # (B, N, d) at the last step
    log_weights: np.ndarray  # (B, N), normalized (logsumexp over N is 0)
    log_evidence: np.ndarray  # (B,)
    n_resampled: np.ndarray  # (B,) how many times each filter resampled
    summaries: list  # what ``summarize(t, x, log_w)`` returned at every step (empty without it)
    history: tuple | None = None  # with ``trace``: (traces (T, B, N, k), ancestors (T, B, N)); ``ancestral_path``
    interrupted: bool = False  # a KeyboardInterrupt stopped the filter after ``n_steps_done`` steps
    n_steps_done: int = 0  # steps filtered (``model.n_steps`` unless interrupted)


def ancestral_path(history: tuple, index: np.ndarray) -> np.ndarray:
    """The traced states (T, B, k) along the ancestral line of final particle ``index[b]`` of each filter b:
    the particle itself at T - 1, its ancestor at T - 2, and so on (``run(..., trace=...)``)."""
    traces, ancestors = history
    index = np.asarray(index, dtype=np.intp).copy()
    rows = np.arange(traces.shape[1])
    out = np.empty((traces.shape[0], traces.shape[1], traces.shape[3]), dtype=traces.dtype)
    for t in range(traces.shape[0] - 1, -1, -1):
        out[t] = traces[t, rows, index]
        index = ancestors[t, rows, index]
    return out


def liu_west_coefficients(gamma: float) -> tuple[float, float]:
    """a = (3 gamma - 1) / (2 gamma) (Eq. 3.9) and h^2 = 1 - a^2 (Eq. 3.10)."""
    if not 1.0 / 3.0 < gamma <= 1.0:
        raise ValueError(f"liu_west_gamma must lie in (1/3, 1], got {gamma!r}")
    a = (3.0 * gamma - 1.0) / (2.0 * gamma)
    return a, 1.0 - a * a


def effective_sample_size(log_w: np.ndarray) -> np.ndarray:
    """n_eff = 1 / sum_i w_i^2 (Eq. 3.5) per filter, from unnormalized log-weights (B, N)."""
    w = np.exp(log_w - logsumexp(log_w, axis=-1, keepdims=True))
    return 1.0 / np.sum(w * w, axis=-1)


def systematic_resample(rng: np.random.Generator, log_w: np.ndarray, n_out: int | None = None) -> np.ndarray:
    """Ancestor indices (B, n_out) by systematic resampling (one uniform per filter, n_out evenly spaced points);
    n_out defaults to N."""
    n_batch, n = log_w.shape
    n_out = n if n_out is None else n_out
    w = np.exp(log_w - logsumexp(log_w, axis=-1, keepdims=True))
    cum = np.cumsum(w, axis=-1)
    cum[:, -1] = 1.0
    u = (rng.random((n_batch, 1)) + np.arange(n_out)) / n_out
    if n_batch == 1:  # the same as below (the offset is 0), without the copies
        return np.minimum(np.searchsorted(cum[0], u[0], side="right"), n - 1)[None]
    offsets = np.arange(n_batch)[:, None]
    idx = np.searchsorted((cum + 2.0 * offsets).ravel(), (u + 2.0 * offsets).ravel(), side="right")
    return np.clip(idx.reshape(n_batch, n_out) - n * offsets, 0, n - 1)


def weighted_mean_cov(x: np.ndarray, log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (B, d) and covariance (B, d, d) of particle sets (B, N, d)."""
    w = np.exp(log_w - logsumexp(log_w, axis=-1, keepdims=True))
    mean = np.einsum("bn,bnd->bd", w, x)
    dev = x - mean[:, None, :]
    cov = np.einsum("bn,bnd,bne->bde", w, dev, dev)
    return mean, cov


def liu_west_move(rng: np.random.Generator, x_resampled: np.ndarray, mean: np.ndarray, cov: np.ndarray,
                  gamma: float) -> np.ndarray:
    """Eqs. 3.6-3.8: draw N(a x_i + (1 - a) mu, h^2 Sigma) around each resampled particle."""
    a, h2 = liu_west_coefficients(gamma)
    d = x_resampled.shape[-1]
    scale = np.sqrt(np.maximum(np.trace(cov, axis1=-2, axis2=-1), 1e-300) / d)
    jitter = (1e-10 * scale**2)[:, None, None] * np.eye(d)
    chol = np.linalg.cholesky(h2 * cov + jitter)
    noise = np.einsum("bde,bne->bnd", chol, rng.standard_normal(x_resampled.shape))
    return a * x_resampled + (1.0 - a) * mean[:, None, :] + noise


def run(model: StateSpaceModel, n_particles: int, seed: int | np.random.Generator = 0, *,
        ess_fraction: float = 0.5, liu_west_gamma: float = 0.95,
        summarize: Callable[[int, np.ndarray, np.ndarray], object] | None = None,
        trace: Callable[[np.ndarray], np.ndarray] | None = None, progress: bool = False) -> FilterOutput:
    """Filter ``model`` over its ``n_steps`` steps with ``n_particles`` particles per filter.

    Step t: (t >= 1) resample the filters whose n_eff < ess_fraction * N (Liu-West move if ``model.static``),
    propagate by ``transition``, then reweight by ``log_observation``. ``trace(x)`` (B, N, k), when given, is
    kept at every step together with each particle's ancestor index (memory T * B * N * (k + 1) numbers; trace
    float32 to halve it): ``FilterOutput.history``. A KeyboardInterrupt stops the filter at the end of the last
    finished step and returns that state, with ``interrupted`` True and ``n_steps_done`` the steps finished (and a
    line saying so); one before the first step finished is re-raised. The progress bar (``progress``) advances
    once per step.
    """
    if not isinstance(n_particles, (int, np.integer)) or n_particles < 2:
        raise ValueError(f"n_particles must be an integer >= 2, got {n_particles!r}")
    if not 0.0 <= ess_fraction <= 1.0:
        raise ValueError(f"ess_fraction must lie in [0, 1], got {ess_fraction!r}")
    if model.static:
        liu_west_coefficients(liu_west_gamma)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    x = np.asarray(model.initial(rng, int(n_particles)), dtype=float)
    if x.ndim != 3 or x.shape[1] != n_particles:
        raise ValueError(f"model.initial must return (B, {n_particles}, d) particles, got shape {x.shape}")
    n_batch = x.shape[0]
    log_w = np.full((n_batch, n_particles), -np.log(n_particles))
    log_evidence = np.zeros(n_batch)
    n_resampled = np.zeros(n_batch, dtype=int)
    summaries, traces, ancestors = [], [], []
    done, interrupted = 0, False
    bar = tqdm(total=model.n_steps, disable=not progress, desc="particle filter", leave=False)
    try:
        for t in range(model.n_steps):
            # a step works on its own names and is committed at its end, so that an interruption inside it
            # leaves the state of the steps finished before
            x_t, log_w_t, parent = x, log_w, np.broadcast_to(np.arange(n_particles, dtype=np.int32),
                                                            (n_batch, n_particles))
            resampled = None
            if t > 0:
                w = np.exp(log_w_t)  # normalized
                need = 1.0 / np.sum(w * w, axis=-1) < ess_fraction * n_particles
                if need.any():
                    x_t, log_w_t, idx = _resample_rows(rng, model, x_t, log_w_t, need, liu_west_gamma)
                    resampled = need
                    if trace is not None:
                        parent = parent.copy()
                        parent[need] = idx
                x_t = model.transition(rng, t, x_t)
            traced = np.asarray(trace(x_t)) if trace is not None else None
            log_g = np.asarray(model.log_observation(t, x_t), dtype=float)
            log_w_t = log_w_t + log_g
            norm = logsumexp(log_w_t, axis=-1)
            log_w_t = log_w_t - norm[:, None]
            summary = summarize(t, x_t, log_w_t) if summarize is not None else None
            x, log_w, log_evidence = x_t, log_w_t, log_evidence + norm  # commit step t
            if resampled is not None:
                n_resampled = n_resampled + resampled
            if trace is not None:
                traces.append(traced)
                ancestors.append(parent)
            if summarize is not None:
                summaries.append(summary)
            done = t + 1
            bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
        if done == 0:
            raise KeyboardInterrupt("particle filter interrupted before its first step finished") from None
        tqdm.write(f"particle filter interrupted after {done} of {model.n_steps} steps: keeping the state reached "
                   "(filtered on those steps' observations only)")
    finally:
        bar.close()
    history = None
    if trace is not None and traces:  # committed with each step: one trace and one ancestor row per step done
        history = (np.stack(traces), np.stack(ancestors))
    return FilterOutput(x, log_w, log_evidence, n_resampled, summaries, history, interrupted, done)


def _resample_rows(rng, model, x, log_w, need, gamma):
    rows = np.flatnonzero(need)
    idx = systematic_resample(rng, log_w[rows])
    if len(rows) == 1:  # the ancestors' particles (1, N, d); a flat take is much faster than fancy indexing
        x_new = np.take(x[rows[0]], idx[0], axis=0)[None]
    else:
        x_new = x[rows[:, None], idx]  # (R, N, d)
    if model.static:
        mean, cov = weighted_mean_cov(x[rows], log_w[rows])
        x_new = liu_west_move(rng, x_new, mean, cov, gamma)
    if len(rows) == len(x):  # every filter resampled (always so for a single one): no copies to patch
        return x_new, np.full(log_w.shape, -np.log(x.shape[1])), idx
    x = x.copy()
    x[rows] = x_new
    log_w = log_w.copy()
    log_w[rows] = -np.log(x.shape[1])
    return x, log_w, idx


def resample_draws(rng: np.random.Generator, particles: np.ndarray, log_w: np.ndarray, n_draws: int) -> np.ndarray:
    """``n_draws`` equally weighted draws (B, n_draws, d) from weighted particle sets: systematic resampling,
    then a random permutation (so that successive draws are not ordered by particle index)."""
    idx = systematic_resample(rng, log_w, n_draws)
    draws = np.take_along_axis(particles, idx[:, :, None], axis=1)
    return draws[:, rng.permutation(n_draws), :]
