"""Zoo adapter for Chapter 3: mapping the RFID tags of a log from known poses (Sec. 3.3).

Samplers: ``pf`` (one particle filter per tag, Liu-West moves; chains are independent filters, draws are
resampled particles) and ``numpyro`` (NUTS over all tag locations at once, bilinear grid sensor model). Both use
the sensor model of Eq. (3.3) learned semi-autonomously (Sec. 3.2.1) from the log's true tags, or the plain cone
model. Posterior variables: tag_x, tag_y (dim tag). Extra verbs: ``spatialzoo rfid bootstrap|localize|evaluate``.
"""

import dataclasses
import time
from pathlib import Path
from typing import Mapping

import numpy as np

from spatialzoo.data import rfid as data
from spatialzoo.inference import arviz_bridge
from spatialzoo.inference import particle_filter as pf
from spatialzoo.inference import rfid as inference
from spatialzoo.models import rfid as models
from spatialzoo.zoo import RunSettings, ZooModel


@dataclasses.dataclass(frozen=True)
class RFIDConfig:
    """Hyperparameters of ``spatialzoo fit rfid`` (every key optional in the JSON config)."""

    n_particles: int = 500
    kind: str = "combined"  # combined | detection | rssi
    sensor: str = "semi_autonomous"  # semi_autonomous (from the log's true tags) | cone (plain initial model)
    negative: bool = False  # use non-detections (negative information)
    max_range: float = 4.0  # half-width (m) of the initial box around the first detection pose
    liu_west_gamma: float = 0.95


