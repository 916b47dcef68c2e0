"""Small numeric helpers shared across chapters (one copy each), numpy only at import.

``wrap_angle`` uses only arithmetic operators, so it serves floats, numpy arrays and jax arrays alike.
``normal_factor`` lets a simulator draw many normals from one covariance with numpy's draws, factoring it once.
"""

import numpy as np


def wrap_angle(a):
    """Angles into [-pi, pi): (a + pi) mod 2 pi - pi (floats, numpy or jax arrays)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def logsumexp(a: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """log sum exp along ``axis`` (a lean version of scipy's for inner loops; rows that are all -inf give -inf)."""
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis)


def normal_factor(cov: np.ndarray) -> np.ndarray:
    """F with F F^T = cov, as numpy's ``Generator.multivariate_normal`` (method "svd") factors it: for a
    Generator ``rng``, ``mean + rng.standard_normal(d) @ F.T`` equals ``rng.multivariate_normal(mean, cov)`` bit
    for bit, without its SVD and validity check on every call (``cov`` must be a covariance: nothing checks it)."""
    u, s, _ = np.linalg.svd(cov)
    return u * np.sqrt(s)
