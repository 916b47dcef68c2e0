"""Zoo adapter for Chapter 4 (object search in supermarkets) and the ``spatialzoo search evaluate`` verb.

Model ``search``: the MaxEnt fusion weights lambda of Eq. (4.11) over the 20 local naive-Bayes models, trained on
the leave-one-market-out examples of Sec. 4.2.2.1 (four shipped markets by default). Samplers:

- ``map``: the MAP by optax RPROP on the numpyro model, with draws from its Laplace approximation N(MAP, H^-1)
  (the thesis fits the MAP only; the Laplace draws let arviz put it beside NUTS);
- ``numpyro``: NUTS on the same numpyro model.

Config keys (all optional): feature ("log", "cont" or "discr"), prior_scale (> 0, the Normal prior's sd),
observed_fraction ([low, high], fraction of the held-out market's shelves seen), n_masks (examples per market and
product), seed, map_steps.

``spatialzoo search evaluate --out DIR`` reproduces the structure of Tables 4.2-4.4 and Figs. 4.9, 4.16, 4.17 on
the simulated markets in a reduced setting (``--full`` for the thesis' repetitions; ``--held-out`` adds strict
held-out MaxEnt rows beside the thesis setting). ``spatialzoo search run --market M.json --product NAME
--strategy {maxent,tree,exploration} [--train PATH ...] --seed S --out DIR`` runs one search from the entrance
and writes ``DIR/path.json`` (format ``spatialzoo.search.path/1``: visited nodes, length in m, found, optimal
length, ratio) and ``DIR/path.png`` (Fig. 4.9 style). The experiments live in ``spatialzoo.experiments.search``,
the config in ``models.search``, the samplers (``sample_map``, ``nuts``) in ``inference.search``; this module
holds dispatch, fit and the report (figures and text).
"""

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from spatialzoo.data import search as ds
from spatialzoo.experiments import search as experiments
from spatialzoo.figures import axes_or_new, save
from spatialzoo.inference import search as si
from spatialzoo.models import search as sm
from spatialzoo.models.search import SearchConfig, load_config
from spatialzoo.zoo import RunSettings, ZooModel, report_of


# ===================================================================== data
def load_data(path: str | None):
    markets = ds.load_markets(path)
    if len(markets) < 2:
        raise ValueError("data: leave-one-market-out training needs at least two markets")
    if not si.shared_products(markets):
        raise ValueError("data: the markets share no product, so there is no training target")
    return markets


def feature_names(kind: str) -> list[str]:
    if kind == "discr":
        return [f"{n} [bin {b + 1}]" for n in sm.MODEL_NAMES for b in range(sm.N_BINS)]
    return list(sm.MODEL_NAMES)


# ===================================================================== fit
def fit(sampler: str, markets, cfg: SearchConfig, settings: RunSettings):
    if sampler not in MODEL.samplers:
        raise ValueError(f"sampler: search has samplers {', '.join(MODEL.samplers)}, not {sampler!r}")
    ts = si.cached_training_set(markets, cfg)
    ex, loc, w = ts.observations()
    if sampler == "map":
        result = si.sample_map(ts, cfg.feature, cfg.prior_scale, settings.chains, settings.draws, settings.seed,
                               steps=cfg.map_steps)
    else:
        result = si.nuts(ts, cfg.feature, cfg.prior_scale, settings.chains, settings.draws, settings.warmup,
                         settings.seed, settings.progress)
    return result.to_inference_data(
        observed_data={"location": loc, "example": ex, "share": w},
        dims={"weights": ["local_model"], "location": ["observation"], "example": ["observation"],
              "share": ["observation"]},
        coords={"local_model": np.array(feature_names(cfg.feature))},
        attrs={"feature": cfg.feature, "prior_scale": float(cfg.prior_scale), "n_examples": len(ts)})


# ===================================================================== the model's own figure and notes
def plot_weights(idatas, names, feature: str, ax=None):
    """The MaxEnt weights per sampler (mean +- 2 sd) on ``ax``."""
    ax = axes_or_new(ax, figsize=(7, 0.25 * len(names) + 1))
    y = np.arange(len(names))
    for k, (sampler, idata) in enumerate(idatas.items()):
        d = idata.posterior["weights"].values.reshape(-1, len(names))
        ax.errorbar(d.mean(0), y + 0.2 * k, xerr=2 * d.std(0), fmt="o", ms=3, label=sampler, capsize=2)
    ax.set_yticks(y, names, fontsize=6)
    ax.axvline(0, color="k", lw=0.5)
    ax.set_xlabel("MaxEnt weight lambda (mean +- 2 sd)")
    ax.set_title(f"MaxEnt weights, {feature} features")
    ax.legend(fontsize=7)
    return ax


def plot(idatas, markets, cfg, out_dir) -> list[Path]:
    out_dir = Path(out_dir)
    paths = [save(ds.plot_markets(markets), out_dir / "markets.png", dpi=110)]
    ax = plot_weights(idatas, feature_names(cfg.feature), cfg.feature)
    return paths + [save(ax, out_dir / "weights.png")]


