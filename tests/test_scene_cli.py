"""The scene jobs from the command line: fit, parse, complete, and refusals."""

import json

import arviz as az
import numpy as np
import pytest

from spatialzoo import cli
from spatialzoo.data import default_path


def _subset(tmp_path, name, n):
    raw = json.loads(default_path(f"scene_{name}.json").read_text())
    raw["scenes"] = raw["scenes"][:n]
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(raw))
    return path, raw


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scene")
    train, raw = _subset(tmp, "train", 3)
    out = tmp / "fit"
    rc = cli.main(["fit", "scene", "--sampler", "exact", "--data", str(train), "--chains", "2", "--draws", "4",
                   "--warmup", "2", "--no-progress", "--out", str(out)])
    assert rc == 0
    return tmp, out, raw


def test_fit_writes_the_posterior_variables(fitted):
    out, raw = fitted[1], fitted[2]
    idata = az.from_netcdf(str(out / "exact.nc"))
    post = idata.posterior
    n_obj = sum(len(s["objects"]) for s in raw["scenes"])
    assert post["n_covers"].dims == ("chain", "draw", "scene") and post["n_covers"].shape == (2, 4, 3)
    for var in ("cover_of", "part_of", "type_of"):
        assert post[var].dims == ("chain", "draw", "object") and post[var].shape == (2, 4, n_obj)
    np.testing.assert_array_equal(post["type_of"].values < 0, post["cover_of"].values < 0)
    np.testing.assert_array_equal(post["total_covers"].values, post["n_covers"].values.sum(-1))
    for var in ("n_types", "n_parts", "log_joint", "total_covers"):
        assert post[var].dims == ("chain", "draw")
    assert np.all(post["cover_of"].values >= -1)
    for move in ("birth", "death", "switch", "shift", "assoc_existing", "assoc_new"):
        assert np.all(idata.sample_stats[f"accepted_{move}"].values <= idata.sample_stats[f"proposed_{move}"].values)
    assert idata.sample_stats["proposed_shift"].values.sum() > 0
    assert post.attrs["sampling_seconds"] > 0
    assert json.loads((out / "run.json").read_text())["model"] == "scene"


def test_parse_and_complete(fitted, tmp_path, capsys):
    out = fitted[1]
    test, _ = _subset(tmp_path, "test", 2)
    inc, inc_raw = _subset(tmp_path, "incomplete", 2)
    rc = cli.main(["parse", "scene", "--train", str(out), "--data", str(test), "--draws", "2", "--warmup", "1",
                   "--no-progress", "--out", str(tmp_path / "parse")])
    assert rc == 0
    parsed = az.from_netcdf(str(tmp_path / "parse" / "exact.nc"))
    assert parsed.posterior["n_covers"].shape == (2, 2, 2)
    n_obj = sum(len(s["objects"]) for s in json.loads(test.read_text())["scenes"])
    assert parsed.posterior["cover_of"].shape[-1] == n_obj
    rc = cli.main(["complete", "scene", "--train", str(out), "--data", str(inc), "--draws", "3", "--warmup", "1",
                   "--no-progress", "--out", str(tmp_path / "complete")])
    assert rc == 0
    written = json.loads((tmp_path / "complete" / "completion.json").read_text())
    assert "posterior probability" in written["about"] and "posterior probability" in capsys.readouterr().out
    entries = written["entries"]
    assert (tmp_path / "complete" / "scene_completion.png").exists()
    assert entries and {e["chain"] for e in entries} <= {0, 1}
    for e in entries:
        # averaged over the 3 kept draws: at most the fraction of draws that predict the object
        assert 0 < e["p_missing"] <= e["draws"] <= 1 and e["draws"] in (1 / 3, 2 / 3, 1)
        assert abs(sum(e["label_probabilities"].values()) - 1) < 1e-9
        assert np.all(np.linalg.eigvalsh(np.array(e["cov"])) > 0)
        assert e["scene"] in {s["id"] for s in inc_raw["scenes"]}


def test_resume_continues_the_saved_chains(fitted, tmp_path):
    out = fitted[1]
    rc = cli.main(["resume", "scene", "--train", str(out), "--draws", "2", "--warmup", "0", "--no-progress",
                   "--out", str(tmp_path / "more")])
    assert rc == 0
    first = az.from_netcdf(str(out / "exact.nc"))
    more = az.from_netcdf(str(tmp_path / "more" / "exact.nc"))
    assert more.posterior["log_joint"].shape == (2, 2)
    assert more.posterior["n_covers"].shape[-1] == first.posterior["n_covers"].shape[-1]


def test_bad_inputs_exit_with_a_message(fitted, tmp_path, capsys):
    raw = fitted[2]
    bad = json.loads(json.dumps(raw))
    bad["scenes"][0]["objects"][0]["x"] = 99.0
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    assert cli.main(["fit", "scene", "--sampler", "exact", "--data", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "scenes[0].objects[0].x: object outside its table" in capsys.readouterr().err
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"alpha_p": -1}))
    assert cli.main(["fit", "scene", "--sampler", "exact", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "alpha_p" in capsys.readouterr().err
    assert cli.main(["parse", "scene", "--train", str(tmp_path / "nowhere"), "--data", str(path),
                     "--out", str(tmp_path / "p")]) == 2
    assert "object outside" in capsys.readouterr().err
    good, _ = _subset(tmp_path, "test", 1)
    assert cli.main(["parse", "scene", "--train", str(tmp_path / "nowhere"), "--data", str(good),
                     "--out", str(tmp_path / "p")]) == 2
    assert "train:" in capsys.readouterr().err
