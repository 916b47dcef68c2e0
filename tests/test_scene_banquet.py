"""The banquet tables of scripts/banquet_scene_generator.py (issue 10, a user's data with many covers a table):
the sets it writes, and the exact chains finding their covers from the all-noise state."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from spatialzoo.data import scene as sd

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    return _script("banquet_scene_generator").write_sets(tmp_path_factory.mktemp("banquet"), n_train=4, n_test=3)


def test_banquet_sets_are_rows_of_one_cover_type(sets):
    """Every table holds 7 or more covers of the one type, each with a plate and a knife, and the truth is
    aligned with the objects; the incomplete set has lost one plate per table."""
    for name in ("train", "test"):
        data, truth = sd.load(sets[name]), sd.load_truth(sets[name])
        for scene, tr in zip(data.scenes, truth["scenes"], strict=True):
            assert len(tr["objects"]) == scene.n_objects
            covers: dict = {}
            for o, lab in zip(tr["objects"], scene.labels):
                assert (o["cover"] is None) == (o["type"] == "clutter")
                assert o["type"] == "clutter" or data.labels[lab] == o["part"]
                if o["cover"] is not None:
                    covers.setdefault(o["cover"], set()).add(o["part"])
            assert len(covers) >= 7 and all({"plate", "knife"} <= parts for parts in covers.values())
    test, incomplete = sd.load(sets["test"]), sd.load(sets["incomplete"])
    removed = sd.load_truth(sets["incomplete"])["scenes"]
    for full, cut, tr in zip(test.scenes, incomplete.scenes, removed, strict=True):
        assert cut.n_objects == full.n_objects - 1
        assert [r["label"] for r in tr["removed"]] == ["plate"]


def test_banquet_sets_are_reproducible(tmp_path):
    gen = _script("banquet_scene_generator")
    a, b = gen.write_sets(tmp_path / "a", seed=3, n_train=2, n_test=1), gen.write_sets(tmp_path / "b", seed=3,
                                                                                       n_train=2, n_test=1)
    for name in a:
        assert json.loads(Path(a[name]).read_text()) == json.loads(Path(b[name]).read_text())
    c = gen.write_sets(tmp_path / "c", seed=4, n_train=2, n_test=1)
    assert json.loads(Path(a["train"]).read_text()) != json.loads(Path(c["train"]).read_text())


def test_chains_from_all_noise_find_the_covers_of_banquet_tables(tmp_path):
    """Two banquet tables (16 covers in rows): ``run_chains`` from the all-noise state (80 warm-up sweeps, the
    noise rate annealed) keeps draws whose log joint lies above the model's score of the true structure. Without
    ``NoiseAnnealing`` the same chains stay 45-110 nats below it (kept log joints -42 to 23 against 69)."""
    from spatialzoo.experiments.scene_compare import truth_log_joint
    from spatialzoo.inference import scene as I
    from spatialzoo.models import scene as M

    paths = _script("banquet_scene_generator").write_sets(tmp_path, n_train=2, n_test=1)
    data, truth = sd.load(paths["train"]), sd.load_truth(paths["train"])
    target = truth_log_joint(data, truth, M.SceneConfig(), sweeps=100)
    res = I.run_chains(I.make_problem(data, M.SceneConfig()), 2, 10, 80, seed=0, progress=False, workers=1)
    assert np.all(res.posterior["log_joint"] > target)
