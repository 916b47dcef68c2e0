"""Chapter 3 experiments: bootstrapping the sensor model (Fig. 3.6), negative information, localization on the
simulated supermarket (Figs. 3.7-3.8), and the chapter's figures (Figs. 3.1-3.4, 3.6-3.8).

``spatialzoo rfid bootstrap|localize|evaluate`` (``spatialzoo.zoo.rfid``) call these; so do
``scripts/bench_rfid*.py``, ``scripts/evaluate_rfid.py`` and ``notebooks/03_rfid_localization.ipynb``. Every figure
function draws on ``ax=`` (``axes=`` for several panels; new axes when None) and returns it;
``spatialzoo.figures.save`` writes it.
"""

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from spatialzoo.data import rfid as data
from spatialzoo.figures import axes_or_new, figure_of, save
from spatialzoo.inference import rfid as inference
from spatialzoo.models import rfid as models

__all__ = ["LOCALIZATION_MODELS", "MAP_OUTLIER", "READ_RANGE", "SupermarketSetup", "bootstrap", "evaluate",
           "localize", "negative_information_table", "plot_bootstrap", "plot_inverse_sensor_model",
           "plot_localization", "plot_sensor_model", "plot_tag_estimates", "plot_trajectory", "pose_noise_sd",
           "posterior_means", "run_bootstrap", "run_localization", "save"]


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


def pose_noise_sd(sd: float) -> tuple[float, float, float]:
    """The MCL pose roughening (x, y, theta) of ``--pose-noise sd``: (sd, sd, sd / 2); ValueError if sd < 0."""
    if not sd >= 0:
        raise ValueError(f"--pose-noise: must be >= 0, got {sd!r}")
    return (sd, sd, sd / 2)


def bootstrap(out, log, *, kinds=models.KINDS, iterations=25, n_particles=300, seed=0, map_outlier=MAP_OUTLIER,
              max_range=READ_RANGE, progress=True):
    """``spatialzoo rfid bootstrap``: ``run_bootstrap`` on ``log``; writes bootstrap.csv and bootstrap.png in
    ``out``; returns (table, reference)."""
    out = Path(out)
    table, reference = run_bootstrap(log, iterations, n_particles, seed, kinds, progress=progress,
                                     map_outlier=map_outlier, max_range=max_range)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "bootstrap.csv", index=False)
    save(plot_bootstrap(table, reference), out / "bootstrap.png")
    return table, reference


def localize(out, model="combined", *, data_path=None, scale=0.25, particles=2500, seed=0,
             pose_noise=inference.DEFAULT_POSE_NOISE[0], outlier=inference.DEFAULT_OUTLIER, progress=True):
    """``spatialzoo rfid localize``: MCL with sensor model ``model`` on the first supermarket test log (or the log
    ``data_path``, whose tags must all be mapped) with the tags mapped from the training logs; writes
    localization.csv and trajectory.png in ``out``; returns the table."""
    if model not in LOCALIZATION_MODELS:
        raise ValueError(f"model: must be one of {LOCALIZATION_MODELS}, got {model!r}")
    roughening = pose_noise_sd(pose_noise)
    train, log = None, None
    if data_path is not None:
        # refuse readings of tags outside the map before the expensive setup: the map holds exactly the tags
        # that the training logs read (``map_tags`` on their concatenation)
        log = data.load_log(data_path)
        train = data.supermarket_logs("train", scale, seed)
        data.check_tags_known(log.readings, inference.mapped_tag_ids(data.concatenate_logs(train)))
    setup = SupermarketSetup(scale, seed, progress=progress, train=train)
    if log is not None:
        setup.test = [log]
        data.check_tags_known(log.readings, setup.tag_ids)
    table, results = run_localization(setup, (model,), particles, 1, progress=progress,
                                      unknown_tags="error" if data_path is not None else "ignore",
                                      pose_noise=roughening, outlier=outlier)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "localization.csv", index=False)
    save(plot_trajectory(results[(model, 0, 0)], setup.test[0]), out / "trajectory.png")
    return table


