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
    1000 repetitions for the stochastic strategies of Tables 4.2-4.3 and every shared product in Table 4.4."""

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

    @classmethod
    def reduced(cls, seed=0):
        return cls(runs_t42=20, runs_t43=3, starts=20, products_t44=30, explore_reps_t44=3, multi_k=(1, 2, 3, 5),
                   multi_trials=6, nuts_draws=150, seed=seed)

    @classmethod
    def full(cls, seed=0):
        return cls(runs_t42=1000, runs_t43=1000, starts=20, products_t44=None, explore_reps_t44=10,
                   multi_k=(1, 2, 3, 4, 5, 7, 10), multi_trials=30, nuts_draws=500, seed=seed)


def _strategies_t44(fits):
    out = {f"maxent ({k}.)": si.Fusion("maxent", k, tuple(fits[k].weights)) for k in ("log", "cont", "discr")}
    out.update({"geom. mean": si.Fusion("pool", "log"), "weight. avg.": si.Fusion("pool", "linear"),
                "geom. mean (mod. 1-3)": si.Fusion("pool", "log", models=(0, 1, 2)),
                "weight. avg. (mod. 1-3)": si.Fusion("pool", "linear", models=(0, 1, 2)),
                "model 3": si.Fusion("pool", "log", models=(2,)), "model 2": si.Fusion("pool", "log", models=(1,)),
                "model 1": si.Fusion("pool", "log", models=(0,))})
    return out


class Evaluation:
    """Everything the tables share: the MaxEnt fits, the local models of every held-out market."""

    def __init__(self, markets, settings: EvalSettings, progress: bool = True):
        self.markets, self.s, self.progress = markets, settings, progress
        self.cfg = sm.SearchConfig(seed=settings.seed)
        t0 = time.perf_counter()
        self.local = si.leave_one_out_local_models(markets)
        self.ts = si.cached_training_set(markets, self.cfg, self.local)
        self.fits = {k: si.fit_map(self.ts, k, self.cfg.prior_scale) for k in sm.FEATURES}
        self.train_seconds = time.perf_counter() - t0
        self.shared = si.shared_products(markets)
        self.test = len(markets) - 1
        products = [p for p in TABLE_PRODUCTS if p in self.shared] or self.shared[:15]
        self.table_products = products[:settings.table_products]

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
        bs = si.BeliefSearch(m, self.local[self.test], _strategies_t44(self.fits)["maxent (log.)"])
        state, single = None, 0.0
        node = start
        for p in prods:
            res, state = bs.search(node, [p], state=state)
            single += res.length
            node = state.node

        def restart(node, p):
            res, st = bs.search(node, [p])
            return st.node, res.length
        for name, values in samples.items():
            rows.append(_row(name, values, opt))
        rows.insert(len(variants) + 1, _row("MaxEnt (single run)", [single], opt))
        rows.insert(len(variants) + 2, _row("MaxEnt (restarts)", [sequence(restart)], opt))
        rows.append({"strategy": "Human participants (thesis)", "mean_km": HUMANS["mean_km"],
                     "sd_km": HUMANS["sd_km"], "ratio": HUMANS["ratio"], "samples": HUMANS["samples"]})
        rows.append(_row("Optimal path", [opt], opt))
        return _with_thesis(pd.DataFrame(rows), THESIS_T42)

    # ---------------------------------------------------------------- Table 4.3
    def table_4_3(self):
        m = self.markets[self.test]
        rng = np.random.default_rng(self.s.seed + 1)
        starts = rng.choice(m.n_nodes, size=min(self.s.starts, m.n_nodes), replace=False)
        prods = self.table_products
        pairs = [(int(s), p) for s in starts for p in prods]
        opt = sum(si.optimal_length(m, s, p) for s, p in pairs)
        tree = si.TreeSearch(m, self.tree_policies["Dec. Tree (a-d, pruned)"], self.tree_data)
        explore = [sum(si.exploration_search(m, s, p, rng)[1] for s, p in pairs)
                   for _ in self._bar(range(self.s.runs_t43), "T4.3 explore")]
        trees = [sum(tree.search(s, p, rng)[1] for s, p in pairs)
                 for _ in self._bar(range(self.s.runs_t43), "T4.3 tree")]
        bs = si.BeliefSearch(m, self.local[self.test], _strategies_t44(self.fits)["maxent (log.)"])
        maxent = sum(bs.search(s, [p])[0].length for s, p in self._bar(pairs, "T4.3 maxent"))
        rows = [_row("Exploration", explore, opt), _row("Dec. Tree (a-d, pruned)", trees, opt),
                _row("MaxEnt", [maxent], opt), _row("Optimal path", [opt], opt)]
        return _with_thesis(pd.DataFrame(rows), THESIS_T43)

    # ---------------------------------------------------------------- Table 4.4 and Fig. 4.16
    def table_4_4(self, extra_fusions=None):
        rng = np.random.default_rng(self.s.seed + 2)
        prods = self.shared
        if self.s.products_t44 is not None and self.s.products_t44 < len(prods):
            prods = sorted(rng.choice(prods, size=self.s.products_t44, replace=False).tolist())
        self.t44_products = prods
        strategies = dict(_strategies_t44(self.fits))
        strategies.update(extra_fusions or {})
        per_search = {name: [] for name in ["shortest path", *strategies, "exploration"]}
        explore_tot = np.zeros(self.s.explore_reps_t44)
        t0 = time.perf_counter()
        for k, m in enumerate(self.markets):
            start = m.landmarks["entrance"]
            opts = np.array([si.optimal_length(m, start, p) for p in prods])
            per_search["shortest path"] += opts.tolist()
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
        for name in ("maxent (log.)", "geom. mean", "weight. avg.", "exploration"):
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
                bs = si.BeliefSearch(m, self.local[mi], _strategies_t44(self.fits)["maxent (log.)"])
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
        bs = si.BeliefSearch(m, self.local[self.test], _strategies_t44(self.fits)["maxent (log.)"])
        return save(plot_example_run(bs, product), out, dpi=110)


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
    """Fig. 4.9 style: the belief over shelf wall units and the path so far at several stages of one run (one
    axes per stage; at most ``stages``)."""
    m = search.market
    start = m.landmarks["entrance"]
    result, _ = search.search(start, [product])
    cuts = np.unique(np.linspace(0, len(result.path) - 1, stages).astype(int))
    axes = axes_or_new(axes, len(cuts), figsize=(4.2 * len(cuts), 3.8))
    beliefs, lengths = [], []
    for cut in cuts:
        state = si.SearchState.start(m, start)
        for v in result.path[1:cut + 1]:
            state.move(m, v)
        beliefs.append(search.unit_belief(product, state.observed))
        lengths.append(state.length)
    vmax = max(b.max() for b in beliefs)
    for ax, cut, belief, length in zip(np.ravel(axes), cuts, beliefs, lengths):
        ds.plot_market(m, ax=ax, unit_values=belief, path=result.path[:cut + 1], highlight=m.target_nodes(product),
                       title=f"{product}: step {cut}, {length:.0f} m (belief per unit)", show_graph=False,
                       vmax=vmax)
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


def evaluate(markets, out, settings: EvalSettings, progress: bool = True, nuts: bool = True) -> dict:
    """Run every table and figure; write CSVs, PNGs and ``tables.md`` in ``out``; return the tables."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    ev = Evaluation(markets, settings, progress)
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
    figs += [fig17, ev.figure_4_9(out / "fig_4_9.png"), ds.plot_markets(markets, out / "markets.png")]
    for name, df in tables.items():
        if name != "weights_summary":
            df.to_csv(out / f"{name}.csv", index=False)
    from spatialzoo.runner import markdown_table
    t_all = time.perf_counter() - t_all
    test = markets[ev.test].name
    md = ["# Chapter 4 evaluation (simulated markets)", "",
          (f"Markets {', '.join(m.name for m in markets)}; test market for Tables 4.2-4.3: {test} (trees and local "
          f"models learned on the others). Settings: {dataclasses.asdict(settings)}."), "",
          (f"MaxEnt training (training set + three RPROP fits): {ev.train_seconds:.1f} s; Table 4.4 searches: "
          f"{ev.t44_seconds:.1f} s; whole evaluation: {t_all:.1f} s. {nuts_note}"), "",
          "`thesis_ratio` is the thesis' number for the same row (real markets; not expected to match).", "",
          "## Table 4.2: 15 products in a fixed order from the entrance", "",
          markdown_table(tables["table_4_2"]), "",
          "The human-participant row is the thesis' field study and cannot be simulated.", "",
          "## Table 4.3: 20 random starts x 15 products", "", markdown_table(tables["table_4_3"]), "",
          f"## Table 4.4: {len(ev.t44_products)} shared products x {len(markets)} markets from the entrance", "",
          markdown_table(tables["table_4_4"]), ""]
    if nuts:
        md += ["## MaxEnt weights (log features): RPROP MAP beside the NUTS posterior", "",
               markdown_table(tables["weights_summary"][["local_model", "map", "mean", "sd", "ess_bulk",
                                                         "r_hat"]]), ""]
    md += ["## Fig. 4.17: average path length per product", "", markdown_table(multi), ""]
    md += [f"![{p.stem}]({p.name})" for p in figs]
    (out / "tables.md").write_text("\n".join(md) + "\n")
    return tables
