"""Compiled (numba) kernels of the exact scene sampler (inference/scene.py): scalar loops over its tiny arrays.

Each mirrors a numpy expression of the sampler or of models/scene.py (tests/test_scene_kernels.py checks them
against those): the 2-D normal-Wishart marginal of a part's positions (5.15, Appendix A.1), the
Dirichlet-multinomial of its labels (5.16), the association walk of the birth proposal and its matching mode
(5.22). ``nw`` is (kappa0, nu0, t0, beta, gamma table of ``models.scene.nw_gamma_table``).
"""

import math

import numpy as np
from numba import njit

from spatialzoo.numeric import wrap_angle

LOG_PI = math.log(math.pi)


@njit(cache=True)
def _gamma2(n, nu0, table):
    """log Gamma_2((nu0 + n) / 2) - log Gamma_2(nu0 / 2) without the pi terms: ``table[n]`` within the table,
    math.lgamma beyond it (or for a non-integer n)."""
    i = int(n)
    if i == n and 0 <= i < table.shape[0]:
        return table[i]
    vn = nu0 + n
    return math.lgamma(vn / 2) + math.lgamma(vn / 2 - 0.5) - math.lgamma(nu0 / 2) - math.lgamma(nu0 / 2 - 0.5)


@njit(cache=True)
def nw_log_ml(n, sx0, sx1, s00, s01, s11, nw):
    """log NW marginal (5.15) of n points in 2-D with sums (sx0, sx1) and outer-product sums s, mu0 = 0, T0 = t0 I."""
    k0, v0, t0, _, table = nw
    kn = k0 + n
    m0, m1 = sx0 / kn, sx1 / kn
    a = s00 - kn * m0 * m0 + t0
    b = s01 - kn * m0 * m1
    d = s11 - kn * m1 * m1 + t0
    return (-n * LOG_PI + _gamma2(n, v0, table) + v0 * math.log(t0) - 0.5 * (v0 + n) * math.log(a * d - b * b)
            + math.log(k0) - math.log(kn))


@njit(cache=True)
def part_log_ml(n, sx, sxx, counts, nw):
    """A part's log marginal: NW of its positions (5.15) plus Dirichlet-multinomial of its label counts (5.16)."""
    beta = nw[3]
    lb = math.lgamma(beta)
    lab = 0.0
    for c in counts:
        if c > 0:
            lab += math.lgamma(beta + c) - lb
    nl = counts.shape[0]
    return (nw_log_ml(n, sx[0], sx[1], sxx[0, 0], sxx[0, 1], sxx[1, 1], nw)
            + math.lgamma(nl * beta) - math.lgamma(nl * beta + n) + lab)


@njit(cache=True)
def _add_point(sx, sxx, u, sign):
    """sx += sign u, sxx += sign u u^T, in place."""
    for i in range(2):
        sx[i] += sign * u[i]
        for j in range(2):
            sxx[i, j] += sign * (u[i] * u[j])


@njit(cache=True)
def stats_add(sx, sxx, counts, u, label, sign):
    """A part's statistics with point u (label) added (sign 1) or removed (sign -1): new arrays."""
    sx, sxx, counts = sx.copy(), sxx.copy(), counts.copy()
    _add_point(sx, sxx, u, sign)
    counts[label] += sign
    return sx, sxx, counts


@njit(cache=True)
def stats_move(sx, sxx, u_old, u_new):
    """A part's (sx, sxx) with point u_old removed, then u_new added (``stats_add`` twice, the same arithmetic):
    new arrays."""
    sx, sxx = sx.copy(), sxx.copy()
    _add_point(sx, sxx, u_old, -1)
    _add_point(sx, sxx, u_new, 1)
    return sx, sxx


@njit(cache=True)
def _pred(u0, u1, label, n, sx, sxx, counts, base, nw):
    """log p(u, label | part) (5.15 x 5.16); ``base`` = the part's own NW marginal."""
    beta, nl = nw[3], counts.shape[0]
    lp = nw_log_ml(n + 1, sx[0] + u0, sx[1] + u1, sxx[0, 0] + u0 * u0, sxx[0, 1] + u0 * u1, sxx[1, 1] + u1 * u1,
                   nw) - base
    return lp + math.log(counts[label] + beta) - math.log(n + nl * beta)


