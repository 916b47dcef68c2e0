"""The antenna-centric RFID sensor model of Sec. 3.1 (Eqs. 3.1-3.3), learned from counts (Sec. 3.2.1), and its
declarative numpyro twin for tag mapping.

The model lives on a 2-D grid over the tag position Delta = (u, v) relative to the antenna (u forwards, v to the
left). Per cell it holds the detection probability p(d | Delta) (Beta posterior mean of positive and negative
counts) and a Gaussian over log-RSSI (mean and spread). The likelihood of an observation is Eq. (3.3):

    combined:   p(s, d=1 | Delta) = N(log s; mu(Delta), sigma(Delta)^2) p(d=1 | Delta)
    detection:  p(d=1 | Delta)                       (Vorst et al., the thesis' "tag detection model")
    rssi:       N(log s; mu(Delta), sigma(Delta)^2)  (conditioned on the detection, "signal strength model")

and, as optional negative information, p(d=0 | Delta) = 1 - p(d=1 | Delta) for a tag not detected. The grids are
read by bilinear interpolation between cell centres (of p, mu and log sigma), one code path for numpy and for
jax, so that the particle filter and NUTS target exactly the same posterior and the twin is differentiable.
"""

from dataclasses import dataclass, replace
from functools import cached_property, partial

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import optax
import tinygp

from spatialzoo import config as config_rules
from spatialzoo.data.rfid import RSSI_UNITS, relative_position
from spatialzoo.numeric import wrap_angle

KINDS = ("combined", "detection", "rssi")
SENSORS = ("semi_autonomous", "cone")
INITS = ("readings", "first")  # the tag filters' initial law: see ``inference.rfid.MappingSettings``
# The default half-width (m) of the region a tag may lie in around the antennas that read it, in ``fit rfid``
# and ``rfid bootstrap`` alike: the maximum reading range of the antennas (Sec. 3.3: the prior is "bounded by
# the maximum reading range of the antenna"). 7 m is that of the simulated readers (``data.rfid.
# simulate_readings``, reads up to 6.4 m in the office log) and of a UHF reader at full power (~6-8 m); a
# near-field or low-power reader (1-3 m) may set less. A box shorter than the reads misses tags first read from
# further away (the 4 m box of ``MappingSettings`` misses 3 of the office log's 28 tags).
READ_RANGE = 7.0


@dataclass(frozen=True)
class RFIDConfig:
    """Hyperparameters of ``spatialzoo fit rfid`` (every key optional in the JSON config; ``load_config``)."""

    n_particles: int = 500
    kind: str = "combined"  # combined | detection | rssi
    sensor: str = "semi_autonomous"  # semi_autonomous (from the log's true tags) | cone (plain initial model)
    negative: bool = False  # use non-detections (negative information)
    max_range: float = READ_RANGE  # m, the tag prior's box around its detections (``READ_RANGE``)
    liu_west_gamma: float = 0.95
    map_outlier: float = 0.0  # eps of the robust likelihood (as ``rfid bootstrap --map-outlier``; 0 = Eq. 3.3)
    rssi_unit: str = "linear"  # of the log's readings.rssi: linear (power) | dbm
    init: str = "readings"  # readings (from all of a tag's detections) | first (the thesis' box, sequential)
    # tau of the tags' gains (``SensorModel.tag_log_likelihood``; 0: the thesis' Eq. 3.3). Unless given, 0 with
    # init first or the cone sensor, which have no tag gains (``load_config``)
    tag_gain_sd: float = 0.5
    # max_range and init fix the one prior box of both samplers (pf and numpyro): ``inference.rfid.prior_boxes``


CONFIG_RULES = {
    "n_particles": config_rules.integer(low=2),
    "kind": config_rules.one_of(KINDS),
    "sensor": config_rules.one_of(SENSORS),
    "negative": config_rules.boolean(),
    "max_range": config_rules.number(0.5, 20, what="a number of metres"),
    "liu_west_gamma": config_rules.number(1 / 3, 1, low_open=True),
    "map_outlier": config_rules.number(0, 1, high_open=True),
    "rssi_unit": config_rules.one_of(RSSI_UNITS),
    "init": config_rules.one_of(INITS),
    "tag_gain_sd": config_rules.number(0, 10, what="a number of natural-log power units"),
}


def load_config(raw=None) -> RFIDConfig:
    """``RFIDConfig`` from a JSON object (None: the defaults); ValueError on unknown keys or bad values. Without
    a ``tag_gain_sd`` key, init first and the cone sensor get 0 (they have no tag gains)."""
    cfg = config_rules.load_dataclass(RFIDConfig, raw, CONFIG_RULES)
    if "tag_gain_sd" not in (raw or {}) and (cfg.init == "first" or cfg.sensor == "cone"):
        cfg = replace(cfg, tag_gain_sd=0.0)
    return cfg
_LOG_2PI = float(np.log(2 * np.pi))


