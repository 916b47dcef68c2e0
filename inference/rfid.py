"""Tag mapping with one particle filter per tag (Sec. 3.3), semi-autonomous learning and bootstrapping of the
sensor model (Sec. 3.2), as state-space models for the generic filter in ``particle_filter``.
"""

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from spatialzoo import runs_in_x64
from spatialzoo.config import check_values
from spatialzoo.data.rfid import RFIDLog, check_tags_known, relative_position
from spatialzoo.inference import particle_filter as pf
from spatialzoo.inference import runner
from spatialzoo.inference.runner import Draws
from spatialzoo.models import rfid as sensor_models
from spatialzoo.numeric import wrap_angle


class Detections(NamedTuple):
    """The detections of a log as parallel arrays: cycle (pose row), antenna, tag index, log-RSSI."""

    cycle: np.ndarray
    antenna: np.ndarray
    tag: np.ndarray
    log_rssi: np.ndarray


def detections(log: RFIDLog, tag_ids) -> Detections:
    """Detections of ``log`` indexed by position in ``tag_ids``; ValueError for tags that are not listed."""
    check_tags_known(log.readings, tag_ids)
    index = {str(t): i for i, t in enumerate(tag_ids)}
    r = log.readings
    return Detections(np.asarray(log.cycle, int), r.antenna.to_numpy(int),
                      np.array([index[t] for t in r.tag.astype(str)], dtype=int), log.log_rssi())


@runs_in_x64
def semi_autonomous_model(logs: list[RFIDLog], grid: sensor_models.Grid = sensor_models.DEFAULT_GRID,
                          tag_xy: list[np.ndarray] | None = None, tag_gain_sd: float = 0.0,
                          **learn_kwargs) -> sensor_models.SensorModel:
    """Sec. 3.2.1: learn the model of Eq. (3.3) from logs with known poses and the given tag locations (default:
    the true tags of each log's world). ``tag_gain_sd`` tau > 0: a model with tag gains
    (``SensorModel.tag_log_likelihood``), learned from the readings with each tag's posterior mean gain (under
    the model learned before, at the known location) taken off, twice over from the plain model."""
    ids = [log.world.tags.tag.tolist() for log in logs]
    xys = [log.world.tags[["x", "y"]].to_numpy(float) if tag_xy is None else np.asarray(tag_xy[k], float)
           for k, log in enumerate(logs)]
    dets = [detections(log, i) for log, i in zip(logs, ids)]

    def learn(gains, tau):
        counts = None
        for log, xy, d, gain in zip(logs, xys, dets, gains):
            c = sensor_models.count_events(grid, log.antenna_poses(), xy, d.cycle, d.antenna, d.tag,
                                           d.log_rssi - gain[d.tag])
            counts = c if counts is None else counts + c
        return sensor_models.learn(grid, counts, **learn_kwargs, tag_gain_sd=tau)

    sensor = learn([np.zeros(len(xy)) for xy in xys], 0.0)
    for _ in range(2 if tag_gain_sd > 0 else 0):
        with_gains = replace(sensor, tag_gain_sd=tag_gain_sd)
        sensor = learn([tag_gains(log, with_gains, i, xy)[0] for log, i, xy in zip(logs, ids, xys)], tag_gain_sd)
    return sensor


def check_tag_gain_sd(tag_gain_sd, init: str, name: str = "tag_gain_sd") -> None:
    """ValueError, naming ``name``, unless ``tag_gain_sd`` is a finite number >= 0 that the tag filters of
    ``init`` can map with (the sequential filter, init "first", has no tag gains)."""
    check_values({name: tag_gain_sd}, {name: sensor_models.TAG_GAIN_SD})
    if tag_gain_sd > 0 and init == "first":
        raise ValueError(f"{name}: the sequential filter (init 'first') has no tag gains; give 0 or use init "
                         "'readings'")


# ------------------------------------------------------------------------------------------------ tag mapping
def prior_boxes(antenna_poses, det: Detections, n_tags: int, max_range: float,
                init: str = "readings") -> tuple[np.ndarray, np.ndarray]:
    """(low, high), (G, 2) each: the box over which the location of tag g is uniform a priori (Sec. 3.3: "bounded
    by the maximum reading range of the antenna", half-width ``max_range``), around the antenna position at the
    tag's first detection (init "first", the thesis) or around all of its detecting antennas (init "readings":
    the smallest box holding that box of every detection). The one prior of both ``fit rfid`` samplers: the tag
    filters (``TagMapping``, ``ReadingsTagMapping``) and the numpyro twin (``models.rfid.tag_locations_model``)."""
    if init not in sensor_models.INITS:
        raise ValueError(f"init must be one of {sensor_models.INITS}, got {init!r}")
    xy = antenna_poses[det.cycle, det.antenna, :2]
    if np.any(np.bincount(det.tag, minlength=n_tags) == 0):
        raise ValueError("detections: every mapped tag needs at least one detection")
    if init == "first":
        first = np.full(n_tags, -1)
        for k in np.argsort(det.cycle, kind="stable")[::-1]:
            first[det.tag[k]] = k
        low, high = xy[first], xy[first]
    else:
        low, high = np.full((n_tags, 2), np.inf), np.full((n_tags, 2), -np.inf)
        np.minimum.at(low, det.tag, xy)
        np.maximum.at(high, det.tag, xy)
    return low - max_range, high + max_range


def _outside(x, low, high) -> np.ndarray:
    """Mask (..., N) of particles x (..., N, 2) outside their filters' boxes low, high (..., 2)."""
    return np.any((x < low[..., None, :]) | (x > high[..., None, :]), axis=-1)


