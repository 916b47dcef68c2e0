"""Benchmark of the exact scene sampler on the default 25 training scenes, in one run of 4 chains:
sweeps (iterations) per second, and the seconds until the chains agree, i.e. rank-normalized R-hat (arviz) below
1.05 on both log_joint and the total number of covers, computed on the second half of the sweeps so far.

    .venv/bin/python scripts/bench_scene.py --chains 4 --max-seconds 600
"""

import argparse
import json
import time

import arviz as az
import numpy as np

from spatialzoo.data import scene as sd
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--max-seconds", type=float, default=600.0)
    ap.add_argument("--check-every", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_scene.json")
    args = ap.parse_args()
    data = sd.load(None)
    problem = I.make_problem(data, M.SceneConfig())
    rngs = [np.random.default_rng(ss) for ss in np.random.SeedSequence(args.seed).spawn(args.chains)]
    states = [I.empty_state(problem)] * args.chains
    trace = {"log_joint": [[] for _ in states], "covers": [[] for _ in states]}
    start = time.perf_counter()
    sweeps, agreed_at, rhat = 0, None, {}
    while time.perf_counter() - start < args.max_seconds:
        for c in range(args.chains):
            states[c] = I.sweep(rngs[c], problem, states[c])
            trace["log_joint"][c].append(states[c].log_joint)
            trace["covers"][c].append(sum(len(s.instances) for s in states[c].scenes))
        sweeps += 1
        if sweeps % args.check_every == 0 and sweeps >= 20:
            half = sweeps // 2
            rhat = {k: float(az.rhat(np.array([v[half:] for v in vals]), method="rank")) for k, vals in trace.items()}
            print(f"{time.perf_counter() - start:7.1f} s  sweeps {sweeps}  R-hat {rhat}", flush=True)
            if all(v < 1.05 for v in rhat.values()):
                agreed_at = time.perf_counter() - start
                break
    seconds = time.perf_counter() - start
    result = {"chains": args.chains, "sweeps_per_chain": sweeps, "seconds": seconds,
              "sweeps_per_second_per_chain": sweeps / seconds, "chain_sweeps_per_second": sweeps * args.chains / seconds,
              "seconds_until_rhat_below_1.05": agreed_at, "last_rhat": rhat,
              "final_types": [len(s.types) for s in states]}
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
