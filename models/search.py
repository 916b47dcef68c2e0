"""The inference-based search model of Sec. 4.2: local naive-Bayes co-occurrence models fused by MaxEnt.

Locations are shelf wall units x of a market. An observed object contributes, for every unit x it is related
to by a spatial relation r_j (Fig. 4.8: same unit, adjacent unit, shared access node, Euclidean distance < 4 m,
path distance < 4 m; all reflexive), one value a of each attribute A_i (fine category, coarse category, shelf
type, edible). Each of the 4 x 5 = 20 local models is a binary naive-Bayes classifier over the *set* of
attribute values a(z[x, r_j, A_i]) seen in units related to x (Eqs. 4.9-4.10, uniform prior p(x)):

    p_ij(x | z) = prod_a p(A_i=a | o_q, r_j) / sum_{o in {o_q, not o_q}} prod_a p(A_i=a | o, r_j)
               = sigmoid(sum_a log p(A_i=a | o_q, r_j) - log p(A_i=a | not o_q, r_j)).

The conditionals are counted on fully known training markets (Laplace smoothing): p(A_i=a | o_q, r_j) is the
fraction of units holding the query product o_q whose related units hold *another* object with A_i = a, and
p(A_i=a | not o_q, r_j) the same fraction over units without o_q.

The local outputs become features f(x, z) of a MaxEnt model over the candidate units (Eq. 4.11)

    p(x | z) = exp(lambda . f(x, z)) / sum_x' exp(lambda . f(x', z)),

with f the probabilities ("cont"), their four-bin one-hot discretisation ("discr") or their logarithms ("log").
:func:`maxent_model` writes it declaratively in numpyro with a Normal prior on lambda; the MaxEnt log-likelihood
and its gradient, the difference of empirical and model feature expectations (Eq. 2.65, Appendix A.3), are
:func:`avg_log_likelihood` and :func:`maxent_gradient`. The linear and logarithmic opinion pools and the single
local models are :func:`pool_belief`.
"""

import weakref
from dataclasses import dataclass
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import shapely
from numpyro import handlers

from spatialzoo import config as config_rules
from spatialzoo.data.search import CATEGORIES, SHELF_TYPES, Market

ATTRIBUTES = ("fine category", "coarse category", "shelf type", "edible")
RELATIONS = ("same unit", "adjacent unit", "shared access node", "euclidean < 4 m", "path < 4 m")
MODEL_NAMES = tuple(f"{a} / {r}" for a in ATTRIBUTES for r in RELATIONS)
"""The 20 local models, attribute-major: models 1-3 of Table 4.4 are indices 0, 1, 2 (fine category with
same unit, adjacent unit and shared access node)."""
FEATURES = ("log", "cont", "discr")
N_BINS = 4
RELATION_DISTANCE = 4.0
ADJACENT_GAP = 0.3
_EPS = 1e-12
_MASKED = -1e30


# ===================================================================== attribute values
@dataclass(frozen=True)
class Vocabulary:
    """The attribute values: every fine category (product name) of the markets, the coarse categories, the
    shelf types and edible yes/no, concatenated; ``value_attr[v]`` is the attribute index of value v."""

    fine: tuple[str, ...]

    @cached_property
    def values(self) -> tuple[tuple[int, object], ...]:
        return (tuple((0, f) for f in self.fine) + tuple((1, c) for c in CATEGORIES)
                + tuple((2, t) for t in SHELF_TYPES) + ((3, False), (3, True)))

    @cached_property
    def index(self) -> dict:
        return {v: k for k, v in enumerate(self.values)}

    @property
    def n_values(self) -> int:
        return len(self.values)

    @cached_property
    def value_attr(self) -> np.ndarray:
        return np.array([a for a, _ in self.values])

    @cached_property
    def attr_onehot(self) -> np.ndarray:
        """(n_values, 4) membership of each value in its attribute."""
        return np.eye(len(ATTRIBUTES))[self.value_attr]

    def product_values(self, market: Market) -> np.ndarray:
        """(n_products, n_values) bool: the four attribute values of every product of ``market``."""
        out = np.zeros((len(market.products), self.n_values), dtype=bool)
        for k, p in enumerate(market.products):
            for key in ((0, p.name), (1, p.category), (2, p.shelf_type), (3, p.edible)):
                out[k, self.index[key]] = True
        return out


def vocabulary(markets) -> Vocabulary:
    return Vocabulary(tuple(sorted({name for m in markets for name in m.product_names})))