@dataclass(frozen=True)
class Grid:
    """Cells of ``cell`` metres over u in [u_min, u_max], v in [v_min, v_max] around the antenna."""

    u_min: float = -2.0
    u_max: float = 5.0
    v_min: float = -3.5
    v_max: float = 3.5
    cell: float = 0.25

    @property
    def shape(self) -> tuple[int, int]:
        return (round((self.u_max - self.u_min) / self.cell), round((self.v_max - self.v_min) / self.cell))

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        nu, nv = self.shape
        return (self.u_min + (np.arange(nu) + 0.5) * self.cell, self.v_min + (np.arange(nv) + 0.5) * self.cell)

    def index(self, rel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices (iu, iv) of relative positions (..., 2) and a mask of those inside the grid."""
        iu = np.floor((rel[..., 0] - self.u_min) / self.cell).astype(int)
        iv = np.floor((rel[..., 1] - self.v_min) / self.cell).astype(int)
        nu, nv = self.shape
        inside = (iu >= 0) & (iu < nu) & (iv >= 0) & (iv < nv)
        return iu, iv, inside

    @property
    def reach(self) -> float:
        """The largest distance from the antenna that the grid covers (the maximum reading range)."""
        return float(max(abs(self.u_min), abs(self.u_max), abs(self.v_min), abs(self.v_max)))


DEFAULT_GRID = Grid()


def bilinear(grid: Grid, values, rel, xp=np):
    """Bilinear interpolation of cell-centre ``values`` (nu, nv) or (nu, nv, k) at relative positions ``rel`` (..., 2); clamped
    to the outermost cell centres outside the grid. ``xp`` is numpy or jax.numpy."""
    nu, nv = grid.shape
    fu = xp.clip((rel[..., 0] - grid.u_min) / grid.cell - 0.5, 0.0, nu - 1.0)
    fv = xp.clip((rel[..., 1] - grid.v_min) / grid.cell - 0.5, 0.0, nv - 1.0)
    iu = xp.clip(xp.floor(fu), 0, nu - 2).astype(int)
    iv = xp.clip(xp.floor(fv), 0, nv - 2).astype(int)
    wu, wv = fu - iu, fv - iv
    if values.ndim == 3:  # stacked grids (nu, nv, k): interpolate all k at once
        wu, wv = wu[..., None], wv[..., None]
    if xp is np:  # flat takes are much faster than 2-D fancy indexing in numpy
        flat = values.reshape((nu * nv,) + values.shape[2:])
        i00 = iu * nv + iv
        v00, v10 = np.take(flat, i00, axis=0), np.take(flat, i00 + nv, axis=0)
        v01, v11 = np.take(flat, i00 + 1, axis=0), np.take(flat, i00 + nv + 1, axis=0)
    else:
        v00, v10 = values[iu, iv], values[iu + 1, iv]
        v01, v11 = values[iu, iv + 1], values[iu + 1, iv + 1]
    return (1 - wu) * (1 - wv) * v00 + wu * (1 - wv) * v10 + (1 - wu) * wv * v01 + wu * wv * v11


TAG_GAIN_SD = config_rules.number(0.0)  # tau of the tag gains: a finite number >= 0 (the one rule every caller checks)


@dataclass(frozen=True)
class SensorModel:
    """The grid sensor model of Eq. (3.3); ``kind`` selects the combined model or one of its two components."""

    grid: Grid
    p_detect: np.ndarray  # (nu, nv) in (0, 1)
    rssi_mean: np.ndarray  # (nu, nv) mean of log-RSSI
    rssi_sd: np.ndarray  # (nu, nv) > 0
    kind: str = "combined"
    n_pos: np.ndarray | None = None  # the counts it was learned from (None for hand-made models)
    n_neg: np.ndarray | None = None
    tag_gain_sd: float = 0.0  # tau of the tags' gains (``tag_log_likelihood``); 0: none, Eq. (3.3) as it stands

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        config_rules.check_values({"tag_gain_sd": self.tag_gain_sd}, {"tag_gain_sd": TAG_GAIN_SD})
        for name in ("p_detect", "rssi_mean", "rssi_sd"):
            if np.shape(getattr(self, name)) != self.grid.shape:
                raise ValueError(f"{name} must have the grid's shape {self.grid.shape}")

    def with_kind(self, kind: str) -> "SensorModel":
        return replace(self, kind=kind)

    @cached_property
    def stacked(self) -> np.ndarray:
        """(nu, nv, 3): p, mu and log sigma, interpolated together."""
        return np.stack([self.p_detect, self.rssi_mean, np.log(self.rssi_sd)], axis=-1)

    @cached_property
    def _corners(self) -> np.ndarray:
        """(4, 3, nu * nv): per lower-left cell centre the bilinear coefficients of ``stacked`` (v00, v10 - v00,
        v01 - v00, v11 - v10 - v01 + v00), so that the numpy path needs one gather per point (``_interpolate``)."""
        v = np.moveaxis(self.stacked, -1, 0)  # (3, nu, nv)
        v10, v01 = np.roll(v, -1, 1), np.roll(v, -1, 2)
        v11 = np.roll(v10, -1, 2)
        nu, nv = self.grid.shape
        return np.ascontiguousarray(np.stack([v, v10 - v, v01 - v, v11 - v10 - v01 + v]).reshape(4, 3, nu * nv))

    def _interpolate(self, rel) -> np.ndarray:
        """``moveaxis(bilinear(grid, stacked, rel), -1, 0)`` (numpy; p, mu, log sigma first, each contiguous)
        from the corner table: the same values up to rounding."""
        g = self.grid
        nu, nv = g.shape
        fu = np.minimum(np.maximum((rel[..., 0] - g.u_min) / g.cell - 0.5, 0.0), nu - 1.0)  # np.clip, leaner
        fv = np.minimum(np.maximum((rel[..., 1] - g.v_min) / g.cell - 0.5, 0.0), nv - 1.0)
        iu = np.minimum(fu.astype(np.intp), nu - 2)  # fu >= 0, so truncation is the floor
        iv = np.minimum(fv.astype(np.intp), nv - 2)
        wu, wv = fu - iu, fv - iv
        c = np.take(self._corners, iu * nv + iv, axis=2)  # (4, 3, ...)
        return c[0] + wu * c[1] + wv * (c[2] + wu * c[3])

    @cached_property
    def outlier_moments(self) -> tuple[float, float, float]:
        """(p_peak, m0, sd0) of the outlier component of ``robust_log_likelihood``: the largest detection
        probability of the grid and the marginal mean and sd of log-RSSI over the cells (weighted by the
        positive counts when the model was learned, else uniform)."""
        w = np.ones(self.grid.shape) if self.n_pos is None or self.n_pos.sum() <= 0 else self.n_pos
        w = w / w.sum()
        m0 = float(np.sum(w * self.rssi_mean))
        var = float(np.sum(w * (self.rssi_sd**2 + (self.rssi_mean - m0) ** 2)))
        return float(self.p_detect.max()), m0, float(np.sqrt(var))

    def outlier_log_likelihood(self, log_rssi) -> np.ndarray:
        """log p_out(z) of a detection that ignores where the tag is (``kind``'s components): log p_peak for the
        detection part, log N(log s; m0, sd0^2) for the RSSI part (``outlier_moments``)."""
        p_peak, m0, sd0 = self.outlier_moments
        out = np.zeros(np.shape(log_rssi))
        if self.kind in ("combined", "detection"):
            out = out + np.log(p_peak)
        if self.kind in ("combined", "rssi"):
            z = (np.asarray(log_rssi) - m0) / sd0
            out = out - 0.5 * z * z - np.log(sd0) - 0.5 * _LOG_2PI
        return out

    def robust_log_likelihood(self, rel, log_rssi, outlier: float, gain=0.0) -> np.ndarray:
        """log[(1 - eps) p(z | Delta) + eps p_out(z)] of detections, eps = ``outlier`` in [0, 1): Eq. (3.3) mixed
        with a location-free outlier component (``outlier_log_likelihood``). Not in the thesis: a robust
        likelihood (cf. the random-measurement term of Thrun et al., Probabilistic Robotics, Sec. 6.3) that
        bounds what one detection at a relative position the grid deems (nearly) impossible can cost a pose,
        e.g. a tag read through a shelf or a tag whose mapped location is off by metres. ``gain``: the tags'
        gains (``tag_log_likelihood``), which shift the log-RSSI mean of Eq. (3.3), not the outlier part."""
        if not 0.0 <= outlier < 1.0:
            raise ValueError(f"outlier must lie in [0, 1), got {outlier!r}")
        if outlier == 0.0:
            return self.log_likelihood(rel, log_rssi - gain, True)
        out = self.outlier_log_likelihood(log_rssi)
        if self.kind == "combined" and np.min(out) > -600.0:  # the mixture in one log (no underflow of p_out)
            p, mu, log_sd = self._interpolate(np.asarray(rel, float))
            inv_sd = np.exp(-log_sd)
            z = (log_rssi - gain - mu) * inv_sd
            dens = p * inv_sd * np.exp(-0.5 * z * z)
            return np.log((1.0 - outlier) * np.exp(-0.5 * _LOG_2PI) * dens + outlier * np.exp(out))
        ll = self.log_likelihood(rel, log_rssi - gain, True)
        return np.logaddexp(np.log1p(-outlier) + ll, np.log(outlier) + out)

    def tag_log_likelihood(self, rel, log_rssi, outlier: float = 0.0, gain_sd: float = 0.0,
                           em_steps: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tag's detections with its gain integrated out: (log-likelihood (M,), posterior mean (M,) and sd
        (M,) of the gain) of K detections (log-RSSI ``log_rssi`` (K,)) at M candidate locations (``rel`` (K, M,
        2): Delta of each detection at each location).

        Not in the thesis: tags differ in gain (orientation, height, what they are stuck on), so a tag's readings
        share an offset o ~ N(0, tau^2), tau = ``gain_sd``, of their log-RSSI mean: z_k ~ N(mu_k + o, sigma_k^2)
        with mu_k, sigma_k of Eq. (3.3) at Delta_k (``robust_log_likelihood`` with ``gain`` o; the detection term
        and the location-free outlier part do not depend on o). With w_k = sigma_k^-2, r_k = z_k - mu_k, A = 1 /
        tau^2 + sum_k w_k and S = sum_k w_k r_k, at ``outlier`` 0 exactly

            log int N(o; 0, tau^2) prod_k p(z_k | Delta_k, o) do = sum_k log p(z_k | Delta_k) + S^2 / (2 A)
                                                                  - log(tau^2 A) / 2,

        and o | z ~ N(S / A, 1 / A). With ``outlier`` eps > 0 the integral has no closed form: ``em_steps`` EM
        steps from o = 0 (responsibilities rho_k of the inlier part; A_rho = 1 / tau^2 + sum_k rho_k w_k, o <-
        sum_k rho_k w_k r_k / A_rho) find its mode o^, and the value is the Laplace approximation sum_k log p(z_k
        | Delta_k, o^) - o^2 / (2 tau^2) - log(tau^2 A_rho) / 2 (the exact value again at eps = 0). ``gain_sd`` 0,
        or kind "detection" (no RSSI): the summed ``robust_log_likelihood`` and a gain of 0."""
        rel = np.asarray(rel, float)
        log_rssi = np.asarray(log_rssi, float)[:, None]
        if gain_sd == 0.0 or self.kind == "detection":
            ll = self.robust_log_likelihood(rel, log_rssi, outlier).sum(0)
            return ll, np.zeros(ll.shape), np.zeros(ll.shape)
        if not 0.0 <= outlier < 1.0:
            raise ValueError(f"outlier must lie in [0, 1), got {outlier!r}")
        p, mu, log_sd = self._interpolate(rel)
        w, r = np.exp(-2.0 * log_sd), log_rssi - mu
        base = -log_sd - 0.5 * _LOG_2PI + (np.log(p) if self.kind == "combined" else 0.0)
        prior_prec = 1.0 / gain_sd**2
        if outlier == 0.0:
            prec = prior_prec + w.sum(0)
            s = (w * r).sum(0)
            ll = (base - 0.5 * w * r * r).sum(0) + 0.5 * s * s / prec - 0.5 * np.log(gain_sd**2 * prec)
            return ll, s / prec, 1.0 / np.sqrt(prec)
        log_out = np.log(outlier) + self.outlier_log_likelihood(log_rssi)
        base = base + np.log1p(-outlier)
        o = np.zeros(rel.shape[1])
        for step in range(em_steps + 1):
            inlier = base - 0.5 * w * (r - o) ** 2
            total = np.logaddexp(inlier, log_out)
            rho_w = np.exp(inlier - total) * w
            prec = prior_prec + rho_w.sum(0)
            if step < em_steps:
                o = (rho_w * r).sum(0) / prec
        ll = total.sum(0) - 0.5 * o * o * prior_prec - 0.5 * np.log(gain_sd**2 * prec)
        return ll, o, 1.0 / np.sqrt(prec)

    def log_likelihood(self, rel, log_rssi, detected, negative: bool = True):
        """log p(z | Delta) per observation: detections (``detected`` True) by Eq. (3.3) or its components;
        non-detections by log(1 - p) when ``negative`` (and for the detection-bearing kinds), else 0."""
        p, mu, log_sd = self._interpolate(np.asarray(rel, float))
        if detected is True and self.kind == "combined":  # the common case of mapping and MCL, in fewer passes
            z = (log_rssi - mu) * np.exp(-log_sd)
            return np.log(p) + (-0.5 * z * z - log_sd - 0.5 * _LOG_2PI)
        out = np.zeros(p.shape)
        if self.kind in ("combined", "detection"):
            out = out + np.where(detected, np.log(p), np.log1p(-p) if negative else 0.0)
        if self.kind in ("combined", "rssi"):
            z = (log_rssi - mu) * np.exp(-log_sd)
            out = out + np.where(detected, -0.5 * z * z - log_sd - 0.5 * _LOG_2PI, 0.0)
        return out


@dataclass(frozen=True)
class Counts:
    """Sufficient statistics of Sec. 3.2.1 per cell: positive and negative detection events, and the sum and sum
    of squares of the log-RSSI of the positive ones."""

    n_pos: np.ndarray
    n_neg: np.ndarray
    s1: np.ndarray
    s2: np.ndarray

    def __add__(self, other: "Counts") -> "Counts":
        return Counts(self.n_pos + other.n_pos, self.n_neg + other.n_neg, self.s1 + other.s1, self.s2 + other.s2)


def count_events(grid: Grid, antenna_poses: np.ndarray, tag_xy: np.ndarray, det_cycle: np.ndarray,
                 det_antenna: np.ndarray, det_tag: np.ndarray, det_log_rssi: np.ndarray,
                 chunk: int = 512) -> Counts:
    """Register every (cycle, antenna, tag) as a positive event (detected) or a negative one (not detected) at the
    tag's position relative to the antenna (Sec. 3.2.1). ``antenna_poses`` (T, A, 3); ``tag_xy`` (G, 2) the
    (known or estimated) tag locations; the detections as parallel arrays of cycle, antenna, tag index, log-RSSI.
    """
    n_cycles = antenna_poses.shape[0]
    nu, nv = grid.shape
    total = np.zeros(nu * nv)
    for start in range(0, n_cycles, chunk):
        rel = relative_position(antenna_poses[start:start + chunk, :, None, :], tag_xy[None, None])
        iu, iv, inside = grid.index(rel)
        total += np.bincount((iu * nv + iv)[inside], minlength=nu * nv)
    rel = relative_position(antenna_poses[det_cycle, det_antenna], tag_xy[det_tag])
    iu, iv, inside = grid.index(rel)
    flat = (iu * nv + iv)[inside]
    pos = np.bincount(flat, minlength=nu * nv)
    s1 = np.bincount(flat, det_log_rssi[inside], minlength=nu * nv)
    s2 = np.bincount(flat, det_log_rssi[inside] ** 2, minlength=nu * nv)
    shape = (nu, nv)
    return Counts(pos.reshape(shape).astype(float), np.maximum(total - pos, 0).reshape(shape).astype(float),
                  s1.reshape(shape), s2.reshape(shape))


def learn(grid: Grid, counts: Counts, beta_prior=(0.5, 10.0), rssi_prior_weight: float = 2.0,
          min_sd: float | None = None, kind: str = "combined", min_sd_fraction: float = 0.05,
          tag_gain_sd: float = 0.0) -> SensorModel:
    """The model of Eq. (3.3) from counts: p = (n+ + a) / (n+ + n- + a + b) (Beta posterior mean) and per-cell
    log-RSSI mean and variance shrunk towards the global ones with ``rssi_prior_weight`` pseudo-observations.
    The spread is floored at ``min_sd`` (log-power units) or, by default, at ``min_sd_fraction`` times the
    global sd of the log-RSSI, a floor on no particular scale (readings in linear power and in dBm alike;
    ``data.rfid.RFIDLog.log_rssi``); ValueError when all detections have the same RSSI. ``tag_gain_sd``: the
    model's tau (``SensorModel.tag_log_likelihood``), for counts of readings whose tags' gains were removed."""
    a, b = beta_prior
    if a <= 0 or b <= 0:
        raise ValueError(f"beta_prior must be two positive numbers, got {beta_prior!r}")
    p = (counts.n_pos + a) / (counts.n_pos + counts.n_neg + a + b)
    n = counts.n_pos
    n_all = n.sum()
    if n_all < 2:
        raise ValueError("counts: fewer than two detections inside the grid; cannot learn the RSSI model")
    m0 = counts.s1.sum() / n_all
    v0 = counts.s2.sum() / n_all - m0 * m0
    if not v0 > 1e-12 * max(1.0, m0 * m0):
        raise ValueError("counts: every detection has the same RSSI; cannot learn the spread of the RSSI model")
    min_sd = min_sd_fraction * np.sqrt(v0) if min_sd is None else min_sd
    k0 = rssi_prior_weight
    mean_n = np.divide(counts.s1, n, out=np.full_like(n, m0), where=n > 0)
    ss = np.maximum(counts.s2 - n * mean_n**2, 0.0)
    mu = (counts.s1 + k0 * m0) / (n + k0)
    var = (ss + k0 * v0 + n * k0 / (n + k0) * (mean_n - m0) ** 2) / (n + k0)
    return SensorModel(grid, p, mu, np.sqrt(np.maximum(var, min_sd**2)), kind, counts.n_pos, counts.n_neg,
                       float(tag_gain_sd))


SENSOR_FORMAT = "spatialzoo.rfid.sensor/1"


def save_sensor(path, sensor: SensorModel, rssi_unit: str = "linear", motion: "MotionModel | None" = None,
                note: str = "") -> None:
    """Write a sensor model (and optionally the motion model learned on the same log) as JSON, format
    ``SENSOR_FORMAT``::

        {"format": "spatialzoo.rfid.sensor/1", "note": "...", "rssi_unit": "linear" | "dbm",
         "kind": "combined" | "detection" | "rssi",
         "grid": {"u_min": -2.0, "u_max": 5.0, "v_min": -3.5, "v_max": 3.5, "cell": 0.25},
         "p_detect": [[...]], "rssi_mean": [[...]], "rssi_sd": [[...]],     # (nu, nv), [iu][iv]
         "n_pos": [[...]], "n_neg": [[...]],                                 # optional: the counts
         "tag_gain_sd": 0.8,                                                 # optional (default 0)
         "motion": {"dt": 0.1, "transition": (7, 7), "velocity_mean": (7, 3), "velocity_sd": (7, 3)}}  # optional

    Cell [iu][iv] covers u in u_min + cell [iu, iu + 1) (forwards of the antenna, m) and v in v_min + cell
    [iv, iv + 1) (to its left); p_detect is p(d = 1 | Delta), rssi_mean and rssi_sd the mean and sd of the
    natural log of the received power (Eq. 3.3) for readings in ``rssi_unit`` (``data.rfid.RFIDLog.log_rssi``),
    which a log localized with the model must share. tag_gain_sd is the sd of the tags' gains (log-power
    units, ``SensorModel.tag_log_likelihood``): rssi_mean and rssi_sd are then those of readings with their
    tag's gain removed, which a tag map gives per tag (``rfid bootstrap``'s tags.csv, column gain)."""
    import json

    g = sensor.grid
    out = {"format": SENSOR_FORMAT, "note": note, "rssi_unit": rssi_unit, "kind": sensor.kind,
           "grid": {"u_min": g.u_min, "u_max": g.u_max, "v_min": g.v_min, "v_max": g.v_max, "cell": g.cell},
           "p_detect": sensor.p_detect.tolist(), "rssi_mean": sensor.rssi_mean.tolist(),
           "rssi_sd": sensor.rssi_sd.tolist()}
    if sensor.n_pos is not None:
        out["n_pos"], out["n_neg"] = sensor.n_pos.tolist(), sensor.n_neg.tolist()
    if sensor.tag_gain_sd > 0:
        out["tag_gain_sd"] = sensor.tag_gain_sd
    if motion is not None:
        out["motion"] = {"dt": motion.dt, "transition": motion.transition.tolist(),
                         "velocity_mean": motion.velocity_mean.tolist(), "velocity_sd": motion.velocity_sd.tolist()}
    with open(path, "w") as f:
        json.dump(out, f)


def load_sensor(path) -> tuple[SensorModel, str, "MotionModel | None"]:
    """(sensor model, rssi unit, motion model or None) from a ``save_sensor`` file; ValueError naming the file
    and the field for another format or version, a missing field or a bad value."""
    where = f"sensor model: {str(path)!r}"
    raw = config_rules.read_json(path, SENSOR_FORMAT, what="sensor model")
    for key in ("rssi_unit", "kind", "grid", "p_detect", "rssi_mean", "rssi_sd"):
        if key not in raw:
            raise ValueError(f"{where}: {key}: missing")
    if raw["rssi_unit"] not in RSSI_UNITS:
        raise ValueError(f"{where}: rssi_unit: must be one of {RSSI_UNITS}, got {raw['rssi_unit']!r}")
    if raw["kind"] not in KINDS:
        raise ValueError(f"{where}: kind: must be one of {KINDS}, got {raw['kind']!r}")
    try:
        grid = Grid(**{k: float(raw["grid"][k]) for k in ("u_min", "u_max", "v_min", "v_max", "cell")})
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{where}: grid: must hold the numbers u_min, u_max, v_min, v_max, cell") from None
    if not (grid.cell > 0 and min(grid.shape) >= 2):
        raise ValueError(f"{where}: grid: needs cell > 0 and at least 2 x 2 cells, got {raw['grid']!r}")

    def array(key, shape, low=-np.inf, high=np.inf, low_open=False, high_open=False):
        try:
            a = np.asarray(raw[key], float)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {key}: must be an array of numbers") from None
        if a.shape != shape:
            raise ValueError(f"{where}: {key}: must have shape {shape}, got {a.shape}")
        ok = np.isfinite(a) & ((a > low) if low_open else (a >= low)) & ((a < high) if high_open else (a <= high))
        if not ok.all():
            raise ValueError(f"{where}: {key}: value out of range at {np.argwhere(~ok)[0].tolist()}")
        return a

    shape = grid.shape
    counts = [array(k, shape, 0.0) if k in raw else None for k in ("n_pos", "n_neg")]
    gain_sd = float(array("tag_gain_sd", (), 0.0)) if "tag_gain_sd" in raw else 0.0
    sensor = SensorModel(grid, array("p_detect", shape, 0.0, 1.0, True, True), array("rssi_mean", shape),
                         array("rssi_sd", shape, 0.0, low_open=True), raw["kind"], *counts, gain_sd)
    motion = None
    if "motion" in raw:
        m = raw["motion"]
        if not isinstance(m, dict) or not all(k in m for k in ("dt", "transition", "velocity_mean", "velocity_sd")):
            raise ValueError(f"{where}: motion: must hold dt, transition, velocity_mean and velocity_sd")
        raw = {**raw, **{f"motion.{k}": v for k, v in m.items()}}
        n = np.shape(m["transition"])[0] if np.ndim(m["transition"]) == 2 else 0
        trans = array("motion.transition", (n, n), 0.0)
        if n == 0 or not np.allclose(trans.sum(1), 1.0):
            raise ValueError(f"{where}: motion.transition: must be a square matrix whose rows sum to one")
        dt = float(array("motion.dt", (), 0.0, low_open=True))
        motion = MotionModel(trans, array("motion.velocity_mean", (n, 3)),
                             array("motion.velocity_sd", (n, 3), 0.0, low_open=True), dt)
    return sensor, raw["rssi_unit"], motion


def cone_model(grid: Grid, log_rssi: np.ndarray, p_inside: float = 0.2, p_outside: float = 0.005,
               half_angle: float = np.deg2rad(60), reach: float = 3.0, kind: str = "combined") -> SensorModel:
    """A plain, plausible starting model for bootstrapping (Sec. 3.2.2, after Haehnel et al.): detections with
    probability ``p_inside`` inside a cone in front of the antenna, RSSI falling linearly with distance from the
    90% to the 10% quantile of the observed log-RSSI, with the observed spread."""
    cu, cv = grid.centres()
    u, v = np.meshgrid(cu, cv, indexing="ij")
    r = np.hypot(u, v)
    inside = (u > 0) & (np.abs(np.arctan2(v, u)) < half_angle) & (r < reach)
    p = np.where(inside, p_inside, p_outside)
    hi, lo = np.quantile(log_rssi, [0.9, 0.1])
    mu = hi - (hi - lo) * np.clip(r / reach, 0.0, 1.5)
    sd = np.full(grid.shape, float(np.std(log_rssi)))
    return SensorModel(grid, p, mu, sd, kind)


def symmetric_kl(a: SensorModel, b: SensorModel) -> dict[str, float]:
    """The average over grid cells of the symmetric Kullback-Leibler divergence between two models' detection
    Bernoullis and between their log-RSSI Gaussians (Fig. 3.6 b-c)."""
    p, q = np.clip(a.p_detect, 1e-9, 1 - 1e-9), np.clip(b.p_detect, 1e-9, 1 - 1e-9)
    kl_det = (p - q) * (np.log(p) - np.log(q)) + (q - p) * (np.log1p(-p) - np.log1p(-q))
    va, vb = a.rssi_sd**2, b.rssi_sd**2
    dm2 = (a.rssi_mean - b.rssi_mean) ** 2
    kl_rssi = 0.5 * ((va + dm2) / vb + (vb + dm2) / va) - 1.0
    return {"detection": float(kl_det.mean()), "rssi": float(kl_rssi.mean())}


# ------------------------------------------------------------------------------------------------- numpyro twin
def tag_locations_model(antenna: jnp.ndarray, tag_index: jnp.ndarray, log_rssi: jnp.ndarray,
                        detected: jnp.ndarray, box_low: jnp.ndarray, box_high: jnp.ndarray,
                        sensor: SensorModel):
    """Tag locations given known antenna poses and readings (Sec. 3.3, the batch form of Eq. 3.4).

    Each tag's location has a uniform prior over the box of the maximum reading range around its detections
    (``box_low``, ``box_high``: (G, 2), ``inference.rfid.prior_boxes``, the tag filters' prior); every reading r
    (antenna pose ``antenna[r]``, tag ``tag_index[r]``, ``detected[r]``, ``log_rssi[r]``, ignored when not
    detected) has the likelihood of the bilinearly interpolated sensor model. Rows with ``detected`` False are
    the optional negative information. A sensor model with tag gains (``tag_gain_sd`` tau > 0) adds each tag's
    gain, tag_gain ~ N(0, tau^2), to the log-RSSI mean of its readings (``SensorModel.tag_log_likelihood``,
    which the tag filters integrate out).
    """
    with numpyro.plate("tag", box_low.shape[0]):
        tag_x = numpyro.sample("tag_x", dist.Uniform(box_low[:, 0], box_high[:, 0]))
        tag_y = numpyro.sample("tag_y", dist.Uniform(box_low[:, 1], box_high[:, 1]))
        gain = (numpyro.sample("tag_gain", dist.Normal(0.0, sensor.tag_gain_sd)) if sensor.tag_gain_sd > 0
                else jnp.zeros(box_low.shape[0]))
    xy = jnp.stack([tag_x[tag_index], tag_y[tag_index]], axis=-1)
    dx, dy = xy[:, 0] - antenna[:, 0], xy[:, 1] - antenna[:, 1]
    c, s = jnp.cos(antenna[:, 2]), jnp.sin(antenna[:, 2])
    rel = jnp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    # one gather for the three grids: (nu, nv, 3) -> (R, 3)
    stacked = jnp.stack([jnp.asarray(sensor.p_detect), jnp.asarray(sensor.rssi_mean),
                         jnp.log(jnp.asarray(sensor.rssi_sd))], axis=-1)
    p, mu, log_sd = jnp.moveaxis(bilinear(sensor.grid, stacked, rel, jnp), -1, 0)
    with numpyro.plate("reading", tag_index.shape[0]):
        if sensor.kind in ("combined", "detection"):
            numpyro.sample("detected", dist.Bernoulli(probs=p), obs=detected.astype(jnp.float64))
        if sensor.kind in ("combined", "rssi"):
            sd = jnp.exp(log_sd)
            with numpyro.handlers.mask(mask=detected):
                numpyro.sample("log_rssi", dist.Normal(mu + gain[tag_index], sd), obs=log_rssi)


# ------------------------------------------------------------------------------------------------ motion model
@dataclass(frozen=True)
class MotionModel:
    """The 7-state motion model of Sec. 3.4: p(m_{t+1} | m_t) and per-state Gaussians over the cart-frame
    velocities (v_x, v_y, v_theta) (Eqs. 3.13-3.15)."""

    transition: np.ndarray  # (7, 7), rows sum to one
    velocity_mean: np.ndarray  # (7, 3)
    velocity_sd: np.ndarray  # (7, 3)
    dt: float = 0.1


def learn_motion_model(trajectories, n_states: int = 7, dt: float = 0.1, prior_count: float = 0.5,
                       min_sd: float = 0.01) -> MotionModel:
    """Learn the motion model from labelled trajectories: arrays (T, 4) of x, y, theta, motion_state sampled
    every ``dt`` seconds. Velocities are finite differences in the cart frame; unseen states get zero mean and
    a wide spread."""
    counts = np.full((n_states, n_states), prior_count)
    vel, lab = [], []
    for traj in trajectories:
        traj = np.asarray(traj, float)
        m = traj[:, 3].astype(int)
        np.add.at(counts, (m[:-1], m[1:]), 1.0)
        d = np.diff(traj[:, :3], axis=0)
        c, s = np.cos(traj[:-1, 2]), np.sin(traj[:-1, 2])
        dth = wrap_angle(d[:, 2])
        vel.append(np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth], axis=1) / dt)
        lab.append(m[:-1])
    vel, lab = np.concatenate(vel), np.concatenate(lab)
    mean = np.zeros((n_states, 3))
    sd = np.full((n_states, 3), 0.5)
    for k in range(n_states):
        if np.sum(lab == k) >= 2:
            mean[k] = vel[lab == k].mean(0)
            sd[k] = np.maximum(vel[lab == k].std(0), min_sd)
    return MotionModel(counts / counts.sum(1, keepdims=True), mean, sd, dt)


