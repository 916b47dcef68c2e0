"""Zoo adapter for Chapter 3: mapping the RFID tags of a log from known poses (Sec. 3.3).

Samplers: ``pf`` (one particle filter per tag; config ``init`` "readings", the default, draws each tag's
particles from all of its detections at once and weights them by Eq. 3.4, ``inference.rfid.ReadingsTagMapping``;
"first" is the thesis' sequential filter with Liu-West moves; chains are independent filters, draws are resampled
particles) and ``numpyro`` (NUTS over all tag locations at once, bilinear grid sensor model). Both use the sensor
model of Eq. (3.3) learned semi-autonomously (Sec. 3.2.1) from the log's true tags, or the plain cone model.
Both samplers put the same uniform prior on each tag, the box of ``inference.rfid.prior_boxes`` for the config's
``max_range`` and ``init`` (so ``compare rfid`` compares two samplers of one posterior; the numpyro twin takes
``init`` for its box only). Config keys (``models.rfid.RFIDConfig``): ``max_range`` (default ``READ_RANGE`` =
7 m, as ``rfid bootstrap``), ``map_outlier`` (the robust likelihood, pf only; ``rfid bootstrap --map-outlier``),
``rssi_unit`` (linear or dbm), ``tag_gain_sd`` (tags' gains, ``models.rfid.SensorModel.tag_log_likelihood``:
default 0.5, and 0, the thesis' model, with init first or the cone sensor; pf integrates them out, the numpyro
twin samples them). Posterior variables: tag_x, tag_y (dim tag), and the twin's tag_gain. Extra verbs: ``spatialzoo rfid bootstrap|localize|evaluate``
(the experiments live in ``spatialzoo.experiments.rfid``; this module holds config, dispatch and the fit).
"""

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from spatialzoo.data import rfid as data
from spatialzoo.experiments import rfid as experiments
from spatialzoo.figures import save
from spatialzoo.inference import rfid as inference
from spatialzoo.models import rfid as models
from spatialzoo.models.rfid import RFIDConfig, load_config
from spatialzoo.zoo import RunSettings, ZooModel, report_of


def load_data(path: str | None) -> data.RFIDLog:
    """The log with file prefix ``path`` (P_readings.csv, ...); None: the shipped office log. The CLI loads the
    data before the config, so the RSSI are checked here only for being finite numbers (read as "dbm", which
    takes any sign); ``fit`` and ``plot`` read them in the config's ``rssi_unit`` (``in_unit``)."""
    return data.load_log(path, rssi_unit="dbm")


def in_unit(log: data.RFIDLog, cfg: RFIDConfig) -> data.RFIDLog:
    """``log`` with its RSSI read in ``cfg.rssi_unit`` (linear: ValueError for a reading <= 0)."""
    import dataclasses

    return data.validate_log(dataclasses.replace(log, rssi_unit=cfg.rssi_unit))


def sensor_for(log: data.RFIDLog, cfg: RFIDConfig) -> models.SensorModel:
    """The sensor model ``cfg.sensor`` of ``log`` (its RSSI read in ``cfg.rssi_unit``: ``in_unit``)."""
    if cfg.sensor == "cone":
        if cfg.tag_gain_sd > 0:
            raise ValueError("config.tag_gain_sd: the cone model has no tag gains (its RSSI part is a crude decay "
                             "whose level a gain would absorb); set 0 or use sensor semi_autonomous")
        return models.cone_model(models.Grid(), log.log_rssi(), kind=cfg.kind)
    return inference.semi_autonomous_model([log], tag_gain_sd=cfg.tag_gain_sd).with_kind(cfg.kind)


def mapping_settings(cfg: RFIDConfig) -> inference.MappingSettings:
    """The tag filters' settings of a ``fit rfid`` config."""
    return inference.MappingSettings(cfg.n_particles, cfg.negative, cfg.max_range, cfg.liu_west_gamma,
                                     cfg.map_outlier, cfg.init)