@njit(cache=True)
def log_pred(u, labels, n, sx, sxx, counts, nw):
    """log p(u_o, omega_o | part k) for objects o (rows) and parts k (columns): (5.15) x (5.16)."""
    out = np.empty((u.shape[0], n.shape[0]))
    for k in range(n.shape[0]):
        base = nw_log_ml(n[k], sx[k, 0], sx[k, 1], sxx[k, 0, 0], sxx[k, 0, 1], sxx[k, 1, 1], nw)
        for o in range(u.shape[0]):
            out[o, k] = _pred(u[o, 0], u[o, 1], labels[o], n[k], sx[k], sxx[k], counts[k], base, nw)
    return out


@njit(cache=True)
def log_pred_new(u, nw):
    """log NW marginal (5.15) of each single point u_o: its predictive under a new part (labels apart)."""
    out = np.empty(u.shape[0])
    for o in range(u.shape[0]):
        out[o] = nw_log_ml(1.0, u[o, 0], u[o, 1], u[o, 0] * u[o, 0], u[o, 0] * u[o, 1], u[o, 1] * u[o, 1], nw)
    return out


@njit(cache=True)
def cover_frame(xy, cx, cy, theta):
    """u = R(theta)^T (x - c) of each row of xy (``models.scene.to_cover_frame``)."""
    c, s = math.cos(theta), math.sin(theta)
    u = np.empty(xy.shape)
    for o in range(xy.shape[0]):
        dx, dy = xy[o, 0] - cx, xy[o, 1] - cy
        u[o, 0] = dx * c + dy * s
        u[o, 1] = dx * -s + dy * c
    return u


@njit(cache=True)
def logsumexp(x):
    """log sum exp of a 1-D array; -inf when empty."""
    if x.shape[0] == 0:
        return -np.inf
    m = np.max(x)
    if not np.isfinite(m):
        m = 0.0
    total = 0.0
    for v in x:
        total += math.exp(v - m)
    return math.log(total) + m


@njit(cache=True)
def categorical(logw, r):
    """Index drawn with probabilities proportional to exp(logw), given a uniform draw r on [0, 1)."""
    m = np.max(logw)
    w = np.exp(logw - m)
    target = r * np.sum(w)
    acc = 0.0
    for i in range(w.shape[0]):
        acc += w[i]
        if acc > target:
            return i
    return w.shape[0] - 1


@njit(cache=True)
def birth_table(xy, labels, cx, cy, theta, n, sx, sxx, counts, n_t, c_p, log_new, log_l, log_noise, nw):
    """The birth proposal's association options (Sec. 5.1.2.7) for noise objects xy (rows): log weights of the
    type's K parts (IBP 5.13 x predictive), of a new part (IBP weight ``log_new`` (5.14) x predictive, labels
    uniform: ``log_l`` = log L) and of noise, shape (E, K + 2); and the order of the objects by distance to
    (cx, cy), ties by row."""
    e, k = xy.shape[0], n.shape[0]
    u = cover_frame(xy, cx, cy, theta)
    out = np.empty((e, k + 2))
    out[:, :k] = log_pred(u, labels, n, sx, sxx, counts, nw)
    for j in range(k):
        out[:, j] += math.log(n[j] / (n_t + c_p))
    out[:, k] = log_new + (log_pred_new(u, nw) - log_l)
    out[:, k + 1] = log_noise
    d2 = (xy[:, 0] - cx) ** 2 + (xy[:, 1] - cy) ** 2
    return out, np.argsort(d2, kind="mergesort")


@njit(cache=True)
def assoc_walk(table, order, r, fixed):
    """Offer the objects in ``order`` to the options of ``table`` (``birth_table``), an existing part once at
    most: choice i is drawn with uniform r[i] where fixed[i] < 0, else is fixed[i]. Returns (choices, log q)."""
    k = table.shape[1] - 2
    free = np.ones(k + 2, dtype=np.bool_)
    choices = np.empty(order.shape[0], dtype=np.int64)
    log_q = 0.0
    for i in range(order.shape[0]):
        w = np.where(free, table[order[i]], -np.inf)
        w -= logsumexp(w)
        c = categorical(w, r[i]) if fixed[i] < 0 else fixed[i]
        log_q += w[c]
        if c < k:
            free[c] = False
        choices[i] = c
    return choices, log_q


