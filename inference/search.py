"""Inference and search for Chapter 4: MaxEnt training (RPROP MAP, NUTS, Laplace), the belief-driven search with
the utility of Eq. (4.12), the exploration baseline, the optimal path, and the reactive decision-tree strategy.

Training (Sec. 4.2.2.1, :func:`training_set`): leave one market out; the local models are counted on the other
markets; every product present in all markets is a target; the held-out market is only partly observed (each
shelf not holding the target is seen with probability ``f``, ``f`` uniform in ``observed_fraction``), and the
label is the unit holding the target (split evenly when it sits in several units).

Search (:class:`BeliefSearch`): the robot knows the structure (graph, shelves, shelf types) and sees products only
within 2 m (``Market.node_visible_shelves``). At every node it recomputes the belief p(x | z) over the candidate
units whenever new products came into view, turns it into a detection probability per node (a unit's mass spread
evenly over the access nodes of its unseen shelves; a product already seen gives its access nodes), and walks the
shortest path towards the unvisited node with the highest utility (Eq. 4.12)

    U(v) = alpha p(v) / max p - (1 - alpha) d(v) / max d,    alpha = 0.4.

The search ends at an access node of a shelf holding the target.

Reactive strategy (:class:`TreeSearch`, Sec. 4.1): the binary edge attributes of Table 4.1, training examples
from near-optimal paths from every start node of the training markets (Sec. 4.1.2.2), one ID3 tree per target
(scikit-learn, entropy criterion), optional max-depth pruning and reduced-error pruning (:func:`reduced_error_prune`)
on a 75/25 split.
"""

import itertools
import time
import weakref
from dataclasses import dataclass, field
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np
import optax
from numpyro.infer import NUTS
from numpyro.infer.util import log_density
from sklearn.tree import DecisionTreeClassifier

from spatialzoo import runs_in_x64
from spatialzoo.config import Constraint, check_values, one_of
from spatialzoo.data.search import CATEGORIES, Market, validate_target
from spatialzoo.inference import runner
from spatialzoo.inference.runner import Draws
from spatialzoo.models import search as sm

ALPHA = 0.4


# ===================================================================== MaxEnt training data (Sec. 4.2.2.1)
@dataclass(frozen=True)
class TrainingSet:
    """Leave-one-out examples: local outputs ``probs`` (N, U, 20) padded to the largest market, candidate
    ``mask`` (N, U), soft labels ``target`` (N, U), and which held-out market and product each example is."""

    probs: np.ndarray
    mask: np.ndarray
    target: np.ndarray
    market: np.ndarray
    product: np.ndarray

    def __len__(self):
        return len(self.probs)

    def features(self, kind: str) -> np.ndarray:
        return np.asarray(sm.features(jnp.asarray(self.probs), kind))

    def observations(self):
        """(example, location, weight) rows: one per (example, unit holding the target)."""
        ex, loc = np.nonzero(self.target)
        return ex, loc, self.target[ex, loc]


def shared_products(markets) -> list[str]:
    """Products present in every market (the targets of Sec. 4.2.2.1 and Table 4.4)."""
    common = set.intersection(*[set(m.product_names) for m in markets])
    return sorted(common)


_local_batch = jax.jit(sm.local_probabilities)


def leave_one_out_local_models(markets: list[Market]) -> list[sm.LocalModels]:
    """For every market, the local models counted on all the other markets."""
    vocab = sm.vocabulary(markets)
    arrays = [sm.MarketArrays(m, vocab) for m in markets]
    return [sm.fit_local_models([a for j, a in enumerate(arrays) if j != k]) for k in range(len(markets))]


TRAINING_RULES = {"observed_fraction": sm.CONFIG_RULES["observed_fraction"]}
"""``training_set``'s argument checks: the rule of ``SearchConfig.observed_fraction`` (one copy)."""


@runs_in_x64
def training_set(markets: list[Market], observed_fraction=(0.05, 0.5), n_masks: int = 1, seed: int = 0,
                 products=None, local_models=None) -> TrainingSet:
    """MaxEnt training examples, leaving each market out in turn (see the module docstring); ``local_models``
    (from :func:`leave_one_out_local_models`) saves recounting them."""
    if len(markets) < 2:
        raise ValueError("data: leave-one-out training needs at least two markets")
    check_values({"observed_fraction": observed_fraction}, TRAINING_RULES, "training_set")
    lo_f, hi_f = observed_fraction
    rng = np.random.default_rng(seed)
    vocab = sm.vocabulary(markets)
    arrays = [sm.MarketArrays(m, vocab) for m in markets]
    products = shared_products(markets) if products is None else list(products)
    u_max = max(m.n_units for m in markets)
    probs, masks, targets, which_m, which_p = [], [], [], [], []
    local_models = local_models or leave_one_out_local_models(markets)
    for k, held in enumerate(arrays):
        local = local_models[k]
        m = held.market
        for name in products:
            validate_target(m, name)
            holds = m.shelf_product_matrix[:, m.product_index[name]]
            lo = jnp.asarray(local.log_odds_of(name))
            for _ in range(n_masks):
                f = rng.uniform(lo_f, hi_f)
                observed = (rng.random(m.n_shelves) < f) & ~holds
                obs_values = held.observed_values(observed).astype(float)
                p = np.asarray(_local_batch(held.relations.astype(float), obs_values, lo, vocab.attr_onehot))
                cand = held.candidates(observed)
                t = held.unit_product[:, m.product_index[name]].astype(float)
                pad = u_max - m.n_units
                probs.append(np.pad(p, ((0, pad), (0, 0)), constant_values=0.5))
                masks.append(np.pad(cand, (0, pad)))
                targets.append(np.pad(t / t.sum(), (0, pad)))
                which_m.append(m.name)
                which_p.append(name)
    return TrainingSet(np.stack(probs), np.stack(masks), np.stack(targets), np.array(which_m),
                       np.array(which_p))