def fit(sampler: str, log: data.RFIDLog, cfg: RFIDConfig, settings: RunSettings):
    if sampler not in MODEL.samplers:
        raise ValueError(f"sampler: rfid has samplers {', '.join(MODEL.samplers)}, not {sampler!r}")
    if sampler == "numpyro" and cfg.map_outlier > 0:
        raise ValueError("config.map_outlier: the numpyro twin targets the plain Eq. (3.3); set 0 or use "
                         "--sampler pf")
    inference.check_tag_gain_sd(cfg.tag_gain_sd, cfg.init, "config.tag_gain_sd")
    log = in_unit(log, cfg)
    sensor = sensor_for(log, cfg)
    ids = inference.mapped_tag_ids(log)
    det = inference.detections(log, ids)
    if sampler == "pf":
        result = inference.sample_pf(log, sensor, mapping_settings(cfg), chains=settings.chains,
                                     draws=settings.draws, seed=settings.seed, progress=settings.progress)
    else:
        low, high = inference.prior_boxes(log.antenna_poses(), det, len(ids), cfg.max_range, cfg.init)
        result = inference.nuts_tag_locations(
            log, sensor, ids, low, high, negative=cfg.negative, chains=settings.chains,
            draws=settings.draws, warmup=settings.warmup, seed=settings.seed, progress=settings.progress)
    dims = {"tag_x": ["tag"], "tag_y": ["tag"], "tag_gain": ["tag"], "final_ess": ["tag"], "reading_tag": ["reading"],
            "reading_antenna": ["reading"], "reading_rssi": ["reading"]}
    return result.to_inference_data(
        observed_data={"reading_tag": det.tag, "reading_antenna": det.antenna,
                       "reading_rssi": log.readings.rssi.to_numpy(float)},
        dims=dims, coords={"tag": np.array(ids), "reading": np.arange(len(det.tag))},
        attrs={"kind": cfg.kind, "sensor": cfg.sensor, "negative": int(cfg.negative), "rssi_unit": cfg.rssi_unit})


def tag_error_table(idatas: Mapping, log: data.RFIDLog):
    """Per sampler: mean and median error (m) of the posterior-mean tags against the true tags."""
    import pandas as pd

    truth = log.world.tags.set_index("tag")
    rows = []
    for name, idata in idatas.items():
        ids, xy = experiments.posterior_means(idata)
        known = [t in truth.index for t in ids]
        t = truth.loc[[i for i, k in zip(ids, known) if k]]
        err = np.hypot(xy[known, 0] - t.x.to_numpy(), xy[known, 1] - t.y.to_numpy())
        rows.append({"sampler": name, "tags": len(err), "mean_error_m": float(err.mean()),
                     "median_error_m": float(np.median(err)),
                     "wall_seconds": float(idata.posterior.attrs.get("sampling_seconds", np.nan))})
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
    sensor = sensor_for(in_unit(log, cfg), cfg)
    estimates = {k: experiments.posterior_means(v) for k, v in idatas.items()}
    return [save(experiments.plot_tag_estimates(estimates, log), out_dir / "rfid_tags.png"),
            save(experiments.plot_sensor_model(sensor), out_dir / "rfid_sensor_model.png"),
            save(experiments.plot_inverse_sensor_model(sensor), out_dir / "rfid_inverse_sensor_model.png")]


# ------------------------------------------------------------------------------------------- chapter verbs
def _cmd_bootstrap(args, models_) -> int:
    grid = _grid(args.grid)
    log = experiments.read_bootstrap_inputs(args.data, args.rssi_unit)
    kinds = models.KINDS if args.kind == "all" else (args.kind,)
    table, reference = experiments.bootstrap(args.out, log, kinds=kinds, iterations=args.iterations,
                                             n_particles=args.particles, seed=args.seed,
                                             map_outlier=args.map_outlier, max_range=args.max_range,
                                             init=args.init, grid=grid, tag_gain_sd=args.tag_gain_sd)
    last = table[table.selected]
    if log.has_true_tags:
        print("selected iterations (highest log-evidence):")
        print(last.to_string(index=False))
        print("semi-autonomous reference error [m]:", {k: round(v, 3) for k, v in reference.items()})
    else:
        print(f"no true tags (no {data.log_prefix(args.data)}_tags.csv): {len(last)} kind(s) bootstrapped, "
              "errors not measured")
    extra = ", tags_KIND.csv, sensor_KIND.json" if len(kinds) > 1 else ""
    print(f"wrote {args.out / 'bootstrap.csv'}, {args.out / 'bootstrap.png'}, {args.out / 'tags.csv'} and "
          f"{args.out / 'sensor.json'} ({kinds[0]}{extra})")
    return 0


