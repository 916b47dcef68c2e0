"""Chapter 4 on markets of a second generator (issue 13): ``search run`` finds products, ``search evaluate`` keeps
MaxEnt below exploration, in the thesis' training setting and strictly held out.

    .venv/bin/python scripts/quality_search.py --out DIR [--markets 5] [--seed 100] [--products 5] [--small]

1. writes ``--markets`` markets of ``scripts/alt_search_generator.py`` (not data/search.py) to ``DIR/markets``;
2. ``spatialzoo search run`` on the last of them for ``--products`` products shared by all markets, with each
   strategy, trained on the other generated markets, and MaxEnt once more trained on the four shipped markets of
   data/search.py (the other generator): found or not, and the path ratio of every run;
3. ``spatialzoo search evaluate --data DIR/markets --held-out --no-nuts`` (reduced settings): the Table 4.4 ratio
   of MaxEnt (log. features) in the thesis setting and strictly held out, beside exploration.

Prints one line per run and a summary; writes ``DIR/quality.json``; exits 1 when a product is not found or a
MaxEnt ratio is not below exploration's.
"""

import argparse
import contextlib
import io
import json
import shutil
import sys
import time
from pathlib import Path

import pandas as pd

import spatialzoo
from spatialzoo import cli
from spatialzoo.data import search as ds
from spatialzoo.experiments import search as experiments
from spatialzoo.inference import search as si

sys.path.insert(0, str(Path(__file__).resolve().parent))
import alt_search_generator as alt


def _cli(argv) -> str:
    """Run ``spatialzoo ARGV``; its stdout (raises on a non-zero exit)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    if rc != 0:
        raise RuntimeError(f"spatialzoo {' '.join(argv)} exited with {rc}")
    return buf.getvalue()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--markets", type=int, default=5)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--products", type=int, default=5)
    parser.add_argument("--small", action="store_true", help="small markets (a quick smoke run)")
    args = parser.parse_args(argv)
    if args.markets < 3:
        parser.error("--markets: the held-out evaluation needs at least three markets")
    t0 = time.perf_counter()
    folder = args.out / "markets"
    paths = alt.write(folder, args.markets, args.seed, args.small)
    markets = [ds.load_market(p) for p in paths]
    train = args.out / "train"
    shutil.rmtree(train, ignore_errors=True)
    train.mkdir(parents=True)
    for p in paths[:-1]:
        shutil.copy(p, train / p.name)
    shared = si.shared_products(markets)
    products = ([p for p in experiments.TABLE_PRODUCTS if p in shared] + shared)[:args.products]

    runs = []
    for product in products:
        for strategy, training in [("maxent", [str(train)]), ("tree", [str(train)]), ("exploration", []),
                                   ("maxent", None)]:
            label = strategy if training is not None else "maxent (trained on data/search.py markets)"
            out = args.out / "runs" / f"{product}-{strategy}{'' if training is not None else '-shipped'}"
            extra = ["--train", *training] if training else []
            _cli(["search", "run", "--market", str(paths[-1]), "--product", product, "--strategy", strategy,
                  "--seed", str(args.seed), "--out", str(out), *extra])
            rec = json.loads((out / "path.json").read_text())
            runs.append({"product": product, "strategy": label, "found": rec["found"], "length_m": rec["length_m"],
                         "optimal_length_m": rec["optimal_length_m"], "ratio": rec["ratio"]})
            print(f"search run {markets[-1].name} {product:16s} {label:44s} found={rec['found']} "
                  f"length {rec['length_m']:6.1f} m  optimal {rec['optimal_length_m']:5.1f} m  "
                  f"ratio {rec['ratio']:.2f}", flush=True)
    table = pd.DataFrame(runs)
    sums = table.groupby("strategy", sort=False)[["length_m", "optimal_length_m"]].sum()
    per_strategy = sums["length_m"] / sums["optimal_length_m"]

    ev_out = args.out / "evaluate"
    stdout = _cli(["search", "evaluate", "--data", str(folder), "--held-out", "--no-nuts", "--no-progress",
                   "--seed", str(args.seed), "--out", str(ev_out)])
    t44 = pd.read_csv(ev_out / "table_4_4.csv").set_index("strategy")["ratio"]
    t43 = pd.read_csv(ev_out / "table_4_3.csv").set_index("strategy")["ratio"]
    summary = {
        "markets": [m.name for m in markets], "searched_market": markets[-1].name, "products": products,
        "runs": runs, "run_ratio_per_strategy": per_strategy.to_dict(),
        "all_found": bool(table["found"].all()),
        "t44_maxent_log_thesis": float(t44["maxent (log.)"]),
        "t44_maxent_log_held_out": float(t44["maxent (log., held-out)"]),
        "t44_exploration": float(t44["exploration"]),
        "t43_maxent_thesis": float(t43["MaxEnt"]), "t43_maxent_held_out": float(t43["MaxEnt (held-out)"]),
        "t43_exploration": float(t43["Exploration"]),
        "notes": list(dict.fromkeys(line for line in stdout.splitlines() if line.startswith("note:"))),
        "seconds": time.perf_counter() - t0,
    }
    ok = (summary["all_found"]
          and summary["t44_maxent_log_thesis"] < summary["t44_exploration"]
          and summary["t44_maxent_log_held_out"] < summary["t44_exploration"])
    summary["ok"] = bool(ok)
    (args.out / "quality.json").write_text(json.dumps(summary, indent=1))
    print("\nsearch run, total length / total shortest path per strategy:")
    for name, ratio in per_strategy.items():
        print(f"  {name:44s} {ratio:.2f}")
    print(f"search evaluate on {len(markets)} markets, Table 4.4 ratio: MaxEnt (log.) thesis setting "
          f"{summary['t44_maxent_log_thesis']:.2f}, strict held-out {summary['t44_maxent_log_held_out']:.2f}, "
          f"exploration {summary['t44_exploration']:.2f}")
    print(f"Table 4.3 ratio: MaxEnt thesis {summary['t43_maxent_thesis']:.2f}, held-out "
          f"{summary['t43_maxent_held_out']:.2f}, exploration {summary['t43_exploration']:.2f}")
    for note in summary["notes"]:
        print(note)
    print(f"{'OK' if ok else 'FAILED'} in {summary['seconds']:.0f} s; wrote {args.out / 'quality.json'}")
    return 0 if ok else 1


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    sys.exit(main())