class TagMapping(pf.StateSpaceModel):
    """Static 2-D states, one filter per (replica, tag): rows b = replica * G + tag (Sec. 3.3, Eq. 3.4).

    Prior and initial law: uniform over the box of half-width ``max_range`` around the antenna position at the
    tag's first detection (``prior_boxes``, init "first"); a particle that a Liu-West move takes out of the box
    gets weight zero. Steps: the cycles with detections (with ``negative``: every cycle, and every tag not
    detected by an antenna in a cycle contributes log(1 - p(d | Delta))). ``outlier`` > 0 scores detections by
    the robust likelihood ``SensorModel.robust_log_likelihood`` (not in the thesis; see ``MappingSettings``).
    """

    static = True

    def __init__(self, sensor, antenna_poses, det: Detections, n_tags, replicas=1, negative=False, max_range=4.0,
                 outlier=0.0):
        if sensor.tag_gain_sd > 0:
            raise ValueError("init 'first': the sequential filter has no tag gains; map with init 'readings' or a "
                             "sensor model with tag_gain_sd 0")
        self.sensor, self.ant, self.det, self.outlier = sensor, antenna_poses, det, outlier
        self.n_tags, self.replicas, self.negative = n_tags, replicas, negative
        self.box_low, self.box_high = prior_boxes(antenna_poses, det, n_tags, max_range, "first")
        order = np.argsort(det.cycle, kind="stable")
        self.steps = np.arange(antenna_poses.shape[0]) if negative else np.unique(det.cycle)
        self.n_steps = len(self.steps)
        bounds = np.searchsorted(det.cycle[order], self.steps, side="left")
        ends = np.searchsorted(det.cycle[order], self.steps, side="right")
        self._rows = [order[a:b] for a, b in zip(bounds, ends)]

    def initial(self, rng, n):
        u = rng.random((self.replicas, self.n_tags, n, 2))
        x = self.box_low[None, :, None] + u * (self.box_high - self.box_low)[None, :, None]
        return x.reshape(self.replicas * self.n_tags, n, 2)

    def log_observation(self, t, x):
        g = x.reshape(self.replicas, self.n_tags, x.shape[1], 2)
        out = np.zeros(g.shape[:3])
        c = self.steps[t]
        rows = self._rows[t]
        if self.negative:
            for a in range(self.ant.shape[1]):
                rel = relative_position(self.ant[c, a], g)
                out += self.sensor.log_likelihood(rel, 0.0, False, negative=True)
        if len(rows):
            tags, ants = self.det.tag[rows], self.det.antenna[rows]
            rel = relative_position(self.ant[c, ants][None, :, None, :], g[:, tags])
            ll = self.sensor.robust_log_likelihood(rel, self.det.log_rssi[rows][None, :, None], self.outlier)
            if self.negative:  # replace the non-detection term of the detected (tag, antenna) pairs
                ll = ll - self.sensor.log_likelihood(rel, 0.0, False, negative=True)
            np.add.at(out, (slice(None), tags), ll)
        out[_outside(g, self.box_low, self.box_high)] = -np.inf
        return out.reshape(x.shape[:2])


class ReadingsTagMapping(pf.StateSpaceModel):
    """The tags' posterior of Eq. (3.4) in one importance-sampling step from a proposal built from all of each
    tag's detections, rows b = replica * G + tag as ``TagMapping`` (``MappingSettings.init = "readings"``).

    The thesis' filter (``TagMapping``) takes the readings one by one from a box around the first detection
    pose; a tag first read from far away (4.5-8 m, during a spin; issue 13) puts its whole cloud into the
    antenna's lobe there, resampling empties the true spot and the Liu-West moves, which shrink towards the cloud, never bring
    it back: the tag ends metres off although the batch likelihood prod_k p(z_k | l) prefers the true spot by
    hundreds of nats. Because a tag is static, that batch likelihood can be evaluated anywhere at once, so here
    the prior is uniform over the box of half-width ``max_range`` around all of the tag's detecting antennas
    (``prior_boxes``, init "readings") and the proposal q is (a) the batch likelihood of the detections on a grid
    of ``coarse`` cells (skipping cells farther than ``max_range`` from more than half of the detecting antennas),
    (b) refined to ``fine`` cells on the cells holding 99.9 % of its mass, mixed with (c) a uniform share
    ``defensive`` over the box. Particles drawn from q get the exact weight prod_k p(z_k | l) / q(l) inside the
    box and zero outside it (detections by the robust likelihood with ``outlier``; with ``negative`` also every
    non-detection's 1 - p(d | Delta), which q leaves out). q covers every spot the likelihood supports, so no
    ordering of the readings can strand the cloud. The weights include the prior density 1 / area of the box, so
    the filter's log-evidence is log p(z_g | model) of each tag's detections. A sensor model with tag gains
    (``tag_gain_sd`` > 0) scores a tag's detections jointly with its gain integrated out
    (``SensorModel.tag_log_likelihood``), in q and in the weights alike.
    """

    static = True
    n_steps = 1

    def __init__(self, sensor, antenna_poses, det: Detections, n_tags, replicas=1, negative=False,
                 max_range=sensor_models.READ_RANGE, outlier=0.0, coarse=0.25, refine=5, defensive=0.1):
        self.sensor, self.ant, self.det, self.outlier = sensor, antenna_poses, det, outlier
        self.n_tags, self.replicas, self.negative, self.defensive = n_tags, replicas, negative, defensive
        self.coarse, self.fine = coarse, coarse / refine
        self.box_low, self.box_high = prior_boxes(antenna_poses, det, n_tags, max_range, "readings")
        self._rows = [np.flatnonzero(det.tag == g) for g in range(n_tags)]
        self._proposals = []
        for g, rows in enumerate(self._rows):
            a = antenna_poses[det.cycle[rows], det.antenna[rows]]
            self._proposals.append(self._proposal(a, det.log_rssi[rows], self.box_low[g], self.box_high[g],
                                                  max_range, refine))

    def _detection_ll(self, a, log_rssi, pts, chunk=64):
        """sum_k log p(z_k | l) of the detections (antenna poses a (K, 3), log-RSSI (K,)) at points (M, 2); with
        tag gains, log int p(o) prod_k p(z_k | l, o) do (``gain_fit``)."""
        if self.sensor.tag_gain_sd > 0:
            return gain_fit(self.sensor, a, log_rssi, pts, self.outlier)[0]
        out = np.zeros(len(pts))
        for k in range(0, len(a), chunk):
            rel = relative_position(a[k:k + chunk, None, :], pts[None])
            out += self.sensor.robust_log_likelihood(rel, log_rssi[k:k + chunk, None], self.outlier).sum(0)
        return out

    def _proposal(self, a, log_rssi, lo, hi, max_range, refine):
        """(lo, fine-cell masses on the lattice (nx, ny), kept fine cells (F, 2) and their masses): the grid part
        of q for one tag whose box is [lo, hi] (the lattice starts at lo and covers the box)."""
        shape = np.ceil((hi - lo) / self.coarse).astype(int)
        ix, iy = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        cells = np.stack([ix.ravel(), iy.ravel()], axis=1)
        centres = lo + (cells + 0.5) * self.coarse
        near = np.zeros(len(centres), int)
        for k in range(0, len(a), 256):
            near += (np.hypot(centres[:, None, 0] - a[None, k:k + 256, 0],
                              centres[:, None, 1] - a[None, k:k + 256, 1]) <= max_range).sum(1)
        keep = near * 2 >= len(a)
        keep = keep if keep.any() else np.ones(len(keep), bool)
        cells, centres = cells[keep], centres[keep]
        ll = self._detection_ll(a, log_rssi, centres)
        mass = np.exp(ll - ll.max())
        mass /= mass.sum()
        order = np.argsort(mass)[::-1]
        top = order[: max(1, int(np.searchsorted(np.cumsum(mass[order]), 0.999)) + 1)][:400]
        sub = np.stack(np.meshgrid(np.arange(refine), np.arange(refine), indexing="ij"), -1).reshape(-1, 2)
        fine_cells = (cells[top, None, :] * refine + sub[None]).reshape(-1, 2)
        fine_ll = self._detection_ll(a, log_rssi, lo + (fine_cells + 0.5) * self.fine)
        fine_mass = np.exp(fine_ll - fine_ll.max())
        fine_mass /= fine_mass.sum()
        lattice = np.zeros(shape * refine)
        lattice[fine_cells[:, 0], fine_cells[:, 1]] = fine_mass
        return lo, lattice, fine_cells, fine_mass

    def _log_q(self, g, pts):
        """log q(l) of tag g's proposal at points (M, 2) (the uniform share lives on the tag's box)."""
        lo, lattice, _, _ = self._proposals[g]
        area = np.prod(self.box_high[g] - self.box_low[g])
        idx = np.floor((pts - lo) / self.fine).astype(int)
        inside = np.all((idx >= 0) & (idx < np.array(lattice.shape)), axis=1)
        m = np.zeros(len(pts))
        m[inside] = lattice[idx[inside, 0], idx[inside, 1]]
        in_box = ~_outside(pts, self.box_low[g], self.box_high[g])
        with np.errstate(divide="ignore"):  # -inf off the lattice and the box, where q has no mass
            return np.log((1.0 - self.defensive) * m / self.fine**2 + self.defensive * in_box / area)

    def initial(self, rng, n):
        x = np.empty((self.replicas, self.n_tags, n, 2))
        for g, (lo, _, cells, mass) in enumerate(self._proposals):
            m = self.replicas * n
            uniform = rng.random(m) < self.defensive
            pick = cells[rng.choice(len(cells), size=m, p=mass)]
            pts = np.where(uniform[:, None], lo + rng.random((m, 2)) * (self.box_high[g] - lo),
                           lo + (pick + rng.random((m, 2))) * self.fine)
            x[:, g] = pts.reshape(self.replicas, n, 2)
        return x.reshape(self.replicas * self.n_tags, n, 2)

    def log_observation(self, t, x):
        g = x.reshape(self.replicas, self.n_tags, x.shape[1], 2)
        out = np.empty(g.shape[:3])
        n_cycles, n_ant = self.ant.shape[:2]
        for k, rows in enumerate(self._rows):
            pts = g[:, k].reshape(-1, 2)
            a = self.ant[self.det.cycle[rows], self.det.antenna[rows]]
            ll = self._detection_ll(a, self.det.log_rssi[rows], pts)
            if self.negative:  # every (cycle, antenna) pair: 1 - p(d | Delta), except where the tag was read
                hit = np.zeros((n_cycles, n_ant), bool)
                hit[self.det.cycle[rows], self.det.antenna[rows]] = True
                miss = self.ant[~hit]
                for j in range(0, len(miss), 64):
                    rel = relative_position(miss[j:j + 64, None, :], pts[None])
                    ll += self.sensor.log_likelihood(rel, 0.0, False, negative=True).sum(0)
            log_area = np.log(np.prod(self.box_high[k] - self.box_low[k]))
            ll = np.where(_outside(pts, self.box_low[k], self.box_high[k]), -np.inf,
                          ll - self._log_q(k, pts) - log_area)
            out[:, k] = ll.reshape(self.replicas, -1)
        return out.reshape(x.shape[:2])