def evaluate(out, *, iterations=25, map_particles=300, particles=2500, scale=1.0, repeats=1, test_logs=7,
             pose_noise=inference.DEFAULT_POSE_NOISE[0], outlier=inference.DEFAULT_OUTLIER, reuse_bootstrap=False,
             seed=0, progress=True) -> str:
    """Figs. 3.6 and 3.8 (``spatialzoo rfid evaluate``): bootstrapping on the office log, negative information,
    localization on the supermarket test logs; writes bootstrap.csv/.png, negative_information.csv,
    localization.csv/.png, localization_summary.csv, trajectory.png and evaluation.md in ``out``; returns the
    markdown. ``reuse_bootstrap`` takes bootstrap.csv and negative_information.csv from ``out``."""
    import pandas as pd

    from spatialzoo.runner import markdown_table

    roughening = pose_noise_sd(pose_noise)  # refused before any work
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    office = data.load_log(None)
    earlier = None
    if reuse_bootstrap:
        try:
            earlier = pd.read_csv(out / "bootstrap.csv")
            neg = pd.read_csv(out / "negative_information.csv")
        except FileNotFoundError:
            raise ValueError(f"--reuse-bootstrap: no bootstrap.csv and negative_information.csv in {out}") from None
    boot, reference = run_bootstrap(office, iterations, map_particles, seed, progress=progress,
                                    table=earlier)
    boot.to_csv(out / "bootstrap.csv", index=False)
    save(plot_bootstrap(boot, reference), out / "bootstrap.png")
    if earlier is None:
        neg = negative_information_table(office, map_particles, seed)
        neg.to_csv(out / "negative_information.csv", index=False)
    setup = SupermarketSetup(scale, seed, map_particles, progress=progress)
    setup.test = setup.test[: test_logs]
    loc, results = run_localization(setup, LOCALIZATION_MODELS, particles, repeats, progress=progress,
                                    pose_noise=roughening, outlier=outlier)
    loc.to_csv(out / "localization.csv", index=False)
    save(plot_localization(loc), out / "localization.png")
    save(plot_trajectory(results[("combined", 0, 0)], setup.test[0]), out / "trajectory.png")
    summary = loc.groupby("model", sort=False)[["position_error_m_best", "orientation_error_deg_best",
                                                 "position_error_m_mean", "orientation_error_deg_mean",
                                                 "seconds", "duration_s", "ignored_readings"]].sum(numeric_only=True)
    n = loc.groupby("model", sort=False).size()
    for col in summary.columns[:4]:
        summary[col] = summary[col] / n
    summary["realtime_ratio"] = summary.duration_s / summary.seconds
    summary = summary.reset_index()
    summary.to_csv(out / "localization_summary.csv", index=False)
    last = boot[boot.iteration == boot.iteration.max()]
    text = ["# RFID evaluation (simulated)", "",
            (f"Office log: {office.duration:.0f} s, {len(office.readings)} detections; bootstrapping "
             f"{iterations} iterations, {map_particles} particles per tag."), "",
            markdown_table(last.drop(columns=["iteration"])), "",
            "Semi-autonomous reference tag error [m]: " + ", ".join(f"{k} {v:.3f}" for k, v in reference.items()),
            "", "Negative information (semi-autonomous model):", "", markdown_table(neg), "",
            (f"Supermarket (scale {scale}): {len(setup.train)} training logs "
             f"({sum(lg.duration for lg in setup.train) / 60:.1f} min, "
             f"{sum(len(lg.readings) for lg in setup.train)} detections), {len(setup.test)} test logs "
             f"({sum(lg.duration for lg in setup.test) / 60:.1f} min, {sum(len(lg.readings) for lg in setup.test)} "
             f"detections); tags mapped from the training logs: mean error {setup.tag_error.mean():.3f} m in "
             f"{setup.mapping_seconds:.1f} s. MCL with {particles} particles, {repeats} repeat(s), "
             f"pose roughening {pose_noise} m, outlier weight {outlier} (grid models)."),
            "", markdown_table(summary), ""]
    (out / "evaluation.md").write_text("\n".join(text))
    return "\n".join(text)


# ------------------------------------------------------------------------------------------------------ figures
def posterior_means(idata):
    """(tag ids, (G, 2) posterior-mean tag locations) of a fit's InferenceData."""
    post = idata.posterior
    return ([str(t) for t in post.tag.values], np.stack([post.tag_x.mean(("chain", "draw")).values,
                                                         post.tag_y.mean(("chain", "draw")).values], axis=1))


def draw_map(ax, world):
    """The occupancy grid of ``world`` on ``ax``."""
    xmin, xmax, ymin, ymax = world.extent
    ax.imshow(world.occupancy, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="Greys", alpha=0.5)
    return ax


