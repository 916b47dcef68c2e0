"""Zoo adapter of the Chapter 5 scene model: ``fit scene --sampler exact`` plus the ``parse``, ``complete`` and
``resume`` verbs, and the figures in the style of thesis Figs. 5.5-5.7 and 5.9."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from spatialzoo.data import default_path
from spatialzoo.data import scene as sd
from spatialzoo.data.scene import SceneData
from spatialzoo.experiments import scene_compare as C
from spatialzoo.figures import save
from spatialzoo.inference import arviz_bridge
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_completion as SC
from spatialzoo.inference import scene_twin as T
from spatialzoo.inference.scene_completion import completion, posterior_completion  # noqa: F401 (the zoo API)
from spatialzoo.models import scene as M
from spatialzoo.runner import markdown_table
from spatialzoo.zoo import Report, RunSettings, ZooModel

if TYPE_CHECKING:  # arviz imports matplotlib's pyplot: only where it is used
    import arviz as az

RUN_ATTR = "scene_run"


# --- fit ------------------------------------------------------------------------------------------------------

def _to_idata(res: I.ChainResult | T.TwinResult, data: SceneData, config, first_scene=0, first_object=0):
    d = res.posterior
    # Counts are stored as floats: arviz's rank plot fails on an integer variable that is constant.
    covers = d["n_covers"][..., first_scene:].astype(float)
    posterior = {"n_covers": covers, "total_covers": covers.sum(-1), "n_types": d["n_types"].astype(float),
                 "n_parts": d["n_parts"].astype(float), "log_joint": d["log_joint"],
                 **{v: d[v][..., first_object:] for v in ("cover_of", "part_of", "type_of")}}
    # the twin: NUTS statistics as az.from_numpyro names them, lp its own density; the exact sampler: lp its log
    # joint and per move the proposals and acceptances
    stats = dict(res.sample_stats)
    scenes = data.scenes[first_scene:]
    xy = np.concatenate([s.xy for s in scenes]) if scenes else np.zeros((0, 2))
    observed = {"x": xy[:, 0], "y": xy[:, 1],
                "label": np.concatenate([s.labels for s in scenes]) if scenes else np.zeros(0, np.int64),
                "scene_of": np.concatenate([np.full(s.n_objects, i) for i, s in enumerate(scenes)])
                if scenes else np.zeros(0, np.int64)}
    run = {"data": data.to_json(), "config": M.config_dict(config), "first_scene": first_scene,
           "states": [I.structure_of(s) for s in res.last_state]}
    attrs = {**res.attrs, RUN_ATTR: json.dumps(run), "labels": json.dumps(list(data.labels))}
    dims = {"n_covers": ["scene"], **{v: ["object"] for v in ("cover_of", "part_of", "type_of", "x", "y", "label",
                                                               "scene_of")}}
    coords = {"scene": [s.id for s in scenes], "object": np.arange(len(xy))}
    return arviz_bridge.to_inference_data(posterior, sample_stats=stats, observed_data=observed, dims=dims,
                                          coords=coords, attrs=attrs)


def fit(sampler: str, data: SceneData, config: M.SceneConfig, settings: RunSettings) -> az.InferenceData:
    if sampler not in MODEL.samplers:
        raise ValueError(f"sampler: scene has samplers {', '.join(MODEL.samplers)}, not {sampler!r}")
    if sampler == "numpyro":
        res = T.run_twin(data, config, settings.chains, settings.draws, settings.warmup, settings.seed,
                         settings.progress)
        return _to_idata(res, data, config)
    problem = I.make_problem(data, config)
    res = I.run_chains(problem, settings.chains, settings.draws, settings.warmup, settings.seed, settings.progress,
                       workers=settings.workers)
    return _to_idata(res, data, config)


def run_of(idata: az.InferenceData) -> dict:
    """The data, config and final chain states a fit or parse stored in its InferenceData."""
    if RUN_ATTR not in idata.posterior.attrs:
        raise ValueError("train: the run folder's exact.nc was not written by `spatialzoo fit scene`")
    return json.loads(idata.posterior.attrs[RUN_ATTR])


def _structure(raw):
    return [[{**inst, "parts": {int(k): int(i) for k, i in inst["parts"].items()}} for inst in sc] for sc in raw]


def parse(train_idata: az.InferenceData, new: SceneData, draws: int, warmup: int, seed: int,
          progress: bool = True, workers: int | None = None, complete: bool = False):
    """Parse new scenes with the learned types: every chain's final training state is held fixed and only the
    new scenes are sampled (``workers``: see ``inference.scene.run_chains``). With ``complete``, the
    ``completion`` entries of every kept draw are kept too, for ``posterior_completion``. Returns (InferenceData
    over the new scenes, combined problem, ChainResult)."""
    run = run_of(train_idata)
    train = sd.validate(run["data"])
    if tuple(train.labels) != tuple(new.labels):
        raise ValueError(f"labels: the new scenes' labels {list(new.labels)} differ from the training labels "
                         f"{list(train.labels)}")
    config = M.load_config(run["config"])
    combined = SceneData(train.labels, train.scenes + new.scenes)
    n_train = len(train.scenes)
    problem = I.make_problem(combined, config, movable=range(n_train, len(combined.scenes)))
    inits = [I.state_from_structure(problem, _structure(st) + [[] for _ in new.scenes]) for st in run["states"]]
    keep = functools.partial(SC.draw_completion, first_scene=n_train) if complete else None
    res = I.run_chains(problem, len(inits), draws, warmup, seed, progress, init_states=inits, workers=workers,
                       keep=keep)
    idata = _to_idata(res, combined, config, first_scene=n_train, first_object=train.n_objects)
    return idata, problem, res


# --- figures --------------------------------------------------------------------------------------------------

def _ellipse(ax, mean, cov, **kw):
    from matplotlib.patches import Ellipse

    vals, vecs = np.linalg.eigh(np.asarray(cov))
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * 2 * np.sqrt(np.maximum(vals[::-1], 0))
    ax.add_patch(Ellipse(mean, w, h, angle=angle, fill=False, **kw))


def plot_scenes(problem: I.Problem, state: I.State, scenes, title: str = "", completions=None, axes=None):
    """Fig. 5.5 / 5.6 style: objects, covers coloured by type, lines from objects to the instance pose coloured
    by part; optional predicted missing objects (p_missing >= 0.5) as 2-sigma ellipses. One of ``axes`` (new
    ones, three to a row, when None) per scene; returns them."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    scenes = list(scenes)
    ncol = min(3, len(scenes))
    nrow = max(1, math.ceil(len(scenes) / ncol))
    if axes is None:
        _, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.0 * nrow), squeeze=False)
    axes = np.asarray(axes, dtype=object).reshape(-1)
    type_ids = sorted(state.types, key=lambda t: -state.types[t].n_instances)
    tcol = {t: plt.cm.tab10(i % 10) for i, t in enumerate(type_ids)}
    labels = problem.data.labels
    for ax, s in zip(axes.flat, scenes):
        sc = problem.data.scenes[s]
        ax.add_patch(Rectangle((-sc.width / 2, -sc.depth / 2), sc.width, sc.depth, fill=False, color="0.5"))
        for inst in state.scenes[s].instances:
            c = tcol[inst.type]
            ax.plot(*inst.pose[:2], marker="o", ms=9, color=c, alpha=0.8)
            ax.arrow(inst.pose[0], inst.pose[1], 0.06 * -math.sin(inst.pose[2]), 0.06 * math.cos(inst.pose[2]),
                     head_width=0.02, color=c)
            for k, i in inst.parts:
                ax.plot([inst.pose[0], sc.xy[i, 0]], [inst.pose[1], sc.xy[i, 1]],
                        color=plt.cm.Set2(k % 8), lw=1.5)
        ax.scatter(sc.xy[:, 0], sc.xy[:, 1], s=14, c="k", zorder=3)
        for (x, y), lab in zip(sc.xy, sc.labels):
            ax.annotate(labels[lab], (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
        for e in completions or []:
            if e["scene"] == sc.id and e["p_missing"] >= 0.5:
                best = max(e["label_probabilities"], key=e["label_probabilities"].get)
                _ellipse(ax, e["mean"], e["cov"], color="red", lw=1)
                ax.annotate(f"{best}?", e["mean"], color="red", fontsize=7)
        ax.set_aspect("equal")
        ax.set_xlim(-sc.width / 2 - 0.05, sc.width / 2 + 0.05)
        ax.set_ylim(-sc.depth / 2 - 0.05, sc.depth / 2 + 0.05)
        ax.set_title(sc.id, fontsize=8)
    for ax in axes.flat[len(scenes):]:
        ax.axis("off")
    if title:
        axes[0].figure.suptitle(title)
    return axes


def plot_types(problem: I.Problem, state: I.State, max_types: int = 3, axes=None):
    """Fig. 5.7 style: each big type's parts as predictive 2-sigma ellipses in the cover frame, with activation
    probability and most likely label; one of ``axes`` (new ones when None) per type; returns them."""
    import matplotlib.pyplot as plt

    cfg = problem.config
    types = sorted(state.types, key=lambda t: -state.types[t].n_instances)[:max_types]
    if axes is None:
        _, axes = plt.subplots(1, max(1, len(types)), figsize=(4.2 * max(1, len(types)), 4), squeeze=False)
    axes = np.asarray(axes, dtype=object).reshape(-1)
    for ax, t in zip(axes.flat, types):
        ts = state.types[t]
        for k, part in ts.parts.items():
            _, mu, scale = M.part_predictive(cfg, part.n, part.sx, part.sxx)
            _ellipse(ax, mu, scale, color=plt.cm.Set2(k % 8), lw=2)
            p_act = part.n / (ts.n_instances + cfg.c_p)
            probs = (part.counts + cfg.label_beta) / (part.n + len(problem.data.labels) * cfg.label_beta)
            lab = int(np.argmax(probs))
            ax.annotate(f"{p_act:.2f} act.\n{probs[lab]:.2f} {problem.data.labels[lab]}", mu, fontsize=7)
        ax.set_aspect("equal")
        ax.set_xlim(-0.35, 0.35)
        ax.set_ylim(-0.35, 0.35)
        ax.set_xlabel("[m]")
        ax.set_title(f"type {t}: {ts.n_instances} instances, {len(ts.parts)} parts", fontsize=9)
    return axes


def plot_traces(idata: az.InferenceData, axes=None):
    """Fig. 5.9 style: log joint, total parts and types per chain over the kept sweeps, on three ``axes`` (new
    ones when None); returns them."""
    import matplotlib.pyplot as plt

    if axes is None:
        _, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for ax, var in zip(axes, ("log_joint", "n_parts", "n_types")):
        vals = idata.posterior[var].values
        for c in range(vals.shape[0]):
            ax.plot(vals[c], lw=1)
        ax.set_ylabel(var)
    axes[-1].set_xlabel("sweep (after warm-up)")
    return axes


def _best_state(idata):
    run = run_of(idata)
    data = sd.validate(run["data"])
    config = M.load_config(run["config"])
    problem = I.make_problem(data, config)
    states = [I.state_from_structure(problem, _structure(st)) for st in run["states"]]
    best = max(range(len(states)), key=lambda c: states[c].log_joint)
    return problem, states[best], run["first_scene"]


def _exact_figures(idata, out_dir: Path) -> list[Path]:
    problem, state, first = _best_state(idata)
    shown = list(range(first, min(first + 6, len(problem.data.scenes))))
    return [save(plot_scenes(problem, state, shown, "parsed scenes (best chain)"), out_dir / "scene_parses.png"),
            save(plot_types(problem, state), out_dir / "scene_types.png"),
            save(plot_traces(idata), out_dir / "scene_traces.png")]


def _exact_text(idata) -> str:
    post = idata.posterior
    types = post["n_types"].values.ravel()
    values, counts = np.unique(types, return_counts=True)
    head = (f"Scene model: posterior mode of the number of cover types {int(values[np.argmax(counts)])} "
            f"(P = {counts.max() / counts.sum():.2f}); mean covers per scene "
            f"{float(post['n_covers'].values.mean()):.2f}; mean parts {float(post['n_parts'].values.mean()):.1f}.")
    rows = []
    for move in I.MOVES:
        p = int(idata.sample_stats[f"proposed_{move}"].values.sum())
        a = int(idata.sample_stats[f"accepted_{move}"].values.sum())
        rows.append({"move": move, "proposed": p, "accepted": a, "rate": a / p if p else float("nan")})
    return f"{head}\n\n{markdown_table(pd.DataFrame(rows), digits=3)}"


def report(idatas, data, config, out_dir: Path, quick: bool = False) -> Report:
    """The exact run's figures (Figs. 5.5, 5.7, 5.9 style) and its types, covers, parts and move acceptance;
    given the run's data, also the comparison of all samplers (``scene_compare``, with completion where the
    truth is known), computed once: side-by-side arviz trace and rank plots, a forest of the covers per scene,
    the tables as CSV and markdown (written to ``out_dir``), and its markdown leading the text. ``quick`` (the
    demo) leaves out the twin's completion, a second HMCGibbs fit (``_completion_scores``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures, text = _exact_figures(idatas["exact"], out_dir), _exact_text(idatas["exact"])
    if data is not None:
        scores = _completion_scores(idatas, data, config, samplers=("exact",) if quick else ("exact", "numpyro"))
        result = C.build(idatas, data, scores)
        figures += C.plot_side_by_side(idatas, C.GLOBAL_VARS, out_dir)
        C.write(result, out_dir)
        skipped = ("\n\nThe twin's plates recovered is not scored here (the demo leaves out its second fit on "
                   "the training and incomplete scenes); `spatialzoo compare scene` scores it."
                   if quick and "numpyro" in idatas and C.default_truth(data) is not None else "")
        text = f"{result.markdown}{skipped}\n\n### Exact sampler: moves\n\n{text}"
    return Report(figures, text)


# --- the comparison of the samplers ----------------------------------------------------------------------------

COMPLETION_SEED = 1


def _completion_scores(idatas, data: SceneData, config, samplers=("exact", "numpyro")) -> dict:
    """Plates recovered (``scene_compare.plates_recovered``) on the default incomplete set per sampler in
    ``samplers`` ("exact", "numpyro"; the others None), when the run's data are the default training set (else
    None): the exact sampler parses the incomplete scenes with each chain's learned types held fixed, for twice
    the run's number of draws, and averages completion over the second half (``posterior_completion``); the twin
    runs ``complete_twin`` with the run's chains for as many sweeps and
    completes from each chain's final draw (it converts every kept draw to an exact structure, which costs time,
    so one draw is kept)."""
    if C.default_truth(data) is None:
        return {name: None for name in idatas}
    new = sd.load(default_path("scene_incomplete.json"))
    truth = sd.load_truth(default_path("scene_incomplete.json"))
    scores = {}
    for name, idata in idatas.items():
        draws = idata.posterior.sizes["draw"]
        if name not in samplers:
            scores[name] = None
            continue
        if name == "exact":
            _, _, res = parse(idata, new, draws, draws, COMPLETION_SEED, progress=False, complete=True)
            entries = posterior_completion(res)
        else:
            _, entries = T.complete_twin(data, new, config, idata.posterior.sizes["chain"], 1, 2 * draws - 1,
                                         COMPLETION_SEED, progress=False)
        scores[name] = C.plates_recovered(entries, truth)
    return scores


# --- the parse and complete verbs ------------------------------------------------------------------------------

def _load_train(run_dir) -> az.InferenceData:
    import arviz as az
    path = Path(run_dir) / "exact.nc"
    if not path.exists():
        raise ValueError(f"train: {str(path)!r} not found (run `spatialzoo fit scene --sampler exact --out DIR`)")
    return az.from_netcdf(str(path))


def _check_run_args(args) -> None:
    if args.draws < 1 or args.warmup < 0 or args.seed < 0:
        raise ValueError("draws must be >= 1, warmup and seed >= 0")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"workers must be a positive integer, got {args.workers!r}")


def _parse_args(args):
    _check_run_args(args)
    new = sd.load(args.data)
    train = _load_train(args.train)
    return train, new


def _cmd_parse(args, models) -> int:
    train, new = _parse_args(args)
    idata, _, _ = parse(train, new, args.draws, args.warmup, args.seed, args.progress, args.workers)
    out = Path(args.out)
    arviz_bridge.save(idata, out / "exact.nc")
    report({"exact": idata}, None, None, out)
    print(f"parsed {len(new.scenes)} scenes; wrote {out / 'exact.nc'} and figures in {out}")
    return 0


def _cmd_complete(args, models) -> int:
    train, new = _parse_args(args)
    idata, problem, res = parse(train, new, args.draws, args.warmup, args.seed, args.progress, args.workers,
                                complete=True)
    first = len(problem.data.scenes) - len(new.scenes)
    entries = posterior_completion(res)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    arviz_bridge.save(idata, out / "exact.nc")
    (out / "completion.json").write_text(json.dumps({"about": SC.ABOUT, "entries": entries}, indent=1))
    best = max(range(len(res.final_states)), key=lambda c: res.final_states[c].log_joint)
    shown = list(range(first, min(first + 6, len(problem.data.scenes))))
    save(plot_scenes(problem, res.final_states[best], shown,
                     "completed scenes (best chain; red: predicted missing objects)",
                     [e for e in entries if e["chain"] == best]), out / "scene_completion.png")
    likely = sum(e["p_missing"] >= 0.5 for e in entries)
    print(f"wrote {out / 'completion.json'} ({len(entries)} predicted missing objects over {len(res.kept)} chains, "
          f"{likely} with p_missing >= 0.5) and {out / 'scene_completion.png'}\n{SC.ABOUT}")
    return 0


def resume(idata: az.InferenceData, draws: int, warmup: int, seed: int, progress: bool = True,
           workers: int | None = None):
    """Continue the chains of a fit (or parse) from their saved final states, on the same data; the scenes a
    parse held fixed stay fixed."""
    run = run_of(idata)
    data = sd.validate(run["data"])
    config = M.load_config(run["config"])
    first = run["first_scene"]
    problem = I.make_problem(data, config, movable=range(first, len(data.scenes)))
    inits = [I.state_from_structure(problem, _structure(st)) for st in run["states"]]
    res = I.run_chains(problem, len(inits), draws, warmup, seed, progress, init_states=inits, workers=workers)
    n_first = sum(sc.n_objects for sc in data.scenes[:first])
    return _to_idata(res, data, config, first_scene=first, first_object=n_first)


def _cmd_resume(args, models) -> int:
    _check_run_args(args)
    idata = resume(_load_train(args.train), args.draws, args.warmup, args.seed, args.progress, args.workers)
    out = Path(args.out)
    arviz_bridge.save(idata, out / "exact.nc")
    print(f"resumed {idata.posterior.sizes['chain']} chains for {args.draws} draws; wrote {out / 'exact.nc'}")
    return 0


def add_commands(subparsers) -> None:
    verbs = (("parse", _cmd_parse, "parse new scenes with the types learned by a fit"),
             ("complete", _cmd_complete, "predict the missing objects of partial scenes"),
             ("resume", _cmd_resume, "continue the chains of a fit or parse from their saved states"))
    for name, func, helptext in verbs:
        p = subparsers.add_parser(name, help=f"scene: {helptext}")
        p.add_argument("model", choices=["scene"])
        p.add_argument("--train", required=True, help="output folder of `spatialzoo fit scene` (or parse)")
        if name != "resume":
            p.add_argument("--data", required=True, help="scene file (JSON)")
        p.add_argument("--out", required=True, type=Path)
        p.add_argument("--draws", type=int, default=100)
        p.add_argument("--warmup", type=int, default=50)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--workers", type=int, default=None,
                       help="processes running the chains (default: one per chain, at most one per core)")
        p.add_argument("--no-progress", dest="progress", action="store_false")
        p.set_defaults(func=func)


MODEL = ZooModel(
    name="scene",
    summary="Ch. 5 hierarchical nonparametric scene model (covers, types, parts), exact MH",
    samplers=("exact", "numpyro"),
    load_data=sd.load,
    load_config=M.load_config,
    fit=fit,
    compare_vars=("log_joint", "n_types", "n_parts", "total_covers"),
    demo_settings={"exact": RunSettings(chains=4, draws=40, warmup=40, seed=0, progress=False),
                   "numpyro": RunSettings(chains=4, draws=12, warmup=20, seed=0, progress=False)},
    demo_first=True,
    report=report,
    add_commands=add_commands,
)
