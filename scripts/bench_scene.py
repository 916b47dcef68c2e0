"""Benchmark of the exact scene sampler (issue 10 protocol): mixing from the all-noise start, and sweep speed
against a baseline checkout.

One run of ``--chains`` (4) chains on the first ``--scenes`` (25) tables of the shipped training set (or
``--data``), every chain from the all-noise state, seeds ``np.random.SeedSequence(seed).spawn(chains)``, each chain
advanced by ``spatialzoo.inference.scene.sweep(rng, problem, state)`` (its first 2 x ``--anneal`` sweeps under
``inference.scene.NoiseAnnealing``, the schedule ``run_chains`` gives a warm-up of 4 x ``--anneal`` sweeps; the
R-hat checks start once the second half lies after it): round-robin in one process, or with
``--parallel`` one process per chain (same seeds, so the same chains). Per sweep and chain it records log_joint,
n_types (types in the state), total_covers (instances in all scenes) and the number of *major* types (types that
hold >= ``--major-fraction`` (10 %) of the instances owning objects). It reports

(a) per chain the first sweep with ``--target-types`` (2) major types, and whether that is within ``--within``
    (200) sweeps;
(b) the fraction of the draws of the second half of the run (all chains) with exactly ``--target-types`` major
    types, overall and per chain;
(c) the seconds (and sweeps) until rank R-hat < ``--rhat`` (1.05) AND bulk ESS >= ``--ess`` (100) hold for
    log_joint, n_types and total_covers (arviz ``az.rhat(method="rank")``, ``az.ess(method="bulk")`` over the
    chains' second halves, checked every ``--check-every`` sweeps), and the wall time; the run stops there (after
    ``--min-sweeps``) or at ``--max-sweeps`` / ``--max-seconds``. A variable constant and equal in every chain
    counts as agreed (arviz gives R-hat NaN there); the report flags it. Per chain, the mean and bulk ESS of
    each variable over its second half (the chain that sits apart is the one holding R-hat up), and an arviz
    trace plot of that half (OUT with the suffix .png);
(d) sweeps per second per chain (from the time spent inside ``sweep``, leaving out each chain's first sweep,
    which may hold JIT compilation) and, with ``--baseline-dir PATH`` (e.g.
    ``git worktree add /tmp/scene_baseline HEAD``: the code before the changes), the same figure for the
    baseline and this checkout measured alike in this run: a subprocess per code base imports its
    ``spatialzoo.*`` modules from the given folder (inference/, models/, data/, spatialzoo/ mapped as the
    package-dir of pyproject.toml) and times ``--speed-sweeps`` sweeps per chain (after ``--speed-warm`` untimed
    sweeps, e.g. JIT compilation) from this run's final chain states (``--speed-start final``) or from all-noise
    (``empty``); the ratio current / baseline and the load average (``os.getloadavg()``) before and after.

    .venv/bin/python scripts/bench_scene.py --chains 4 --max-seconds 900 --baseline-dir /tmp/scene_baseline
"""

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import arviz as az
import numpy as np

import spatialzoo
from spatialzoo.data import scene as sd
from spatialzoo.figures import save
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M

VARS = ("log_joint", "n_types", "total_covers")
REPO = Path(__file__).resolve().parents[1]


# --- per sweep ------------------------------------------------------------------------------------------------

def major_types(state, fraction: float) -> int:
    """Types holding >= ``fraction`` of the instances that own at least one object."""
    sizes: dict = {}
    for sc in state.scenes:
        for inst in sc.instances:
            if inst.parts:
                sizes[inst.type] = sizes.get(inst.type, 0) + 1
    total = sum(sizes.values())
    return sum(n >= fraction * total for n in sizes.values()) if total else 0


def record(state, fraction: float) -> dict:
    return {"log_joint": float(state.log_joint), "n_types": len(state.types),
            "total_covers": sum(len(sc.instances) for sc in state.scenes), "major": major_types(state, fraction)}


def load_data(path, scenes: int) -> sd.SceneData:
    data = sd.load(path)
    if scenes > len(data.scenes):
        raise SystemExit(f"--scenes {scenes}: the data have {len(data.scenes)} scenes")
    return sd.SceneData(data.labels, data.scenes[:scenes])