def plot_tag_estimates(estimates: Mapping[str, tuple], log: data.RFIDLog, ax=None):
    """True tags (black) and estimated tags (one colour per estimate: name -> (ids, (G, 2) xy)) on the map, with
    the trajectory (Figs. 3.3-3.4)."""
    xmin, xmax, ymin, ymax = log.world.extent
    ax = axes_or_new(ax, figsize=(10, max(2.5, 10 * (ymax - ymin) / (xmax - xmin) + 1.2)))
    draw_map(ax, log.world)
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
    return ax


def plot_sensor_model(sensor: models.SensorModel, axes=None):
    """Fig. 3.1: mean and standard deviation of the log-RSSI and the detection probability per cell (3 axes)."""
    axes = axes_or_new(axes, 3, figsize=(13, 3.6))
    fig = figure_of(axes)
    g = sensor.grid
    extent = (g.u_min, g.u_max, g.v_min, g.v_max)
    for ax, values, title in zip(axes, (sensor.rssi_mean, sensor.rssi_sd, sensor.p_detect),
                                 ("mean of log-RSSI", "sd of log-RSSI", "detection probability")):
        im = ax.imshow(values.T, origin="lower", extent=extent, cmap="viridis")
        ax.plot(0, 0, "r>", ms=8)
        ax.set_title(title)
        ax.set_xlabel("forward [m]")
        fig.colorbar(im, ax=ax, shrink=0.8)
    axes[0].set_ylabel("left [m]")
    return axes


def plot_inverse_sensor_model(sensor: models.SensorModel, axes=None, rssi_levels=(2000.0, 500.0)):
    """Fig. 3.2: the normalized likelihood of relative tag positions given a detection at each RSSI level (one
    axes per level)."""
    axes = np.atleast_1d(axes_or_new(axes, len(rssi_levels), figsize=(5 * len(rssi_levels), 4)))
    fig = figure_of(axes)
    g = sensor.grid
    u = np.linspace(g.u_min, g.u_max, 141)
    v = np.linspace(g.v_min, g.v_max, 141)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rel = np.stack([uu, vv], axis=-1)
    for ax, level in zip(axes, rssi_levels):
        ll = sensor.with_kind("combined").log_likelihood(rel, np.log(level), True)
        lik = np.exp(ll - ll.max())
        im = ax.imshow((lik / lik.sum()).T, origin="lower", extent=(g.u_min, g.u_max, g.v_min, g.v_max))
        ax.plot(0, 0, "r>", ms=8)
        ax.set_title(f"RSSI = log({level:g})")
        fig.colorbar(im, ax=ax, shrink=0.8)
    return axes


def plot_bootstrap(table, reference, axes=None):
    """Fig. 3.6: tag error per bootstrapping iteration per model kind (semi-autonomous levels dashed) and the
    symmetric KL divergences of the detection and RSSI components to the semi-autonomous model (3 axes)."""
    axes = axes_or_new(axes, 3, figsize=(14, 3.8))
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
    return axes


def plot_localization(table, axes=None):
    """Fig. 3.8: position error, orientation error and runtime per sensor model (3 axes)."""
    axes = axes_or_new(axes, 3, figsize=(13, 3.6))
    agg = table.groupby("model", sort=False).agg(["mean", "std"])
    for ax, col, title in zip(axes, ("position_error_m_best", "orientation_error_deg_best", "seconds"),
                              ("(a) position error [m]", "(b) orientation error [deg]", "(c) runtime [s]")):
        ax.bar(agg.index, agg[(col, "mean")], yerr=2 * agg[(col, "std")].fillna(0), color="0.6", capsize=3)
        ax.set_title(title)
        ax.tick_params(axis="x", rotation=30)
    return axes


def plot_trajectory(result, log: data.RFIDLog, ax=None):
    """Fig. 3.7: estimated (black) versus ground-truth (red) trajectory."""
    ax = axes_or_new(ax, figsize=(9, 6))
    draw_map(ax, log.world)
    ax.plot(log.poses.x, log.poses.y, color="tab:red", lw=1.2, label="ground truth")
    ax.plot(result.best_pose[:, 0], result.best_pose[:, 1], color="k", lw=0.8, label="estimate (best particle)")
    ax.scatter(log.world.tags.x, log.world.tags.y, s=3, color="tab:green", label="tags")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    return ax