@njit(cache=True)
def gibbs_pred(xy, labels, cx, cy, theta, drop, n, sx, sxx, counts, nw):
    """log p(u_o, omega_o | part) (5.15 x 5.16) of the objects xy (rows) under one part whose statistics
    (n, sx, sxx, counts) include row ``drop`` (none when negative), which is taken out first (5.20)."""
    u = cover_frame(xy, cx, cy, theta)
    if drop >= 0:
        ud = u[drop]
        n, sx, sxx, counts = n - 1, sx - ud, sxx - np.outer(ud, ud), counts.copy()
        counts[labels[drop]] -= 1
    base = nw_log_ml(n, sx[0], sx[1], sxx[0, 0], sxx[0, 1], sxx[1, 1], nw)
    out = np.empty(xy.shape[0])
    for o in range(xy.shape[0]):
        out[o] = _pred(u[o, 0], u[o, 1], labels[o], n, sx, sxx, counts, base, nw)
    return out


@njit(cache=True)
def object_log_q(xy, cx, cy, var, log_norm):
    """log sum_e N((cx, cy) | x_e, var I) over the rows of xy: the object mode of the birth proposal's pose."""
    g = np.empty(xy.shape[0])
    for e in range(xy.shape[0]):
        g[e] = -0.5 * ((xy[e, 0] - cx) ** 2 + (xy[e, 1] - cy) ** 2) / var - log_norm
    return logsumexp(g)


@njit(cache=True)
def match_log_q(pair_t, logpm, centre, theta, t, cx, cy, th, var, log_norm, kappa, log_vm_norm):
    """log sum_{e, q of type t} p_m(q | e) N((cx, cy) | centre, var I) vonMises(th | theta, kappa) over the
    matching mode's ``match`` arrays (5.22); -inf when type t has no pair."""
    g = np.empty(logpm.shape[0] * logpm.shape[1])
    m = 0
    for e in range(logpm.shape[0]):
        for q in range(logpm.shape[1]):
            if pair_t[q] == t:
                d2 = (cx - centre[e, q, 0]) ** 2 + (cy - centre[e, q, 1]) ** 2
                g[m] = logpm[e, q] + (-0.5 * d2 / var - log_norm
                                      + (kappa * (math.cos(th - theta[e, q]) - 1.0) - log_vm_norm))
                m += 1
    return logsumexp(g[:m]) if m else -np.inf


_wrap = njit(cache=True)(wrap_angle)  # ``spatialzoo.numeric.wrap_angle``, compiled


