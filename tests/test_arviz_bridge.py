"""The arviz bridge: InferenceData layout, the comparison table, and diagnostics plots on awkward draws."""

import arviz as az
import numpy as np

from spatialzoo.inference import arviz_bridge


def _idata(seed, seconds):
    rng = np.random.default_rng(seed)
    return arviz_bridge.to_inference_data(
        {"k": np.full((2, 80), 3), "v": rng.normal(size=(2, 80)), "w": rng.normal(size=(2, 80, 3))},
        sample_stats={"accepted": np.ones((2, 80), dtype=int)},
        observed_data={"x": np.arange(5.0)},
        dims={"w": ["item"]},
        attrs={"sampling_seconds": seconds},
    )


def test_to_inference_data_groups_dims_and_attrs():
    idata = _idata(0, 2.0)
    assert {"posterior", "sample_stats", "observed_data"} <= set(idata.groups())
    assert idata.posterior["w"].dims == ("chain", "draw", "item")
    assert idata.posterior.attrs["sampling_seconds"] == 2.0


def test_compare_table_uses_arviz_diagnostics_and_wall_seconds():
    idatas = {"a": _idata(0, 2.0), "b": _idata(1, 4.0)}
    table = arviz_bridge.compare_table(idatas, ["v", "w"])
    assert len(table) == 2 * (1 + 3)
    row = table[(table.sampler == "b") & (table.variable == "v")].iloc[0]
    assert np.isclose(row.ess_bulk, float(az.ess(idatas["b"], var_names=["v"])["v"]))
    assert np.isclose(row.r_hat, float(az.rhat(idatas["b"], var_names=["v"])["v"]))
    assert np.isclose(row.ess_bulk_per_second, row.ess_bulk / 4.0)
    assert np.isclose(row["mean"], idatas["b"].posterior["v"].values.mean())


def test_diagnostics_plots_survive_a_constant_integer_variable(tmp_path):
    paths = arviz_bridge.plot_diagnostics({"a": _idata(0, 1.0), "b": _idata(1, 1.0)}, ["k", "v"], tmp_path)
    assert sorted(p.name for p in paths) == ["forest.png", "rank_a.png", "rank_b.png", "trace_a.png", "trace_b.png"]
    assert all(p.stat().st_size > 0 for p in paths)
