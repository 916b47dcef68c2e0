"""Bayesian-nonparametric building blocks of thesis Sec. 2.5: the Chinese restaurant process, the two-parameter
Indian buffet process, and their truncated stick-breaking counterparts.

Restaurant forms integrate the random measure out (Eq. 2.81 for the CRP, Eqs. 2.103-2.105 for the IBP); the
stick-breaking forms represent it explicitly, truncated at ``truncation`` atoms (Eqs. 2.86-2.88 for the DP,
Eqs. 2.97-2.99 for the c = 1 beta process). Samplers take a ``numpy.random.Generator``; log-probabilities are
exact and used by the collapsed samplers and by the tests that check the two forms agree.
"""

import numpy as np
from scipy.special import betaln, gammaln


def _check_positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _check_count(name: str, value, minimum: int = 0) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def crp_sample(rng: np.random.Generator, n: int, alpha: float) -> np.ndarray:
    """Seat ``n`` customers by the CRP (Eq. 2.81); tables numbered in order of first appearance."""
    _check_count("n", n)
    _check_positive("alpha", alpha)
    assignment = np.empty(n, dtype=np.int64)
    counts: list[int] = []
    for i in range(n):
        weights = np.array(counts + [alpha], dtype=float)
        k = rng.choice(len(weights), p=weights / weights.sum())
        if k == len(counts):
            counts.append(0)
        counts[k] += 1
        assignment[i] = k
    return assignment


def crp_log_prob(assignment, alpha: float) -> float:
    """log p(c) of a partition under the CRP: K log(alpha) + sum_k log Gamma(n_k) + log Gamma(alpha)
    - log Gamma(alpha + N) (the product of the Eq. 2.81 seating probabilities)."""
    _check_positive("alpha", alpha)
    _, counts = np.unique(np.asarray(assignment), return_counts=True)
    n = counts.sum()
    return float(len(counts) * np.log(alpha) + gammaln(counts).sum() + gammaln(alpha) - gammaln(alpha + n))


def crp_n_tables_pmf(n: int, alpha: float) -> np.ndarray:
    """Exact distribution of the number of occupied tables after n customers:
    p(K = k) = alpha^k |s(n, k)| Gamma(alpha) / Gamma(alpha + n), with |s| the unsigned Stirling numbers of the
    first kind. Index k of the result is p(K = k) (index 0 is zero for n >= 1)."""
    _check_count("n", n)
    _check_positive("alpha", alpha)
    log_s = np.full((n + 1, n + 1), -np.inf)
    log_s[0, 0] = 0.0
    for m in range(1, n + 1):
        for k in range(1, m + 1):
            log_s[m, k] = np.logaddexp(log_s[m - 1, k - 1], np.log(m - 1) + log_s[m - 1, k] if m > 1 else -np.inf)
    k = np.arange(n + 1)
    log_p = k * np.log(alpha) + log_s[n] + gammaln(alpha) - gammaln(alpha + n)
    return np.exp(log_p)


def stick_breaking_weights(v, xp=np):
    """DP weights w_i = v_i prod_{k<i} (1 - v_k) (Eq. 2.88) along the last axis; ``xp`` = numpy or jax.numpy."""
    v = np.asarray(v, dtype=float) if xp is np else xp.asarray(v)
    remaining = xp.cumprod(1.0 - v, axis=-1)
    return v * xp.concatenate([xp.ones_like(v[..., :1]), remaining[..., :-1]], axis=-1)


def truncated_stick_breaking_weights(v, xp=np):
    """The T weights of a DP truncated at T from its T - 1 sticks ``v`` (last axis): the T-th weight takes the
    remaining stick, so they sum to one (Eq. 2.88 with v_T = 1); ``xp`` = numpy or jax.numpy."""
    v = np.asarray(v, dtype=float) if xp is np else xp.asarray(v)
    return stick_breaking_weights(xp.concatenate([v, xp.ones_like(v[..., :1], shape=v.shape[:-1] + (1,))], axis=-1),
                                  xp)


def dp_stick_breaking_sample(rng: np.random.Generator, n: int, alpha: float, truncation: int) -> np.ndarray:
    """Assignments of n points to the atoms of a truncated DP draw (Eqs. 2.86-2.88), relabelled in order of first
    appearance so that they are comparable with ``crp_sample``. The last stick is set to 1 so weights sum to 1."""
    _check_count("n", n)
    _check_positive("alpha", alpha)
    _check_count("truncation", truncation, minimum=1)
    v = rng.beta(1.0, alpha, size=truncation)
    v[-1] = 1.0
    weights = stick_breaking_weights(v)
    return relabel_by_first_appearance(rng.choice(truncation, size=n, p=weights / weights.sum()))


def set_partitions(n: int):
    """Every set partition of n points, as restricted growth strings (labels in order of first appearance);
    there are Bell(n) of them. For exact enumeration on tiny problems."""
    if n == 0:
        yield ()
        return
    for head in set_partitions(n - 1):
        for label in range(max(head, default=-1) + 2):
            yield head + (label,)