@njit(cache=True)
def match(xy, labels, rows, k0, beta, sigma):
    """The matching mode of the birth proposal (5.22) for noise objects xy (E >= 2 rows): every ordered pair
    (a, b) of parts of one type against each object e and its nearest noise neighbour. ``rows``: one per part,
    (type id, part id, n, sx (2), label counts (L)), a type's parts consecutive. Returns (pair type ids, part
    ids a, b (Q,), log match probabilities normalised per object (E, Q), centres (E, Q, 2), angles (E, Q))."""
    e_n, p_n, nl = xy.shape[0], rows.shape[0], rows.shape[1] - 5
    nn, dist_x, angle_x = np.empty(e_n, dtype=np.int64), np.empty(e_n), np.empty(e_n)
    cos_x, sin_x, mid_x = np.empty(e_n), np.empty(e_n), np.empty((e_n, 2))
    for e in range(e_n):  # nearest noise neighbour (ties: lowest index) and the offset to it
        best = np.inf
        for f in range(e_n):
            if f != e:
                dist = math.sqrt((xy[e, 0] - xy[f, 0]) ** 2 + (xy[e, 1] - xy[f, 1]) ** 2)
                if dist < best:
                    best, nn[e] = dist, f
        dx0, dx1 = xy[nn[e], 0] - xy[e, 0], xy[nn[e], 1] - xy[e, 1]
        dist_x[e], angle_x[e] = math.sqrt(dx0 * dx0 + dx1 * dx1), math.atan2(dx1, dx0)
        cos_x[e], sin_x[e] = math.cos(angle_x[e]), math.sin(angle_x[e])
        mid_x[e, 0], mid_x[e, 1] = 0.5 * (xy[e, 0] + xy[nn[e], 0]), 0.5 * (xy[e, 1] + xy[nn[e], 1])
    mu, logm = np.empty((p_n, 2)), np.empty((p_n, nl))  # predictive means and log label predictives (5.16)
    ends = np.empty(p_n, dtype=np.int64)  # the end of each part's type's rows
    q_n = 0
    for a in range(p_n - 1, -1, -1):
        n = rows[a, 2]
        mu[a, 0], mu[a, 1] = rows[a, 3] / (k0 + n), rows[a, 4] / (k0 + n)
        norm = math.log(n + nl * beta)
        for lab in range(nl):
            logm[a, lab] = math.log(rows[a, 5 + lab] + beta) - norm
        ends[a] = ends[a + 1] if a + 1 < p_n and rows[a + 1, 0] == rows[a, 0] else a + 1
    starts = np.empty(p_n, dtype=np.int64)
    for a in range(p_n):
        starts[a] = starts[a - 1] if a > 0 and rows[a - 1, 0] == rows[a, 0] else a
        q_n += ends[a] - starts[a] - 1
    pair_t, pa, pb = np.empty(q_n, np.int64), np.empty(q_n, np.int64), np.empty(q_n, np.int64)
    logpm, centre, theta = np.empty((e_n, q_n)), np.empty((e_n, q_n, 2)), np.empty((e_n, q_n))
    q = 0
    for a in range(p_n):
        for b in range(starts[a], ends[a]):
            if a == b:
                continue
            pair_t[q], pa[q], pb[q] = int(rows[a, 0]), int(rows[a, 1]), int(rows[b, 1])
            d0, d1 = mu[b, 0] - mu[a, 0], mu[b, 1] - mu[a, 1]
            norm_mu, angle_mu = math.sqrt(d0 * d0 + d1 * d1), math.atan2(d1, d0)
            cos_mu, sin_mu = math.cos(angle_mu), math.sin(angle_mu)
            mid0, mid1 = 0.5 * (mu[a, 0] + mu[b, 0]), 0.5 * (mu[a, 1] + mu[b, 1])
            for e in range(e_n):
                resid = dist_x[e] - norm_mu
                logpm[e, q] = -0.5 * (resid / sigma) ** 2 + logm[a, labels[e]] + logm[b, labels[nn[e]]]
                theta[e, q] = _wrap(angle_x[e] - angle_mu)
                c = cos_x[e] * cos_mu + sin_x[e] * sin_mu  # cos and sin of that angle (sum formulas)
                s = sin_x[e] * cos_mu - cos_x[e] * sin_mu
                centre[e, q, 0] = mid_x[e, 0] - (c * mid0 - s * mid1)
                centre[e, q, 1] = mid_x[e, 1] - (s * mid0 + c * mid1)
            q += 1
    for e in range(e_n):
        logpm[e] -= logsumexp(logpm[e])
    return pair_t, pa, pb, logpm, centre, theta