def _grid(extent) -> models.Grid:
    """The sensor grid of ``--grid U_MIN U_MAX V_MIN V_MAX`` (m, 0.25 m cells); ValueError for an empty one."""
    u_min, u_max, v_min, v_max = extent
    if not (u_min < 0 < u_max and v_min < 0 < v_max and min(u_max - u_min, v_max - v_min) >= 0.5):
        raise ValueError(f"--grid: needs U_MIN < 0 < U_MAX and V_MIN < 0 < V_MAX, at least 0.5 m each way, got "
                         f"{list(extent)}")
    return models.Grid(u_min, u_max, v_min, v_max)


def _cmd_localize(args, models_) -> int:
    if (args.tags is None) != (args.sensor is None):
        raise ValueError("--tags and --sensor: give both (a tag map and a sensor model, e.g. from rfid bootstrap) "
                         "or neither (the simulated supermarket)")
    if args.tags is not None:
        if args.data is None:
            raise ValueError("--data: give the log to localize with --tags and --sensor")
        table = experiments.localize_with_map(
            args.out, args.model, args.data, args.tags, args.sensor, train_path=args.train,
            rssi_unit=args.rssi_unit, start=args.start, particles=args.particles, seed=args.seed,
            pose_noise=args.pose_noise, outlier=args.outlier)
    else:
        for flag in ("train", "rssi_unit", "start"):
            if getattr(args, flag) is not None:
                raise ValueError(f"--{flag.replace('_', '-')}: only with --tags and --sensor")
        table = experiments.localize(args.out, args.model, data_path=args.data, scale=args.scale,
                                     particles=args.particles, seed=args.seed, pose_noise=args.pose_noise,
                                     outlier=args.outlier)
    print(table.to_string(index=False))
    print(f"wrote {args.out / 'localization.csv'}, {args.out / 'trajectory.csv'} and {args.out / 'trajectory.png'}")
    return 0


