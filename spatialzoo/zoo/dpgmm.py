"""Zoo adapter for the DP Gaussian mixture (thesis Sec. 2.5.1): data, config, the three samplers, figures."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from spatialzoo.data import dpgmm as data
from spatialzoo.figures import save
from spatialzoo.inference import dpgmm as inference
from spatialzoo.inference import dpgmm_subcluster
from spatialzoo.models import dpgmm as model
from spatialzoo.zoo import RunSettings, ZooModel, report_of

if TYPE_CHECKING:  # arviz imports matplotlib's pyplot: only where it is used
    import arviz as az

POSTERIOR_VARS = ("assignment", "n_clusters", "log_joint")
RUN_ATTRS = ("sampling_seconds", "compile_seconds", "capacity", "interrupted")
"""The ``Draws.attrs`` written on the posterior group (with ``sampler``)."""


SAMPLERS = {
    "exact": inference.sample_gibbs,
    "numpyro": inference.sample_nuts,
    "subcluster": dpgmm_subcluster.sample_subcluster,
}


def fit(sampler: str, x: np.ndarray, config: model.DPGMMConfig, settings: RunSettings) -> az.InferenceData:
    """Run ``exact`` (collapsed Gibbs), ``numpyro`` (NUTS on the truncated twin) or ``subcluster`` (the
    sub-cluster split/merge sampler); same posterior variables. ValueError before sampling when the run would
    not fit in memory (mu0, T0 or nu0 that do not fit the data are refused by ``check`` when loading, and by the
    sampler's ``config.prior``)."""
    inference.check_memory(sampler, *x.shape, settings.chains, settings.draws, config.truncation)
    draws = SAMPLERS[sampler](x, config, chains=settings.chains, draws=settings.draws, warmup=settings.warmup,
                              seed=settings.seed, progress=settings.progress)
    # the exact-scale variables only (NUTS' twin sites stay out of the file), the run attributes the file has
    # always carried
    draws = draws._replace(posterior={name: draws.posterior[name] for name in POSTERIOR_VARS},
                           attrs={k: v for k, v in draws.attrs.items() if k in RUN_ATTRS})
    return draws.to_inference_data(observed_data={"x": x}, dims={"assignment": ["point"], "x": ["point", "dim"]},
                                   attrs={"sampler": sampler})


def check(x: np.ndarray, config: model.DPGMMConfig) -> None:
    """Refuse mu0 / T0 / nu0 that do not fit the data's dimension."""
    config.prior(x.shape[1])


def co_assignment(idata: az.InferenceData) -> np.ndarray:
    """Posterior probability that points i and j share a cluster, (N, N)."""
    labels = idata.posterior["assignment"].values.reshape(-1, idata.posterior.sizes["point"])
    one_hot = np.swapaxes(np.eye(labels.max() + 1)[labels], 0, 1).reshape(labels.shape[1], -1)  # (N, draws x K)
    return one_hot @ one_hot.T / labels.shape[0]


def plot_predictive(ax_density, ax_cluster, x, assignment, config, resolution=120):
    """Fig. 2.5's two panels for one state: the posterior predictive density of a new point given (x, c), and
    the most likely cluster of a new point (red: a new cluster). Returns the two axes."""
    import matplotlib.pyplot as plt

    lo, hi = x.min(axis=0) - 0.02, x.max(axis=0) + 0.02
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], resolution), np.linspace(lo[1], hi[1], resolution))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    log_density, best = (np.asarray(a) for a in model.predictive_grid(x, assignment, config, grid))
    ax_density.contourf(gx, gy, np.exp(log_density).reshape(gx.shape), levels=20, cmap="viridis")
    ax_density.scatter(x[:, 0], x[:, 1], s=4, c="white", alpha=0.6)
    cmap = plt.get_cmap("tab10")
    colors = np.where(best[:, None] < 0, np.array([[0.85, 0.1, 0.1, 1.0]]), cmap(np.maximum(best, 0) % 10))
    ax_cluster.imshow(colors.reshape(gx.shape + (4,)), origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]),
                      aspect="auto", alpha=0.5)
    ax_cluster.scatter(x[:, 0], x[:, 1], s=5, c=cmap(np.asarray(assignment) % 10))
    for ax in (ax_density, ax_cluster):
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
    return ax_density, ax_cluster