@njit(cache=True)
def laplace_fit(x, mu, prec, iterations):
    """Mode and Gauss-Newton Hessian of sum_i r_i^T P_i r_i / 2, r_i = R(theta)^T (x_i - c) - mu_i, started at
    the weighted Procrustes fit (weights tr P_i) of R(theta) mu_i + c onto x_i (``inference.scene_pose``)."""
    m = x.shape[0]
    w = np.empty(m)
    for i in range(m):
        w[i] = prec[i, 0, 0] + prec[i, 1, 1]
    ws = w.sum()
    xb0, xb1, mb0, mb1 = 0.0, 0.0, 0.0, 0.0
    for i in range(m):
        xb0 += w[i] * x[i, 0] / ws
        xb1 += w[i] * x[i, 1] / ws
        mb0 += w[i] * mu[i, 0] / ws
        mb1 += w[i] * mu[i, 1] / ws
    cross, dot = 0.0, 0.0
    for i in range(m):
        dm0, dm1, dx0, dx1 = mu[i, 0] - mb0, mu[i, 1] - mb1, x[i, 0] - xb0, x[i, 1] - xb1
        cross += w[i] * (dm0 * dx1 - dm1 * dx0)
        dot += w[i] * (dm0 * dx0 + dm1 * dx1)
    th = math.atan2(cross, dot)
    p = np.array([xb0 - (math.cos(th) * mb0 - math.sin(th) * mb1), xb1 - (math.sin(th) * mb0 + math.cos(th) * mb1), th])
    hess, grad = np.zeros((3, 3)), np.zeros(3)
    jac, pj = np.empty((2, 3)), np.empty((2, 3))
    for it in range(iterations + 1):
        c, s = math.cos(p[2]), math.sin(p[2])
        hess[:, :] = 0.0
        grad[:] = 0.0
        for i in range(m):
            d0, d1 = x[i, 0] - p[0], x[i, 1] - p[1]
            r0 = c * d0 + s * d1 - mu[i, 0]
            r1 = -s * d0 + c * d1 - mu[i, 1]
            jac[0, 0], jac[0, 1], jac[0, 2] = -c, -s, -s * d0 + c * d1
            jac[1, 0], jac[1, 1], jac[1, 2] = s, -c, -c * d0 - s * d1
            for b in range(3):  # pj = P_i J (scalar loops: BLAS calls on 2 x 3 blocks cost more than the sums)
                pj[0, b] = prec[i, 0, 0] * jac[0, b] + prec[i, 0, 1] * jac[1, b]
                pj[1, b] = prec[i, 1, 0] * jac[0, b] + prec[i, 1, 1] * jac[1, b]
            for a in range(3):
                for b in range(3):
                    hess[a, b] += jac[0, a] * pj[0, b] + jac[1, a] * pj[1, b]
                grad[a] += pj[0, a] * r0 + pj[1, a] * r1
        if it == iterations:
            break
        p = p - np.linalg.solve(hess, grad)
    return p, hess


@njit(cache=True)
def allocation(cols, u, labels, start, n_p, n_l, uniforms, target, pseudo, nw):
    """The sequential allocation of ``scene_merge._allocation``: instance r owns rows start[r]:start[r + 1] of
    (part column ``cols``, relative position ``u``, label ``labels``); r = 0 seeds group 0, r = 1 group 1, and
    r >= 2 join group g with probability proportional to (group size) x (activation predictive of the parts it
    uses and leaves, ``pseudo`` pseudo-counts) x its objects' 5.15-5.16 predictives under group g's parts so far.
    Draws with ``uniforms[r - 2]`` or scores ``target[r]`` (when target[0] >= 0). Returns (groups, log q)."""
    n_r = start.shape[0] - 1
    n = np.zeros((2, n_p))
    sx = np.zeros((2, n_p, 2))
    sxx = np.zeros((2, n_p, 2, 2))
    counts = np.zeros((2, n_p, n_l))
    size = np.zeros(2)
    groups = np.empty(n_r, dtype=np.int64)
    used = np.zeros(n_p, dtype=np.bool_)
    logw = np.empty(2)
    log_q = 0.0
    for r in range(n_r):
        if r < 2:
            g = r
        else:
            used[:] = False
            for o in range(start[r], start[r + 1]):
                used[cols[o]] = True
            for h in range(2):
                logw[h] = math.log(size[h])
                s_used, s_free = 0.0, 0.0
                for k in range(n_p):
                    act = (n[h, k] + pseudo) / (size[h] + 2 * pseudo)
                    if used[k]:
                        s_used += math.log(act)
                    else:
                        s_free += math.log1p(-act)
                logw[h] += s_used + s_free
                if start[r + 1] > start[r]:
                    lp = 0.0
                    for o in range(start[r], start[r + 1]):
                        k = cols[o]
                        base = nw_log_ml(n[h, k], sx[h, k, 0], sx[h, k, 1], sxx[h, k, 0, 0], sxx[h, k, 0, 1],
                                         sxx[h, k, 1, 1], nw)
                        lp += _pred(u[o, 0], u[o, 1], labels[o], n[h, k], sx[h, k], sxx[h, k], counts[h, k], base,
                                    nw)
                    logw[h] += lp
            logw -= logsumexp(logw)
            g = target[r] if target[0] >= 0 else categorical(logw, uniforms[r - 2])
            log_q += logw[g]
        groups[r] = g
        for o in range(start[r], start[r + 1]):
            k = cols[o]
            n[g, k] += 1
            for a in range(2):
                sx[g, k, a] += u[o, a]
                for b in range(2):
                    sxx[g, k, a, b] += u[o, a] * u[o, b]
            counts[g, k, labels[o]] += 1
        size[g] += 1
    return groups, log_q


