"""``spatialzoo search run`` on markets of the second generator (scripts/alt_search_generator.py), its bad-input
refusals, the file-naming errors of the market loaders, and the reporting of ``search evaluate``."""

import importlib.util
import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from spatialzoo import cli
from spatialzoo.data import search as ds
from spatialzoo.experiments import search as experiments
from spatialzoo.inference import search as si

_SPEC = importlib.util.spec_from_file_location(
    "alt_search_generator", Path(__file__).parents[1] / "scripts" / "alt_search_generator.py")
alt = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(alt)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """Three small markets of the second generator: the searched one, and a folder of two training markets."""
    root = tmp_path_factory.mktemp("alt")
    paths = alt.write(root / "all", n=3, seed=7, small=True)
    train = root / "train"
    train.mkdir()
    for p in paths[1:]:
        (train / p.name).write_text(p.read_text())
    markets = [ds.load_market(p) for p in paths]
    product = next(p for p in experiments.TABLE_PRODUCTS if p in si.shared_products(markets))
    return paths[0], train, markets[0], product


@pytest.mark.parametrize("strategy", ["maxent", "tree", "exploration"])
def test_search_run_finds_the_product_and_reports_the_ratio(small, tmp_path, capsys, strategy):
    market_file, train, market, product = small
    out = tmp_path / "run"
    argv = ["search", "run", "--market", str(market_file), "--product", product, "--strategy", strategy,
            "--seed", "3", "--out", str(out)]
    assert cli.main([*argv, "--train", str(train)]) == 0
    stdout = capsys.readouterr().out
    record = json.loads((out / "path.json").read_text())
    assert record["format"] == experiments.PATH_FORMAT and record["strategy"] == strategy
    path = record["visited"]
    assert path[0] == record["start"] == market.landmarks["entrance"]
    assert record["found"] is True and path[-1] in market.target_nodes(product).tolist()
    assert all(market.graph.has_edge(u, v) for u, v in itertools.pairwise(path))
    length = sum(market.dist[u, v] for u, v in itertools.pairwise(path))
    assert record["length_m"] == pytest.approx(length, abs=1e-3)
    assert record["optimal_length_m"] == pytest.approx(si.optimal_length(market, path[0], product), abs=1e-3)
    assert record["ratio"] == pytest.approx(length / record["optimal_length_m"], rel=1e-3)
    assert record["ratio"] >= 1.0 and f"ratio {record['ratio']:.2f}" in stdout
    assert record["training_markets"] == ([] if strategy == "exploration" else ["alt-8", "alt-9"])
    assert record["training_markets_with_product"] == record["training_markets"]
    assert ("maxent_weights" in record) == (strategy == "maxent")
    assert (out / "path.png").stat().st_size > 10_000


def test_search_run_refuses_by_name_and_writes_nothing(small, tmp_path, capsys):
    market_file, train, _, _ = small
    out = tmp_path / "never"
    base = ["search", "run", "--strategy", "exploration", "--out", str(out)]
    assert cli.main([*base, "--market", str(market_file), "--product", "caviar"]) == 2
    assert "product: 'caviar' is not in market 'alt-7'" in capsys.readouterr().err
    raw = json.loads(market_file.read_text())
    raw["products"] = []
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps(raw))
    assert cli.main([*base, "--market", str(empty), "--product", "yogurt"]) == 2
    err = capsys.readouterr().err
    assert "empty.json" in err and "products: the market names no product" in err
    (train / "settings.json").write_text(json.dumps({"alpha": 0.4}))
    try:
        assert cli.main(["search", "run", "--market", str(market_file), "--product", "yogurt", "--train",
                         str(train), "--out", str(out)]) == 2
        run_err = capsys.readouterr().err
        assert cli.main(["search", "evaluate", "--data", str(train), "--no-progress", "--out", str(out)]) == 2
        eval_err = capsys.readouterr().err
    finally:
        (train / "settings.json").unlink()
    for err in (run_err, eval_err):
        assert "settings.json" in err and "format: missing" in err
    assert cli.main(["search", "evaluate", "--data", str(train), "--held-out", "--out", str(out)]) == 2
    assert "(--held-out): strict held-out training needs at least three markets" in capsys.readouterr().err
    assert not out.exists()