# ===================================================================== MAP (RPROP), NUTS, Laplace
def _model_args(ts: TrainingSet, kind: str, prior_scale):
    ex, loc, w = ts.observations()
    args = (jnp.asarray(ts.features(kind)), jnp.asarray(ts.mask), jnp.asarray(ex))
    kwargs = {"location": jnp.asarray(loc), "weight": jnp.asarray(w), "prior_scale": prior_scale}
    return args, kwargs


def negative_log_posterior(ts: TrainingSet, kind: str, prior_scale=1.0):
    """lambda -> -log p(lambda, data) / N from the numpyro model (the MAP objective)."""
    args, kwargs = _model_args(ts, kind, prior_scale)
    n = len(ts)

    def f(w):
        ld, _ = log_density(sm.maxent_model, args, kwargs, {"weights": w})
        return -ld / n
    return f


@dataclass(frozen=True)
class MapFit:
    weights: np.ndarray
    objective: np.ndarray        # per RPROP step
    grad_norm: float
    seconds: float
    compile_seconds: float


@runs_in_x64
def fit_map(ts: TrainingSet, kind: str = "log", prior_scale=1.0, steps: int = 600,
            learning_rate: float = 0.01) -> MapFit:
    """MAP of the MaxEnt weights by optax's RPROP (the thesis' optimiser, Sec. 2.4) on the numpyro model."""
    loss = negative_log_posterior(ts, kind, prior_scale)
    opt = optax.rprop(learning_rate)
    w0 = jnp.zeros(ts.features(kind).shape[-1])

    @jax.jit
    def run(w):
        def step(carry, _):
            w, state = carry
            value, g = jax.value_and_grad(loss)(w)
            updates, state = opt.update(g, state, w)
            return (optax.apply_updates(w, updates), state), value
        (w, _), values = jax.lax.scan(step, (w, opt.init(w)), None, length=steps)
        return w, values, jnp.linalg.norm(jax.grad(loss)(w))

    t0 = time.perf_counter()
    compiled = run.lower(w0).compile()
    t1 = time.perf_counter()
    w, values, gnorm = compiled(w0)
    w.block_until_ready()
    t2 = time.perf_counter()
    return MapFit(np.asarray(w), np.asarray(values), float(gnorm), t2 - t1, t1 - t0)


def laplace_draws(ts: TrainingSet, fit: MapFit, kind: str, prior_scale, chains: int, draws: int, seed: int):
    """Draws from the Laplace approximation N(MAP, H^-1) of the weights' posterior, shape (chains, draws, m)."""
    n = len(ts)
    hess = jax.hessian(negative_log_posterior(ts, kind, prior_scale))(jnp.asarray(fit.weights)) * n
    cov = np.linalg.inv(np.asarray(hess))
    chol = np.linalg.cholesky((cov + cov.T) / 2 + 1e-12 * np.eye(len(cov)))
    z = np.random.default_rng(seed).standard_normal((chains, draws, len(cov)))
    return fit.weights + z @ chol.T, cov


@runs_in_x64
def sample_map(ts: TrainingSet, kind: str = "log", prior_scale=1.0, chains: int = 2, draws: int = 500,
               seed: int = 0, steps: int = 600) -> Draws:
    """The ``map`` sampler: the RPROP MAP (:func:`fit_map`, ``steps`` steps) and draws from its Laplace
    approximation (:func:`laplace_draws`). ``Draws`` with posterior ``weights`` (chain, draw, F), sample_stats
    ``lp`` (the exact log posterior of each draw), attrs sampling_seconds (RPROP steps and Laplace draws; the
    MAP's compilation excluded), compile_seconds (the MAP's), map_grad_norm (gradient norm at the MAP), method."""
    fit = fit_map(ts, kind, prior_scale, steps=steps)
    t0 = time.perf_counter()
    weights, _ = laplace_draws(ts, fit, kind, prior_scale, chains, draws, seed)
    seconds = fit.seconds + time.perf_counter() - t0
    nlp = negative_log_posterior(ts, kind, prior_scale)
    lp = -np.asarray(jax.vmap(jax.vmap(nlp))(jnp.asarray(weights))) * len(ts)
    return Draws({"weights": weights}, {"lp": lp},
                 {"sampling_seconds": float(seconds), "compile_seconds": float(fit.compile_seconds),
                  "map_grad_norm": fit.grad_norm, "method": "RPROP MAP + Laplace draws"})


