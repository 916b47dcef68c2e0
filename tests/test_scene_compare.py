"""The scene sampler comparison (spatialzoo.experiments.scene_compare): metrics against the truth, the tables built from
real (tiny) exact runs, the merge/split paragraph, and the side-by-side figures."""

import json

import arviz as az
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from spatialzoo import cli, runner
from spatialzoo.data import default_path
from spatialzoo.data import scene as sd
from spatialzoo.data.scene import SceneData
from spatialzoo.experiments import scene_compare as C
from spatialzoo.inference import arviz_bridge
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M
from spatialzoo.zoo import Report, RunSettings, ZooModel
from spatialzoo.zoo import scene as Z

N_SCENES = 3


@pytest.fixture(scope="module")
def small():
    """Two tiny exact runs (different seeds) on the first scenes of the default training set, and their truth."""
    full = sd.load(None)
    data = SceneData(full.labels, full.scenes[:N_SCENES])
    truth = sd.load_truth(default_path("scene_train.json"))
    truth = {"scenes": truth["scenes"][:N_SCENES]}
    runs = {name: Z.fit("exact", data, M.SceneConfig(), RunSettings(2, 6, 3, seed, False))
            for name, seed in (("exact", 0), ("other", 1))}
    return data, truth, runs


def test_ari_is_one_for_the_true_partition_and_below_one_otherwise():
    full = sd.load(None)
    truth = sd.load_truth(default_path("scene_train.json"))
    data = SceneData(full.labels, full.scenes[:1])
    tr = truth["scenes"][0]
    true = [o["cover"] if o["cover"] is not None else -1 for o in tr["objects"]]
    assert len({c for c in true if c >= 0}) >= 2  # the check below needs two covers to merge
    # any labelling of the same partition, noise kept as noise
    relabelled = [{c: 7 - c for c in set(true)}[c] if c >= 0 else -1 for c in true]
    for cover_of in (true, relabelled):
        assert C.mean_ari(np.array(cover_of)[None, None], data, {"scenes": [tr]}) == pytest.approx(1.0)
    merged = [0 if c >= 0 else -1 for c in true]  # every true cover merged into one
    score = C.mean_ari(np.array(merged)[None, None], data, {"scenes": [tr]})
    assert score < 0.9
    # averaged over draws: one perfect draw and one merged draw
    both = np.array([true, merged])[None]
    assert C.mean_ari(both, data, {"scenes": [tr]}) == pytest.approx((1.0 + score) / 2)


def test_covers_only_ari_leaves_the_clutter_out():
    """Clutter explained as a member of a true cover lowers the ARI but not the covers-only ARI; a cover split
    lowers both."""
    truth = sd.load_truth(default_path("scene_train.json"))
    full = sd.load(None)
    s = next(i for i, sc in enumerate(truth["scenes"]) if any(o["cover"] is None for o in sc["objects"])
             and len({o["cover"] for o in sc["objects"]} - {None}) >= 2)
    tr, data = truth["scenes"][s], SceneData(full.labels, full.scenes[s:s + 1])
    true = [o["cover"] if o["cover"] is not None else -1 for o in tr["objects"]]
    first = next(c for c in true if c >= 0)
    absorbed = [first if c < 0 else c for c in true]  # every clutter object joins a true cover
    split = [c if c != first or i % 2 else 99 for i, c in enumerate(true)]  # a true cover cut in two
    ari = {name: (C.mean_ari(np.array(d)[None, None], data, {"scenes": [tr]}),
                  C.mean_ari(np.array(d)[None, None], data, {"scenes": [tr]}, covers_only=True))
           for name, d in (("absorbed", absorbed), ("split", split))}
    assert ari["absorbed"][0] < 1.0 and ari["absorbed"][1] == pytest.approx(1.0)
    assert ari["split"][0] < 1.0 and ari["split"][1] < 1.0


