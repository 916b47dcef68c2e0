"""Search strategies of Chapter 4: utility (Eq. 4.12), termination, baselines, decision trees and REP."""

import itertools

import numpy as np
import pytest
from sklearn.tree import DecisionTreeClassifier

from spatialzoo.data import search as ds
from spatialzoo.inference import search as si
from spatialzoo.models import search as sm


@pytest.fixture(scope="module")
def markets():
    return ds.load_markets(None)


@pytest.fixture(scope="module")
def setup(markets):
    vocab = sm.vocabulary(markets)
    local = sm.fit_local_models([sm.MarketArrays(m, vocab) for m in markets[:3]])
    return markets[3], local


def _check_walk(market, path, length, targets):
    for u, v in itertools.pairwise(path):
        assert market.graph.has_edge(u, v)
    assert length == pytest.approx(sum(market.dist[u, v] for u, v in itertools.pairwise(path)))
    assert any(path[-1] in market.target_nodes(t) for t in targets)


@pytest.mark.parametrize("fusion", [si.Fusion("pool", "log"), si.Fusion("pool", "linear", models=(0,)),
                                    si.Fusion("maxent", "log", tuple(np.linspace(-1, 1, 20)))])
def test_belief_search_always_ends_at_the_target(setup, fusion):
    market, local = setup
    search = si.BeliefSearch(market, local, fusion)
    rng = np.random.default_rng(0)
    for _ in range(6):
        product = market.product_names[rng.integers(len(market.products))]
        start = int(rng.integers(market.n_nodes))
        result, _ = search.search(start, [product])
        _check_walk(market, result.path, result.length, [product])
        assert result.length >= si.optimal_length(market, start, product) - 1e-9
        assert result.found == [product]


def test_uninformed_belief_search_terminates_on_generated_markets():
    for seed in (101, 102):
        m = ds.generate_market(seed)
        vocab = sm.vocabulary([m])
        empty = sm.LocalModels(vocab, (), np.zeros((0, 5, vocab.n_values)), np.zeros(0),
                               np.zeros((0, 5, vocab.n_values)), np.zeros(0))
        search = si.BeliefSearch(m, empty, si.Fusion("pool", "log"))
        for product in ("yogurt", "pizza", "shampoo"):
            result, _ = search.search(m.landmarks["entrance"], [product])
            _check_walk(m, result.path, result.length, [product])


def test_utility_picks_argmax_of_eq_4_12(setup):
    market, local = setup
    search = si.BeliefSearch(market, local, si.Fusion("pool", "log"), alpha=0.4)
    state = si.SearchState.start(market, market.landmarks["entrance"])
    p = np.random.default_rng(4).random(market.n_nodes)
    p[state.visited] = 0.0
    goal = search.choose_goal(state, p)
    d = market.dist[state.node]
    allowed = ~state.visited
    u = 0.4 * p / p[allowed].max() - 0.6 * d / d[allowed].max()
    assert goal == np.flatnonzero(allowed)[np.argmax(u[allowed])]
    assert si.BeliefSearch(market, local, si.Fusion("pool", "log"), alpha=1.0).choose_goal(state, p) == np.argmax(p)
    with pytest.raises(ValueError, match="alpha"):
        si.BeliefSearch(market, local, si.Fusion("pool", "log"), alpha=1.5)


def test_single_run_keeps_the_map_and_multi_product_search(setup):
    market, local = setup
    search = si.BeliefSearch(market, local, si.Fusion("pool", "log"))
    start = market.landmarks["entrance"]
    products = ["milk", "beer", "pizza"]
    result, state = search.search(start, products)
    assert sorted(result.found) == sorted(products)
    assert np.all(np.diff(result.found_at) >= 0) and result.found_at[-1] == pytest.approx(result.length)
    # single run: a product seen on the way is walked to directly afterwards
    seen = [p for p in market.product_names if state.observed[market.shelves_of_product[p]].any()
            and p not in products]
    shelves = market.shelves_of_product[seen[0]]
    known = np.unique(market.shelf_access[shelves[state.observed[shelves]]])
    again, _ = search.search(state.node, [seen[0]], state=state)
    assert again.length == pytest.approx(market.dist[again.path[0], known].min())
    fresh, _ = search.search(again.path[0], [seen[0]])          # the restart variant forgets it
    assert fresh.length >= again.length
    with pytest.raises(ValueError, match="target: product 'caviar'"):
        search.search(start, ["caviar"])


