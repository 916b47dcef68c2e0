"""Chapter 4 experiments: the structure of Tables 4.2-4.4 and Figs. 4.9, 4.16, 4.17 on the simulated markets.

``spatialzoo search evaluate`` (``spatialzoo.zoo.search``) calls ``evaluate``; so do ``scripts/evaluate_search.py``,
``scripts/bench_search.py`` and ``notebooks/04_object_search.ipynb``. Figure functions draw on ``ax=`` /
``axes=`` (new axes when None) and return it; ``spatialzoo.figures.save`` writes them.
"""

import dataclasses
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from spatialzoo.data import search as ds
from spatialzoo.figures import axes_or_new, save
from spatialzoo.inference import arviz_bridge
from spatialzoo.inference import search as si
from spatialzoo.models import search as sm

TABLE_PRODUCTS = ("apples", "bread", "yogurt", "cheese-counter", "pizza", "coffee", "flour", "spaghetti",
                  "canned-tomatoes", "ketchup", "chocolate", "chips", "water", "beer", "shampoo")
"""The 15 products of Tables 4.2 and 4.3, in their search order (a fixed choice across the market)."""
HUMANS = {"mean_km": 0.565, "sd_km": 0.110, "ratio": 2.3, "samples": 26}
THESIS_T42 = {"Exploration": 7.9, "Dec. Tree (a-d, pruned)": 4.8, "Dec. Tree (a)": 6.5, "Dec. Tree (a-b)": 5.8,
              "Dec. Tree (a-c)": 6.6, "Dec. Tree (a-d)": 7.0, "MaxEnt (single run)": 1.4,
              "MaxEnt (restarts)": 3.7, "Human participants (thesis)": 2.3, "Optimal path": 1.0}
THESIS_T43 = {"Exploration": 6.2, "Dec. Tree (a-d, pruned)": 5.2, "MaxEnt": 3.3, "Optimal path": 1.0}
THESIS_T44 = {"shortest path": 1.0, "maxent (log.)": 2.36, "maxent (cont.)": 2.41, "maxent (discr.)": 2.43,
              "geom. mean": 2.68, "weight. avg.": 2.73, "geom. mean (mod. 1-3)": 2.90,
              "weight. avg. (mod. 1-3)": 2.94, "model 3": 2.98, "model 2": 3.04, "model 1": 3.81,
              "exploration": 4.57}


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """Repetitions of the evaluation. ``reduced()`` runs in minutes on two cores; ``full()`` uses the thesis'
    1000 repetitions for the stochastic strategies of Tables 4.2-4.3 and every shared product in Table 4.4.

    ``held_out`` adds the strict held-out MaxEnt rows beside the thesis setting (see :class:`Evaluation`)."""

    runs_t42: int
    runs_t43: int
    starts: int
    products_t44: int | None
    explore_reps_t44: int
    multi_k: tuple
    multi_trials: int
    nuts_draws: int
    seed: int = 0
    table_products: int = 15
    held_out: bool = False

    @classmethod
    def reduced(cls, seed=0, held_out=False):
        return cls(runs_t42=20, runs_t43=3, starts=20, products_t44=30, explore_reps_t44=3, multi_k=(1, 2, 3, 5),
                   multi_trials=6, nuts_draws=150, seed=seed, held_out=held_out)

    @classmethod
    def full(cls, seed=0, held_out=False):
        return cls(runs_t42=1000, runs_t43=1000, starts=20, products_t44=None, explore_reps_t44=10,
                   multi_k=(1, 2, 3, 4, 5, 7, 10), multi_trials=30, nuts_draws=500, seed=seed, held_out=held_out)


