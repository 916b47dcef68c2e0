"""Quality of the exact scene sampler against the held-out truth of the shipped data sets.

Fits the training set, parses the test set and completes the incomplete set with the learned types, then reports:
adjusted Rand index (sklearn) of cover_of against the true covers (noise and clutter as singletons), per draw and
scene, averaged; the posterior of the number of types; and the fraction of removed plates recovered (a predicted
missing object with p_missing >= 0.5 labelled plate with probability >= 0.5 within 10 cm of the true place).

    .venv/bin/python scripts/quality_scene.py --chains 2 --draws 100 --warmup 200 --out quality_scene
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from spatialzoo.data import default_path
from spatialzoo.data import scene as sd
from spatialzoo.inference import arviz_bridge
from spatialzoo.zoo import RunSettings
from spatialzoo.zoo import scene as Z
from spatialzoo.zoo.scene_compare import mean_ari, plates_recovered


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--parse-draws", type=int, default=30)
    ap.add_argument("--parse-warmup", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("quality_scene"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    report = {}
    train = sd.load(None)
    t0 = time.perf_counter()
    idata = Z.fit("exact", train, Z.M.SceneConfig(), RunSettings(args.chains, args.draws, args.warmup, args.seed))
    arviz_bridge.save(idata, args.out / "train.nc")
    report["train_seconds"] = time.perf_counter() - t0
    types = idata.posterior["n_types"].values.ravel()
    vals, counts = np.unique(types, return_counts=True)
    report["n_types_posterior"] = {int(v): int(c) for v, c in zip(vals, counts)}
    report["n_types_mode"] = int(vals[np.argmax(counts)])
    report["train_ari"] = mean_ari(idata.posterior["cover_of"].values, train,
                                   sd.load_truth(default_path("scene_train.json")))
    Z.plot({"exact": idata}, None, None, args.out)
    for name in ("test", "incomplete"):
        data = sd.load(default_path(f"scene_{name}.json"))
        truth = sd.load_truth(default_path(f"scene_{name}.json"))
        parsed, problem, res = Z.parse(idata, data, args.parse_draws, args.parse_warmup, args.seed + 1)
        report[f"{name}_ari"] = mean_ari(parsed.posterior["cover_of"].values, data, truth)
        if name == "incomplete":
            first = len(problem.data.scenes) - len(data.scenes)
            entries = Z.completion(problem, res.final_states, first)
            (args.out / "completion.json").write_text(json.dumps({"entries": entries}))
            report["plates_recovered"] = plates_recovered(entries, truth)
    report["settings"] = vars(args) | {"out": str(args.out)}
    (args.out / "quality.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
