"""The bridge between the zoo's samplers and arviz: InferenceData construction, comparison tables and plots.

Every sampler, hand-written or numpyro, ends in ``to_inference_data`` so that the two are compared on identical
groups, dims and variable names; every diagnostic (ESS, R-hat, traces, ranks, forests) is arviz's own.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

if TYPE_CHECKING:  # arviz imports matplotlib's pyplot: only where it is used
    import arviz as az


def to_inference_data(
    posterior: Mapping[str, np.ndarray],
    *,
    sample_stats: Mapping[str, np.ndarray] | None = None,
    observed_data: Mapping[str, np.ndarray] | None = None,
    dims: Mapping[str, list[str]] | None = None,
    coords: Mapping[str, np.ndarray] | None = None,
    attrs: Mapping[str, object] | None = None,
) -> az.InferenceData:
    """InferenceData from (chain, draw, ...) arrays; ``attrs`` go on the posterior group (JSON-able scalars)."""
    import arviz as az
    idata = az.from_dict(
        posterior={k: np.asarray(v) for k, v in posterior.items()},
        sample_stats={k: np.asarray(v) for k, v in (sample_stats or {}).items()} or None,
        observed_data={k: np.asarray(v) for k, v in (observed_data or {}).items()} or None,
        dims=dict(dims or {}),
        coords=dict(coords or {}),
    )
    for key, value in (attrs or {}).items():
        idata.posterior.attrs[key] = value
    return idata


def save(idata: az.InferenceData, path: Path) -> Path:
    """Write an InferenceData as netCDF (h5netcdf engine)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    idata.to_netcdf(str(path), engine="h5netcdf")
    return path


def compare_table(idatas: Mapping[str, az.InferenceData], var_names: list[str]) -> pd.DataFrame:
    """One row per (sampler, variable entry): mean, sd, ess_bulk, ess_tail, r_hat from ``az.summary``, plus the
    sampler's wall seconds and bulk ESS per second of sampling."""
    import arviz as az
    rows = []
    for sampler, idata in idatas.items():
        summary = az.summary(idata, var_names=list(var_names), kind="all", round_to="none")
        seconds = float(idata.posterior.attrs.get("sampling_seconds", np.nan))
        for variable, row in summary.iterrows():
            rows.append(
                {
                    "sampler": sampler,
                    "variable": variable,
                    "mean": row["mean"],
                    "sd": row["sd"],
                    "ess_bulk": row["ess_bulk"],
                    "ess_tail": row["ess_tail"],
                    "r_hat": row["r_hat"],
                    "wall_seconds": seconds,
                    "ess_bulk_per_second": row["ess_bulk"] / seconds if seconds > 0 else np.nan,
                }
            )
    return pd.DataFrame(rows)


def plot_diagnostics(idatas: Mapping[str, az.InferenceData], var_names: list[str], out_dir: Path) -> list[Path]:
    """arviz trace and rank plots for each sampler and one forest plot of all of them; returns the PNG paths."""
    import arviz as az
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for sampler, idata in idatas.items():
        # Rank plots of integer draws crash in arviz 0.2x when a variable is constant; ranks of the float copy
        # are the same ranks.
        as_float = az.InferenceData(posterior=idata.posterior[list(var_names)].astype(float))
        for kind in ("trace", "rank"):
            if kind == "trace":
                axes = az.plot_trace(idata, var_names=list(var_names), compact=True)
            else:
                axes = az.plot_rank(as_float, var_names=list(var_names))
            fig = np.ravel(axes)[0].figure
            fig.suptitle(f"{sampler}: {kind} plot")
            fig.tight_layout()
            path = out_dir / f"{kind}_{sampler}.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            paths.append(path)
    axes = az.plot_forest(list(idatas.values()), model_names=list(idatas), var_names=list(var_names),
                          combined=True, figsize=(7, 1.5 + 0.6 * len(var_names) * len(idatas)))
    fig = np.ravel(axes)[0].figure
    path = out_dir / "forest.png"
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    paths.append(path)
    return paths
