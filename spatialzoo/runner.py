"""What ``spatialzoo fit``, ``compare`` and ``demo`` do, as functions a script or notebook can call."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from spatialzoo.config import read_json
from spatialzoo.inference import arviz_bridge
from spatialzoo.zoo import RunSettings, ZooModel, settings_for

if TYPE_CHECKING:  # arviz imports matplotlib's pyplot: only where it is used
    import arviz as az

_VERSIONED = ("spatialzoo", "numpyro", "jax", "jaxlib", "arviz", "numpy", "scipy", "xarray")


def package_versions() -> dict[str, str]:
    """Versions of the packages a run depends on."""
    versions = {}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def jsonable(value):
    """Config objects (dataclasses, NamedTuples, arrays) as plain JSON values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if hasattr(value, "_asdict"):
        return {k: jsonable(v) for k, v in value._asdict().items()}
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def read_config(path: str | None) -> dict | None:
    """The JSON object in ``path`` (None when no path); ValueError naming the file otherwise
    (``spatialzoo.config.read_json``)."""
    if path is None:
        return None
    raw = read_json(path, what="config")
    if not isinstance(raw, dict):
        raise ValueError(f"config: {str(path)!r}: must hold a JSON object, got {type(raw).__name__}")
    return raw


def load(model: ZooModel, data_path: str | None = None, config_path: str | None = None):
    """Load and validate a model's data and config (ValueError on bad input, before any work)."""
    data = model.load_data(data_path)
    config = model.load_config(read_config(config_path))
    if model.check is not None:
        model.check(data, config)
    return data, config


