"""A second, different simulator of laid tables for the scene benchmarks (issue 10): three cover types.

It is neither the model of models/scene.py nor the simulator of data/scene.py; it only shares the file format
(``data.scene``: ``{"labels", "scenes": [{"id", "table": {"width", "depth"}, "objects": [{"x", "y", "label"}]}]}``
and ``NAME.truth.json`` = ``{"scenes": [{"id", "objects": [{"cover", "type", "part"}], "removed": [...]}]}``,
aligned with the objects by position), so every loader, ``mean_ari`` and ``plates_recovered`` read it unchanged.

How it differs from data/scene.py (rectangular 1.3-2.0 x 0.8-1.2 m tables, seats 0.16 m inside the four edges
facing the centre, two cover types as fixed templates with Gaussian jitter, clutter in the middle):

* Tables: half are **round** (diameter 1.0-1.5 m; the file holds the bounding square, ``width = depth =
  diameter``; the truth records ``"shape": "round"``) with seats at equal angles around the rim, facing the
  centre, and a random rotation of the whole seating; half are **long** (2.0-2.8 x 0.75-0.95 m) with seats on the
  two long sides only, staggered between the sides and facing straight across (not the centre). Each seat sits
  0.12-0.22 m inside the edge (uniform), its cover slides up to 4 cm along the edge, and the cover turns away
  from the seat's orientation by a uniform angle in +-0.25 rad.
* Three cover types, built from per-cover geometry rather than one template:
  - ``breakfast``: saucer, a cup on the saucer (1-cm scale, so cup and saucer nearly coincide), a teaspoon on the
    saucer's right rim; the whole cover sits right of the seat; the cup (5 %) or the teaspoon (15 %) is missing;
  - ``dinner``: a plate whose radius varies per cover (0.115-0.14 m), knife and fork at the plate radius + 3 cm
    right and left (so their distance from the plate co-varies, non-Gaussian jointly), the fork missing 30 % of
    the time, a glass above the knife 50 % of the time and a napkin left of the fork 25 %;
  - ``cereal`` (cereal/dessert): a bowl with a spoon right of it (cereal, 60 %), above it (dessert, 30 %) or
    absent (10 %), and a napkin left of it 70 % of the time.
  Labels overlap between types: ``spoon`` is the breakfast teaspoon and the cereal spoon, ``napkin`` belongs to
  dinner and cereal covers.
* Jitter laws: each object's offset gets Student-t noise (3 degrees of freedom, scale 6 mm, clipped at 4 cm),
  the cover position uniform noise; no Gaussian anywhere in the layout.
* Each table has a **theme** (breakfast or dinner) that sets its mix of cover types (breakfast tables: 55 %
  breakfast, 40 % cereal, 5 % dinner; dinner tables: 70 % dinner, 25 % dessert bowls, 5 % breakfast), so types are
  correlated within a table (the model's type CRP draws them independently).
* Clutter (optional, ``clutter`` rate): 0-3 objects among vase / candle / bread around the middle, and with
  probability 0.15 a stray spoon or cup lying near the centre (a cover label as noise).

The model differs again: it draws the number of covers from Pois(alpha_c |A|), their poses uniformly over the
(rectangular) table, types from a CRP and Gaussian parts from IBPs; here covers sit at seats on the rim with the
orientations of the seats, the count is bounded by the seats, and the part layout is the geometry above.

Truth per object: ``cover`` (cover index within its table, None for clutter), ``type`` (breakfast / dinner /
cereal / clutter) and ``part`` (saucer, cup, teaspoon, plate, knife, fork, glass, napkin, bowl, spoon, or the
clutter label). The incomplete set removes one dinner plate per table (every test table holds a dinner cover:
where its draw has none, one of its covers is laid as dinner instead) and records ``{"x", "y", "label", "cover",
"type"}`` in ``removed``.

    .venv/bin/python scripts/alt_scene_generator.py --out /tmp/alt_scene [--seed 20240610] [--plot /tmp/alt.png]
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np

from spatialzoo.data import scene as sd

LABELS = ("plate", "knife", "fork", "glass", "napkin", "cup", "saucer", "spoon", "bowl", "vase", "candle", "bread")
TYPES = ("breakfast", "dinner", "cereal")
CLUTTER = ("vase", "candle", "bread")
STRAY = ("spoon", "cup")
THEMES = {"breakfast": {"breakfast": 0.55, "cereal": 0.40, "dinner": 0.05},
          "dinner": {"dinner": 0.70, "cereal": 0.25, "breakfast": 0.05}}
DEFAULT_SEED = 20240610
T_DF, T_SCALE, T_CLIP = 3.0, 0.006, 0.04


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _facing(p: np.ndarray) -> float:
    """Cover orientation (the cover frame's +y pointing from p towards the table centre)."""
    return math.atan2(-p[1], -p[0]) - math.pi / 2


# --- tables and seats -----------------------------------------------------------------------------------------

def _round_table(rng):
    """Table dict and seats [(position, orientation)] of a round table (seats facing its centre)."""
    diameter = float(rng.uniform(1.0, 1.5))
    r = diameter / 2
    n_seats = max(3, int(2 * math.pi * (r - 0.17) // 0.55))
    phase = rng.uniform(0, 2 * math.pi)
    seats = []
    for k in range(n_seats):
        phi = phase + 2 * math.pi * k / n_seats + rng.uniform(-0.08, 0.08)
        inset = rng.uniform(0.12, 0.22)
        pos = np.array([(r - inset) * math.cos(phi), (r - inset) * math.sin(phi)])
        seats.append((pos, _facing(pos)))
    return {"shape": "round", "width": diameter, "depth": diameter}, seats


def _long_table(rng):
    """Table dict and seats of a long table: both long sides, staggered, facing straight across."""
    width, depth = float(rng.uniform(2.0, 2.8)), float(rng.uniform(0.75, 0.95))
    per_side = int((width - 0.2) // 0.6)
    span = (per_side - 1) * 0.6
    seats = []
    for side in (-1, 1):
        shift = rng.uniform(-0.15, 0.15)  # the two sides are staggered
        for k in range(per_side):
            x = float(np.clip(-span / 2 + 0.6 * k + shift, -width / 2 + 0.25, width / 2 - 0.25))
            pos = np.array([x, side * (depth / 2 - rng.uniform(0.12, 0.22))])
            seats.append((pos, 0.0 if side < 0 else math.pi))  # facing across the table, not its centre
    return {"shape": "long", "width": width, "depth": depth}, seats


# --- covers (cover frame: +x to the diner's right, +y towards the table centre) -------------------------------

def _cover_parts(rng, kind: str) -> list[tuple[str, str, tuple[float, float]]]:
    """(part, label, offset from the seat) of one cover."""
    if kind == "breakfast":
        sx, sy = 0.06, 0.04  # the saucer stands right of the seat
        parts = [("saucer", "saucer", (sx, sy))]
        if rng.random() >= 0.05:
            parts.append(("cup", "cup", (sx + 0.004, sy + 0.008)))
        if rng.random() >= 0.15:
            parts.append(("teaspoon", "spoon", (sx + 0.075, sy - 0.025)))
        return parts
    if kind == "dinner":
        r = rng.uniform(0.115, 0.14)
        parts = [("plate", "plate", (0.0, 0.0)), ("knife", "knife", (r + 0.03, -0.01))]
        has_fork = rng.random() >= 0.30
        if has_fork:
            parts.append(("fork", "fork", (-(r + 0.03), -0.01)))
        if rng.random() < 0.5:
            parts.append(("glass", "glass", (r + 0.04, r + 0.06)))
        if rng.random() < 0.25:
            parts.append(("napkin", "napkin", (-(r + (0.13 if has_fork else 0.07)), -0.02)))
        return parts
    # cereal / dessert
    parts = [("bowl", "bowl", (0.0, 0.02))]
    u = rng.random()
    if u < 0.6:
        parts.append(("spoon", "spoon", (0.10, 0.0)))
    elif u < 0.9:
        parts.append(("spoon", "spoon", (0.0, 0.14)))
    if rng.random() < 0.7:
        parts.append(("napkin", "napkin", (-0.14, -0.03)))
    return parts


def _t_jitter(rng) -> np.ndarray:
    return np.clip(T_SCALE * rng.standard_t(T_DF, 2), -T_CLIP, T_CLIP)


def _inside(p: np.ndarray, table: dict) -> np.ndarray:
    """Keep an object on the table (the circle of a round table; inside its bounding box for the loaders)."""
    margin = 0.01
    if table["shape"] == "round":
        r = table["width"] / 2 - margin
        norm = float(np.hypot(*p))
        if norm > r:
            p = p * (r / norm)
    half = np.array([table["width"], table["depth"]]) / 2 - margin
    return np.clip(p, -half, half)


def generate_scene(rng, sid: str, clutter: float = 1.0, min_dinner: int = 0):
    """One table: (scene JSON dict, truth dict). 2-7 covers at distinct seats, optional clutter."""
    table, seats = (_round_table if rng.random() < 0.5 else _long_table)(rng)
    theme = "breakfast" if rng.random() < 0.5 else "dinner"
    n_cov = int(rng.integers(max(2, min_dinner), min(7, len(seats)) + 1))
    probs = THEMES[theme]
    kinds = [str(k) for k in rng.choice(list(probs), size=n_cov, p=list(probs.values()))]
    others = [c for c, k in enumerate(kinds) if k != "dinner"]
    for c in others[:max(0, min_dinner - kinds.count("dinner"))]:  # test tables: lay a dinner cover if none
        kinds[c] = "dinner"
    chosen = rng.choice(len(seats), size=n_cov, replace=False)
    objects, truth = [], []
    for cov, (seat, kind) in enumerate(zip(chosen, kinds)):
        centre, face = seats[seat]
        along = _rot(face) @ np.array([1.0, 0.0])
        centre = centre + along * rng.uniform(-0.04, 0.04)
        theta = face + rng.uniform(-0.25, 0.25)
        for part, lab, off in _cover_parts(rng, kind):
            p = centre + _rot(theta) @ np.asarray(off) + _t_jitter(rng)
            objects.append((_inside(p, table), lab))
            truth.append({"cover": cov, "type": kind, "part": part})
    if clutter > 0:
        reach = 0.25 if table["shape"] == "round" else 0.2
        n_clutter = int(rng.integers(0, 4)) if rng.random() < clutter else 0
        for _ in range(n_clutter):
            lab = str(rng.choice(CLUTTER))
            p = np.array([rng.uniform(-1, 1) * (table["width"] / 2 - 0.35 if table["shape"] == "long" else reach),
                          rng.uniform(-reach, reach) * (0.5 if table["shape"] == "long" else 1.0)])
            objects.append((_inside(p, table), lab))
            truth.append({"cover": None, "type": "clutter", "part": lab})
        if rng.random() < 0.15 * clutter:
            lab = str(rng.choice(STRAY))
            p = rng.uniform(-0.12, 0.12, 2)
            objects.append((_inside(p, table), lab))
            truth.append({"cover": None, "type": "clutter", "part": lab})
    order = rng.permutation(len(objects))
    scene = {"id": sid, "table": {"width": round(table["width"], 4), "depth": round(table["depth"], 4)},
             "objects": [{"x": round(float(objects[i][0][0]), 5), "y": round(float(objects[i][0][1]), 5),
                          "label": objects[i][1]} for i in order]}
    return scene, {"id": sid, "shape": table["shape"], "theme": theme,
                   "objects": [truth[i] for i in order], "removed": []}


def generate(n_scenes: int, seed: int, prefix: str = "alt", clutter: float = 1.0,
             min_dinner: int = 0) -> tuple[dict, dict]:
    """A data set of ``n_scenes`` tables and its truth, reproducible from ``seed``; validated by data.scene."""
    rng = np.random.default_rng(seed)
    pairs = [generate_scene(rng, f"{prefix}{k:02d}", clutter, min_dinner) for k in range(n_scenes)]
    data = {"labels": list(LABELS), "scenes": [p[0] for p in pairs]}
    data = sd.validate(data).to_json()  # the same writer as data/scene.py (and a check of every field)
    return data, {"scenes": [p[1] for p in pairs]}


def remove_label(data: dict, truth: dict, seed: int, label: str = "plate", part_type: str | None = "dinner"):
    """The incomplete set: per table one object with ``label`` (of a cover of ``part_type`` when given), chosen at
    random, removed; the truth's ``removed`` records it. Tables without such an object stay as they are."""
    rng = np.random.default_rng(seed)
    data, truth = json.loads(json.dumps(data)), json.loads(json.dumps(truth))
    for sc, tr in zip(data["scenes"], truth["scenes"]):
        cand = [i for i, (ob, t) in enumerate(zip(sc["objects"], tr["objects"]))
                if ob["label"] == label and (part_type is None or t["type"] == part_type)]
        if not cand:
            continue
        i = int(rng.choice(cand))
        ob, t = sc["objects"].pop(i), tr["objects"].pop(i)
        tr["removed"].append({"x": ob["x"], "y": ob["y"], "label": ob["label"], "cover": t["cover"],
                              "type": t["type"]})
    return data, truth


def write_sets(folder, seed: int = DEFAULT_SEED, n_train: int = 25, n_test: int = 10,
               clutter: float = 1.0) -> dict:
    """scene_train / scene_test / scene_incomplete (.json and .truth.json) in ``folder``; returns name -> path of
    the data file (the truth sits next to it, as ``data.scene.load_truth`` expects)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    train = generate(n_train, seed, "train", clutter)
    test = generate(n_test, seed + 1, "test", clutter, min_dinner=1)
    return save_sets(folder, {"train": train, "test": test, "incomplete": remove_label(*test, seed=seed + 2)})


def save_sets(folder: Path, sets: dict) -> dict:
    """Write each name -> (data, truth) of ``sets`` as ``folder``/scene_NAME.json and scene_NAME.truth.json;
    returns name -> path of the data file."""
    out = {}
    for name, (data, truth) in sets.items():
        for suffix, obj in (("", data), (".truth", truth)):
            (folder / f"scene_{name}{suffix}.json").write_text(json.dumps(obj, indent=1))
        out[name] = folder / f"scene_{name}.json"
    return out


def summary(truth: dict) -> dict:
    """Counts of the truth: tables by shape, covers by type, objects, clutter, removed."""
    covers = {t: 0 for t in TYPES}
    shapes: dict = {}
    n_obj = n_clutter = n_removed = 0
    for sc in truth["scenes"]:
        shapes[sc.get("shape", "?")] = shapes.get(sc.get("shape", "?"), 0) + 1
        seen = {}
        for o in sc["objects"]:
            n_obj += 1
            if o["cover"] is None:
                n_clutter += 1
            else:
                seen[o["cover"]] = o["type"]
        for kind in seen.values():
            covers[kind] += 1
        n_removed += len(sc["removed"])
    return {"tables": len(truth["scenes"]), "shapes": shapes, "covers_by_type": covers, "objects": n_obj,
            "clutter": n_clutter, "removed": n_removed}


def plot_tables(data_path, path, n: int = 4) -> Path:
    """The first ``n`` tables of a data file with their true covers (colour: type; line: object to its cover's
    first object; grey: clutter); removed objects (incomplete sets) as red crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    data = sd.load(data_path)
    truth = sd.load_truth(data_path)
    colours = {"breakfast": "tab:orange", "dinner": "tab:blue", "cereal": "tab:green", "clutter": "0.5"}
    scenes = list(zip(data.scenes, truth["scenes"]))[:n]
    ncol = min(2, len(scenes))
    nrow = math.ceil(len(scenes) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.5 * ncol, 4.6 * nrow), squeeze=False)
    for ax, (sc, tr) in zip(axes.flat, scenes):
        if tr.get("shape") == "round":
            ax.add_patch(Circle((0, 0), sc.width / 2, fill=False, color="0.4"))
        ax.add_patch(Rectangle((-sc.width / 2, -sc.depth / 2), sc.width, sc.depth, fill=False, color="0.8", ls=":"))
        by_cover: dict = {}
        for i, o in enumerate(tr["objects"]):
            if o["cover"] is not None:
                by_cover.setdefault(o["cover"], []).append(i)
        for idx in by_cover.values():
            centre = sc.xy[idx].mean(0)
            for i in idx:
                ax.plot([centre[0], sc.xy[i, 0]], [centre[1], sc.xy[i, 1]], color=colours[tr["objects"][i]["type"]],
                        lw=1, alpha=0.6)
        for i, ((x, y), lab) in enumerate(zip(sc.xy, sc.labels)):
            kind = tr["objects"][i]["type"]
            ax.scatter([x], [y], s=22, color=colours[kind], zorder=3, marker="s" if kind == "clutter" else "o")
            ax.annotate(data.labels[lab], (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
        for rem in tr["removed"]:
            ax.scatter([rem["x"]], [rem["y"]], marker="x", color="red", s=50, zorder=4)
        ax.set_aspect("equal")
        ax.set_xlim(-sc.width / 2 - 0.05, sc.width / 2 + 0.05)
        ax.set_ylim(-sc.depth / 2 - 0.05, sc.depth / 2 + 0.05)
        types = [tr["objects"][idx[0]]["type"] for idx in by_cover.values()]
        ax.set_title(f"{sc.id} ({tr.get('shape')}, {tr.get('theme')} theme): "
                     + ", ".join(f"{types.count(t)} {t}" for t in TYPES if types.count(t)), fontsize=8)
    for ax in axes.flat[len(scenes):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=c, marker="o", ls="", label=k) for k, c in colours.items()]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for scene_{train,test,incomplete}[.truth].json")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--n-train", type=int, default=25)
    ap.add_argument("--n-test", type=int, default=10)
    ap.add_argument("--clutter", type=float, default=1.0, help="clutter rate in [0, 1] (0: no clutter)")
    ap.add_argument("--plot", type=Path, help="PNG of the first 4 training tables with their true covers")
    args = ap.parse_args()
    paths = write_sets(args.out, args.seed, args.n_train, args.n_test, args.clutter)
    for path in paths.values():
        print(path, json.dumps(summary(sd.load_truth(path))))
    if args.plot:
        print(plot_tables(paths["train"], args.plot))


if __name__ == "__main__":
    main()
