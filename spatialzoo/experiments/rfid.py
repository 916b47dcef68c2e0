"""Chapter 3 experiments: bootstrapping the sensor model (Fig. 3.6), negative information, localization on the
simulated supermarket (Figs. 3.7-3.8), and the chapter's figures (Figs. 3.1-3.4, 3.6-3.8).

``spatialzoo rfid bootstrap|localize|evaluate`` (``spatialzoo.zoo.rfid``) call these; so do
``scripts/bench_rfid*.py``, ``scripts/evaluate_rfid.py`` and ``notebooks/03_rfid_localization.ipynb``. Every figure
function draws on ``ax=`` (``axes=`` for several panels; new axes when None) and returns it;
``spatialzoo.figures.save`` writes it.
"""

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from spatialzoo.data import rfid as data
from spatialzoo.figures import axes_or_new, figure_of, save
from spatialzoo.inference import rfid as inference
from spatialzoo.models import rfid as models

__all__ = [
    "LOCALIZATION_MODELS",
    "MAP_OUTLIER",
    "READ_RANGE",
    "SupermarketSetup",
    "bootstrap",
    "evaluate",
    "localize",
    "localize_with_map",
    "negative_information_table",
    "plot_bootstrap",
    "plot_inverse_sensor_model",
    "plot_localization",
    "plot_sensor_model",
    "plot_tag_estimates",
    "plot_trajectory",
    "pose_noise_sd",
    "posterior_means",
    "read_bootstrap_inputs",
    "run_bootstrap",
    "run_localization",
    "write_tag_map",
]


LOCALIZATION_MODELS = ("combined", "detection", "rssi", "gp_point", "gp_pose")


MAP_OUTLIER = 0.3  # outlier weight of the robust likelihood when mapping tags (supermarket: issue 5; office)
READ_RANGE = models.READ_RANGE  # m, the default tag region (the maximum reading range), as in ``fit rfid``
# ``rfid bootstrap``'s starting sd of the tags' gains (log-power units; 0.5 = 2.2 dB; re-estimated by EM). On the
# alternative corridor (``scripts/quality_rfid.py``: per-tag gains of 2 dB, tag heights 0.4-1.6 m; 10 iterations)
# the bootstrapped tags end 0.16 / 0.23 / 0.14 m off (seeds 0 / 1 / 2) against 0.32 / 0.28 m (seeds 0 / 1)
# without. On the office log (simulated gains of sd 0.3, 28 tags, 4,100 detections; 25 iterations, init
# readings) it costs: 0.36 / 0.37 m against 0.32 / 0.34 m without (300 particles, seeds 0 / 100), though 0.29
# against 0.33 m with 500 particles (seed 0); give --tag-gain-sd 0 where tags are known to be alike.
TAG_GAIN_SD = 0.5