def relabel_by_first_appearance(assignment) -> np.ndarray:
    """Rename cluster ids 0, 1, 2, ... in the order they first appear (works on the last axis)."""
    assignment = np.asarray(assignment)
    flat = assignment.reshape(-1, assignment.shape[-1])
    out = np.empty_like(flat)
    for row, labels in enumerate(flat):
        _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
        out[row] = np.argsort(np.argsort(first))[inverse]  # each label's rank by its first position
    return out.reshape(assignment.shape)


def ibp_sample(rng: np.random.Generator, n: int, alpha: float, c: float = 1.0) -> np.ndarray:
    """Binary customer x dish matrix of the two-parameter IBP (Eqs. 2.103-2.105): customer i takes an old dish
    k with probability n_k / (i - 1 + c) and Poisson(c alpha / (i - 1 + c)) new dishes. Columns are dishes in
    order of first tasting."""
    _check_count("n", n)
    _check_positive("alpha", alpha)
    _check_positive("c", c)
    dish_counts: list[int] = []
    rows: list[list[int]] = []
    for i in range(1, n + 1):
        old = [k for k, m in enumerate(dish_counts) if rng.random() < m / (i - 1 + c)]
        n_new = rng.poisson(c * alpha / (i - 1 + c))
        for k in old:
            dish_counts[k] += 1
        new = list(range(len(dish_counts), len(dish_counts) + n_new))
        dish_counts.extend([1] * n_new)
        rows.append(old + new)
    z = np.zeros((n, len(dish_counts)), dtype=np.int64)
    for i, dishes in enumerate(rows):
        z[i, dishes] = 1
    return z


def ibp_log_prob(z, alpha: float, c: float = 1.0) -> float:
    """log-probability of the binary matrix ``z`` (rows = customers in arrival order, columns = dishes in order
    of first tasting) under the sequential process of Eqs. 2.103-2.105. Columns with no customer are ignored.

    Each dish k, first tasted by customer f_k and taken by m_k customers, contributes
    B(m_k, n - m_k + c) / B(1, f_k - 1 + c) (its later customers' take / leave decisions, Eq. 2.104); each
    customer i the Poisson term for its n_{i,+} new dishes: Poisson(n_{i,+} | c alpha / (i - 1 + c)). Only the dishes' first-tasting order is fixed,
    so no 1/prod K_h! symmetry factor appears (it is the left-ordered-form factor of Griffiths & Ghahramani).
    """
    _check_positive("alpha", alpha)
    _check_positive("c", c)
    z = np.asarray(z)
    if z.ndim != 2 or np.any((z != 0) & (z != 1)):
        raise ValueError(f"z must be a binary customer x dish matrix, got shape {z.shape}")
    z = z.astype(np.int64)
    z = z[:, z.sum(axis=0) > 0]
    n, _ = z.shape
    if n == 0:
        return 0.0
    first = np.argmax(z, axis=0)
    if np.any(np.diff(first) < 0):
        raise ValueError("z: dishes must be ordered by the customer who tasted them first")
    log_p = 0.0
    for i in range(1, n + 1):
        rate = c * alpha / (i - 1 + c)
        k_new = int(np.sum(first == i - 1))
        log_p += k_new * np.log(rate) - rate - gammaln(k_new + 1)
    # Old-dish decisions for dish k, first tasted by customer f (1-based), taken by m customers in all: the
    # later customers' take / leave probabilities m_i / (i-1+c) and (i-1+c-m_i) / (i-1+c) multiply to
    # Gamma(m) Gamma(n-m+c) Gamma(f+c) / (Gamma(f-1+c) Gamma(n+c)) = B(m, n-m+c) / B(1, f-1+c).
    m = z.sum(axis=0)
    f = first + 1
    log_p += float(np.sum(betaln(m, n - m + c) - betaln(1, f - 1 + c)))
    return float(log_p)


def ibp_stick_breaking_sample(rng: np.random.Generator, n: int, alpha: float, truncation: int) -> np.ndarray:
    """Binary matrix of n customers from the truncated c = 1 beta-process stick-breaking construction
    (Eqs. 2.97-2.99): w_i = prod_{k<=i} (1 - v_k), v_k ~ Beta(1, alpha). Columns reordered by first tasting and
    empty columns dropped, comparable with ``ibp_sample(..., c=1)``."""
    _check_count("n", n)
    _check_positive("alpha", alpha)
    _check_count("truncation", truncation, minimum=1)
    v = rng.beta(1.0, alpha, size=truncation)
    weights = np.cumprod(1.0 - v)
    z = (rng.random((n, truncation)) < weights).astype(np.int64)
    z = z[:, z.sum(axis=0) > 0]
    order = np.argsort(np.argmax(z, axis=0), kind="stable")
    return z[:, order]
