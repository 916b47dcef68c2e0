"""Simulated supermarkets for Chapter 4 (object search): a layout generator, the JSON format, loaders, figures.

This is the *world* the search strategies are evaluated in, not the model under test: markets are built from
layout rules of real supermarkets (Sec. 4.1.1, 4.2.1) with random variation between markets:

- the entrance at one front corner, fruit & vegetables (grocery shelves) right behind it;
- service counters (bakery, meat, cheese) along the entrance-side wall or the back wall;
- cooling shelves (dairy and other chilled products) along a wall, freezers towards the back;
- long main aisles (front, optional middle, back) with narrow side corridors between two-sided gondolas;
- drinks and non-food towards the exit, checkouts in front of the exit.

Shelves are 1 m wide (``SHELF_WIDTH``); adjacent shelves of one gondola face or one wall stretch form a *shelf
wall unit*. The navigation graph has one node per decision point and directed edges in both directions; every
shelf has an *access node* (its nearest graph node) where the robot can grab its products.

JSON format (``FORMAT`` = "spatialzoo.search.market/1"), one market per file::

    {"format": "spatialzoo.search.market/1", "name": "A", "seed": 11, "size": [W, H],
     "products":  [{"name": "pizza", "category": "frozen food", "edible": true, "shelf_type": "freezer"}, ...],
     "nodes":     [{"x": 1.6, "y": 5.0, "main": true, "wall": true, "side": false}, ...],   # id = list index
     "edges":     [[u, v], ...],                                   # directed, u != v, node ids
     "landmarks": {"entrance": 0, "exit": 1, "back": 7},
     "shelves":   [{"x": .., "y": .., "theta": .., "type": "cooling", "unit": 3, "access": 12,
                    "products": ["yogurt", "milk"]}, ...],         # (x, y): centre of the shelf's front face
     "obstacles": [[[x, y], ...], ...]}                            # checkout counters (polygons)

Categories must be one of ``CATEGORIES``, shelf types one of ``SHELF_TYPES``; the graph must be strongly
connected; every shelf needs products and an access node. :func:`load_market` refuses anything else with a
ValueError naming the field. Visibility (Sec. 4.1.1, 4.2.1) is derived on load: structure and shelf types along
lines of sight (long range), products only within ``PRODUCT_RANGE`` = 2 m (short range).
"""

import itertools
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from spatialzoo.config import read_json
from spatialzoo.figures import axes_or_new
from spatialzoo.numeric import wrap_angle

FORMAT = "spatialzoo.search.market/1"
SHELF_WIDTH = 1.0
SHELF_DEPTH = 0.6
PRODUCT_RANGE = 2.0
LONG_RANGE = 25.0
SHELF_TYPES = ("normal", "cooling", "freezer", "counter", "grocery")

# The product catalogue: 20 coarse categories, 181 fine products. Each entry: name, edible, usual shelf type;
# a trailing "?" marks one of the 40 products that only some markets carry (141 are in every market).
_CATALOGUE = {
    "vegetables & fruits": (True, "grocery", ("apples bananas oranges lemons grapes tomatoes cucumbers potatoes "
                            "onions carrots salad mushrooms peppers garlic avocados? herbs?")),
    "bakery": (True, "counter", "bread rolls pretzels cake croissants baguette toast donuts?"),
    "meat & sausage": (True, "counter", "beef pork chicken sausage ham salami turkey minced-meat? poultry-cuts?"),
    "cheese": (True, "counter", "cheese-counter gouda brie feta mozzarella cream-cheese parmesan? cheese-slices?"),
    "dairy": (True, "cooling", "milk yogurt butter cream curd kefir buttermilk eggs pudding sour-cream soy-milk?"),
    "chilled food": (True, "cooling", "fresh-pasta ready-salad tofu smoked-fish fresh-juice bacon pesto herring?"),
    "frozen food": (True, "freezer", ("pizza ice-cream frozen-vegetables fish-sticks french-fries "
                    "frozen-spinach frozen-fish frozen-berries? frozen-meals?")),
    "breakfast": (True, "normal", "cereals muesli cornflakes jam honey nut-spread rusks oat-flakes? porridge?"),
    "coffee & tea": (True, "normal", ("coffee espresso tea green-tea cocoa herbal-tea instant-coffee? "
                     "coffee-pads?")),
    "baking": (True, "normal", "flour sugar baking-powder yeast icing-sugar ground-almonds baking-mix? vanilla-sugar?"),
    "pasta & rice": (True, "normal", "spaghetti penne rice noodles tortellini couscous? lasagne-sheets? quinoa?"),
    "canned food": (True, "normal", ("canned-tomatoes canned-corn beans canned-fish canned-fruit soup "
                    "canned-peas pickles? olives?")),
    "instant meals": (True, "normal", ("instant-noodles instant-soup ready-meals sauce-mix mashed-potatoes "
                      "pasta-sauce instant-rice?")),
    "spices & sauces": (True, "normal", ("salt pepper ketchup mustard mayonnaise vinegar oil spices "
                        "paprika soy-sauce?")),
    "sweets": (True, "normal", ("chocolate candy gummy-bears cookies chewing-gum chocolate-bars pralines? "
               "wafers? marzipan?")),
    "snacks": (True, "normal", "chips pretzel-sticks peanuts crackers salt-sticks popcorn? dried-fruit? nuts-mix?"),
    "beverages": (True, "normal", "water juice soda cola lemonade apple-juice ice-tea? energy-drink? syrup?"),
    "alcohol": (True, "normal", "beer wine sparkling-wine liquor whisky? cider? vodka?"),
    "hygiene": (False, "normal", ("shampoo soap toothpaste deodorant shower-gel toilet-paper tissues "
                "hand-cream razors? cotton-pads?")),
    "household": (False, "normal", ("detergent dish-soap sponges trash-bags batteries toilet-cleaner "
                  "pet-food cat-litter light-bulbs? aluminium-foil?")),
}
CATEGORIES = tuple(_CATALOGUE)
PRODUCTS = tuple((name.rstrip("?"), cat, edible, stype, not name.endswith("?"))
                 for cat, (edible, stype, names) in _CATALOGUE.items() for name in names.split())