def run_bootstrap(log, iterations=25, n_particles=300, seed=0, kinds=models.KINDS, progress=False,
                  table=None, map_outlier=MAP_OUTLIER, max_range=READ_RANGE, init="first"):
    """Bootstrapping on ``log`` for each kind (skipped when ``table`` holds earlier results), plus the
    semi-autonomous reference errors; returns (table, reference). ``init``: the tag filters' initial law
    (``inference.rfid.MappingSettings``). A log without true tags gives NaN errors and divergences and no
    reference (``bootstrap_runs``).

    ``init`` defaults to "first", the thesis' sequential filter (Sec. 3.3), unlike ``rfid bootstrap``'s
    "readings", on purpose: this is the bootstrap of ``rfid evaluate`` (Fig. 3.6), which reproduces the thesis'
    setting, and on the office log "first" is also the better-measured one for bootstrapping (300 particles,
    (7 m, 0.3), iteration 25, seeds 0/100/200: combined 0.164/0.153/0.177 m with "first" against
    0.304/0.314/0.267 m with "readings", detection 0.284/0.291/0.308 against 0.495/0.483/0.575 m, RSSI
    0.109/0.109/0.112 against 0.109/0.110/0.110 m; the semi-autonomous reference, combined, 0.078/0.078/0.079
    against 0.071/0.072/0.073 m). "readings" is ``rfid bootstrap``'s default for a user's log because it cannot
    be stranded by a tag's first, far reading (issue 13).

    The tags are mapped, in the bootstrap and in the reference alike, (a) from an initial box of half-width
    ``max_range`` (Sec. 3.3: "bounded by the maximum reading range of the antenna"; ``MappingSettings``'
    default of 4 m is shorter than the office log's reads, up to 6.35 m, so the box of 3 of its 28 tags, first
    read 4.3-6.3 m away, misses the true location) and (b) robustly, ``MappingSettings.outlier`` =
    ``map_outlier`` (0 = the thesis' Eq. 3.3; an addition): a tag first read far away otherwise pulls its cloud
    into the lobe of a learned model. Which tag then ends metres off changes from seed to seed and iteration to
    iteration, and that one tag decided the combined curve. Office log, 300 particles, combined, init "first",
    mean tag error at iteration 25 for seeds 0/100/200: 0.642/0.378/0.365 m with (4 m, 0), 0.256/0.306/0.281 m
    with (4 m, 0.3), 0.167/0.167/0.159 m with (7 m, 0.3) (no tag > 1 m off; 0.164/0.153/0.177 m remeasured with
    the current code, above). With (7 m, 0.3), seed 0, detection ends at 0.291 m and RSSI at 0.110 m
    (semi-autonomous: 0.081/0.202/0.081 m): unlike Fig. 3.6 the combined bootstrap still
    ends behind RSSI-only: it converges more slowly from the cone model (0.53 m at iteration 0 against 0.32 m,
    still 0.14 m after 50 iterations) to a worse model (mapped by its RSSI part alone: 0.155 m; the RSSI
    bootstrap's model mapped as combined: 0.116 m; 3 seeds each)."""
    table, reference, _ = bootstrap_runs(log, iterations, n_particles, seed, kinds, progress, table, map_outlier,
                                         max_range, init)
    return table, reference


def bootstrap_runs(log, iterations=25, n_particles=300, seed=0, kinds=models.KINDS, progress=False, table=None,
                   map_outlier=MAP_OUTLIER, max_range=READ_RANGE, init="first", grid=models.DEFAULT_GRID,
                   tag_gain_sd=0.0):
    """``run_bootstrap``'s (table, reference) and, per kind bootstrapped here, its selected (sensor model, tag
    map) (Sec. 3.2.2, ``inference.rfid.bootstrap``), the models on ``grid``. ``tag_gain_sd``: the starting tau of
    the tag gains (kind "detection", which has no RSSI, always bootstraps without). The reference
    (semi-autonomous model, Sec. 3.2.1) needs the true tags: {} without them."""
    import pandas as pd

    settings = inference.MappingSettings(n_particles=n_particles, max_range=max_range, outlier=map_outlier,
                                         init=init)
    reference_model = inference.semi_autonomous_model([log], grid) if log.has_true_tags else None
    rows, reference, finals = [], {}, {}
    for kind in kinds:
        if table is None:
            sensor, tm, records = inference.bootstrap(
                log, kind, iterations, settings, reference_model, grid, seed=seed, progress=progress,
                tag_gain_sd=0.0 if kind == "detection" else tag_gain_sd)
            rows += [r._asdict() for r in records]
            finals[kind] = (sensor.with_kind(kind), tm)
            if tm.interrupted:
                break  # a Ctrl-C: keep what is done, map no further kind
        if reference_model is not None:
            tm = inference.map_tags(log, reference_model.with_kind(kind), settings, seed=seed)
            reference[kind] = float(inference.tag_errors(tm, log).mean())
    return (pd.DataFrame(rows) if table is None else table), reference, finals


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
                     outlier=inference.DEFAULT_OUTLIER, path=False):
    """Localize every test log ``repeats`` times with each sensor model; one row per (model, log, repeat).
    ``pose_noise`` and ``outlier`` (grid models only): see ``inference.rfid.Localization``; ``path``: also the
    most likely particle's ancestral path (``inference.rfid.localize``).
    Readings of tags that the training logs never detected (so the map lacks them) are left out and counted
    (column ignored_readings) unless ``unknown_tags="error"``."""
    import pandas as pd

    rows, results = [], {}
    for name in names:
        obs = setup.observation(name, outlier)
        for k, log in enumerate(setup.test):
            for rep in range(repeats):
                res = inference.localize(log, obs, setup.tag_ids, setup.motion, n_particles, seed=rep,
                                         progress=progress, unknown_tags=unknown_tags, pose_noise=pose_noise,
                                         path=path)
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


