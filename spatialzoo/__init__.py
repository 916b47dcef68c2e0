"""spatialzoo: the models of Joho (2013) written twice — declaratively in numpyro and as exact hand-written
samplers — and compared with arviz.

Importing the package itself has no side effect beyond silencing one arviz warning: it imports neither jax nor
numpyro (so ``spatialzoo --help`` and ``import spatialzoo.data.dpgmm`` stay fast). Importing
``spatialzoo.models`` or ``spatialzoo.inference`` -- every module that computes with jax -- switches JAX to 64-bit
floats (``enable_x64``): the exact samplers accumulate sufficient statistics and collapsed log-densities whose
differences matter far below float32 resolution.
"""

import warnings

# arviz 0.2x announces its 1.x refactor on import; the zoo pins the 0.2x API (the 1.x line is not served for 3.11).
warnings.filterwarnings("ignore", message=r"\s*ArviZ is undergoing a major refactor", category=FutureWarning)

__version__ = "0.1.0"


def enable_x64() -> None:
    """Switch JAX to 64-bit floats (numpyro's ``enable_x64``); called by ``spatialzoo.models`` and
    ``spatialzoo.inference`` on import, before any of their arrays exist."""
    import jax

    jax.config.update("jax_enable_x64", True)
