"""The compiled kernels of the exact scene sampler (inference/_scene_kernels.py) against their numpy references:
models/scene.py and models/conjugate.py (5.15, 5.16, Appendix A.1) and the sampler's former numpy expressions."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import i0e
from scipy.special import logsumexp as sp_logsumexp

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.models import conjugate
from spatialzoo.models import scene as M
from spatialzoo.numeric import wrap_angle

CFG = M.SceneConfig()
NW = I.nw_args(CFG)
L = 5
SIZES = (0, 1, 2, 7, 30, 4095, 4096, 5000)  # the gamma table of models/scene.py holds n < 4096


def _part(rng, n):
    """(n, sx, sxx, counts) of n points around a random mean with random labels."""
    u = rng.normal(rng.normal(0, 0.1, 2), 0.03, size=(n, 2))
    return float(n), u.sum(0), u.T @ u, np.bincount(rng.integers(L, size=n), minlength=L).astype(float)


def _nw_ref(n, sx, sxx, cfg):
    """The jax reference (models.conjugate) of the 2-D normal-Wishart log marginal, broadcast over parts."""
    return np.asarray(conjugate.nw_log_marginal(cfg.nw, jnp.asarray(n, dtype=float), jnp.asarray(sx, dtype=float),
                                                jnp.asarray(sxx, dtype=float)))


def _parts(rng, sizes=SIZES):
    n, sx, sxx, counts = zip(*(_part(rng, m) for m in sizes))
    return np.array(n), np.array(sx), np.array(sxx), np.array(counts)


def test_nw_marginal_and_part_marginal_equal_the_jax_references():
    rng = np.random.default_rng(0)
    for m in SIZES:
        n, sx, sxx, counts = _part(rng, m)
        ref = float(_nw_ref(n, sx, sxx, CFG))
        got = K.nw_log_ml(n, sx[0], sx[1], sxx[0, 0], sxx[0, 1], sxx[1, 1], NW)
        assert got == pytest.approx(ref, rel=1e-10, abs=1e-9)
        lab = float(conjugate.dirmult_log_marginal(jnp.asarray(counts), CFG.label_beta))
        assert I._part_log_ml(int(m), sx, sxx, counts, CFG) == pytest.approx(ref + lab, rel=1e-12, abs=1e-10)


def _pred_reference(u, labels, n, sx, sxx, counts):
    """log p(u_o, omega_o | part k) (5.15 x 5.16) as a ratio of numpy marginals, (objects, parts)."""
    uu = u[:, None, :, None] * u[:, None, None, :]
    return (_nw_ref(n + 1, sx + u[:, None], sxx + uu, CFG) - _nw_ref(n, sx, sxx, CFG)
            + np.log(counts[:, labels].T + CFG.label_beta) - np.log(n + L * CFG.label_beta))


def test_predictives_equal_ratios_of_reference_marginals():
    rng = np.random.default_rng(1)
    n, sx, sxx, counts = _parts(rng)
    u, labels = rng.normal(0, 0.1, size=(6, 2)), rng.integers(L, size=6)
    ref = _pred_reference(u, labels, n, sx, sxx, counts)
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(K.log_pred(u, labels, n, sx, sxx, counts, NW), ref, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(I.log_pred(I.Problem(None, CFG, (), ()), u, labels, n, sx, sxx, counts), ref,
                               rtol=1e-12, atol=1e-10)
    ref_new = _nw_ref(np.ones(6), u, u[:, :, None] * u[:, None, :], CFG)
    np.testing.assert_allclose(K.log_pred_new(u, NW), ref_new, rtol=1e-12, atol=1e-12)
    k = 3  # Gibbs (5.20): part k plus the object of row 2, which the kernel takes out first
    xy, pose = rng.normal(0, 0.3, size=(6, 2)), (0.1, -0.2, 2.0)
    v = M.to_cover_frame(xy, pose)
    ref = _pred_reference(v, labels, n[k : k + 1], sx[k : k + 1], sxx[k : k + 1], counts[k : k + 1])[:, 0]
    got = K.gibbs_pred(xy, labels, *pose, 2, n[k] + 1, sx[k] + v[2], sxx[k] + np.outer(v[2], v[2]),
                       counts[k] + np.eye(L)[labels[2]], NW)
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-10)


def test_geometry_statistics_and_logsumexp_equal_numpy():
    rng = np.random.default_rng(2)
    xy, pose = rng.normal(0, 0.5, size=(7, 2)), (0.3, 0.1, -2.5)
    np.testing.assert_allclose(K.cover_frame(xy, *pose), M.to_cover_frame(xy, pose), rtol=1e-14, atol=1e-15)
    _, sx, sxx, counts = _part(rng, 4)
    u = xy[0]
    for sign in (1, -1):
        got = K.stats_add(sx, sxx, counts, u, 2, sign)
        for g, r in zip(got, (sx + sign * u, sxx + sign * np.outer(u, u), counts + sign * np.eye(L)[2])):
            np.testing.assert_array_equal(g, r)
    removed = K.stats_add(sx, sxx, counts, u, 2, -1)  # a pose move: Edit.replace's one step is bit-identical
    moved = K.stats_add(*removed, xy[1], 2, 1)
    for g, r in zip(K.stats_move(sx, sxx, u, xy[1]), moved):
        np.testing.assert_array_equal(g, r)
    for x in (np.zeros(0), np.array([-np.inf, -np.inf]), np.array([-np.inf, 3.0]), rng.normal(0, 30, 40)):
        assert K.logsumexp(x) == pytest.approx(sp_logsumexp(x) if len(x) else -np.inf, rel=1e-14)


def test_categorical_inverts_the_cumulative_weights():
    """Options of zero weight (first, middle, last) are never drawn, not even at r = 0 or r -> 1."""
    rng = np.random.default_rng(3)
    logw = np.r_[-np.inf, rng.normal(0, 2, 3), -np.inf, rng.normal(0, 2, 3), -np.inf]
    cw = np.cumsum(np.exp(logw - logw.max()))
    for r in np.r_[rng.random(200), 0.0, 1 - 1e-16]:
        assert K.categorical(logw, r) == min(np.searchsorted(cw, r * cw[-1], side="right"), len(cw) - 1)
    assert (K.categorical(logw, 0.0), K.categorical(logw, 1 - 1e-16)) == (1, 7)


def _walk_reference(base, order, r, fixed):
    """The former numpy loop of ``_associations``."""
    free = np.ones(base.shape[1], dtype=bool)
    choices, log_q = [], 0.0
    for i, o in enumerate(order):
        w = np.where(free, base[o], -np.inf)
        w -= sp_logsumexp(w)
        p = np.exp(w - w.max())
        c = min(np.searchsorted(np.cumsum(p), r[i] * p.sum(), side="right"), len(w) - 1) if fixed[i] < 0 \
            else fixed[i]
        log_q += w[c]
        free[c] = c >= base.shape[1] - 2
        choices.append(c)
    return choices, log_q


def test_birth_table_and_association_walk_equal_numpy():
    rng = np.random.default_rng(4)
    n, sx, sxx, counts = _parts(rng, (1, 3, 4096, 6))
    xy, labels, pose = rng.normal(0, 0.2, size=(5, 2)), rng.integers(L, size=5), (0.0, 0.0, 0.7)
    xy[3] = -xy[1]  # a tie in distance to the pose: the lower row first
    n_t, c_p, log_noise = 8.0, CFG.c_p, -1.3
    log_new = math.log(c_p * CFG.alpha_p / (n_t + c_p))
    base, order = K.birth_table(xy, labels, *pose, n, sx, sxx, counts, n_t, c_p, log_new, math.log(L),
                                log_noise, NW)
    u = M.to_cover_frame(xy, pose)
    ref = np.column_stack([np.log(n / (n_t + c_p)) + _pred_reference(u, labels, n, sx, sxx, counts),
                           log_new + (_nw_ref(np.ones(5), u, u[:, :, None] * u[:, None, :], CFG)
                                      - math.log(L)), np.full(5, log_noise)])
    np.testing.assert_allclose(base, ref, rtol=1e-12, atol=1e-10)
    np.testing.assert_array_equal(order, np.lexsort((np.arange(5), np.sum((xy - pose[:2]) ** 2, axis=1))))
    r = rng.random(5)
    for fixed in (np.full(5, -1), np.array([0, 4, 5, 0, 1])):  # sampled, then scored (part 0 twice: -inf)
        choices, log_q = K.assoc_walk(base, order, r, fixed)
        ref_choices, ref_q = _walk_reference(base, order, r, fixed)
        assert choices.tolist() == ref_choices
        assert log_q == pytest.approx(ref_q, rel=1e-12, abs=1e-12)


def _match_reference(xy, labels, parts, sigma):
    """The former numpy matching-mode arrays of ``_birth_context``; parts: [(type, ids, n, sx, counts)]."""
    k0, beta = CFG.nw_kappa0, CFG.label_beta
    pair_t, pa, pb, mu_a, mu_b, lab_a, lab_b = [], [], [], [], [], [], []
    for t, ids, n, sx, counts in parts:
        mu = sx / (k0 + n)[:, None]
        logm = np.log(counts + beta) - np.log(n + L * beta)[:, None]
        a, b = np.nonzero(~np.eye(len(ids), dtype=bool))
        for out, v in zip((pair_t, pa, pb, mu_a, mu_b, lab_a, lab_b),
                          (np.full(len(a), t), ids[a], ids[b], mu[a], mu[b], logm[a], logm[b])):
            out.append(v)
    pair_t, pa, pb, mu_a, mu_b, lab_a, lab_b = map(np.concatenate, (pair_t, pa, pb, mu_a, mu_b, lab_a, lab_b))
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    nn = np.argmin(dist, axis=1)
    dx, dmu = xy[nn] - xy, mu_b - mu_a
    resid = np.linalg.norm(dx, axis=1)[:, None] - np.linalg.norm(dmu, axis=1)[None]
    logpm = -0.5 * (resid / sigma) ** 2 + lab_a[:, labels].T + lab_b[:, labels[nn]].T
    logpm -= sp_logsumexp(logpm, axis=1, keepdims=True)
    theta = wrap_angle(np.arctan2(dx[:, 1], dx[:, 0])[:, None] - np.arctan2(dmu[:, 1], dmu[:, 0])[None])
    mid_x, mid_mu = 0.5 * (xy + xy[nn]), 0.5 * (mu_a + mu_b)
    c, sn = np.cos(theta), np.sin(theta)
    centre = np.stack([mid_x[:, None, 0] - (c * mid_mu[None, :, 0] - sn * mid_mu[None, :, 1]),
                       mid_x[:, None, 1] - (sn * mid_mu[None, :, 0] + c * mid_mu[None, :, 1])], axis=-1)
    return pair_t, pa, pb, logpm, centre, theta


def test_matching_mode_and_its_density_equal_numpy():
    rng = np.random.default_rng(5)
    parts = []
    for t, sizes in ((4, (2, 5)), (0, (1, 3, 4096)), (7, (6, 2, 2, 9))):
        n, sx, _, counts = _parts(rng, sizes)
        parts.append((t, rng.permutation(10)[: len(sizes)], n, sx, counts))
    xy, labels = rng.normal(0, 0.3, size=(6, 2)), rng.integers(L, size=6)
    rows = np.concatenate([np.column_stack([np.full(len(ids), t), ids, n, sx, c]) for t, ids, n, sx, c in parts])
    got = K.match(xy, labels, rows, CFG.nw_kappa0, CFG.label_beta, CFG.match_sigma)
    ref = _match_reference(xy, labels, parts, CFG.match_sigma)
    assert all(np.isfinite(r).all() for r in ref)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-12)
    pair_t, _, _, logpm, centre, theta = got
    cx, cy, th = 0.02, -0.1, 1.0
    var, kappa = CFG.birth_match_sd**2, CFG.birth_match_kappa
    for t in (4, 0, 7, 3):
        sel = pair_t == t
        d2 = np.sum((np.array([cx, cy]) - centre[:, sel]) ** 2, axis=-1)
        g = (-0.5 * d2 / var - math.log(2 * math.pi * var)
             + kappa * (np.cos(th - theta[:, sel]) - 1.0) - math.log(2 * math.pi * i0e(kappa)))
        ref = sp_logsumexp(logpm[:, sel] + g) if sel.any() else -np.inf
        got = K.match_log_q(pair_t, logpm, centre, theta, t, cx, cy, th, var, math.log(2 * math.pi * var), kappa,
                            math.log(2 * math.pi * i0e(kappa)))
        assert got == pytest.approx(ref, rel=1e-12, abs=1e-12)
    var = CFG.birth_object_sd**2
    g = -0.5 * np.sum((xy - [cx, cy]) ** 2, axis=1) / var - math.log(2 * math.pi * var)
    assert K.object_log_q(xy, cx, cy, var, math.log(2 * math.pi * var)) == pytest.approx(sp_logsumexp(g),
                                                                                         rel=1e-13)


def test_scalar_structure_terms_equal_their_scipy_forms():
    """``M.ibp_structure_term`` and ``M.crp_term`` (scalar math, on every move) against the betaln / gammaln
    forms of 5.12-5.14."""
    from scipy.special import betaln, gammaln

    rng = np.random.default_rng(6)
    for _ in range(10):
        n_inst = int(rng.integers(1, 40))
        m = rng.integers(1, n_inst + 1, size=rng.integers(0, 6)).tolist()
        ref = (len(m) * math.log(CFG.c_p * CFG.alpha_p) - CFG.alpha_p * np.sum(CFG.c_p / (np.arange(n_inst) + CFG.c_p))
               + np.sum(betaln(np.asarray(m, float), n_inst - np.asarray(m, float) + CFG.c_p)))
        assert M.ibp_structure_term(n_inst, m, CFG.alpha_p, CFG.c_p) == pytest.approx(ref, rel=1e-12, abs=1e-10)
        sizes = rng.integers(1, 30, size=rng.integers(0, 8)).tolist()
        ref = (len(sizes) * math.log(CFG.alpha_t) + gammaln(np.asarray(sizes, float)).sum() + gammaln(CFG.alpha_t)
               - gammaln(CFG.alpha_t + sum(sizes))) if sizes else 0.0
        assert M.crp_term(sizes, CFG.alpha_t) == pytest.approx(ref, rel=1e-12, abs=1e-10)


# --- the Laplace fit of the pose proposal (inference/scene_pose.py) against a numpy reference ---------------

def _rt(theta):
    """R(theta)^T and its derivative in theta."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]]), np.array([[-s, c], [-c, -s]])


