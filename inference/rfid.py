"""Tag mapping with one particle filter per tag (Sec. 3.3), semi-autonomous learning and bootstrapping of the
sensor model (Sec. 3.2), as state-space models for the generic filter in ``particle_filter``.
"""

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from spatialzoo.data.rfid import RFIDLog, relative_position
from spatialzoo.inference import particle_filter as pf
from spatialzoo.models import rfid as sensor_models


class Detections(NamedTuple):
    """The detections of a log as parallel arrays: cycle (pose row), antenna, tag index, log-RSSI."""

    cycle: np.ndarray
    antenna: np.ndarray
    tag: np.ndarray
    log_rssi: np.ndarray


def detections(log: RFIDLog, tag_ids) -> Detections:
    """Detections of ``log`` indexed by position in ``tag_ids``; ValueError for tags that are not listed."""
    from spatialzoo.data.rfid import check_tags_known

    check_tags_known(log.readings, tag_ids)
    index = {str(t): i for i, t in enumerate(tag_ids)}
    r = log.readings
    return Detections(np.asarray(log.cycle, int), r.antenna.to_numpy(int),
                      np.array([index[t] for t in r.tag.astype(str)], dtype=int), np.log(r.rssi.to_numpy(float)))


def semi_autonomous_model(logs: list[RFIDLog], grid: sensor_models.Grid = sensor_models.Grid(),
                          tag_xy: list[np.ndarray] | None = None, **learn_kwargs) -> sensor_models.SensorModel:
    """Sec. 3.2.1: learn the model of Eq. (3.3) from logs with known poses and the given tag locations (default:
    the true tags of each log's world)."""
    counts = None
    for k, log in enumerate(logs):
        ids = log.world.tags.tag.tolist()
        xy = log.world.tags[["x", "y"]].to_numpy(float) if tag_xy is None else np.asarray(tag_xy[k], float)
        d = detections(log, ids)
        c = sensor_models.count_events(grid, log.antenna_poses(), xy, d.cycle, d.antenna, d.tag, d.log_rssi)
        counts = c if counts is None else counts + c
    return sensor_models.learn(grid, counts, **learn_kwargs)


# ------------------------------------------------------------------------------------------------ tag mapping
class TagMapping(pf.StateSpaceModel):
    """Static 2-D states, one filter per (replica, tag): rows b = replica * G + tag (Sec. 3.3, Eq. 3.4).

    Initial law: uniform over the box of half-width ``max_range`` around the antenna position at the tag's first
    detection. Steps: the cycles with detections (with ``negative``: every cycle, and every tag not detected by
    an antenna in a cycle contributes log(1 - p(d | Delta))).
    """

    static = True

    def __init__(self, sensor, antenna_poses, det: Detections, n_tags, replicas=1, negative=False, max_range=4.0):
        self.sensor, self.ant, self.det = sensor, antenna_poses, det
        self.n_tags, self.replicas, self.negative = n_tags, replicas, negative
        first = np.full(n_tags, -1)
        order = np.argsort(det.cycle, kind="stable")
        for k in order[::-1]:
            first[det.tag[k]] = k
        if np.any(first < 0):
            raise ValueError("detections: every mapped tag needs at least one detection")
        centre = antenna_poses[det.cycle[first], det.antenna[first], :2]
        self.box_low, self.box_high = centre - max_range, centre + max_range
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
            ll = self.sensor.log_likelihood(rel, self.det.log_rssi[rows][None, :, None], True)
            if self.negative:  # replace the non-detection term of the detected (tag, antenna) pairs
                ll = ll - self.sensor.log_likelihood(rel, 0.0, False, negative=True)
            np.add.at(out, (slice(None), tags), ll)
        return out.reshape(x.shape[:2])


class TagMap(NamedTuple):
    tag_ids: list  # the mapped (detected) tags
    mean: np.ndarray  # (G, 2) posterior mean of the first replica
    particles: np.ndarray  # (R, G, N, 2)
    log_weights: np.ndarray  # (R, G, N)
    undetected: list  # tags of the world never detected (not mapped)


@dataclass(frozen=True)
class MappingSettings:
    n_particles: int = 500
    negative: bool = False
    max_range: float = 4.0
    liu_west_gamma: float = 0.95