# ===================================================================== spatial relations between units
_RELATIONS_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _unit_min(d: np.ndarray, shelves) -> np.ndarray:
    """(n_units, n_units) minimum of a shelf-by-shelf matrix over the shelves of each pair of units."""
    per_col = np.stack([d[:, sh].min(axis=1) for sh in shelves], axis=1)          # (S, U)
    return np.stack([per_col[sh].min(axis=0) for sh in shelves])                  # (U, U)


def unit_relations(market: Market) -> np.ndarray:
    """(5, n_units, n_units) bool: the reflexive relations of Fig. 4.8 in the order of ``RELATIONS``
    (cached per market)."""
    if market in _RELATIONS_CACHE:
        return _RELATIONS_CACHE[market]
    n_u = market.n_units
    shelves = market.unit_shelves
    same = np.eye(n_u, dtype=bool)
    unions = [shapely.union_all([market.shelf_polygons[s] for s in sh]) for sh in shelves]
    adjacent = np.array([[shapely.distance(a, b) <= ADJACENT_GAP for b in unions] for a in unions])
    access = [set(market.shelf_access[sh].tolist()) for sh in shelves]
    shared = np.array([[bool(a & b) for b in access] for a in access])
    d_shelf = np.linalg.norm(market.shelf_xy[:, None] - market.shelf_xy[None], axis=2)
    d_path = market.dist[market.shelf_access][:, market.shelf_access]
    eucl = _unit_min(d_shelf, shelves) < RELATION_DISTANCE
    path = _unit_min(d_path, shelves) < RELATION_DISTANCE
    rel = np.stack([same, adjacent, shared, eucl, path])
    rel |= same[None]
    rel.setflags(write=False)
    _RELATIONS_CACHE[market] = rel
    return rel


@dataclass(eq=False)
class MarketArrays:
    """What the model needs of one market: relations, the unit of every shelf, attribute values per shelf."""

    market: Market
    vocab: Vocabulary

    @cached_property
    def relations(self) -> np.ndarray:
        return unit_relations(self.market)

    @cached_property
    def product_values(self) -> np.ndarray:
        return self.vocab.product_values(self.market)

    @cached_property
    def shelf_values(self) -> np.ndarray:
        """(n_shelves, n_values) bool: attribute values of the products in each shelf."""
        return (self.market.shelf_product_matrix.astype(float) @ self.product_values) > 0

    @cached_property
    def unit_shelf(self) -> np.ndarray:
        """(n_units, n_shelves) bool."""
        return np.eye(self.market.n_units, dtype=bool)[:, self.market.shelf_unit]

    @cached_property
    def unit_product(self) -> np.ndarray:
        """(n_units, n_products) bool: the product is in some shelf of the unit."""
        return (self.unit_shelf.astype(float) @ self.market.shelf_product_matrix) > 0

    def observed_values(self, observed_shelves: np.ndarray) -> np.ndarray:
        """(n_units, n_values) bool from a (n_shelves,) bool mask of shelves whose products have been seen."""
        idx = np.flatnonzero(observed_shelves)
        out = np.zeros((self.market.n_units, self.vocab.n_values), dtype=bool)
        np.logical_or.at(out, self.market.shelf_unit[idx], self.shelf_values[idx])
        return out

    def candidates(self, observed_shelves: np.ndarray) -> np.ndarray:
        """Units with at least one shelf not yet seen: the target may still be there."""
        return np.bincount(self.market.shelf_unit[~observed_shelves], minlength=self.market.n_units) > 0