class TagMap(NamedTuple):
    tag_ids: list  # the mapped (detected) tags
    mean: np.ndarray  # (G, 2) posterior mean of the first replica
    particles: np.ndarray  # (R, G, N, 2)
    log_weights: np.ndarray  # (R, G, N)
    undetected: list  # tags of the world never detected (not mapped)
    interrupted: bool = False  # a KeyboardInterrupt stopped the filters early (``particle_filter.run``)
    n_steps_done: int | None = None  # filter steps finished, of ``n_steps`` (None: not recorded)
    n_steps: int | None = None
    log_evidence: np.ndarray | None = None  # (R, G) the filters' estimates of log p(z_g | sensor model)
    gain: np.ndarray | None = None  # (G,) each tag's posterior mean gain at ``mean`` (sensor with tag gains)


def gain_fit(sensor: sensor_models.SensorModel, antenna_poses: np.ndarray, log_rssi: np.ndarray, pts: np.ndarray,
             outlier: float = 0.0, cells: int = 1 << 19) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``SensorModel.tag_log_likelihood`` of one tag's K detections (detecting antenna poses (K, 3), log-RSSI
    (K,)) at points (M, 2), with the sensor's ``tag_gain_sd``, in chunks of about ``cells`` (K, M) entries:
    (log-likelihood, gain mean, gain sd), each (M,)."""
    step = max(1, cells // max(len(antenna_poses), 1))
    parts = [sensor.tag_log_likelihood(relative_position(antenna_poses[:, None, :], pts[None, j:j + step]),
                                       log_rssi, outlier, sensor.tag_gain_sd) for j in range(0, len(pts), step)]
    return tuple(np.concatenate(x) for x in zip(*parts))


def tag_gains(log: RFIDLog, sensor: sensor_models.SensorModel, tag_ids, tag_xy: np.ndarray,
              outlier: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per tag at ``tag_xy`` (G, 2), the posterior mean and sd of its gain given its detections in ``log``
    (``gain_fit`` with the sensor's ``tag_gain_sd``; zeros without tag gains)."""
    d = detections(log, tag_ids)
    ant = log.antenna_poses()[d.cycle, d.antenna]
    mean, sd = np.zeros(len(tag_ids)), np.zeros(len(tag_ids))
    for g in range(len(tag_ids)):
        rows = d.tag == g
        _, m, s = gain_fit(sensor, ant[rows], d.log_rssi[rows], np.asarray(tag_xy, float)[g:g + 1], outlier)
        mean[g], sd[g] = m[0], s[0]
    return mean, sd


# ``MappingSettings``' checks: the rules of ``fit rfid``'s config keys (``models.rfid.CONFIG_RULES``, one copy)
# under ``MappingSettings``' names (its ``outlier`` is the config's ``map_outlier``)
MAPPING_RULES = {"init": sensor_models.CONFIG_RULES["init"], "max_range": sensor_models.CONFIG_RULES["max_range"],
                 "outlier": sensor_models.CONFIG_RULES["map_outlier"]}


