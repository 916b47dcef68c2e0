"""Synthetic breakfast tables (thesis Sec. 5.2.1) and the scene JSON format, with validation.

The generator is a hand-crafted process that is deliberately NOT the model of models/scene.py: covers sit at
seats along the table edges facing its centre, their layouts are fixed templates with small jitter, the fork of a
plate cover is left of the plate, right of the knife or absent (a bimodal, not Gaussian, part), and clutter
objects are scattered over the middle of the table. Coordinates are metres, the table is centred at the origin,
x along its width and y along its depth.

File format ``{"labels": [...], "scenes": [{"id", "table": {"width", "depth"}, "objects": [{"x", "y",
"label"}]}]}``; the truth lives in ``NAME.truth.json`` = ``{"scenes": [{"id", "objects": [{"cover", "type",
"part"}], "removed": [...]}]}``, aligned with the objects by position. Inference never reads the truth.
"""

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spatialzoo.data import default_path

LABELS = ("bowl", "spoon", "plate", "knife", "fork", "glass", "vase", "salt")
CLUTTER = ("vase", "salt")
# Cover templates in the cover frame: +x to the diner's right, +y from the diner towards the table centre.
CEREAL = (("bowl", (0.0, 0.0)), ("spoon", (0.11, -0.02)))
PLATE = (("plate", (0.0, 0.0)), ("knife", (0.15, 0.0)), ("glass", (0.16, 0.16)))
FORK_LEFT, FORK_RIGHT = (-0.15, 0.0), (0.21, 0.0)
DEFAULT_SEED = 20130501


@dataclass(frozen=True)
class Scene:
    """One table: its size and its objects (x, y in metres; labels as indices into ``SceneData.labels``)."""

    id: str
    width: float
    depth: float
    xy: np.ndarray  # (n, 2)
    labels: np.ndarray  # (n,) int

    @property
    def area(self) -> float:
        return self.width * self.depth

    @property
    def n_objects(self) -> int:
        return len(self.labels)


@dataclass(frozen=True)
class SceneData:
    """A validated scene file: the label vocabulary and the scenes in file order."""

    labels: tuple[str, ...]
    scenes: tuple[Scene, ...]

    @property
    def n_objects(self) -> int:
        return sum(s.n_objects for s in self.scenes)

    def to_json(self) -> dict:
        return {
            "labels": list(self.labels),
            "scenes": [
                {"id": s.id, "table": {"width": s.width, "depth": s.depth},
                 "objects": [{"x": round(float(x), 5), "y": round(float(y), 5), "label": self.labels[lab]}
                             for (x, y), lab in zip(s.xy, s.labels)]}
                for s in self.scenes
            ],
        }