def _cmd_evaluate(args, models_) -> int:
    text = experiments.evaluate(args.out, iterations=args.iterations, map_particles=args.map_particles,
                                particles=args.particles, scale=args.scale, repeats=args.repeats,
                                test_logs=args.test_logs, pose_noise=args.pose_noise, outlier=args.outlier,
                                reuse_bootstrap=args.reuse_bootstrap, seed=args.seed)
    print(text)
    return 0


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
    boot.add_argument("--data", default=None,
                      help="log file prefix (P_readings.csv, P_poses.csv, P_antennas.csv, P_map.npz; P_tags.csv, the "
                           "true tags, optional: with it the errors and the semi-autonomous reference are reported); "
                           "default: the shipped office log")
    boot.add_argument("--rssi-unit", default="linear", choices=data.RSSI_UNITS,
                      help="unit of readings.rssi: linear (received power, positive) or dbm")
    boot.add_argument("--init", default="readings", choices=models.INITS,
                      help="tag filters' initial law: readings (all of a tag's detections; cannot be stranded by "
                           "an early far reading) or first (the thesis: box around the first detection; rfid "
                           "evaluate's, which bootstraps the office log better)")
    boot.add_argument("--kind", default="all", choices=("all",) + models.KINDS)
    boot.add_argument("--iterations", type=int, default=25)
    boot.add_argument("--particles", type=int, default=300)
    boot.add_argument("--seed", type=int, default=0)
    boot.add_argument("--map-outlier", type=float, default=experiments.MAP_OUTLIER,
                      help="outlier weight of the robust likelihood when mapping the tags; 0 = the thesis' Eq. 3.3")
    boot.add_argument("--max-range", type=float, default=experiments.READ_RANGE,
                      help="half-width (m) of each tag's region around the antennas that read it (init first: "
                           "around its first detection): the readers' maximum reading range; default "
                           f"{experiments.READ_RANGE:g} m, as fit rfid's max_range (UHF at full power; less for "
                           "near-field readers)")
    g = models.DEFAULT_GRID
    boot.add_argument("--grid", type=float, nargs=4, default=(g.u_min, g.u_max, g.v_min, g.v_max),
                      metavar=("U_MIN", "U_MAX", "V_MIN", "V_MAX"),
                      help="extent (m) of the sensor model's grid around the antenna, u forwards, v to the left "
                           f"(0.25 m cells); default {g.u_min:g} {g.u_max:g} {g.v_min:g} {g.v_max:g} (Fig. 3.1); "
                           "it should cover the reading range")
    boot.add_argument("--tag-gain-sd", type=float, default=None,
                      help="starting sd of the tags' gains (natural-log power units; 0.23 per dB), re-estimated "
                           "each iteration; 0 = the thesis' model without tag gains; default "
                           f"{experiments.TAG_GAIN_SD:g} with --init readings, 0 with --init first (its sequential "
                           "filter has no tag gains)")
    boot.add_argument("--out", type=Path, required=True)
    boot.set_defaults(func=_cmd_bootstrap)
    loc = sub.add_parser("localize", help="MCL of a log (--data) with a tag map and sensor model (--tags, "
                                          "--sensor), or of the simulated supermarket's test logs")
    loc.add_argument("--model", default="combined", help=f"one of {', '.join(experiments.LOCALIZATION_MODELS)}")
    loc.add_argument("--data", default=None, help="log prefix to localize instead of the first test log (with "
                                                  "--tags: P_readings.csv, P_antennas.csv, P_map.npz; P_poses.csv "
                                                  "optional with --start, and used for errors when present)")
    loc.add_argument("--tags", type=Path, default=None, help="tag map CSV (id, x, y[, spread]), e.g. rfid bootstrap's "
                                                             "tags.csv")
    loc.add_argument("--sensor", type=Path, default=None,
                     help="sensor model JSON (format spatialzoo.rfid.sensor/1), e.g. rfid bootstrap's sensor.json")
    loc.add_argument("--train", default=None, help="with --tags, for gp_point and gp_pose: prefix of a log with "
                                                   "known poses of the mapped tags to learn the GP maps from")
    loc.add_argument("--rssi-unit", default=None, choices=data.RSSI_UNITS,
                     help="unit of the log's readings.rssi (default: the sensor model's; must agree with it)")
    loc.add_argument("--start", type=float, nargs=3, default=None, metavar=("X", "Y", "THETA"),
                     help="start pose (m, m, rad); default: the log's first true pose")
    loc.add_argument("--scale", type=float, default=0.25, help="length of the simulated supermarket logs")
    loc.add_argument("--particles", type=int, default=2500)
    loc.add_argument("--seed", type=int, default=0)
    _add_mcl_arguments(loc)
    loc.add_argument("--out", type=Path, required=True)
    loc.set_defaults(func=_cmd_localize)
    ev = sub.add_parser("evaluate", help="Figs. 3.6 and 3.8: bootstrapping and localization, CSV and plots",
                        description="Figs. 3.6 and 3.8 on the simulated office log and supermarket. The bootstrap "
                                    "maps the tags with the thesis' sequential filter (init first), not rfid "
                                    "bootstrap's default (init readings): Fig. 3.6 reproduces the thesis' "
                                    "setting, and on the office log init first also bootstraps better (combined "
                                    "0.16 m against 0.30 m after 25 iterations, 3 seeds; "
                                    "spatialzoo.experiments.rfid.run_bootstrap).")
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
    report=report_of(plot, describe),
    demo_settings=RunSettings(chains=2, draws=200, warmup=200, seed=0, progress=False),
    check=in_unit,  # the readings in the config's RSSI unit, refused before any output is written
    add_commands=add_commands,
)