"""(name, coarse category, edible, usual shelf type, in every market) for each of the 181 catalogue products."""

_NEAR_EXIT = ("beverages", "alcohol", "hygiene", "household")


@dataclass(frozen=True)
class Product:
    name: str
    category: str
    edible: bool
    shelf_type: str


@dataclass(eq=False)
class Market:
    """A validated market (see the module docstring for the fields); derived geometry is cached."""

    name: str
    size: tuple[float, float]
    products: list[Product]
    node_xy: np.ndarray            # (n_nodes, 2)
    node_flags: np.ndarray         # (n_nodes, 3) bool: main aisle, wall aisle, side corridor
    edges: list[tuple[int, int]]   # directed
    landmarks: dict[str, int]      # entrance, exit, back
    shelf_xy: np.ndarray           # (n_shelves, 2): centre of the front face
    shelf_theta: np.ndarray        # direction the shelf faces (radians)
    shelf_type: list[str]
    shelf_unit: np.ndarray         # (n_shelves,) unit id, 0..n_units-1
    shelf_access: np.ndarray       # (n_shelves,) access node id
    shelf_products: list[list[str]]
    obstacles: list[list[tuple[float, float]]] = field(default_factory=list)
    seed: int | None = None

    # ----------------------------------------------------------------- basic structure
    @property
    def n_nodes(self) -> int:
        return len(self.node_xy)

    @property
    def n_shelves(self) -> int:
        return len(self.shelf_xy)

    @property
    def n_units(self) -> int:
        return int(self.shelf_unit.max()) + 1

    @cached_property
    def product_names(self) -> list[str]:
        return [p.name for p in self.products]

    @cached_property
    def product_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.product_names)}

    @cached_property
    def graph(self) -> nx.DiGraph:
        """Directed navigation graph; edge attribute ``length`` is the Euclidean length in metres."""
        g = nx.DiGraph()
        g.add_nodes_from(range(self.n_nodes))
        for u, v in self.edges:
            g.add_edge(u, v, length=float(np.linalg.norm(self.node_xy[u] - self.node_xy[v])))
        return g

    @cached_property
    def dist(self) -> np.ndarray:
        """All-pairs shortest path lengths on the graph (metres), ``dist[u, v]``."""
        return np.asarray(nx.floyd_warshall_numpy(self.graph, nodelist=range(self.n_nodes), weight="length"))

    @cached_property
    def paths(self) -> dict[int, dict[int, list[int]]]:
        """All-pairs shortest paths (node lists), ``paths[u][v]``."""
        return dict(nx.all_pairs_dijkstra_path(self.graph, weight="length"))

    def shortest_path(self, u: int, v: int) -> list[int]:
        return self.paths[u][v]

    @cached_property
    def shelves_of_product(self) -> dict[str, np.ndarray]:
        out: dict[str, list[int]] = {name: [] for name in self.product_names}
        for s, names in enumerate(self.shelf_products):
            for name in names:
                out[name].append(s)
        return {k: np.asarray(v, dtype=int) for k, v in out.items()}

    def target_nodes(self, product: str) -> np.ndarray:
        """Access nodes of the shelves holding ``product``: reaching one ends the search (Sec. 4.2.1)."""
        validate_target(self, product)
        return np.unique(self.shelf_access[self.shelves_of_product[product]])

    @cached_property
    def unit_shelves(self) -> list[np.ndarray]:
        return [np.flatnonzero(self.shelf_unit == u) for u in range(self.n_units)]

    @cached_property
    def shelf_product_matrix(self) -> np.ndarray:
        """(n_shelves, n_products) bool: INSHELF."""
        m = np.zeros((self.n_shelves, len(self.products)), dtype=bool)
        for s, names in enumerate(self.shelf_products):
            m[s, [self.product_index[n] for n in names]] = True
        return m

    # ----------------------------------------------------------------- geometry and visibility
    @cached_property
    def shelf_polygons(self) -> list[Polygon]:
        polys = []
        for (x, y), th in zip(self.shelf_xy, self.shelf_theta):
            n = np.array([np.cos(th), np.sin(th)])      # facing direction (towards the aisle)
            t = np.array([-n[1], n[0]])
            c = np.array([x, y]) - n * SHELF_DEPTH / 2
            corners = [c + a * t * SHELF_WIDTH / 2 + b * n * SHELF_DEPTH / 2 for a, b in
                       ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            polys.append(Polygon(corners))
        return polys

    @cached_property
    def _blockers(self):
        shrunk = [p.buffer(-0.05) for p in self.shelf_polygons] + [Polygon(o) for o in self.obstacles]
        return shapely.STRtree(shrunk), len(self.shelf_polygons)

    def line_of_sight(self, a, b, target_shelf: int | None = None) -> bool:
        """True when the segment a-b crosses no shelf (other than ``target_shelf``) and no obstacle."""
        tree, _ = self._blockers
        hits = tree.query(LineString([tuple(a), tuple(b)]), predicate="intersects")
        return all(h == target_shelf for h in hits)

    @cached_property
    def node_visible_shelves(self) -> list[np.ndarray]:
        """Shelves whose products are seen from each node: within 2 m in line of sight, plus the shelves
        the node is the access node of (products are short range, Sec. 4.2.1)."""
        out = []
        for v, p in enumerate(self.node_xy):
            near = np.flatnonzero(np.linalg.norm(self.shelf_xy - p, axis=1) <= PRODUCT_RANGE)
            vis = {int(s) for s in near if self.line_of_sight(p, self.shelf_xy[s], s)}
            vis |= set(np.flatnonzero(self.shelf_access == v).tolist())
            out.append(np.asarray(sorted(vis), dtype=int))
        return out

    @cached_property
    def edge_visible_shelves(self) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
        """SHELFVIS_S and SHELFVIS_L (Sec. 4.1.1) per directed edge (u, v): short range = shelves within 2 m
        of the segment u-v in line of sight (plus those seen at v); long range additionally every shelf ahead
        of u within 2.5 m of the ray u->v and 25 m of v, in line of sight from v."""
        out = {}
        for u, v in self.edges:
            a, b = self.node_xy[u], self.node_xy[v]
            seg = LineString([tuple(a), tuple(b)])
            d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
            short = set(self.node_visible_shelves[v].tolist())
            for s in np.flatnonzero(shapely.distance(shapely.points(self.shelf_xy), seg) <= PRODUCT_RANGE):
                q = seg.interpolate(seg.project(Point(self.shelf_xy[s])))
                if self.line_of_sight((q.x, q.y), self.shelf_xy[s], s):
                    short.add(int(s))
            rel = self.shelf_xy - b
            ahead = rel @ d
            lateral = np.abs(rel @ np.array([-d[1], d[0]]))
            cand = np.flatnonzero((ahead > -0.5) & (lateral <= 2.5) & (ahead <= LONG_RANGE))
            long = set(short)
            for s in cand:
                if self.line_of_sight(b, self.shelf_xy[s], s):
                    long.add(int(s))
            out[(u, v)] = (np.asarray(sorted(short), dtype=int), np.asarray(sorted(long), dtype=int))
        return out

    def rel_pos(self, xy: np.ndarray) -> np.ndarray:
        """Relative position between entrance and exit, Eq. (4.5)."""
        en = self.node_xy[self.landmarks["entrance"]]
        ex = self.node_xy[self.landmarks["exit"]]
        a = np.linalg.norm(np.atleast_2d(xy) - en, axis=1)
        b = np.linalg.norm(np.atleast_2d(xy) - ex, axis=1)
        return a / np.maximum(a + b, 1e-9)

    # ----------------------------------------------------------------- JSON
    def to_json(self) -> dict:
        return {
            "format": FORMAT, "name": self.name, "seed": self.seed, "size": list(self.size),
            "products": [{"name": p.name, "category": p.category, "edible": p.edible,
                          "shelf_type": p.shelf_type} for p in self.products],
            "nodes": [{"x": round(float(x), 3), "y": round(float(y), 3), "main": bool(f[0]), "wall": bool(f[1]),
                       "side": bool(f[2])} for (x, y), f in zip(self.node_xy, self.node_flags)],
            "edges": [[int(u), int(v)] for u, v in self.edges],
            "landmarks": {k: int(v) for k, v in self.landmarks.items()},
            "shelves": [{"x": round(float(x), 3), "y": round(float(y), 3), "theta": round(float(th), 4),
                         "type": t, "unit": int(un), "access": int(ac), "products": list(ps)}
                        for (x, y), th, t, un, ac, ps in zip(self.shelf_xy, self.shelf_theta, self.shelf_type,
                                                             self.shelf_unit, self.shelf_access,
                                                             self.shelf_products)],
            "obstacles": [[[round(float(x), 3), round(float(y), 3)] for x, y in o] for o in self.obstacles],
        }


# ===================================================================== validation and loading
def _need(raw: dict, key: str, where: str):
    if key not in raw:
        raise ValueError(f"{where}{key}: missing")
    return raw[key]


def market_from_json(raw: dict) -> Market:
    """A :class:`Market` from the JSON object of the module docstring; ValueError naming the bad field."""
    if not isinstance(raw, dict):
        raise ValueError(f"market: expected a JSON object, got {type(raw).__name__}")
    if "format" not in raw:
        raise ValueError(f"format: missing; a market file starts with {{\"format\": \"{FORMAT}\"}} (is it a "
                         "market file?)")
    if raw["format"] != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {raw['format']!r}")
    name = str(_need(raw, "name", ""))
    products = []
    seen = set()
    raw_products = _need(raw, "products", "")
    if not isinstance(raw_products, list) or not raw_products:
        raise ValueError(f"products: the market names no product (a non-empty list is needed), got {raw_products!r}")
    for i, p in enumerate(raw_products):
        where = f"products[{i}]."
        pname = str(_need(p, "name", where))
        if pname in seen:
            raise ValueError(f"{where}name: duplicate product {pname!r}")
        seen.add(pname)
        cat = _need(p, "category", where)
        if cat not in CATEGORIES:
            raise ValueError(f"{where}category: unknown category {cat!r} (known: {', '.join(CATEGORIES)})")
        stype = _need(p, "shelf_type", where)
        if stype not in SHELF_TYPES:
            raise ValueError(f"{where}shelf_type: unknown shelf type {stype!r}")
        edible = _need(p, "edible", where)
        if not isinstance(edible, bool):
            raise ValueError(f"{where}edible: must be true or false, got {edible!r}")
        products.append(Product(pname, cat, edible, stype))
    nodes = _need(raw, "nodes", "")
    if not nodes:
        raise ValueError("nodes: the market has no graph nodes")
    node_xy = np.array([[float(_need(n, "x", f"nodes[{i}].")), float(_need(n, "y", f"nodes[{i}]."))]
                        for i, n in enumerate(nodes)])
    node_flags = np.array([[bool(n.get("main", False)), bool(n.get("wall", False)), bool(n.get("side", False))]
                           for n in nodes])
    n_nodes = len(nodes)
    edges = []
    for i, e in enumerate(_need(raw, "edges", "")):
        if (not isinstance(e, (list, tuple)) or len(e) != 2 or not all(isinstance(k, int) for k in e)
                or not all(0 <= k < n_nodes for k in e) or e[0] == e[1]):
            raise ValueError(f"edges[{i}]: must be a pair of distinct node ids in 0..{n_nodes - 1}, got {e!r}")
        edges.append((int(e[0]), int(e[1])))
    g = nx.DiGraph()
    g.add_nodes_from(range(n_nodes))
    g.add_edges_from(edges)
    if not nx.is_strongly_connected(g):
        k = nx.number_strongly_connected_components(g)
        raise ValueError(f"edges: the navigation graph is disconnected ({k} strongly connected components); "
                         "every node must be reachable from every other")
    landmarks = _need(raw, "landmarks", "")
    for key in ("entrance", "exit", "back"):
        v = _need(landmarks, key, "landmarks.")
        if not isinstance(v, int) or not 0 <= v < n_nodes:
            raise ValueError(f"landmarks.{key}: must be a node id in 0..{n_nodes - 1}, got {v!r}")
    shelves = _need(raw, "shelves", "")
    if not shelves:
        raise ValueError("shelves: the market has no shelves")
    xy, theta, types, units, access, prods = [], [], [], [], [], []
    for i, s in enumerate(shelves):
        where = f"shelves[{i}]."
        xy.append([float(_need(s, "x", where)), float(_need(s, "y", where))])
        theta.append(float(_need(s, "theta", where)))
        t = _need(s, "type", where)
        if t not in SHELF_TYPES:
            raise ValueError(f"{where}type: unknown shelf type {t!r} (known: {', '.join(SHELF_TYPES)})")
        types.append(t)
        u = _need(s, "unit", where)
        if not isinstance(u, int) or u < 0:
            raise ValueError(f"{where}unit: must be a non-negative integer, got {u!r}")
        units.append(u)
        a = s.get("access")
        if a is None:
            raise ValueError(f"{where}access: shelf without access node")
        if not isinstance(a, int) or not 0 <= a < n_nodes:
            raise ValueError(f"{where}access: must be a node id in 0..{n_nodes - 1}, got {a!r}")
        access.append(a)
        ps = _need(s, "products", where)
        if not ps:
            raise ValueError(f"{where}products: every shelf holds at least one product")
        for pname in ps:
            if pname not in seen:
                raise ValueError(f"{where}products: unknown product {pname!r} (not in 'products')")
        prods.append(list(ps))
    units_arr = np.asarray(units)
    missing = sorted(set(range(units_arr.max() + 1)) - set(units))
    if missing:
        raise ValueError(f"shelves: unit ids must be 0..{units_arr.max()} without gaps; missing {missing[:5]}")
    unused = seen - {p for ps in prods for p in ps}
    if unused:
        raise ValueError(f"products: {len(unused)} products sit in no shelf, e.g. {min(unused)!r}")
    obstacles = [[(float(x), float(y)) for x, y in o] for o in raw.get("obstacles", [])]
    return Market(name=name, size=tuple(float(v) for v in raw.get("size", node_xy.max(0) + 1)), products=products,
                  node_xy=node_xy, node_flags=node_flags, edges=edges, landmarks=dict(landmarks),
                  shelf_xy=np.asarray(xy), shelf_theta=np.asarray(theta), shelf_type=types, shelf_unit=units_arr,
                  shelf_access=np.asarray(access), shelf_products=prods, obstacles=obstacles, seed=raw.get("seed"))


def validate_target(market: Market, product: str) -> None:
    """ValueError when ``product`` is not in ``market``."""
    if product not in market.product_index:
        raise ValueError(f"target: product {product!r} is not in market {market.name!r}")


def _markets_of(raw, path: Path) -> list[Market]:
    """The markets of one parsed file (one market or ``{"markets": [...]}``); errors name the file (and the
    market's index in a list)."""
    if isinstance(raw, dict) and "markets" in raw:
        out = []
        for i, m in enumerate(raw["markets"]):
            try:
                out.append(market_from_json(m))
            except ValueError as err:
                raise ValueError(f"data: {str(path)!r}: markets[{i}]: {err}") from None
        return out
    try:
        return [market_from_json(raw)]
    except ValueError as err:
        raise ValueError(f"data: {str(path)!r}: {err}") from None


def load_market(path) -> Market:
    """The one market of the JSON file ``path``; ValueError naming the file and the field."""
    path = Path(path)
    markets = _markets_of(read_json(path, what="data"), path)
    if len(markets) != 1:
        raise ValueError(f"data: {str(path)!r} holds {len(markets)} markets; one is needed here")
    return markets[0]


DEFAULT_NAMES = ("A", "B", "C", "D")


def load_markets(path=None) -> list[Market]:
    """The four shipped markets (``path`` None), the markets of a folder of JSON files, or one JSON file; a file
    holds a single market or ``{"markets": [...]}``. Every error names the file (a stray non-market JSON file in
    a folder is refused by name)."""
    if path is None:
        from spatialzoo.data import default_path
        return [load_market(default_path(f"search_market_{n}.json")) for n in DEFAULT_NAMES]
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.json"))
        if not files:
            raise ValueError(f"data: folder {str(path)!r} holds no .json market files")
        return [m for f in files for m in _markets_of(read_json(f, what="data"), f)]
    return _markets_of(read_json(path, what="data"), path)


# ===================================================================== the generator
def generate_market(seed: int, name: str | None = None) -> Market:
    """A random supermarket following the layout rules of the module docstring (see :func:`_layout`)."""
    rng = np.random.default_rng(seed)
    raw = _layout(rng)
    raw["name"] = name or f"market-{seed}"
    raw["seed"] = int(seed)
    return market_from_json(raw)


def _layout(rng) -> dict:
    n_gond = int(rng.integers(8, 13))                     # gondola columns
    corridor = float(rng.uniform(1.9, 2.4))               # side-corridor width
    two_blocks = bool(rng.random() < 0.5)                 # a middle main aisle splits the gondolas
    lengths = [int(rng.integers(8, 13)), int(rng.integers(7, 12))] if two_blocks else [int(rng.integers(12, 18))]
    counters_on = rng.choice(["left", "back"])
    cooling_on = rng.choice(["back", "right"]) if counters_on == "left" else "right"
    freezer_in_gondolas = bool(rng.random() < 0.6)
    mirror = bool(rng.random() < 0.5)

    half = corridor / 2
    gd = 2 * SHELF_DEPTH
    aisle_x = [SHELF_DEPTH + half]
    for _ in range(n_gond):
        aisle_x.append(aisle_x[-1] + half + gd + half)
    width = aisle_x[-1] + half + SHELF_DEPTH
    y_front = 5.5
    rows = [y_front]
    blocks = []
    y = y_front + 1.2
    for L in lengths:
        blocks.append((y, y + L))
        y += L + 1.2
        rows.append(y)
    y_back = rows[-1]
    height = y_back + half + SHELF_DEPTH

    nodes, edges = [], set()

    def add_node(x, yy, main=False, wall=False, side=False):
        nodes.append({"x": x, "y": yy, "main": main, "wall": wall, "side": side})
        return len(nodes) - 1

    # grid of nodes along every vertical aisle line
    column_nodes = []
    for k, x in enumerate(aisle_x):
        wall_col = k in (0, n_gond)
        col = [add_node(x, y_front, main=True, wall=wall_col)]
        for bi, (y0, y1) in enumerate(blocks):
            n_mid = max(1, int(np.ceil((y1 - y0) / 3.0)) - 1)
            for yy in np.linspace(y0, y1, n_mid + 2)[1:-1]:
                col.append(add_node(x, float(yy), wall=wall_col, side=not wall_col))
            last = bi == len(blocks) - 1
            col.append(add_node(x, rows[bi + 1], main=True, wall=last or wall_col))
        column_nodes.append(col)
    for col in column_nodes:
        for a, b in itertools.pairwise(col):
            edges |= {(a, b), (b, a)}
    for r in range(len(rows)):
        row = [next(v for v in col if abs(nodes[v]["y"] - rows[r]) < 1e-9) for col in column_nodes]
        for a, b in itertools.pairwise(row):
            edges |= {(a, b), (b, a)}
    front_row = [col[0] for col in column_nodes]
    back_row = [col[-1] for col in column_nodes]
    entrance = add_node(aisle_x[0], 1.0, wall=True)
    exit_col = n_gond - 1
    exit_ = add_node(aisle_x[exit_col], 1.0)
    checkout = add_node(aisle_x[exit_col], 3.6)
    edges |= {(entrance, front_row[0]), (front_row[0], entrance), (checkout, exit_), (exit_, checkout),
              (front_row[exit_col], checkout), (checkout, front_row[exit_col])}
    obstacles = [[(x0, 2.4), (x0 + 1.2, 2.4), (x0 + 1.2, 4.6), (x0, 4.6)]
                 for x0 in (aisle_x[exit_col] - 2.2, aisle_x[exit_col] + 1.0, aisle_x[exit_col] + 2.8)
                 if x0 + 1.2 < width]

    # shelves: (x, y, theta, zone-slot, unit key)
    slots = []   # dicts with x, y, theta, face (unit key), order (position entrance->exit)

    def wall_run(points, theta, key, order0):
        for i, (x, yy) in enumerate(points):
            slots.append({"x": x, "y": yy, "theta": theta, "key": key, "order": order0 + i * 1e-3})

    # left wall (entrance side) and right wall, front to back; back wall left to right
    ys_wall = np.arange(y_front + 0.5, y_back + 0.5, SHELF_WIDTH)
    wall_run([(SHELF_DEPTH, float(yy)) for yy in ys_wall], 0.0, ("L",), 0.0)
    xs_back = np.arange(SHELF_DEPTH + 0.5, width - SHELF_DEPTH - 0.4, SHELF_WIDTH)
    wall_run([(float(xx), y_back + half) for xx in xs_back], -np.pi / 2, ("B",), 1.0)
    wall_run([(width - SHELF_DEPTH, float(yy)) for yy in ys_wall], np.pi, ("R",), 3.0)
    # gondolas: two faces per column and block
    for k in range(n_gond):
        x_left_face = aisle_x[k] + half          # faces corridor k (towards -x)
        x_right_face = aisle_x[k + 1] - half     # faces corridor k+1 (towards +x)
        for bi, (y0, y1) in enumerate(blocks):
            for yy in np.arange(y0 + 0.5, y1, SHELF_WIDTH):
                slots.append({"x": x_left_face, "y": float(yy), "theta": np.pi, "key": ("G", k, bi, 0),
                              "order": 1.0 + (k + 0.3 * bi) / n_gond})
                slots.append({"x": x_right_face, "y": float(yy), "theta": 0.0, "key": ("G", k, bi, 1),
                              "order": 1.0 + (k + 0.3 * bi + 0.1) / n_gond})
    # zones
    for s in slots:
        key = s["key"]
        frac = (s["y"] - y_front) / (y_back - y_front)
        if key == ("L",):
            s["zone"] = "grocery" if frac < 0.35 else ("counter" if counters_on == "left" else "normal")
        elif key == ("B",):
            xf = s["x"] / width
            if counters_on == "back" and xf < 0.45:
                s["zone"] = "counter"
            elif cooling_on == "back":
                s["zone"] = "cooling"
            elif not freezer_in_gondolas and xf < 0.8:
                s["zone"] = "freezer"
            else:
                s["zone"] = "cooling" if xf >= 0.8 else "normal"
        elif key == ("R",):
            s["zone"] = "cooling" if (cooling_on == "right" and frac > 0.3) else "normal"
        else:
            _, k, bi, _ = key
            if k == 0:
                s["zone"] = "grocery"
            elif freezer_in_gondolas and bi == len(blocks) - 1 and k in (n_gond // 2, n_gond // 2 - 1):
                s["zone"] = "freezer"
            else:
                s["zone"] = "normal"
    if not any(s["zone"] == "freezer" for s in slots):      # no freezer stretch drawn: use the back wall's end
        for s in [s for s in slots if s["key"] == ("B",)][-8:]:
            s["zone"] = "freezer"

    # units: gondola faces per block; wall stretches split at zone changes and every 6-9 shelves
    unit_of_key: dict = {}
    units = []
    for s in slots:
        s["ukey"] = s["key"]
    for wall in (("L",), ("B",), ("R",)):
        run = [s for s in slots if s["key"] == wall]
        run.sort(key=lambda s: (s["y"], s["x"]))
        count, idx, prev_zone = 0, 0, None
        limit = int(rng.integers(6, 10))
        for s in run:
            if s["zone"] != prev_zone or count >= limit:
                idx, count, prev_zone = idx + 1, 0, s["zone"]
                limit = int(rng.integers(6, 10))
            s["ukey"] = (wall[0], idx)
            count += 1
    for s in slots:
        if s["ukey"] not in unit_of_key:
            unit_of_key[s["ukey"]] = len(unit_of_key)
        units.append(unit_of_key[s["ukey"]])

    # products: the market's assortment, placed zone by zone in category blocks
    present = [p for p in PRODUCTS if p[4] or rng.random() < 0.5]
    zone_products = {z: [] for z in ("grocery", "counter", "cooling", "freezer", "normal")}
    for p in present:
        zone_products[p[3]].append(p)
    cats_mid = [c for c in CATEGORIES if _CATALOGUE[c][1] == "normal" and c not in _NEAR_EXIT]
    rng.shuffle(cats_mid)
    cats_exit = list(_NEAR_EXIT)
    rng.shuffle(cats_exit)
    cat_rank = {c: i for i, c in enumerate(cats_mid + cats_exit)}
    products_of_shelf = [[] for _ in slots]
    for zone, prods in zone_products.items():
        idx = [i for i, s in enumerate(slots) if s["zone"] == zone]
        # walk the zone from the entrance side to the exit side, corridor by corridor
        idx.sort(key=lambda i: (slots[i]["order"], slots[i]["y"] if slots[i]["key"][0] != "B" else slots[i]["x"]))
        if zone == "normal":
            prods = sorted(prods, key=lambda p: (cat_rank[p[1]], rng.random()))
        else:
            cats = list(dict.fromkeys(p[1] for p in prods))
            rng.shuffle(cats)
            prods = sorted(prods, key=lambda p: (cats.index(p[1]), rng.random()))
        n_s, n_p = len(idx), len(prods)
        if n_s == 0:  # an internal invariant, not reachable from a seed: every layout has shelves of every zone
            raise RuntimeError(f"layout produced no {zone} shelves")
        # product j covers the fraction [j/n_p, (j+1)/n_p) of the zone; shelf i the fraction [i/n_s, (i+1)/n_s)
        for j, p in enumerate(prods):
            lo, hi = j / n_p, (j + 1) / n_p
            first = int(np.floor(lo * n_s + 1e-9))
            last = max(first, int(np.ceil(hi * n_s - 1e-9)) - 1)
            for i in range(first, last + 1):
                products_of_shelf[idx[i]].append(p[0])
        # a few products get a second placement elsewhere in their zone (promotion, second brand)
        for p in prods:
            if rng.random() < 0.08:
                products_of_shelf[idx[int(rng.integers(n_s))]].append(p[0])
    xy = np.array([[s["x"], s["y"]] for s in slots])
    node_xy = np.array([[n["x"], n["y"]] for n in nodes])
    if mirror:
        xy[:, 0] = width - xy[:, 0]
        node_xy[:, 0] = width - node_xy[:, 0]
        for n, (x, _) in zip(nodes, node_xy):
            n["x"] = float(x)
        obstacles = [[(width - x, yy) for x, yy in o] for o in obstacles]
    thetas = np.array([s["theta"] for s in slots])
    if mirror:
        thetas = np.pi - thetas
    # into (-pi, pi] as the shipped files have them (a shelf facing -x keeps theta = pi): wrap_angle's [-pi, pi)
    # reflected; "0.0 -" rather than "-" so that theta 0 stays 0.0, not -0.0
    thetas = 0.0 - wrap_angle(-thetas)
    access = np.argmin(np.linalg.norm(xy[:, None, :] - node_xy[None, :, :], axis=2), axis=1)
    mid_back = back_row[len(back_row) // 2]
    return {
        "format": FORMAT, "size": [float(width), float(height)],
        "products": [{"name": p[0], "category": p[1], "edible": p[2], "shelf_type": p[3]} for p in present],
        "nodes": nodes,
        "edges": sorted([list(e) for e in edges]),
        "landmarks": {"entrance": entrance, "exit": exit_, "back": mid_back},
        "shelves": [{"x": float(x), "y": float(yy), "theta": float(th),
                     "type": s["zone"], "unit": int(u), "access": int(a), "products": list(dict.fromkeys(ps))}
                    for (x, yy), th, s, u, a, ps in zip(xy, thetas, slots, units, access, products_of_shelf)],
        "obstacles": obstacles,
    }


def write_default_markets(folder, seeds=(11, 12, 13, 14)) -> list[Path]:
    """Regenerate the four shipped markets ``search_market_{A,B,C,D}.json`` in ``folder``."""
    paths = []
    for name, seed in zip(DEFAULT_NAMES, seeds):
        m = generate_market(seed, name)
        path = Path(folder) / f"search_market_{name}.json"
        path.write_text(json.dumps(m.to_json(), separators=(",", ":")))
        paths.append(path)
    return paths


# ===================================================================== figures
TYPE_COLOURS = {"normal": "#b0b0b0", "cooling": "#5fa8e8", "freezer": "#2b4fb8", "counter": "#d98b3a",
                "grocery": "#5cb85c"}


def plot_market(market: Market, ax=None, unit_values=None, path=None, highlight=None, title=None,
                cmap="Reds", show_graph=True, vmax=None):
    """A Fig. 4.6-style map: shelves coloured by type (or by ``unit_values`` per shelf wall unit, scaled to
    ``vmax``, default their maximum), the graph,
    the landmarks, an optional robot ``path`` (node ids) and ``highlight`` nodes (e.g. target access nodes)."""
    import matplotlib
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Polygon as MplPolygon

    ax = axes_or_new(ax, figsize=(0.22 * market.size[0] + 1, 0.22 * market.size[1] + 0.6))
    if unit_values is not None:
        vals = np.asarray(unit_values, dtype=float)
        norm = matplotlib.colors.Normalize(0, vmax if vmax is not None else max(vals.max(), 1e-12))
        cm = matplotlib.colormaps[cmap]
    if unit_values is not None:
        colours = [cm(norm(vals[u])) for u in market.shelf_unit]
    else:
        colours = [TYPE_COLOURS[t] for t in market.shelf_type]
    ax.add_collection(PolyCollection([np.asarray(p.exterior.coords) for p in market.shelf_polygons],
                                     facecolors=colours, edgecolors="k", linewidths=0.3))
    for o in market.obstacles:
        ax.add_patch(MplPolygon(np.asarray(o), closed=True, fc="#444444", ec="k", lw=0.3))
    if show_graph:
        from matplotlib.collections import LineCollection
        segs = [market.node_xy[[u, v]] for u, v in market.edges if u < v]
        ax.add_collection(LineCollection(segs, colors="#999999", linewidths=0.5, zorder=1))
        ax.scatter(*market.node_xy.T, s=5, color="#555555", zorder=2)
    for key, marker in (("entrance", "^"), ("exit", "v"), ("back", "s")):
        ax.scatter(*market.node_xy[market.landmarks[key]], marker=marker, s=50, color="k", zorder=4)
        ax.annotate(key, market.node_xy[market.landmarks[key]], fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    if path is not None and len(path) > 1:
        ax.plot(*market.node_xy[np.asarray(path)].T, color="red", lw=1.5, zorder=3)
        ax.scatter(*market.node_xy[path[-1]], marker="s", s=60, color="red", zorder=5)
    if highlight is not None:
        ax.scatter(*market.node_xy[np.asarray(highlight)].T, s=40, facecolor="none", edgecolor="green", lw=1.5,
                   zorder=5)
    if unit_values is None:
        for t, c in TYPE_COLOURS.items():
            ax.scatter([], [], marker="s", color=c, label=t)
        ax.legend(loc="upper right", fontsize=6, ncol=5, bbox_to_anchor=(1, 1.08), frameon=False)
    ax.set_xlim(-0.5, market.size[0] + 0.5)
    ax.set_ylim(-0.5, market.size[1] + 0.5)
    ax.set_aspect("equal")
    ax.set_title(title or f"market {market.name}", fontsize=9)
    ax.tick_params(labelsize=6)
    return ax


def plot_markets(markets, axes=None):
    """All markets side by side (Fig. 4.6 style) on ``axes`` (one per market; new axes when None); returns
    them (``spatialzoo.figures.save`` writes the figure)."""
    axes = axes_or_new(axes, len(markets), figsize=(4.2 * len(markets), 4.0))
    for ax, m in zip(np.ravel(axes), markets):
        plot_market(m, ax=ax)
    return axes