def _gauss_newton(x, mu, prec, pose, iterations=3):
    """Mode and Hessian of sum_i r_i^T P_i r_i / 2, r_i = R(theta)^T (x_i - c) - mu_i, from ``pose``."""
    p = np.array(pose, dtype=float)
    for _ in range(iterations + 1):
        rt, drt = _rt(p[2])
        d = x - p[:2]
        r = d @ rt.T - mu
        jac = np.concatenate([np.broadcast_to(-rt, (len(x), 2, 2)), (d @ drt.T)[:, :, None]], axis=2)
        pj = prec @ jac
        hess = np.einsum("nai,naj->ij", jac, pj)
        grad = np.einsum("nai,na->i", pj, r)
        if _ == iterations:
            return p, hess
        p = p - np.linalg.solve(hess, grad)


def _procrustes(x, mu, prec):
    """Pose (c, theta) with R(theta) mu_i + c closest to x_i in the weights tr(P_i) (closed form)."""
    w = np.trace(prec, axis1=1, axis2=2)
    xb, mb = w @ x / w.sum(), w @ mu / w.sum()
    dx, dm = x - xb, mu - mb
    theta = math.atan2(float(w @ (dm[:, 0] * dx[:, 1] - dm[:, 1] * dx[:, 0])),
                       float(w @ (dm[:, 0] * dx[:, 0] + dm[:, 1] * dx[:, 1])))
    c = xb - np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]) @ mb
    return (c[0], c[1], theta)