def choose_table_products(shared, n: int = 15) -> tuple[list[str], str | None]:
    """The products of Tables 4.2-4.3 among the products ``shared`` by every market: the thesis' 15
    (``TABLE_PRODUCTS``, in their order) that are shared, or the first ``n`` shared products (alphabetical) when
    none is; at most ``n``. Returns (products, note), the note (None when all of the thesis' products are there)
    saying which fallback was taken, for the report and stdout."""
    thesis = [p for p in TABLE_PRODUCTS if p in shared]
    if thesis:
        products = thesis[:n]
        missing = [p for p in TABLE_PRODUCTS if p not in shared]
        note = None if not missing else (
            f"Tables 4.2-4.3 use {len(products)} of the thesis' {len(TABLE_PRODUCTS)} products; not in every "
            f"market: {', '.join(missing)}.")
        return products, note
    products = list(shared[:n])
    return products, (f"None of the thesis' {len(TABLE_PRODUCTS)} products of Tables 4.2-4.3 is in every market; "
                      f"the tables fall back to the first {len(products)} shared products (alphabetical): "
                      f"{', '.join(products)}.")


def _strategies_t44(fits):
    out = {f"maxent ({k}.)": si.Fusion("maxent", k, tuple(fits[k].weights)) for k in ("log", "cont", "discr")}
    out.update({"geom. mean": si.Fusion("pool", "log"), "weight. avg.": si.Fusion("pool", "linear"),
                "geom. mean (mod. 1-3)": si.Fusion("pool", "log", models=(0, 1, 2)),
                "weight. avg. (mod. 1-3)": si.Fusion("pool", "linear", models=(0, 1, 2)),
                "model 3": si.Fusion("pool", "log", models=(2,)), "model 2": si.Fusion("pool", "log", models=(1,)),
                "model 1": si.Fusion("pool", "log", models=(0,))})
    return out


