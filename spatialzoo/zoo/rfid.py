"""Zoo adapter for Chapter 3: mapping the RFID tags of a log from known poses (Sec. 3.3).

Samplers: ``pf`` (one particle filter per tag, Liu-West moves; chains are independent filters, draws are
resampled particles) and ``numpyro`` (NUTS over all tag locations at once, bilinear grid sensor model). Both use
the sensor model of Eq. (3.3) learned semi-autonomously (Sec. 3.2.1) from the log's true tags, or the plain cone
model. Posterior variables: tag_x, tag_y (dim tag). Extra verbs: ``spatialzoo rfid bootstrap|localize|evaluate``.
"""

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path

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
        rows.append({"sampler": name, "tags": len(err), "mean_error_m": float(err.mean()),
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




def plot_bootstrap(table, reference, path: Path) -> Path:
    """Fig. 3.6: tag error per bootstrapping iteration per model kind (semi-autonomous levels dashed) and the
    symmetric KL divergences of the detection and RSSI components to the semi-autonomous model."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    colours = {"combined": "k", "detection": "tab:blue", "rssi": "tab:red"}
    for kind, grp in table.groupby("kind", sort=False):
        agg = grp.groupby("iteration").mean_error_m.agg(["mean", "std", "count"])
        err = 2 * agg["std"].fillna(0) / np.sqrt(agg["count"])
        axes[0].errorbar(agg.index, agg["mean"], yerr=err, color=colours[kind], label=kind, capsize=2)
        if kind in reference:
            axes[0].axhline(reference[kind], color=colours[kind], ls="--", lw=0.8)
        kl = grp.groupby("iteration")[["kl_rssi", "kl_detection"]].mean()
        axes[1].plot(kl.index, kl.kl_rssi, color=colours[kind], label=kind)
        axes[2].plot(kl.index, kl.kl_detection, color=colours[kind], label=kind)
    axes[0].set_title("(a) average tag error [m] (dashed: semi-autonomous)")
    axes[1].set_title("(b) symmetric KL, RSSI model")
    axes[2].set_title("(c) symmetric KL, detection model")
    for ax in axes:
        ax.set_xlabel("bootstrapping iteration")
        ax.legend(fontsize=8)
    axes[1].set_yscale("log")
    axes[2].set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_localization(table, path: Path) -> Path:
    """Fig. 3.8: position error, orientation error and runtime per sensor model."""
    plt = _plt()
    agg = table.groupby("model", sort=False).agg(["mean", "std"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, col, title in zip(axes, ("position_error_m_best", "orientation_error_deg_best", "seconds"),
                              ("(a) position error [m]", "(b) orientation error [deg]", "(c) runtime [s]")):
        ax.bar(agg.index, agg[(col, "mean")], yerr=2 * agg[(col, "std")].fillna(0), color="0.6", capsize=3)
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def plot_trajectory(result, log: data.RFIDLog, path: Path) -> Path:
    """Fig. 3.7: estimated (black) versus ground-truth (red) trajectory."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 6))
    _draw_map(ax, log.world)
    ax.plot(log.poses.x, log.poses.y, color="tab:red", lw=1.2, label="ground truth")
    ax.plot(result.best_pose[:, 0], result.best_pose[:, 1], color="k", lw=0.8, label="estimate (best particle)")
    ax.scatter(log.world.tags.x, log.world.tags.y, s=3, color="tab:green", label="tags")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


# ------------------------------------------------------------------------------------------- chapter verbs
LOCALIZATION_MODELS = ("combined", "detection", "rssi", "gp_point", "gp_pose")


MAP_OUTLIER = 0.3  # outlier weight of the robust likelihood when mapping tags (supermarket: issue 5; office)
READ_RANGE = 7.0  # m, the simulated antennas' maximum reading range (``data.rfid.simulate_readings``)


def run_bootstrap(log, iterations=25, n_particles=300, seed=0, kinds=models.KINDS, progress=False,
                  table=None, map_outlier=MAP_OUTLIER, max_range=READ_RANGE):
    """Bootstrapping on ``log`` for each kind (skipped when ``table`` holds earlier results), plus the
    semi-autonomous reference errors; returns (table, reference).

    The tags are mapped, in the bootstrap and in the reference alike, (a) from an initial box of half-width
    ``max_range`` (Sec. 3.3: "bounded by the maximum reading range of the antenna"; ``MappingSettings``'
    default of 4 m is shorter than the office log's reads, up to 6.35 m, so the box of 3 of its 28 tags, first
    read 4.3-6.3 m away, misses the true location) and (b) robustly, ``MappingSettings.outlier`` =
    ``map_outlier`` (0 = the thesis' Eq. 3.3; an addition): a tag first read far away otherwise pulls its cloud
    into the lobe of a learned model. Which tag then ends metres off changes from seed to seed and iteration to
    iteration, and that one tag decided the combined curve. Office log, 300 particles, combined, mean tag error
    at iteration 25 for seeds 0/100/200: 0.642/0.378/0.365 m with (4 m, 0), 0.256/0.306/0.281 m with (4 m, 0.3),
    0.167/0.167/0.159 m with (7 m, 0.3) (no tag > 1 m off). With (7 m, 0.3), seed 0, detection ends at 0.291 m
    and RSSI at 0.110 m (semi-autonomous: 0.081/0.202/0.081 m): unlike Fig. 3.6 the combined bootstrap still
    ends behind RSSI-only: it converges more slowly from the cone model (0.53 m at iteration 0 against 0.32 m,
    still 0.14 m after 50 iterations) to a worse model (mapped by its RSSI part alone: 0.155 m; the RSSI
    bootstrap's model mapped as combined: 0.116 m; 3 seeds each)."""
    import pandas as pd

    settings = inference.MappingSettings(n_particles=n_particles, max_range=max_range, outlier=map_outlier)
    reference_model = inference.semi_autonomous_model([log])
    rows, reference = [], {}
    for kind in kinds:
        if table is None:
            _, _, records = inference.bootstrap(log, kind, iterations, settings, reference_model, seed=seed,
                                                progress=progress)
            rows += [r._asdict() for r in records]
        tm = inference.map_tags(log, reference_model.with_kind(kind), settings, seed=seed)
        reference[kind] = float(inference.tag_errors(tm, log).mean())
    return (pd.DataFrame(rows) if table is None else table), reference


def negative_information_table(log, n_particles=300, seed=0):
    """Tag error with and without the non-detections (semi-autonomous model) for the detection-bearing kinds."""
    import pandas as pd

    sensor = inference.semi_autonomous_model([log])
    rows = []
    for kind in ("combined", "detection"):
        for negative in (False, True):
            start = time.perf_counter()
            tm = inference.map_tags(log, sensor.with_kind(kind), inference.MappingSettings(n_particles, negative),
                                    seed=seed)
            err = inference.tag_errors(tm, log)
            rows.append({"kind": kind, "negative": negative, "mean_error_m": float(err.mean()),
                         "median_error_m": float(np.median(err)), "seconds": time.perf_counter() - start})
    return pd.DataFrame(rows)


class SupermarketSetup:
    """Everything the localization experiments share: the training and test logs, the sensor model learned
    semi-autonomously on the training logs, the tags mapped from the training logs with it (robust likelihood,
    ``map_outlier``: see ``inference.rfid.MappingSettings``), the motion model."""

    def __init__(self, scale=1.0, seed=0, n_map_particles=300, progress=False, train=None, map_outlier=MAP_OUTLIER):
        self.train = data.supermarket_logs("train", scale, seed) if train is None else train
        self.test = data.supermarket_logs("test", scale, seed)
        self.sensor = inference.semi_autonomous_model(self.train)
        start = time.perf_counter()
        tm = inference.map_tags(data.concatenate_logs(self.train), self.sensor,
                                inference.MappingSettings(n_particles=n_map_particles, outlier=map_outlier), seed=seed,
                                progress=progress)
        self.mapping_seconds = time.perf_counter() - start
        self.tag_ids, self.tag_xy = tm.tag_ids, tm.mean
        self.tag_error = inference.tag_errors(tm, self.train[0])
        self.motion = models.learn_motion_model(
            [lg.poses[["x", "y", "theta", "motion_state"]].to_numpy(float) for lg in self.train])
        self._gp = {}

    def observation(self, name, outlier=inference.DEFAULT_OUTLIER):
        """The MCL observation ``name`` (``LOCALIZATION_MODELS``); ``outlier``: eps of the robust grid models."""
        if name in models.KINDS:
            return inference.GridObservation(self.sensor.with_kind(name), self.tag_xy, outlier)
        if name not in self._gp:
            self._gp[name] = inference.gp_maps_from_logs(self.train, self.tag_ids, name.split("_")[1])
        return inference.GPObservation(self._gp[name])


def run_localization(setup, names=LOCALIZATION_MODELS, n_particles=2500, repeats=1, progress=False,
                     unknown_tags="ignore", pose_noise=inference.DEFAULT_POSE_NOISE,
                     outlier=inference.DEFAULT_OUTLIER):
    """Localize every test log ``repeats`` times with each sensor model; one row per (model, log, repeat).
    ``pose_noise`` and ``outlier`` (grid models only): see ``inference.rfid.Localization``.
    Readings of tags that the training logs never detected (so the map lacks them) are left out and counted
    (column ignored_readings) unless ``unknown_tags="error"``."""
    import pandas as pd

    rows, results = [], {}
    for name in names:
        obs = setup.observation(name, outlier)
        for k, log in enumerate(setup.test):
            for rep in range(repeats):
                res = inference.localize(log, obs, setup.tag_ids, setup.motion, n_particles, seed=rep,
                                         progress=progress, unknown_tags=unknown_tags, pose_noise=pose_noise)
                results[(name, k, rep)] = res
                rows.append({"model": name, "log": k, "repeat": rep, "duration_s": log.duration,
                             "seconds": res.seconds, "ignored_readings": res.n_ignored,
                             **inference.localization_errors(res, log)})
    return pd.DataFrame(rows), results


def _cmd_bootstrap(args, models_) -> int:
    log = data.load_log(args.data)
    kinds = models.KINDS if args.kind == "all" else (args.kind,)
    table, reference = run_bootstrap(log, args.iterations, args.particles, args.seed, kinds, progress=True,
                                     map_outlier=args.map_outlier, max_range=args.max_range)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "bootstrap.csv", index=False)
    plot_bootstrap(table, reference, args.out / "bootstrap.png")
    last = table[table.iteration == table.iteration.max()]
    print(last.to_string(index=False))
    print("semi-autonomous reference error [m]:", {k: round(v, 3) for k, v in reference.items()})
    print(f"wrote {args.out / 'bootstrap.csv'} and {args.out / 'bootstrap.png'}")
    return 0


def _cmd_localize(args, models_) -> int:
    if args.model not in LOCALIZATION_MODELS:
        raise ValueError(f"model: must be one of {LOCALIZATION_MODELS}, got {args.model!r}")
    train, log = None, None
    if args.data is not None:
        # refuse readings of tags outside the map before the expensive setup: the map holds exactly the tags
        # that the training logs read (``map_tags`` on their concatenation)
        log = data.load_log(args.data)
        train = data.supermarket_logs("train", args.scale, args.seed)
        data.check_tags_known(log.readings, inference.mapped_tag_ids(data.concatenate_logs(train)))
    setup = SupermarketSetup(args.scale, args.seed, progress=True, train=train)
    if log is not None:
        setup.test = [log]
        data.check_tags_known(log.readings, setup.tag_ids)
    table, results = run_localization(setup, (args.model,), args.particles, 1, progress=True,
                                      unknown_tags="error" if args.data is not None else "ignore",
                                      pose_noise=_pose_noise(args.pose_noise), outlier=args.outlier)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "localization.csv", index=False)
    plot_trajectory(results[(args.model, 0, 0)], setup.test[0], args.out / "trajectory.png")
    print(table.to_string(index=False))
    print(f"wrote {args.out / 'localization.csv'} and {args.out / 'trajectory.png'}")
    return 0