def test_true_structure_is_the_truth_and_its_score_keeps_the_covers_and_types():
    """The true structure of the shipped tables has the true covers, types and part names; the moves that score it
    keep its covers and types; scoring it raises its log joint."""
    full = sd.load(None)
    truth = sd.load_truth(default_path("scene_train.json"))
    data, tr = SceneData(full.labels, full.scenes[:3]), {"scenes": truth["scenes"][:3]}
    problem = I.make_problem(data, M.SceneConfig())
    state = I.state_from_structure(problem, C.true_structure(data, tr))
    cover_of = I.summarize(state, problem)["cover_of"]
    assert C.mean_ari(cover_of[None, None], data, tr) == pytest.approx(1.0)
    assert len(state.types) == len({o["type"] for sc in tr["scenes"] for o in sc["objects"] if o["cover"] is not None})
    assert [len(sc.instances) for sc in state.scenes] == list(C.true_covers(tr))
    named = {(o["type"], o["part"]) for sc in tr["scenes"] for o in sc["objects"] if o["cover"] is not None}
    assert sum(len(ts.parts) for ts in state.types.values()) == len(named)  # one part per true part name
    rng, moved = np.random.default_rng(3), state
    for _ in range(10):
        moved = I.sweep(rng, problem, moved, moves=C.TRUTH_MOVES)
    assert C.mean_ari(I.summarize(moved, problem)["cover_of"][None, None], data, tr) == pytest.approx(1.0)
    assert [[inst.type for inst in sc.instances] for sc in moved.scenes] == \
        [[inst.type for inst in sc.instances] for sc in state.scenes]
    score = C.truth_log_joint(data, tr, M.SceneConfig(), sweeps=10)
    assert score > state.log_joint
    ax = C.plot_truth_score(np.array([[score - 5.0, score + 1.0, score + 3.0]]), score)
    assert [line.get_xdata()[0] for line in ax.get_lines()] == [score] and len(ax.patches) == 20
    plt.close(ax.figure)


def _true_draw(truth, types):
    """cover_of / type_of of the true structure of ``truth`` (object-flattened), true type T as ``types[T]``,
    clutter as noise."""
    cover_of, type_of = [], []
    for sc in truth["scenes"]:
        for o in sc["objects"]:
            cover_of.append(o["cover"] if o["cover"] is not None else -1)
            type_of.append(types[o["type"]] if o["cover"] is not None else -1)
    return np.array(cover_of), np.array(type_of)