@dataclass(frozen=True)
class MappingSettings:
    """Settings of ``map_tags``. ``init``: "first" (the thesis, Sec. 3.3: particles uniform over the box of
    half-width ``max_range`` around the first detection pose, then one reading after the other) or "readings"
    (``ReadingsTagMapping``: from all of a tag's detections at once; it cannot be stranded by an early, far
    reading). The defaults are the thesis' (4 m box, as in its experiments); ``fit rfid`` and ``rfid bootstrap``
    use ``models.rfid.READ_RANGE`` and "readings". ``init``, ``max_range`` (0.5-20 m) and ``outlier`` are checked
    by the rules of ``fit rfid``'s config (``MAPPING_RULES``). ``outlier`` (eps in [0, 1); 0 = the thesis' Eq.
    3.3, which the NUTS twin also targets): score detections by (1 - eps) p(z | Delta) + eps p_out(z). A tag
    first detected from far away (through a shelf, down an aisle) otherwise pulls the whole cloud of its filter
    into the antenna's lobe, and the Liu-West moves cannot bring it back metres later: in the simulated
    supermarket 28 of 348 tags ended more than 1 m off (mostly 2-4 m, at shelf ends), with a batch
    log-likelihood ~1000 below that of the true location (issue 5)."""

    n_particles: int = 500
    negative: bool = False
    max_range: float = 4.0
    liu_west_gamma: float = 0.95
    outlier: float = 0.0
    init: str = "first"  # "first": the thesis' filter (``TagMapping``); "readings": ``ReadingsTagMapping``

    def __post_init__(self):
        check_values(vars(self), MAPPING_RULES)


def mapped_tag_ids(log: RFIDLog) -> list:
    """The ids of the tags that ``map_tags`` maps for ``log``: every tag it detected, in the order of the
    world's tag table (then any read tag the table lacks, sorted). Known from the readings alone, before any
    mapping is run."""
    seen = set(log.readings.tag)
    return [t for t in log.world.tags.tag if t in seen] + sorted(seen - set(log.world.tags.tag))


@runs_in_x64
def map_tags(log: RFIDLog, sensor: sensor_models.SensorModel, settings: MappingSettings = MappingSettings(),
             seed: int = 0, replicas: int = 1, progress: bool = False) -> TagMap:
    """Map every detected tag of ``log`` from its known poses with one particle filter per tag (Sec. 3.3)."""
    ids = mapped_tag_ids(log)
    undetected = [t for t in log.world.tags.tag if t not in set(ids)]
    d = detections(log, ids)
    kind = TagMapping if settings.init == "first" else ReadingsTagMapping
    model = kind(sensor, log.antenna_poses(), d, len(ids), replicas, settings.negative, settings.max_range,
                 settings.outlier)
    out = pf.run(model, settings.n_particles, seed, liu_west_gamma=settings.liu_west_gamma, progress=progress)
    parts = out.particles.reshape(replicas, len(ids), settings.n_particles, 2)
    lw = out.log_weights.reshape(replicas, len(ids), settings.n_particles)
    mean, _ = pf.weighted_mean_cov(parts[0], lw[0])
    gain = tag_gains(log, sensor, ids, mean, settings.outlier)[0] if sensor.tag_gain_sd > 0 else None
    return TagMap(ids, mean, parts, lw, undetected, out.interrupted, out.n_steps_done, model.n_steps,
                  out.log_evidence.reshape(replicas, len(ids)), gain)


@runs_in_x64
def sample_pf(log: RFIDLog, sensor: sensor_models.SensorModel, settings: MappingSettings, *, chains: int,
              draws: int, seed: int = 0, progress: bool = False) -> Draws:
    """``fit rfid --sampler pf``: ``chains`` independent runs of the tag filters (``map_tags`` replicas, seed
    ``seed``), each tag's weighted particles resampled into ``draws`` equally weighted draws
    (``particle_filter.resample_draws``, generator ``default_rng([seed, 1])``). Returns ``Draws``: posterior
    tag_x, tag_y (chain, draw, G) (tags in ``mapped_tag_ids`` order), sample_stats final_ess (each filter's
    effective sample size at its end, repeated over the draws), attrs sampling_seconds (filters and resampling),
    compile_seconds 0.0, n_particles and interrupted (0/1: a KeyboardInterrupt stopped the filters, whose draws
    then hold the readings of the finished steps only; a warning says so)."""
    import time
    import warnings

    start = time.perf_counter()
    tm = map_tags(log, sensor, settings, seed=seed, replicas=chains, progress=progress)
    n_tags, n = len(tm.tag_ids), settings.n_particles
    rng = np.random.default_rng([seed, 1])
    flat = pf.resample_draws(rng, tm.particles.reshape(-1, n, 2), tm.log_weights.reshape(-1, n), draws)
    xy = flat.reshape(chains, n_tags, draws, 2).transpose(0, 2, 1, 3)
    seconds = time.perf_counter() - start
    if tm.interrupted:
        warnings.warn(f"rfid pf: interrupted after {tm.n_steps_done} of {tm.n_steps} filter steps; the draws are "
                      "of the partly filtered posterior (attrs interrupted = 1)", RuntimeWarning, stacklevel=2)
    ess = np.stack([pf.effective_sample_size(w) for w in tm.log_weights])  # (chain, tag)
    return Draws({"tag_x": xy[..., 0], "tag_y": xy[..., 1]},
                 {"final_ess": np.broadcast_to(ess[:, None, :], xy.shape[:3])},
                 {"sampling_seconds": float(seconds), "compile_seconds": 0.0, "n_particles": n,
                  "interrupted": int(tm.interrupted)})


def tag_spreads(tag_map: TagMap) -> np.ndarray:
    """Per mapped tag, sqrt(trace(Sigma) / 2) (m) of its posterior covariance (first replica)."""
    _, cov = pf.weighted_mean_cov(tag_map.particles[0], tag_map.log_weights[0])
    return np.sqrt(np.trace(cov, axis1=1, axis2=2) / 2)


def tag_errors(tag_map: TagMap, log: RFIDLog) -> np.ndarray:
    """Euclidean error (m) of each mapped tag's posterior mean against the log's true tags."""
    if not log.has_true_tags:
        raise ValueError("tags: the log has no true tag locations (no P_tags.csv) to measure errors against")
    truth = log.world.tags.set_index("tag").loc[tag_map.tag_ids, ["x", "y"]].to_numpy(float)
    return np.linalg.norm(tag_map.mean - truth, axis=1)


def nuts_inputs(log: RFIDLog, tag_ids, box_low, box_high, negative: bool = False) -> dict:
    """The arguments of ``models.rfid.tag_locations_model`` for ``log``: one row per detection of a tag in
    ``tag_ids`` (and, with ``negative``, one row per cycle, antenna and tag not detected)."""
    import jax.numpy as jnp

    d = detections(log, tag_ids)
    ant = log.antenna_poses()
    cyc, a, g, s, det = d.cycle, d.antenna, d.tag, d.log_rssi, np.ones(len(d.cycle), bool)
    if negative:
        n_cycles, n_ant = ant.shape[:2]
        hit = np.zeros((n_cycles, n_ant, len(tag_ids)), bool)
        hit[d.cycle, d.antenna, d.tag] = True
        nc, na, ng = np.nonzero(~hit)
        cyc, a, g = np.r_[cyc, nc], np.r_[a, na], np.r_[g, ng]
        s, det = np.r_[s, np.zeros(len(nc))], np.r_[det, np.zeros(len(nc), bool)]
    return {"antenna": jnp.asarray(ant[cyc, a]), "tag_index": jnp.asarray(g), "log_rssi": jnp.asarray(s),
            "detected": jnp.asarray(det), "box_low": jnp.asarray(box_low), "box_high": jnp.asarray(box_high)}


