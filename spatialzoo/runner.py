"""What ``spatialzoo fit``, ``compare`` and ``demo`` do, as functions a script or notebook can call."""

import dataclasses
import json
import time
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path

import arviz as az
import numpy as np
import pandas as pd

from spatialzoo.inference import arviz_bridge
from spatialzoo.zoo import RunSettings, ZooModel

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
    """The JSON object in ``path`` (None when no path); ValueError when it is not a JSON object."""
    if path is None:
        return None
    try:
        with open(path) as f:
            raw = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"config: no such file {path!r}") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"config: {path!r} is not valid JSON ({err})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"config: {path!r} must hold a JSON object, got {type(raw).__name__}")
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


def compare(model: ZooModel, settings: RunSettings, out: Path, data_path: str | None = None,
            config_path: str | None = None) -> pd.DataFrame:
    """Run every sampler of ``model`` on the same data and seed; write netCDFs, summary.csv, figures, run.json."""
    data, config = load(model, data_path, config_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    idatas, walls = {}, {}
    for sampler in model.samplers:
        start = time.perf_counter()
        idatas[sampler] = model.fit(sampler, data, config, settings)
        walls[sampler] = time.perf_counter() - start
        idatas[sampler].posterior.attrs["wall_seconds"] = walls[sampler]
        arviz_bridge.save(idatas[sampler], out / f"{sampler}.nc")
    table = arviz_bridge.compare_table(idatas, list(model.compare_vars))
    table.to_csv(out / "summary.csv", index=False)
    arviz_bridge.plot_diagnostics(idatas, list(model.compare_vars), out)
    model.plot(idatas, data, config, out)
    notes = model.describe(idatas, data, config) if model.describe else ""
    (out / "notes.md").write_text(notes)
    _write_run_json(out, model, walls, settings, data_path, config, idata_by_sampler=idatas)
    return table


def format_cell(v, digits: int = 4) -> str:
    """A table cell: floats to ``digits`` significant digits, NaN as n/a."""
    if isinstance(v, (float, np.floating)):
        return "n/a" if np.isnan(v) else f"{v:.{digits}g}"
    return str(v)


def markdown_table(table: pd.DataFrame, digits: int = 4) -> str:
    """A pandas table as GitHub markdown (no extra dependency), cells by ``format_cell``."""
    def cell(v):
        return format_cell(v, digits)

    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def demo(out: Path, models: Mapping[str, ZooModel], workers: int | None = None) -> Path:
    """``compare`` every model on its embedded data with its demo settings (``workers`` replacing theirs when
    given), those marked ``demo_first`` first; write ``out/index.md``."""
    settings = {name: dataclasses.replace(m.demo_settings, **({} if workers is None else {"workers": workers}))
                for name, m in models.items()}  # validates ``workers`` before anything is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sections = ["# spatialzoo demo report", "",
                ("Every model of the zoo, fitted by its exact hand-written sampler and by numpyro on the model's "
                "embedded default data, compared with arviz."), ""]
    for name, model in sorted(models.items(), key=lambda item: not item[1].demo_first):
        print(f"== {name}: {model.summary}", flush=True)
        s = settings[name]
        table = compare(model, s, out / name)
        print(table.to_string(index=False), flush=True)
        sections += [f"## {name}", "", model.summary, "",
                     f"Settings: {s.chains} chains, {s.draws} draws, {s.warmup} warm-up, seed {s.seed}.", "",
                     markdown_table(table), ""]
        notes = (out / name / "notes.md").read_text()
        if notes:
            sections += [notes, ""]
        for png in sorted((out / name).glob("*.png")):
            sections += [f"![{png.stem}]({name}/{png.name})", ""]
    index = out / "index.md"
    index.write_text("\n".join(sections))
    return index


def _write_run_json(out, model, walls, settings, data_path, config, idata_by_sampler):
    record = {
        "model": model.name,
        "samplers": list(walls),
        "data": data_path or "embedded default",
        "config": jsonable(config),
        "settings": dataclasses.asdict(settings),
        "seed": settings.seed,
        "wall_seconds": walls,
        "sampling_seconds": {k: float(v.posterior.attrs.get("sampling_seconds", np.nan))
                             for k, v in idata_by_sampler.items()},
        "versions": package_versions(),
    }
    (Path(out) / "run.json").write_text(json.dumps(record, indent=2))