@njit(cache=True)
def typed_association(base, log_new, means, xy, uniforms, fixed, geometry_sd):
    """The association step of ``scene_retype.typed_as``: objects r (rows of ``xy``, in order) each choose a new
    part (column 0) or a free existing part c + 1 with log weight base[r, c] (activation x label predictive)
    minus the squared mismatch, over the objects already placed in parts, of their distance to object r and the
    distance of their parts' means (``means``) to part c's (sd ``geometry_sd``). Draws with ``uniforms[r]`` or
    scores ``fixed[r]`` (when fixed[0] >= 0). Returns (choices, log q)."""
    n_o, n_p = base.shape
    free = np.ones(n_p, dtype=np.bool_)
    placed_o = np.empty(n_o, dtype=np.int64)
    placed_c = np.empty(n_o, dtype=np.int64)
    n_placed = 0
    choices = np.empty(n_o, dtype=np.int64)
    w = np.empty(n_p + 1)
    log_q = 0.0
    for r in range(n_o):
        w[0] = log_new
        for c in range(n_p):
            geo = 0.0
            for q in range(n_placed):
                o2, c2 = placed_o[q], placed_c[q]
                d_obj = math.hypot(xy[r, 0] - xy[o2, 0], xy[r, 1] - xy[o2, 1])
                d0, d1 = means[c, 0] - means[c2, 0], means[c, 1] - means[c2, 1]
                geo -= 0.5 * ((d_obj - math.sqrt(d0 * d0 + d1 * d1)) / geometry_sd) ** 2
            w[c + 1] = base[r, c] + geo if free[c] else -np.inf
        w -= logsumexp(w)
        c = fixed[r] if fixed[0] >= 0 else categorical(w, uniforms[r])
        log_q += w[c]
        choices[r] = c
        if c > 0:
            free[c - 1] = False
            placed_o[n_placed], placed_c[n_placed] = r, c - 1
            n_placed += 1
    return choices, log_q


@njit(cache=True)
def predictive_gaussians(n, sx, sxx, k0, v0, t0):
    """Mean and precision of the Gaussian with the mean and covariance of the 5.15 predictive t (Appendix A.7,
    mu0 = 0, T0 = t0 I) of each part (rows of n, sx, sxx); where df <= 2 (no finite covariance), three times its
    scale (``scene_pose.predictive_gaussians``)."""
    m = n.shape[0]
    mu, prec = np.empty((m, 2)), np.empty((m, 2, 2))
    for a in range(m):
        kn = k0 + n[a]
        m0, m1 = sx[a, 0] / kn, sx[a, 1] / kn
        df = v0 + n[a] - 1
        f = (kn + 1) / (kn * df) * (df / (df - 2) if df > 2 else 3.0)
        c00 = (t0 + sxx[a, 0, 0] - kn * m0 * m0) * f
        c01 = (sxx[a, 0, 1] - kn * m0 * m1) * f
        c11 = (t0 + sxx[a, 1, 1] - kn * m1 * m1) * f
        det = c00 * c11 - c01 * c01
        mu[a, 0], mu[a, 1] = m0, m1
        prec[a, 0, 0], prec[a, 0, 1], prec[a, 1, 0], prec[a, 1, 1] = c11 / det, -c01 / det, -c01 / det, c00 / det
    return mu, prec


@njit(cache=True)
def _cholesky(a):
    """(lower Cholesky factor of the small symmetric matrix a, True), or (partial factor, False) when a is not
    positive definite or not finite."""
    d = a.shape[0]
    low = np.zeros((d, d))
    for i in range(d):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            if i == j:
                if not s > 0.0:
                    return low, False
                low[i, i] = math.sqrt(s)
            else:
                low[i, j] = s / low[j, j]
    return low, True