# ----------------------------------------------------------------------------------- GP signal-strength maps
class _PlanarSE(tinygp.kernels.Kernel):
    """tinygp's squared exponential (ExpSquared) in the antenna position, the first two input coordinates."""

    length: jax.Array

    def evaluate(self, X1, X2):
        return tinygp.kernels.ExpSquared(scale=self.length).evaluate(X1[:2], X2[:2])


class _WrappedAngle(tinygp.kernels.Kernel):
    """exp(-(1 - cos(theta_1 - theta_2)) / l^2) in the antenna heading, the third coordinate: 2 pi-periodic,
    positive semi-definite (the exponential of the PSD kernel cos(theta_1 - theta_2) / l^2, times a constant) and
    a squared exponential of length l for small angle differences."""

    length: jax.Array

    def evaluate(self, X1, X2):
        return jnp.exp(-(1.0 - jnp.cos(X1[2] - X2[2])) / jnp.square(self.length))


class _Weight(tinygp.kernels.Kernel):
    """w_1 w_2 in the fourth coordinate, 1 for a training detection and 0 for padding: a padding point has zero
    covariance with everything, so (with unit noise and a zero residual) it changes no prediction."""

    def evaluate(self, X1, X2):
        return X1[3] * X2[3]


def _gp_kernel(kind, signal_sd, length, length_theta):
    """The tinygp covariance of the maps over inputs (x, y, theta, w): sf^2 SE(x, y) w_1 w_2 for "point" (Ferris
    et al.), times the wrapped-angle kernel in theta for "pose" (Sec. 3.5.3, Fig. 3.8)."""
    k = tinygp.kernels.Constant(jnp.square(signal_sd)) * _PlanarSE(length) * _Weight()
    return k * _WrappedAngle(length_theta) if kind == "pose" else k


