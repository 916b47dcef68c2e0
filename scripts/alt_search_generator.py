"""A second, different simulator of supermarkets for the Chapter 4 checks (issue 13).

It is not the generator of data/search.py; it shares only the file format ``spatialzoo.search.market/1`` and the
product catalogue (``data.search.PRODUCTS``: names and coarse categories must agree across markets for anything
to be learned), so ``spatialzoo search run`` and ``search evaluate`` read its markets unchanged.

How it differs from data/search.py (gondolas running front to back from one front corner entrance, grocery along
the entrance wall and the first gondola column, counters on the left or back wall, near-exit categories, products
in equal shares of a zone walked face by face, 8 % second placements in the same zone):

* Layout: gondola **rows run left to right** (horizontal aisles), one or two segments per row split by a cross
  aisle; a wide front main aisle; the **entrance in the middle of the front**, the exit and checkouts to one side
  (mirrored at random); **end caps** (one shelf facing the vertical aisle) at both ends of every gondola segment.
* Zones: the whole first row (both faces) is fruit & vegetables; counters along one half of the back wall, the
  freezers along the other half and on the back face of the last row; cooling shelves along the back three
  quarters of one side wall; everything else is normal shelving.
* Placement: the normal categories come in **affinity groups** kept together in every market (breakfast, coffee &
  tea, baking | pasta & rice, spices & sauces, canned food, instant meals | sweets, snacks | beverages, alcohol |
  hygiene, household), the groups in random order and each group's order reversed at random; shelves are filled
  **aisle by aisle** (both faces of a corridor together, ordered along it, alternating direction), each product
  taking a **random width** (log-normal shares) of the zone; every end cap holds 1-3 **promotions** drawn from the
  whole normal assortment (a product's second place far from its category).
* Assortment: each core product is missing with probability 3 % and each optional one present with probability
  0.4, so markets share fewer products than the shipped ones.
* Units: gondola faces split into units of 4-7 shelves, walls at zone changes and every 5-8 shelves, every end cap
  is its own unit.

    .venv/bin/python scripts/alt_search_generator.py --out FOLDER [--n 5] [--seed 100] [--small]

writes ``FOLDER/alt-SEED.json`` for the seeds SEED, SEED+1, ...; ``--small`` makes two-row markets with one short
segment (for fast tests).
"""

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from spatialzoo.data import search as ds

SHELF_DEPTH = 0.6
AFFINITY = (("breakfast", "coffee & tea", "baking"),
            ("pasta & rice", "spices & sauces", "canned food", "instant meals"),
            ("sweets", "snacks"), ("beverages", "alcohol"), ("hygiene", "household"))


def generate(seed: int, name: str | None = None, small: bool = False) -> dict:
    """The JSON object of one market (format ``data.search.FORMAT``), validated by ``market_from_json``."""
    rng = np.random.default_rng(seed)
    raw = _layout(rng, small)
    raw.update({"format": ds.FORMAT, "name": name or f"alt-{seed}", "seed": int(seed)})
    ds.market_from_json(raw)
    return raw