@runs_in_x64
def nuts(ts: TrainingSet, kind: str = "log", prior_scale=1.0, chains: int = 2, draws: int = 500, warmup: int = 300,
         seed: int = 0, progress: bool = True, chain_method: str = "sequential") -> Draws:
    """NUTS draws of the MaxEnt weights from the numpyro model (``inference.runner.run_kernel``): ``Draws`` with
    posterior ``weights`` (chain, draw, F), az.from_numpyro's sample stats, attrs sampling and compile seconds
    and method "NUTS"."""
    if prior_scale is None:
        raise ValueError("prior_scale: NUTS needs a proper prior on the weights")
    args, kwargs = _model_args(ts, kind, prior_scale)
    result = runner.run_kernel(NUTS(sm.maxent_model), chains=chains, draws=draws, warmup=warmup, seed=seed,
                               model_args=args, model_kwargs=kwargs, progress=progress, chain_method=chain_method,
                               desc=f"NUTS MaxEnt weights ({chains} chains)")
    result.attrs["method"] = "NUTS"
    return result


_TRAINING_CACHE: list = []  # at most one entry: (markets, key, training set); it holds the markets themselves


@runs_in_x64
def cached_training_set(markets, cfg: "sm.SearchConfig", local_models=None) -> TrainingSet:
    """``training_set`` for ``cfg`` (observed_fraction, n_masks, seed), cached for the last markets given (the
    same objects, in the same order) so that a fit, its second sampler and its report share one."""
    key = (cfg.observed_fraction, cfg.n_masks, cfg.seed)
    if _TRAINING_CACHE:
        cached, cached_key, ts = _TRAINING_CACHE[0]
        if cached_key == key and len(cached) == len(markets) and all(a is b for a, b in zip(cached, markets)):
            return ts
    ts = training_set(markets, cfg.observed_fraction, cfg.n_masks, cfg.seed, local_models=local_models)
    _TRAINING_CACHE[:] = [(tuple(markets), key, ts)]
    return ts


# ===================================================================== beliefs and the inference-based search
POOL_KINDS = ("linear", "log")
_MAXENT_KIND, _POOL_KIND = one_of(sm.FEATURES), one_of(POOL_KINDS)
FUSION_RULES = {"method": {"method": one_of(("maxent", "pool"))},
                "maxent": {"kind": _MAXENT_KIND._replace(expected=f"{_MAXENT_KIND.expected} (maxent features)")},
                "pool": {"kind": _POOL_KIND._replace(expected=f"{_POOL_KIND.expected} (a pool's kind)")}}
"""``Fusion``'s field checks (``spatialzoo.config.check_values``): the method, then the kind of that method; a maxent
fusion's weights by ``MAXENT_WEIGHTS[kind]``."""


def _weights_rule(kind: str) -> Constraint:
    n = sm.n_features(kind)
    return Constraint(lambda w: len(w) == n, f"{n} weights for maxent with {kind!r} features")


MAXENT_WEIGHTS = {kind: {"weights": _weights_rule(kind)} for kind in sm.FEATURES}


@dataclass(frozen=True)
class Fusion:
    """How local models become p(x | z): ``maxent`` with feature ``kind`` and ``weights``, or a ``pool``
    ("linear" = weighted average, "log" = geometric mean) over ``models`` (indices; None = all 20)."""

    method: str
    kind: str
    weights: tuple | None = None
    models: tuple | None = None

    def __post_init__(self):
        fields = vars(self)
        check_values(fields, FUSION_RULES["method"], "fusion")
        check_values(fields, FUSION_RULES[self.method], "fusion")
        if self.method == "maxent":
            check_values(fields, MAXENT_WEIGHTS[self.kind], "fusion")


_BELIEF_FNS: dict = {}
UNIT_PAD = 32


def make_belief_fn(fusion: Fusion):
    """A jitted (weights, relations, observed values, candidates, log odds, attr onehot) -> p(x | z) over units,
    shared by every fusion of the same method, kind and models (weights are an argument)."""
    key = (fusion.method, fusion.kind, fusion.models)
    if key in _BELIEF_FNS:
        return _BELIEF_FNS[key]
    if fusion.method == "maxent":
        def belief(w, rel, observed, cand, log_odds, onehot):
            probs = sm.local_probabilities(rel, observed, log_odds, onehot)
            return jnp.exp(sm.maxent_log_probs(w, sm.features(probs, fusion.kind), cand))
    else:
        models = fusion.models

        def belief(w, rel, observed, cand, log_odds, onehot):
            probs = sm.local_probabilities(rel, observed, log_odds, onehot)
            return sm.pool_belief(probs, cand, fusion.kind, models)
    _BELIEF_FNS[key] = jax.jit(belief)
    return _BELIEF_FNS[key]