@dataclass(frozen=True)
class GPSignalMap:
    """Per-tag Gaussian-process maps of log-RSSI over the detecting antenna's position ("point", after Ferris et
    al.) or pose ("pose"), Sec. 3.5.3 and Fig. 3.8; see ``_gp_kernel``. All tags share the hyperparameters. The
    training sets are padded to one size with inert points (weight 0) so one compiled predictor serves every tag.
    The observation model is N(log s; mu_g(x), var_g(x) + sn^2) with the GP's predictive mean and variance."""

    kind: str
    inputs: np.ndarray  # (G, M, 3) antenna poses of the training detections (padding rows zero)
    values: np.ndarray  # (G, M) their log-RSSI (padding rows: the mean)
    weight: np.ndarray  # (G, M) 1 for a training detection, 0 for padding
    mean: float
    signal_sd: float
    noise_sd: float
    length: float
    length_theta: float  # nan for "point"
    log_marginal: np.ndarray  # (steps + 1,) log marginal likelihood per training detection along the learning

    @property
    def params(self) -> dict:
        """The hyperparameters as ``_learn`` optimizes them (the unused angular length of "point" set to 1)."""
        return _unconstrained(self.mean, self.signal_sd, self.length,
                              1.0 if self.kind == "point" else self.length_theta, self.noise_sd)