@runs_in_x64
def nuts_tag_locations(log: RFIDLog, sensor: sensor_models.SensorModel, tag_ids, box_low, box_high, *,
                       negative=False, chains=4, draws=1000, warmup=500, seed=0, progress=False,
                       chain_method="sequential") -> Draws:
    """NUTS over all tag locations at once (the numpyro twin), run by ``inference.runner.run_kernel``; returns
    ``Draws``: posterior tag_x, tag_y of (chain, draw, G), az.from_numpyro's sample stats, attrs
    sampling_seconds (warm-up and draws) and compile_seconds."""
    import jax.numpy as jnp
    from numpyro.infer import NUTS

    kwargs = nuts_inputs(log, tag_ids, box_low, box_high, negative)
    kernel = NUTS(sensor_models.tag_locations_model, target_accept_prob=0.85)
    # start every chain near the centroid of the tag's detection cones, jittered by 0.3 m per chain
    centre = cone_centroids(log, tag_ids)
    rng = np.random.default_rng(seed)
    init = centre[None] + 0.3 * rng.standard_normal((chains,) + centre.shape)
    lo, hi = np.asarray(box_low), np.asarray(box_high)
    frac = np.clip((init - lo) / (hi - lo), 0.02, 0.98)
    z = np.log(frac) - np.log1p(-frac)  # the unconstrained (logit) coordinates of the uniform priors
    init_params = {"tag_x": jnp.asarray(z[..., 0]), "tag_y": jnp.asarray(z[..., 1])}
    if sensor.tag_gain_sd > 0:
        init_params["tag_gain"] = jnp.zeros(z.shape[:-1])
    return runner.run_kernel(kernel, chains=chains, draws=draws, warmup=warmup, seed=seed,
                             model_kwargs={"sensor": sensor, **kwargs}, init_params=init_params,
                             progress=progress, chain_method=chain_method, desc=f"NUTS tag locations ({chains} chains)")


def cone_centroids(log: RFIDLog, tag_ids, ahead: float = 1.0) -> np.ndarray:
    """A crude location per tag: the mean over its detections of the point ``ahead`` metres in front of the
    detecting antenna (G, 2)."""
    d = detections(log, tag_ids)
    ant = log.antenna_poses()[d.cycle, d.antenna]
    pts = ant[:, :2] + ahead * np.stack([np.cos(ant[:, 2]), np.sin(ant[:, 2])], axis=1)
    counts = np.bincount(d.tag, minlength=len(tag_ids))
    sums = np.stack([np.bincount(d.tag, pts[:, j], minlength=len(tag_ids)) for j in range(2)], axis=1)
    return sums / np.maximum(counts, 1)[:, None]


# -------------------------------------------------------------------------------------------- bootstrapping
class BootstrapRecord(NamedTuple):
    iteration: int
    kind: str
    mean_error_m: float
    median_error_m: float
    kl_detection: float
    kl_rssi: float
    log_evidence: float  # sum over tags of log p(z_g | the iteration's model), the filters' estimates
    tag_gain_sd: float  # tau of the iteration's model (0: no tag gains)
    selected: bool = False  # the iteration whose model and map ``bootstrap`` returns


@runs_in_x64
def bootstrap(log: RFIDLog, kind: str = "combined", iterations: int = 25,
              settings: MappingSettings = MappingSettings(), reference: sensor_models.SensorModel | None = None,
              grid: sensor_models.Grid = sensor_models.DEFAULT_GRID, seed: int = 0, progress: bool = False,
              tag_gain_sd: float = 0.0):
    """Sec. 3.2.2: start from the plain cone model, then alternate (a) mapping the tags with the current model
    (its ``kind`` component) and (b) learning a new model from the estimated tag locations. Returns the model
    and tag map of the iteration with the highest log-evidence sum_g log p(z_g | model) (the tag filters'
    estimates, tag locations integrated out over their prior boxes), and one ``BootstrapRecord`` per iteration
    (iteration 0 = the cone model; ``selected`` marks the returned one), with the tag error and the symmetric KL
    divergence to ``reference`` (default: the semi-autonomously learned model). Needs no true tags: for a log
    without them (``RFIDLog.has_true_tags`` False) and no ``reference`` the errors and divergences are NaN.

    Why select: the alternation is hard EM (point estimates of the tags), which need not increase the evidence,
    and its map can drift. On the alternative corridors of ``scripts/quality_rfid.py`` (seeds 0, 1, 2; 25
    iterations with tag gains, 500 particles) the evidence peaks at iterations 3, 16 and 6, where the tags are
    0.19, 0.23 and 0.14 m off, against 0.15, 0.26 and 0.17 m after iteration 25; on the office log (500
    particles) it rises almost to the end (iteration 24: 0.29 m; 0.28 m at 25). The evidence is that of the data
    the model was learned from, so it guards against the drift; it does not pick the most accurate iteration.

    ``tag_gain_sd`` tau > 0 (not in the thesis; kinds combined and rssi, init "readings"): the learned models
    carry tag gains (``SensorModel.tag_log_likelihood``): step (b) takes each tag's posterior mean gain at its
    estimate off its readings before counting, and re-estimates tau by EM, tau^2 = mean_g(E[o_g]^2 + Var[o_g]);
    tau is the starting value. The cone model maps without gains (its RSSI part is a crude decay whose level a
    gain would absorb). A KeyboardInterrupt in an iteration's filters ends the bootstrap there, with a warning:
    the returned map is that iteration's partly filtered one (``TagMap.interrupted``), the model the one it
    mapped with, and its record the last (selected)."""
    import warnings

    from tqdm.auto import tqdm

    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations!r}")
    check_tag_gain_sd(tag_gain_sd, settings.init)
    if tag_gain_sd > 0 and kind == "detection":
        raise ValueError("tag_gain_sd: kind 'detection' has no RSSI for a tag gain to shift; use 0")
    if reference is None and log.has_true_tags:
        reference = semi_autonomous_model([log], grid)
    sensor = sensor_models.cone_model(grid, log.log_rssi(), kind=kind)
    tau = float(tag_gain_sd)
    records, best = [], None
    for it in tqdm(range(iterations + 1), disable=not progress, desc=f"bootstrap {kind}", leave=False):
        tm = map_tags(log, sensor.with_kind(kind), settings, seed=seed + it)
        err = tag_errors(tm, log) if log.has_true_tags else np.array([np.nan])
        kl = (sensor_models.symmetric_kl(sensor, reference) if reference is not None
              else {"detection": np.nan, "rssi": np.nan})
        evidence = float(tm.log_evidence[0].sum())
        records.append(BootstrapRecord(it, kind, float(err.mean()), float(np.median(err)), kl["detection"],
                                       kl["rssi"], evidence, sensor.tag_gain_sd))
        if tm.interrupted:
            warnings.warn(f"rfid bootstrap ({kind}): interrupted in iteration {it} after {tm.n_steps_done} of "
                          f"{tm.n_steps} filter steps; stopping with that iteration's model and partly filtered map",
                          RuntimeWarning, stacklevel=2)
            best = (evidence, it, sensor, tm)
            break
        if best is None or evidence > best[0]:
            best = (evidence, it, sensor, tm)
        if it == iterations:
            break
        d = detections(log, tm.tag_ids)
        log_rssi = d.log_rssi
        if tau > 0:  # (b) with tag gains: the readings without their tag's gain, and the EM update of tau
            gain, gain_sd = tag_gains(log, replace(sensor.with_kind(kind), tag_gain_sd=tau), tm.tag_ids,
                                      tm.mean, settings.outlier)
            log_rssi = log_rssi - gain[d.tag]
            tau = float(np.sqrt(np.mean(gain**2 + gain_sd**2)))
        counts = sensor_models.count_events(grid, log.antenna_poses(), tm.mean, d.cycle, d.antenna, d.tag, log_rssi)
        sensor = sensor_models.learn(grid, counts, kind=kind, tag_gain_sd=tau)
    _, chosen, sensor, tm = best
    records[chosen] = records[chosen]._replace(selected=True)
    return sensor, tm, records