def load_config(raw: Mapping | None) -> RFIDConfig:
    raw = dict(raw or {})
    names = {f.name for f in dataclasses.fields(RFIDConfig)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise ValueError(f"config: unknown keys {unknown}; known keys {sorted(names)}")
    cfg = RFIDConfig(**raw)
    if not isinstance(cfg.n_particles, int) or isinstance(cfg.n_particles, bool) or cfg.n_particles < 2:
        raise ValueError(f"config.n_particles: must be an integer >= 2, got {cfg.n_particles!r}")
    if cfg.kind not in models.KINDS:
        raise ValueError(f"config.kind: must be one of {models.KINDS}, got {cfg.kind!r}")
    if cfg.sensor not in ("semi_autonomous", "cone"):
        raise ValueError(f"config.sensor: must be 'semi_autonomous' or 'cone', got {cfg.sensor!r}")
    if not isinstance(cfg.negative, bool):
        raise ValueError(f"config.negative: must be true or false, got {cfg.negative!r}")
    if not (isinstance(cfg.max_range, (int, float)) and 0.5 <= cfg.max_range <= 20):
        raise ValueError(f"config.max_range: must be a number of metres in [0.5, 20], got {cfg.max_range!r}")
    if not (isinstance(cfg.liu_west_gamma, (int, float)) and 1 / 3 < cfg.liu_west_gamma <= 1):
        raise ValueError(f"config.liu_west_gamma: must lie in (1/3, 1], got {cfg.liu_west_gamma!r}")
    return cfg


def load_data(path: str | None) -> data.RFIDLog:
    """The log with file prefix ``path`` (P_readings.csv, ...); None: the shipped office log."""
    return data.load_log(path)


def sensor_for(log: data.RFIDLog, cfg: RFIDConfig) -> models.SensorModel:
    if cfg.sensor == "cone":
        return models.cone_model(models.Grid(), np.log(log.readings.rssi.to_numpy()), kind=cfg.kind)
    return inference.semi_autonomous_model([log]).with_kind(cfg.kind)


def fit(sampler: str, log: data.RFIDLog, cfg: RFIDConfig, settings: RunSettings):
    sensor = sensor_for(log, cfg)
    mapping = inference.MappingSettings(cfg.n_particles, cfg.negative, cfg.max_range, cfg.liu_west_gamma)
    ids = [t for t in log.world.tags.tag if t in set(log.readings.tag)]
    ids += sorted(set(log.readings.tag) - set(ids))
    det = inference.detections(log, ids)
    box = inference.TagMapping(sensor, log.antenna_poses(), det, len(ids), 1, False, cfg.max_range)
    attrs = {"kind": cfg.kind, "sensor": cfg.sensor, "negative": int(cfg.negative)}
    if sampler == "pf":
        start = time.perf_counter()
        tm = inference.map_tags(log, sensor, mapping, seed=settings.seed, replicas=settings.chains,
                                progress=settings.progress)
        rng = np.random.default_rng([settings.seed, 1])
        flat_p = tm.particles.reshape(-1, cfg.n_particles, 2)
        flat_w = tm.log_weights.reshape(-1, cfg.n_particles)
        draws = pf.resample_draws(rng, flat_p, flat_w, settings.draws)
        draws = draws.reshape(settings.chains, len(ids), settings.draws, 2).transpose(0, 2, 1, 3)
        seconds = time.perf_counter() - start
        posterior = {"tag_x": draws[..., 0], "tag_y": draws[..., 1]}
        ess = np.stack([pf.effective_sample_size(w) for w in tm.log_weights])  # (chain, tag)
        stats = {"final_ess": np.broadcast_to(ess[:, None, :], draws.shape[:3])}
        attrs["n_particles"] = cfg.n_particles
    elif sampler == "numpyro":
        samples, nuts_stats, seconds = inference.nuts_tag_locations(
            log, sensor, ids, box.box_low, box.box_high, negative=cfg.negative, chains=settings.chains,
            draws=settings.draws, warmup=settings.warmup, seed=settings.seed, progress=settings.progress)
        posterior = {"tag_x": samples["tag_x"], "tag_y": samples["tag_y"]}
        stats = {"diverging": nuts_stats["diverging"], "n_steps": nuts_stats["n_steps"]}
    else:
        raise ValueError(f"sampler: rfid has samplers pf, numpyro, not {sampler!r}")
    attrs["sampling_seconds"] = float(seconds)
    dims = {"tag_x": ["tag"], "tag_y": ["tag"], "final_ess": ["tag"], "reading_tag": ["reading"],
            "reading_antenna": ["reading"], "reading_rssi": ["reading"]}
    return arviz_bridge.to_inference_data(
        posterior, sample_stats=stats,
        observed_data={"reading_tag": det.tag, "reading_antenna": det.antenna, "reading_rssi": np.exp(det.log_rssi)},
        dims=dims, coords={"tag": np.array(ids), "reading": np.arange(len(det.tag))}, attrs=attrs)


def tag_error_table(idatas: Mapping, log: data.RFIDLog):
    """Per sampler: mean and median error (m) of the posterior-mean tags against the true tags."""
    import pandas as pd

    truth = log.world.tags.set_index("tag")
    rows = []
    for name, idata in idatas.items():
        post = idata.posterior
        ids = [str(t) for t in post.tag.values]
        known = [t in truth.index for t in ids]
        mx = post.tag_x.mean(("chain", "draw")).values[known]
        my = post.tag_y.mean(("chain", "draw")).values[known]
        t = truth.loc[[i for i, k in zip(ids, known) if k]]
        err = np.hypot(mx - t.x.to_numpy(), my - t.y.to_numpy())
        rows.append({"sampler": name, "tags": int(len(err)), "mean_error_m": float(err.mean()),
                     "median_error_m": float(np.median(err)),
                     "wall_seconds": float(post.attrs.get("sampling_seconds", np.nan))})
    return pd.DataFrame(rows)


def describe(idatas, log, cfg) -> str:
    from spatialzoo.runner import markdown_table

    return ("Tag mapping error against the true tags (posterior means; sensor model "
            f"{cfg.sensor}, {cfg.kind}):\n\n" + markdown_table(tag_error_table(idatas, log)))


def plot(idatas, log, cfg, out_dir: Path) -> list[Path]:
    """Estimated versus true tags per sampler (Figs. 3.3-3.4), the sensor model's grids (Fig. 3.1) and its
    inverse for two RSSI levels (Fig. 3.2)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sensor = sensor_for(log, cfg)
    return [plot_tag_estimates({k: _posterior_means(v) for k, v in idatas.items()}, log, out_dir / "rfid_tags.png"),
            plot_sensor_model(sensor, out_dir / "rfid_sensor_model.png"),
            plot_inverse_sensor_model(sensor, out_dir / "rfid_inverse_sensor_model.png")]


# ------------------------------------------------------------------------------------------------------ figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _posterior_means(idata):
    post = idata.posterior
    return ([str(t) for t in post.tag.values], np.stack([post.tag_x.mean(("chain", "draw")).values,
                                                         post.tag_y.mean(("chain", "draw")).values], axis=1))


def _draw_map(ax, world):
    xmin, xmax, ymin, ymax = world.extent
    ax.imshow(world.occupancy, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="Greys", alpha=0.5)


def plot_tag_estimates(estimates: Mapping[str, tuple], log: data.RFIDLog, path: Path) -> Path:
    """True tags (black) and estimated tags (one colour per estimate) on the map, with the trajectory."""
    plt = _plt()
    xmin, xmax, ymin, ymax = log.world.extent
    fig, ax = plt.subplots(figsize=(10, max(2.5, 10 * (ymax - ymin) / (xmax - xmin) + 1.2)))
    _draw_map(ax, log.world)
    ax.plot(log.poses.x, log.poses.y, color="0.6", lw=0.6, label="trajectory")
    ax.scatter(log.world.tags.x, log.world.tags.y, s=40, facecolors="none", edgecolors="k", label="true tags")
    truth = log.world.tags.set_index("tag")
    for (name, (ids, xy)), colour in zip(estimates.items(), ("tab:green", "tab:orange", "tab:blue", "tab:red")):
        ax.scatter(xy[:, 0], xy[:, 1], s=12, color=colour, label=name)
        for t, p in zip(ids, xy):
            if t in truth.index:
                ax.plot([p[0], truth.x[t]], [p[1], truth.y[t]], color=colour, lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=7, ncols=3)
    ax.set_title("estimated versus true tag locations")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_sensor_model(sensor: models.SensorModel, path: Path) -> Path:
    """Fig. 3.1: mean and standard deviation of the log-RSSI and the detection probability per cell."""
    plt = _plt()
    g = sensor.grid
    extent = (g.u_min, g.u_max, g.v_min, g.v_max)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, values, title in zip(axes, (sensor.rssi_mean, sensor.rssi_sd, sensor.p_detect),
                                 ("mean of log-RSSI", "sd of log-RSSI", "detection probability")):
        im = ax.imshow(values.T, origin="lower", extent=extent, cmap="viridis")
        ax.plot(0, 0, "r>", ms=8)
        ax.set_title(title)
        ax.set_xlabel("forward [m]")
        fig.colorbar(im, ax=ax, shrink=0.8)
    axes[0].set_ylabel("left [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_inverse_sensor_model(sensor: models.SensorModel, path: Path, rssi_levels=(2000.0, 500.0)) -> Path:
    """Fig. 3.2: the normalized likelihood of relative tag positions given a detection at two RSSI levels."""
    plt = _plt()
    g = sensor.grid
    u = np.linspace(g.u_min, g.u_max, 141)
    v = np.linspace(g.v_min, g.v_max, 141)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rel = np.stack([uu, vv], axis=-1)
    fig, axes = plt.subplots(1, len(rssi_levels), figsize=(5 * len(rssi_levels), 4))
    for ax, level in zip(np.atleast_1d(axes), rssi_levels):
        ll = sensor.with_kind("combined").log_likelihood(rel, np.log(level), True)
        lik = np.exp(ll - ll.max())
        im = ax.imshow((lik / lik.sum()).T, origin="lower", extent=(g.u_min, g.u_max, g.v_min, g.v_max))
        ax.plot(0, 0, "r>", ms=8)
        ax.set_title(f"RSSI = log({level:g})")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


MODEL = ZooModel(
    name="rfid",
    summary="RFID tag mapping from known poses (Ch. 3): per-tag particle filters vs NUTS",
    samplers=("pf", "numpyro"),
    load_data=load_data,
    load_config=load_config,
    fit=fit,
    compare_vars=("tag_x", "tag_y"),
    plot=plot,
    demo_settings=RunSettings(chains=2, draws=200, warmup=200, seed=0, progress=False),
    describe=describe,
    add_commands=None,
)