def _unconstrained(mean, signal_sd, length, length_theta, noise_sd) -> dict:
    """The hyperparameters as optax optimizes them: the mean, and the logs of the scales."""
    return {"mean": jnp.asarray(mean, float), "log_signal_sd": jnp.log(signal_sd), "log_length": jnp.log(length),
            "log_length_theta": jnp.log(length_theta), "log_noise_sd": jnp.log(noise_sd)}


def _tag_process(params, kind, inputs, values, weight):
    """One tag's tinygp GaussianProcess over its padded inputs (M, 3), and its values (padding: the mean)."""
    kernel = _gp_kernel(kind, jnp.exp(params["log_signal_sd"]), jnp.exp(params["log_length"]),
                        jnp.exp(params["log_length_theta"]))
    x = jnp.concatenate([inputs, weight[:, None]], axis=1)
    diag = weight * jnp.exp(2.0 * params["log_noise_sd"]) + (1.0 - weight)
    gp = tinygp.GaussianProcess(kernel, x, diag=diag, mean=params["mean"])
    return gp, kernel, jnp.where(weight > 0, values, params["mean"])


def _log_marginal(params, kind, inputs, values, weight):
    """log p(y | X, hyperparameters) of one tag's training detections (Rasmussen & Williams Eq. 2.30); a padding
    point adds exactly log N(0; 0, 1), which is taken off again."""
    gp, _, y = _tag_process(params, kind, inputs, values, weight)
    return gp.log_probability(y) + 0.5 * _LOG_2PI * jnp.sum(1.0 - weight)


