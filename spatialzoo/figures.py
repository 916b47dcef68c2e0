"""Figure plumbing shared by the zoo's figures: every figure function takes ``ax=`` (or ``axes=``), draws on it
and returns it; ``save`` writes and closes the figure. pyplot is imported here, when a figure is drawn, never at
module import, and no backend is chosen (the Makefile and the notebooks set their own)."""

from pathlib import Path

import numpy as np


def new_axes(ncols: int = 1, figsize=None):
    """Fresh axes: one ``Axes`` when ``ncols == 1``, else an array of ``ncols`` in one row."""
    import matplotlib.pyplot as plt

    _, axes = plt.subplots(1, ncols, figsize=figsize)
    return axes


def axes_or_new(ax, ncols: int = 1, figsize=None):
    """``ax`` when given, else ``new_axes(ncols, figsize)``."""
    return new_axes(ncols, figsize) if ax is None else ax


def figure_of(ax):
    """The figure holding ``ax`` (an Axes or an array of them)."""
    return np.ravel(ax)[0].figure


def save(ax, path, dpi: int = 100, **kwargs) -> Path:
    """Lay out, write (``path``) and close the figure holding ``ax``; returns the path."""
    import matplotlib.pyplot as plt

    fig = figure_of(ax)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi, **kwargs)
    plt.close(fig)
    return Path(path)