def plot(idatas: Mapping[str, az.InferenceData], x, config, out_dir: Path) -> list[Path]:
    """Per sampler, the Fig. 2.5 panels at its highest-log_joint draw; and the n_clusters posteriors."""
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    _, axes = plt.subplots(len(idatas), 2, figsize=(8, 4 * len(idatas)), squeeze=False)
    for row, (sampler, idata) in enumerate(idatas.items()):
        lj = idata.posterior["log_joint"].values
        chain, draw = np.unravel_index(np.argmax(lj), lj.shape)
        assignment = idata.posterior["assignment"].values[chain, draw]
        plot_predictive(axes[row, 0], axes[row, 1], x, assignment, config)
        axes[row, 0].set_title(f"{sampler}: predictive density (best draw)")
        axes[row, 1].set_title(f"{sampler}: most likely cluster (red = new)")
    paths = [save(axes, out_dir / "dpgmm_predictive.png", dpi=90)]

    _, ax = plt.subplots(figsize=(6, 3.5))
    top = max(int(idata.posterior["n_clusters"].max()) for idata in idatas.values())
    ks = np.arange(1, top + 1)
    width = 0.8 / len(idatas)
    for i, (sampler, idata) in enumerate(idatas.items()):
        freq = np.bincount(idata.posterior["n_clusters"].values.ravel(), minlength=top + 1)[1:]
        ax.bar(ks + i * width - 0.4 + width / 2, freq / freq.sum(), width=width, label=sampler)
    ax.set_xlabel("occupied clusters")
    ax.set_ylabel("posterior probability")
    ax.legend()
    paths.append(save(ax, out_dir / "dpgmm_n_clusters.png", dpi=90))
    return paths


def describe(idatas: Mapping[str, az.InferenceData], x, config) -> str:
    """Markdown: the n_clusters posterior of each sampler and how far their co-assignment matrices differ."""
    lines = ["Posterior of the number of occupied clusters:", ""]
    for sampler, idata in idatas.items():
        values, counts = np.unique(idata.posterior["n_clusters"].values, return_counts=True)
        probs = ", ".join(f"{v}: {c / counts.sum():.2f}" for v, c in zip(values, counts))
        lines.append(f"- {sampler}: {probs}")
    if "exact" in idatas:
        reference = co_assignment(idatas["exact"])
        lines.append("")
        for sampler, idata in idatas.items():
            if sampler != "exact":
                gap = np.abs(co_assignment(idata) - reference)
                lines.append(f"Pairwise co-assignment probabilities of {sampler} differ from exact's by at most "
                             f"{gap.max():.3f} (mean {gap.mean():.4f}).")
    return "\n".join(lines)


DEMO_MCMC = RunSettings(chains=4, draws=300, warmup=200, seed=0, progress=False)  # exact and subcluster


MODEL = ZooModel(
    name="dpgmm",
    summary=("Dirichlet-process Gaussian mixture (Sec. 2.5.1, Fig. 2.5): collapsed Gibbs, sub-cluster split/merge "
             "and truncated NUTS"),
    samplers=tuple(SAMPLERS),
    load_data=data.load,
    load_config=model.load_config,
    fit=fit,
    compare_vars=("n_clusters", "log_joint"),
    report=report_of(plot, describe),
    # NUTS warm-up of 150 iterations: numpyro's adaptation schedule in full (75 iterations to find the typical
    # set, a mass-matrix window, 50 to tune the step size); shorter warm-ups squeeze it into one window
    demo_settings={"exact": DEMO_MCMC, "subcluster": DEMO_MCMC,
                   "numpyro": RunSettings(chains=4, draws=100, warmup=150, seed=0, progress=False)},
    check=check,
)
