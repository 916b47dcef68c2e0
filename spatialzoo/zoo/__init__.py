"""The zoo registry: one adapter module per model, imported only when a command needs it.

Each adapter module in this package defines ``MODEL = ZooModel(...)``, which tells the CLI how to load and
validate the model's data and config, run each of its samplers, draw the model's own figure, and (optionally)
register extra chapter-specific subcommands. ``REGISTRY`` below names every adapter with what ``spatialzoo list``
and ``spatialzoo --help`` print (its samplers, its one-line summary, the top-level subcommands its
``add_commands`` registers), so that the CLI answers those without importing jax, numpyro or arviz. Adding a
model means adding a module here and one ``REGISTRY`` line; ``tests/test_zoo_registry.py`` checks that the line
agrees with the module's ``MODEL``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from spatialzoo.config import WORKERS, check_values, count


class Entry(NamedTuple):
    """One line of ``REGISTRY``: the adapter module and what the CLI prints before importing it."""

    module: str
    samplers: tuple[str, ...]
    summary: str
    commands: tuple[tuple[str, str], ...] = ()  # (top-level subcommand, help) registered by ``add_commands``


REGISTRY: dict[str, Entry] = {
    "dpgmm": Entry("spatialzoo.zoo.dpgmm", ("exact", "numpyro", "subcluster"),
                   "Dirichlet-process Gaussian mixture (Sec. 2.5.1, Fig. 2.5): collapsed Gibbs, sub-cluster "
                   "split/merge and truncated NUTS"),
    "rfid": Entry("spatialzoo.zoo.rfid", ("pf", "numpyro"),
                  "RFID tag mapping from known poses (Ch. 3): per-tag particle filters vs NUTS",
                  (("rfid", "Chapter 3 jobs: bootstrap, localize, evaluate"),)),
    "scene": Entry("spatialzoo.zoo.scene", ("exact", "numpyro"),
                   "Ch. 5 hierarchical nonparametric scene model (covers, types, parts), exact MH",
                   (("parse", "scene: parse new scenes with the types learned by a fit"),
                    ("complete", "scene: predict the missing objects of partial scenes"),
                    ("resume", "scene: continue the chains of a fit or parse from their saved states"))),
    "search": Entry("spatialzoo.zoo.search", ("map", "numpyro"),
                    "Ch. 4 MaxEnt fusion weights of 20 naive-Bayes co-occurrence models (supermarket search)",
                    (("search", "Chapter 4: object search in supermarkets"),)),
}
"""Every model by name, in the order ``spatialzoo list`` prints them."""


RUN_SETTINGS_RULES = {"chains": count(1), "draws": count(1), "warmup": count(0), "seed": count(0), "workers": WORKERS}
"""``RunSettings``' checks (``spatialzoo.config.check_values``): "NAME must be ..., got VALUE"."""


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
        check_values(vars(self), RUN_SETTINGS_RULES, sep=" ")