def test_type_recovery_tells_clutter_types_from_split_or_lost_true_types():
    """The learned types against the true ones: the truth itself, clutter explained by a type of its own (a
    major type of kind clutter, every true type still found), a true type split in two (recall 0.5, two major
    types of one kind), one cover in a type of its own (a minor type: not a major one), a true type lost to noise (recall and purity 0), a learned cover holding a plate and a
    cereal cover, and the mean over draws."""
    full = sd.load(None)
    data = SceneData(full.labels, full.scenes[:5])
    truth = {"scenes": sd.load_truth(default_path("scene_train.json"))["scenes"][:5]}
    kind = np.array([o["type"] if o["cover"] is not None else "clutter" for sc in truth["scenes"]
                     for o in sc["objects"]])
    cover_of, type_of = _true_draw(truth, {"plate": 0, "cereal": 1})
    keys = [(s, o["cover"]) for s, sc in enumerate(truth["scenes"]) for o in sc["objects"]]
    plates = sorted({k for k, c in zip(keys, kind) if c == "plate"})
    n_covers = len({k for k, c in zip(keys, cover_of) if c >= 0})
    clutter = np.flatnonzero(kind == "clutter")
    # the data the cases below need: clutter covers that make a major type, one cover that does not
    assert len(plates) >= 4 and len(clutter) >= 0.1 * (n_covers + len(clutter)) and 1 < 0.1 * n_covers

    def recovery(*draws):
        return C.type_recovery(np.array([d[0] for d in draws])[None], np.array([d[1] for d in draws])[None],
                               data, truth)

    exact = recovery((cover_of, type_of))
    assert exact["types"] == {"cereal": {"recall": 1.0, "purity": 1.0}, "plate": {"recall": 1.0, "purity": 1.0}}
    assert exact["p_true_types_major"] == 1.0 and exact["major_kinds"] == {"cereal+plate": 1.0}

    # each clutter object its own cover, all of one type
    as_covers = (np.where(kind == "clutter", 100 + np.arange(len(kind)), cover_of), np.where(kind == "clutter", 2,
                                                                                            type_of))
    found = recovery(as_covers)
    assert found["types"] == exact["types"] and found["p_true_types_major"] == 1.0
    assert found["major_kinds"] == {"cereal+clutter+plate": 1.0}

    half = set(plates[::2])  # every other plate cover in a type 3 of its own
    split_types = np.array([3 if k in half else t for k, t in zip(keys, type_of)])
    split = recovery((cover_of, split_types))
    assert split["types"]["plate"]["recall"] == pytest.approx(1 - len(half) / len(plates))
    assert split["types"]["plate"]["purity"] == 1.0 and split["types"]["cereal"] == exact["types"]["cereal"]
    assert split["p_true_types_major"] == 0.0 and split["major_kinds"] == {"cereal+plate+plate": 1.0}

    one = np.array([5 if k == plates[0] else t for k, t in zip(keys, type_of)])  # a minor type: not counted
    minor = recovery((cover_of, one))
    assert minor["types"]["plate"]["recall"] == pytest.approx(1 - 1 / len(plates))
    assert minor["major_kinds"] == {"cereal+plate": 1.0} and minor["p_true_types_major"] == 1.0

    lost = recovery((np.where(kind == "cereal", -1, cover_of), np.where(kind == "cereal", -1, type_of)))
    assert lost["types"]["cereal"] == {"recall": 0.0, "purity": 0.0} and lost["p_true_types_major"] == 0.0

    scene1 = np.concatenate([np.full(sc.n_objects, s) for s, sc in enumerate(data.scenes)]) == 1
    cereal1 = scene1 & (kind == "cereal") & (cover_of == min(cover_of[scene1 & (kind == "cereal")]))
    plate1 = min(cover_of[scene1 & (kind == "plate")])
    merged = (np.where(cereal1, plate1, cover_of), np.where(cereal1, 0, type_of))  # one cereal cover joins a plate
    n_cereal = len({k for k, c in zip(keys, kind) if c == "cereal"})
    assert recovery(merged)["types"]["cereal"]["recall"] == pytest.approx(1 - 1 / n_cereal)

    both = recovery((cover_of, type_of), (cover_of, split_types))
    assert both["types"]["plate"]["recall"] == pytest.approx((1 + split["types"]["plate"]["recall"]) / 2)
    assert both["p_true_types_major"] == 0.5
    with pytest.raises(ValueError, match="truth"):
        C.type_recovery(cover_of[None, None, 1:], type_of[None, None, 1:], data, truth)
    with pytest.raises(ValueError, match="type_of"):
        C.type_recovery(cover_of[None, None], type_of[None, None, 1:], data, truth)


def test_plates_recovered_counts_hits_per_chain():
    truth = {"scenes": [{"id": "a", "removed": [{"x": 0.5, "y": 0.0, "label": "plate"}]},
                        {"id": "b", "removed": [{"x": 0.0, "y": 0.3, "label": "plate"}]}]}

    def entry(chain, scene, x, y, p_missing=0.9, p_plate=0.8):
        return {"chain": chain, "scene": scene, "p_missing": p_missing, "mean": [x, y],
                "label_probabilities": {"plate": p_plate, "cup": 1 - p_plate}}

    hits = [entry(0, "a", 0.55, 0.0), entry(0, "b", 0.0, 0.35)]
    assert C.plates_recovered(hits, truth) == 1.0
    misses = [entry(1, "a", 0.7, 0.0), entry(1, "b", 0.0, 0.3, p_missing=0.3), entry(1, "b", 0.0, 0.3, p_plate=0.2)]
    assert C.plates_recovered(misses, truth) == 0.0
    assert C.plates_recovered(hits + misses, truth) == 0.5
    assert C.removed_recovered(hits + misses, truth)["by_objects_left"] == {}  # no cover named: left out of it