# ===================================================================== local models (Eqs. 4.9-4.10)
@dataclass(frozen=True)
class LocalModels:
    """Counted conditionals of the 20 local models. ``pos[q, j, v]``: of the ``n_pos[q]`` training units that
    hold product q, how many have another object with value v in a unit related by r_j; ``neg``/``n_neg`` the
    same for units without q. ``log_odds[q, j, v]`` = log p(v | o_q, r_j) - log p(v | not o_q, r_j).

    Both conditionals are m-estimates shrunk towards the value's rate over all units, p0 = (pos + neg + 1) /
    (n_pos + n_neg + 2), with ``smoothing`` pseudo-units: p(v | o_q, r_j) = (pos + s p0) / (n_pos + s). (Add-one
    smoothing would, with the handful of units holding a product, make every rarely seen value evidence *for*
    the product.)"""

    vocab: Vocabulary
    products: tuple[str, ...]
    pos: np.ndarray
    n_pos: np.ndarray
    neg: np.ndarray
    n_neg: np.ndarray
    smoothing: float = 2.0

    @cached_property
    def product_index(self) -> dict[str, int]:
        return {p: i for i, p in enumerate(self.products)}

    @cached_property
    def base_rate(self) -> np.ndarray:
        return (self.pos + self.neg + 1) / (self.n_pos + self.n_neg + 2)[:, None, None]

    @cached_property
    def p_given_present(self) -> np.ndarray:
        s = self.smoothing
        return (self.pos + s * self.base_rate) / (self.n_pos[:, None, None] + s)

    @cached_property
    def p_given_absent(self) -> np.ndarray:
        s = self.smoothing
        return (self.neg + s * self.base_rate) / (self.n_neg[:, None, None] + s)

    @cached_property
    def log_odds(self) -> np.ndarray:
        return np.log(self.p_given_present) - np.log(self.p_given_absent)

    def log_odds_of(self, product: str) -> np.ndarray:
        """(5, n_values) table of ``product``; zeros (uninformative) for a product unseen in training."""
        if product not in self.product_index:
            return np.zeros((len(RELATIONS), self.vocab.n_values))
        return self.log_odds[self.product_index[product]]


def fit_local_models(training: list[MarketArrays], smoothing: float = 2.0) -> LocalModels:
    """Count the conditionals of the 20 local models on fully known training markets (Sec. 4.2.2.1)."""
    if not training:
        raise ValueError("training: at least one training market is needed")
    vocab = training[0].vocab
    products = tuple(sorted({p for t in training for p in t.market.product_names}))
    index = {p: i for i, p in enumerate(products)}
    n_r, n_v = len(RELATIONS), vocab.n_values
    pos = np.zeros((len(products), n_r, n_v))
    neg = np.zeros((len(products), n_r, n_v))
    n_pos = np.zeros(len(products))
    n_neg = np.zeros(len(products))
    for t in training:
        up = t.unit_product.astype(float)                           # (U, P)
        pv = t.product_values.astype(float)                         # (P, V)
        rel = t.relations.astype(float)                             # (R, U, U)
        related = (rel @ up) > 0                                    # (R, U, P): product p in a related unit
        counts = related.astype(float) @ pv                         # (R, U, V): products with value v
        for k, name in enumerate(t.market.product_names):
            q = index[name]
            others = (counts - related[:, :, k, None] * pv[k][None, None, :]) > 0      # exclude q itself
            here = t.unit_product[:, k]
            pos[q] += others[:, here].sum(axis=1)
            neg[q] += others[:, ~here].sum(axis=1)
            n_pos[q] += here.sum()
            n_neg[q] += (~here).sum()
    return LocalModels(vocab, products, pos, n_pos, neg, n_neg, smoothing)


def local_probabilities(relations, observed, log_odds, attr_onehot):
    """The 20 local model outputs p_ij(x | z) for every unit (Eq. 4.10), shape (..., n_units, 20).

    relations (5, U, U), observed (..., U, V) observed value indicators per unit, log_odds (5, V) of the target,
    attr_onehot (V, 4). Attribute-major model order as ``MODEL_NAMES``."""
    present = jnp.einsum("jxu,...uv->...jxv", relations, observed) > 0
    score = jnp.einsum("...jxv,jv,vi->...xij", present.astype(log_odds.dtype), log_odds, attr_onehot)
    return jax.nn.sigmoid(score).reshape(score.shape[:-2] + (len(MODEL_NAMES),))


# ===================================================================== features and fusion (Eq. 4.11)
def n_features(kind: str) -> int:
    check_kind(kind)
    return len(MODEL_NAMES) * (N_BINS if kind == "discr" else 1)


def check_kind(kind) -> None:
    """ValueError unless ``kind`` names one of the feature kinds (``FEATURES``)."""
    if kind not in FEATURES:
        raise ValueError(f"feature: must be one of {', '.join(FEATURES)}, got {kind!r}")


def features(probs, kind: str):
    """MaxEnt features from local outputs: the probabilities, four equally sized bins (one-hot), or logs."""
    check_kind(kind)
    if kind == "cont":
        return probs
    if kind == "log":
        return jnp.log(jnp.clip(probs, _EPS, 1.0))
    bins = jnp.clip(jnp.floor(probs * N_BINS).astype(int), 0, N_BINS - 1)
    return jax.nn.one_hot(bins, N_BINS, dtype=probs.dtype).reshape(probs.shape[:-1] + (-1,))


