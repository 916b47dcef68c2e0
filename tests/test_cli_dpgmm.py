"""The `spatialzoo` command line on the dpgmm model: outputs of fit / compare, and refusal of bad input."""

import json

import arviz as az
import numpy as np
import pytest

from spatialzoo import cli
from spatialzoo.data import dpgmm as data
from spatialzoo.inference import dpgmm as inference


def test_list_names_dpgmm_and_its_samplers(capsys):
    assert cli.main(["list"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("dpgmm"))
    assert "exact" in line and "numpyro" in line and "subcluster" in line


def _without_compiled_programs():
    """The compiled blocks are cached per process (``functools.lru_cache``); clearing them makes the next fit
    compile, whatever ran before it in this process, so that its compile_seconds is positive."""
    inference._compiled_block.cache_clear()
    inference._compiled_init.cache_clear()


def test_fit_exact_writes_inference_data_and_run_json(tmp_path):
    _without_compiled_programs()
    out = tmp_path / "run"
    args = ["fit", "dpgmm", "--sampler", "exact", "--chains", "2", "--draws", "15", "--warmup", "5",
            "--seed", "1", "--no-progress", "--out", str(out)]
    assert cli.main(args) == 0
    idata = az.from_netcdf(out / "exact.nc")
    assert {"posterior", "sample_stats", "observed_data"} <= set(idata.groups())
    post = idata.posterior
    assert post["assignment"].shape == (2, 15, 300)
    assert post["n_clusters"].shape == (2, 15) and post["log_joint"].shape == (2, 15)
    assert {"n_changed", "n_births", "n_deaths"} <= set(idata.sample_stats.data_vars)
    assert np.allclose(idata.observed_data["x"].values, data.load())
    # labels in order of first appearance: the first point is always in cluster 0, labels are contiguous
    labels = post["assignment"].values
    assert np.all(labels[..., 0] == 0)
    assert np.all(labels.max(axis=-1) + 1 == post["n_clusters"].values)
    run = json.loads((out / "run.json").read_text())
    assert run["seed"] == 1 and run["config"]["alpha"] == 1.0 and "numpyro" in run["versions"]
    assert run["wall_seconds"]["exact"] > 0
    assert post.attrs["sampling_seconds"] > 0 and post.attrs["compile_seconds"] > 0


def test_fit_subcluster_reports_the_same_variables(tmp_path):
    _without_compiled_programs()
    small = tmp_path / "small.csv"
    data.write(small, data.load()[::10])
    out = tmp_path / "run"
    args = ["fit", "dpgmm", "--sampler", "subcluster", "--data", str(small), "--chains", "2", "--draws", "15",
            "--warmup", "5", "--seed", "1", "--no-progress", "--out", str(out)]
    assert cli.main(args) == 0
    idata = az.from_netcdf(out / "subcluster.nc")
    post = idata.posterior
    assert post["assignment"].shape == (2, 15, 30)
    assert np.all(post["assignment"].values.max(axis=-1) + 1 == post["n_clusters"].values)
    assert {"n_moved", "n_blocked", "n_splits", "n_merges", "n_changed"} <= set(idata.sample_stats.data_vars)
    assert post.attrs["sampling_seconds"] > 0 and post.attrs["compile_seconds"] > 0


def test_a_run_too_large_for_memory_is_refused(tmp_path, capsys, monkeypatch):
    from spatialzoo.inference import dpgmm as inference

    monkeypatch.setattr(inference, "memory_bytes_available", lambda: 2**20)
    code = cli.main(["fit", "dpgmm", "--sampler", "exact", "--chains", "4", "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert "GiB" in err and "fewer chains" in err


def test_compare_runs_the_three_samplers_on_the_same_data(tmp_path, capsys):
    small = tmp_path / "small.csv"
    data.write(small, data.load()[::30])
    config = _write(tmp_path / "c.json", json.dumps({"truncation": 8}))
    out = tmp_path / "cmp"
    args = ["compare", "dpgmm", "--data", str(small), "--config", config, "--chains", "2", "--draws", "40",
            "--warmup", "40", "--no-progress", "--out", str(out)]
    assert cli.main(args) == 0
    table = np.genfromtxt(out / "summary.csv", delimiter=",", names=True, dtype=None, encoding=None)
    assert set(table["sampler"]) == {"exact", "numpyro", "subcluster"}
    assert set(table["variable"]) == {"n_clusters", "log_joint"}
    for column in ("mean", "sd", "ess_bulk", "ess_tail", "r_hat", "wall_seconds", "ess_bulk_per_second"):
        assert np.all(np.isfinite(table[column].astype(float))), column
    for name in ("exact.nc", "numpyro.nc", "subcluster.nc", "trace_exact.png", "rank_numpyro.png",
                 "trace_subcluster.png", "forest.png",
                 "dpgmm_predictive.png", "dpgmm_n_clusters.png", "run.json"):
        assert (out / name).exists(), name
    nuts = az.from_netcdf(out / "numpyro.nc")
    assert {"diverging", "acceptance_rate", "energy"} <= set(nuts.sample_stats.data_vars)
    assert nuts.posterior["assignment"].shape == (2, 40, 10)
    assert "ess_bulk" in capsys.readouterr().out
    notes = (out / "notes.md").read_text()
    assert "numpyro differ from exact's" in notes and "subcluster differ from exact's" in notes


def _write(path, text):
    path.write_text(text)
    return str(path)


BAD_DATA = {
    "nan": ("x0,x1\n0.1,0.2\nnan,0.3\n", "non-finite"),
    "inf": ("x0,x1\n0.1,0.2\n0.1,inf\n", "non-finite"),
    "text": ("x0,label\n0.1,a\n0.2,b\n", "not numeric"),
    "empty": ("", "empty"),
    "header only": ("x0,x1\n", "no data rows"),
    "ragged": ("x0,x1\n0.1,0.2\n0.3\n", "fields"),
}
BAD_CONFIG = {
    "alpha zero": ({"alpha": 0}, "alpha"),
    "alpha negative": ({"alpha": -1.0}, "alpha"),
    "nu0 too small": ({"nu0": 1.0}, "nu0"),
    "T0 not symmetric": ({"T0": [[1.0, 0.5], [0.0, 1.0]]}, "symmetric"),
    "T0 not positive definite": ({"T0": [[1.0, 2.0], [2.0, 1.0]]}, "positive definite"),
    "mu0 wrong length": ({"mu0": [0.0, 0.0, 0.0]}, "mu0"),
    "unknown key": ({"alpah": 1.0}, "unknown config keys"),
    "kappa0 zero": ({"kappa0": 0.0}, "kappa0"),
    "truncation": ({"truncation": 1}, "truncation"),
}


@pytest.mark.parametrize("case", list(BAD_DATA))
def test_bad_data_is_refused_before_any_work(tmp_path, capsys, case):
    text, message = BAD_DATA[case]
    out = tmp_path / "out"
    code = cli.main(["fit", "dpgmm", "--sampler", "exact", "--data", _write(tmp_path / "d.csv", text),
                     "--out", str(out)])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("case", list(BAD_CONFIG))
def test_bad_config_is_refused_before_any_work(tmp_path, capsys, case):
    raw, message = BAD_CONFIG[case]
    out = tmp_path / "out"
    config = _write(tmp_path / "c.json", json.dumps(raw))
    code = cli.main(["compare", "dpgmm", "--config", config, "--out", str(out)])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_unknown_model_and_sampler_are_refused(tmp_path, capsys):
    assert cli.main(["fit", "nosuch", "--sampler", "exact", "--out", str(tmp_path / "a")]) == 2
    assert "unknown model" in capsys.readouterr().err
    assert cli.main(["fit", "dpgmm", "--sampler", "gibbs", "--out", str(tmp_path / "b")]) == 2
    assert "sampler" in capsys.readouterr().err
    assert cli.main(["fit", "dpgmm", "--sampler", "exact", "--draws", "0", "--out", str(tmp_path / "c")]) == 2
    assert "draws" in capsys.readouterr().err