def _layout(rng, small: bool) -> dict:
    n_rows = 2 if small else int(rng.integers(4, 7))
    n_seg = 1 if small else int(rng.integers(1, 3))
    seg_len = [6] if small else [int(rng.integers(9, 15)) for _ in range(n_seg)]
    half = float(rng.uniform(1.8, 2.5)) / 2
    main_half = 1.4
    mirror = bool(rng.random() < 0.5)
    cooling_left = bool(rng.random() < 0.5)
    counters_left = bool(rng.random() < 0.5)

    # x: left wall | aisle | cap, faces, cap | aisle | ... | right wall
    aisle_x = [SHELF_DEPTH + half]
    seg_x = []                                       # (x of the left cap face, x of the right cap face)
    for length in seg_len:
        x0 = aisle_x[-1] + half
        x1 = x0 + SHELF_DEPTH + length + SHELF_DEPTH
        seg_x.append((x0, x1))
        aisle_x.append(x1 + half)
    width = aisle_x[-1] + half + SHELF_DEPTH
    # y: front area | front main aisle | row, corridor, row, ... | back aisle | back wall
    corridor_y = [6.0]
    row_y = []                                       # y of the lower face of each row (body is 1.2 m deep)
    for r in range(n_rows):
        b0 = corridor_y[-1] + (main_half if r == 0 else half)
        row_y.append(b0)
        corridor_y.append(b0 + 2 * SHELF_DEPTH + half)
    back_face = corridor_y[-1] + half
    height = back_face + SHELF_DEPTH

    nodes: list[dict] = []
    edges: set = set()

    def add_node(x, y, main=False, wall=False, side=False, on=None):
        nodes.append({"x": float(x), "y": float(y), "main": main, "wall": wall, "side": side, "on": on})
        return len(nodes) - 1

    def link(a, b):
        edges.update({(a, b), (b, a)})

    corridor_nodes = []                              # per corridor: node ids sorted by x
    for j, cy in enumerate(corridor_y):
        main = j in (0, n_rows)
        xs = [aisle_x[0]]
        for k, length in enumerate(seg_len):
            n_mid = max(1, round((aisle_x[k + 1] - aisle_x[k]) / 3.5) - 1)
            xs += list(np.linspace(aisle_x[k], aisle_x[k + 1], n_mid + 2)[1:])
        ids = [add_node(x, cy, main=main, wall=j == n_rows, side=not main, on=("c", j)) for x in xs]
        for a, b in itertools.pairwise(ids):
            link(a, b)
        corridor_nodes.append(ids)
    aisle_nodes = {k: [] for k in range(len(aisle_x))}
    for k, ax in enumerate(aisle_x):
        wall = k in (0, len(aisle_x) - 1)
        col = [next(v for v in ids if abs(nodes[v]["x"] - ax) < 1e-9) for ids in corridor_nodes]
        for j, (a, b) in enumerate(itertools.pairwise(col)):
            mid = add_node(ax, (corridor_y[j] + corridor_y[j + 1]) / 2, main=not wall, wall=wall, on=("a", k))
            link(a, mid)
            link(mid, b)
        aisle_nodes[k] = col
    front = corridor_nodes[0]
    ent_front = min(front, key=lambda v: abs(nodes[v]["x"] - width / 2))
    exit_front = min((v for v in front if nodes[v]["x"] > nodes[ent_front]["x"] + 1.5),
                     key=lambda v: abs(nodes[v]["x"] - (width - 4.0)), default=front[-1])
    entrance = add_node(nodes[ent_front]["x"], 0.8, wall=True)
    checkout = add_node(nodes[exit_front]["x"], 3.4)
    exit_ = add_node(nodes[exit_front]["x"], 0.8)
    link(entrance, ent_front)
    link(exit_front, checkout)
    link(checkout, exit_)
    ex = nodes[exit_front]["x"]
    obstacles = [[(x0, 2.3), (x0 + 1.0, 2.3), (x0 + 1.0, 4.5), (x0, 4.5)]
                 for x0 in (ex + 0.8, ex + 2.4, ex - 1.8) if x0 > nodes[ent_front]["x"] + 0.8 and x0 + 1.0 < width]

    # shelves: x, y, theta (facing), type, unit key, the line it faces (for the access node), fill order key
    shelves: list[dict] = []

    def shelf(x, y, theta, kind, ukey, on, order):
        shelves.append({"x": float(x), "y": float(y), "theta": float(theta), "type": kind, "ukey": ukey,
                        "on": on, "order": order})

    for r, b0 in enumerate(row_y):
        for k, ((x0, x1), length) in enumerate(zip(seg_x, seg_len)):
            xs = x0 + SHELF_DEPTH + 0.5 + np.arange(length)
            cuts = _split(length, 4, 7, rng)
            for face, (y, theta, j) in enumerate(((b0, -np.pi / 2, r), (b0 + 2 * SHELF_DEPTH, np.pi / 2, r + 1))):
                if r == 0:
                    kind = "grocery"
                elif r == n_rows - 1 and face == 1:
                    kind = "freezer"
                else:
                    kind = "normal"
                for i, x in enumerate(xs):
                    shelf(x, y, theta, kind, ("g", r, k, face, cuts[i]), ("c", j), (j, x))
            yc = b0 + SHELF_DEPTH
            shelf(x0, yc, np.pi, "cap", ("cap", r, k, 0), ("a", k), None)
            shelf(x1, yc, 0.0, "cap", ("cap", r, k, 1), ("a", k + 1), None)
    wall_y = np.arange(corridor_y[0] - 1.0, back_face - SHELF_DEPTH - 0.4, 1.0)
    cool_from = corridor_y[0] + 0.25 * (back_face - corridor_y[0])
    for left in (True, False):
        kinds = ["cooling" if (left == cooling_left and y >= cool_from) else "normal" for y in wall_y]
        x, theta = (SHELF_DEPTH, 0.0) if left else (width - SHELF_DEPTH, np.pi)
        k_aisle = 0 if left else len(aisle_x) - 1
        cuts = _split_runs(kinds, 5, 8, rng)
        for y, kind, c in zip(wall_y, kinds, cuts):
            shelf(x, y, theta, kind, ("w", left, c), ("a", k_aisle), (100 + (0 if left else 1), y))
    back_x = np.arange(SHELF_DEPTH + 0.5, width - SHELF_DEPTH - 0.4, 1.0)
    kinds = ["counter" if ((x < width / 2) == counters_left) else "freezer" for x in back_x]
    for x, kind, c in zip(back_x, kinds, _split_runs(kinds, 5, 8, rng)):
        shelf(x, back_face, -np.pi / 2, kind, ("b", c), ("c", n_rows), (102, x))

    # products
    present = [p for p in ds.PRODUCTS if rng.random() < (0.97 if p[4] else 0.4)]
    by_type = {t: [p for p in present if p[3] == t] for t in ds.SHELF_TYPES}
    groups = [list(g) if rng.random() < 0.5 else list(g)[::-1] for g in AFFINITY]
    rng.shuffle(groups)
    cat_rank = {c: i for i, c in enumerate(c for g in groups for c in g)}
    contents = [[] for _ in shelves]
    for kind, prods in by_type.items():
        idx = [i for i, s in enumerate(shelves) if s["type"] == kind]
        if not prods:
            continue
        if not idx:
            raise RuntimeError(f"layout produced no {kind} shelves")
        if kind == "normal":
            prods = sorted(prods, key=lambda p: (cat_rank[p[1]], rng.random()))
        else:
            cats = list(dict.fromkeys(p[1] for p in prods))
            rng.shuffle(cats)
            prods = sorted(prods, key=lambda p: (cats.index(p[1]), rng.random()))
        idx = _aisle_order(idx, shelves)
        _fill([contents[i] for i in idx], [p[0] for p in prods], rng)
    normal = [p[0] for p in by_type["normal"]]
    for i, s in enumerate(shelves):
        if s["type"] == "cap":
            contents[i] = list(rng.choice(normal, size=int(rng.integers(1, 4)), replace=False))
            s["type"] = "normal"

    node_xy = np.array([[n["x"], n["y"]] for n in nodes])
    access = []
    for s in shelves:
        line, k = s["on"]                            # the corridor or vertical aisle the shelf faces
        cand = [v for v, n in enumerate(nodes) if n["on"] == s["on"]
                or (line == "a" and n["on"] is not None and n["on"][0] == "c" and abs(n["x"] - aisle_x[k]) < 1e-9)]
        d = np.linalg.norm(node_xy[cand] - [s["x"], s["y"]], axis=1)
        access.append(int(cand[int(np.argmin(d))]))
    units: dict = {}
    unit_ids = [units.setdefault(s["ukey"], len(units)) for s in shelves]
    flip = (lambda x: width - x) if mirror else (lambda x: x)
    present_names = {n for c in contents for n in c}
    return {
        "size": [float(width), float(height)],
        "products": [{"name": p[0], "category": p[1], "edible": p[2], "shelf_type": p[3]} for p in present
                     if p[0] in present_names],
        "nodes": [{"x": round(flip(n["x"]), 3), "y": round(n["y"], 3), "main": n["main"], "wall": n["wall"],
                   "side": n["side"]} for n in nodes],
        "edges": sorted([list(e) for e in edges]),
        "landmarks": {"entrance": entrance, "exit": exit_, "back": corridor_nodes[-1][len(corridor_nodes[-1]) // 2]},
        "shelves": [{"x": round(flip(s["x"]), 3), "y": round(s["y"], 3),
                     "theta": round(float(np.pi - s["theta"] if mirror else s["theta"]), 4), "type": s["type"],
                     "unit": u, "access": a, "products": list(dict.fromkeys(c))}
                    for s, u, a, c in zip(shelves, unit_ids, access, contents)],
        "obstacles": [[[round(flip(x), 3), y] for x, y in o] for o in obstacles],
    }


def _split(n: int, lo: int, hi: int, rng) -> list[int]:
    """Unit index of each of ``n`` shelves in a row: runs of ``lo``-``hi`` shelves."""
    out, u = [], 0
    while len(out) < n:
        out += [u] * int(rng.integers(lo, hi + 1))
        u += 1
    return out[:n]


def _split_runs(kinds, lo, hi, rng) -> list[int]:
    """Unit index along a wall: a new unit at every change of shelf type and every ``lo``-``hi`` shelves."""
    out, u, count, limit = [], 0, 0, int(rng.integers(lo, hi + 1))
    for k, kind in enumerate(kinds):
        if k and (kind != kinds[k - 1] or count >= limit):
            u, count, limit = u + 1, 0, int(rng.integers(lo, hi + 1))
        out.append(u)
        count += 1
    return out


def _aisle_order(idx, shelves):
    """Shelves in filling order: corridor by corridor (both faces together, along the corridor, alternating
    direction), then the walls along their length."""
    def key(i):
        line, pos = shelves[i]["order"]
        return line, pos if line % 2 == 0 or line >= 100 else -pos
    return sorted(idx, key=key)


def _fill(shelf_contents, names, rng) -> None:
    """Give each product a contiguous run of the ordered shelves, its length a log-normal share of the zone;
    every shelf gets the products overlapping it by at least a fifth of a shelf (at least the largest)."""
    widths = rng.lognormal(0.0, 0.5, size=len(names))
    edges = np.concatenate([[0.0], np.cumsum(widths)]) / widths.sum() * len(shelf_contents)
    for i, contents in enumerate(shelf_contents):
        overlap = np.minimum(edges[1:], i + 1) - np.maximum(edges[:-1], i)
        chosen = np.flatnonzero(overlap >= 0.2)
        contents += [names[j] for j in (chosen if chosen.size else [int(np.argmax(overlap))])]
    for j, name in enumerate(names):                 # a product narrower than a fifth of a shelf: its middle
        if not any(name in c for c in shelf_contents):
            shelf_contents[min(int((edges[j] + edges[j + 1]) / 2), len(shelf_contents) - 1)].append(name)


def write(folder, n: int = 5, seed: int = 100, small: bool = False) -> list[Path]:
    """``n`` markets ``FOLDER/alt-SEED.json`` for consecutive seeds."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in range(seed, seed + n):
        path = folder / f"alt-{s}.json"
        path.write_text(json.dumps(generate(s, small=small), separators=(",", ":")))
        paths.append(path)
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--n", type=int, default=5)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--small", action="store_true", help="two rows, one short segment (fast tests)")
    args = parser.parse_args(argv)
    for path in write(args.out, args.n, args.seed, args.small):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
