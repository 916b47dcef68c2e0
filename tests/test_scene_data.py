"""Scene data: the shipped defaults, the generator's reproducibility and the loader's refusals."""

import json

import numpy as np
import pytest

from spatialzoo.data import default_path
from spatialzoo.data import scene as sd


def _raw():
    return json.loads(default_path("scene_train.json").read_text())


def test_defaults_load_and_match_truth():
    for name, n in (("train", 25), ("test", 10), ("incomplete", 10)):
        data = sd.load(default_path(f"scene_{name}.json"))
        truth = sd.load_truth(default_path(f"scene_{name}.json"))
        assert len(data.scenes) == n
        for scene, tr in zip(data.scenes, truth["scenes"]):
            assert tr["id"] == scene.id and len(tr["objects"]) == scene.n_objects
            covers = {o["cover"] for o in tr["objects"] if o["cover"] is not None}
            assert 2 - (name == "incomplete") <= len(covers) <= 6
    inc = sd.load_truth(default_path("scene_incomplete.json"))
    assert all(len(s["removed"]) == 1 and s["removed"][0]["label"] == "plate" for s in inc["scenes"])


def test_generator_is_reproducible_and_shipped_files_are_its_output(tmp_path):
    sd.write_defaults(tmp_path)
    for name in ("train", "test", "incomplete"):
        for suffix in ("", ".truth"):
            shipped = json.loads(default_path(f"scene_{name}{suffix}.json").read_text())
            assert json.loads((tmp_path / f"scene_{name}{suffix}.json").read_text()) == shipped
    a, _ = sd.generate(3, seed=5)
    b, _ = sd.generate(3, seed=6)
    assert a != b


def test_empty_scene_is_valid():
    raw = _raw()
    raw["scenes"][0]["objects"] = []
    data = sd.validate(raw)
    assert data.scenes[0].n_objects == 0 and data.scenes[0].xy.shape == (0, 2)


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda r: r["scenes"][1]["objects"][0].__setitem__("x", float("nan")), "scenes[1].objects[0].x"),
        (lambda r: r["scenes"][0]["objects"][2].__setitem__("y", 5.0), "scenes[0].objects[2].y: object outside"),
        (lambda r: r["scenes"][0]["objects"][0].__setitem__("label", "teapot"), "scenes[0].objects[0].label"),
        (lambda r: r["scenes"][2]["table"].pop("depth"), "scenes[2].table.depth: missing table size"),
        (lambda r: r["scenes"][2].pop("table"), "scenes[2].table: missing table size"),
        (lambda r: r["scenes"][0]["table"].__setitem__("width", 0), "scenes[0].table.width: must be positive"),
        (lambda r: r.pop("labels"), "labels"),
        (lambda r: r["scenes"][3]["objects"][1].pop("y"), "scenes[3].objects[1].y: missing"),
    ],
)
def test_bad_input_names_the_field(edit, field):
    raw = _raw()
    edit(raw)
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        sd.validate(raw)


def test_load_missing_file():
    with pytest.raises(ValueError, match="no such file"):
        sd.load("/nonexistent/scenes.json")


def test_objects_are_on_their_tables():
    data = sd.load(None)
    for s in data.scenes:
        assert np.all(np.abs(s.xy) <= np.array([s.width, s.depth]) / 2)