def test_removed_recovered_tallies_by_the_objects_left_of_the_cover():
    """Scene a lost the plate of cover 0 (two objects left, one of cover 1 and a clutter object beside them),
    scene b the cup of cover 3 (one left) and the plate of cover 4 (none left); chain 0 predicts a's plate and
    b's cup, chain 1 only b's plate, in a second entry behind one too far away."""
    def obj(cover):
        return {"cover": cover, "type": "t", "part": "p"}

    truth = {"scenes": [
        {"id": "a", "objects": [obj(0), obj(1), obj(0), obj(None)],
         "removed": [{"x": 0.5, "y": 0.0, "label": "plate", "cover": 0}]},
        {"id": "b", "objects": [obj(3), obj(5)],
         "removed": [{"x": 0.0, "y": 0.3, "label": "cup", "cover": 3},
                     {"x": -0.2, "y": 0.1, "label": "plate", "cover": 4}]}]}

    def entry(chain, scene, x, y, label):
        return {"chain": chain, "scene": scene, "p_missing": 0.8, "mean": [x, y],
                "label_probabilities": {label: 0.9, "other": 0.1}}

    entries = [entry(0, "a", 0.52, 0.01, "plate"), entry(0, "b", 0.0, 0.31, "cup"),
               entry(1, "b", -0.2, 0.3, "plate"), entry(1, "b", -0.21, 0.12, "plate")]
    plates = C.removed_recovered(entries, truth)
    assert plates["per_chain"] == [0.5, 0.5] and plates["n_removed"] == 2
    assert plates["by_objects_left"] == {0: [1, 2], 2: [1, 2]}
    cups = C.removed_recovered(entries, truth, "cup")
    assert cups["per_chain"] == [1.0, 0.0] and cups["by_objects_left"] == {1: [1, 2]}
    assert C.removed_recovered(entries, truth, "plate", radius=0.001)["by_objects_left"] == {0: [0, 2], 2: [0, 2]}


def test_variable_table_has_the_rows_and_columns_asked(small):
    data, truth, runs = small
    table = C.variable_table(runs, truth)
    assert list(table.columns) == ["sampler", "variable", "mean", "sd", "ess_bulk", "r_hat", "ess_bulk_per_second",
                                   "truth"]
    expected = [f"n_covers[{sc.id}]" for sc in data.scenes] + list(C.GLOBAL_VARS)
    for name, idata in runs.items():
        rows = table[table.sampler == name]
        assert list(rows.variable) == expected
        row = rows.set_index("variable").loc[f"n_covers[{data.scenes[1].id}]"]
        covers = idata.posterior["n_covers"].values[..., 1]
        assert row["mean"] == pytest.approx(covers.mean())
        assert row["ess_bulk"] == pytest.approx(float(az.ess(covers.astype(float), method="bulk")))
        assert row["ess_bulk_per_second"] == pytest.approx(row["ess_bulk"] / idata.posterior.attrs["sampling_seconds"])
    true = C.true_covers(truth)
    rows = table[table.sampler == "exact"].set_index("variable")
    assert rows.loc[f"n_covers[{data.scenes[0].id}]", "truth"] == true[0]
    assert rows.loc["total_covers", "truth"] == true.sum()
    assert np.isnan(rows.loc["log_joint", "truth"])


def test_sampler_table_and_markdown(small):
    data, truth, runs = small
    table = C.sampler_table(runs, data, truth, {"exact": 0.25})
    assert list(table.sampler) == ["exact", "other"]
    for col in ("sampling_seconds", "compile_seconds", "wall_seconds", "ess_per_second_log_joint",
                "ess_per_second_total_covers", "ari", "plates_recovered", "noise_fraction"):
        assert col in table.columns
    row = table.iloc[0]
    assert row.wall_seconds == row.sampling_seconds + row.compile_seconds  # no wall time recorded by compare
    assert row.plates_recovered == 0.25 and np.isnan(table.iloc[1].plates_recovered)
    assert row.ari == pytest.approx(C.mean_ari(runs["exact"].posterior["cover_of"].values, data, truth))
    assert 0 < row.ari <= 1
    # the default training set is recognised only when the data are exactly that set
    assert C.default_truth(data) is None and C.default_truth(sd.load(None)) is not None
    text = C.build(runs, data, {}).markdown
    assert "n/a" in text and f"| {data.scenes[2].id} |" in text