def _second_half(trace, n: int, var: str, dtype=float) -> np.ndarray:
    """(chains, sweeps) of ``var`` over the second half of the first ``n`` sweeps: the draws the R-hat checks use."""
    return np.array([[r[var] for r in ch[n // 2:n]] for ch in trace], dtype=dtype)


def per_chain_second_half(trace, n: int) -> dict:
    """Per variable of VARS and chain: the mean and the bulk ESS (arviz) of the chain's second half. A chain whose
    mean lies apart from the others' (e.g. in total_covers: a chain that explains the clutter as covers of their
    own, not as parts of the cover types) is what holds R-hat up."""
    out = {}
    for var in VARS:
        x = _second_half(trace, n, var)
        with np.errstate(divide="ignore", invalid="ignore"):  # ESS of a constant chain: nan, said by arviz
            ess = [float(az.ess(row[None], method="bulk")) for row in x]
        out[var] = {"mean": [float(v) for v in x.mean(axis=1)], "ess_bulk": ess}
    return out


def plot_bench_traces(trace, n: int):
    """arviz trace plot of VARS over the second half of the n sweeps (the draws of the R-hat checks), one line per
    chain; the counts as integers, so that arviz draws their histograms."""
    posterior = {var: _second_half(trace, n, var, float if var == "log_joint" else int) for var in VARS}
    return az.plot_trace(az.from_dict(posterior=posterior), var_names=list(VARS), compact=False,
                         figsize=(10, 2.2 * len(VARS)))


def _chain_worker(c, seed_seq, data_json, fraction, anneal, queue, go, stop, parent):
    """One chain in its own process (``--parallel``): once ``go`` is set, sends (chain, record, sweep seconds)
    after every sweep, and its final structure when ``stop`` is set. It ends when the bench process ``parent``
    is gone (a killed bench does not run its daemon clean-up, and orphaned chains would load later timings)."""
    spatialzoo.enable_x64()  # a spawned process does not run the parent's __main__ block
    problem = I.make_problem(sd.validate(data_json), M.SceneConfig())
    rng = np.random.default_rng(seed_seq)
    state, i = I.empty_state(problem), 0
    queue.put(("ready", c, None, None))
    go.wait()
    while not stop.is_set():
        if os.getppid() != parent:
            return
        t = time.perf_counter()
        here, state = I.annealed(problem, state, i, anneal)
        state = I.sweep(rng, here, state)
        dt = time.perf_counter() - t
        queue.put(("sweep", c, record(state, fraction), dt))
        i += 1
    queue.put(("final", c, I.structure_of(state), None))


# --- diagnostics ----------------------------------------------------------------------------------------------

def diagnostics(trace, n: int) -> dict:
    """R-hat (rank) and bulk ESS of each variable over the second half of the first ``n`` sweeps."""
    out = {}
    for var in VARS:
        x = _second_half(trace, n, var)
        constant = bool(np.all(x == x.flat[0]))
        if constant:
            rhat, ess = 1.0, float(x.size)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                rhat, ess = float(az.rhat(x, method="rank")), float(az.ess(x, method="bulk"))
        out[var] = {"rhat": rhat, "ess": ess, "constant": constant}
    return out


def agreed(diag: dict, rhat: float, ess: float) -> bool:
    return all(np.isfinite(d["rhat"]) and d["rhat"] < rhat and d["ess"] >= ess for d in diag.values())


def _fmt(diag):
    return "  ".join(f"{v} R^{d['rhat']:.3f} ESS {d['ess']:.0f}{' (const)' if d['constant'] else ''}"
                     for v, d in diag.items())


# --- the baseline comparison ----------------------------------------------------------------------------------

RUNNER = r'''
import importlib.abc, importlib.util, json, os, sys, time
from importlib.machinery import PathFinder
from pathlib import Path
base = Path(sys.argv[1]).resolve()
data_path, states_path, sweeps, warm, seed, chains = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), \
    int(sys.argv[6]), int(sys.argv[7])
MAP = {"spatialzoo": base / "spatialzoo", "spatialzoo.zoo": base / "spatialzoo" / "zoo",
       "spatialzoo.models": base / "models", "spatialzoo.inference": base / "inference",
       "spatialzoo.data": base / "data"}

class BaseFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname in MAP:
            return importlib.util.spec_from_file_location(fullname, MAP[fullname] / "__init__.py",
                                                          submodule_search_locations=[str(MAP[fullname])])
        parent = fullname.rpartition(".")[0]
        if parent in MAP:
            return PathFinder.find_spec(fullname, [str(MAP[parent])])
        return None

sys.meta_path = [BaseFinder()] + [f for f in sys.meta_path if "Editable" not in getattr(f, "__name__", type(f).__name__)]
import numpy as np
from spatialzoo.data import scene as sd
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M
for mod in (sd, I, M):
    assert Path(mod.__file__).resolve().is_relative_to(base), (mod.__name__, mod.__file__)
problem = I.make_problem(sd.load(data_path), M.SceneConfig())
if states_path != "-":
    raw = json.loads(Path(states_path).read_text())
    states = [I.state_from_structure(problem, [[{**inst, "parts": {int(k): int(i) for k, i in inst["parts"].items()}}
                                                for inst in sc] for sc in st]) for st in raw]
else:
    states = [I.empty_state(problem)] * chains
rngs = [np.random.default_rng(ss) for ss in np.random.SeedSequence(seed).spawn(chains)]
seconds, covers = [], []
for c in range(chains):
    state = states[c]
    for _ in range(warm):
        state = I.sweep(rngs[c], problem, state)
    t = time.perf_counter()
    for _ in range(sweeps):
        state = I.sweep(rngs[c], problem, state)
    seconds.append(time.perf_counter() - t)
    covers.append(sum(len(sc.instances) for sc in state.scenes))
print(json.dumps({"inference_file": I.__file__, "seconds": seconds, "sweeps": sweeps,
                  "sweeps_per_second_per_chain": sweeps * chains / sum(seconds), "final_total_covers": covers}))
'''


def time_code(base: Path, data_path: Path, states_path, args, tmp: Path) -> dict:
    """Sweeps per second per chain of the code under ``base``, in a subprocess (see RUNNER)."""
    runner = tmp / "scene_speed_runner.py"
    runner.write_text(RUNNER)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cmd = [sys.executable, str(runner), str(base), str(data_path), str(states_path or "-"), str(args.speed_sweeps),
           str(args.speed_warm), str(args.seed + 1), str(args.chains)]
    load_before = os.getloadavg()
    t = time.perf_counter()
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, env=env, cwd=tmp)
    if proc.returncode != 0:
        raise RuntimeError(f"speed runner failed for {base}:\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out.update(base=str(base), wall_seconds=time.perf_counter() - t, loadavg_before=load_before,
               loadavg_after=os.getloadavg())
    return out


# --- main -----------------------------------------------------------------------------------------------------

def run_serial(args, problem, seqs, trace, times, on_check, start, anneal):
    rngs = [np.random.default_rng(ss) for ss in seqs]
    states = [I.empty_state(problem)] * args.chains
    n = 0
    while n < args.max_sweeps and time.perf_counter() - start < args.max_seconds:
        for c in range(args.chains):
            t = time.perf_counter()
            here, states[c] = I.annealed(problem, states[c], n, anneal)
            states[c] = I.sweep(rngs[c], here, states[c])
            times[c].append(time.perf_counter() - t)
            trace[c].append(record(states[c], args.major_fraction))
        n += 1
        if on_check(n):
            break
    return [I.structure_of(s) for s in states]


def run_parallel(args, data, seqs, trace, times, on_check, clock, anneal):
    ctx = mp.get_context("spawn")
    queue, go, stop = ctx.Queue(), ctx.Event(), ctx.Event()
    procs = [ctx.Process(target=_chain_worker, daemon=True,
                         args=(c, seqs[c], data.to_json(), args.major_fraction, anneal, queue, go, stop, os.getpid()))
             for c in range(args.chains)]
    for p in procs:
        p.start()
    ready = 0
    while ready < args.chains:  # process start-up (imports) is not timed
        ready += queue.get()[0] == "ready"
    start = clock["start"] = time.perf_counter()
    go.set()
    finals, checked = [None] * args.chains, 0
    while True:
        kind, c, rec, dt = queue.get()
        if kind == "sweep" and not stop.is_set():
            trace[c].append(rec)
            times[c].append(dt)
            n = min(len(t) for t in trace)
            if n > checked:
                checked = n
                if on_check(n) or n >= args.max_sweeps or time.perf_counter() - start >= args.max_seconds:
                    stop.set()
        elif kind == "final":
            finals[c] = rec
            if all(f is not None for f in finals):
                break
    for p in procs:
        p.join(timeout=10)
    n = min(len(t) for t in trace)  # equal lengths: drop sweeps beyond the slowest chain
    for c in range(args.chains):
        del trace[c][n:], times[c][n:]
    return finals


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="scene file (default: the shipped training set)")
    ap.add_argument("--scenes", type=int, default=25)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parallel", action="store_true", help="one process per chain (same seeds, same chains)")
    ap.add_argument("--max-seconds", type=float, default=900.0)
    ap.add_argument("--max-sweeps", type=int, default=5000)
    ap.add_argument("--min-sweeps", type=int, default=20)
    ap.add_argument("--check-every", type=int, default=10)
    ap.add_argument("--rhat", type=float, default=1.05)
    ap.add_argument("--ess", type=float, default=100.0)
    ap.add_argument("--target-types", type=int, default=2)
    ap.add_argument("--major-fraction", type=float, default=0.10)
    ap.add_argument("--within", type=int, default=200)
    ap.add_argument("--anneal", type=int, default=25,
                    help="sweeps hot and sweeps cooling of inference.scene.NoiseAnnealing (run_chains' schedule of a "
                         "100-sweep warm-up; 0: none); R-hat is checked once the second half starts after it")
    ap.add_argument("--baseline-dir", type=Path, default=None,
                    help="checkout of the code before the changes (git worktree add /tmp/scene_baseline HEAD)")
    ap.add_argument("--speed-sweeps", type=int, default=10)
    ap.add_argument("--speed-warm", type=int, default=2)
    ap.add_argument("--speed-start", choices=("final", "empty"), default="final")
    ap.add_argument("--out", default="bench_scene.json")
    args = ap.parse_args()
    data = load_data(args.data, args.scenes)
    problem = I.make_problem(data, M.SceneConfig())
    if args.anneal < 0:
        raise SystemExit(f"--anneal: must be >= 0, got {args.anneal}")
    anneal = I.NoiseAnnealing.for_warmup(problem, 4 * args.anneal)  # run_chains' schedule of that warm-up
    seqs = np.random.SeedSequence(args.seed).spawn(args.chains)
    trace = [[] for _ in range(args.chains)]
    times = [[] for _ in range(args.chains)]
    load_start = os.getloadavg()
    print(f"{len(data.scenes)} scenes, {data.n_objects} objects, {args.chains} chains "
          f"({'parallel' if args.parallel else 'round-robin'}), load average {load_start}", flush=True)
    state = {"start": time.perf_counter(), "converged": None, "diag": {}, "reached": [None] * args.chains}

    def on_check(n):
        for c in range(args.chains):
            if state["reached"][c] is None and trace[c][n - 1]["major"] == args.target_types:
                state["reached"][c] = n
                print(f"  chain {c}: {args.target_types} major types first at sweep {n}", flush=True)
        if n % args.check_every or n < max(8, 4 * args.anneal):
            return False
        diag = diagnostics(trace, n)
        state["diag"] = diag
        elapsed = time.perf_counter() - state["start"]
        majors = [trace[c][n - 1]["major"] for c in range(args.chains)]
        print(f"{elapsed:7.1f} s  sweep {n:4d}  major {majors}  {_fmt(diag)}", flush=True)
        if agreed(diag, args.rhat, args.ess) and state["converged"] is None:
            state["converged"] = {"seconds": elapsed, "sweeps": n}
            return n >= args.min_sweeps
        return state["converged"] is not None and n >= args.min_sweeps

    if args.parallel:
        finals = run_parallel(args, data, seqs, trace, times, on_check, state, anneal)
    else:
        state["start"] = time.perf_counter()
        finals = run_serial(args, problem, seqs, trace, times, on_check, state["start"], anneal)
    wall = time.perf_counter() - state["start"]
    n = min(len(t) for t in trace)
    if n == 0:
        raise SystemExit("no sweep completed")
    half = n // 2
    second = np.array([[r["major"] for r in ch[half:n]] for ch in trace])
    # the first sweep of a chain may hold JIT compilation (numba): left out where the chain has more sweeps
    per_chain_rate = [len(t[1:]) / sum(t[1:]) if len(t) > 1 else 1 / t[0] for t in times]
    result = {
        "scenes": len(data.scenes), "objects": data.n_objects, "chains": args.chains, "parallel": args.parallel,
        "sweeps_per_chain": n, "wall_seconds": wall,
        "a_first_sweep_with_target_major_types": {
            "target_types": args.target_types, "per_chain": state["reached"],
            f"within_{args.within}": [r is not None and r <= args.within for r in state["reached"]],
            "all_within": all(r is not None and r <= args.within for r in state["reached"]),
            "note": None if n >= args.within else f"run stopped at sweep {n} < {args.within}"},
        "b_fraction_second_half_with_target_major_types": {
            "overall": float(np.mean(second == args.target_types)),
            "per_chain": [float(v) for v in np.mean(second == args.target_types, axis=1)],
            "draws_per_chain": int(second.shape[1]),
            "major_types_counts": {int(k): int(v) for k, v in zip(*np.unique(second, return_counts=True))}},
        "c_convergence": {"criterion": f"rank R-hat < {args.rhat} and bulk ESS >= {args.ess} on {', '.join(VARS)}",
                          "seconds": None if state["converged"] is None else state["converged"]["seconds"],
                          "sweeps": None if state["converged"] is None else state["converged"]["sweeps"],
                          "last": diagnostics(trace, n) if n >= 8 else state["diag"],
                          "per_chain_second_half": per_chain_second_half(trace, n) if n >= 8 else None},
        "d_speed": {"sweeps_per_second_per_chain": float(np.mean(per_chain_rate)),
                    "per_chain": per_chain_rate, "note": "time inside sweep(), first sweep of each chain left out",
                    "including_first_sweep": float(np.mean([len(t) / sum(t) for t in times])),
                    "chain_sweeps_per_wall_second": n * args.chains / wall},
        "final": {"n_types": [ch[n - 1]["n_types"] for ch in trace], "major": [ch[n - 1]["major"] for ch in trace],
                  "total_covers": [ch[n - 1]["total_covers"] for ch in trace]},
        "loadavg": {"start": load_start, "after_run": os.getloadavg()},
    }
    print(f"run: {n} sweeps per chain in {wall:.1f} s; {result['d_speed']['sweeps_per_second_per_chain']:.3f} "
          f"sweeps/s per chain; load average {os.getloadavg()}", flush=True)
    if args.baseline_dir is not None:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            data_path = tmp / "bench_data.json"
            data_path.write_text(json.dumps(data.to_json()))
            states_path = None
            if args.speed_start == "final":
                states_path = tmp / "bench_states.json"
                states_path.write_text(json.dumps(finals))
            speed = {}
            for name, base in (("current", REPO), ("baseline", args.baseline_dir)):
                print(f"timing {args.speed_sweeps} sweeps x {args.chains} chains of the {name} code ({base}) from "
                      f"the {args.speed_start} states ...", flush=True)
                speed[name] = time_code(base, data_path, states_path, args, tmp)
                print(f"  {name}: {speed[name]['sweeps_per_second_per_chain']:.3f} sweeps/s per chain "
                      f"(load average {speed[name]['loadavg_before']} -> {speed[name]['loadavg_after']})",
                      flush=True)
        speed["ratio_current_over_baseline"] = (speed["current"]["sweeps_per_second_per_chain"]
                                                / speed["baseline"]["sweeps_per_second_per_chain"])
        speed["start"] = args.speed_start
        result["d_speed"]["comparison"] = speed
    print(json.dumps(result, indent=1))
    result["trace"] = {var: [[r[var] for r in ch] for ch in trace] for var in (*VARS, "major")}
    result["sweep_seconds"] = times
    with open(args.out, "w") as f:  # with the per-sweep trace and sweep times of every chain
        json.dump(result, f)
    figure = save(plot_bench_traces(trace, n), Path(args.out).with_suffix(".png"))
    a, b, c, d = (result[k] for k in ("a_first_sweep_with_target_major_types",
                                      "b_fraction_second_half_with_target_major_types", "c_convergence", "d_speed"))
    print(f"\n== summary ({n} sweeps x {args.chains} chains, {wall:.1f} s wall) ==")
    print(f"(a) first sweep with {args.target_types} major types per chain: {a['per_chain']}; all within "
          f"{args.within}: {a['all_within']}" + (f" ({a['note']})" if a["note"] else ""))
    print(f"(b) second half with exactly {args.target_types} major types: {b['overall']:.2f} "
          f"(per chain {[round(v, 2) for v in b['per_chain']]})")
    met = "not met" if c["seconds"] is None else f"{c['seconds']:.1f} s (sweep {c['sweeps']})"
    print(f"(c) R-hat/ESS criterion met at: {met}; last: {_fmt(c['last'])}")
    if c["per_chain_second_half"] is not None:
        for var, v in c["per_chain_second_half"].items():
            print(f"    {var} per chain (second half): mean {' / '.join(f'{m:.1f}' for m in v['mean'])}, "
                  f"ESS {' / '.join(f'{e:.0f}' for e in v['ess_bulk'])}")
    line = f"(d) {d['sweeps_per_second_per_chain']:.3f} sweeps/s per chain"
    if "comparison" in d:
        cmp_ = d["comparison"]
        line += (f"; speed runner: current {cmp_['current']['sweeps_per_second_per_chain']:.3f}, baseline "
                 f"{cmp_['baseline']['sweeps_per_second_per_chain']:.3f}, ratio "
                 f"{cmp_['ratio_current_over_baseline']:.2f}x")
    print(line + f"; load average {os.getloadavg()}")
    print(f"traces: {figure}")


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