@dataclass
class SearchState:
    """What the robot knows: where it is, where it has been, which shelves' products it has seen."""

    node: int
    visited: np.ndarray
    observed: np.ndarray
    path: list = field(default_factory=list)
    length: float = 0.0

    @classmethod
    def start(cls, market: Market, node: int) -> "SearchState":
        s = cls(node, np.zeros(market.n_nodes, bool), np.zeros(market.n_shelves, bool), [node], 0.0)
        s.visited[node] = True
        s.observed[market.node_visible_shelves[node]] = True
        return s

    def move(self, market: Market, v: int) -> bool:
        """Step to neighbour v; True when new shelves came into view."""
        self.length += float(market.dist[self.node, v])
        self.node = v
        self.path.append(v)
        self.visited[v] = True
        seen = market.node_visible_shelves[v]
        new = not self.observed[seen].all()
        self.observed[seen] = True
        return new


@dataclass(frozen=True)
class SearchResult:
    path: list
    length: float
    found_at: list          # path length at which each target was found, in the order found
    found: list             # the targets in the order found


class BeliefSearch:
    """The inference-based strategy (Sec. 4.2.3) in one test market with local models from the others."""

    def __init__(self, market: Market, local: sm.LocalModels, fusion: Fusion, alpha: float = ALPHA):
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha: must lie in [0, 1], got {alpha!r}")
        self.market, self.local, self.fusion, self.alpha = market, local, fusion, alpha
        self.arrays = sm.MarketArrays(market, local.vocab)
        # units padded to a multiple of UNIT_PAD (never candidates) so that markets share compiled code
        n_u = market.n_units
        self._pad = -n_u % UNIT_PAD
        rel = np.zeros((len(sm.RELATIONS), n_u + self._pad, n_u + self._pad))
        rel[:, :n_u, :n_u] = self.arrays.relations
        self._rel = jnp.asarray(rel)
        self._onehot = jnp.asarray(local.vocab.attr_onehot)
        self._weights = jnp.asarray(fusion.weights if fusion.weights is not None else (0.0,))
        self.belief_fn = make_belief_fn(fusion)  # the compiled belief of ``belief_inputs``
        self.n_updates = 0

    def belief_inputs(self, product: str, observed: np.ndarray):
        obs_values = np.pad(self.arrays.observed_values(observed).astype(float), ((0, self._pad), (0, 0)))
        cand = np.pad(self.arrays.candidates(observed), (0, self._pad))
        return (self._weights, self._rel, jnp.asarray(obs_values), jnp.asarray(cand),
                jnp.asarray(self.local.log_odds_of(product)), self._onehot)

    def unit_belief(self, product: str, observed: np.ndarray) -> np.ndarray:
        """p(x | z) over the market's units for ``product`` given the seen shelves ``observed``."""
        self.n_updates += 1
        out = np.asarray(self.belief_fn(*self.belief_inputs(product, observed)))
        return out[:self.market.n_units]

    def node_probability(self, product: str, observed: np.ndarray) -> np.ndarray:
        """Detection probability per node: a seen product's access nodes, else the unit belief spread over the
        access nodes of each unit's unseen shelves."""
        m = self.market
        holds = m.shelf_product_matrix[:, m.product_index[product]]
        seen = holds & observed
        if seen.any():
            p = np.bincount(m.shelf_access[seen], minlength=m.n_nodes).astype(float)
            return p / p.sum()
        belief = self.unit_belief(product, observed)
        unseen = ~observed
        per_unit = np.bincount(m.shelf_unit[unseen], minlength=m.n_units)
        w = belief[m.shelf_unit[unseen]] / per_unit[m.shelf_unit[unseen]]
        return np.bincount(m.shelf_access[unseen], weights=w, minlength=m.n_nodes)

    def known_nodes(self, products, observed: np.ndarray) -> np.ndarray:
        """Access nodes of seen shelves holding any of ``products``."""
        m = self.market
        cols = [m.product_index[p] for p in products]
        seen = m.shelf_product_matrix[:, cols].any(axis=1) & observed
        return np.unique(m.shelf_access[seen])

    def choose_goal(self, state: SearchState, p: np.ndarray) -> int:
        """The node of highest utility (Eq. 4.12) among unvisited nodes and nodes known to hold a target."""
        allowed = ~state.visited | (p > 0)      # a visited node keeps mass only where a target was seen
        allowed[state.node] = False
        d = self.market.dist[state.node]
        pmax, dmax = p[allowed].max(), d[allowed].max()
        u = self.alpha * p / (pmax if pmax > 0 else 1.0) - (1 - self.alpha) * d / (dmax if dmax > 0 else 1.0)
        return int(np.flatnonzero(allowed)[np.argmax(u[allowed])])

    def search(self, start: int, targets, state: SearchState | None = None, max_steps: int | None = None):
        """Search for every product in ``targets`` (any order, Fig. 4.17) from ``start``; pass the ``state`` of
        a previous search to keep its map (the single-run variant). Returns (SearchResult, final state)."""
        m = self.market
        targets = list(targets)
        for t in targets:
            validate_target(m, t)
        goal_nodes = {t: set(m.target_nodes(t).tolist()) for t in targets}
        if state is None:
            state = SearchState.start(m, start)
        else:
            state.path, state.length = [state.node], 0.0
        remaining = list(targets)
        found, found_at = [], []
        max_steps = max_steps or 50 * m.n_nodes * max(1, len(targets))
        stale, goal, steps = True, None, 0
        while True:
            for t in [t for t in remaining if state.node in goal_nodes[t]]:
                remaining.remove(t)
                found.append(t)
                found_at.append(state.length)
            if not remaining:
                break
            if stale or goal is None or goal == state.node:
                known = self.known_nodes(remaining, state.observed)
                if known.size:          # a target already seen: walk straight to it (Sec. 4.3.1)
                    goal = int(known[np.argmin(m.dist[state.node, known])])
                else:
                    miss = np.ones(m.n_nodes)
                    for t in remaining:
                        miss *= 1.0 - self.node_probability(t, state.observed)
                    goal = self.choose_goal(state, 1.0 - miss)
                stale = False
            nxt = m.paths[state.node][goal][1]
            stale = state.move(m, nxt)
            steps += 1
            if steps > max_steps:
                raise ValueError(f"search did not terminate within {max_steps} steps")
        return SearchResult(list(state.path), state.length, found_at, found), state


