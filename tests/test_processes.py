"""Tests of the Bayesian-nonparametric building blocks (thesis Sec. 2.5.1-2.5.2, models/processes.py).

Restaurant and stick-breaking forms are compared in distribution with exact laws: the CRP's partition
probabilities and number-of-tables law, the IBP's Poisson law of the number of dishes, and exact enumeration of
small IBP matrices. Empirical frequencies are compared with Pearson's chi-square test over bins whose expected
count is at least 5 (rarer bins and any unenumerated mass are pooled), rejecting at p < 1e-3; where it matters a
deliberately wrong law is shown to be rejected by the same draws, so each test has the power to fail.
"""

import itertools
import math
from collections import Counter

import numpy as np
import pytest
from scipy import stats

from spatialzoo.models import processes as P
from spatialzoo.models.processes import set_partitions

P_REJECT = 1e-3
MIN_EXPECTED = 5.0


def pooled_chisquare_pvalue(observed: Counter, probs: dict) -> float:
    """Pearson chi-square p-value of ``observed`` counts against ``probs`` (category -> probability).

    Categories with an expected count below MIN_EXPECTED, observed categories missing from ``probs`` and the
    mass that ``probs`` leaves out are pooled into one bin (merged into the smallest bin if still too rare)."""
    n = sum(observed.values())
    big = [k for k in sorted(probs, key=probs.get, reverse=True) if n * probs[k] >= MIN_EXPECTED]
    f_obs = [float(observed.get(k, 0)) for k in big]
    f_exp = [n * probs[k] for k in big]
    other_obs, other_exp = n - sum(f_obs), n - sum(f_exp)
    if other_exp >= MIN_EXPECTED:
        f_obs.append(other_obs)
        f_exp.append(other_exp)
    else:
        f_obs[-1] += other_obs
        f_exp[-1] += other_exp
    assert len(f_obs) >= 3, "too few bins for a meaningful test"
    return float(stats.chisquare(f_obs, f_exp).pvalue)


def pmf_dict(pmf) -> dict:
    return {k: float(p) for k, p in enumerate(pmf) if p > 0}


# ----------------------------------------------------------------------------------------------------- CRP


@pytest.mark.parametrize("n, bell", [(1, 1), (2, 2), (3, 5), (4, 15), (5, 52)])
def test_partition_enumeration_is_complete(n, bell):
    parts = list(set_partitions(n))
    assert len(parts) == len(set(parts)) == bell
    assert all(tuple(P.relabel_by_first_appearance(np.array(p))) == p for p in parts)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("alpha", [0.3, 1.0, 4.5])
def test_crp_log_prob_sums_to_one_over_partitions(n, alpha):
    probs = [math.exp(P.crp_log_prob(np.array(p), alpha)) for p in set_partitions(n)]
    assert sum(probs) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("alpha", [0.3, 2.0])
