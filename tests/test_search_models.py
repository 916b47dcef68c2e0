"""Local naive-Bayes models (Eqs. 4.9-4.10), MaxEnt fusion (Eq. 4.11, 2.52, 2.65) and opinion pools."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spatialzoo.data import search as ds
from spatialzoo.inference import search as si
from spatialzoo.models import search as sm

COARSE_SAME = sm.MODEL_NAMES.index("coarse category / same unit")


def toy_market(units, name="toy"):
    """A wall of shelves above a corridor of nodes; ``units`` is a list of lists of products per shelf."""
    catalogue = {p[0]: p for p in ds.PRODUCTS}
    shelves, nodes, x = [], [], 0.5
    for u, unit in enumerate(units):
        xs = []
        for products in unit:
            shelves.append({"x": x, "y": 1.0, "theta": -np.pi / 2, "type": "normal", "unit": u,
                            "products": products})
            xs.append(x)
            x += 1.0
        nodes.append({"x": float(np.mean(xs)), "y": 0.0, "main": True, "wall": False, "side": False})
        x += 2.0
    for s in shelves:
        s["access"] = int(np.argmin([abs(n["x"] - s["x"]) for n in nodes]))
    n = len(nodes)
    edges = [[i, i + 1] for i in range(n - 1)] + [[i + 1, i] for i in range(n - 1)]
    names = sorted({p for s in shelves for p in s["products"]})
    raw = {"format": ds.FORMAT, "name": name, "size": [x, 2.0],
           "products": [{"name": p, "category": catalogue[p][1], "edible": catalogue[p][2],
                         "shelf_type": catalogue[p][3]} for p in names],
           "nodes": nodes, "edges": edges, "landmarks": {"entrance": 0, "exit": n - 1, "back": n // 2},
           "shelves": shelves}
    return ds.market_from_json(raw)


@pytest.fixture(scope="module")
def toy():
    # units u0 {milk, yogurt}, u1 {milk, beer}, u2 {beer, chips}, u3 {chips}
    train = toy_market([[["milk"], ["yogurt"]], [["milk"], ["beer"]], [["beer"], ["chips"]], [["chips"]]])
    vocab = sm.vocabulary([train])
    return train, vocab, sm.fit_local_models([sm.MarketArrays(train, vocab)])


def test_conditionals_and_posterior_by_hand(toy):
    _, vocab, local = toy
    q = local.product_index["milk"]
    same = sm.RELATIONS.index("same unit")
    dairy, alcohol, snacks = (vocab.index[(1, c)] for c in ("dairy", "alcohol", "snacks"))
    # units with milk: u0 (other object: yogurt -> dairy), u1 (beer -> alcohol); without: u2, u3
    assert local.n_pos[q] == 2 and local.n_neg[q] == 2
    assert local.pos[q, same, [dairy, alcohol, snacks]].tolist() == [1, 1, 0]
    assert local.neg[q, same, [dairy, alcohol, snacks]].tolist() == [0, 1, 2]
    # m-estimate, base rates dairy 2/6, alcohol 3/6, snacks 3/6, two pseudo-units
    np.testing.assert_allclose(local.p_given_present[q, same, [dairy, alcohol, snacks]], [5 / 12, 1 / 2, 1 / 4])
    np.testing.assert_allclose(local.p_given_absent[q, same, [dairy, alcohol, snacks]], [1 / 6, 1 / 2, 3 / 4])
    # a unit where a dairy and a snacks product have been seen: Eq. (4.10) gives (5/48) / (5/48 + 6/48)
    observed = np.zeros((3, vocab.n_values))
    observed[0, [dairy, snacks]] = 1
    observed[1, alcohol] = 1
    rel = np.broadcast_to(np.eye(3), (5, 3, 3))
    out = np.asarray(sm.local_probabilities(rel, observed, local.log_odds[q], vocab.attr_onehot))
    np.testing.assert_allclose(out[:, COARSE_SAME], [5 / 11, 1 / 2, 1 / 2])


def test_counts_match_brute_force_on_all_relations(toy):
    train, vocab, local = toy
    arrays = sm.MarketArrays(train, vocab)
    rel = arrays.relations
    units = [{p for s in sh for p in train.shelf_products[s]} for sh in train.unit_shelves]
    values = {p.name: [(0, p.name), (1, p.category), (2, p.shelf_type), (3, p.edible)] for p in train.products}
    for q_name, j in itertools.product(train.product_names, range(5)):
        q = local.product_index[q_name]
        pos, neg = np.zeros(vocab.n_values), np.zeros(vocab.n_values)
        for x in range(train.n_units):
            seen = {vocab.index[v] for u in np.flatnonzero(rel[j, x]) for p in units[u] if p != q_name
                    for v in values[p]}
            for v in seen:
                (pos if q_name in units[x] else neg)[v] += 1
        np.testing.assert_array_equal(local.pos[q, j], pos)
        np.testing.assert_array_equal(local.neg[q, j], neg)


def test_relations_of_toy_market(toy):
    train, vocab, _ = toy
    rel = sm.MarketArrays(train, vocab).relations
    assert rel.shape == (5, 4, 4)
    assert all(np.diag(r).all() for r in rel)                       # reflexive
    assert not rel[1, 0, 1]                                          # 2 m gap: not adjacent
    assert rel[3, 0, 1] and not rel[3, 0, 3]                         # shelves 3 m apart, 11 m apart


def test_local_probabilities_match_naive_bayes_loop(toy):
    _, vocab, local = toy
    test = toy_market([[["yogurt"], ["beer"]], [["milk"], ["chips"]], [["beer"]]], name="test")
    arrays = sm.MarketArrays(test, vocab)
    observed = np.array([True, True, False, False, True])
    obs_values = arrays.observed_values(observed)
    q = local.product_index["milk"]
    out = np.asarray(sm.local_probabilities(arrays.relations.astype(float), obs_values.astype(float),
                                            local.log_odds[q], vocab.attr_onehot))
    for x, (i, j) in itertools.product(range(test.n_units), itertools.product(range(4), range(5))):
        seen = {v for u in np.flatnonzero(arrays.relations[j, x]) for v in np.flatnonzero(obs_values[u])
                if vocab.value_attr[v] == i}
        num = np.prod([local.p_given_present[q, j, v] for v in seen])
        den = num + np.prod([local.p_given_absent[q, j, v] for v in seen])
        np.testing.assert_allclose(out[x, i * 5 + j], num / den, rtol=1e-10)


def random_training_set(seed=0, n=40, u=6, m=5):
    rng = np.random.default_rng(seed)
    probs = rng.uniform(0.02, 0.98, (n, u, m))
    mask = rng.random((n, u)) < 0.8
    mask[:, 0] = True
    target = np.zeros((n, u))
    for k in range(n):
        cand = np.flatnonzero(mask[k])
        hits = rng.choice(cand, size=min(len(cand), 1 + rng.integers(2)), replace=False)
        target[k, hits] = 1.0 / len(hits)
    return si.TrainingSet(probs, mask, target, np.array(["x"] * n), np.array(["p"] * n))


def test_maxent_gradient_is_eq_2_65():
    ts = random_training_set()
    feats, mask, target = (jnp.asarray(a) for a in (ts.probs, ts.mask, ts.target))
    w = jnp.asarray(np.random.default_rng(1).normal(size=feats.shape[-1]))
    auto = jax.grad(sm.avg_log_likelihood)(w, feats, mask, target)
    np.testing.assert_allclose(sm.maxent_gradient(w, feats, mask, target), auto, rtol=1e-10, atol=1e-12)
    # and the numpyro model with a flat prior is the same likelihood (per example)
    nlp = jax.jit(si.negative_log_posterior(ts, "cont", prior_scale=None))
    np.testing.assert_allclose(nlp(w), -sm.avg_log_likelihood(w, feats, mask, target), rtol=1e-10)
    np.testing.assert_allclose(jax.grad(nlp)(w), -auto, rtol=1e-8, atol=1e-12)


def test_maxent_property_at_the_fitted_weights():
    ts = random_training_set(seed=3)
    fit = si.fit_map(ts, "cont", prior_scale=None, steps=1500)
    emp, model = sm.feature_expectations(jnp.asarray(fit.weights), jnp.asarray(ts.probs), jnp.asarray(ts.mask),
                                         jnp.asarray(ts.target))
    np.testing.assert_allclose(model, emp, atol=1e-7)
    assert fit.grad_norm < 1e-6
    assert fit.objective[-1] < fit.objective[0]
    # with a Normal prior the MAP is shrunk and the expectations differ by lambda / (N sigma^2)
    fit2 = si.fit_map(ts, "cont", prior_scale=0.5, steps=3000)
    assert fit2.grad_norm < 1e-6
    emp2, model2 = sm.feature_expectations(jnp.asarray(fit2.weights), jnp.asarray(ts.probs),
                                           jnp.asarray(ts.mask), jnp.asarray(ts.target))
    np.testing.assert_allclose(emp2 - model2, fit2.weights / (len(ts) * 0.25), atol=1e-6)
    assert np.linalg.norm(fit2.weights) < np.linalg.norm(fit.weights)


def test_features_and_pools():
    probs = jnp.asarray([[0.1, 0.5, 0.99], [0.3, 0.25, 0.8], [0.9, 0.7, 0.74]])
    mask = jnp.asarray([True, True, False])
    disc = np.asarray(sm.features(probs, "discr")).reshape(3, 3, 4)
    np.testing.assert_array_equal(disc.argmax(-1), [[0, 2, 3], [1, 1, 3], [3, 2, 2]])
    assert disc.sum() == 9
    np.testing.assert_allclose(sm.features(probs, "log"), np.log(probs))
    lin = np.asarray(sm.pool_belief(probs, mask, "linear"))
    np.testing.assert_allclose(lin, [0.53 / 0.98, 0.45 / 0.98, 0], rtol=1e-12)   # row means 0.53, 0.45
    geo = np.asarray(sm.pool_belief(probs, mask, "log"))
    g = np.cbrt(np.prod(np.asarray(probs), axis=1)) * np.array([1, 1, 0])
    np.testing.assert_allclose(geo, g / g.sum(), rtol=1e-12)
    single = np.asarray(sm.pool_belief(probs, mask, "log", models=(1,)))
    np.testing.assert_allclose(single, [0.5 / 0.75, 0.25 / 0.75, 0], rtol=1e-12)
    with pytest.raises(ValueError, match="feature"):
        sm.features(probs, "bins")


def test_fusion_refuses_bad_settings():
    with pytest.raises(ValueError, match="weights"):
        si.Fusion("maxent", "log", tuple(range(3)))
    with pytest.raises(ValueError, match="pool"):
        si.Fusion("pool", "median")


def test_nuts_posterior_centres_on_map():
    ts = random_training_set(seed=5, n=30, u=5, m=3)
    fit = si.fit_map(ts, "cont", prior_scale=1.0, steps=800)
    run = si.nuts(ts, "cont", prior_scale=1.0, chains=1, draws=300, warmup=200, seed=0, progress=False)
    draws = np.asarray(run.get_samples()["weights"])
    sd = draws.std(0)
    assert np.all(np.abs(draws.mean(0) - fit.weights) < 0.5 * sd + 0.05)
    _, cov = si.laplace_draws(ts, fit, "cont", 1.0, chains=1, draws=4000, seed=0)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), sd, rtol=0.25)


@pytest.mark.parametrize("scale", [50.0, 500.0, 5000.0])
@pytest.mark.parametrize("kind", ["cont", "log"])
def test_maxent_log_probs_match_scipy_log_softmax_with_large_weights(kind, scale):
    """Eq. (4.11) normalised stably: with weights ~50 and larger, lambda . f reaches +-1000 and beyond (cont
    features in [0, 1] overflow exp, log features near log 1e-12 underflow it), so a log-softmax that does not
    subtract the maximum gives inf/nan; the masked entries must stay -inf and the rest match scipy."""
    from scipy.special import log_softmax

    rng = np.random.default_rng(7)
    n, u = 6, 9
    probs = np.concatenate([rng.uniform(1e-13, 1e-9, size=(n // 2, u, 20)),   # log features ~ -25: underflow
                            rng.uniform(0.95, 1.0, size=(n - n // 2, u, 20))])  # cont logits ~ 20 x scale
    mask = rng.random((n, u)) < 0.7
    mask[:, 0] = mask[:, 4] = True
    w = scale * (1.0 + 0.2 * rng.standard_normal(20))
    feats = np.asarray(sm.features(jnp.asarray(probs), kind))
    logits = np.where(mask, feats @ w, -np.inf)
    expected = log_softmax(logits, axis=-1)
    got = np.asarray(sm.maxent_log_probs(jnp.asarray(w), jnp.asarray(feats), jnp.asarray(mask)))
    assert np.isfinite(got[mask]).all()
    np.testing.assert_array_equal(got[~mask], -np.inf)
    np.testing.assert_allclose(got[mask], expected[mask], rtol=1e-9, atol=1e-9)
    # the likelihood and its gradient (Eqs. 2.62, 2.65) through the same normalisation stay finite and exact
    target = np.zeros((n, u))
    target[:, 0] = target[:, 4] = 0.5
    ll = float(sm.avg_log_likelihood(jnp.asarray(w), jnp.asarray(feats), jnp.asarray(mask), jnp.asarray(target)))
    np.testing.assert_allclose(ll, np.mean(0.5 * (expected[:, 0] + expected[:, 4])), rtol=1e-9)
    grad = np.asarray(sm.maxent_gradient(jnp.asarray(w), jnp.asarray(feats), jnp.asarray(mask),
                                         jnp.asarray(target)))
    p = np.exp(expected)
    np.testing.assert_allclose(grad, np.mean(np.einsum("nu,num->nm", target - p, feats), axis=0),
                               rtol=1e-7, atol=1e-9)