def _cmd_evaluate(args, models_) -> int:
    import pandas as pd

    from spatialzoo.runner import markdown_table

    args.out.mkdir(parents=True, exist_ok=True)
    office = data.load_log(None)
    earlier = None
    if args.reuse_bootstrap:
        try:
            earlier = pd.read_csv(args.out / "bootstrap.csv")
            neg = pd.read_csv(args.out / "negative_information.csv")
        except FileNotFoundError:
            raise ValueError(f"--reuse-bootstrap: no bootstrap.csv and negative_information.csv in {args.out}") from None
    boot, reference = run_bootstrap(office, args.iterations, args.map_particles, args.seed, progress=True,
                                    table=earlier)
    boot.to_csv(args.out / "bootstrap.csv", index=False)
    plot_bootstrap(boot, reference, args.out / "bootstrap.png")
    if earlier is None:
        neg = negative_information_table(office, args.map_particles, args.seed)
        neg.to_csv(args.out / "negative_information.csv", index=False)
    setup = SupermarketSetup(args.scale, args.seed, args.map_particles, progress=True)
    setup.test = setup.test[: args.test_logs]
    loc, results = run_localization(setup, LOCALIZATION_MODELS, args.particles, args.repeats, progress=True,
                                    pose_noise=_pose_noise(args.pose_noise), outlier=args.outlier)
    loc.to_csv(args.out / "localization.csv", index=False)
    plot_localization(loc, args.out / "localization.png")
    plot_trajectory(results[("combined", 0, 0)], setup.test[0], args.out / "trajectory.png")
    summary = loc.groupby("model", sort=False)[["position_error_m_best", "orientation_error_deg_best",
                                                 "position_error_m_mean", "orientation_error_deg_mean",
                                                 "seconds", "duration_s", "ignored_readings"]].sum(numeric_only=True)
    n = loc.groupby("model", sort=False).size()
    for col in summary.columns[:4]:
        summary[col] = summary[col] / n
    summary["realtime_ratio"] = summary.duration_s / summary.seconds
    summary = summary.reset_index()
    summary.to_csv(args.out / "localization_summary.csv", index=False)
    last = boot[boot.iteration == boot.iteration.max()]
    text = ["# RFID evaluation (simulated)", "",
            (f"Office log: {office.duration:.0f} s, {len(office.readings)} detections; bootstrapping "
             f"{args.iterations} iterations, {args.map_particles} particles per tag."), "",
            markdown_table(last.drop(columns=["iteration"])), "",
            "Semi-autonomous reference tag error [m]: " + ", ".join(f"{k} {v:.3f}" for k, v in reference.items()),
            "", "Negative information (semi-autonomous model):", "", markdown_table(neg), "",
            (f"Supermarket (scale {args.scale}): {len(setup.train)} training logs "
             f"({sum(lg.duration for lg in setup.train) / 60:.1f} min, "
             f"{sum(len(lg.readings) for lg in setup.train)} detections), {len(setup.test)} test logs "
             f"({sum(lg.duration for lg in setup.test) / 60:.1f} min, {sum(len(lg.readings) for lg in setup.test)} "
             f"detections); tags mapped from the training logs: mean error {setup.tag_error.mean():.3f} m in "
             f"{setup.mapping_seconds:.1f} s. MCL with {args.particles} particles, {args.repeats} repeat(s), "
             f"pose roughening {args.pose_noise} m, outlier weight {args.outlier} (grid models)."),
            "", markdown_table(summary), ""]
    (args.out / "evaluation.md").write_text("\n".join(text))
    print("\n".join(text))
    return 0


