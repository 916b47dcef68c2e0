"""The zoo adapter of Chapter 4 and the ``spatialzoo search evaluate`` verb."""

import json

import numpy as np
import pytest

from spatialzoo import cli
from spatialzoo.data import search as ds
from spatialzoo.experiments import search as experiments
from spatialzoo.zoo import RunSettings, available
from spatialzoo.zoo import search as zs


def test_registered():
    model = available()["search"]
    assert model.samplers == ("map", "numpyro")
    assert model.compare_vars == ("weights",)


def test_config_validation():
    assert zs.load_config(None) == zs.SearchConfig()
    assert zs.load_config({"feature": "discr", "observed_fraction": [0.1, 0.2]}).observed_fraction == (0.1, 0.2)
    for raw, field in [({"feature": "bins"}, "feature"), ({"prior_scale": 0}, "prior_scale"),
                       ({"observed_fraction": [0.5, 0.2]}, "observed_fraction"), ({"n_masks": 0}, "n_masks"),
                       ({"alpha": 1}, "unknown key")]:
        with pytest.raises(ValueError, match=field):
            zs.load_config(raw)


def test_data_validation(tmp_path):
    markets = zs.load_data(None)
    assert [m.name for m in markets] == ["A", "B", "C", "D"]
    one = tmp_path / "one.json"
    one.write_text(json.dumps(markets[0].to_json()))
    with pytest.raises(ValueError, match="at least two markets"):
        zs.load_data(str(one))
    raw = markets[0].to_json()
    raw["products"][0]["category"] = "gadgets"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"markets": [raw, markets[1].to_json()]}))
    with pytest.raises(ValueError, match=r"products\[0\]\.category"):
        zs.load_data(str(bad))


@pytest.fixture(scope="module")
def small_markets():
    return ds.load_markets(None)[:2]


def test_fit_map_and_nuts_give_comparable_inference_data(small_markets, tmp_path):
    cfg = zs.load_config({"observed_fraction": [0.1, 0.3]})
    settings = RunSettings(chains=1, draws=60, warmup=60, seed=0, progress=False)
    idatas = {s: zs.fit(s, small_markets, cfg, settings) for s in ("map", "numpyro")}
    for idata in idatas.values():
        assert idata.posterior["weights"].shape == (1, 60, 20)
        assert idata.posterior.attrs["sampling_seconds"] > 0
        assert "sample_stats" in idata.groups() and "observed_data" in idata.groups()
    a, b = (idatas[k].posterior["weights"].values.reshape(-1, 20) for k in ("map", "numpyro"))
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 4 * b.std(0) + 0.1)
    paths = zs.plot(idatas, small_markets, cfg, tmp_path)
    assert all(p.exists() for p in paths)
    assert "feature expectations" in zs.describe(idatas, small_markets, cfg)
    with pytest.raises(ValueError, match="sampler"):
        zs.fit("gibbs", small_markets, cfg, settings)


def test_evaluate_tiny(tmp_path):
    markets = ds.load_markets(None)
    tiny = experiments.EvalSettings(runs_t42=2, runs_t43=1, starts=2, products_t44=3, explore_reps_t44=2,
                                    multi_k=(1, 2), multi_trials=1, nuts_draws=20, table_products=3)
    tables = experiments.evaluate(markets, tmp_path, tiny, progress=False, nuts=False)
    t42 = tables["table_4_2"].set_index("strategy")
    assert t42.loc["Optimal path", "ratio"] == pytest.approx(1.0)
    assert (t42.drop(["Optimal path", "Human participants (thesis)"])["ratio"] >= 1.0).all()
    assert t42.loc["Human participants (thesis)", "mean_km"] == 0.565
    t44 = tables["table_4_4"].set_index("strategy")
    assert t44["ratio"].min() == pytest.approx(1.0) and t44.loc["shortest path", "ratio"] == pytest.approx(1.0)
    assert t44.drop("shortest path")["overhead_to_best"].min() == pytest.approx(0.0)
    for name in ("tables.md", "fig_4_9.png", "fig_4_16.png", "fig_4_17.png", "table_4_4.csv"):
        assert (tmp_path / name).exists()


def test_cli_verb_refuses_bad_seed(tmp_path, capsys):
    assert cli.main(["search", "evaluate", "--out", str(tmp_path), "--seed", "-1"]) == 2
    assert "seed" in capsys.readouterr().err