def _predict(params, kind, inputs, values, weight, x_test):
    """Predictive mean and variance of the latent map at antenna poses (N, 3) (Rasmussen & Williams Eqs. 2.25-2.26,
    by their Algorithm 2.1 on tinygp's Cholesky factor L): mu = m + (L^-1 k*)^T L^-1 (y - m), var = k** - |L^-1 k*|^2."""
    gp, kernel, y = _tag_process(params, kind, inputs, values, weight)
    xt = jnp.concatenate([x_test, jnp.ones(x_test.shape[:-1] + (1,))], axis=-1)
    a = gp.solver.solve_triangular(kernel(gp.X, xt))
    return params["mean"] + a.T @ gp.solver.solve_triangular(y - gp.loc), kernel(xt) - jnp.sum(a * a, axis=0)


@partial(jax.jit, static_argnums=1)
def _log_likelihood(params, kind, inputs, values, weight, poses, tags, log_rssi):
    """log N(log s_k; mu_g(x), var_g(x) + sn^2) for poses (N, K, 3) of the K detections (tags, log-RSSI) -> (N, K)."""
    def one(pose, g, s):
        mu, var = _predict(params, kind, inputs[g], values[g], weight[g], pose)
        var = jnp.maximum(var, 0.0) + jnp.exp(2.0 * params["log_noise_sd"])
        return -0.5 * (s - mu) ** 2 / var - 0.5 * jnp.log(2 * jnp.pi * var)

    return jax.vmap(one, in_axes=(1, 0, 0), out_axes=1)(poses, tags, log_rssi)