def write_tag_map(path, tag_map) -> Path:
    """A tag map file: columns id (text), x, y (posterior mean, m), spread (sqrt of the mean posterior variance
    per axis, m) and, for a map made with tag gains, gain (the tag's posterior mean gain, log-power units, as
    ``models.rfid.SensorModel.tag_log_likelihood``), one row per mapped tag; ``data.rfid.load_tag_map`` reads
    it."""
    import pandas as pd

    table = pd.DataFrame({"id": tag_map.tag_ids, "x": tag_map.mean[:, 0], "y": tag_map.mean[:, 1],
                          "spread": inference.tag_spreads(tag_map)})
    if tag_map.gain is not None:
        table["gain"] = tag_map.gain
    table.to_csv(path, index=False, float_format="%.4f")
    return Path(path)


def read_bootstrap_inputs(data_path=None, rssi_unit="linear"):
    """The log ``rfid bootstrap`` maps: poses, readings, antennas and map needed, true tags (P_tags.csv) not."""
    return data.load_log(data_path, rssi_unit=rssi_unit, require_tags=False)


def bootstrap(out, log, *, kinds=models.KINDS, iterations=25, n_particles=300, seed=0, map_outlier=MAP_OUTLIER,
              max_range=READ_RANGE, init="readings", grid=models.DEFAULT_GRID, tag_gain_sd=None, progress=True):
    """``spatialzoo rfid bootstrap``: ``bootstrap_runs`` on ``log`` (true tags optional); writes in ``out``
    bootstrap.csv (per kind and iteration: errors and divergences, NaN without true tags), bootstrap.png (Fig.
    3.6; without true tags the estimated tag map), and the result of the first of ``kinds``: tags.csv
    (``write_tag_map``) and sensor.json (``models.rfid.save_sensor``: the learned sensor model, with the motion
    model of Sec. 3.4 learned from the log's labelled poses, all ``rfid localize --tags --sensor`` needs); with
    several kinds also tags_KIND.csv and sensor_KIND.json for each. ``grid``: that of the sensor models (it
    should cover the readers' reading range). ``tag_gain_sd``: the starting tau of the tag gains
    (``inference.rfid.bootstrap``); None: ``TAG_GAIN_SD`` with init "readings", 0 with "first". Returns (table,
    reference)."""
    out = Path(out)
    if tag_gain_sd is None:
        tag_gain_sd = TAG_GAIN_SD if init == "readings" else 0.0
    inference.check_tag_gain_sd(tag_gain_sd, init, "--tag-gain-sd")
    table, reference, finals = bootstrap_runs(log, iterations, n_particles, seed, kinds, progress=progress,
                                              map_outlier=map_outlier, max_range=max_range, init=init, grid=grid,
                                              tag_gain_sd=tag_gain_sd)
    motion = models.learn_motion_model([log.poses[["x", "y", "theta", "motion_state"]].to_numpy(float)])
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "bootstrap.csv", index=False)
    names = [("", kinds[0])] + ([(f"_{k}", k) for k in kinds] if len(kinds) > 1 else [])
    for suffix, kind in names:
        sensor, tm = finals[kind]
        write_tag_map(out / f"tags{suffix}.csv", tm)
        models.save_sensor(out / f"sensor{suffix}.json", sensor, log.rssi_unit, motion,
                           note=f"rfid bootstrap, {kind}, {iterations} iterations, {n_particles} particles, seed "
                                f"{seed}, map_outlier {map_outlier}, max_range {max_range}, init {init}, "
                                f"tag_gain_sd {tag_gain_sd} (start; selected iteration "
                                f"{int(table[(table.kind == kind) & table.selected].iteration.iloc[0])})")
    if log.has_true_tags:
        save(plot_bootstrap(table, reference), out / "bootstrap.png")
    else:
        tm = finals[kinds[0]][1]
        save(plot_tag_estimates({f"bootstrapped ({kinds[0]})": (tm.tag_ids, tm.mean)}, log), out / "bootstrap.png")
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
        data.check_tags_known(log.readings, inference.mapped_tag_ids(data.concatenate_logs(train)),
                              f"the tag map of the simulated supermarket's training logs (scale {scale}, seed {seed}; --tags and --sensor "
                              "give your own)")
    setup = SupermarketSetup(scale, seed, progress=progress, train=train)
    if log is not None:
        setup.test = [log]
    table, results = run_localization(setup, (model,), particles, 1, progress=progress,
                                      unknown_tags="error" if data_path is not None else "ignore",
                                      pose_noise=roughening, outlier=outlier, path=True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "localization.csv", index=False)
    write_trajectory(out / "trajectory.csv", results[(model, 0, 0)], setup.test[0])
    save(plot_trajectory(results[(model, 0, 0)], setup.test[0]), out / "trajectory.png")
    return table