def _number(value, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{field}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{field}: must be finite, got {value!r}")
    return float(value)


def validate(raw) -> SceneData:
    """Check a parsed scene file and return it as ``SceneData``; ValueError naming the field otherwise."""
    if not isinstance(raw, dict):
        raise ValueError(f"scene data: expected a JSON object, got {type(raw).__name__}")
    labels = raw.get("labels")
    if not isinstance(labels, list) or not labels or not all(isinstance(lab, str) for lab in labels):
        raise ValueError("labels: expected a non-empty list of strings")
    if len(set(labels)) != len(labels):
        raise ValueError("labels: contains duplicates")
    scenes_raw = raw.get("scenes")
    if not isinstance(scenes_raw, list):
        raise ValueError("scenes: expected a list of scenes")
    index = {lab: i for i, lab in enumerate(labels)}
    scenes, ids = [], set()
    for s, sc in enumerate(scenes_raw):
        where = f"scenes[{s}]"
        if not isinstance(sc, dict):
            raise ValueError(f"{where}: expected an object")
        sid = sc.get("id", str(s))
        if not isinstance(sid, str):
            raise ValueError(f"{where}.id: expected a string, got {sid!r}")
        if sid in ids:
            raise ValueError(f"{where}.id: duplicate scene id {sid!r}")
        ids.add(sid)
        table = sc.get("table")
        if not isinstance(table, dict):
            raise ValueError(f"{where}.table: missing table size (expected {{'width': w, 'depth': d}})")
        size = {}
        for key in ("width", "depth"):
            if key not in table:
                raise ValueError(f"{where}.table.{key}: missing table size")
            size[key] = _number(table[key], f"{where}.table.{key}")
            if size[key] <= 0:
                raise ValueError(f"{where}.table.{key}: must be positive, got {size[key]}")
        objects = sc.get("objects", [])
        if not isinstance(objects, list):
            raise ValueError(f"{where}.objects: expected a list")
        xy = np.zeros((len(objects), 2))
        labs = np.zeros(len(objects), dtype=np.int64)
        for i, ob in enumerate(objects):
            ow = f"{where}.objects[{i}]"
            if not isinstance(ob, dict):
                raise ValueError(f"{ow}: expected an object")
            for c, key in enumerate(("x", "y")):
                if key not in ob:
                    raise ValueError(f"{ow}.{key}: missing coordinate")
                xy[i, c] = _number(ob[key], f"{ow}.{key}")
            half = (size["width"] / 2, size["depth"] / 2)
            for c, key in enumerate(("x", "y")):
                if abs(xy[i, c]) > half[c] + 1e-9:
                    raise ValueError(f"{ow}.{key}: object outside its table ({key} = {xy[i, c]}, table spans "
                                     f"+-{half[c]})")
            lab = ob.get("label")
            if lab not in index:
                raise ValueError(f"{ow}.label: {lab!r} is not in \"labels\"")
            labs[i] = index[lab]
        scenes.append(Scene(sid, size["width"], size["depth"], xy, labs))
    return SceneData(tuple(labels), tuple(scenes))


def load(path: str | Path | None = None) -> SceneData:
    """Read and validate a scene file; ``None`` gives the shipped default training set."""
    path = default_path("scene_train.json") if path is None else Path(path)
    try:
        raw = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"data: no such file {str(path)!r}") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"data: {str(path)!r} is not valid JSON ({err})") from None
    return validate(raw)


