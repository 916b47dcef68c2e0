"""The zoo registry: one adapter module per model, discovered automatically.

Each module in this package defines ``MODEL = ZooModel(...)``, which tells the CLI how to load and validate the
model's data and config, run each of its samplers, draw the model's own figure, and (optionally) register extra
chapter-specific subcommands. Adding a model means adding a module here; nothing else is edited.
"""

import importlib
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import arviz as az


@dataclass(frozen=True)
class RunSettings:
    """Settings shared by every sampler: ``spatialzoo fit``'s --chains, --draws, --warmup, --seed, --workers
    (processes running the chains; None: one per chain, at most one per core; samplers that run their chains in
    one process ignore it)."""

    chains: int = 4
    draws: int = 1000
    warmup: int = 500
    seed: int = 0
    progress: bool = True
    workers: int | None = None

    def __post_init__(self):
        for name in ("chains", "draws"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if not isinstance(self.warmup, int) or self.warmup < 0:
            raise ValueError(f"warmup must be a non-negative integer, got {self.warmup!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int)
                                         or self.workers < 1):
            raise ValueError(f"workers must be a positive integer, got {self.workers!r}")


@dataclass(frozen=True)
class ZooModel:
    """How the CLI drives one model.

    load_data(path or None) -> data: None gives the embedded default; raises ValueError on bad input.
    load_config(dict or None) -> config: raises ValueError on unknown keys and bad values.
    fit(sampler, data, config, settings) -> az.InferenceData with groups posterior, sample_stats and
        observed_data; the posterior's attrs carry ``sampling_seconds`` (and ``compile_seconds`` if any);
        ``compare`` adds ``wall_seconds``, the time of the whole call.
    compare_vars: posterior variables both samplers report, summarised by ``compare``.
    plot(idatas, data, config, out_dir) -> list of written figure paths (the model's own picture).
    demo_settings: the (small) settings ``spatialzoo demo`` uses.
    demo_first: whether ``spatialzoo demo`` puts this model first (its centrepiece).
    check(data, config): optional; validates data and config together (e.g. dimensions), raising ValueError,
        before any output is written or sampling starts.
    describe(idatas, data, config) -> markdown: optional extra report text (model-specific metrics).
    add_commands(subparsers): optional hook adding chapter-specific subcommands.
    """

    name: str
    summary: str
    samplers: tuple[str, ...]
    load_data: Callable[[str | None], Any]
    load_config: Callable[[Mapping | None], Any]
    fit: Callable[[str, Any, Any, RunSettings], az.InferenceData]
    compare_vars: tuple[str, ...]
    plot: Callable[[Mapping[str, az.InferenceData], Any, Any, Path], list[Path]]
    demo_settings: RunSettings = field(default_factory=RunSettings)
    demo_first: bool = False
    check: Callable[[Any, Any], None] | None = None
    describe: Callable[[Mapping[str, az.InferenceData], Any, Any], str] | None = None
    add_commands: Callable[[Any], None] | None = None


def available() -> dict[str, ZooModel]:
    """All registered models by name, in module order."""
    models = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        model = getattr(module, "MODEL", None)
        if isinstance(model, ZooModel):
            models[model.name] = model
    return models


def get(name: str) -> ZooModel:
    """The model called ``name``; ValueError listing the known names otherwise."""
    models = available()
    if name not in models:
        raise ValueError(f"unknown model {name!r}; known models: {', '.join(models) or 'none'}")
    return models[name]
