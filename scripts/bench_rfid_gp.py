"""Benchmark of the GP signal-strength maps of Sec. 3.5.3 (not a test): learned hyperparameters and fit time of
the "point" and "pose" maps on the supermarket training logs, then MCL over the first test logs with the combined
grid model, GP point and GP pose (same particles, seeds and pose noise), with seconds and localization errors
(the thesis, Fig. 3.8: GP pose about as accurate as combined, better orientation than GP point, ~5x slower).

    .venv/bin/python scripts/bench_rfid_gp.py [--logs 1] [--particles 2500] [--pose-noise 0.0] [--out bench_rfid_gp.json]

One core is enough; run with OMP_NUM_THREADS=1 for a single-core figure.
"""

import argparse
import json
import time

import spatialzoo
from spatialzoo.experiments import rfid as experiments
from spatialzoo.inference import rfid as inference


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="length of the simulated logs (1 = thesis size)")
    parser.add_argument("--particles", type=int, default=2500)
    parser.add_argument("--logs", type=int, default=1, help="how many test logs to localize")
    parser.add_argument("--pose-noise", type=float, default=0.0, help="MCL pose roughening sd (m; theta: half)")
    parser.add_argument("--out", default="bench_rfid_gp.json")
    args = parser.parse_args(argv)

    setup = experiments.SupermarketSetup(args.scale, seed=0, n_map_particles=300)
    rows = {"scale": args.scale, "particles": args.particles, "pose_noise": args.pose_noise}
    for kind in ("point", "pose"):
        start = time.perf_counter()
        gp = inference.gp_maps_from_logs(setup.train, setup.tag_ids, kind)
        rows[f"gp_{kind}_fit_seconds"] = time.perf_counter() - start
        setup._gp[f"gp_{kind}"] = gp
        rows.update({f"gp_{kind}_{k}": float(getattr(gp, k)) for k in
                     ("mean", "signal_sd", "noise_sd", "length", "length_theta")})
        rows[f"gp_{kind}_log_marginal_per_point_start_end"] = [float(gp.log_marginal[0]), float(gp.log_marginal[-1])]
    noise = (args.pose_noise, args.pose_noise, args.pose_noise / 2)
    for name in ("combined", "gp_point", "gp_pose"):
        obs = setup.observation(name)
        for k, log in enumerate(setup.test[: args.logs]):
            res = inference.localize(log, obs, setup.tag_ids, setup.motion, args.particles, seed=0,
                                     unknown_tags="ignore", pose_noise=noise)
            err = inference.localization_errors(res, log)
            rows[f"{name}_log{k}_seconds"] = res.seconds
            rows[f"{name}_log{k}_position_error_m"] = err["position_error_m_mean"]
            rows[f"{name}_log{k}_orientation_error_deg"] = err["orientation_error_deg_mean"]
            print(name, k, round(res.seconds, 1), "s", {key: round(v, 3) for key, v in err.items()}, flush=True)
    for kind in ("point", "pose"):
        rows[f"gp_{kind}_over_combined_seconds"] = (sum(rows[f"gp_{kind}_log{k}_seconds"] for k in range(args.logs))
                                                    / sum(rows[f"combined_log{k}_seconds"] for k in range(args.logs)))
    for key, value in rows.items():
        print(f"{key:50s} {value:.4g}" if isinstance(value, float) else f"{key:50s} {value}")
    with open(args.out, "w") as f:
        json.dump(rows, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    raise SystemExit(main())