def fit(model: ZooModel, sampler: str, settings: RunSettings, out: Path, data_path: str | None = None,
        config_path: str | None = None) -> az.InferenceData:
    """Validate everything, run one sampler, write ``out/<sampler>.nc`` and ``out/run.json``."""
    if sampler not in model.samplers:
        raise ValueError(f"sampler: {model.name} has samplers {', '.join(model.samplers)}, not {sampler!r}")
    data, config = load(model, data_path, config_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    idata = model.fit(sampler, data, config, settings)
    wall = time.perf_counter() - start
    arviz_bridge.save(idata, out / f"{sampler}.nc")
    _write_run_json(out, model, {sampler: wall}, settings, data_path, config, idata_by_sampler={sampler: idata})
    return idata


def compare(model: ZooModel, settings: RunSettings | Mapping[str, RunSettings], out: Path,
            data_path: str | None = None, config_path: str | None = None, quick: bool = False) -> pd.DataFrame:
    """Run every sampler of ``model`` on the same data and seed (``settings``: one for all samplers, or per
    sampler); write netCDFs, summary.csv (with the R-hat flag of ``convergence``), figures, notes.md, run.json.
    ``quick`` (the demo) lets the model's report leave out extra runs it would make (``ZooModel.make_report``)."""
    per_sampler = {sampler: settings_for(settings, sampler) for sampler in model.samplers}
    data, config = load(model, data_path, config_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    idatas, walls = {}, {}
    for sampler in model.samplers:
        start = time.perf_counter()
        idatas[sampler] = model.fit(sampler, data, config, per_sampler[sampler])
        walls[sampler] = time.perf_counter() - start
        idatas[sampler].posterior.attrs["wall_seconds"] = walls[sampler]
        arviz_bridge.save(idatas[sampler], out / f"{sampler}.nc")
    table = arviz_bridge.compare_table(idatas, list(model.compare_vars))
    table["converged"] = [convergence(r) for r in table["r_hat"]]
    table.to_csv(out / "summary.csv", index=False)
    arviz_bridge.plot_diagnostics(idatas, list(model.compare_vars), out)
    report = model.make_report(idatas, data, config, out, quick=quick)
    (out / "notes.md").write_text(report.markdown)
    _write_run_json(out, model, walls, per_sampler, data_path, config, idata_by_sampler=idatas)
    return table


RHAT_GOOD, RHAT_FAIR = 1.01, 1.05


def convergence(r_hat: float) -> str:
    """The R-hat flag of one variable: 'yes' (< 1.01), 'fair' (< 1.05), 'NO' (>= 1.05) or 'n/a' (undefined,
    e.g. a constant)."""
    if not np.isfinite(r_hat):
        return "n/a"
    return "yes" if r_hat < RHAT_GOOD else ("fair" if r_hat < RHAT_FAIR else "NO")


def verdict(table: pd.DataFrame) -> dict[str, str]:
    """Per sampler of a ``compare`` table: one line saying whether its chains converged on the compared
    variables (the largest rank R-hat against 1.01 and 1.05) and the smallest bulk ESS."""
    out = {}
    for sampler, rows in table.groupby("sampler", sort=False):
        finite = rows[np.isfinite(rows["r_hat"])]
        if finite.empty:
            out[sampler] = "R-hat undefined on every compared variable (constants?)"
            continue
        worst = finite.loc[finite["r_hat"].idxmax()]
        ess = float(np.nanmin(rows["ess_bulk"]))
        if worst.r_hat < RHAT_GOOD:
            head = f"converged (every R-hat < {RHAT_GOOD})"
        elif worst.r_hat < RHAT_FAIR:
            head = f"roughly converged (every R-hat < {RHAT_FAIR}, largest {worst.r_hat:.3f} on {worst.variable})"
        else:
            head = f"**NOT CONVERGED** (R-hat {worst.r_hat:.2f} on {worst.variable})"
        out[sampler] = f"{head}; smallest bulk ESS {ess:.0f}"
    return out


def format_cell(v, digits: int = 4) -> str:
    """A table cell: floats to ``digits`` significant digits, NaN as n/a."""
    if isinstance(v, (float, np.floating)):
        return "n/a" if np.isnan(v) else f"{v:.{digits}g}"
    return str(v)


def markdown_table(table: pd.DataFrame, digits: int = 4) -> str:
    """A pandas table as GitHub markdown (no extra dependency), cells by ``format_cell``."""
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(format_cell(v, digits) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


SUMMARY_ROWS = 12  # compare tables longer than this are summarised on the page (every row is in summary.csv)


def _demo_settings(model: ZooModel, workers: int | None) -> dict[str, RunSettings]:
    extra = {} if workers is None else {"workers": workers}
    return {sampler: dataclasses.replace(settings_for(model.demo_settings, sampler), **extra)
            for sampler in model.samplers}


def _settings_line(settings: dict[str, RunSettings]) -> str:
    def one(s):
        return f"{s.chains} chains, {s.draws} draws, {s.warmup} warm-up, seed {s.seed}"

    if len({one(s) for s in settings.values()}) == 1:
        return f"Settings: {one(next(iter(settings.values())))}."
    return "Settings: " + "; ".join(f"{name} {one(s)}" for name, s in settings.items()) + "."


def _page_table(table: pd.DataFrame) -> pd.DataFrame:
    """The compare table for the page: whole when short, else per sampler its worst-R-hat and smallest-ESS
    rows."""
    if len(table) <= SUMMARY_ROWS:
        return table
    rows = []
    for _, part in table.groupby("sampler", sort=False):
        picks = {part["r_hat"].fillna(-np.inf).idxmax(), part["ess_bulk"].fillna(np.inf).idxmin()}
        rows.append(part.loc[sorted(picks)])
    return pd.concat(rows)


def demo(out: Path, models: Mapping[str, ZooModel], workers: int | None = None) -> Path:
    """``compare`` every model on its embedded data with its demo settings (``workers`` replacing theirs when
    given), those marked ``demo_first`` first; write ``out/index.md``, which leads with one convergence verdict
    per model and sampler; a long table is summarised on the page (all of it is in ``<model>/summary.csv``)."""
    settings = {name: _demo_settings(m, workers) for name, m in models.items()}  # validated before any work
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    verdicts, sections = [], []
    for name, model in sorted(models.items(), key=lambda item: not item[1].demo_first):
        print(f"== {name}: {model.summary}", flush=True)
        start = time.perf_counter()
        table = compare(model, settings[name], out / name, quick=True)
        seconds = time.perf_counter() - start
        lines = verdict(table)
        verdicts += [f"- **{name}** ({seconds:.0f} s): " + "; ".join(f"{k}: {v}" for k, v in lines.items())]
        shown = _page_table(table)
        print("\n".join(f"{k}: {v}" for k, v in lines.items()), shown.to_string(index=False), sep="\n", flush=True)
        sections += [f"## {name}", "", model.summary, "", _settings_line(settings[name]), "",
                     markdown_table(shown), ""]
        if len(shown) < len(table):
            sections += [(f"({len(shown)} of {len(table)} rows: per sampler the largest R-hat and the smallest "
                         f"bulk ESS; all rows in [{name}/summary.csv]({name}/summary.csv).)"), ""]
        notes = (out / name / "notes.md").read_text()
        if notes:
            sections += [notes, ""]
        for png in sorted((out / name).glob("*.png")):
            sections += [f"![{png.stem}]({name}/{png.name})", ""]
    head = ["# spatialzoo demo report", "",
            ("Every model of the zoo, fitted by its exact hand-written sampler and by numpyro on the model's "
             "embedded default data, compared with arviz. Verdicts (rank R-hat of the compared variables, flags "
             f"< {RHAT_GOOD} and < {RHAT_FAIR}; a comparison of chains that have not converged says nothing about "
             "the samplers):"), "", *verdicts, ""]
    index = out / "index.md"
    index.write_text("\n".join(head + sections))
    return index


def _write_run_json(out, model, walls, settings, data_path, config, idata_by_sampler):
    record = {
        "model": model.name,
        "samplers": list(walls),
        "data": data_path or "embedded default",
        "config": jsonable(config),
        "settings": (dataclasses.asdict(settings) if isinstance(settings, RunSettings)
                     else {k: dataclasses.asdict(v) for k, v in settings.items()}),
        "seed": (settings if isinstance(settings, RunSettings) else next(iter(settings.values()))).seed,
        "wall_seconds": walls,
        "sampling_seconds": {k: float(v.posterior.attrs.get("sampling_seconds", np.nan))
                             for k, v in idata_by_sampler.items()},
        "versions": package_versions(),
    }
    (Path(out) / "run.json").write_text(json.dumps(record, indent=2))