# ===================================================================== baselines
def optimal_length(market: Market, start: int, product: str) -> float:
    """Length of the shortest path from ``start`` to the nearest access node of ``product``."""
    return float(market.dist[start, market.target_nodes(product)].min())


def _visited(edge, used) -> bool:
    """An edge counts as visited once the aisle has been walked in either direction."""
    return edge in used or (edge[1], edge[0]) in used


def _nearest_with_unvisited_edge(market: Market, node: int, used) -> int | None:
    g = market.graph
    order = np.argsort(market.dist[node], kind="stable")
    for v in order:
        if any(not _visited((int(v), int(w)), used) for w in g.successors(int(v))):
            return int(v)
    return None


def exploration_search(market: Market, start: int, product, rng, max_steps: int | None = None):
    """The exploration baseline (Sec. 4.3): a random unvisited edge at each node, else the shortest path to the
    nearest node with an unvisited outgoing edge (an edge is visited once walked in either direction). ``product`` may be a list (search for all, any order).
    Returns (path, length)."""
    products = [product] if isinstance(product, str) else list(product)
    goals = [set(market.target_nodes(p).tolist()) for p in products]
    return _edge_walk(market, start, goals, lambda u, out, used: [], rng, max_steps)


def _edge_walk(market, start, goals, promising, rng, max_steps=None, skip_visited=False):
    """Shared loop of the edge-choosing strategies until every goal set in ``goals`` has been reached:
    ``promising(u, out_edges, used)`` lists preferred edges; else a random unvisited edge; else walk to the
    nearest node with an unvisited edge."""
    g = market.graph
    node, path, length = start, [start], 0.0
    used: dict = {}
    max_steps = max_steps or 100 * market.n_nodes * len(goals)
    steps = 0
    remaining = [s for s in goals if start not in s]
    while remaining:
        out = [(node, int(w)) for w in g.successors(node)]
        cand = promising(node, out, used)
        if skip_visited:
            cand = [e for e in cand if not _visited(e, used)]
        if not cand:
            cand = [e for e in out if not _visited(e, used)]
        if cand:
            route = [cand[int(rng.integers(len(cand)))][1]]
        else:
            target = _nearest_with_unvisited_edge(market, node, used)
            if target is None:
                raise ValueError("every edge visited without finding the target")
            route = market.paths[node][target][1:]
        for v in route:
            used[(node, v)] = used.get((node, v), 0) + 1
            length += float(market.dist[node, v])
            node = v
            path.append(v)
            if any(node in s for s in remaining):
                remaining = [s for s in remaining if node not in s]
                break
        steps += 1
        if steps > max_steps:
            raise ValueError(f"search did not terminate within {max_steps} steps")
    return path, length


# ===================================================================== reactive decision-tree strategy (Sec. 4.1)
SUBSETS = ("a", "a-b", "a-c", "a-d")


