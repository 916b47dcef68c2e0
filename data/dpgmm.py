"""Data for the DP Gaussian mixture: the Fig. 2.5-style simulator and the CSV loader.

The simulator draws from three fixed 2-D Gaussians and keeps only points inside [-0.1, 0.1]^2 (rejection), so it
is a finite, truncated mixture — not the DP mixture under test. ``python -m spatialzoo.data.dpgmm`` rewrites the
shipped default ``default/dpgmm.csv`` (300 points, seed 2013).

``simulate_benchmark`` is the scaling benchmark's generator, the DPMM papers' protocol (DPMMSubClusters'
``generate_gaussian_data``, Dinari et al. 2019): K components with Dirichlet(1) weights, means ~ N(0, 100 I) and
covariances ~ InvWishart(d + 2, I) — a finite mixture, again not the model under test.
"""

import csv
from pathlib import Path

import numpy as np

from spatialzoo.data import default_path

DEFAULT_SEED = 2013
_MEANS = np.array([[-0.045, -0.035], [0.05, -0.02], [0.0, 0.055]])
_COVS = np.array([
    [[0.00030, 0.00012], [0.00012, 0.00020]],
    [[0.00015, -0.00005], [-0.00005, 0.00035]],
    [[0.00040, 0.0], [0.0, 0.00010]],
])
_WEIGHTS = np.array([0.4, 0.35, 0.25])


def simulate(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """n points from the three-Gaussian Fig. 2.5 stand-in, all inside [-0.1, 0.1]^2."""
    points = []
    while len(points) < n:
        k = rng.choice(3, p=_WEIGHTS)
        p = rng.multivariate_normal(_MEANS[k], _COVS[k])
        if np.all(np.abs(p) <= 0.1):
            points.append(p)
    return np.array(points)


def simulate_benchmark(rng: np.random.Generator, n: int, d: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, d), true component (n,)) from the DPMM benchmark mixture described above."""
    from scipy.stats import invwishart

    weights = rng.dirichlet(np.ones(k))
    labels = rng.choice(k, size=n, p=weights)
    means = rng.normal(scale=10.0, size=(k, d))
    covs = np.reshape(invwishart(df=d + 2, scale=np.eye(d)).rvs(size=k, random_state=rng), (k, d, d))
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(covs)[labels], rng.standard_normal((n, d)))
    return means[labels] + noise, labels


def load(path: str | Path | None = None) -> np.ndarray:
    """Points (N, d) from a CSV with a header row and numeric columns; None loads the shipped default.

    ValueError (naming the file, row and column) for an empty file, a file without data rows, a ragged row,
    a non-numeric cell, or NaN / infinite values.
    """
    path = default_path("dpgmm.csv") if path is None else Path(path)
    if not path.exists():
        raise ValueError(f"data: no such file {str(path)!r}")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"data: {path} is empty (expected a header row and numeric rows)")
    header, body = rows[0], [r for r in rows[1:] if r]
    if not body:
        raise ValueError(f"data: {path} has a header but no data rows")
    values = np.empty((len(body), len(header)))
    for i, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise ValueError(f"data: {path} line {i} has {len(row)} fields, the header has {len(header)}")
        for j, cell in enumerate(row):
            try:
                values[i - 2, j] = float(cell)
            except ValueError:
                raise ValueError(f"data: column {header[j]!r} is not numeric ({cell!r} on line {i})") from None
            if not np.isfinite(values[i - 2, j]):
                raise ValueError(f"data: column {header[j]!r} has a non-finite value ({cell!r} on line {i})")
    return values


def write(path: str | Path, points: np.ndarray) -> None:
    """Write points as CSV with header x0, x1, ..."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([f"x{j}" for j in range(points.shape[1])])
        writer.writerows([[f"{v:.6f}" for v in row] for row in points])


if __name__ == "__main__":
    write(Path(__file__).parent / "default" / "dpgmm.csv", simulate(np.random.default_rng(DEFAULT_SEED)))
