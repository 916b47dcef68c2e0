"""Benchmark of Chapter 3 (not a test): MCL with 2,500 particles over the simulated supermarket test logs as a
ratio to real time (the thesis: 24 min of logs in 2.6 min, about 9x), the mapping of all tags from the training
logs, and GP-map localization over the same test logs.

    .venv/bin/python scripts/bench_rfid.py [--scale 1.0] [--gp-logs 7] [--out bench_rfid.json]

One core is enough (the filters are vectorized numpy); run with OMP_NUM_THREADS=1 for a single-core figure
(``*_realtime_ratio`` is wall clock; ``*_per_cpu_second`` counts this process's CPU time, which moves less when
other jobs share the cores; the 1-minute load average is recorded).
The combined grid model runs twice: with the defaults (robust likelihood, pose roughening: the extra normal
draws of the roughening cost time) and with the thesis' settings (``combined_thesis``: outlier 0, no
roughening). ``--gp-logs 0`` leaves the GP maps out.
"""

import argparse
import json
import os
import time

import spatialzoo
from spatialzoo.experiments import rfid as experiments
from spatialzoo.inference import rfid as inference


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="length of the simulated logs (1 = thesis size)")
    parser.add_argument("--particles", type=int, default=2500)
    parser.add_argument("--gp-logs", type=int, default=7, help="how many test logs the GP maps localize")
    parser.add_argument("--out", default="bench_rfid.json")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    setup = experiments.SupermarketSetup(args.scale, seed=0, n_map_particles=300, progress=True)
    setup_seconds = time.perf_counter() - start
    train_min = sum(lg.duration for lg in setup.train) / 60
    rows = {"scale": args.scale, "particles": args.particles,
            "train_minutes": train_min, "train_detections": int(sum(len(lg.readings) for lg in setup.train)),
            "mapping_seconds": setup.mapping_seconds, "mapping_realtime_ratio": train_min * 60 / setup.mapping_seconds,
            "mapping_tags": len(setup.tag_ids), "mapping_mean_error_m": float(setup.tag_error.mean()),
            "setup_seconds": setup_seconds}
    runs = [("combined", "combined", {}),
            ("combined_thesis", "combined", {"outlier": 0.0, "pose_noise": (0.0, 0.0, 0.0)})]
    if args.gp_logs > 0:
        runs += [("gp_point", "gp_point", {}), ("gp_pose", "gp_pose", {})]
    rows["load_average_1min_at_start"] = os.getloadavg()[0]
    for name, model, settings in runs:
        logs = setup.test if model == "combined" else setup.test[: args.gp_logs]
        obs = setup.observation(model, **({"outlier": settings["outlier"]} if "outlier" in settings else {}))
        seconds = duration = cpu = 0.0
        for log in logs:
            cpu_start = time.process_time()
            res = inference.localize(log, obs, setup.tag_ids, setup.motion, args.particles, seed=0, progress=True,
                                     pose_noise=settings.get("pose_noise", inference.DEFAULT_POSE_NOISE))
            cpu += time.process_time() - cpu_start
            seconds += res.seconds
            duration += log.duration
        rows[f"{name}_log_minutes"] = duration / 60
        rows[f"{name}_seconds"] = seconds
        rows[f"{name}_realtime_ratio"] = duration / seconds
        rows[f"{name}_realtime_ratio_per_cpu_second"] = duration / cpu  # less sensitive to a shared machine
    if args.gp_logs > 0:
        rows["gp_pose_over_combined_time_per_log_second"] = (
            (rows["gp_pose_seconds"] / rows["gp_pose_log_minutes"])
            / (rows["combined_seconds"] / rows["combined_log_minutes"]))
    rows["load_average_1min_at_end"] = os.getloadavg()[0]
    for key, value in rows.items():
        print(f"{key:45s} {value:.4g}" if isinstance(value, float) else f"{key:45s} {value}")
    with open(args.out, "w") as f:
        json.dump(rows, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    raise SystemExit(main())