_ATTRS_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def edge_attributes(market: Market, fine: tuple) -> "EdgeAttributes":
    """The (cached) :class:`EdgeAttributes` of ``market`` over the product vocabulary ``fine``."""
    per_market = _ATTRS_CACHE.setdefault(market, {})
    if fine not in per_market:
        per_market[fine] = EdgeAttributes(market, fine)
    return per_market[fine]


@dataclass(eq=False)
class EdgeAttributes:
    """The binary edge attributes of Table 4.1 for one market. Columns: 1 visited | products visible |
    categories visible | short-range normal, cooling, freezer, counter (subset a) | expected relative position,
    smallest avg Euclidean, smallest avg path product distance (b) | current main, next main, next wall, towards
    entrance, exit, back (c) | long-range cooling, freezer, grocery (d)."""

    market: Market
    fine: tuple[str, ...]                 # product vocabulary (columns of "product visible")

    @cached_property
    def edges(self) -> list[tuple[int, int]]:
        return list(self.market.edges)

    @cached_property
    def edge_index(self) -> dict:
        return {e: k for k, e in enumerate(self.edges)}

    @property
    def n_columns(self) -> int:
        return 1 + len(self.fine) + 20 + 4 + 3 + 6 + 3

    def subset_columns(self, subset: str) -> np.ndarray:
        if subset not in SUBSETS:
            raise ValueError(f"subset: must be one of {', '.join(SUBSETS)}, got {subset!r}")
        a = 1 + len(self.fine) + 20 + 4
        end = {"a": a, "a-b": a + 3, "a-c": a + 9, "a-d": a + 12}[subset]
        return np.arange(end)

    @cached_property
    def edge_products(self) -> list[np.ndarray]:
        """Indices (into ``fine``) of the products visible along each edge (PRODVIS, Eq. 4.1)."""
        m = self.market
        col = {p: k for k, p in enumerate(self.fine)}
        out = []
        for e in self.edges:
            short = m.edge_visible_shelves[e][0]
            names = {n for s in short for n in m.shelf_products[s]}
            out.append(np.array(sorted(col[n] for n in names if n in col), dtype=int))
        return out

    @cached_property
    def static(self) -> np.ndarray:
        """(n_edges, n_columns) bool with the target-independent attributes (columns of b and visited zero)."""
        m = self.market
        x = np.zeros((len(self.edges), self.n_columns), dtype=bool)
        n_f = len(self.fine)
        cat_col = {c: 1 + n_f + k for k, c in enumerate(CATEGORIES)}
        type_col = {t: 1 + n_f + 20 + k for k, t in enumerate(("normal", "cooling", "freezer", "counter"))}
        c0 = 1 + n_f + 20 + 4 + 3
        lm = m.landmarks
        for k, (u, v) in enumerate(self.edges):
            x[k, 1 + self.edge_products[k]] = True
            short, long = m.edge_visible_shelves[(u, v)]
            for s in short:
                for n in m.shelf_products[s]:
                    x[k, cat_col[m.products[m.product_index[n]].category]] = True
                if m.shelf_type[s] in type_col:
                    x[k, type_col[m.shelf_type[s]]] = True
            x[k, c0 + 0] = m.node_flags[u, 0]
            x[k, c0 + 1] = m.node_flags[v, 0]
            x[k, c0 + 2] = m.node_flags[v, 1]
            for j, key in enumerate(("entrance", "exit", "back")):
                x[k, c0 + 3 + j] = m.dist[v, lm[key]] < m.dist[u, lm[key]]
            long_types = {m.shelf_type[s] for s in long}
            for j, t in enumerate(("cooling", "freezer", "grocery")):
                x[k, c0 + 6 + j] = t in long_types
        return x

    def target_columns(self, stats: "ProductStats", product: str) -> np.ndarray:
        """(n_edges, 3) bool: subset b for ``product`` (Eqs. 4.5-4.8) from training-market statistics."""
        m = self.market
        out = np.zeros((len(self.edges), 3), dtype=bool)
        if product not in stats.index:
            return out
        q = stats.index[product]
        rp = m.rel_pos(m.node_xy)
        exp = stats.exp_rel_pos[q]
        avg = np.full((len(self.edges), 2), np.inf)
        for k, (u, v) in enumerate(self.edges):
            out[k, 0] = abs(rp[v] - exp) < abs(rp[u] - exp)
            vis = [stats.index[self.fine[i]] for i in self.edge_products[k] if self.fine[i] in stats.index]
            if vis:
                avg[k] = np.nanmean(stats.eucl[q, vis]), np.nanmean(stats.path[q, vis])
        for u in range(m.n_nodes):
            ks = [self.edge_index[(u, int(v))] for v in m.graph.successors(u)]
            for j in range(2):
                vals = avg[ks, j]
                if np.isfinite(vals).any():
                    out[np.array(ks)[vals == np.nanmin(vals)], 1 + j] = True
        return out

    def matrix(self, stats: "ProductStats", product: str) -> np.ndarray:
        """(n_edges, n_columns) attributes for ``product`` with every edge unvisited."""
        x = self.static.copy()
        b0 = 1 + len(self.fine) + 24
        x[:, b0:b0 + 3] = self.target_columns(stats, product)
        return x