# ------------------------------------------------------------------------------------ Monte Carlo localization
DEFAULT_OUTLIER = 0.1  # eps of the robust grid likelihood in MCL (see ``Localization``)
DEFAULT_POSE_NOISE = (0.2, 0.2, 0.1)  # sd of the pose roughening per cycle: x, y (m), theta (rad)


class GridObservation:
    """The grid sensor model as the observation of MCL: per particle, the summed log-likelihood of the cycle's
    detections at Delta(antenna pose, l_g), robust with ``outlier`` = eps (``SensorModel.robust_log_likelihood``:
    (1 - eps) p(z | Delta) + eps p_out(z); eps = 0 is the plain Eq. 3.3). ``tag_gain`` (G,), for a sensor model
    with tag gains: each tag's gain (its tag map's, ``TagMap.gain``), which shifts its readings' log-RSSI mean."""

    def __init__(self, sensor: sensor_models.SensorModel, tag_xy: np.ndarray, outlier: float = DEFAULT_OUTLIER,
                 tag_gain: np.ndarray | None = None):
        if not (isinstance(outlier, (int, float)) and 0.0 <= outlier < 1.0):
            raise ValueError(f"outlier must be a number in [0, 1), got {outlier!r}")
        self.sensor, self.tag_xy, self.outlier = sensor, np.asarray(tag_xy, float), float(outlier)
        self.tag_gain = np.zeros(len(self.tag_xy)) if tag_gain is None else np.asarray(tag_gain, float)
        if self.tag_gain.shape != (len(self.tag_xy),):
            raise ValueError(f"tag_gain: needs one gain per tag ({len(self.tag_xy)}), got shape {self.tag_gain.shape}")

    def __call__(self, antenna_pose: np.ndarray, tags: np.ndarray, log_rssi: np.ndarray) -> np.ndarray:
        """Summed log-likelihood (N,) of K detections (``tags``, ``log_rssi``: (K,)) at the detecting antennas'
        poses (N, K, 3) of N particles."""
        # work on (K, N) arrays (N innermost): numpy is slow on arrays whose innermost axis has only K entries
        a = np.moveaxis(antenna_pose, 0, -1)  # (K, 3, N); a view of ``_antenna_poses``' memory, no copy
        xy = self.tag_xy[tags]
        dx, dy = xy[:, 0, None] - a[:, 0], xy[:, 1, None] - a[:, 1]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        rel = np.stack([c * dx + s * dy, c * dy - s * dx], axis=-1)  # Delta of Eq. (3.2), as relative_position
        ll = self.sensor.robust_log_likelihood(rel, log_rssi[:, None], self.outlier, self.tag_gain[tags, None])
        return ll[0] if len(ll) == 1 else ll.sum(0)

    def from_cart(self, cart: np.ndarray, cos_sin: tuple, offsets: np.ndarray, tags: np.ndarray,
                  log_rssi: np.ndarray) -> np.ndarray:
        """``self(_antenna_poses(cart, offsets), tags, log_rssi)`` up to rounding, from the carts' poses (N, >= 3)
        and the cosine and sine of their headings: Delta of Eq. (3.2) at antenna pose (p + R(th) o, th + dth) is
        R(-dth) [R(-th) (l - p) - o], so no trigonometry per particle and antenna is needed."""
        c, s = cos_sin
        xy = self.tag_xy[tags]
        dx, dy = xy[:, 0, None] - cart[:, 0], xy[:, 1, None] - cart[:, 1]  # (K, N)
        u = c * dx + s * dy - offsets[:, 0, None]
        v = c * dy - s * dx - offsets[:, 1, None]
        cd, sd = np.cos(offsets[:, 2, None]), np.sin(offsets[:, 2, None])
        rel = np.stack([cd * u + sd * v, cd * v - sd * u], axis=-1)
        ll = self.sensor.robust_log_likelihood(rel, log_rssi[:, None], self.outlier, self.tag_gain[tags, None])
        return ll[0] if len(ll) == 1 else ll.sum(0)