class Evaluation:
    """Everything the tables share: the MaxEnt fits, the local models of every held-out market.

    MaxEnt weights, two settings. Thesis setting (``fits``, every row without "held-out"): one fit on the
    leave-one-market-out examples of *all* markets (Sec. 4.2.2.1), so the examples of the market being scored are
    among the training examples (their local models are counted without that market). Strict held-out
    (``held_out_fits[k]``, with ``settings.held_out``; rows "... held-out"): for scoring market k the weights are
    fitted on the leave-one-out examples of the other markets only, whose local models never count market k.
    The local models that score market k are counted on the other markets in both settings."""

    def __init__(self, markets, settings: EvalSettings, progress: bool = True):
        if settings.held_out and len(markets) < 3:
            raise ValueError(f"held_out (--held-out): strict held-out training needs at least three markets (one "
                             f"scored, two for the leave-one-out examples), got {len(markets)}")
        self.markets, self.s, self.progress = markets, settings, progress
        self.cfg = sm.SearchConfig(seed=settings.seed)
        t0 = time.perf_counter()
        self.local = si.leave_one_out_local_models(markets)
        self.ts = si.cached_training_set(markets, self.cfg, self.local)
        self.fits = {k: si.fit_map(self.ts, k, self.cfg.prior_scale) for k in sm.FEATURES}
        self.train_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        self.held_out_fits = ([self._held_out_fit(k) for k in self._bar(range(len(markets)), "held-out MaxEnt")]
                              if settings.held_out else None)
        self.held_out_seconds = time.perf_counter() - t0
        self.shared = si.shared_products(markets)
        self.test = len(markets) - 1
        self.table_products, self.table_products_note = choose_table_products(self.shared, settings.table_products)

    def _held_out_fit(self, k: int) -> dict:
        """The three MaxEnt fits (one per feature kind) on the leave-one-out examples of every market but k."""
        others = [m for j, m in enumerate(self.markets) if j != k]
        ts = si.training_set(others, self.cfg.observed_fraction, self.cfg.n_masks, self.cfg.seed)
        return {kind: si.fit_map(ts, kind, self.cfg.prior_scale) for kind in sm.FEATURES}

    def fusions(self, k: int) -> dict:
        """The fusions of Table 4.4 for scoring market k: the thesis setting, then (with ``held_out``) the strict
        held-out MaxEnt rows, then the pools and single models."""
        thesis = _strategies_t44(self.fits)
        out = {name: f for name, f in thesis.items() if f.method == "maxent"}
        if self.held_out_fits is not None:
            out.update({f"maxent ({kind}., held-out)": si.Fusion("maxent", kind,
                                                                 tuple(self.held_out_fits[k][kind].weights))
                        for kind in sm.FEATURES})
        out.update({name: f for name, f in thesis.items() if f.method != "maxent"})
        return out

    def maxent_search(self, k: int, held_out: bool = False) -> si.BeliefSearch:
        """The log-feature MaxEnt search in market k (thesis setting, or strict held-out)."""
        return si.BeliefSearch(self.markets[k], self.local[k],
                               self.fusions(k)["maxent (log., held-out)" if held_out else "maxent (log.)"])

    def _bar(self, it, desc, total=None):
        return tqdm(it, desc=desc, total=total, disable=not self.progress, leave=False)

    # ---------------------------------------------------------------- Table 4.2
    def table_4_2(self):
        m = self.markets[self.test]
        prods = self.table_products
        rng = np.random.default_rng(self.s.seed)
        start = m.landmarks["entrance"]
        rows = []
        opt, node = 0.0, start
        for p in prods:
            opt += si.optimal_length(m, node, p)
            node = int(m.target_nodes(p)[np.argmin(m.dist[node, m.target_nodes(p)])])
        tree_data = si.tree_training_data([x for k, x in enumerate(self.markets) if k != self.test], prods)

        def sequence(step):
            node, total = start, 0.0
            for p in prods:
                node, length = step(node, p)
                total += length
            return total

        def explore(node, p):
            path, length = si.exploration_search(m, node, p, rng)
            return path[-1], length

        samples = {"Exploration": [sequence(explore) for _ in self._bar(range(self.s.runs_t42), "T4.2 explore")]}
        variants = [("Dec. Tree (a-d, pruned)", "a-d", True)] + [(f"Dec. Tree ({v})", v, False) for v in si.SUBSETS]
        self.tree_policies = {}
        for name, subset, pruned in variants:
            policy = si.fit_tree_policy(tree_data, subset, pruned, seed=self.s.seed)
            self.tree_policies[name] = policy
            search = si.TreeSearch(m, policy, tree_data)

            def tree_step(node, p, search=search):
                path, length = search.search(node, p, rng)
                return path[-1], length
            samples[name] = [sequence(tree_step) for _ in self._bar(range(self.s.runs_t42), f"T4.2 {name}")]
        self.tree_data = tree_data
        for name, values in samples.items():
            rows.append(_row(name, values, opt))
        maxent_rows = []
        for suffix, held_out in (("", False), (", held-out", True)):
            if held_out and self.held_out_fits is None:
                continue
            bs = self.maxent_search(self.test, held_out)
            state, single = None, 0.0
            node = start
            for p in prods:
                res, state = bs.search(node, [p], state=state)
                single += res.length
                node = state.node

            def restart(node, p, bs=bs):
                res, st = bs.search(node, [p])
                return st.node, res.length
            maxent_rows += [_row(f"MaxEnt (single run{suffix})", [single], opt),
                            _row(f"MaxEnt (restarts{suffix})", [sequence(restart)], opt)]
        rows[len(variants) + 1:len(variants) + 1] = maxent_rows
        rows.append({"strategy": "Human participants (thesis)", "mean_km": HUMANS["mean_km"],
                     "sd_km": HUMANS["sd_km"], "ratio": HUMANS["ratio"], "samples": HUMANS["samples"]})
        rows.append(_row("Optimal path", [opt], opt))
        return _with_thesis(pd.DataFrame(rows), THESIS_T42)

    # ---------------------------------------------------------------- Table 4.3
    def table_4_3(self):
        m = self.markets[self.test]
        rng = np.random.default_rng(self.s.seed + 1)
        starts = rng.choice(m.n_nodes, size=min(self.s.starts, m.n_nodes), replace=False)
        self.t43_starts = len(starts)
        prods = self.table_products
        pairs = [(int(s), p) for s in starts for p in prods]
        opt = sum(si.optimal_length(m, s, p) for s, p in pairs)
        tree = si.TreeSearch(m, self.tree_policies["Dec. Tree (a-d, pruned)"], self.tree_data)
        explore = [sum(si.exploration_search(m, s, p, rng)[1] for s, p in pairs)
                   for _ in self._bar(range(self.s.runs_t43), "T4.3 explore")]
        trees = [sum(tree.search(s, p, rng)[1] for s, p in pairs)
                 for _ in self._bar(range(self.s.runs_t43), "T4.3 tree")]
        rows = [_row("Exploration", explore, opt), _row("Dec. Tree (a-d, pruned)", trees, opt)]
        for name, held_out in (("MaxEnt", False), ("MaxEnt (held-out)", True)):
            if held_out and self.held_out_fits is None:
                continue
            bs = self.maxent_search(self.test, held_out)
            rows.append(_row(name, [sum(bs.search(s, [p])[0].length for s, p in self._bar(pairs, f"T4.3 {name}"))],
                             opt))
        rows.append(_row("Optimal path", [opt], opt))
        return _with_thesis(pd.DataFrame(rows), THESIS_T43)

    # ---------------------------------------------------------------- Table 4.4 and Fig. 4.16
    def table_4_4(self, extra_fusions=None):
        rng = np.random.default_rng(self.s.seed + 2)
        prods = self.shared
        if self.s.products_t44 is not None and self.s.products_t44 < len(prods):
            prods = sorted(rng.choice(prods, size=self.s.products_t44, replace=False).tolist())
        self.t44_products = prods
        extra_fusions = extra_fusions or {}
        per_search = {name: [] for name in ["shortest path", *self.fusions(0), *extra_fusions, "exploration"]}
        explore_tot = np.zeros(self.s.explore_reps_t44)
        t0 = time.perf_counter()
        for k, m in enumerate(self.markets):
            start = m.landmarks["entrance"]
            opts = np.array([si.optimal_length(m, start, p) for p in prods])
            per_search["shortest path"] += opts.tolist()
            strategies = {**self.fusions(k), **extra_fusions}
            for name, fusion in self._bar(strategies.items(), f"T4.4 market {m.name}", len(strategies)):
                bs = si.BeliefSearch(m, self.local[k], fusion)
                per_search[name] += [bs.search(start, [p])[0].length for p in prods]
            for r in range(self.s.explore_reps_t44):
                lengths = [si.exploration_search(m, start, p, rng)[1] for p in prods]
                explore_tot[r] += sum(lengths)
                if r == 0:
                    per_search["exploration"] += lengths
        self.t44_seconds = time.perf_counter() - t0
        opt = np.array(per_search["shortest path"])
        totals = {name: float(np.sum(v)) for name, v in per_search.items() if name != "exploration"}
        totals["exploration"] = float(explore_tot.mean())
        best = min(v for k, v in totals.items() if k != "shortest path")
        rows = []
        for name, total in totals.items():
            rows.append({"strategy": name, "path_km": total / 1000, "overhead_to_best": total / best - 1,
                         "ratio": total / opt.sum(),
                         "sd_km": float(explore_tot.std(ddof=1) / 1000) if name == "exploration" and
                         len(explore_tot) > 1 else np.nan})
        self.t44_ratios = {k: np.asarray(v) / np.maximum(opt, 1e-9) for k, v in per_search.items()
                           if k != "shortest path"}
        self.t44_ratios_valid = opt > 0
        return _with_thesis(pd.DataFrame(rows), THESIS_T44)

    def figure_4_16(self, out):
        """Fig. 4.16 written to ``out`` (after ``table_4_4``)."""
        return save(self.plot_4_16(), out, dpi=110)

    def plot_4_16(self, ax=None):
        """Fig. 4.16 on ``ax``: the share of products found within a path-length ratio (after ``table_4_4``)."""
        ax = axes_or_new(ax, figsize=(5, 3.5))
        names = ["maxent (log.)", "maxent (log., held-out)", "geom. mean", "weight. avg.", "exploration"]
        for name in (n for n in names if n in self.t44_ratios):
            r = np.sort(self.t44_ratios[name][self.t44_ratios_valid])
            ax.plot(r, 100 * np.arange(1, len(r) + 1) / len(r), label=name)
        ax.set_xlim(1, 5)
        ax.set_xlabel("search path length [ratio to shortest path]")
        ax.set_ylabel("found products [%]")
        ax.set_title("Fig. 4.16 (simulated): searching for a single product", fontsize=9)
        ax.legend(fontsize=7)
        return ax

    # ---------------------------------------------------------------- Fig. 4.17
    def figure_4_17(self, out):
        """Fig. 4.17 written to ``out``; returns (path, table of the average path length per product)."""
        table = self.multi_product_table()
        return save(plot_multi_product(table), out, dpi=110), table

    def multi_product_table(self):
        """Fig. 4.17's numbers: average path length per product when searching for k products at once."""
        rng = np.random.default_rng(self.s.seed + 3)
        res = {"maxent (log.)": [], "exploration": []}
        for k in self._bar(self.s.multi_k, "Fig 4.17"):
            per = {name: [] for name in res}
            for mi, m in enumerate(self.markets):
                bs = self.maxent_search(mi)
                start = m.landmarks["entrance"]
                for _ in range(self.s.multi_trials):
                    prods = rng.choice(self.shared, size=k, replace=False).tolist()
                    per["maxent (log.)"].append(bs.search(start, prods)[0].length / k)
                    per["exploration"].append(si.exploration_search(m, start, prods, rng)[1] / k)
            for name, values in per.items():
                res[name].append(np.mean(values))
        return pd.DataFrame({"k": list(self.s.multi_k), **res})

    # ---------------------------------------------------------------- Fig. 4.9
    def figure_4_9(self, out, product="shampoo"):
        m = self.markets[self.test]
        product = product if product in m.product_index else self.shared[0]
        return save(plot_example_run(self.maxent_search(self.test), product), out, dpi=110)


