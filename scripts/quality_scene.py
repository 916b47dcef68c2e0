"""Quality of the exact scene sampler against held-out truth: the shipped data sets or a second generator's.

Fits the training set, parses the test set and completes the incomplete set with the learned types, then reports:

* the posterior of the number of types, and of the number of *major* types: types holding at least
  ``--major-fraction`` (10 %) of the cover instances that own objects, counted per draw from the posterior
  variables ``cover_of`` and ``type_of`` (the type id of an object's cover, -1 for noise); where the run has no
  ``type_of``, from the final state of every chain stored in the run (``zoo.scene.run_of(idata)["states"]``, one
  state per chain, so a much thinner posterior; the report says which source it used);
* the learned types against the true ones (``scene_compare.type_recovery``): per true type, the share of its
  covers in its commonest learned type and that type's purity, and the kinds of the major types per draw, so that
  a major type of clutter covers (the model's explanation of clutter that lies in groups) is told apart from a
  true type split in two;
* cover ARI on the training tables (``scene_compare.mean_ari``: sklearn's adjusted Rand index of ``cover_of``
  against the true covers, noise and clutter as singletons, per draw and scene, averaged) and on the test tables;
  and the same over the true covers' objects only (clutter left out);
* the model's score of the truth (``scene_compare.truth_log_joint``: the true structure, its poses and parts
  sampled with its covers and types fixed, at its best) against the posterior's mean log joint: where the
  posterior lies far above it, the model itself prefers other explanations (e.g. clutter as cover parts) and a
  low ARI is not the sampler's failure;
* completion: the fraction of removed objects of ``--recover-label`` (default: plate) recovered, i.e. a predicted
  missing object with p_missing >= 0.5 and that label with probability >= 0.5 within 10 cm of the true place,
  per chain, averaged over chains (``scene_compare.removed_recovered``), and the same by the number of objects
  left of the removed object's cover.

``--generator default`` uses the shipped data/default scene_{train,test,incomplete}.json (two cover types);
``--generator alt`` writes the second generator's sets (scripts/alt_scene_generator.py: three cover types, round
and long tables) into OUT/alt_data from ``--alt-seed`` and uses them; ``--generator banquet`` the third's
(scripts/banquet_scene_generator.py: one cover type in rows along long tables, 8-16 covers a table) into
OUT/banquet_data from ``--banquet-seed``. The targets printed at the end: the true number of types as major types
(2 default, 3 alt, 1 banquet), cover ARI >= 0.9 on the training tables, removed plates recovered (>=
``--target-recovered``).

    .venv/bin/python scripts/quality_scene.py --generator alt --chains 2 --draws 100 --warmup 200 --out quality_alt
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import spatialzoo
from spatialzoo.data import default_path
from spatialzoo.data import scene as sd
from spatialzoo.experiments.scene_compare import (
    mean_ari,
    plot_truth_score,
    removed_recovered,
    truth_log_joint,
    type_recovery,
)
from spatialzoo.figures import save
from spatialzoo.inference import arviz_bridge
from spatialzoo.zoo import RunSettings
from spatialzoo.zoo import scene as Z

sys.path.insert(0, str(Path(__file__).resolve().parent))
import alt_scene_generator as alt
import banquet_scene_generator as banquet

# --- major types ----------------------------------------------------------------------------------------------

def major_count(type_sizes, fraction: float) -> int:
    """Number of types holding at least ``fraction`` of the instances (``type_sizes``: instances per type)."""
    sizes = np.asarray(list(type_sizes), dtype=float)
    total = sizes.sum()
    return int(np.sum(sizes >= fraction * total)) if total > 0 else 0


def major_types_from_draws(cover_of, type_of, scene_of, fraction: float) -> np.ndarray:
    """Major types per draw, (chain, draw), from cover_of / type_of (chain, draw, object) and scene_of (object):
    an instance is a (scene, cover rank) pair owning objects; its type is the type_of of its objects."""
    cover_of, type_of = np.asarray(cover_of), np.asarray(type_of)
    scene_of = np.asarray(scene_of).astype(np.int64)
    out = np.zeros(cover_of.shape[:2], dtype=np.int64)
    for c in range(cover_of.shape[0]):
        for d in range(cover_of.shape[1]):
            cv, tp = cover_of[c, d].astype(np.int64), type_of[c, d].astype(np.int64)
            keep = cv >= 0
            keys = scene_of[keep] * (cv.max() + 2) + cv[keep]
            _, first = np.unique(keys, return_index=True)
            _, sizes = np.unique(tp[keep][first], return_counts=True)
            out[c, d] = major_count(sizes, fraction)
    return out


def major_types_from_structures(structures, fraction: float) -> list[int]:
    """Major types of each stored chain state (per scene lists of {"pose", "type", "parts"}); instances that own
    no object are not counted (as in ``major_types_from_draws``)."""
    out = []
    for st in structures:
        sizes: dict = {}
        for sc in st:
            for inst in sc:
                if inst["parts"]:
                    sizes[inst["type"]] = sizes.get(inst["type"], 0) + 1
        out.append(major_count(sizes.values(), fraction))
    return out


def major_types(idata, fraction: float) -> tuple[np.ndarray, str]:
    """(major types per draw or per chain, source) of a fit: ``type_of`` draws where the run has them."""
    post = idata.posterior
    if "type_of" in post:
        vals = major_types_from_draws(post["cover_of"].values, post["type_of"].values,
                                      idata.observed_data["scene_of"].values, fraction)
        return vals, "type_of draws"
    return np.array(major_types_from_structures(Z.run_of(idata)["states"], fraction)), \
        "final states (one per chain; the run has no type_of)"


def posterior_counts(values) -> dict:
    vals, counts = np.unique(np.asarray(values).ravel(), return_counts=True)
    return {int(v): int(c) for v, c in zip(vals, counts)}


# --- main -----------------------------------------------------------------------------------------------------

def data_paths(generator: str, out: Path, alt_seed: int, banquet_seed: int) -> dict:
    if generator == "default":
        return {name: default_path(f"scene_{name}.json") for name in ("train", "test", "incomplete")}
    if generator == "banquet":
        return banquet.write_sets(out / "banquet_data", banquet_seed)
    return alt.write_sets(out / "alt_data", alt_seed)


def true_types(truth: dict) -> int:
    return len({o["type"] for sc in truth["scenes"] for o in sc["objects"] if o["cover"] is not None})


def settings(args) -> RunSettings:
    return RunSettings(args.chains, args.draws, args.warmup, args.seed, progress=not args.no_progress,
                       workers=args.workers)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generator", choices=("default", "alt", "banquet"), default="default")
    ap.add_argument("--alt-seed", type=int, default=alt.DEFAULT_SEED)
    ap.add_argument("--banquet-seed", type=int, default=banquet.DEFAULT_SEED)
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--parse-draws", type=int, default=30)
    ap.add_argument("--parse-warmup", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None,
                    help="processes for the chains of fit and parse, where the code supports it (default: its own)")
    ap.add_argument("--major-fraction", type=float, default=0.10)
    ap.add_argument("--recover-label", default="plate")
    ap.add_argument("--target-ari", type=float, default=0.9)
    ap.add_argument("--target-recovered", type=float, default=0.8)
    ap.add_argument("--truth-sweeps", type=int, default=500,
                    help="sweeps that score the true structure, its covers and types fixed "
                         "(scene_compare.truth_log_joint)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("quality_scene"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    paths = data_paths(args.generator, args.out, args.alt_seed, args.banquet_seed)
    report = {"generator": args.generator, "data": {k: str(v) for k, v in paths.items()}}
    train = sd.load(paths["train"])
    train_truth = sd.load_truth(paths["train"])
    t0 = time.perf_counter()
    idata = Z.fit("exact", train, Z.M.SceneConfig(), settings(args))
    arviz_bridge.save(idata, args.out / "train.nc")
    report["train_seconds"] = time.perf_counter() - t0
    report["n_types_posterior"] = posterior_counts(idata.posterior["n_types"].values)
    majors, source = major_types(idata, args.major_fraction)
    report["major_types_posterior"] = posterior_counts(majors)
    counts = report["major_types_posterior"]
    report["major_types_mode"] = max(counts, key=counts.get)
    report["major_types_source"] = source
    report["true_types"] = true_types(train_truth)
    if "type_of" in idata.posterior:
        report["type_recovery"] = type_recovery(idata.posterior["cover_of"].values, idata.posterior["type_of"].values,
                                                train, train_truth, args.major_fraction)
    report["train_ari"] = mean_ari(idata.posterior["cover_of"].values, train, train_truth)
    report["train_ari_covers"] = mean_ari(idata.posterior["cover_of"].values, train, train_truth, covers_only=True)
    report["posterior_log_joint"] = float(idata.posterior["log_joint"].values.mean())
    report["truth_log_joint"] = truth_log_joint(train, train_truth, Z.M.SceneConfig(), args.truth_sweeps, args.seed)
    save(plot_truth_score(idata.posterior["log_joint"].values, report["truth_log_joint"]), args.out / "truth_score.png")
    Z.report({"exact": idata}, None, None, args.out)
    for name in ("test", "incomplete"):
        t1 = time.perf_counter()
        data = sd.load(paths[name])
        truth = sd.load_truth(paths[name])
        parsed, _, res = Z.parse(idata, data, args.parse_draws, args.parse_warmup, args.seed + 1,
                                       not args.no_progress, workers=args.workers, complete=name == "incomplete")
        report[f"{name}_ari"] = mean_ari(parsed.posterior["cover_of"].values, data, truth)
        report[f"{name}_ari_covers"] = mean_ari(parsed.posterior["cover_of"].values, data, truth, covers_only=True)
        if name == "incomplete":
            entries = Z.posterior_completion(res)  # averaged over the kept draws
            (args.out / "completion.json").write_text(json.dumps({"entries": entries}))
            report["recovered"] = removed_recovered(entries, truth, args.recover_label)
        report[f"{name}_seconds"] = time.perf_counter() - t1
    p_target = counts.get(report["true_types"], 0) / sum(counts.values())
    report["targets"] = {
        "major_types": {"target": report["true_types"], "mode": report["major_types_mode"],
                        "posterior_probability": p_target, "met": report["major_types_mode"] == report["true_types"]},
        "train_ari": {"target": f">= {args.target_ari}", "value": report["train_ari"],
                      "met": report["train_ari"] >= args.target_ari},
        "recovered": {"target": f">= {args.target_recovered} of removed {args.recover_label}s",
                      "value": report["recovered"]["mean"], "met": report["recovered"]["mean"] >= args.target_recovered},
    }
    report["settings"] = vars(args) | {"out": str(args.out)}
    (args.out / "quality.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    print(f"\n== targets ({args.generator} generator) ==")
    t = report["targets"]
    print(f"major types: mode {t['major_types']['mode']} (P = {p_target:.2f} at {report['true_types']}), target "
          f"{report['true_types']}: {'MET' if t['major_types']['met'] else 'MISSED'}   [{source}]")
    if "type_recovery" in report:
        rec = report["type_recovery"]
        print("learned types against the true ones (share of a true type's covers in its commonest learned type, "
              "that type's purity): " + ", ".join(f"{name} {v['recall']:.2f} ({v['purity']:.2f})"
                                                  for name, v in rec["types"].items()))
        print(f"  every true type the kind of exactly one major type: P = {rec['p_true_types_major']:.2f}; kinds "
              "of the major types: " + ", ".join(f"{k} {p:.2f}" for k, p in rec["major_kinds"].items()))
    print(f"cover ARI train {report['train_ari']:.3f} (test {report['test_ari']:.3f}), target >= {args.target_ari}: "
          f"{'MET' if t['train_ari']['met'] else 'MISSED'}")
    gap = report["posterior_log_joint"] - report["truth_log_joint"]
    print(f"cover ARI over the true covers' objects only (clutter left out): train {report['train_ari_covers']:.3f} "
          f"(test {report['test_ari_covers']:.3f})")
    print(f"log joint: posterior mean {report['posterior_log_joint']:.1f}, the true structure at its best "
          f"{report['truth_log_joint']:.1f} -> "
          + (f"the model prefers the sampled explanations by {gap:.0f} nats (a lower ARI is the model's answer, "
             "not the sampler's)" if gap > 0 else f"the truth scores {-gap:.0f} nats higher: the chains have not "
             "found it"))
    print(f"removed {args.recover_label}s recovered {report['recovered']['mean']:.2f} of "
          f"{report['recovered']['n_removed']}, target >= {args.target_recovered}: "
          f"{'MET' if t['recovered']['met'] else 'MISSED'}")
    print("  by the objects left of its cover: " + ", ".join(
        f"{n} left {hits}/{tries}" for n, (hits, tries) in report["recovered"]["by_objects_left"].items())
        + " (hits/tries summed over chains)")


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