def describe(idatas, markets, cfg) -> str:
    ts = si.cached_training_set(markets, cfg)
    lines = [(f"MaxEnt fusion of the 20 local models ({cfg.feature} features) trained on {len(ts)} leave-one-out "
             f"examples from {len(markets)} markets; Normal(0, {cfg.prior_scale}) prior on the weights."), ""]
    if "map" in idatas:
        w = idatas["map"].posterior["weights"].values.reshape(-1, ts.features(cfg.feature).shape[-1]).mean(0)
        emp, mod = sm.feature_expectations(jnp.asarray(w), jnp.asarray(ts.features(cfg.feature)),
                                           jnp.asarray(ts.mask), jnp.asarray(ts.target))
        lines += [(f"Largest gap between empirical and model feature expectations at the Laplace mean "
                  f"(Eq. 2.52, shrunk by the prior): {float(jnp.max(jnp.abs(emp - mod))):.3g}."), ""]
    if len(idatas) == 2:
        a, b = (idatas[k].posterior["weights"].values.reshape(-1, len(feature_names(cfg.feature)))
                for k in idatas)
        lines += [(f"Largest difference of posterior means between the samplers: "
                  f"{np.max(np.abs(a.mean(0) - b.mean(0))):.3g} (posterior sd up to {b.std(0).max():.3g})."), ""]
    return "\n".join(lines)


# ===================================================================== chapter verb
def _cmd_evaluate(args, models) -> int:
    if args.seed < 0:
        raise ValueError(f"seed: must be a non-negative integer, got {args.seed}")
    markets = load_data(args.data)
    make = experiments.EvalSettings.full if args.full else experiments.EvalSettings.reduced
    settings = make(args.seed, held_out=args.held_out)
    _, note = experiments.choose_table_products(si.shared_products(markets), settings.table_products)
    if note:
        print(f"note: {note}")
    tables = experiments.evaluate(markets, args.out, settings, progress=args.progress, nuts=args.nuts)
    for name in ("table_4_2", "table_4_3", "table_4_4"):
        print(f"== {name}")
        print(tables[name].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(experiments.headline(tables))
    print(experiments.training_note(args.held_out))
    print(f"wrote {Path(args.out) / 'tables.md'} with figures")
    return 0


def _cmd_run(args, models) -> int:
    """``search run``: every input validated (the market, the product, the training markets) before DIR is
    made; then one search, ``DIR/path.json`` and ``DIR/path.png``."""
    if args.seed < 0:
        raise ValueError(f"seed: must be a non-negative integer, got {args.seed}")
    market = ds.load_market(args.market)
    if args.strategy == "exploration":
        if args.train:
            print("note: --train is not used by the exploration strategy")
        training = []
    else:
        training = [m for path in (args.train or [None]) for m in ds.load_markets(path)]
    run = experiments.run_search(market, args.product, args.strategy, training, args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {**run.to_json(), "market_file": str(args.market),
              "training_files": [str(p) for p in args.train or ["(the shipped markets)"]] if training else []}
    (out / "path.json").write_text(json.dumps(record, indent=1) + "\n")
    fig = save(experiments.plot_run(run), out / "path.png", dpi=110)
    if run.excluded:
        print(f"note: training market(s) {', '.join(run.excluded)} are the searched market and were left out")
    if args.strategy == "maxent" and not run.trained_on_product:
        print(f"note: no training market carries {args.product!r}; its local models are uninformative (Eq. 4.10) "
              "and the MaxEnt belief is the same for every candidate unit")
    print(f"{args.strategy}: {'found' if run.found else 'did not find'} {args.product!r} in market "
          f"{market.name!r} after {run.length:.1f} m (shortest path {run.optimal:.1f} m, ratio {run.ratio:.2f}, "
          f"{len(run.path)} nodes)")
    print(f"wrote {out / 'path.json'} and {fig}")
    return 0


def add_commands(subparsers) -> None:
    parser = subparsers.add_parser("search", help="Chapter 4: object search in supermarkets")
    sub = parser.add_subparsers(dest="search_command", required=True)
    ev = sub.add_parser("evaluate", help="Tables 4.2-4.4 and Figs. 4.9, 4.16, 4.17 on the simulated markets")
    ev.add_argument("--out", required=True, type=Path, help="output folder")
    ev.add_argument("--data", default=None, help="market JSON file or folder; default: the four shipped markets")
    ev.add_argument("--full", action="store_true", help="the thesis' repetitions (slow) instead of the reduced")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--no-nuts", dest="nuts", action="store_false", help="skip the NUTS weight posterior")
    ev.add_argument("--held-out", dest="held_out", action="store_true",
                    help="add strict held-out MaxEnt rows (weights fitted without the scored market) beside the "
                         "thesis setting (weights fitted on examples of every market, the scored one included)")
    ev.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
    ev.set_defaults(func=_cmd_evaluate)
    run = sub.add_parser("run", help="one search for a product in a market: DIR/path.json and a Fig. 4.9 figure")
    run.add_argument("--market", required=True, help="market JSON file (format spatialzoo.search.market/1)")
    run.add_argument("--product", required=True, help="the product to find (a product name of the market)")
    run.add_argument("--strategy", choices=experiments.RUN_STRATEGIES, default="maxent",
                     help="maxent: inference-based (Sec. 4.2, default); tree: reactive decision tree (Sec. 4.1); "
                          "exploration: random exploration baseline")
    run.add_argument("--train", nargs="+", default=None, metavar="FOLDER_OR_FILE",
                     help="training markets (folders or JSON files) for maxent and tree; default: the four "
                          "shipped markets; a training market identical to --market is left out")
    run.add_argument("--seed", type=int, default=0, help="seed of the MaxEnt training masks and of tree and "
                                                         "exploration's random choices")
    run.add_argument("--out", required=True, type=Path, help="output folder")
    run.set_defaults(func=_cmd_run)


MODEL = ZooModel(
    name="search",
    summary="Ch. 4 MaxEnt fusion weights of 20 naive-Bayes co-occurrence models (supermarket search)",
    samplers=("map", "numpyro"),
    load_data=load_data,
    load_config=load_config,
    fit=fit,
    compare_vars=("weights",),
    demo_settings=RunSettings(chains=2, draws=200, warmup=200, seed=0, progress=False),
    report=report_of(plot, describe),
    add_commands=add_commands,
)