class Localization(pf.StateSpaceModel):
    """MCL (Sec. 3.4, Eq. 3.11) with 7-D particles s = (x, y, theta, v_x, v_y, v_theta, m) (Eq. 3.12).

    Transition: m' ~ p(m' | m); where m changed, new velocities from the state's Gaussians (Eqs. 3.13-3.15),
    else the old ones; the pose moves by the velocities for one cycle, then is roughened by N(0, diag(
    ``pose_noise``)^2). Observation: ``observation(antenna_poses (N, K, 3), tags (K,), log_rssi (K,))``, the
    summed log-likelihood of the cycle's K detections (``GridObservation``, ``GPObservation``), or, where the
    observation has one, ``from_cart`` (the same from the carts' poses, ``GridObservation``); particles in
    occupied cells (or outside the map) get ``log_occupied`` (weight close to zero). Initial law: Gaussian
    around ``start`` (pose tracking).

    Two deviations from the thesis, both measured on the simulated supermarket (issue 5: 7 test logs, 2,500
    particles, combined grid model, tags mapped from the training logs; mean best-particle error 10.4 m with the
    thesis' settings, 2.9 m with 0.1 m roughening alone, 4.0 m with the robust likelihood alone (1,000
    particles), 0.58 m with both, 0.52 m when the tags are also mapped robustly, see ``MappingSettings``):

    - ``pose_noise`` (default ``DEFAULT_POSE_NOISE``; zero gives the thesis' deterministic pose update): without
      it, resampled copies of a particle stay identical until one of them switches motion state, and a particle
      keeps its sampled velocities for a whole motion state (tens of seconds along an aisle), so the cloud
      collapses onto a few trajectories that cannot follow the cart's varying speed, steering and lateral drift
      ("roughening", Gordon et al. 1993). Swept 0.02-0.3 m: 0.2 m (and 0.1 rad) per cycle tracked 7/7 logs.
    - the grid observation is robust (``GridObservation``'s ``outlier`` = 0.1): one detection at a relative
      position the learned grid deems (nearly) impossible (p ~ 1e-4 behind the antenna, an RSSI many sds off),
      e.g. a tag read through a shelf or a tag mapped metres off, no longer wipes out the particles near the
      true pose.
    """

    def __init__(self, observation, motion: sensor_models.MotionModel, antennas: np.ndarray, world, det: Detections,
                 n_cycles: int, start: np.ndarray, start_sd=(0.3, 0.3, 0.15), log_occupied: float = -20.0,
                 pose_noise=DEFAULT_POSE_NOISE):
        self.obs, self.motion, self.antennas, self.world = observation, motion, np.asarray(antennas, float), world
        self.det, self.n_steps, self.start = det, n_cycles, np.asarray(start, float)
        self.start_sd, self.log_occupied = np.asarray(start_sd, float), log_occupied
        self.pose_noise = np.broadcast_to(np.asarray(pose_noise, float), (3,)).copy()
        if np.any(self.pose_noise < 0) or not np.all(np.isfinite(self.pose_noise)):
            raise ValueError(f"pose_noise must be three finite sds >= 0, got {pose_noise!r}")
        order = np.argsort(det.cycle, kind="stable")
        cyc = det.cycle[order]
        rows = [order[a:b] for a, b in zip(np.searchsorted(cyc, np.arange(n_cycles)),
                                           np.searchsorted(cyc, np.arange(n_cycles), side="right"))]
        # per cycle: (antenna offsets (K, 3), tag indices (K,), log-RSSI (K,)) of its detections, or None
        self._cycles = [(self.antennas[det.antenna[r]], det.tag[r], det.log_rssi[r]) if len(r) else None
                        for r in rows]
        # [m', m] for m' < 6: the new state is the number of these below a uniform (at most 6, as cum rises)
        self._cum_t = np.ascontiguousarray(np.cumsum(motion.transition, axis=1).T[:-1])
        # log-weight of the occupancy per map cell, padded with one occupied cell all round (outside = occupied)
        occ = np.pad(world.occupancy, 1, constant_values=True)
        self._occ_log = np.where(occ, float(log_occupied), 0.0).ravel()
        self._occ_shape = occ.shape
        self._trig = None  # (theta, cos theta, sin theta) of the last headings seen (``_cos_sin``)

    def initial(self, rng, n):
        x = np.empty((1, n, 7))
        x[0, :, :3] = self.start + self.start_sd * rng.standard_normal((n, 3))
        x[0, :, 2] = wrap_angle(x[0, :, 2])
        m = rng.integers(0, 7, n)
        x[0, :, 3:6] = self.motion.velocity_mean[m] + self.motion.velocity_sd[m] * rng.standard_normal((n, 3))
        x[0, :, 6] = m
        return x

    def transition(self, rng, t, x):
        s, out = x[0], x.copy()  # one copy keeps the old velocities (numpy is slow on (N, 3) column blocks)
        o = out[0]
        m = s[:, 6].astype(np.intp)
        new = (np.take(self._cum_t, m, axis=1) < rng.random((len(m), 1))[:, 0]).sum(0)
        changed = np.flatnonzero(new != m)
        k = new[changed]
        o[changed, 3:6] = self.motion.velocity_mean[k] + self.motion.velocity_sd[k] * rng.standard_normal((len(k), 3))
        o[:, 6] = new
        dt, th = self.motion.dt, s[:, 2]
        c, sn = self._cos_sin(th)
        vx, vy = o[:, 3], o[:, 4]
        o[:, 0] = s[:, 0] + dt * (c * vx - sn * vy)
        o[:, 1] = s[:, 1] + dt * (sn * vx + c * vy)
        o[:, 2] = th + dt * o[:, 5]
        if np.any(self.pose_noise > 0):
            z = rng.standard_normal((len(m), 3))
            for j, sd in enumerate(self.pose_noise):  # column by column: numpy is slow on (N, 3) broadcasts
                o[:, j] += sd * z[:, j]
        o[:, 2] = _wrap_small(o[:, 2])
        return out

    def _log_occupancy(self, x, y):
        """``log_occupied`` where ``world.occupied(x, y)``, else 0, by one lookup in the padded grid."""
        w = self.world
        rows, cols = self._occ_shape
        # truncation instead of the floor: the two differ only below zero, which the clipping maps to the border
        col = np.minimum(np.maximum(((x - w.origin[0]) / w.resolution + 1).astype(np.intp), 0), cols - 1)
        row = np.minimum(np.maximum(((y - w.origin[1]) / w.resolution + 1).astype(np.intp), 0), rows - 1)
        return np.take(self._occ_log, row * cols + col)

    def _cos_sin(self, th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cos th, sin th), reused while the headings stay those of the last call (the next step's motion update
        when no resampling came between, the summary of ``localize``)."""
        last = self._trig
        if last is None or not np.array_equal(last[0], th):
            last = self._trig = (th.copy(), np.cos(th), np.sin(th))
        return last[1], last[2]

    def log_observation(self, t, x):
        s = x[0]
        out = self._log_occupancy(s[:, 0], s[:, 1])
        cycle = self._cycles[t]
        if cycle is not None:
            offsets, tags, log_rssi = cycle
            if hasattr(self.obs, "from_cart"):  # GridObservation: no antenna poses needed
                out = out + self.obs.from_cart(s, self._cos_sin(s[:, 2]), offsets, tags, log_rssi)
            else:
                out = out + self.obs(_antenna_poses(s, offsets), tags, log_rssi)
        return out[None]


def _wrap_small(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi) (in place) for angles that lie within one turn of it, as after one motion step.

    A deliberate variant of ``spatialzoo.numeric.wrap_angle``, kept for the MCL's inner loop (every particle,
    every cycle, per antenna): in place and only the few angles outside [-pi, pi) shifted, ~8x faster (5 us
    against 41 us for 2,500 headings), and exact where ``wrap_angle`` rounds: an angle a outside the interval
    becomes a -/+ 2 pi here, (a + pi) mod 2 pi - pi there, which differ in the last bit for ~3 % of the wrapped
    angles; the inside ones are left untouched. Swapping would change the MCL's draws (resampling decisions
    follow the weights to the last bit)."""
    for out, shift in ((a >= np.pi, -2 * np.pi), (a < -np.pi, 2 * np.pi)):
        if out.any():
            a[out] += shift
    return a