def load_truth(path: str | Path) -> dict:
    """The truth file next to a data file (``NAME.truth.json`` for ``NAME.json``)."""
    path = Path(path)
    truth = path.with_name(path.name.removesuffix(".json") + ".truth.json")
    return json.loads(truth.read_text())


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _seats(width: float, depth: float) -> list[tuple[np.ndarray, float]]:
    """Seat points (cover centres, 0.16 m inside the edge) and cover orientations facing the table centre."""
    inset = 0.16
    per_side = max(1, int((width - 0.5) // 0.55) + 1)
    xs = np.linspace(-width / 2 + 0.3, width / 2 - 0.3, per_side) if per_side > 1 else np.array([0.0])
    seats = [(np.array([x, -depth / 2 + inset]), 0.0) for x in xs]
    seats += [(np.array([x, depth / 2 - inset]), math.pi) for x in xs]
    seats += [(np.array([width / 2 - inset, 0.0]), math.pi / 2), (np.array([-width / 2 + inset, 0.0]), -math.pi / 2)]
    return seats


def _cover(rng: np.random.Generator, kind: str) -> list[tuple[str, str, tuple[float, float]]]:
    """(part, label, offset) of one cover of the given kind, fork drawn left / right / absent."""
    if kind == "cereal":
        return [(lab, lab, off) for lab, off in CEREAL]
    parts = [(lab, lab, off) for lab, off in PLATE]
    u = rng.random()
    if u < 0.5:
        parts.append(("fork", "fork", FORK_LEFT))
    elif u < 0.75:
        parts.append(("fork", "fork", FORK_RIGHT))
    return parts


def generate_scene(rng: np.random.Generator, sid: str, min_plates: int = 0):
    """One synthetic table: (scene JSON dict, truth dict). 2-6 covers at distinct seats, 0-2 clutter objects."""
    while True:
        width, depth = float(rng.uniform(1.3, 2.0)), float(rng.uniform(0.8, 1.2))
        seats = _seats(width, depth)
        n_cov = int(rng.integers(2, min(6, len(seats)) + 1))
        kinds = ["cereal" if rng.random() < 0.5 else "plate" for _ in range(n_cov)]
        if kinds.count("plate") >= min_plates:
            break
    chosen = rng.choice(len(seats), size=n_cov, replace=False)
    objects, truth = [], []
    for cov, (seat, kind) in enumerate(zip(chosen, kinds)):
        centre, theta = seats[seat]
        centre = centre + rng.normal(0, 0.015, 2)
        theta = theta + rng.normal(0, 0.06)
        for part, lab, off in _cover(rng, kind):
            p = centre + _rot(theta) @ np.asarray(off) + rng.normal(0, 0.008, 2)
            objects.append((p, lab))
            truth.append({"cover": cov, "type": kind, "part": part})
    for _ in range(int(rng.integers(0, 3))):
        p = np.array([rng.uniform(-width / 2 + 0.3, width / 2 - 0.3), rng.uniform(-depth / 2 + 0.3, depth / 2 - 0.3)])
        lab = str(rng.choice(CLUTTER))
        objects.append((p, lab))
        truth.append({"cover": None, "type": "clutter", "part": lab})
    half = np.array([width / 2, depth / 2])
    for p, _ in objects:  # keep every object on the table (the loaders refuse anything else)
        np.clip(p, -half + 0.01, half - 0.01, out=p)
    order = rng.permutation(len(objects))
    scene = {"id": sid, "table": {"width": round(width, 4), "depth": round(depth, 4)},
             "objects": [{"x": round(float(objects[i][0][0]), 5), "y": round(float(objects[i][0][1]), 5),
                          "label": objects[i][1]} for i in order]}
    return scene, {"id": sid, "objects": [truth[i] for i in order], "removed": []}


def generate(n_scenes: int, seed: int, prefix: str = "s", min_plates: int = 0) -> tuple[dict, dict]:
    """A data set of ``n_scenes`` tables and its truth, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    pairs = [generate_scene(rng, f"{prefix}{k:02d}", min_plates=min_plates) for k in range(n_scenes)]
    return ({"labels": list(LABELS), "scenes": [p[0] for p in pairs]}, {"scenes": [p[1] for p in pairs]})


def remove_one_plate(data: dict, truth: dict, seed: int) -> tuple[dict, dict]:
    """The incomplete set: each scene with one plate (chosen at random) removed; the truth records it."""
    rng = np.random.default_rng(seed)
    data = json.loads(json.dumps(data))
    truth = json.loads(json.dumps(truth))
    for sc, tr in zip(data["scenes"], truth["scenes"]):
        plates = [i for i, ob in enumerate(sc["objects"]) if ob["label"] == "plate"]
        if not plates:
            continue
        i = int(rng.choice(plates))
        ob, t = sc["objects"].pop(i), tr["objects"].pop(i)
        tr["removed"].append({"x": ob["x"], "y": ob["y"], "label": ob["label"], "cover": t["cover"]})
    return data, truth


def write_defaults(folder: str | Path, seed: int = DEFAULT_SEED) -> list[Path]:
    """Write scene_train / scene_test / scene_incomplete (.json and .truth.json) into ``folder``."""
    folder = Path(folder)
    train = generate(25, seed, "train")
    test = generate(10, seed + 1, "test", min_plates=1)
    incomplete = remove_one_plate(*test, seed=seed + 2)
    paths = []
    for name, (data, truth) in (("train", train), ("test", test), ("incomplete", incomplete)):
        for suffix, obj in (("", data), (".truth", truth)):
            path = folder / f"scene_{name}{suffix}.json"
            path.write_text(json.dumps(obj, indent=1))
            paths.append(path)
    return paths


if __name__ == "__main__":
    import sys

    for p in write_defaults(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent / "default"):
        print(p)
