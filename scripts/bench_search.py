"""Benchmarks of Chapter 4 (not a test): MaxEnt training time, one belief update, the full Table 4.4.

    .venv/bin/python scripts/bench_search.py [--quick] [--out bench.json]

The thesis: training under two minutes, one inference under 10 ms. Targets here: training under 10 s, one belief
update over all candidate units under 1 ms after compilation. ``--quick`` times Table 4.4 on 20 products per
market instead of all shared products.
"""

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

import spatialzoo
from spatialzoo.data import search as ds
from spatialzoo.experiments import search as ev_search
from spatialzoo.inference import search as si
from spatialzoo.models import search as sm


def _median_seconds(f, n):
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    markets = ds.load_markets(None)
    res = {"cpu_devices": len(jax.devices("cpu"))}

    t0 = time.perf_counter()
    ts = si.training_set(markets, seed=0)
    res["training_set_seconds"] = time.perf_counter() - t0
    res["n_examples"] = len(ts)
    for kind in sm.FEATURES:
        fit = si.fit_map(ts, kind, 1.0)
        res[f"map_{kind}_seconds"] = fit.seconds
        res[f"map_{kind}_compile_seconds"] = fit.compile_seconds
        res[f"map_{kind}_grad_norm"] = fit.grad_norm
    res["maxent_training_seconds_log"] = res["training_set_seconds"] + res["map_log_seconds"]

    big = max(range(len(markets)), key=lambda k: markets[k].n_units)
    m = markets[big]
    vocab = sm.vocabulary(markets)
    local = sm.fit_local_models([sm.MarketArrays(x, vocab) for k, x in enumerate(markets) if k != big])
    fusion = si.Fusion("maxent", "log", tuple(si.fit_map(ts, "log", 1.0).weights))
    bs = si.BeliefSearch(m, local, fusion)
    observed = np.random.default_rng(0).random(m.n_shelves) < 0.3
    bs.unit_belief("yogurt", observed)                                  # compile
    res["belief_market"] = m.name
    res["belief_units"] = m.n_units
    res["belief_update_seconds"] = _median_seconds(lambda: bs.unit_belief("yogurt", observed), 300)
    inputs = bs.belief_inputs("yogurt", observed)
    res["belief_kernel_seconds"] = _median_seconds(lambda: bs.belief_fn(*inputs).block_until_ready(), 300)

    settings = ev_search.EvalSettings.full()
    if args.quick:
        settings = dataclasses.replace(settings, products_t44=20)
    t0 = time.perf_counter()
    ev = ev_search.Evaluation(markets, settings, progress=False)
    table = ev.table_4_4()
    res["table_4_4_products_per_market"] = len(ev.t44_products)
    res["table_4_4_seconds"] = time.perf_counter() - t0
    res["table_4_4_search_seconds"] = ev.t44_seconds
    res["table_4_4"] = table.to_dict(orient="records")
    text = json.dumps(res, indent=2, default=float)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
