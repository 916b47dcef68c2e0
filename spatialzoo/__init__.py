"""spatialzoo: the models of Joho (2013) written twice — declaratively in numpyro and as exact hand-written
samplers — and compared with arviz.

Importing the package switches JAX to 64-bit floats: the exact samplers accumulate sufficient statistics and
collapsed log-densities whose differences matter far below float32 resolution.
"""

import warnings

import numpyro

numpyro.enable_x64()
# arviz 0.2x announces its 1.x refactor on import; the zoo pins the 0.2x API (the 1.x line is not served for 3.11).
warnings.filterwarnings("ignore", message=r"\s*ArviZ is undergoing a major refactor", category=FutureWarning)

__version__ = "0.1.0"