def plot_multi_product(table, ax=None):
    """Fig. 4.17 on ``ax`` from ``Evaluation.multi_product_table``."""
    ax = axes_or_new(ax, figsize=(5, 3.5))
    for name in table.columns.drop("k"):
        ax.plot(table["k"], table[name], "o-", label=name)
    ax.set_xlabel("number of products searched for")
    ax.set_ylabel("average path length per product [m]")
    ax.set_title("Fig. 4.17 (simulated): searching for several products", fontsize=9)
    ax.legend(fontsize=7)
    return ax


def plot_example_run(search: si.BeliefSearch, product: str, axes=None, stages=3):
    """Fig. 4.9 style: the belief over shelf wall units and the path so far at several stages of one run from
    the entrance (one axes per stage; at most ``stages``)."""
    result, _ = search.search(search.market.landmarks["entrance"], [product])
    return plot_search_path(search.market, result.path, product, search, axes, stages)


def plot_search_path(market, path, product: str, search: si.BeliefSearch | None = None, axes=None, stages=3):
    """Fig. 4.9 style for any strategy's ``path`` (node ids): the path so far at several stages (one axes per
    stage; at most ``stages``), the shelves coloured by the MaxEnt belief p(x | z) per shelf wall unit (Eq.
    4.11) given what was seen up to that stage when ``search`` is given, else by shelf type; green circles are
    the product's access nodes."""
    cuts = np.unique(np.linspace(0, len(path) - 1, stages).astype(int))
    axes = axes_or_new(axes, len(cuts), figsize=(4.2 * len(cuts), 3.8))
    beliefs, lengths = [], []
    for cut in cuts:
        state = si.SearchState.start(market, path[0])
        for v in path[1:cut + 1]:
            state.move(market, v)
        beliefs.append(None if search is None else search.unit_belief(product, state.observed))
        lengths.append(state.length)
    vmax = None if search is None else max(b.max() for b in beliefs)
    what = "belief per unit" if search is not None else "shelf types"
    for ax, cut, belief, length in zip(np.ravel(axes), cuts, beliefs, lengths):
        ds.plot_market(market, ax=ax, unit_values=belief, path=path[:cut + 1],
                       highlight=market.target_nodes(product), show_graph=False, vmax=vmax,
                       title=f"{product}: step {cut}, {length:.0f} m ({what})")
    return axes


