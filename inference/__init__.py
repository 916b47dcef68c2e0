"""Hand-written samplers and filters, the shared sampler contract (``runner``), and the bridge to arviz.

Importing this package switches JAX to 64-bit floats (``spatialzoo.enable_x64``).
"""

from spatialzoo import enable_x64

enable_x64()
