"""Benchmark (not a test): the two dpgmm samplers on the embedded default data, measured in one run.

Prints, for the collapsed Gibbs sampler (exact) and NUTS on the truncated twin (numpyro): sampling seconds,
sweeps or draws per second (all chains together), bulk ESS per second of n_clusters and log_joint (arviz), the
compile seconds apart (``Draws.attrs["compile_seconds"]``), and the ratio exact / numpyro of each ESS per
second.

    .venv/bin/python scripts/bench_dpgmm.py [--chains 4] [--draws 1000] [--warmup 300]
"""

import argparse

import arviz as az
import jax
import numpy as np

import spatialzoo
from spatialzoo.data import dpgmm as data
from spatialzoo.inference import dpgmm as inference
from spatialzoo.models import dpgmm as model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    x = data.load()
    config = model.load_config(None)
    print(f"data: {x.shape[0]} points, d = {x.shape[1]}; {args.chains} chains, {args.draws} draws, "
          f"{args.warmup} warm-up; jax {jax.__version__} on {jax.devices()[0].platform}")

    gibbs = inference.sample_gibbs(x, config, chains=args.chains, draws=args.draws, warmup=args.warmup,
                                   seed=args.seed, progress=False)
    nuts = inference.sample_nuts(x, config, chains=args.chains, draws=args.draws, warmup=args.warmup,
                                 seed=args.seed, progress=False)

    rows = []
    for name, run in (("exact", gibbs), ("numpyro", nuts)):
        seconds = run.attrs["sampling_seconds"]
        rate = args.chains * (args.draws + args.warmup) / seconds
        ess = {v: float(az.ess(run.posterior[v].astype(float))) for v in ("n_clusters", "log_joint")}
        rows.append((seconds, rate, ess))
        print(f"{name:8s} sampling {seconds:7.1f} s  {rate:8.1f} iterations/s (all chains)  "
              + "  ".join(f"ESS({v}) {e:7.1f} = {e / seconds:7.2f}/s" for v, e in ess.items())
              + f"  [compile {run.attrs['compile_seconds']:.1f} s not in sampling seconds]")
    (t_e, r_e, ess_e), (t_n, r_n, ess_n) = rows
    print(f"ratio exact/numpyro: iterations/s {r_e / r_n:.1f}x; "
          + "; ".join(f"ESS/s({v}) {(ess_e[v] / t_e) / (ess_n[v] / t_n):.1f}x" for v in ess_e))
    print(f"posterior mean n_clusters: exact {gibbs.posterior['n_clusters'].mean():.2f}, "
          f"numpyro {nuts.posterior['n_clusters'].mean():.2f}; NUTS divergences "
          f"{int(np.sum(nuts.sample_stats['diverging']))}, mean tree size {nuts.sample_stats['n_steps'].mean():.1f}")


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