def _row(name, values, opt):
    values = np.asarray(values, dtype=float)
    return {"strategy": name, "mean_km": values.mean() / 1000,
            "sd_km": values.std(ddof=1) / 1000 if len(values) > 1 else np.nan,
            "ratio": values.mean() / opt, "samples": len(values)}


def _with_thesis(df, thesis):
    df["thesis_ratio"] = [thesis.get(name, np.nan) for name in df["strategy"]]
    return df


def _nuts_rows(ev: Evaluation, draws: int, progress: bool):
    """Weight uncertainty: NUTS on the log-feature MaxEnt; search with the posterior mean and a few draws."""
    import arviz as az

    run = si.nuts(ev.ts, "log", ev.cfg.prior_scale, chains=2, draws=draws, warmup=draws, seed=ev.s.seed,
                  progress=progress)
    samples = run.posterior["weights"]
    seconds = run.attrs["sampling_seconds"] + run.attrs["compile_seconds"]
    idata = arviz_bridge.to_inference_data({"weights": samples}, dims={"weights": ["local_model"]},
                                           coords={"local_model": np.array(sm.MODEL_NAMES)})
    summary = az.summary(idata, var_names=["weights"], round_to="none")
    summary.insert(0, "map", ev.fits["log"].weights)
    flat = samples.reshape(-1, samples.shape[-1])
    pick = np.random.default_rng(ev.s.seed).choice(len(flat), size=3, replace=False)
    extra = {"maxent (log., posterior mean)": si.Fusion("maxent", "log", tuple(flat.mean(0)))}
    extra.update({f"maxent (log., posterior draw {i + 1})": si.Fusion("maxent", "log", tuple(flat[j]))
                  for i, j in enumerate(pick)})
    return summary, extra, seconds


