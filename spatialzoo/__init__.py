"""spatialzoo: the models of Joho (2013) written twice — declaratively in numpyro and as exact hand-written
samplers — and compared with arviz.

Importing the package itself has no side effect beyond silencing one arviz warning: it imports neither jax nor
numpyro (so ``spatialzoo --help`` and ``import spatialzoo.data.dpgmm`` stay fast), and importing any of its
modules changes no JAX setting.

64-bit floats: the exact samplers accumulate sufficient statistics and collapsed log-densities whose differences
matter far below float32 resolution, so they run in float64. Call ``spatialzoo.enable_x64()`` (numpyro's
``numpyro.enable_x64()`` does the same) at the top of a script or notebook, before creating JAX arrays, as the
CLI, the notebooks, the scripts and the tests do. A sampler or filter started without it switches JAX to 64-bit
floats itself and says so once (``ensure_x64``); the numpyro models and log-densities called directly follow
JAX's setting, as numpyro's do.
"""

import functools
import warnings

# arviz 0.2x announces its 1.x refactor on import; the zoo pins the 0.2x API (the 1.x line is not served for 3.11).
warnings.filterwarnings("ignore", message=r"\s*ArviZ is undergoing a major refactor", category=FutureWarning)

__version__ = "0.1.0"


def enable_x64() -> None:
    """Switch JAX to 64-bit floats (as numpyro's ``enable_x64``), for the whole process."""
    import jax

    jax.config.update("jax_enable_x64", True)


def ensure_x64() -> None:
    """Called where a sampler or filter starts: switch JAX to 64-bit floats unless they are on already, with a
    warning (once per caller) that says so."""
    import jax

    if not jax.config.jax_enable_x64:
        warnings.warn("spatialzoo switched JAX to 64-bit floats (jax_enable_x64), which its exact samplers need; "
                      "call spatialzoo.enable_x64() before creating JAX arrays to choose this yourself",
                      UserWarning, stacklevel=3)
        enable_x64()


def runs_in_x64(fn):
    """Decorator of a sampler's or filter's entry point: ``ensure_x64()`` before it creates any array."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ensure_x64()
        return fn(*args, **kwargs)

    return wrapper
