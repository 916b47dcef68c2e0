"""Benchmark (not a test): the exact scene sampler against its numpyro twin on the default 25 training scenes, in
one run with the same chains, draws, warm-up and seed.

Prints a markdown table: per sampler the compile seconds (numpyro's first-call tracing and compilation; the exact
sampler is plain Python and has none), the sampling seconds, the wall seconds of the whole call (for the twin
also the conversion of every draw to the exact model's structure and its log joint), bulk ESS (arviz) of log_joint and of the total number
of covers, their ESS per second of sampling and per second of compile plus sampling, and the ratio exact / numpyro
of each ESS per second. ``--out FILE.csv`` or ``FILE.json`` also writes the rows.

    .venv/bin/python scripts/bench_scene_twin.py --chains 4 --draws 200 --warmup 200 [--out bench_scene_twin.json]
"""

import argparse
import json
import time
from pathlib import Path

import arviz as az
import jax
import numpy as np
import pandas as pd

import spatialzoo
from spatialzoo.data import scene as sd
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_twin as T
from spatialzoo.models import scene as M
from spatialzoo.runner import markdown_table
from spatialzoo.zoo import RunSettings

VARS = ("log_joint", "total_covers")


def _row(name, draws, sampling_seconds, compile_seconds, wall_seconds):
    values = {"log_joint": np.asarray(draws["log_joint"], float),
              "total_covers": np.asarray(draws["n_covers"], float).sum(-1)}
    row = {"sampler": name, "compile_seconds": compile_seconds, "sampling_seconds": sampling_seconds,
           "wall_seconds": wall_seconds}
    for var in VARS:
        ess = float(az.ess(values[var], method="bulk"))
        row[f"ess_{var}"] = ess
        row[f"ess_per_s_{var}"] = ess / sampling_seconds
        row[f"ess_per_s_with_compile_{var}"] = ess / (sampling_seconds + compile_seconds)
        row[f"mean_{var}"] = float(values[var].mean())
    return row


def main() -> None:
    default = T.Truncation()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    for field in default._fields:
        ap.add_argument(f"--{field}", type=int, default=getattr(default, field), help=f"twin truncation {field}")
    ap.add_argument("--out", type=Path, help="write the rows as .csv or .json")
    args = ap.parse_args()
    RunSettings(args.chains, args.draws, args.warmup, args.seed)  # ValueError naming a bad setting
    data, config = sd.load(None), M.SceneConfig()
    truncation = T.Truncation(**{f: getattr(args, f) for f in default._fields})
    print(f"data: default training set, {len(data.scenes)} scenes, {data.n_objects} objects; {args.chains} chains, "
          f"{args.draws} draws, {args.warmup} warm-up, seed {args.seed}; twin {truncation}; jax {jax.__version__} "
          f"on {jax.devices()[0].platform}", flush=True)

    start = time.perf_counter()
    exact = I.run_chains(I.make_problem(data, config), args.chains, args.draws, args.warmup, args.seed, False)
    exact_wall = time.perf_counter() - start
    start = time.perf_counter()
    twin = T.run_twin(data, config, args.chains, args.draws, args.warmup, args.seed, progress=False,
                      truncation=truncation)
    twin_wall = time.perf_counter() - start
    rows = [_row("exact", exact.draws, exact.sampling_seconds, 0.0, exact_wall),
            _row("numpyro", twin.draws, twin.sampling_seconds, twin.compile_seconds, twin_wall)]
    table = pd.DataFrame(rows)
    cols = ["sampler", "compile_seconds", "sampling_seconds", "wall_seconds"] + [f"{k}_{v}" for v in VARS for k in
                                                                 ("mean", "ess", "ess_per_s", "ess_per_s_with_compile")]
    print(markdown_table(table[cols]))
    for var in VARS:
        ratio = rows[0][f"ess_per_s_{var}"] / rows[1][f"ess_per_s_{var}"]
        with_compile = rows[0][f"ess_per_s_with_compile_{var}"] / rows[1][f"ess_per_s_with_compile_{var}"]
        print(f"ratio exact / numpyro of ESS per second of {var}: {ratio:.3g} (with compile: {with_compile:.3g})")
    if args.out is not None:
        if args.out.suffix == ".csv":
            table.to_csv(args.out, index=False)
        else:
            args.out.write_text(json.dumps({"settings": {k: (str(v) if isinstance(v, Path) else v)
                                                         for k, v in vars(args).items()}, "rows": rows}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