def training_note(held_out: bool) -> str:
    """What the MaxEnt rows of the report were trained on (the two settings of :class:`Evaluation`)."""
    thesis = ("Rows without \"held-out\" are the thesis' setting (Sec. 4.2.2.1): the 20 MaxEnt weights are fitted "
              "once on the leave-one-market-out examples of all markets, so the examples of the market being "
              "scored are among the training examples (each example's local models are counted without its own "
              "market).")
    if held_out:
        return thesis + (" Rows marked \"held-out\" are strict: for each scored market the weights are fitted on "
                         "the leave-one-out examples of the other markets only, whose local models never count "
                         "the scored market.")
    return thesis + " `--held-out` adds strict held-out rows (weights fitted without the scored market)."


def headline(tables) -> str:
    """Table 4.4's path-length ratio of the log-feature MaxEnt (thesis setting, and strict held-out when run)
    beside exploration, as one sentence."""
    ratio = tables["table_4_4"].set_index("strategy")["ratio"]
    parts = [f"MaxEnt (log., thesis setting) {ratio['maxent (log.)']:.2f}"]
    if "maxent (log., held-out)" in ratio:
        parts.append(f"MaxEnt (log., strict held-out) {ratio['maxent (log., held-out)']:.2f}")
    parts.append(f"exploration {ratio['exploration']:.2f}")
    return "Table 4.4, path length / shortest path: " + ", ".join(parts) + "."


