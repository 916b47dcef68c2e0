"""Prior-predictive agreement of the truncated numpyro twin (models/scene_twin.py) with the exact scene model.

Both sides draw N_DRAWS independent prior-predictive realisations of the same two 1 m x 1 m tables (alpha_c = 3,
so about 3 covers per scene and the truncation at M covers matters) with fixed seeds. For each statistic
(covers, objects, noise objects, types in use, parts in use per scene; types and parts in use over both scenes)
we compare

* the mean, and
* the CDF at the exact model's 25 %, 50 % and 90 % quantiles (P(X <= q): a proportion),

as per-draw averages over the scenes, which are independent across draws. The standard error of a difference of
two such means is sqrt(var_twin / n + var_exact / n) (n = N_DRAWS each); the tolerance is Z_TOL = 4 standard
errors. With ~30 comparisons a correct model fails one by chance with probability ~30 * 6e-5 = 2e-3 (and the
seeds are fixed, so the outcome is reproducible); the truncation biases of the large twin (leftover DP stick
(5/6)^24 = 1 %, part-activation shortfall (alpha_p - 1) / (alpha_p + P - 1) = 1.5 %, P(Pois(3) > 10) = 3e-4) are
well inside it. A small truncation (K = P = M = 2) must fail the same check by a wide margin, so the gap visibly
shrinks as K, P, M grow.
"""

import numpy as np
import pytest

from spatialzoo.models import scene_twin as tw
from spatialzoo.models.scene import SceneConfig

N_DRAWS = 1200
Z_TOL = 4.0
TABLES = [(1.0, 1.0), (1.0, 1.0)]
LABELS = ("a", "b", "c", "d")
CONFIG = SceneConfig(alpha_c=3.0)
LARGE = {"K": 25, "P": 100, "M": 10, "E": 6}
SMALL = {"K": 2, "P": 2, "M": 2, "E": 6}
STATS = tw.SUMMARY_STATS + ("types_total", "parts_total")


def _per_draw(x):
    x = np.asarray(x, dtype=float)
    return x.reshape(x.shape[0], -1).mean(axis=1)


def z_scores(twin: dict, exact: dict) -> dict:
    """Standardised differences of means and of CDF values at the exact model's quantiles, per statistic."""
    out = {}
    for k in STATS:
        candidates = [(f"{k} mean", _per_draw(twin[k]), _per_draw(exact[k]))]
        for q in (0.25, 0.5, 0.9):
            cut = np.quantile(exact[k], q)
            candidates.append((f"{k} P(<= q{int(q * 100)})", _per_draw(twin[k] <= cut), _per_draw(exact[k] <= cut)))
        for name, a, b in candidates:
            se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
            diff = a.mean() - b.mean()
            out[name] = 0.0 if se == 0 and diff == 0 else abs(diff) / max(se, 1e-12)
    return out


@pytest.fixture(scope="module")
def exact():
    return tw.exact_prior_summary(11, TABLES, LABELS, CONFIG, N_DRAWS)


def test_large_truncation_agrees_with_exact_prior(exact):
    twin = tw.twin_prior_summary(12, TABLES, len(LABELS), CONFIG, N_DRAWS, **LARGE)
    z = z_scores(twin, exact)
    worst = max(z, key=z.get)
    assert z[worst] < Z_TOL, (worst, z[worst], {k: round(v, 2) for k, v in z.items()})


def test_small_truncation_visibly_disagrees(exact):
    twin = tw.twin_prior_summary(13, TABLES, len(LABELS), CONFIG, N_DRAWS, **SMALL)
    z = z_scores(twin, exact)
    # at most 2 covers, 2 types and 2 parts per type: covers, types and parts in use are all far off
    for name in ("covers mean", "types_total mean", "parts_total mean"):
        assert z[name] > 3 * Z_TOL, (name, z[name])
    assert twin["covers"].max() <= 2 and twin["types_total"].max() <= 2 and twin["parts_total"].max() <= 4


def test_summary_counts_by_hand():
    draws = {"n_covers": np.array([[2, 0]]), "n_noise": np.array([[1, 3]]),
             "cover_type": np.array([[[1, 1, 0], [0, 0, 0]]]),
             "part_active": np.array([[[[1, 0], [1, 1], [1, 1]], [[1, 1], [1, 1], [1, 1]]]])}
    s = tw.twin_summary(draws, P=2)
    assert s["covers"].tolist() == [[2, 0]]
    assert s["objects"].tolist() == [[4, 3]]  # 1 + 2 active parts in existing slots, plus noise
    assert s["noise"].tolist() == [[1, 3]]
    assert s["types"].tolist() == [[1, 0]]
    assert s["parts"].tolist() == [[2, 0]]  # (type 1, part 0) twice and (type 1, part 1)
    assert s["types_total"].tolist() == [1] and s["parts_total"].tolist() == [2]


@pytest.mark.parametrize("kw, field", [({"K": 0}, "K"), ({"P": 1.5}, "P"), ({"M": 0}, "M"), ({"E": -1}, "E"),
                                       ({"n_draws": 0}, "n_draws")])
def test_bad_truncation_names_field(kw, field):
    import jax
    args = {"n_draws": 2, "K": 2, "P": 2, "M": 2, "E": 1}
    args.update(kw)
    with pytest.raises(ValueError, match=field):
        tw.prior_predictive(jax.random.PRNGKey(0), TABLES, 3, CONFIG, **args)


def test_bad_tables_names_field():
    import jax
    with pytest.raises(ValueError, match="tables"):
        tw.prior_predictive(jax.random.PRNGKey(0), [(1.0, -1.0)], 3, CONFIG, n_draws=2)


@pytest.mark.slow
def test_gap_shrinks_monotonically_with_truncation(exact):
    worst = []
    for seed, kw in ((13, SMALL), (14, {"K": 6, "P": 8, "M": 5, "E": 6}), (12, LARGE)):
        z = z_scores(tw.twin_prior_summary(seed, TABLES, len(LABELS), CONFIG, N_DRAWS, **kw), exact)
        worst.append(max(z.values()))
    assert worst[0] > worst[1] > worst[2], worst
    assert worst[2] < Z_TOL < worst[1], worst
