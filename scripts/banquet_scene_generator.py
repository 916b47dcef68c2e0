"""A third simulator of laid tables for the scene quality script (issue 10): banquet tables, many covers each.

Neither the model of models/scene.py nor the simulators of data/scene.py (rectangular tables with 2-6 covers
along all four edges) and scripts/alt_scene_generator.py (round and long tables with 2-7 covers); it shares only
their file format (``data.scene`` scene files and ``NAME.truth.json``), so every loader, ``mean_ari``,
``truth_log_joint`` and the completion scores read it unchanged.

What it tests: tables where covers of one type stand in rows, so an object has the objects of the next cover
(0.6-0.8 m along the row) and of the cover opposite (across the table) nearer than a cover's spread in the
model's part prior allows for. The default tables never have more than six covers; user data of a restaurant or
a conference dinner do.

* Tables: long, 3.0-5.0 m x 0.9-1.1 m, one row of seats along each long side at a uniform spacing of 0.6-0.8 m
  (as many as fit, 0.3 m from the ends), the two rows staggered by up to 0.15 m; every seat is laid (minus
  ``empty_seats``, 10 %). Each cover sits 0.15-0.2 m inside its edge, facing straight across, turned by a
  uniform angle in +-0.1 rad and slid up to 3 cm along the edge.
* One cover type, ``dinner``: plate (always), knife right of it and fork left of it at the plate radius
  (0.12-0.14 m per cover) + 3 cm, the fork missing 20 % of the time, a glass above the knife 70 % of the time;
  each object jittered by a uniform +-5 mm.
* Clutter: 0-3 candles or vases along the table's centre line, and bread baskets (label ``bread``) between
  covers with probability 0.3 per table.

Truth per object: ``cover`` (cover index within its table, None for clutter), ``type`` (dinner / clutter) and
``part`` (plate, knife, fork, glass, or the clutter label).

    .venv/bin/python scripts/banquet_scene_generator.py --out banquet_data --plot banquet.png
"""

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from spatialzoo.data import scene as sd
from spatialzoo.models.scene import rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import alt_scene_generator as alt  # its plate removal, its writer and its table figure

LABELS = ("plate", "knife", "fork", "glass", "candle", "vase", "bread")
DEFAULT_SEED = 20261217


def _seats(rng, width: float, depth: float) -> list[tuple[np.ndarray, float]]:
    """(position, orientation) of every seat: a row along each long side, facing across the table."""
    spacing = float(rng.uniform(0.6, 0.8))
    per_side = int((width - 0.6) // spacing) + 1
    span = (per_side - 1) * spacing
    seats = []
    for side in (-1, 1):
        shift = float(rng.uniform(-0.15, 0.15)) if side > 0 else 0.0
        for k in range(per_side):
            x = float(np.clip(-span / 2 + spacing * k + shift, -width / 2 + 0.3, width / 2 - 0.3))
            seats.append((np.array([x, side * (depth / 2 - rng.uniform(0.15, 0.2))]), 0.0 if side < 0 else math.pi))
    return seats


def _dinner(rng) -> list[tuple[str, tuple[float, float]]]:
    """(part, offset in the cover frame: +x to the diner's right, +y towards the table's middle) of one cover."""
    r = float(rng.uniform(0.12, 0.14))
    parts = [("plate", (0.0, 0.0)), ("knife", (r + 0.03, -0.01))]
    if rng.random() >= 0.2:
        parts.append(("fork", (-(r + 0.03), -0.01)))
    if rng.random() < 0.7:
        parts.append(("glass", (r + 0.04, r + 0.06)))
    return parts


def generate_scene(rng, sid: str, empty_seats: float = 0.1):
    """One banquet table: (scene JSON dict, truth dict)."""
    width, depth = float(rng.uniform(3.0, 5.0)), float(rng.uniform(0.9, 1.1))
    objects, truth = [], []
    laid = [seat for seat in _seats(rng, width, depth) if rng.random() >= empty_seats]
    for cov, (seat, face) in enumerate(laid):
        centre = seat + rotation(face) @ np.array([rng.uniform(-0.03, 0.03), 0.0])
        theta = face + rng.uniform(-0.1, 0.1)
        for part, off in _dinner(rng):
            objects.append(centre + rotation(theta) @ np.asarray(off) + rng.uniform(-0.005, 0.005, 2))
            truth.append({"cover": cov, "type": "dinner", "part": part, "label": part})
    for _ in range(int(rng.integers(0, 4))):
        lab = str(rng.choice(("candle", "vase")))
        objects.append(np.array([rng.uniform(-width / 2 + 0.4, width / 2 - 0.4), rng.uniform(-0.05, 0.05)]))
        truth.append({"cover": None, "type": "clutter", "part": lab, "label": lab})
    if rng.random() < 0.3:
        objects.append(np.array([rng.uniform(-width / 2 + 0.4, width / 2 - 0.4), rng.uniform(-0.2, 0.2)]))
        truth.append({"cover": None, "type": "clutter", "part": "bread", "label": "bread"})
    order = rng.permutation(len(objects))
    scene = {"id": sid, "table": {"width": round(width, 4), "depth": round(depth, 4)},
             "objects": [{"x": round(float(objects[i][0]), 5), "y": round(float(objects[i][1]), 5),
                          "label": truth[i]["label"]} for i in order]}
    return scene, {"id": sid, "shape": "long", "theme": "banquet", "objects": [{k: truth[i][k] for k in ("cover", "type", "part")}
                                                            for i in order], "removed": []}


def generate(n_scenes: int, seed: int, prefix: str = "banquet") -> tuple[dict, dict]:
    """A data set of ``n_scenes`` tables and its truth, reproducible from ``seed``; validated by data.scene."""
    rng = np.random.default_rng(seed)
    pairs = [generate_scene(rng, f"{prefix}{k:02d}") for k in range(n_scenes)]
    data = sd.validate({"labels": list(LABELS), "scenes": [p[0] for p in pairs]}).to_json()
    return data, {"scenes": [p[1] for p in pairs]}


def write_sets(folder, seed: int = DEFAULT_SEED, n_train: int = 6, n_test: int = 3) -> dict:
    """scene_train / scene_test / scene_incomplete (.json and .truth.json) in ``folder``, as
    ``alt_scene_generator.write_sets`` writes them (the incomplete set: one plate removed per table); returns
    name -> path of the data file."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    test = generate(n_test, seed + 1, "test")
    return alt.save_sets(folder, {"train": generate(n_train, seed, "train"), "test": test,
                                  "incomplete": alt.remove_label(*test, seed=seed + 2, label="plate",
                                                                 part_type="dinner")})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for scene_{train,test,incomplete}[.truth].json")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--n-train", type=int, default=6)
    ap.add_argument("--n-test", type=int, default=3)
    ap.add_argument("--plot", type=Path, help="PNG of the first 4 training tables with their true covers")
    args = ap.parse_args()
    paths = write_sets(args.out, args.seed, args.n_train, args.n_test)
    truth = sd.load_truth(paths["train"])
    covers = [len({o["cover"] for o in sc["objects"] if o["cover"] is not None}) for sc in truth["scenes"]]
    print(f"wrote {', '.join(str(p) for p in paths.values())}; covers per training table {covers}")
    if args.plot:
        print(f"wrote {alt.plot_tables(paths['train'], args.plot)}")


if __name__ == "__main__":
    main()
