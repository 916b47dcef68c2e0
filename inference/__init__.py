"""Hand-written samplers and filters, the shared sampler contract (``runner``), and the bridge to arviz.

Importing this package changes no JAX setting; the samplers and filters run in 64-bit floats
(``spatialzoo.ensure_x64``).
"""