def write_trajectory(path, result, log) -> Path:
    """trajectory.csv: per cycle t (s) and the estimated pose x, y (m), theta (rad) as the weighted particle
    mean, and path_x, path_y, path_theta along the ancestral path of the final most likely particle (the
    thesis' "trajectory of the most likely particle", smoothed by its genealogy)."""
    import pandas as pd

    cols = {"t": log.poses.t.to_numpy(float)[: len(result.mean_pose)], "x": result.mean_pose[:, 0],
            "y": result.mean_pose[:, 1], "theta": result.mean_pose[:, 2]}
    if result.path_pose is not None:
        cols |= {"path_x": result.path_pose[:, 0], "path_y": result.path_pose[:, 1],
                 "path_theta": result.path_pose[:, 2]}
    pd.DataFrame(cols).to_csv(path, index=False, float_format="%.4f")
    return Path(path)


def localize_with_map(out, model, data_path, tags_path, sensor_path, *, train_path=None, rssi_unit=None,
                      start=None, particles=2500, seed=0, pose_noise=inference.DEFAULT_POSE_NOISE[0],
                      outlier=inference.DEFAULT_OUTLIER, progress=True):
    """``spatialzoo rfid localize --data --tags --sensor``: MCL (Sec. 3.4) of the log ``data_path`` (its map,
    antennas and readings; its poses only to score the result, or to start from when ``start`` is None) with
    the tag map ``tags_path`` (``data.rfid.load_tag_map``) and the sensor and motion models of ``sensor_path``
    (``models.rfid.load_sensor``, as ``rfid bootstrap`` writes them); the GP models (Sec. 3.5.3) are trained on
    the detections of ``train_path``, a log with known poses of the same tags. ``rssi_unit``: that of the log
    (default: the sensor model's; they must agree). Every input is checked before anything runs or is written.
    Writes localization.csv (with errors when the log has true poses), trajectory.csv (``write_trajectory``) and
    trajectory.png in ``out``; returns the localization table."""
    import pandas as pd

    if model not in LOCALIZATION_MODELS:
        raise ValueError(f"model: must be one of {LOCALIZATION_MODELS}, got {model!r}")
    roughening = pose_noise_sd(pose_noise)
    sensor, unit, motion = models.load_sensor(sensor_path)
    if motion is None:
        raise ValueError(f"sensor model {str(sensor_path)!r}: motion: missing; localization needs the motion model "
                         "(rfid bootstrap writes it)")
    if rssi_unit is not None and rssi_unit != unit:
        raise ValueError(f"rssi_unit: the log's readings are given as {rssi_unit!r}, but the sensor model "
                         f"{str(sensor_path)!r} was learned from {unit!r} readings")
    tags = data.load_tag_map(tags_path)
    prefix = data.log_prefix(data_path)
    log = data.load_log(prefix, rssi_unit=unit, require_tags=False, require_poses=start is None)
    data.check_tags_known(log.readings, tags.tag, f"the tag map {str(tags_path)!r} (readings of "
                                                   f"{prefix + '_readings.csv'!r})")
    tag_ids, tag_xy = tags.tag.tolist(), tags[["x", "y"]].to_numpy(float)
    if model in models.KINDS and sensor.tag_gain_sd > 0 and "gain" not in tags:
        raise ValueError(f"tags {str(tags_path)!r}: gain: missing; the sensor model {str(sensor_path)!r} has tag "
                         "gains (tag_gain_sd > 0), so its tag map must give each tag's gain (rfid bootstrap's "
                         "tags.csv does)")
    if model in models.KINDS:
        gain = tags.gain.to_numpy(float) if "gain" in tags else None
        obs = inference.GridObservation(sensor.with_kind(model), tag_xy, outlier, gain)
    else:
        if train_path is None:
            raise ValueError(f"--train: model {model!r} learns its GP maps from a log with known poses of the "
                             "mapped tags; give its prefix")
        train = data.load_log(train_path, rssi_unit=unit, require_tags=False)
        keep = train.readings.tag.isin(set(tag_ids)).to_numpy()
        train = data.RFIDLog(train.readings[keep].reset_index(drop=True), train.poses, train.antennas, train.world,
                             np.asarray(train.cycle)[keep], unit)
        obs = inference.GPObservation(inference.gp_maps_from_logs([train], tag_ids, model.split("_")[1]))
    res = inference.localize(log, obs, tag_ids, motion, particles, seed=seed, progress=progress,
                             unknown_tags="error", pose_noise=roughening, start=start, path=True)
    row = {"model": model, "duration_s": log.duration, "seconds": res.seconds, "ignored_readings": res.n_ignored}
    if log.has_true_poses:
        row |= inference.localization_errors(res, log)
    table = pd.DataFrame([row])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "localization.csv", index=False)
    write_trajectory(out / "trajectory.csv", res, log)
    world = dataclasses.replace(log.world, tags=tags[["tag", "x", "y"]])
    save(plot_trajectory(res, dataclasses.replace(log, world=world)), out / "trajectory.png")
    return table


