"""Generative models: numpyro models and the exact log-densities the hand-written samplers target.

Importing this package changes no JAX setting: the models follow JAX's float width (``spatialzoo.enable_x64``).
"""