def evaluate(markets, out, settings: EvalSettings, progress: bool = True, nuts: bool = True) -> dict:
    """Run every table and figure; write CSVs, PNGs and ``tables.md`` in ``out``; return the tables."""
    t_all = time.perf_counter()
    ev = Evaluation(markets, settings, progress)  # refuses bad settings before ``out`` is made
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tables = {"table_4_2": ev.table_4_2(), "table_4_3": ev.table_4_3()}
    extra, nuts_note = {}, ""
    if nuts:
        summary, extra, nuts_seconds = _nuts_rows(ev, settings.nuts_draws, progress)
        summary.to_csv(out / "weights_summary.csv")
        tables["weights_summary"] = summary.reset_index().rename(columns={"index": "local_model"})
        nuts_note = f"NUTS (2 chains x {settings.nuts_draws} draws): {nuts_seconds:.1f} s."
    tables["table_4_4"] = ev.table_4_4(extra)
    figs = [ev.figure_4_16(out / "fig_4_16.png")]
    fig17, multi = ev.figure_4_17(out / "fig_4_17.png")
    tables["fig_4_17"] = multi
    figs += [fig17, ev.figure_4_9(out / "fig_4_9.png"),
             save(ds.plot_markets(markets), out / "markets.png", dpi=110)]
    for name, df in tables.items():
        if name != "weights_summary":
            df.to_csv(out / f"{name}.csv", index=False)
    from spatialzoo.runner import markdown_table
    t_all = time.perf_counter() - t_all
    test = markets[ev.test].name
    md = ["# Chapter 4 evaluation (simulated markets)", "",
          (f"Markets {', '.join(m.name for m in markets)}; test market for Tables 4.2-4.3: {test} (trees and local "
          f"models learned on the others). Settings: {dataclasses.asdict(settings)}."), "",
          (f"MaxEnt training (training set + three RPROP fits): {ev.train_seconds:.1f} s"
           + (f"; strict held-out fits: {ev.held_out_seconds:.1f} s" if settings.held_out else "")
           + f"; Table 4.4 searches: {ev.t44_seconds:.1f} s; whole evaluation: {t_all:.1f} s. {nuts_note}"), "",
          "`thesis_ratio` is the thesis' number for the same row (real markets; not expected to match).", "",
          "## MaxEnt training: thesis setting and strict held-out", "", training_note(settings.held_out), ""]
    if ev.table_products_note:
        md += [f"**Products of Tables 4.2-4.3.** {ev.table_products_note}", ""]
    n_prod = len(ev.table_products)
    md += [f"## Table 4.2: {n_prod} products in a fixed order from the entrance", "",
           markdown_table(tables["table_4_2"]), "",
           "The human-participant row is the thesis' field study and cannot be simulated.", "",
           f"## Table 4.3: {ev.t43_starts} random starts x {n_prod} products", "",
           markdown_table(tables["table_4_3"]), "",
           f"## Table 4.4: {len(ev.t44_products)} shared products x {len(markets)} markets from the entrance", "",
           markdown_table(tables["table_4_4"]), "", headline(tables), ""]
    if nuts:
        md += ["## MaxEnt weights (log features): RPROP MAP beside the NUTS posterior", "",
               markdown_table(tables["weights_summary"][["local_model", "map", "mean", "sd", "ess_bulk",
                                                         "r_hat"]]), ""]
    md += ["## Fig. 4.17: average path length per product", "", markdown_table(multi), ""]
    md += [f"![{p.stem}]({p.name})" for p in figs]
    (out / "tables.md").write_text("\n".join(md) + "\n")
    return tables


# ===================================================================== one search (``spatialzoo search run``)
RUN_STRATEGIES = ("maxent", "tree", "exploration")
PATH_FORMAT = "spatialzoo.search.path/1"


@dataclasses.dataclass(frozen=True)
class SearchRun:
    """One search for ``product`` in ``market`` from ``start``: the visited nodes ``path`` (in order, repeats
    kept), its ``length`` and the ``optimal`` length in metres, the training markets used and, for ``maxent``,
    the fitted log-feature weights and the :class:`BeliefSearch` (for the belief figure)."""

    market: ds.Market
    product: str
    strategy: str
    seed: int
    start: int
    path: list
    length: float
    optimal: float
    training: list
    excluded: list
    weights: np.ndarray | None = None
    search: si.BeliefSearch | None = None

    @property
    def found(self) -> bool:
        return bool(self.path[-1] in set(self.market.target_nodes(self.product).tolist()))

    @property
    def trained_on_product(self) -> list[str]:
        """The training markets that carry the product (none: the local models are uninformative for it)."""
        return [t.name for t in self.training if self.product in t.product_index]

    @property
    def ratio(self) -> float:
        """Path length over the shortest path (1 when the start already is an access node of the product)."""
        return 1.0 if self.optimal == 0 else self.length / self.optimal

    def to_json(self) -> dict:
        """The ``path.json`` record (format ``PATH_FORMAT``)."""
        m = self.market
        out = {"format": PATH_FORMAT, "market": m.name, "product": self.product, "strategy": self.strategy,
               "seed": self.seed, "start": self.start, "visited": [int(v) for v in self.path],
               "visited_xy": [[round(float(x), 3), round(float(y), 3)] for x, y in m.node_xy[self.path]],
               "length_m": round(self.length, 3), "found": self.found, "found_at": int(self.path[-1]),
               "optimal_length_m": round(self.optimal, 3), "ratio": round(self.ratio, 4),
               "training_markets": [t.name for t in self.training],
               "training_markets_with_product": self.trained_on_product,
               "excluded_from_training": self.excluded}
        if self.weights is not None:
            out["maxent_feature"] = "log"
            out["maxent_weights"] = dict(zip(sm.MODEL_NAMES, np.round(self.weights, 5).tolist()))
        return out