@dataclass(frozen=True)
class ProductStats:
    """Training-market statistics of Sec. 4.1.2.1: expected relative position (Eq. 4.7), and average Euclidean
    and path distances between products (Eq. 4.8's prodDist; NaN if two products never met)."""

    products: tuple
    exp_rel_pos: np.ndarray
    eucl: np.ndarray
    path: np.ndarray

    @cached_property
    def index(self):
        return {p: i for i, p in enumerate(self.products)}


def product_stats(markets: list[Market]) -> ProductStats:
    products = tuple(sorted({p for m in markets for p in m.product_names}))
    idx = {p: i for i, p in enumerate(products)}
    n = len(products)
    rel_sum, rel_cnt = np.zeros(n), np.zeros(n)
    e_sum, p_sum, cnt = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for m in markets:
        rp = m.rel_pos(m.shelf_xy)
        cols = np.array([idx[p] for p in m.product_names])
        cent = np.array([m.shelf_xy[m.shelves_of_product[p]].mean(0) for p in m.product_names])
        acc = [m.shelf_access[m.shelves_of_product[p]] for p in m.product_names]
        for k, p in enumerate(m.product_names):
            sh = m.shelves_of_product[p]
            rel_sum[cols[k]] += rp[sh].sum()
            rel_cnt[cols[k]] += len(sh)
        e = np.linalg.norm(cent[:, None] - cent[None], axis=2)
        pd = np.array([[m.dist[np.ix_(a, b)].min() for b in acc] for a in acc])
        e_sum[np.ix_(cols, cols)] += e
        p_sum[np.ix_(cols, cols)] += pd
        cnt[np.ix_(cols, cols)] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return ProductStats(products, rel_sum / np.maximum(rel_cnt, 1), e_sum / cnt, p_sum / cnt)


def tree_examples(attrs: EdgeAttributes, stats: ProductStats, product: str, tolerance: float = 1.0):
    """Positive and negative edge examples from the (near-)optimal paths from every start node (Sec. 4.1.2.2):
    an edge is positive when it starts a path at most ``tolerance`` metres longer than the shortest."""
    m = attrs.market
    goals = m.target_nodes(product)
    d_goal = m.dist[:, goals].min(axis=1)
    base = attrs.matrix(stats, product)
    rows, labels = [], []
    for s in range(m.n_nodes):
        if d_goal[s] == 0:
            continue
        target = int(goals[np.argmin(m.dist[s, goals])])
        path = m.paths[s][target]
        used = set()
        for u, nxt in itertools.pairwise(path):
            for v in m.graph.successors(u):
                k = attrs.edge_index[(u, int(v))]
                row = base[k].copy()
                row[0] = _visited((u, int(v)), used)
                rows.append(row)
                labels.append(m.dist[u, v] + d_goal[v] <= d_goal[u] + tolerance)
            used.add((u, nxt))
    return np.array(rows), np.array(labels, dtype=int)