@dataclass(frozen=True)
class ZooModel:
    """How the CLI drives one model.

    load_data(path or None) -> data: None gives the embedded default; raises ValueError on bad input.
    load_config(dict or None) -> config: raises ValueError on unknown keys and bad values.
    fit(sampler, data, config, settings) -> az.InferenceData with groups posterior, sample_stats and
        observed_data; the posterior's attrs carry ``sampling_seconds`` (and ``compile_seconds`` if any);
        ``compare`` adds ``wall_seconds``, the time of the whole call.
    compare_vars: posterior variables both samplers report, summarised by ``compare``.
    report(idatas, data, config, out_dir, quick=False) -> Report: the one hook ``compare`` calls for the model's
        own figures and text (the figures written under out_dir and markdown with the model's own metrics);
        ``quick`` (set by ``demo``) leaves out extra sampler runs, saying so in the text.
    demo_settings: the (small) settings ``spatialzoo demo`` uses: one ``RunSettings`` for every sampler, or a
        mapping sampler -> ``RunSettings`` (e.g. longer exact chains than the twin's).
    demo_first: whether ``spatialzoo demo`` puts this model first (its centrepiece).
    check(data, config): optional; validates data and config together (e.g. dimensions), raising ValueError,
        before any output is written or sampling starts.
    plot(idatas, data, config, out_dir) -> list of figure paths: instead of ``report``, for a model (a test's,
        say) whose report is one figure and no text.
    add_commands(subparsers): optional hook adding chapter-specific subcommands.
    """

    name: str
    summary: str
    samplers: tuple[str, ...]
    load_data: Callable[[str | None], Any]
    load_config: Callable[[Mapping | None], Any]
    fit: Callable[[str, Any, Any, RunSettings], Any]  # -> az.InferenceData
    compare_vars: tuple[str, ...]
    report: Callable[..., Report] | None = None
    demo_settings: RunSettings | Mapping[str, RunSettings] = field(default_factory=RunSettings)
    demo_first: bool = False
    check: Callable[[Any, Any], None] | None = None
    add_commands: Callable[[Any], None] | None = None
    plot: Callable[[Mapping[str, Any], Any, Any, Path], list[Path]] | None = None

    def __post_init__(self):
        if self.report is None and self.plot is None:
            raise ValueError(f"ZooModel {self.name!r}: give report (or, for a figure without text, plot)")

    def make_report(self, idatas: Mapping[str, Any], data, config, out_dir: Path, quick: bool = False) -> Report:
        """The model's figures and text for ``compare`` (``quick``, the demo's: without the extra sampler runs a
        report may make)."""
        if self.report is not None:
            return self.report(idatas, data, config, out_dir, quick=quick)
        return Report(list(self.plot(idatas, data, config, out_dir)), "")


class Report(NamedTuple):
    """What ``ZooModel.make_report`` gives ``compare``: the written figures and markdown for the report page."""

    figures: list
    markdown: str


def report_of(plot: Callable, describe: Callable) -> Callable[..., Report]:
    """The ``report`` hook of a model whose report is the figures of ``plot(idatas, data, config, out_dir)`` and
    the text of ``describe(idatas, data, config)`` (no extra sampler runs, so ``quick`` changes nothing)."""
    def report(idatas, data, config, out_dir, quick: bool = False) -> Report:
        return Report(list(plot(idatas, data, config, out_dir)), describe(idatas, data, config))

    return report


def settings_for(settings: RunSettings | Mapping[str, RunSettings], sampler: str) -> RunSettings:
    """The settings of one sampler from one ``RunSettings`` for all or a mapping sampler -> ``RunSettings``."""
    if isinstance(settings, RunSettings):
        return settings
    if sampler not in settings:
        raise ValueError(f"settings: none given for sampler {sampler!r} (have {', '.join(settings)})")
    return settings[sampler]


def get(name: str) -> ZooModel:
    """The model called ``name`` (importing its adapter); ValueError listing the known names otherwise."""
    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r}; known models: {', '.join(REGISTRY) or 'none'}")
    model = getattr(importlib.import_module(REGISTRY[name].module), "MODEL", None)
    if not isinstance(model, ZooModel) or model.name != name:
        raise ValueError(f"registry: {REGISTRY[name].module} defines no ZooModel named {name!r}")
    return model


def command_owner(command: str | None) -> str | None:
    """The model whose ``add_commands`` registers the top-level subcommand ``command`` (None: no model's)."""
    for name, entry in REGISTRY.items():
        if any(command == cmd for cmd, _ in entry.commands):
            return name
    return None


class Models(Mapping):
    """The registered models by name, each adapter imported on first access (``models["rfid"]``)."""

    def __iter__(self) -> Iterator[str]:
        return iter(REGISTRY)

    def __len__(self) -> int:
        return len(REGISTRY)

    def __getitem__(self, name: str) -> ZooModel:
        if name not in REGISTRY:
            raise KeyError(name)
        return get(name)


def available() -> dict[str, ZooModel]:
    """All registered models by name, in registry order (imports every adapter; ``Models()`` is the lazy view)."""
    return {name: get(name) for name in REGISTRY}