def _pose_targets(rng, m):
    """Random scene positions x, predictive means mu and precisions (about (3 cm)^-2) of m objects."""
    x, mu = rng.normal(0, 0.2, (m, 2)), rng.normal(0, 0.1, (m, 2))
    a = rng.normal(0, 1, (m, 2, 2))
    return x, mu, 1000 * (np.einsum("nij,nkj->nik", a, a) + 0.5 * np.eye(2))


def test_laplace_fit_equals_the_numpy_reference():
    rng = np.random.default_rng(7)
    for _ in range(100):
        x, mu, prec = _pose_targets(rng, int(rng.integers(2, 6)))
        mode, hess = K.laplace_fit(x, mu, prec, 3)
        ref_mode, ref_hess = _gauss_newton(x, mu, prec, _procrustes(x, mu, prec), iterations=3)
        np.testing.assert_allclose(mode, ref_mode, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(hess, ref_hess, rtol=1e-10)


def test_predictive_gaussians_equal_the_moments_of_the_reference_predictive():
    """Mean and inverse covariance of the 5.15 predictive t (models.conjugate.nw_predictive), three times its
    scale where df <= 2 (no covariance)."""
    rng = np.random.default_rng(8)
    n, sx, sxx, _ = _parts(rng, (0, 1, 2, 7, 30))
    mu, prec = K.predictive_gaussians(n, sx, sxx, CFG.nw_kappa0, CFG.nw_nu0, CFG.nw_t0)
    for a in range(len(n)):
        df, ref_mu, scale = (np.asarray(v, dtype=float) for v in conjugate.nw_predictive(
            CFG.nw, jnp.asarray(n[a]), jnp.asarray(sx[a]), jnp.asarray(sxx[a])))
        cov = scale * (df / (df - 2) if df > 2 else 3.0)
        np.testing.assert_allclose(mu[a], ref_mu, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(prec[a], np.linalg.inv(cov), rtol=1e-9)


def test_laplace_proposal_kernels_equal_numpy():
    """The full proposal (inflated inverse Hessian, its Cholesky factor and normaliser; refused when the angle's
    sd reaches the limit or H is indefinite), the centre's Gaussian given the angle, and the wrapped log
    density against numpy / scipy on the same arrays."""
    rng = np.random.default_rng(9)
    for trial in range(200):
        x, mu, prec = _pose_targets(rng, int(rng.integers(1, 6)))
        theta, inflate = rng.uniform(-math.pi, math.pi), 1.5
        r = M.rotation(theta)
        w = r @ prec @ r.T
        ref_cov = np.linalg.inv(w.sum(0)) * inflate**2
        ref_mean = np.linalg.inv(w.sum(0)) @ np.einsum("nab,nb->a", w, x - mu @ r.T)
        mean, low, log_norm, ok = K.laplace_given_angle(x, mu, prec, theta, inflate)
        assert ok
        np.testing.assert_allclose(mean, ref_mean, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(low, np.linalg.cholesky(ref_cov), rtol=1e-9, atol=1e-15)
        pose = rng.normal(0, 0.3, 3)
        d = pose[:2] - ref_mean
        ref_lq = -math.log(2 * math.pi) - 0.5 * np.linalg.slogdet(ref_cov)[1] - 0.5 * d @ np.linalg.solve(ref_cov, d)
        assert K.laplace_log_q(*pose, mean, low, log_norm) == pytest.approx(ref_lq, rel=1e-9)
        hess = rng.normal(0, 1, (3, 3))
        hess = hess @ hess.T + (0.1 if trial % 3 else -3.0) * np.eye(3)
        hess[2] *= 0.3 if trial % 2 else 3.0  # angle sds from ~0.1 to ~5: the wraps count
        hess[:, 2] *= 0.3 if trial % 2 else 3.0
        limit = 0.5 if trial % 4 < 2 else 5.0
        ok, low, log_norm = K.laplace_full(hess, inflate, limit)
        eig = np.linalg.eigvalsh(hess)
        cov = np.linalg.inv(hess) * inflate**2 if eig.min() > 0 else None
        assert ok == (cov is not None and math.sqrt(cov[2, 2]) < limit)
        if ok:
            np.testing.assert_allclose(low @ low.T, cov, rtol=1e-9)
            mode = rng.normal(0, 0.3, 3)
            lq = [-1.5 * math.log(2 * math.pi) - 0.5 * np.linalg.slogdet(cov)[1]
                  - 0.5 * dd @ np.linalg.solve(cov, dd)
                  for dd in (np.r_[pose[:2] - mode[:2], wrap_angle(pose[2] - mode[2]) + 2 * math.pi * k]
                             for k in range(-2, 3))]
            assert K.laplace_log_q(*pose, mode, low, log_norm) == pytest.approx(sp_logsumexp(lq), rel=1e-9)


def _allocation_reference(cols, u, labels, start, n_p, uniforms, target, pseudo):
    """scene_merge's former numpy allocation: the same sequential weights, one instance at a time."""
    n, sx = np.zeros((2, n_p)), np.zeros((2, n_p, 2))
    sxx, counts, size = np.zeros((2, n_p, 2, 2)), np.zeros((2, n_p, L)), np.zeros(2)
    groups, log_q = [], 0.0
    for r in range(len(start) - 1):
        rows = slice(start[r], start[r + 1])
        c, uu, lab = cols[rows], u[rows], labels[rows]
        if r >= 2:
            used = np.zeros(n_p, dtype=bool)
            used[c] = True
            logw = np.log(size)
            for g in (0, 1):
                act = (n[g] + pseudo) / (size[g] + 2 * pseudo)
                logw[g] += np.log(act[used]).sum() + np.log1p(-act[~used]).sum()
                if len(c):
                    logw[g] += _pred_reference(uu, lab, n[g], sx[g], sxx[g], counts[g])[np.arange(len(c)), c].sum()
            logw -= sp_logsumexp(logw)
            g = int(target[r]) if target[0] >= 0 else int(np.searchsorted(np.cumsum(np.exp(logw)), uniforms[r - 2],
                                                                           side="right"))
            log_q += logw[g]
        else:
            g = r
        groups.append(g)
        n[g, c] += 1
        sx[g, c] += uu
        sxx[g, c] += uu[:, :, None] * uu[:, None, :]
        counts[g, c, lab] += 1
        size[g] += 1
    return np.array(groups), log_q


def test_allocation_equals_the_numpy_reference():
    """The merge/split's sequential allocation (scene_merge._allocation) sampled with given uniforms and scored
    for a given target, on instances using random subsets of 6 parts (some with no object)."""
    rng = np.random.default_rng(7)
    n_p = 6
    for _ in range(5):
        per = [rng.choice(n_p, size=rng.integers(0 if r > 2 else 1, n_p + 1), replace=False) for r in range(14)]
        start = np.cumsum([0] + [len(c) for c in per])
        cols = np.concatenate(per).astype(np.int64)
        centres = rng.normal(0, 0.2, (n_p, 2))
        u = centres[cols] + rng.normal(0, 0.02, (len(cols), 2))
        labels = (cols % L).astype(np.int64)
        uniforms = rng.random(len(per) - 2)
        free = np.full(len(per), -1)
        groups, log_q = K.allocation(cols, u, labels, start, n_p, L, uniforms, free, 0.5, NW)
        ref_groups, ref_q = _allocation_reference(cols, u, labels, start, n_p, uniforms, free, 0.5)
        np.testing.assert_array_equal(groups, ref_groups)
        assert log_q == pytest.approx(ref_q, rel=1e-9)
        target = np.r_[0, 1, rng.integers(2, size=len(per) - 2)]
        _, scored = K.allocation(cols, u, labels, start, n_p, L, uniforms, target, 0.5, NW)
        assert scored == pytest.approx(_allocation_reference(cols, u, labels, start, n_p, uniforms, target, 0.5)[1],
                                       rel=1e-9)


def _typed_association_reference(base, log_new, means, xy, uniforms, fixed, sd):
    """scene_retype's former numpy association loop of ``typed_as``."""
    n_p = base.shape[1]
    free, placed, choices, log_q = np.ones(n_p, dtype=bool), [], [], 0.0
    for r in range(len(xy)):
        w = np.full(n_p + 1, -np.inf)
        w[0] = log_new
        geo = np.zeros(n_p)
        for o2, c2 in placed:
            geo -= 0.5 * ((math.hypot(*(xy[r] - xy[o2])) - np.linalg.norm(means - means[c2], axis=1)) / sd) ** 2
        w[1:] = np.where(free, base[r] + geo, -np.inf)
        w -= sp_logsumexp(w)
        c = int(fixed[r]) if fixed[0] >= 0 else int(np.searchsorted(np.cumsum(np.exp(w)), uniforms[r], side="right"))
        log_q += w[c]
        choices.append(c)
        if c > 0:
            free[c - 1] = False
            placed.append((r, c - 1))
    return np.array(choices), log_q


@pytest.mark.parametrize("n_parts", [0, 1, 5])
def test_typed_association_equals_the_numpy_reference(n_parts):
    """The association step of scene_retype.typed_as (one object per free part, geometry agreement with the
    objects already placed), sampled with given uniforms and scored for a given target."""
    rng = np.random.default_rng(n_parts)
    for _ in range(5):
        means = rng.normal(0, 0.2, (n_parts, 2))
        n_o = int(rng.integers(1, 7))
        xy = rng.normal(0, 0.2, (n_o, 2))
        base = rng.normal(-1.0, 1.0, (n_o, n_parts))
        uniforms, free = rng.random(n_o), np.full(n_o, -1)
        choices, log_q = K.typed_association(base, -2.0, means, xy, uniforms, free, 0.03)
        ref_choices, ref_q = _typed_association_reference(base, -2.0, means, xy, uniforms, free, 0.03)
        np.testing.assert_array_equal(choices, ref_choices)
        assert log_q == pytest.approx(ref_q, rel=1e-9, abs=1e-12)
        _, scored = K.typed_association(base, -2.0, means, xy, uniforms, ref_choices, 0.03)
        assert scored == pytest.approx(ref_q, rel=1e-9, abs=1e-12)