def test_exploration_and_optimal(markets):
    m = markets[0]
    rng = np.random.default_rng(0)
    for product in ("yogurt", "beer", "apples"):
        start = m.landmarks["entrance"]
        path, length = si.exploration_search(m, start, product, rng)
        _check_walk(m, path, length, [product])
        assert length >= si.optimal_length(m, start, product) - 1e-9
    assert si.optimal_length(m, m.target_nodes("beer")[0], "beer") == 0.0


def test_reduced_error_pruning_never_increases_pruning_error():
    rng = np.random.default_rng(0)
    pruned_some = False
    for seed in range(8):
        X = rng.random((400, 12)) < 0.5
        y = (X[:, 0] & X[:, 1]) | (rng.random(400) < 0.25)
        grow, hold = slice(0, 300), slice(300, 400)
        clf = DecisionTreeClassifier(criterion="entropy", random_state=seed).fit(X[grow], y[grow])
        full = si.as_pruned_tree(clf)
        np.testing.assert_array_equal(full.predict(X), clf.predict(X))
        pruned = si.reduced_error_prune(clf, X[hold], y[hold])
        before = np.sum(clf.predict(X[hold]) != y[hold])
        after = np.sum(pruned.predict(X[hold]) != y[hold])
        assert after <= before
        pruned_some |= pruned.n_leaves < full.n_leaves
    assert pruned_some


def test_edge_attributes_follow_table_4_1(markets):
    m = markets[0]
    stats = si.product_stats(markets[1:])
    fine = tuple(sorted({p for mk in markets for p in mk.product_names}))
    attrs = si.EdgeAttributes(m, fine)
    x = attrs.matrix(stats, "yogurt")
    assert x.shape == (len(m.edges), 1 + len(fine) + 20 + 4 + 3 + 6 + 3)
    assert not x[:, 0].any()
    k = int(np.argmax([len(p) for p in attrs.edge_products]))
    names = {fine[i] for i in np.flatnonzero(x[k, 1:1 + len(fine)])}
    short = m.edge_visible_shelves[attrs.edges[k]][0]
    assert names == {p for s in short for p in m.shelf_products[s]}
    c0 = 1 + len(fine) + 24 + 3
    for k, (u, v) in enumerate(attrs.edges):
        assert x[k, c0 + 3] == (m.dist[v, m.landmarks["entrance"]] < m.dist[u, m.landmarks["entrance"]])
        assert x[k, c0 + 1] == m.node_flags[v, 0]
    assert [len(attrs.subset_columns(s)) for s in si.SUBSETS] == [1 + len(fine) + 24 + n for n in (0, 3, 9, 12)]


def test_tree_search_learns_and_terminates(markets):
    data = si.tree_training_data(markets[:3], ["yogurt", "beer"])
    X, y = data.examples["yogurt"]
    assert X.shape[0] == y.shape[0] > 100 and 0 < y.mean() < 0.7
    assert not y[X[:, 0]].any()                    # a visited edge never starts an optimal path
    policy = si.fit_tree_policy(data, subset="a-d", pruned=True)
    full = si.fit_tree_policy(data, subset="a-d")
    assert policy.trees["yogurt"].n_leaves <= min(16, full.trees["yogurt"].n_leaves)
    search = si.TreeSearch(markets[3], policy, data)
    rng = np.random.default_rng(1)
    for product in ("yogurt", "beer"):
        path, length = search.search(markets[3].landmarks["entrance"], product, rng)
        _check_walk(markets[3], path, length, [product])
    with pytest.raises(ValueError, match="no decision tree"):
        search.search(0, "pizza", rng)
