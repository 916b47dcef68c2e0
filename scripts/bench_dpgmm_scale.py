"""Benchmark (not a test): the DP mixture at scale, on the DPMM papers' protocol, all measured in one run.

Data: ``spatialzoo.data.dpgmm.simulate_benchmark`` (K components, Dirichlet(1) weights, means ~ N(0, 100 I),
covariances ~ InvWishart(d + 2, I)), for every N in --sizes and d in --dims. Model: alpha = 10, NW(mu0 = 0,
kappa0 = 1, nu0 = d + 3, T0 = I), as in DPMMSubClusters' examples. Each sampler runs one chain for --iterations
iterations (a sweep for collapsed Gibbs, a step for the sub-cluster sampler) from its usual start (a CRP draw;
one cluster); scikit-learn's BayesianGaussianMixture (5 K components, Dirichlet-process weight prior) gets the
same number of EM iterations. Printed per case: seconds (sampling, the compilation this run did, and sampling +
compilation), NMI of the last draw (the fit's labels for scikit-learn) against the true components, clusters
found, the cluster slots a sampler ended with (its per-point cost grows with them), and the ratios of each
sampler's seconds to scikit-learn's; the load average before and after the run.

Threads: XLA's CPU runtime by default runs independent operations of a compiled function concurrently on its
thread pool. Collapsed Gibbs is a loop of small per-point updates, so on a 2-core machine that hand-off costs
more than it gains (10k points, 30 sweeps: 10.7 s sampling with it, 8.5 s pinned to one core, 6.5 s without it;
the sub-cluster sampler 1.85 s -> 1.24 s; the draws are bit for bit the same). The bench therefore sets
``XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=false`` before jax starts (``--xla-default`` keeps
XLA's default); the same variable speeds up ``spatialzoo fit dpgmm``.

    .venv/bin/python scripts/bench_dpgmm_scale.py                          # the full grid (long: N = 1e5 Gibbs)
    .venv/bin/python scripts/bench_dpgmm_scale.py --sizes 1000 10000 --dims 2 --samplers subcluster sklearn
    .venv/bin/python scripts/bench_dpgmm_scale.py --cpus 1                 # pinned to one core
"""

import argparse
import os
import time

XLA_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 8])
    parser.add_argument("--components", type=int, default=10, help="K, the true number of components")
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--samplers", nargs="+", default=["exact", "subcluster", "sklearn"],
                        choices=["exact", "subcluster", "sklearn"])
    parser.add_argument("--cpus", type=int, default=None, help="pin the process to this many cores")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--xla-default", action="store_true",
                        help=f"keep XLA's concurrent scheduler (do not add {XLA_FLAG})")
    return parser.parse_args()


def run_sampler(name, x, config, iterations, seed):
    from spatialzoo.inference import dpgmm, dpgmm_subcluster

    sample = {"exact": dpgmm.sample_gibbs, "subcluster": dpgmm_subcluster.sample_subcluster}[name]
    draws = sample(x, config, chains=1, draws=iterations, warmup=0, seed=seed, progress=False)
    return (draws.attrs["sampling_seconds"], draws.attrs["compile_seconds"], draws.posterior["assignment"][0, -1],
            int(draws.posterior["n_clusters"][0, -1]), str(draws.attrs["capacity"]))


def run_sklearn(x, k, iterations, seed):
    from sklearn.mixture import BayesianGaussianMixture

    start = time.perf_counter()
    fit = BayesianGaussianMixture(n_components=5 * k, weight_concentration_prior_type="dirichlet_process",
                                  max_iter=iterations, random_state=seed).fit(x)
    labels = fit.predict(x)
    return time.perf_counter() - start, 0.0, labels, len(set(labels.tolist())), "-"


def main() -> None:
    args = parse_args()
    if args.cpus:
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: args.cpus]))
    if not args.xla_default and "concurrency_optimized_scheduler" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {XLA_FLAG}".strip()
    import jax
    import numpy as np
    from sklearn.metrics import normalized_mutual_info_score

    import spatialzoo
    from spatialzoo.data import dpgmm as data
    from spatialzoo.models import dpgmm as model

    spatialzoo.enable_x64()

    load_before = os.getloadavg()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {len(os.sched_getaffinity(0))} cores; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; K = {args.components}, {args.iterations} iterations, "
          "one chain; load average before "
          + " ".join(f"{v:.2f}" for v in load_before))
    header = (f"{'N':>7} {'d':>2} {'sampler':>10} {'sampling s':>10} {'compile s':>9} {'total s':>8} {'NMI':>6} "
              f"{'K':>4} {'slots':>5}")
    for n in args.sizes:
        for d in args.dims:
            x, truth = data.simulate_benchmark(np.random.default_rng(args.seed), n, d, args.components)
            config = model.load_config({"alpha": 10.0, "mu0": [0.0] * d, "kappa0": 1.0, "nu0": d + 3.0,
                                        "T0": np.eye(d).tolist()})
            print(header)
            rows = {}
            for name in args.samplers:
                if name == "sklearn":
                    result = run_sklearn(x, args.components, args.iterations, args.seed)
                else:
                    result = run_sampler(name, x, config, args.iterations, args.seed)
                sampling, compiling, labels, k, slots = result
                rows[name] = (sampling, sampling + compiling)
                nmi = normalized_mutual_info_score(truth, labels)
                print(f"{n:>7} {d:>2} {name:>10} {sampling:>10.2f} {compiling:>9.2f} {sampling + compiling:>8.2f} "
                      f"{nmi:>6.3f} {k:>4} {slots:>5}", flush=True)
            if "sklearn" in rows:
                base = rows["sklearn"][0]
                for name, (sampling, total) in rows.items():
                    if name != "sklearn":
                        print(f"        ratio {name}/sklearn seconds: sampling {sampling / base:.2f}x, "
                              f"with compilation {total / base:.2f}x")
    print("load average after " + " ".join(f"{v:.2f}" for v in os.getloadavg()))


if __name__ == "__main__":
    main()