def check_run(market, product: str, strategy: str, training) -> tuple[list, list]:
    """Validate one search before any work: the strategy, the product (refused by name when the market does not
    carry it), the training markets the strategy needs. Returns (training markets to use, names of those left
    out because they are the searched market itself)."""
    if strategy not in RUN_STRATEGIES:
        raise ValueError(f"strategy: must be one of {', '.join(RUN_STRATEGIES)}, got {strategy!r}")
    if product not in market.product_index:
        close = [p for p in market.product_names if product.lower() in p.lower() or p.lower() in product.lower()]
        hint = f"; similar: {', '.join(close[:5])}" if close else f"; e.g. {', '.join(market.product_names[:5])}"
        raise ValueError(f"product: {product!r} is not in market {market.name!r} (it carries "
                         f"{len(market.products)} products{hint})")
    if strategy == "exploration":
        return [], []
    same = market.to_json()
    keep = [t for t in training if t.to_json() != same]
    excluded = [t.name for t in training if t.to_json() == same]
    if strategy == "maxent":
        if len(keep) < 2:
            raise ValueError(f"train: MaxEnt's leave-one-market-out training needs at least two training markets "
                             f"other than the searched one, got {len(keep)}")
        if not si.shared_products(keep):
            raise ValueError("train: the training markets share no product, so MaxEnt has no training target")
    if strategy == "tree" and not any(product in t.product_index for t in keep):
        raise ValueError(f"product: {product!r} is in none of the training markets "
                         f"({', '.join(t.name for t in keep) or 'none'}), so no decision tree can be learned for it")
    return keep, excluded


def run_search(market, product: str, strategy: str, training=(), seed: int = 0,
               cfg: sm.SearchConfig | None = None) -> SearchRun:
    """One search for ``product`` from the entrance of ``market`` (never among the ``training`` markets: a
    training market identical to it is left out).

    - ``maxent``: the inference-based strategy (Sec. 4.2.3, utility Eq. 4.12) with the 20 local models (Eqs.
      4.9-4.10) counted on the training markets and log-feature MaxEnt weights (Eq. 4.11) fitted by RPROP on
      their leave-one-market-out examples (``cfg``; its seed is ``seed``); deterministic given the weights;
    - ``tree``: the reactive strategy (Sec. 4.1), the pruned "a-d" decision tree learned on the training markets;
    - ``exploration``: the random exploration baseline of Sec. 4.3 (no training).
    """
    training, excluded = check_run(market, product, strategy, training)
    start = int(market.landmarks["entrance"])
    rng = np.random.default_rng(seed)
    weights = search = None
    if strategy == "maxent":
        cfg = dataclasses.replace(cfg or sm.SearchConfig(), seed=seed, feature="log")
        vocab = sm.vocabulary([*training, market])
        local = sm.fit_local_models([sm.MarketArrays(t, vocab) for t in training])
        ts = si.training_set(training, cfg.observed_fraction, cfg.n_masks, cfg.seed)
        weights = si.fit_map(ts, "log", cfg.prior_scale, steps=cfg.map_steps).weights
        search = si.BeliefSearch(market, local, si.Fusion("maxent", "log", tuple(weights)))
        result, _ = search.search(start, [product])
        path, length = result.path, result.length
    elif strategy == "tree":
        data = si.tree_training_data(training, [product])
        policy = si.fit_tree_policy(data, "a-d", pruned=True, seed=seed)
        path, length = si.TreeSearch(market, policy, data).search(start, product, rng)
    else:
        path, length = si.exploration_search(market, start, product, rng)
    return SearchRun(market, product, strategy, seed, start, [int(v) for v in path], float(length),
                     si.optimal_length(market, start, product), training, excluded, weights, search)


def plot_run(run: SearchRun, axes=None, stages=3):
    """Fig. 4.9 style figure of one :func:`run_search`: the path at ``stages`` stages, with the MaxEnt belief per
    shelf wall unit for the ``maxent`` strategy (shelf types for the others, which keep no belief)."""
    return plot_search_path(run.market, run.path, run.product, run.search, axes, stages)
