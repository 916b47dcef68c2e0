"""Benchmark: how fast exact scene chains leave the clutter-as-covers explanation (issue 10, total_covers R-hat).

On the 25 default training tables the 25 clutter objects (salt shakers, vases) are explained either as extra parts
of the two cover types (total_covers about 93-95) or as covers of clutter-only types (total_covers about 97-106),
and a chain that found the second keeps it for hundreds of sweeps (README). This script starts ``--chains`` (8)
chains from one such state (``scripts/fixtures/scene_clutter_as_covers.json``, ``scene.structure_of`` of sweep 400
of chain 0 of the bench protocol at seed 5: a type of 6 single-vase covers and two small mixed types, no clutter
part in the cover types) under each setting of ``--settings`` and reports, per setting,

(a) the fraction of sweeps after the first ``--skip`` (50) with total_covers >= ``--threshold`` (97), per chain
    and its mean; a one-sided Mann-Whitney U test (scipy) of the first setting's per-chain fractions against each
    other's being smaller;
(b) the mean number of up-crossings of the threshold per chain after ``--skip`` (how fast total_covers moves
    between the two explanations), and block means of total_covers over ``--block`` (50) sweeps, over all chains;
(c) seconds per sweep (the mean over the setting's chains, measured alike in this run).

A setting ``a:b`` runs ``inference.scene.sweep`` with ``SINGLE_TRIES = a`` single-object birth-or-death moves per
scene and ``SINGLE_TYPE_TRIES = b`` single-type birth-or-death moves per global round (default settings: ``1:1``,
the sampler's, and ``4:2``). Chain c uses the c-th seed of ``SeedSequence(--seed)`` under every setting. Chains
run in a process pool of ``--workers`` (default: the machine's cores). Writes ``--out`` (JSON) and a figure beside
it (suffix .png): every chain's total_covers, one panel per setting.

    .venv/bin/python scripts/bench_scene_regimes.py --out /tmp/regimes.json
"""

import argparse
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu
from tqdm import tqdm

import spatialzoo
from spatialzoo.data import scene as sd
from spatialzoo.figures import save
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "scene_clutter_as_covers.json"


def _setting(text: str) -> tuple:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a:b with two integers") from None
    if a < 1 or b < 1:
        raise argparse.ArgumentTypeError(f"{text!r} needs both tries >= 1")
    return a, b


def _chain(job) -> tuple:
    """One chain from the fixture: (setting, chain, total_covers per sweep, seconds per sweep)."""
    setting, c, seq, sweeps, start = job
    spatialzoo.enable_x64()
    I.SINGLE_TRIES, I.SINGLE_TYPE_TRIES = setting
    data = sd.load(None)
    problem = I.make_problem(sd.SceneData(data.labels, data.scenes[:25]), M.SceneConfig())
    state = I.state_from_structure(problem, start)
    rng = np.random.default_rng(seq)
    covers, t = [], time.perf_counter()
    for _ in range(sweeps):
        state = I.sweep(rng, problem, state)
        covers.append(sum(len(sc.instances) for sc in state.scenes))
    return setting, c, covers, (time.perf_counter() - t) / sweeps


def _figure(settings, results, threshold, path):
    import matplotlib.pyplot as plt

    _, axes = plt.subplots(1, len(settings), figsize=(4.5 * len(settings), 3.2), sharey=True, squeeze=False)
    for ax, s in zip(axes[0], settings):
        for covers in results[s]["covers"]:
            ax.plot(covers, lw=0.8, alpha=0.7)
        ax.axhline(threshold, color="k", ls="--", lw=0.8)
        ax.set(title=f"SINGLE_TRIES {s[0]}, SINGLE_TYPE_TRIES {s[1]}", xlabel="sweep")
    axes[0][0].set_ylabel("total_covers")
    return save(axes[0][0], path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", nargs="+", type=_setting, default=[(1, 1), (4, 2)])
    ap.add_argument("--chains", type=int, default=8)
    ap.add_argument("--sweeps", type=int, default=200)
    ap.add_argument("--skip", type=int, default=50)
    ap.add_argument("--block", type=int, default=50)
    ap.add_argument("--threshold", type=float, default=97)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    for name in ("chains", "sweeps", "block", "workers"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if not 0 <= args.skip < args.sweeps:
        ap.error("--skip must lie in [0, --sweeps)")
    settings = list(dict.fromkeys(args.settings))
    start = json.loads(FIXTURE.read_text())
    seqs = np.random.SeedSequence(args.seed).spawn(args.chains)
    jobs = [(s, c, seqs[c], args.sweeps, start) for c in range(args.chains) for s in settings]
    load = {"start": os.getloadavg()}
    out = {s: {"covers": [None] * args.chains, "seconds": [None] * args.chains} for s in settings}
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for s, c, covers, secs in tqdm(pool.imap_unordered(_chain, jobs), total=len(jobs), desc="chains"):
            out[s]["covers"][c], out[s]["seconds"][c] = covers, secs
    load["end"] = os.getloadavg()
    report = {"settings": {}, "load_average": load, "args": {k: str(v) for k, v in vars(args).items()}}
    first, fractions = settings[0], {}
    for s in settings:
        tc = np.array(out[s]["covers"], dtype=float)
        above = tc[:, args.skip:] >= args.threshold
        frac = fractions[s] = above.mean(axis=1)
        row = {"fraction_per_chain": frac.round(3).tolist(), "fraction_mean": float(frac.mean()),
               "up_crossings_mean": float(np.sum(above[:, 1:] & ~above[:, :-1], axis=1).mean()),
               "block_means": [float(tc[:, a:a + args.block].mean()) for a in range(0, args.sweeps, args.block)],
               "seconds_per_sweep": float(np.mean(out[s]["seconds"])), "covers": out[s]["covers"]}
        if s != first:
            row["p_smaller_than_first"] = float(mannwhitneyu(fractions[first], frac, alternative="greater").pvalue)
        report["settings"][f"{s[0]}:{s[1]}"] = row
    args.out.write_text(json.dumps(report, indent=1))
    fig = _figure(settings, out, args.threshold, args.out.with_suffix(".png"))
    secs0 = report["settings"][f"{first[0]}:{first[1]}"]["seconds_per_sweep"]
    print(f"== total_covers >= {args.threshold:g} after sweep {args.skip}, {args.chains} chains x {args.sweeps} "
          f"sweeps from {FIXTURE.name} (load average {load['start'][0]:.2f} -> {load['end'][0]:.2f}) ==")
    for key, row in report["settings"].items():
        test = f", p (smaller than {first[0]}:{first[1]}) = {row['p_smaller_than_first']:.3f}" \
            if "p_smaller_than_first" in row else ""
        print(f"{key}: fraction {row['fraction_mean']:.2f} (per chain {row['fraction_per_chain']}){test}; "
              f"{row['up_crossings_mean']:.1f} up-crossings of the threshold per chain")
        print(f"     block means {[round(v, 1) for v in row['block_means']]}; "
              f"{row['seconds_per_sweep']:.3f} s per sweep ({row['seconds_per_sweep'] / secs0:.2f}x the first)")
    print(f"figure: {fig}")


if __name__ == "__main__":
    main()