def test_loaders_name_the_file(tmp_path):
    good = json.loads(json.dumps(ds.load_markets(None)[0].to_json()))
    (tmp_path / "a.json").write_text(json.dumps(good))
    (tmp_path / "settings.json").write_text(json.dumps({"seed": 1}))
    with pytest.raises(ValueError, match=r"settings\.json'?: format: missing"):
        ds.load_markets(tmp_path)
    bad = dict(good, products=[dict(good["products"][0], category="gadgets"), *good["products"][1:]])
    (tmp_path / "settings.json").write_text(json.dumps({"markets": [good, bad]}))
    with pytest.raises(ValueError, match=r"settings\.json'?: markets\[1\]: products\[0\]\.category"):
        ds.load_markets(tmp_path / "settings.json")
    (tmp_path / "two.json").write_text(json.dumps({"markets": [good, good]}))
    with pytest.raises(ValueError, match=r"two\.json' holds 2 markets; one is needed"):
        ds.load_market(tmp_path / "two.json")


def test_table_products_say_when_they_fall_back():
    shared = sorted(set(experiments.TABLE_PRODUCTS) | {"apples", "milk", "zucchini"})
    assert experiments.choose_table_products(shared) == (list(experiments.TABLE_PRODUCTS), None)
    partial, note = experiments.choose_table_products([p for p in shared if p not in ("beer", "water")])
    assert "beer" not in partial and len(partial) == 13 and "13 of the thesis' 15" in note and "beer" in note
    others = [f"p{k:02d}" for k in range(20)]
    fallback, note = experiments.choose_table_products(others)
    assert fallback == others[:15] and "fall back to the first 15 shared products" in note


def test_held_out_fits_never_see_the_scored_market(small, monkeypatch):
    """The strict setting's training sets leave the scored market out (RPROP stubbed: only the wiring)."""
    markets = [ds.load_market(p) for p in sorted(small[1].parent.joinpath("all").glob("*.json"))]
    seen = []
    real = si.training_set

    def recording(ms, *args, **kwargs):
        seen.append(tuple(m.name for m in ms))
        return real(ms, *args, **kwargs)

    def fake_fit(ts, kind, prior_scale, steps=600):
        return si.MapFit(np.full(20 * (4 if kind == "discr" else 1), len(set(ts.market))), np.zeros(1), 0.0, 0.0,
                         0.0)

    monkeypatch.setattr(si, "training_set", recording)
    monkeypatch.setattr(si, "fit_map", fake_fit)
    settings = experiments.EvalSettings(runs_t42=1, runs_t43=1, starts=1, products_t44=1, explore_reps_t44=1,
                                        multi_k=(1,), multi_trials=1, nuts_draws=1, held_out=True)
    ev = experiments.Evaluation(markets, settings, progress=False)
    names = tuple(m.name for m in markets)
    assert seen[0] == names
    assert seen[1:] == [tuple(n for n in names if n != held) for held in names]
    fusions = ev.fusions(0)
    assert fusions["maxent (log.)"].weights[0] == 3 and fusions["maxent (log., held-out)"].weights[0] == 2
    assert list(fusions)[:6] == ["maxent (log.)", "maxent (cont.)", "maxent (discr.)", "maxent (log., held-out)",
                                 "maxent (cont., held-out)", "maxent (discr., held-out)"]
    with pytest.raises(ValueError, match="at least three markets"):
        experiments.Evaluation(markets[:2], settings, progress=False)


@pytest.mark.slow
def test_evaluate_on_the_second_generator_keeps_maxent_below_exploration(small, tmp_path, capsys):
    """``search evaluate --held-out`` on three small markets of the second generator (reduced tables): MaxEnt
    below exploration in Table 4.4 in both training settings, the held-out rows and the training note reported."""
    folder = small[1].parent / "all"
    assert cli.main(["search", "evaluate", "--data", str(folder), "--held-out", "--no-nuts", "--no-progress",
                     "--out", str(tmp_path)]) == 0
    stdout = capsys.readouterr().out
    t44 = pd.read_csv(tmp_path / "table_4_4.csv").set_index("strategy")["ratio"]
    assert t44["maxent (log.)"] < t44["exploration"] and t44["maxent (log., held-out)"] < t44["exploration"]
    t42 = pd.read_csv(tmp_path / "table_4_2.csv").set_index("strategy")
    assert {"MaxEnt (single run, held-out)", "MaxEnt (restarts, held-out)"} <= set(t42.index)
    report = (tmp_path / "tables.md").read_text()
    assert "strict held-out" in stdout and "Rows marked \"held-out\" are strict" in report
