"""Simulators (never the model under test), loaders with input validation, and the shipped default data sets."""

from importlib import resources
from pathlib import Path


def default_path(name: str) -> Path:
    """Path of a shipped default data file, e.g. ``default_path("dpgmm.csv")``."""
    path = Path(str(resources.files(__name__) / "default" / name))
    if not path.exists():
        raise FileNotFoundError(f"no shipped default data file named {name!r}")
    return path