def _covers_idata(occupied):
    """Three scenes of four objects; in scene s the first occupied[s] objects own one cover each, the rest are
    noise; n_covers counts one empty cover more (as the exact sampler may)."""
    cover_of = np.concatenate([[c if c < k else -1 for c in range(4)] for k in occupied])
    n = np.broadcast_to(np.asarray(occupied, float) + 1, (2, 4, 3)).copy()
    n[0, 0] += 1  # not constant, arviz's summaries stay finite
    return arviz_bridge.to_inference_data(
        {"n_covers": n, "total_covers": n.sum(-1), "n_types": np.full((2, 4), 3.0),
         "cover_of": np.broadcast_to(cover_of, (2, 4, 12))},
        observed_data={"scene_of": np.repeat(np.arange(3), 4)},
        dims={"n_covers": ["scene"], "cover_of": ["object"], "scene_of": ["object"]},
        coords={"scene": ["s0", "s1", "s2"]})


def test_occupied_covers_count_the_covers_owning_objects(small):
    data, _, runs = small
    idata = runs["exact"]
    occupied = C.occupied_covers(idata)
    cover_of = idata.posterior["cover_of"].values
    scene_of = idata.observed_data["scene_of"].values
    for s in range(len(data.scenes)):
        distinct = [[len(set(d[scene_of == s]) - {-1}) for d in chain] for chain in cover_of]
        np.testing.assert_array_equal(occupied[..., s], distinct)
    assert np.all(occupied <= idata.posterior["n_covers"].values)
    np.testing.assert_array_equal(C.occupied_covers(_covers_idata([3, 0, 1]))[1, 2], [3, 0, 1])


def test_relaxation_paragraph_names_merged_and_split_scenes():
    idatas = {"exact": _covers_idata([3, 2, 1]), "numpyro": _covers_idata([1, 2, 3])}
    text = C.relaxation_paragraph(idatas, None)
    merged, split = text.split("merges covers")[1].split("splits them")
    assert "s0" in merged and "s2" not in merged and "s1" not in merged
    assert "s2" in split and "s0" not in split and "s1" not in split
    truth = {"scenes": [{"id": f"s{i}", "objects": [{"cover": c} for c in range(k)]} for i, k in enumerate([3, 2, 1])]}
    text = C.relaxation_paragraph(idatas, truth)
    assert "exact merges in 0 scenes" in text and "exact" in text.split("exact merges in 0 scenes")[1][:40]
    assert "numpyro merges in 1 scenes (s0 (1.0 vs 3.0)" in text and "numpyro vs truth) and splits in 1 (s2" in text
    assert "needs both" in C.relaxation_paragraph({"exact": idatas["exact"]}, None)