@partial(jax.jit, static_argnums=(1, 5))
def _learn(params, kind, inputs, values, weight, steps, learning_rate):
    """``steps`` Adam steps on minus the log marginal likelihood per training detection, summed over the tags
    (vmapped); returns the parameters and the per-detection log marginal likelihood before each step and after."""
    n = jnp.sum(weight)

    def loss(p):
        return -jnp.sum(jax.vmap(_log_marginal, (None, None, 0, 0, 0))(p, kind, inputs, values, weight)) / n

    opt = optax.adam(learning_rate)

    def step(carry, _):
        p, state = carry
        value, grad = jax.value_and_grad(loss)(p)
        updates, state = opt.update(grad, state, p)
        return (optax.apply_updates(p, updates), state), -value

    (params, _), history = jax.lax.scan(step, (params, opt.init(params)), None, length=steps)
    return params, jnp.append(history, -loss(params))


def fit_gp_maps(poses_by_tag: list[np.ndarray], log_rssi_by_tag: list[np.ndarray], kind: str = "pose",
                max_points: int = 50, steps: int = 300, learning_rate: float = 0.05, length: float = 1.0,
                length_theta: float = 0.7, noise_sd: float | None = None, seed: int = 0) -> GPSignalMap:
    """GP maps from each tag's training detections (antenna poses (n_g, 3) and log-RSSI (n_g,)).

    Each tag keeps at most ``max_points`` random detections (the exact GP costs O(M^2) per particle and
    detection, and the supermarket tags have ~200 detections each); the same subsample serves learning and
    prediction. The hyperparameters (mean, signal sd, length scale(s), noise sd), shared by all tags, maximize
    the marginal likelihood of all tags' subsamples at once (``steps`` optax Adam steps in log space, vmapped
    over the padded tags), starting from the global mean and sd of the training log-RSSI, ``length``,
    ``length_theta`` and ``noise_sd`` (default: half that sd); ``steps=0`` keeps these starting values."""
    if kind not in ("point", "pose"):
        raise ValueError(f"kind must be 'point' or 'pose', got {kind!r}")
    if len(poses_by_tag) != len(log_rssi_by_tag) or not len(poses_by_tag):
        raise ValueError("poses_by_tag and log_rssi_by_tag must be non-empty lists of the same length")
    if int(max_points) != max_points or max_points < 1:
        raise ValueError(f"max_points must be a positive integer, got {max_points!r}")
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
    for name, value in (("learning_rate", learning_rate), ("length", length), ("length_theta", length_theta),
                        ("noise_sd", 1.0 if noise_sd is None else noise_sd)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    xs = [np.asarray(x, float).reshape(-1, 3) if np.size(x) else np.zeros((0, 3)) for x in poses_by_tag]
    ys = [np.asarray(y, float).reshape(-1) for y in log_rssi_by_tag]
    for g, (x, y) in enumerate(zip(xs, ys)):
        if len(x) != len(y) or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError(f"poses_by_tag[{g}] (n, 3) and log_rssi_by_tag[{g}] (n,) must be finite and match")
    all_y = np.concatenate(ys)
    if len(all_y) < 2 or np.ptp(all_y) == 0:
        raise ValueError("log_rssi_by_tag must hold at least two different values")
    rng = np.random.default_rng(seed)
    m0, sf = float(all_y.mean()), float(all_y.std())
    inputs = np.zeros((len(xs), max_points, 3))
    values = np.full((len(xs), max_points), m0)
    weight = np.zeros((len(xs), max_points))
    for g, (x, y) in enumerate(zip(xs, ys)):
        keep = rng.permutation(len(y))[:max_points]
        inputs[g, : len(keep)], values[g, : len(keep)], weight[g, : len(keep)] = x[keep], y[keep], 1.0
    start = _unconstrained(m0, sf, length, length_theta, 0.5 * sf if noise_sd is None else noise_sd)
    p, history = _learn(start, kind, jnp.asarray(inputs), jnp.asarray(values), jnp.asarray(weight), int(steps),
                        learning_rate)
    p = {k: float(v) for k, v in p.items()}
    return GPSignalMap(kind, inputs, values, weight, p["mean"], float(np.exp(p["log_signal_sd"])),
                       float(np.exp(p["log_noise_sd"])), float(np.exp(p["log_length"])),
                       float(np.exp(p["log_length_theta"])) if kind == "pose" else float("nan"), np.asarray(history))


def gp_log_likelihood(gp: GPSignalMap, antenna_pose: np.ndarray, tag, log_rssi) -> np.ndarray:
    """log N(log s; mu_g(x), var_g(x) + sn^2) at antenna poses (N, 3) for one tag index ``tag`` -> (N,), or at
    poses (N, K, 3) for K detections (``tag`` and ``log_rssi`` of shape (K,)) -> (N, K); jitted and vectorized."""
    single = np.ndim(tag) == 0
    tags = np.atleast_1d(np.asarray(tag))
    s = np.atleast_1d(np.asarray(log_rssi, float))
    pose = np.asarray(antenna_pose, float)
    pose = pose[:, None] if single else pose
    if pose.ndim != 3 or pose.shape[1:] != (len(tags), 3) or s.shape != tags.shape:
        raise ValueError(f"antenna_pose must be (N, 3) with a scalar tag or (N, K, 3) with K tags and log_rssi, "
                         f"got {np.shape(antenna_pose)}, {tags.shape} tags, {s.shape} log_rssi")
    if not np.issubdtype(tags.dtype, np.integer) or np.any((tags < 0) | (tags >= len(gp.inputs))):
        raise ValueError(f"tag must be integer indices in [0, {len(gp.inputs)}), got {tag!r}")
    out = np.asarray(_log_likelihood(gp.params, gp.kind, gp.inputs, gp.values, gp.weight, pose, tags, s))
    return out[:, 0] if single else out
