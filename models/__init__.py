"""Generative models: numpyro models and the exact log-densities the hand-written samplers target.

Importing this package switches JAX to 64-bit floats (``spatialzoo.enable_x64``).
"""

from spatialzoo import enable_x64

enable_x64()