def _pose_noise(sd: float) -> tuple[float, float, float]:
    if not sd >= 0:
        raise ValueError(f"--pose-noise: must be >= 0, got {sd!r}")
    return (sd, sd, sd / 2)


def _add_mcl_arguments(parser) -> None:
    parser.add_argument("--pose-noise", type=float, default=inference.DEFAULT_POSE_NOISE[0],
                        help="roughen particle poses by this sd (m; half of it in rad) per cycle; 0 = the thesis")
    parser.add_argument("--outlier", type=float, default=inference.DEFAULT_OUTLIER,
                        help="outlier weight of the robust grid likelihood (grid models); 0 = the thesis' Eq. 3.3")


def add_commands(subparsers) -> None:
    """``spatialzoo rfid bootstrap|localize|evaluate``."""
    rfid = subparsers.add_parser("rfid", help="Chapter 3 jobs: bootstrap, localize, evaluate")
    sub = rfid.add_subparsers(dest="rfid_command", required=True)
    boot = sub.add_parser("bootstrap", help="bootstrap the sensor model on a log (Fig. 3.6)")
    boot.add_argument("--data", default=None, help="log file prefix; default: the shipped office log")
    boot.add_argument("--kind", default="all", choices=("all",) + models.KINDS)
    boot.add_argument("--iterations", type=int, default=25)
    boot.add_argument("--particles", type=int, default=300)
    boot.add_argument("--seed", type=int, default=0)
    boot.add_argument("--map-outlier", type=float, default=MAP_OUTLIER,
                      help="outlier weight of the robust likelihood when mapping the tags; 0 = the thesis' Eq. 3.3")
    boot.add_argument("--max-range", type=float, default=READ_RANGE,
                      help="half-width (m) of each tag filter's initial box around its first detection pose")
    boot.add_argument("--out", type=Path, required=True)
    boot.set_defaults(func=_cmd_bootstrap)
    loc = sub.add_parser("localize", help="MCL on the supermarket test logs (or --data) with mapped tags")
    loc.add_argument("--model", default="combined", help=f"one of {', '.join(LOCALIZATION_MODELS)}")
    loc.add_argument("--data", default=None, help="log prefix to localize instead of the first test log")
    loc.add_argument("--scale", type=float, default=0.25, help="length of the simulated supermarket logs")
    loc.add_argument("--particles", type=int, default=2500)
    loc.add_argument("--seed", type=int, default=0)
    _add_mcl_arguments(loc)
    loc.add_argument("--out", type=Path, required=True)
    loc.set_defaults(func=_cmd_localize)
    ev = sub.add_parser("evaluate", help="Figs. 3.6 and 3.8: bootstrapping and localization, CSV and plots")
    ev.add_argument("--iterations", type=int, default=25)
    ev.add_argument("--map-particles", type=int, default=300)
    ev.add_argument("--particles", type=int, default=2500)
    ev.add_argument("--scale", type=float, default=1.0, help="length of the simulated supermarket logs")
    ev.add_argument("--repeats", type=int, default=1)
    ev.add_argument("--test-logs", type=int, default=7, help="localize only the first N of the 7 test logs")
    _add_mcl_arguments(ev)
    ev.add_argument("--reuse-bootstrap", action="store_true",
                    help="take bootstrap.csv and negative_information.csv from --out instead of recomputing")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--out", type=Path, required=True)
    ev.set_defaults(func=_cmd_evaluate)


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
    add_commands=add_commands,
)