def evaluate(out, *, iterations=25, map_particles=300, particles=2500, scale=1.0, repeats=1, test_logs=7,
             pose_noise=inference.DEFAULT_POSE_NOISE[0], outlier=inference.DEFAULT_OUTLIER, reuse_bootstrap=False,
             seed=0, progress=True) -> str:
    """Figs. 3.6 and 3.8 (``spatialzoo rfid evaluate``): bootstrapping on the office log, negative information,
    localization on the supermarket test logs. The bootstrap maps the tags with the thesis' sequential filter
    (init "first", ``run_bootstrap``'s default, not ``rfid bootstrap``'s "readings"): Fig. 3.6 reproduces the
    thesis' setting, and on the office log "first" bootstraps better (combined 0.16 against 0.30 m at iteration
    25; measurements in ``run_bootstrap``). Writes bootstrap.csv/.png, negative_information.csv,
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
                                    table=earlier, init="first")  # the thesis' filter: see the docstring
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
             f"{iterations} iterations, {map_particles} particles per tag (init first, the thesis' sequential "
             "filter)."), "",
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
    """Fig. 3.7: estimated (black; blue: the most likely particle's ancestral path, where the result has it)
    versus ground-truth (red, where the log has true poses) trajectory."""
    ax = axes_or_new(ax, figsize=(9, 6))
    draw_map(ax, log.world)
    if log.has_true_poses:
        ax.plot(log.poses.x, log.poses.y, color="tab:red", lw=1.2, label="ground truth")
    ax.plot(result.best_pose[:, 0], result.best_pose[:, 1], color="k", lw=0.8, label="estimate (best particle)")
    if result.path_pose is not None:
        ax.plot(result.path_pose[:, 0], result.path_pose[:, 1], color="tab:blue", lw=0.8,
                label="most likely particle's path")
    ax.scatter(log.world.tags.x, log.world.tags.y, s=3, color="tab:green", label="tags")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    return ax