def maxent_log_probs(weights, feats, mask):
    """log p(x | z) of Eq. (4.11) over the candidate units ``mask``; -inf elsewhere."""
    logits = jnp.where(mask, feats @ weights, -jnp.inf)
    return jax.nn.log_softmax(logits, axis=-1)


def avg_log_likelihood(weights, feats, mask, target):
    """Average log-likelihood (Eq. 2.62) of examples with soft labels ``target`` (rows sum to one)."""
    logp = maxent_log_probs(weights, feats, mask)
    return jnp.mean(jnp.sum(jnp.where(target > 0, target * logp, 0.0), axis=-1))


def maxent_gradient(weights, feats, mask, target):
    """Eq. (2.65): empirical minus model feature expectation, averaged over examples."""
    p = jnp.exp(maxent_log_probs(weights, feats, mask))
    return jnp.mean(jnp.einsum("nu,num->nm", target - p, feats), axis=0)


def feature_expectations(weights, feats, mask, target):
    """(empirical, model) feature expectations, the two sides of Eq. (2.52) at the fitted weights."""
    p = jnp.exp(maxent_log_probs(weights, feats, mask))
    return (jnp.mean(jnp.einsum("nu,num->nm", target, feats), axis=0),
            jnp.mean(jnp.einsum("nu,num->nm", p, feats), axis=0))


def maxent_model(feats, mask, example, location=None, weight=None, prior_scale=1.0):
    """The MaxEnt fusion as a numpyro model: weights ~ Normal(0, prior_scale) (flat if None); each observed
    target location is Categorical over the candidate units with logits lambda . f (Eq. 4.11). ``example[k]``
    is the training example of observation k, ``weight[k]`` its share of a product found in several units."""
    m = feats.shape[-1]
    if prior_scale is None:
        w = numpyro.sample("weights", dist.ImproperUniform(dist.constraints.real_vector, (), (m,)))
    else:
        w = numpyro.sample("weights", dist.Normal(0.0, prior_scale).expand([m]).to_event(1))
    logits = jnp.where(mask, feats @ w, _MASKED)      # finite: numpyro validates logits
    n_obs = example.shape[0]
    share = jnp.ones(n_obs) if weight is None else weight
    with numpyro.plate("observations", n_obs), handlers.scale(scale=share):
        numpyro.sample("location", dist.Categorical(logits=logits[example]), obs=location)


def pool_belief(probs, mask, kind: str, models=None):
    """Opinion pools with uniform normalised weights over ``models`` (indices; default all 20): "linear"
    (weighted average), "log" (geometric mean); a single model is a pool of one. Returns p(x | z)."""
    idx = jnp.arange(probs.shape[-1]) if models is None else jnp.asarray(models)
    sub = probs[..., idx]
    if kind == "linear":
        score = jnp.log(jnp.clip(jnp.mean(sub, axis=-1), _EPS, None))
    elif kind == "log":
        score = jnp.mean(jnp.log(jnp.clip(sub, _EPS, None)), axis=-1)
    else:
        raise ValueError(f"pool: must be 'linear' or 'log', got {kind!r}")
    return jax.nn.softmax(jnp.where(mask, score, -jnp.inf), axis=-1)


# ===================================================================== the zoo config (``spatialzoo fit search``)
@dataclass(frozen=True)
class SearchConfig:
    """Hyperparameters of ``spatialzoo fit search`` (every key optional in the JSON config; ``load_config``):
    the feature kind, the Normal prior's sd on the weights, the fraction [low, high] of the held-out market's
    shelves seen, examples per market and product, the seed of the masks, and the RPROP steps of the MAP."""

    feature: str = "log"
    prior_scale: float = 1.0
    observed_fraction: tuple = (0.05, 0.5)
    n_masks: int = 1
    seed: int = 0
    map_steps: int = 600


CONFIG_RULES = {
    "feature": config_rules.one_of(FEATURES),
    "prior_scale": config_rules.number(0, None, low_open=True, what="a positive number"),
    "observed_fraction": config_rules.Constraint(lambda v: len(v) == 2 and 0 <= v[0] <= v[1] < 1,
                                                 "[low, high] with 0 <= low <= high < 1", convert=tuple),
    "n_masks": config_rules.integer(low=1),
    "seed": config_rules.integer(low=0),
    "map_steps": config_rules.integer(low=1),
}


def load_config(raw=None) -> SearchConfig:
    """``SearchConfig`` from a JSON object (None: the defaults); ValueError on unknown keys or bad values."""
    return config_rules.load_dataclass(SearchConfig, raw, CONFIG_RULES)