def test_side_by_side_figures(small, tmp_path):
    _, _, runs = small
    paths = C.plot_side_by_side(runs, C.GLOBAL_VARS, tmp_path)
    assert [p.name for p in paths] == ["scene_trace_side_by_side.png", "scene_rank_side_by_side.png",
                                       "scene_forest_covers.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_demo_puts_the_demo_first_model_first(tmp_path):
    def model(name, first):
        def fit(sampler, data, config, settings):
            rng = np.random.default_rng(settings.seed)
            return arviz_bridge.to_inference_data({"v": rng.normal(size=(2, 20))}, attrs={"sampling_seconds": 1.0})

        return ZooModel(name=name, summary=f"model {name}", samplers=("exact",), load_data=lambda path: None,
                        load_config=lambda raw: None, fit=fit, compare_vars=("v",), plot=lambda *args: [],
                        demo_settings=RunSettings(2, 20, 0, 0, False), demo_first=first)

    index = runner.demo(tmp_path, {"a": model("a", False), "b": model("b", True), "c": model("c", False)})
    headings = [line for line in index.read_text().splitlines() if line.startswith("## ")]
    assert headings == ["## b", "## a", "## c"]


def test_demo_asks_reports_to_be_quick_and_compare_does_not(tmp_path):
    """The demo's reports leave out extra sampler runs (the scene twin's completion); compare keeps them."""
    seen = []

    def fit(sampler, data, config, settings):
        rng = np.random.default_rng(settings.seed)
        return arviz_bridge.to_inference_data({"v": rng.normal(size=(2, 20))}, attrs={"sampling_seconds": 1.0})

    def report(idatas, data, config, out_dir, quick=False):
        seen.append(quick)
        return Report([], "")

    model = ZooModel(name="m", summary="model m", samplers=("exact",), load_data=lambda path: None,
                     load_config=lambda raw: None, fit=fit, compare_vars=("v",), plot=lambda *args: [],
                     demo_settings=RunSettings(2, 20, 0, 0, False), report=report)
    runner.demo(tmp_path / "demo", {"m": model})
    runner.compare(model, RunSettings(2, 20, 0, 0, False), tmp_path / "cmp")
    assert seen == [True, False]


def _compare_files(out):
    names = {p.name for p in out.iterdir()}
    expected = {"summary.csv", "scene_table.csv", "scene_samplers.csv", "scene_table.md", "exact.nc", "numpyro.nc",
                "scene_trace_side_by_side.png", "scene_rank_side_by_side.png", "scene_forest_covers.png",
                "forest.png", "notes.md", "run.json"}
    assert expected <= names, expected - names
    samplers = pd.read_csv(out / "scene_samplers.csv")
    assert list(samplers.sampler) == ["exact", "numpyro"]
    assert samplers.set_index("sampler").loc["numpyro", "compile_seconds"] > 0
    assert (samplers.wall_seconds >= samplers.sampling_seconds).all()
    table = pd.read_csv(out / "scene_table.csv")
    summary = pd.read_csv(out / "summary.csv")
    assert {"log_joint", "n_types", "total_covers"} <= set(summary.variable)
    return samplers, table


def test_compare_scene_end_to_end(tmp_path):
    raw = json.loads(default_path("scene_train.json").read_text())
    raw["scenes"] = raw["scenes"][:2]
    data = tmp_path / "two.json"
    data.write_text(json.dumps(raw))
    out = tmp_path / "cmp"
    rc = cli.main(["compare", "scene", "--data", str(data), "--chains", "1", "--draws", "2", "--warmup", "2",
                   "--no-progress", "--out", str(out)])
    assert rc == 0
    samplers, table = _compare_files(out)
    assert samplers.ari.isna().all() and samplers.plates_recovered.isna().all()  # not the default training set
    for sampler in ("exact", "numpyro"):
        rows = table[table.sampler == sampler].variable.tolist()
        assert rows == [f"n_covers[{sc['id']}]" for sc in raw["scenes"]] + list(C.GLOBAL_VARS)
    assert "What the relaxation changed" in (out / "notes.md").read_text()


@pytest.mark.slow
def test_compare_scene_on_the_default_data_completes_both(tmp_path):
    out = tmp_path / "cmp"
    assert cli.main(["compare", "scene", "--chains", "1", "--draws", "2", "--warmup", "2", "--no-progress",
                     "--out", str(out)]) == 0
    samplers, _ = _compare_files(out)
    assert samplers.ari.between(-1, 1).all() and samplers.plates_recovered.between(0, 1).all()


def test_convergence_verdict_says_loudly_which_sampler_has_not_converged():
    table = pd.DataFrame({"sampler": ["exact", "exact", "numpyro", "numpyro", "numpyro"],
                          "variable": ["log_joint", "n_types", "log_joint", "n_types", "n_covers[s0]"],
                          "r_hat": [1.01, 1.02, 1.01, 1.3, 9.0]})
    text = C.convergence_verdict(table)
    assert "exact: chains agree" in text
    assert "**numpyro: NOT CONVERGED**" in text and "n_types 1.30" in text and "n_covers" not in text
    table.loc[0, "r_hat"] = float("nan")  # an R-hat arviz cannot compute is no evidence of agreement
    assert "**exact: NOT CONVERGED**" in C.convergence_verdict(table)


def test_plates_recovered_skips_scenes_without_a_removed_plate():
    """A truth scene with nothing (or no plate) removed counts for nothing, instead of raising IndexError."""
    truth = {"scenes": [{"id": "a", "removed": [{"x": 0.5, "y": 0.0, "label": "plate"}]},
                        {"id": "b", "removed": []},
                        {"id": "c", "removed": [{"x": 0.0, "y": 0.0, "label": "cup"}]}]}
    hit = {"chain": 0, "scene": "a", "p_missing": 0.9, "mean": [0.5, 0.02], "label_probabilities": {"plate": 0.9}}
    assert C.plates_recovered([hit], truth) == 1.0
    assert np.isnan(C.plates_recovered([hit], {"scenes": [{"id": "b", "removed": []}]}))
