"""The Chapter 5 comparison of the exact scene sampler with its numpyro twin (thesis Sec. 5.1).

The exact sampler works in the restaurant representation (a type CRP, Eq. 2.90 / 5.12, and per-type IBPs with the
part parameters integrated out); the twin (``models.scene_twin``) uses truncated stick-breaking (Eq. 2.88) and a
finite beta process, and observes the objects through the Poisson-process relaxation, in which a part of a cover
may emit zero, one or several objects. This module holds what is measured on both: agreement with the true
covers (adjusted Rand index), completion of the incomplete scenes (plates recovered), arviz summaries of the
covers per scene and of the global variables with ESS per second, side-by-side arviz figures, and a paragraph
saying where the two posteriors differ (covers merged or split).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pandas as pd
from sklearn.metrics import adjusted_rand_score

from spatialzoo.data import default_path
from spatialzoo.data import scene as sd
from spatialzoo.figures import axes_or_new
from spatialzoo.runner import RHAT_FAIR, SUMMARY_ROWS, convergence, format_cell, markdown_table

if TYPE_CHECKING:  # arviz imports matplotlib's pyplot: only where it is used
    import arviz as az

GLOBAL_VARS = ("n_types", "log_joint", "total_covers")
DIFFERENCE = 0.5  # posterior mean covers of a scene that differ by more than this count as a merge or a split


# --- metrics against the truth --------------------------------------------------------------------------------

def default_truth(data: sd.SceneData) -> dict | None:
    """The truth of the shipped training set when ``data`` are exactly that set, else None."""
    if data.to_json() != sd.load(None).to_json():
        return None
    return sd.load_truth(default_path("scene_train.json"))


def true_covers(truth: dict) -> np.ndarray:
    """Number of true covers per scene (distinct cover ids of its objects; noise and clutter have none)."""
    return np.array([len({o["cover"] for o in sc["objects"] if o["cover"] is not None}) for sc in truth["scenes"]])


def mean_ari(cover_of: np.ndarray, data: sd.SceneData, truth: dict, covers_only: bool = False) -> float:
    """Mean over draws and scenes of the adjusted Rand index between ``cover_of`` (chain, draw, object) and the
    true covers; noise objects (-1) and true clutter are singletons. With ``covers_only`` only the objects of
    true covers count: how well the covers are found, whatever explains the clutter."""
    flat = np.asarray(cover_of).reshape(-1, np.shape(cover_of)[-1])
    scores, off = [], 0
    for scene, tr in zip(data.scenes, truth["scenes"]):
        n = scene.n_objects
        idx = [i for i, o in enumerate(tr["objects"]) if o["cover"] is not None or not covers_only]
        true = [tr["objects"][i]["cover"] if tr["objects"][i]["cover"] is not None else 1000 + i for i in idx]
        for draw in flat[:, off:off + n]:
            pred = [draw[i] if draw[i] >= 0 else 1000 + i for i in idx]
            scores.append(adjusted_rand_score(true, pred) if len(idx) > 1 else 1.0)
        off += n
    return float(np.mean(scores))


def _majority(values):
    """The most frequent of ``values`` (ties: the first by ``repr``, so the same for every run)."""
    counts = Counter(values)
    best = max(counts.values())
    return min((v for v, c in counts.items() if c == best), key=repr)


def type_recovery(cover_of: np.ndarray, type_of: np.ndarray, data: sd.SceneData, truth: dict,
                  fraction: float = 0.1) -> dict:
    """The learned cover types against the true ones, per draw of ``cover_of`` / ``type_of`` (chain, draw,
    object), averaged over draws. A true cover's learned type is that of the learned instance holding most of its
    objects (none: most are noise); a learned instance's kind is the true type of most of its objects ("clutter"
    for the truth's clutter). Per true type T (``"types"``): ``recall``, the fraction of T's covers in T's
    commonest learned type (0 where all are noise), and ``purity``, the fraction of that learned type's instances
    of kind T. Per draw, the
    major types (at least ``fraction`` of the instances, as ``scripts/quality_scene.py`` counts them) are
    labelled by the kind of most of their instances: ``p_true_types_major`` is the fraction of draws in which
    every true type is the kind of exactly one major type, and ``major_kinds`` the posterior of the sorted kinds
    of the major types (e.g. "breakfast+cereal+clutter+dinner": a type of clutter covers holds >= ``fraction``
    of the instances)."""
    cover_of, type_of = np.asarray(cover_of), np.asarray(type_of)
    if type_of.shape != cover_of.shape:
        raise ValueError(f"type_of: shape {type_of.shape} differs from cover_of's {cover_of.shape}")
    flat_c = cover_of.reshape(-1, cover_of.shape[-1]).astype(np.int64)
    flat_t = type_of.reshape(-1, type_of.shape[-1]).astype(np.int64)
    objects = [o for sc in truth["scenes"] for o in sc["objects"]]
    scene_of = np.concatenate([np.full(sc.n_objects, s) for s, sc in enumerate(data.scenes)])
    if len(objects) != flat_c.shape[1]:
        raise ValueError(f"truth: {len(objects)} objects against {flat_c.shape[1]} in the draws")
    kind = np.array([o["type"] if o["cover"] is not None else "clutter" for o in objects], dtype=object)
    true_key = [(int(s), o["cover"]) if o["cover"] is not None else None for s, o in zip(scene_of, objects)]
    covers: dict = {}  # true cover -> its objects
    for i, k in enumerate(true_key):
        if k is not None:
            covers.setdefault(k, []).append(i)
    true_types = sorted({kind[objs[0]] for objs in covers.values()})
    recall, purity, own, kinds = {t: [] for t in true_types}, {t: [] for t in true_types}, [], {}
    for cv, tp in zip(flat_c, flat_t):
        learned: dict = {}  # (scene, learned cover) -> its objects
        for i in np.flatnonzero(cv >= 0):
            learned.setdefault((int(scene_of[i]), int(cv[i])), []).append(i)
        type_kinds: dict = {}  # learned type -> kinds of its instances
        for objs in learned.values():
            type_kinds.setdefault(int(tp[objs[0]]), []).append(_majority(kind[objs]))
        of_true: dict = {t: [] for t in true_types}  # true type -> learned type of each of its covers
        for objs in covers.values():
            owner = _majority([(int(scene_of[i]), int(cv[i])) if cv[i] >= 0 else None for i in objs])
            of_true[kind[objs[0]]].append(-1 if owner is None else int(tp[learned[owner][0]]))
        for t in true_types:
            found = [u for u in of_true[t] if u >= 0]
            best = _majority(found) if found else None
            recall[t].append(float(np.mean(np.array(of_true[t]) == best)) if found else 0.0)
            purity[t].append(float(np.mean(np.array(type_kinds[best]) == t)) if found else 0.0)
        n = sum(len(v) for v in type_kinds.values())
        major = sorted(_majority(v) for v in type_kinds.values() if len(v) >= fraction * n)
        own.append(all(major.count(t) == 1 for t in true_types))
        kinds["+".join(major)] = kinds.get("+".join(major), 0) + 1
    return {"types": {t: {"recall": float(np.mean(recall[t])), "purity": float(np.mean(purity[t]))}
                      for t in true_types},
            "p_true_types_major": float(np.mean(own)),
            "major_kinds": {k: v / len(flat_c) for k, v in sorted(kinds.items(), key=lambda kv: -kv[1])}}


def true_structure(data: sd.SceneData, truth: dict) -> list:
    """The truth as a structure for ``inference.scene.state_from_structure``: per scene one instance per true
    cover, of its true type, with one part per true part name (shared by the type's covers); each pose at its
    objects' centroid with angle 0 (``truth_log_joint`` samples the poses and the parts); clutter as noise."""
    part_ids: dict = {}
    structure = []
    for scene, tr in zip(data.scenes, truth["scenes"]):
        covers: dict = {}
        for i, o in enumerate(tr["objects"]):
            if o["cover"] is not None:
                covers.setdefault(o["cover"], []).append((i, o))
        instances = []
        for _, members in sorted(covers.items()):
            centre = scene.xy[[i for i, _ in members]].mean(axis=0)
            kind = members[0][1]["type"]
            parts = {part_ids.setdefault((kind, o["part"]), len(part_ids)): i for i, o in members}
            instances.append({"pose": (float(centre[0]), float(centre[1]), 0.0), "type": kind, "parts": parts})
        structure.append(instances)
    return structure


# the exact sampler's moves that keep every object's cover and every cover's type: poses, and parts within a type
# (a true part name may be two parts of the model, e.g. a fork left of the plate or right of the knife)
TRUTH_MOVES = ("shift", "pose", "part_params", "type_frame", "part_merge", "part_split")


def truth_log_joint(data: sd.SceneData, truth: dict, config, sweeps: int = 500, seed: int = 0) -> float:
    """The model's score of the truth: the best log joint over ``sweeps`` sweeps of the exact sampler's moves that
    keep the true covers and types (``TRUTH_MOVES``: poses, and the parts within each type) from
    ``true_structure``. A posterior whose log joint lies far above it prefers other explanations to the truth
    (other covers, or clutter in covers), which no sampler of this model can change; one below it has not
    found the truth."""
    from spatialzoo.inference import scene as I

    problem = I.make_problem(data, config)
    state = I.state_from_structure(problem, true_structure(data, truth))
    rng = np.random.default_rng(seed)
    best = state.log_joint
    for _ in range(sweeps):
        state = I.sweep(rng, problem, state, moves=TRUTH_MOVES)
        best = max(best, state.log_joint)
    return float(best)


def plot_truth_score(log_joint: np.ndarray, truth_score: float, ax=None):
    """Histogram of the posterior's log joint per chain ((chain, draw) array) with the model's score of the truth
    (``truth_log_joint``) as a vertical line; returns ``ax``."""
    ax = axes_or_new(ax, figsize=(6, 3))
    for c, chain in enumerate(np.atleast_2d(log_joint)):
        ax.hist(chain, bins=20, alpha=0.5, label=f"chain {c}")
    ax.axvline(truth_score, color="k", linestyle="--", label="true covers and types (poses, parts sampled)")
    ax.set_xlabel("log joint")
    ax.set_ylabel("draws")
    ax.set_title("posterior log joint against the model's score of the truth")
    ax.legend(fontsize=8)
    return ax


RECOVERY_RADIUS = 0.10  # m: a predicted object this near a removed one's true place recovers it


def removed_recovered(entries, truth: dict, label: str = "plate", radius: float = RECOVERY_RADIUS) -> dict:
    """Per chain, the fraction of the removed objects labelled ``label`` (the ``removed`` entries of ``truth``'s
    scenes) that the completion ``entries`` (``posterior_completion``) predict: an entry of their scene with
    p_missing >= 0.5, ``label`` probability >= 0.5 and mean within ``radius`` of the true place.

    Returns ``mean`` (over chains; NaN when nothing is removed or nothing predicted), ``per_chain``,
    ``n_removed``, ``label`` and ``by_objects_left``: {n: [hits, tries]} summed over chains, n being the number
    of objects of the removed object's true cover still on the table (its ``cover`` in ``removed`` against the
    ``cover`` of the truth's ``objects``; removed entries without a cover are left out of it). A cover left with
    one object gives the model little to see a cover in."""
    removed = [(tr["id"], r, sum(o.get("cover") == r["cover"] for o in tr.get("objects", []))
                if r.get("cover") is not None else None)
               for tr in truth["scenes"] for r in tr.get("removed", []) if r.get("label") == label]
    chains = sorted({e["chain"] for e in entries})
    per_chain, by_left = [], {}
    for c in chains:
        mine = [e for e in entries if e["chain"] == c and e["p_missing"] >= 0.5
                and e["label_probabilities"].get(label, 0.0) >= 0.5]
        hits = 0
        for sid, r, left in removed:
            hit = any(e["scene"] == sid and np.hypot(e["mean"][0] - r["x"], e["mean"][1] - r["y"]) <= radius
                      for e in mine)
            hits += hit
            if left is not None:
                tally = by_left.setdefault(left, [0, 0])
                tally[0] += hit
                tally[1] += 1
        per_chain.append(hits / len(removed) if removed else float("nan"))
    return {"mean": float(np.mean(per_chain)) if per_chain else float("nan"), "per_chain": per_chain,
            "n_removed": len(removed), "label": label, "by_objects_left": dict(sorted(by_left.items()))}


def plates_recovered(entries, truth) -> float:
    """``removed_recovered``'s mean for the removed plates."""
    return removed_recovered(entries, truth, "plate")["mean"]


# --- tables ---------------------------------------------------------------------------------------------------

def _seconds(idata):
    attrs = idata.posterior.attrs
    return float(attrs.get("sampling_seconds", np.nan)), float(attrs.get("compile_seconds", 0.0))


def variable_table(idatas: Mapping[str, az.InferenceData], truth: dict | None = None) -> pd.DataFrame:
    """Per sampler: arviz summary (mean, sd, ess_bulk, r_hat) of n_covers of every scene and of n_types,
    log_joint and total_covers, the bulk ESS per second of sampling, and the true value where known."""
    import arviz as az
    covers = true_covers(truth) if truth is not None else None
    rows = []
    for sampler, idata in idatas.items():
        seconds, _ = _seconds(idata)
        with np.errstate(divide="ignore", invalid="ignore"):  # r_hat of a constant: nan, said by arviz
            summary = az.summary(idata, var_names=["n_covers", *GLOBAL_VARS], kind="all", round_to="none")
        scenes = [str(s) for s in idata.posterior["scene"].values]
        for variable, row in summary.iterrows():
            true = np.nan
            if covers is not None and variable.startswith("n_covers["):
                true = covers[scenes.index(variable[len("n_covers["):-1])]
            elif covers is not None and variable == "total_covers":
                true = covers.sum()
            rows.append({"sampler": sampler, "variable": variable, "mean": row["mean"], "sd": row["sd"],
                         "ess_bulk": row["ess_bulk"], "r_hat": row["r_hat"],
                         "ess_bulk_per_second": row["ess_bulk"] / seconds if seconds > 0 else np.nan,
                         "truth": float(true)})
    return pd.DataFrame(rows)


def sampler_table(idatas: Mapping[str, az.InferenceData], data: sd.SceneData, truth: dict | None,
                  completion: Mapping[str, float | None]) -> pd.DataFrame:
    """One row per sampler: chains and draws, sampling, compile and wall seconds (``compare`` records the wall
    time of the whole fit, e.g. with the twin's conversion of its draws; else sampling + compile), bulk ESS per
    second of sampling and per wall second of log_joint and total_covers, ARI against the true covers and plates recovered on the
    incomplete set (NaN: not known), and the posterior mean fraction of objects left as noise."""
    import arviz as az
    rows = []
    for sampler, idata in idatas.items():
        post = idata.posterior
        seconds, compile_seconds = _seconds(idata)
        row = {"sampler": sampler, "chains": post.sizes["chain"], "draws": post.sizes["draw"],
               "sampling_seconds": seconds, "compile_seconds": compile_seconds,
               "wall_seconds": float(post.attrs.get("wall_seconds", seconds + compile_seconds))}
        for var in ("log_joint", "total_covers"):
            ess = float(az.ess(idata, var_names=[var], method="bulk")[var])
            row[f"ess_per_second_{var}"] = ess / seconds if seconds > 0 else np.nan
            row[f"ess_per_wall_second_{var}"] = ess / row["wall_seconds"] if row["wall_seconds"] > 0 else np.nan
        row["ari"] = mean_ari(post["cover_of"].values, data, truth) if truth is not None else np.nan
        value = completion.get(sampler)
        row["plates_recovered"] = np.nan if value is None else value
        row["noise_fraction"] = float(np.mean(post["cover_of"].values < 0))
        rows.append(row)
    return pd.DataFrame(rows)


def _cell(v) -> str:
    return format_cell(v, digits=3)


def _table(table: pd.DataFrame) -> str:
    return markdown_table(table, digits=3)


def scene_markdown(variables: pd.DataFrame) -> str:
    """The per-scene covers as one wide markdown table: truth, then mean (sd) and ess_bulk / r_hat per sampler;
    beyond ``SUMMARY_ROWS`` scenes only those with the largest R-hat (of any sampler), saying so (every scene is
    in scene_table.csv)."""
    rows = variables[variables["variable"].str.startswith("n_covers[")]
    samplers = list(dict.fromkeys(rows["sampler"]))
    wide, worst = {}, {}
    for r in rows.itertuples(index=False):
        sid = r.variable[len("n_covers["):-1]
        entry = wide.setdefault(sid, {"scene": sid, "truth": _cell(r.truth)})
        entry[f"{r.sampler} mean (sd)"] = f"{r.mean:.2f} ({r.sd:.2f})"
        entry[f"{r.sampler} ess / r_hat"] = f"{_cell(r.ess_bulk)} / {_cell(r.r_hat)}"
        worst[sid] = max(worst.get(sid, -np.inf), r.r_hat if np.isfinite(r.r_hat) else -np.inf)
    cols = ["scene", "truth"] + [f"{s} {c}" for s in samplers for c in ("mean (sd)", "ess / r_hat")]
    shown = list(wide)
    if len(shown) > SUMMARY_ROWS:
        keep = set(sorted(shown, key=lambda sid: -worst[sid])[:SUMMARY_ROWS])
        shown = [sid for sid in shown if sid in keep]
    table = _table(pd.DataFrame([wide[sid] for sid in shown], columns=cols))
    if len(shown) < len(wide):
        table = (f"({len(shown)} of {len(wide)} scenes: those with the largest rank R-hat; every scene is in "
                 f"scene_table.csv)\n\n{table}")
    return table


# --- what the relaxation changed ------------------------------------------------------------------------------

def occupied_covers(idata) -> np.ndarray:
    """Per draw and scene the number of covers that own at least one object, from ``cover_of`` (covers are ranked
    0, 1, ... within a scene, so it is the largest rank + 1), shape (chain, draw, scene). Unlike ``n_covers`` it
    is defined alike for both samplers: the exact sampler's ``n_covers`` also counts empty covers, the twin's
    conversion drops them."""
    cover_of = idata.posterior["cover_of"].values
    scene_of = idata.observed_data["scene_of"].values
    out = np.zeros(cover_of.shape[:2] + (idata.posterior.sizes["scene"],))
    for s in range(out.shape[-1]):
        in_scene = cover_of[..., scene_of == s]
        out[..., s] = in_scene.max(axis=-1, initial=-1) + 1
    return out


def _scene_means(idata) -> dict:
    means = occupied_covers(idata).reshape(-1, idata.posterior.sizes["scene"]).mean(0)
    return dict(zip([str(s) for s in idata.posterior["scene"].values], means))


def _listing(pairs) -> str:
    return ", ".join(f"{sid} ({a:.1f} vs {b:.1f})" for sid, a, b in pairs) or "none"


def relaxation_paragraph(idatas: Mapping[str, az.InferenceData], truth: dict | None, exact: str = "exact",
                         twin: str = "numpyro") -> str:
    """Markdown paragraph from the results: scenes whose posterior mean number of occupied covers
    (``occupied_covers``) differs by more than DIFFERENCE between the twin and the exact sampler (fewer in the
    twin: merged; more: split), and each sampler's merges and splits against the true covers."""
    if exact not in idatas or twin not in idatas:
        return f"(No relaxation paragraph: it needs both the {exact!r} and the {twin!r} runs.)"
    m_exact, m_twin = _scene_means(idatas[exact]), _scene_means(idatas[twin])
    merged = [(s, m_twin[s], m_exact[s]) for s in m_exact if m_twin[s] < m_exact[s] - DIFFERENCE]
    split = [(s, m_twin[s], m_exact[s]) for s in m_exact if m_twin[s] > m_exact[s] + DIFFERENCE]
    mean = {k: float(sum(m.values())) for k, m in ((exact, m_exact), (twin, m_twin))}
    types = {k: idatas[k].posterior["n_types"].values for k in (exact, twin)}
    text = [(f"**What the relaxation changed.** The twin replaces \"each active part emits exactly one object\" by "
             f"a Poisson number of objects per part and truncates the type and part processes (stick-breaking, "
             f"Eq. 2.88, instead of the restaurant). Over {len(m_exact)} scenes it finds {mean[twin]:.1f} covers "
             f"owning objects in total against {mean[exact]:.1f} for the exact sampler, and {types[twin].mean():.1f} "
             f"types (at most {types[twin].max():.0f}) against {types[exact].mean():.1f} (at most "
             f"{types[exact].max():.0f}). Scenes where the twin merges covers (posterior mean number of covers "
             f"owning objects lower by more than {DIFFERENCE}; twin vs exact): {_listing(merged)}. Scenes where it "
             f"splits them (higher by more than {DIFFERENCE}): {_listing(split)}.")]
    if truth is not None:
        true = dict(zip([sc["id"] for sc in truth["scenes"]], true_covers(truth)))
        for name, means in ((exact, m_exact), (twin, m_twin)):
            below = [(s, means[s], true[s]) for s in means if means[s] < true[s] - DIFFERENCE]
            above = [(s, means[s], true[s]) for s in means if means[s] > true[s] + DIFFERENCE]
            text.append(f"Against the {int(sum(true.values()))} true covers, {name} merges in {len(below)} scenes "
                        f"({_listing(below)}; {name} vs truth) and splits in {len(above)} ({_listing(above)}).")
    return " ".join(text)


# --- figures --------------------------------------------------------------------------------------------------

def _float_posterior(idata, var_names):
    # arviz's rank plot fails on an integer variable that is constant; ranks of a float copy are the same
    import arviz as az
    return az.InferenceData(posterior=idata.posterior[list(var_names)].astype(float))


def _counts_as_int(idata, var_names):
    # the counts are stored as floats; as integers arviz's trace plot shows them as histograms, not as KDEs
    import arviz as az
    post = idata.posterior[list(var_names)]
    for var in var_names:
        if var != "log_joint" and np.all(post[var].values == np.round(post[var].values)):
            post[var] = post[var].astype(np.int64)
    return az.InferenceData(posterior=post)


def plot_side_by_side(idatas: Mapping[str, az.InferenceData], var_names, out_dir: Path) -> list[Path]:
    """arviz trace and rank plots of every sampler side by side (one column group per sampler) and a forest plot
    of the covers per scene of all samplers; returns the PNG paths."""
    import arviz as az
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    var_names, names = list(var_names), list(idatas)
    paths = []
    fig, axes = plt.subplots(len(var_names), 2 * len(names), figsize=(5.5 * len(names), 1.9 * len(var_names)),
                             squeeze=False)
    for i, name in enumerate(names):
        az.plot_trace(_counts_as_int(idatas[name], var_names), var_names=var_names, compact=True,
                      axes=axes[:, 2 * i:2 * i + 2])
        axes[0, 2 * i].set_title(f"{name}: {var_names[0]}")
    fig.tight_layout()
    paths.append(out_dir / "scene_trace_side_by_side.png")
    fig.savefig(paths[-1], dpi=80)
    plt.close(fig)

    fig, axes = plt.subplots(len(var_names), len(names), figsize=(4 * len(names), 2.1 * len(var_names)),
                             squeeze=False)
    for i, name in enumerate(names):
        az.plot_rank(_float_posterior(idatas[name], var_names), var_names=var_names, ax=axes[:, i])
        axes[0, i].set_title(f"{name}: {var_names[0]}")
    fig.tight_layout()
    paths.append(out_dir / "scene_rank_side_by_side.png")
    fig.savefig(paths[-1], dpi=80)
    plt.close(fig)

    n_scenes = idatas[names[0]].posterior.sizes["scene"]
    axes = az.plot_forest([_float_posterior(idatas[n], ["n_covers"]) for n in names], model_names=names,
                          var_names=["n_covers"], combined=True, figsize=(6, 1.5 + 0.25 * n_scenes * len(names)))
    np.ravel(axes)[0].set_title("covers per scene: 94% HDI (thick: 50%)")
    fig = np.ravel(axes)[0].figure
    paths.append(out_dir / "scene_forest_covers.png")
    fig.savefig(paths[-1], dpi=80, bbox_inches="tight")
    plt.close(fig)
    return paths


# --- everything together --------------------------------------------------------------------------------------

class Comparison(NamedTuple):
    variables: pd.DataFrame  # variable_table
    samplers: pd.DataFrame  # sampler_table
    markdown: str  # both tables and the relaxation paragraph


def build(idatas: Mapping[str, az.InferenceData], data: sd.SceneData,
          completion: Mapping[str, float | None]) -> Comparison:
    """The comparison of ``idatas`` (sampler -> InferenceData of one run on ``data``); ``completion`` holds each
    sampler's plates recovered on the incomplete set (None: not measured)."""
    truth = default_truth(data)
    variables = variable_table(idatas, truth)
    samplers = sampler_table(idatas, data, truth, completion)
    return Comparison(variables, samplers, markdown(variables, samplers, relaxation_paragraph(idatas, truth),
                                                    truth is not None))


def write(comparison: Comparison, out_dir: Path) -> list[Path]:
    """scene_table.csv (per sampler and variable), scene_samplers.csv (per sampler), scene_table.md."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "scene_table.csv", out_dir / "scene_samplers.csv", out_dir / "scene_table.md"]
    comparison.variables.to_csv(paths[0], index=False)
    comparison.samplers.to_csv(paths[1], index=False)
    paths[2].write_text(comparison.markdown + "\n")
    return paths


def markdown(variables: pd.DataFrame, samplers: pd.DataFrame, paragraph: str, has_truth: bool) -> str:
    """The comparison as markdown: sampler table, global variables, per-scene covers, the relaxation paragraph."""
    glob = variables[~variables["variable"].str.startswith("n_covers[")].drop(columns="truth")
    glob = glob.assign(converged=[convergence(r) for r in glob["r_hat"]])
    note = ("ARI: adjusted Rand index of the covers against the truth of the default training set; plates "
            "recovered: completion of the default incomplete set (n/a: the data are not the default training set, "
            "or the sampler has no completion)." if has_truth else
            "ARI and plates recovered: n/a (the data are not the default training set, whose truth is known).")
    return "\n\n".join(["### Exact sampler vs numpyro twin", convergence_verdict(glob), _table(samplers), note,
                        _table(glob), "Covers per scene:", scene_markdown(variables), paragraph])


RHAT_LIMIT = RHAT_FAIR  # the demo's 'fair' flag (spatialzoo.runner)
EXACT_SWEEPS_TO_AGREE = 900  # measured by scripts/bench_scene.py from the all-noise start (README)


def convergence_verdict(variables: pd.DataFrame) -> str:
    """One line per sampler: whether its chains agree (rank R-hat below RHAT_LIMIT on every global variable of
    ``variable_table``); chains that do not must not be compared, and the line says so in capitals."""
    lines = []
    for sampler, rows in variables.groupby("sampler", sort=False):
        rows = rows[~rows["variable"].str.startswith("n_covers[")]
        bad = {v: r for v, r in zip(rows["variable"], rows["r_hat"]) if not r < RHAT_LIMIT}
        if bad:
            worst = ", ".join(f"{v} {r:.2f}" for v, r in bad.items())
            hint = (f" On the 25 default tables, 4 exact chains of about {EXACT_SWEEPS_TO_AGREE} sweeps each agree "
                    f"(rank R-hat < {RHAT_LIMIT} and bulk ESS >= 100 on log_joint, n_types and total_covers: "
                    "scripts/bench_scene.py, 2-6 minutes on 2 cores)." if sampler == "exact" else "")
            lines.append(f"**{sampler}: NOT CONVERGED** (rank R-hat >= {RHAT_LIMIT}: {worst}); its numbers below "
                         f"describe where its chains happen to be, not the posterior: run longer before comparing.{hint}")
        else:
            lines.append(f"{sampler}: chains agree (rank R-hat < {RHAT_LIMIT} on {', '.join(rows['variable'])}).")
    return "\n\n".join(lines)