@dataclass(frozen=True)
class PrunedTree:
    """A fitted scikit-learn tree after reduced-error pruning: same arrays, collapsed nodes become leaves."""

    children_left: np.ndarray
    children_right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    leaf_class: np.ndarray
    classes: np.ndarray

    def apply(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        node = np.zeros(len(X), dtype=int)
        while True:
            inner = self.children_left[node] >= 0
            if not inner.any():
                return node
            i = np.flatnonzero(inner)
            go_left = X[i, self.feature[node[i]]] <= self.threshold[node[i]]
            node[i] = np.where(go_left, self.children_left[node[i]], self.children_right[node[i]])

    def predict(self, X) -> np.ndarray:
        return self.classes[self.leaf_class[self.apply(X)]]

    @property
    def n_leaves(self) -> int:
        return int(self._reachable_leaves().sum())

    def _reachable_leaves(self):
        leaves = np.zeros(len(self.children_left), dtype=bool)
        stack = [0]
        while stack:
            i = stack.pop()
            if self.children_left[i] < 0:
                leaves[i] = True
            else:
                stack += [self.children_left[i], self.children_right[i]]
        return leaves


def as_pruned_tree(clf: DecisionTreeClassifier) -> PrunedTree:
    t = clf.tree_
    return PrunedTree(t.children_left.copy(), t.children_right.copy(), t.feature.copy(), t.threshold.copy(),
                      np.argmax(t.value[:, 0, :], axis=1), clf.classes_.copy())


def reduced_error_prune(clf: DecisionTreeClassifier, X_prune, y_prune) -> PrunedTree:
    """Reduced-error pruning (Sec. 4.1.2.3) on top of a fitted scikit-learn tree: bottom-up, a subtree becomes a
    leaf (predicting the majority class of its training samples) when that does not raise the number of errors
    on the pruning set; so the pruning-set error never increases."""
    tree = as_pruned_tree(clf)
    left, right = tree.children_left.copy(), tree.children_right.copy()
    y_idx = np.searchsorted(tree.classes, np.asarray(y_prune))
    reach = clf.decision_path(np.asarray(X_prune, dtype=np.float32)).tocsc()
    n_nodes = len(left)
    leaf_err = np.array([np.sum(y_idx[reach[:, i].indices] != tree.leaf_class[i]) for i in range(n_nodes)])

    def prune(i) -> int:
        if left[i] < 0:
            return int(leaf_err[i])
        sub = prune(left[i]) + prune(right[i])
        if leaf_err[i] <= sub:
            left[i] = right[i] = -1
            return int(leaf_err[i])
        return sub

    prune(0)
    return PrunedTree(left, right, tree.feature, tree.threshold, tree.leaf_class, tree.classes)


@dataclass(frozen=True)
class TreePolicy:
    """One tree per target product: which columns it reads and the (possibly pruned) tree."""

    subset: str
    columns: np.ndarray
    trees: dict


@dataclass(frozen=True)
class TreeData:
    """Training examples of the reactive strategy: per target product all-column attribute rows and labels."""

    examples: dict
    stats: ProductStats
    fine: tuple


def tree_training_data(training: list[Market], products, fine: tuple | None = None) -> TreeData:
    """Edge examples (Sec. 4.1.2.2) for every target product from the training markets."""
    fine = fine or tuple(sorted({p for m in training for p in m.product_names}))
    stats = product_stats(training)
    attrs = [edge_attributes(m, fine) for m in training]
    examples = {}
    for product in products:
        parts = [tree_examples(a, stats, product) for a in attrs if product in a.market.product_index]
        if not parts:
            raise ValueError(f"target: product {product!r} is in no training market")
        examples[product] = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))
    return TreeData(examples, stats, fine)


def fit_tree_policy(data: TreeData, subset: str = "a-d", pruned: bool = False, seed: int = 0,
                    max_depth: int = 4, prune_fraction: float = 0.25) -> TreePolicy:
    """One ID3 tree per product (scikit-learn, entropy criterion) on the columns of ``subset``. ``pruned``:
    max-depth pruning at ``max_depth`` and reduced-error pruning on a ``prune_fraction`` split (the
    "a-d, pruned" variant of Sec. 4.1.3); else grown to purity."""
    columns = EdgeAttributes(None, data.fine).subset_columns(subset)
    rng = np.random.default_rng(seed)
    trees = {}
    for product, (X_all, y) in data.examples.items():
        X = X_all[:, columns].astype(np.float32)
        if pruned:
            perm = rng.permutation(len(y))
            n_prune = round(prune_fraction * len(y))
            grow, hold = perm[n_prune:], perm[:n_prune]
            clf = DecisionTreeClassifier(criterion="entropy", max_depth=max_depth, random_state=seed)
            clf.fit(X[grow], y[grow])
            trees[product] = reduced_error_prune(clf, X[hold], y[hold])
        else:
            clf = DecisionTreeClassifier(criterion="entropy", random_state=seed).fit(X, y)
            trees[product] = as_pruned_tree(clf)
    return TreePolicy(subset, columns, trees)


class TreeSearch:
    """The reactive strategy in a test market: promising edges by the product's tree, random among them; else a
    random unvisited edge; else the nearest node with an unvisited edge. With ``skip_visited`` (default) a
    visited edge is never promising: the root split "edge visited -> not promising" of the thesis' learned trees
    (Fig. 4.4), which our training paths (never revisiting an edge) rarely teach, is enforced; without it the
    robot can cycle between promising edges."""

    def __init__(self, market: Market, policy: TreePolicy, data: TreeData, skip_visited: bool = True):
        self.market, self.policy, self.stats = market, policy, data.stats
        self.attrs = edge_attributes(market, data.fine)
        self.skip_visited = skip_visited
        self._cache: dict = {}

    def _matrix(self, product):
        if product not in self._cache:
            self._cache[product] = self.attrs.matrix(self.stats, product)
        return self._cache[product]

    def search(self, start: int, product: str, rng, max_steps: int | None = None):
        """(path, length) of one stochastic search for ``product`` from ``start``."""
        if product not in self.policy.trees:
            raise ValueError(f"target: no decision tree was learned for {product!r}")
        goal_nodes = set(self.market.target_nodes(product).tolist())
        base = self._matrix(product)
        tree = self.policy.trees[product]
        cols = self.policy.columns

        def promising(u, out, used):
            ks = [self.attrs.edge_index[e] for e in out]
            x = base[ks].copy()
            x[:, 0] = [_visited(e, used) for e in out]
            keep = tree.predict(x[:, cols].astype(float)) == 1
            return [e for e, k in zip(out, keep) if k]

        return _edge_walk(self.market, start, [goal_nodes], promising, rng, max_steps, self.skip_visited)