def test_crp_log_prob_is_product_of_seating_probabilities(alpha):
    # Eq. 2.81 sequentially: customer i (0-based) joins table k w.p. n_k / (i + alpha), a new one w.p. alpha / (i + alpha).
    z = np.array([0, 0, 1, 0, 2, 1, 1])
    log_p, counts = 0.0, []
    for i, k in enumerate(z):
        log_p += math.log((counts[k] if k < len(counts) else alpha) / (i + alpha))
        if k == len(counts):
            counts.append(0)
        counts[k] += 1
    assert P.crp_log_prob(z, alpha) == pytest.approx(log_p, abs=1e-12)
    # Exchangeable: any relabelling or permutation of the points gives the same probability.
    assert P.crp_log_prob(np.array([5, 1, 1, 5, 5, 9, 1]), alpha) == pytest.approx(log_p, abs=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_crp_n_tables_pmf_matches_partition_enumeration(n):
    alpha = 1.7
    by_k = np.zeros(n + 1)
    for p in set_partitions(n):
        by_k[max(p) + 1] += math.exp(P.crp_log_prob(np.array(p), alpha))
    np.testing.assert_allclose(P.crp_n_tables_pmf(n, alpha), by_k, atol=1e-12)


@pytest.mark.parametrize("n, alpha", [(1, 0.5), (10, 0.4), (30, 3.0), (200, 10.0)])
def test_crp_n_tables_pmf_is_a_distribution_with_the_known_mean(n, alpha):
    pmf = P.crp_n_tables_pmf(n, alpha)
    assert pmf.shape == (n + 1,)
    assert pmf[0] == 0.0 and np.all(pmf >= 0)
    assert pmf.sum() == pytest.approx(1.0, abs=1e-10)
    # E[K] = sum_{i=0}^{n-1} alpha / (alpha + i) (customer i opens a new table with that probability).
    assert np.arange(n + 1) @ pmf == pytest.approx(np.sum(alpha / (alpha + np.arange(n))), rel=1e-10)


@pytest.fixture(scope="module")
def crp_draws_n10():
    rng = np.random.default_rng(20261214)
    return [P.crp_sample(rng, 10, 1.5) for _ in range(6000)]


def test_crp_sample_number_of_tables_matches_pmf(crp_draws_n10):
    for z in crp_draws_n10[:50]:
        assert z.shape == (10,) and z.dtype.kind == "i"
        assert np.array_equal(z, P.relabel_by_first_appearance(z))
    n_tables = Counter(int(z.max()) + 1 for z in crp_draws_n10)
    assert pooled_chisquare_pvalue(n_tables, pmf_dict(P.crp_n_tables_pmf(10, 1.5))) > P_REJECT
    # Power: the same draws reject the law of a 30% larger concentration.
    assert pooled_chisquare_pvalue(n_tables, pmf_dict(P.crp_n_tables_pmf(10, 1.95))) < P_REJECT


@pytest.fixture(scope="module")
def partition_draws_n5():
    """12000 partitions of 5 points from the CRP and from a truncated stick-breaking DP (alpha = 1.2)."""
    rng = np.random.default_rng(7)
    crp = Counter(tuple(P.crp_sample(rng, 5, 1.2)) for _ in range(12000))
    # The mass beyond 60 sticks has expectation (alpha / (1 + alpha))^60 < 1e-15: the truncation is exact here.
    sb = Counter(tuple(P.dp_stick_breaking_sample(rng, 5, 1.2, truncation=60)) for _ in range(12000))
    return crp, sb


@pytest.mark.parametrize("form", ["crp", "stick_breaking"])
def test_partition_frequencies_match_crp_log_prob(partition_draws_n5, form):
    counts = partition_draws_n5[0 if form == "crp" else 1]
    exact = {p: math.exp(P.crp_log_prob(np.array(p), 1.2)) for p in set_partitions(5)}
    assert set(counts) <= set(exact), "draws must be partitions labelled in order of first appearance"
    assert pooled_chisquare_pvalue(counts, exact) > P_REJECT
    # Power: a CRP with another concentration is rejected.
    wrong = {p: math.exp(P.crp_log_prob(np.array(p), 1.6)) for p in set_partitions(5)}
    assert pooled_chisquare_pvalue(counts, wrong) < P_REJECT


@pytest.mark.parametrize("form", ["crp", "stick_breaking"])
def test_number_of_tables_of_both_forms_matches_pmf(partition_draws_n5, form):
    counts = partition_draws_n5[0 if form == "crp" else 1]
    n_tables = Counter()
    for p, m in counts.items():
        n_tables[max(p) + 1] += m
    assert pooled_chisquare_pvalue(n_tables, pmf_dict(P.crp_n_tables_pmf(5, 1.2))) > P_REJECT


def test_crp_and_stick_breaking_number_of_tables_agree_two_sample():
    rng = np.random.default_rng(11)
    n, alpha, draws = 12, 2.5, 4000
    crp = [int(P.crp_sample(rng, n, alpha).max()) + 1 for _ in range(draws)]
    sb = [int(P.dp_stick_breaking_sample(rng, n, alpha, truncation=100).max()) + 1 for _ in range(draws)]
    support = np.arange(1, n + 1)
    table = np.array([[np.sum(np.array(s) == k) for k in support] for s in (crp, sb)])
    table = table[:, table.sum(axis=0) >= 2 * MIN_EXPECTED]
    assert stats.chi2_contingency(table).pvalue > P_REJECT


def test_short_truncation_is_visible():
    # With 3 sticks at alpha = 5 at most 3 tables can be occupied, unlike the CRP: the comparison can fail.
    rng = np.random.default_rng(3)
    n_tables = Counter(
        int(P.dp_stick_breaking_sample(rng, 8, 5.0, truncation=3).max()) + 1 for _ in range(2000)
    )
    assert max(n_tables) <= 3
    assert pooled_chisquare_pvalue(n_tables, pmf_dict(P.crp_n_tables_pmf(8, 5.0))) < P_REJECT


def test_stick_breaking_weights_formula_and_sum():
    rng = np.random.default_rng(0)
    v = rng.beta(1.0, 2.0, size=(3, 4, 7))
    w = P.stick_breaking_weights(v)
    assert w.shape == v.shape
    explicit = np.array([v[..., i] * np.prod(1 - v[..., :i], axis=-1) for i in range(7)])
    np.testing.assert_allclose(np.moveaxis(explicit, 0, -1), w, rtol=1e-12)
    # Without a closing stick the weights leave out prod_k (1 - v_k) (Eq. 2.88) ...
    np.testing.assert_allclose(w.sum(axis=-1), 1 - np.prod(1 - v, axis=-1), rtol=1e-12)
    # ... and with the last stick set to 1 they sum to 1.
    v[..., -1] = 1.0
    w = P.stick_breaking_weights(v)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=-1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(P.stick_breaking_weights(np.array([1.0])), [1.0])


def test_relabel_by_first_appearance_batched():
    z = np.array([[4, 4, 2, 7, 2], [0, 1, 0, 1, 3]])
    np.testing.assert_array_equal(P.relabel_by_first_appearance(z), [[0, 0, 1, 2, 1], [0, 1, 0, 1, 2]])
    np.testing.assert_array_equal(
        P.relabel_by_first_appearance(z[None]), [[[0, 0, 1, 2, 1], [0, 1, 0, 1, 2]]]
    )


# ----------------------------------------------------------------------------------------------------- IBP


def ibp_rate(n: int, alpha: float, c: float) -> float:
    """Mean number of dishes after n customers: alpha sum_{i=1}^n c / (i - 1 + c) (Eq. 2.105)."""
    return alpha * sum(c / (i - 1 + c) for i in range(1, n + 1))


def ibp_matrices(n: int, max_cols: int):
    """Every binary n x K matrix (K <= max_cols) without empty columns whose columns are ordered by the customer
    who tasted them first: the possible outputs of ``ibp_sample``. Yields (K, z)."""
    by_first = [
        [col for col in itertools.product((0, 1), repeat=n) if sum(col) and col.index(1) == f]
        for f in range(n)
    ]
    for k in range(max_cols + 1):
        for sizes in itertools.product(range(k + 1), repeat=n):
            if sum(sizes) != k:
                continue
            for blocks in itertools.product(
                *(itertools.product(by_first[f], repeat=s) for f, s in enumerate(sizes))
            ):
                cols = [col for block in blocks for col in block]
                yield k, np.array(cols, dtype=np.int64).reshape(k, n).T


def column_class(z) -> tuple:
    """The matrix up to a permutation of its dishes (the multiset of its columns)."""
    return tuple(sorted(tuple(col) for col in np.asarray(z).T))


@pytest.mark.parametrize(
    "n, max_cols, count", [(2, 3, 1 + 3 + 7 + 15), (3, 2, 1 + 7 + (16 + 8 + 4 + 4 + 2 + 1))]
)
def test_ibp_enumeration_counts(n, max_cols, count):
    mats = [z for _, z in ibp_matrices(n, max_cols)]
    assert len(mats) == len({z.tobytes() + bytes(z.shape) for z in mats}) == count


@pytest.mark.parametrize("n, alpha, c, max_cols", [(2, 0.8, 2.0, 10), (3, 0.3, 0.5, 5), (3, 0.4, 1.0, 5)])
def test_ibp_log_prob_sums_to_one_over_enumeration(n, alpha, c, max_cols):
    rate = ibp_rate(n, alpha, c)
    by_k = np.zeros(max_cols + 1)
    for k, z in ibp_matrices(n, max_cols):
        by_k[k] += math.exp(P.ibp_log_prob(z, alpha, c))
    # Matrices with exactly k dishes carry the Poisson(rate) mass of k dishes, so the mass neglected by the
    # column cap is the Poisson tail beyond max_cols.
    np.testing.assert_allclose(by_k, stats.poisson.pmf(np.arange(max_cols + 1), rate), rtol=1e-10, atol=1e-15)
    tail = stats.poisson.sf(max_cols, rate)
    assert tail < 2e-4
    assert by_k.sum() == pytest.approx(1.0, abs=2 * tail)


def test_ibp_log_prob_ignores_empty_columns_and_checks_order():
    z = np.array([[1, 1, 0], [0, 1, 1]])
    lp = P.ibp_log_prob(z, 1.3, 0.7)
    assert P.ibp_log_prob(np.insert(z, 1, 0, axis=1), 1.3, 0.7) == pytest.approx(lp)
    # By hand (Eqs. 2.103-2.105): customer 1 takes 2 new dishes ~ Pois(alpha); customer 2 takes old dish 2 of the
    # two w.p. (1/(1+c)) (c/(1+c)) and 1 new dish ~ Pois(c alpha / (1 + c)).
    a, c = 1.3, 0.7
    r2 = c * a / (1 + c)
    by_hand = (
        stats.poisson.logpmf(2, a)
        + math.log(c / (1 + c))
        + math.log(1 / (1 + c))
        + stats.poisson.logpmf(1, r2)
    )
    assert P.ibp_log_prob(np.array([[1, 1, 0], [0, 1, 1]]), a, c) == pytest.approx(by_hand, abs=1e-12)
    with pytest.raises(ValueError, match="z"):
        P.ibp_log_prob(np.array([[0, 1], [1, 1]]), 1.0)


@pytest.mark.parametrize("n, alpha, c", [(2, 0.8, 2.0), (3, 0.3, 0.5)])
def test_ibp_sample_matrix_frequencies_match_ibp_log_prob(n, alpha, c):
    rng = np.random.default_rng(100 + n)
    draws = [P.ibp_sample(rng, n, alpha, c) for _ in range(20000)]
    counts = Counter((z.shape[1], z.tobytes()) for z in draws)
    matrices = {(k, z.tobytes()): z for k, z in ibp_matrices(n, 5)}
    assert {key for key in counts if key[0] <= 5} <= set(matrices), "a draw is not ordered by first tasting"
    exact = {key: math.exp(P.ibp_log_prob(z, alpha, c)) for key, z in matrices.items()}
    assert pooled_chisquare_pvalue(counts, exact) > P_REJECT
    wrong = {key: math.exp(P.ibp_log_prob(z, alpha, 1.5 * c)) for key, z in matrices.items()}
    assert pooled_chisquare_pvalue(counts, wrong) < P_REJECT


@pytest.mark.parametrize("alpha, c", [(2.0, 1.0), (1.5, 0.4), (1.0, 3.0)])
def test_ibp_sample_number_of_dishes_is_poisson(alpha, c):
    rng = np.random.default_rng(int(10 * alpha + c))
    n = 6
    draws = [P.ibp_sample(rng, n, alpha, c) for _ in range(6000)]
    for z in draws[:50]:
        assert z.shape[0] == n and set(np.unique(z)) <= {0, 1} and np.all(z.sum(axis=0) > 0)
    n_dishes = Counter(z.shape[1] for z in draws)
    rate = ibp_rate(n, alpha, c)
    support = np.arange(int(rate + 12 * math.sqrt(rate) + 10))
    assert pooled_chisquare_pvalue(n_dishes, pmf_dict(stats.poisson.pmf(support, rate))) > P_REJECT
    assert pooled_chisquare_pvalue(n_dishes, pmf_dict(stats.poisson.pmf(support, 1.15 * rate))) < P_REJECT
    # Every customer, the last included, tastes Poisson(alpha) dishes in all.
    last = Counter(int(z[-1].sum()) for z in draws)
    assert pooled_chisquare_pvalue(last, pmf_dict(stats.poisson.pmf(np.arange(40), alpha))) > P_REJECT


@pytest.fixture(scope="module")
def ibp_c1_draws():
    """6000 draws of 5 customers at alpha = 2 from the c = 1 IBP and its stick-breaking form. The expected mass
    of the sticks beyond 80 is (alpha / (1 + alpha))^80 < 1e-14, so the truncation is exact here."""
    rng = np.random.default_rng(55)
    restaurant = [P.ibp_sample(rng, 5, 2.0, 1.0) for _ in range(6000)]
    sticks = [P.ibp_stick_breaking_sample(rng, 5, 2.0, truncation=80) for _ in range(6000)]
    return restaurant, sticks


def test_ibp_stick_breaking_number_of_dishes_matches_restaurant(ibp_c1_draws):
    restaurant, sticks = ibp_c1_draws
    rate = ibp_rate(5, 2.0, 1.0)
    law = pmf_dict(stats.poisson.pmf(np.arange(60), rate))
    k_sb = Counter(z.shape[1] for z in sticks)
    assert pooled_chisquare_pvalue(k_sb, law) > P_REJECT
    k_r = Counter(z.shape[1] for z in restaurant)
    support = sorted(k for k in set(k_sb) | set(k_r) if k_sb[k] + k_r[k] >= 2 * MIN_EXPECTED)
    table = np.array([[cnt[k] for k in support] for cnt in (k_r, k_sb)])
    assert stats.chi2_contingency(table).pvalue > P_REJECT


def test_ibp_stick_breaking_dishes_per_customer(ibp_c1_draws):
    _, sticks = ibp_c1_draws
    for z in sticks[:50]:
        assert z.shape[0] == 5 and np.all(z.sum(axis=0) > 0)
        assert np.all(np.diff(np.argmax(z, axis=0)) >= 0), "columns must be ordered by first tasting"
    per_draw = np.array([z.sum(axis=1).mean() for z in sticks])
    se = per_draw.std(ddof=1) / math.sqrt(len(per_draw))
    assert abs(per_draw.mean() - 2.0) < 4.5 * se
    assert se < 0.03
    first = Counter(int(z[0].sum()) for z in sticks)
    assert pooled_chisquare_pvalue(first, pmf_dict(stats.poisson.pmf(np.arange(40), 2.0))) > P_REJECT


def test_ibp_stick_breaking_matches_restaurant_up_to_dish_order():
    # Up to a permutation of the dishes, the stick-breaking draws have the law of ibp_sample(c = 1), whose exact
    # class probabilities are sums of ibp_log_prob over the enumerated left-ordered matrices.
    n, alpha = 3, 0.5
    classes, wrong = Counter(), Counter()
    for _, z in ibp_matrices(n, 5):
        classes[column_class(z)] += math.exp(P.ibp_log_prob(z, alpha, 1.0))
        wrong[column_class(z)] += math.exp(P.ibp_log_prob(z, alpha, 2.0))
    rng = np.random.default_rng(8)
    counts = Counter(
        column_class(P.ibp_stick_breaking_sample(rng, n, alpha, truncation=60)) for _ in range(15000)
    )
    assert pooled_chisquare_pvalue(counts, classes) > P_REJECT
    assert pooled_chisquare_pvalue(counts, wrong) < P_REJECT


# --------------------------------------------------------------------------------------------- bad input

BAD_POSITIVE = [0.0, -1.0, float("nan"), float("inf")]


@pytest.mark.parametrize("bad", BAD_POSITIVE)
def test_bad_alpha_is_refused(bad):
    rng = np.random.default_rng(0)
    calls = [
        lambda: P.crp_sample(rng, 3, bad),
        lambda: P.crp_log_prob([0, 1], bad),
        lambda: P.crp_n_tables_pmf(3, bad),
        lambda: P.dp_stick_breaking_sample(rng, 3, bad, 5),
        lambda: P.ibp_sample(rng, 3, bad),
        lambda: P.ibp_log_prob(np.ones((2, 1)), bad),
        lambda: P.ibp_stick_breaking_sample(rng, 3, bad, 5),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="alpha"):
            call()


@pytest.mark.parametrize("bad", BAD_POSITIVE)
def test_bad_ibp_concentration_is_refused(bad):
    with pytest.raises(ValueError, match="c must"):
        P.ibp_sample(np.random.default_rng(0), 3, 1.0, bad)
    with pytest.raises(ValueError, match="c must"):
        P.ibp_log_prob(np.ones((2, 1)), 1.0, bad)


@pytest.mark.parametrize("bad", [-1, 2.5, None, True])
def test_bad_number_of_customers_is_refused(bad):
    rng = np.random.default_rng(0)
    calls = [
        lambda: P.crp_sample(rng, bad, 1.0),
        lambda: P.crp_n_tables_pmf(bad, 1.0),
        lambda: P.dp_stick_breaking_sample(rng, bad, 1.0, 5),
        lambda: P.ibp_sample(rng, bad, 1.0),
        lambda: P.ibp_stick_breaking_sample(rng, bad, 1.0, 5),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="n must"):
            call()


@pytest.mark.parametrize("bad", [0, -3, 4.0])
def test_bad_truncation_is_refused(bad):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="truncation"):
        P.dp_stick_breaking_sample(rng, 3, 1.0, bad)
    with pytest.raises(ValueError, match="truncation"):
        P.ibp_stick_breaking_sample(rng, 3, 1.0, bad)


@pytest.mark.parametrize("bad", [np.array([[2, 0], [1, 1]]), np.array([1, 0, 1]), np.array([[0.5, 1.0]])])
def test_ibp_log_prob_refuses_non_binary_matrices(bad):
    with pytest.raises(ValueError, match="z must be a binary"):
        P.ibp_log_prob(bad, 1.0)


def test_empty_restaurants():
    rng = np.random.default_rng(0)
    assert P.crp_sample(rng, 0, 1.0).shape == (0,)
    np.testing.assert_allclose(P.crp_n_tables_pmf(0, 1.0), [1.0])
    z = P.ibp_sample(rng, 0, 1.0)
    assert z.shape == (0, 0)
    assert P.ibp_log_prob(z, 1.0) == 0.0
    # Customers who taste nothing: every customer's Poisson draw is 0.
    assert P.ibp_log_prob(np.zeros((3, 0)), 0.7, 2.0) == pytest.approx(-ibp_rate(3, 0.7, 2.0))