def map_tags(log: RFIDLog, sensor: sensor_models.SensorModel, settings: MappingSettings = MappingSettings(),
             seed: int = 0, replicas: int = 1, progress: bool = False) -> TagMap:
    """Map every detected tag of ``log`` from its known poses with one particle filter per tag (Sec. 3.3)."""
    seen = set(log.readings.tag)
    ids = [t for t in log.world.tags.tag if t in seen] + sorted(seen - set(log.world.tags.tag))
    undetected = [t for t in log.world.tags.tag if t not in seen]
    d = detections(log, ids)
    model = TagMapping(sensor, log.antenna_poses(), d, len(ids), replicas, settings.negative, settings.max_range)
    out = pf.run(model, settings.n_particles, seed, liu_west_gamma=settings.liu_west_gamma, progress=progress)
    parts = out.particles.reshape(replicas, len(ids), settings.n_particles, 2)
    lw = out.log_weights.reshape(replicas, len(ids), settings.n_particles)
    mean, _ = pf.weighted_mean_cov(parts[0], lw[0])
    return TagMap(ids, mean, parts, lw, undetected)


def tag_errors(tag_map: TagMap, log: RFIDLog) -> np.ndarray:
    """Euclidean error (m) of each mapped tag's posterior mean against the log's true tags."""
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


def nuts_tag_locations(log: RFIDLog, sensor: sensor_models.SensorModel, tag_ids, box_low, box_high, *,
                       negative=False, chains=4, draws=1000, warmup=500, seed=0, progress=False,
                       chain_method="sequential"):
    """NUTS over all tag locations at once (the numpyro twin); returns (samples dict of (chain, draw, G) arrays,
    sample-stats dict, seconds of compilation, warm-up and sampling)."""
    import time

    import jax
    import jax.numpy as jnp
    from numpyro.infer import MCMC, NUTS

    kwargs = nuts_inputs(log, tag_ids, box_low, box_high, negative)
    kernel = NUTS(sensor_models.tag_locations_model, target_accept_prob=0.85)
    mcmc = MCMC(kernel, num_warmup=warmup, num_samples=draws, num_chains=chains, chain_method=chain_method,
                progress_bar=progress)
    # start every chain near the centroid of the tag's detection cones, jittered by 0.3 m per chain
    centre = cone_centroids(log, tag_ids)
    rng = np.random.default_rng(seed)
    init = centre[None] + 0.3 * rng.standard_normal((chains,) + centre.shape)
    lo, hi = np.asarray(box_low), np.asarray(box_high)
    frac = np.clip((init - lo) / (hi - lo), 0.02, 0.98)
    z = np.log(frac) - np.log1p(-frac)  # the unconstrained (logit) coordinates of the uniform priors
    init_params = {"tag_x": jnp.asarray(z[..., 0]), "tag_y": jnp.asarray(z[..., 1])}
    if chains == 1:
        init_params = {k: v[0] for k, v in init_params.items()}
    start = time.perf_counter()
    mcmc.run(jax.random.PRNGKey(seed), sensor=sensor, init_params=init_params,
             extra_fields=("diverging", "num_steps"), **kwargs)
    seconds = time.perf_counter() - start
    samples = {k: np.asarray(v) for k, v in mcmc.get_samples(group_by_chain=True).items()}
    extra = mcmc.get_extra_fields(group_by_chain=True)
    stats = {"diverging": np.asarray(extra["diverging"]), "n_steps": np.asarray(extra["num_steps"])}
    return samples, stats, seconds


def cone_centroids(log: RFIDLog, tag_ids, ahead: float = 1.0) -> np.ndarray:
    """A crude location per tag: the mean over its detections of the point ``ahead`` metres in front of the
    detecting antenna (G, 2)."""
    d = detections(log, tag_ids)
    ant = log.antenna_poses()[d.cycle, d.antenna]
    pts = ant[:, :2] + ahead * np.stack([np.cos(ant[:, 2]), np.sin(ant[:, 2])], axis=1)
    counts = np.bincount(d.tag, minlength=len(tag_ids))
    sums = np.stack([np.bincount(d.tag, pts[:, j], minlength=len(tag_ids)) for j in range(2)], axis=1)
    return sums / np.maximum(counts, 1)[:, None]