@njit(cache=True)
def _inverse_from_cholesky(low):
    """A^-1 = L^-T L^-1 from A's lower Cholesky factor L."""
    d = low.shape[0]
    inv_low = np.zeros((d, d))
    for i in range(d):
        inv_low[i, i] = 1.0 / low[i, i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s -= low[i, k] * inv_low[k, j]
            inv_low[i, j] = s / low[i, i]
    return inv_low.T @ inv_low


@njit(cache=True)
def _log_norm(low):
    d = low.shape[0]
    out = -0.5 * d * math.log(2 * math.pi)
    for i in range(d):
        out -= math.log(low[i, i])
    return out


@njit(cache=True)
def laplace_full(hess, inflate, max_theta_sd):
    """The full (c, theta) proposal of ``scene_pose.Laplace`` from the Gauss-Newton Hessian: (ok, Cholesky
    factor of INFLATE^2 H^-1, log normaliser); ok is False when H is not positive definite or the angle's sd
    (times ``inflate``) reaches ``max_theta_sd``."""
    low, ok = _cholesky(hess)
    if not ok:
        return False, low, 0.0
    cov = _inverse_from_cholesky(low)
    if not (np.all(np.isfinite(cov)) and math.sqrt(cov[2, 2]) * inflate < max_theta_sd):
        return False, low, 0.0
    low, ok = _cholesky(cov * inflate**2)
    return ok, low, _log_norm(low) if ok else 0.0


@njit(cache=True)
def laplace_given_angle(x, mu, prec, theta, inflate):
    """The centre's proposal of ``scene_pose.Laplace`` given the angle: the Gaussian conditional of
    sum_i r_i^T P_i r_i / 2 (r_i = R^T (x_i - c) - mu_i), its covariance inflated: (mean, Cholesky factor,
    log normaliser); ok False when the summed precision is not positive definite."""
    c, s = math.cos(theta), math.sin(theta)
    w = np.zeros((2, 2))
    b = np.zeros(2)
    for i in range(x.shape[0]):
        p = prec[i]
        # R P R^T with R = [[c, -s], [s, c]]
        a00 = c * c * p[0, 0] - 2 * c * s * p[0, 1] + s * s * p[1, 1]
        a01 = c * s * (p[0, 0] - p[1, 1]) + (c * c - s * s) * p[0, 1]
        a11 = s * s * p[0, 0] + 2 * c * s * p[0, 1] + c * c * p[1, 1]
        r0 = x[i, 0] - (c * mu[i, 0] - s * mu[i, 1])
        r1 = x[i, 1] - (s * mu[i, 0] + c * mu[i, 1])
        w[0, 0] += a00
        w[0, 1] += a01
        w[1, 0] += a01
        w[1, 1] += a11
        b[0] += a00 * r0 + a01 * r1
        b[1] += a01 * r0 + a11 * r1
    low, ok = _cholesky(w)
    if not ok:
        return np.zeros(2), low, 0.0, False
    cov = _inverse_from_cholesky(low)
    mean = cov @ b
    low, ok = _cholesky(cov * inflate**2)
    return mean, low, _log_norm(low) if ok else 0.0, ok


@njit(cache=True)
def laplace_log_q(p0, p1, p2, mean, low, log_norm):
    """log density of the pose (p0, p1, p2) under N(mean, L L^T): over (c, theta), the angle's density summed
    over the wraps -2..2 (len(mean) 3), or over the centre alone (len(mean) 2)."""
    z0 = (p0 - mean[0]) / low[0, 0]
    z1 = (p1 - mean[1] - low[1, 0] * z0) / low[1, 1]
    if mean.shape[0] == 2:
        return log_norm - 0.5 * (z0 * z0 + z1 * z1)
    vals = np.empty(5)
    base = _wrap(p2 - mean[2])
    for w in range(5):
        z2 = (base + 2 * math.pi * (w - 2) - low[2, 0] * z0 - low[2, 1] * z1) / low[2, 2]
        vals[w] = -0.5 * (z0 * z0 + z1 * z1 + z2 * z2)
    return log_norm + logsumexp(vals)