def _antenna_poses(cart: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``data.rfid.antenna_poses`` of particles (N, >= 3) for antenna offsets (K, 3): (N, K, 3), angles in
    [-pi, pi) (the particles' theta already is). Stored as (K, 3, N) (one antenna at a time, N contiguous)."""
    x, y, th = cart[:, 0], cart[:, 1], cart[:, 2]
    c, s = np.cos(th), np.sin(th)
    out = np.empty((len(offsets), 3, len(cart)))
    for k, (dx, dy, dth) in enumerate(offsets):
        out[k, 0] = x + c * dx - s * dy
        out[k, 1] = y + s * dx + c * dy
        out[k, 2] = _wrap_small(th + dth)
    return out.transpose(2, 0, 1)


class LocalizationResult(NamedTuple):
    mean_pose: np.ndarray  # (T, 3) weighted mean (circular mean of theta)
    best_pose: np.ndarray  # (T, 3) highest-weight particle at each step
    seconds: float
    n_ignored: int  # readings of tags outside the map that were left out (only with unknown_tags="ignore")
    path_pose: np.ndarray | None = None  # (T, 3) ancestral path of the final most likely particle (``path``)


@runs_in_x64
def localize(log: RFIDLog, observation, tag_ids, motion: sensor_models.MotionModel, n_particles: int = 2500,
             seed: int = 0, progress: bool = False, start_sd=(0.3, 0.3, 0.15),
             unknown_tags: str = "error", pose_noise=DEFAULT_POSE_NOISE, start=None,
             path: bool = False) -> LocalizationResult:
    """Track the cart through ``log`` by MCL given a tag map (``tag_ids`` indexes the observation's tags); the
    filter starts around ``start`` (x, y, theta; default: the log's first true pose). Readings of tags not in
    the map raise ValueError, or, with ``unknown_tags="ignore"``, are left out and counted in ``n_ignored``.
    ``pose_noise``: see ``Localization``. ``path``: also the trajectory of the most likely particle at the end,
    followed back through its ancestors (the thesis' "trajectory of the most likely particle", a smoothed
    estimate; keeps 16 bytes per particle and cycle)."""
    import time

    if unknown_tags not in ("error", "ignore"):
        raise ValueError(f"unknown_tags must be 'error' or 'ignore', got {unknown_tags!r}")
    if start is None:
        if not log.has_true_poses:
            raise ValueError("start: the log has no true poses; give the start pose (x, y, theta)")
        start = log.poses[["x", "y", "theta"]].to_numpy(float)[0]
    start = np.asarray(start, float)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"start: must be three finite numbers x, y, theta, got {start!r}")
    n_ignored = 0
    if unknown_tags == "ignore":
        known = log.readings.tag.isin(set(map(str, tag_ids))).to_numpy()
        n_ignored = int((~known).sum())
        log = RFIDLog(log.readings[known].reset_index(drop=True), log.poses, log.antennas, log.world,
                      np.asarray(log.cycle)[known], log.rssi_unit)
    det = detections(log, tag_ids)
    model = Localization(observation, motion, log.antennas, log.world, det, len(log.poses), start, start_sd,
                         pose_noise=pose_noise)

    def summarize(t, x, lw):
        w = np.exp(lw[0])
        c, s = model._cos_sin(x[0, :, 2])
        xy = w @ x[0, :, :2]
        best = x[0, int(np.argmax(lw[0])), :3]
        return (xy[0], xy[1], np.arctan2(w @ s, w @ c), best[0], best[1], best[2])

    t0 = time.perf_counter()
    out = pf.run(model, n_particles, seed, summarize=summarize, progress=progress,
                 trace=(lambda x: x[..., :3].astype(np.float32)) if path else None)
    seconds = time.perf_counter() - t0
    s = np.array(out.summaries)
    ancestral = None
    if path:
        ancestral = pf.ancestral_path(out.history, [int(np.argmax(out.log_weights[0]))])[:, 0].astype(float)
    return LocalizationResult(s[:, :3], s[:, 3:], seconds, n_ignored, ancestral)


def localization_errors(result: LocalizationResult, log: RFIDLog) -> dict[str, float]:
    """Average position (m) and orientation (deg) errors of the mean and best-particle estimates (and of the
    most likely particle's ancestral path, where the result has one)."""
    truth = log.poses[["x", "y", "theta"]].to_numpy(float)[: len(result.mean_pose)]
    out = {}
    estimates = (("mean", result.mean_pose), ("best", result.best_pose))
    if result.path_pose is not None:
        estimates += (("path", result.path_pose),)
    for name, est in estimates:
        out[f"position_error_m_{name}"] = float(np.mean(np.hypot(*(est[:, :2] - truth[:, :2]).T)))
        dth = wrap_angle(est[:, 2] - truth[:, 2])
        out[f"orientation_error_deg_{name}"] = float(np.degrees(np.mean(np.abs(dth))))
    return out


class GPObservation:
    """A GP signal-strength map (``models.rfid.GPSignalMap``) as the observation of MCL."""

    def __init__(self, gp: sensor_models.GPSignalMap):
        self.gp = gp

    def __call__(self, antenna_pose: np.ndarray, tags: np.ndarray, log_rssi: np.ndarray) -> np.ndarray:
        """As ``GridObservation.__call__``: summed over the K detections (N, K, 3) -> (N,). The detections are
        padded to a power of two (copies of the last, dropped from the sum) so that the jitted predictor compiles
        once per size class rather than once per K."""
        k = len(tags)
        if k == 0:
            return np.zeros(len(antenna_pose))
        pad = (1 << (k - 1).bit_length()) - k
        ll = sensor_models.gp_log_likelihood(self.gp, np.pad(antenna_pose, ((0, 0), (0, pad), (0, 0)), "edge"),
                                             np.pad(tags, (0, pad), "edge"), np.pad(log_rssi, (0, pad), "edge"))
        return ll[:, :k].sum(1)


@runs_in_x64
def gp_maps_from_logs(logs: list[RFIDLog], tag_ids, kind: str = "pose", **kwargs) -> sensor_models.GPSignalMap:
    """Train one GP map per tag in ``tag_ids`` on the detections of ``logs`` at their (known) antenna poses;
    ``kwargs`` go to ``models.rfid.fit_gp_maps`` (subsample cap, learning steps, starting hyperparameters)."""
    poses = [[] for _ in tag_ids]
    values = [[] for _ in tag_ids]
    for log in logs:
        d = detections(log, tag_ids)
        ant = log.antenna_poses()[d.cycle, d.antenna]
        for g in range(len(tag_ids)):
            sel = d.tag == g
            poses[g].append(ant[sel])
            values[g].append(d.log_rssi[sel])
    return sensor_models.fit_gp_maps([np.concatenate(p) for p in poses], [np.concatenate(v) for v in values],
                                     kind, **kwargs)
