"""Generative models: numpyro models and the exact log-densities the hand-written samplers target."""
