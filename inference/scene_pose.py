r"""An independence proposal for one instance's pose at the scale of its posterior (a Laplace fit).

Given its associations, an instance's pose T_j = (c, theta) has the conditional posterior

    p(T_j | rest) propto 1[c in A_s] prod_{i in d_j} p(u_i | the other objects of part k_i),

a product of the 5.15 predictives (multivariate t, Appendix A.7) of the relative positions u_i = R(theta)^T
(x_i - c). The shift move (5.19) explores it by a random walk whose steps are either too wide (most are
rejected) or too short (many sweeps to cross it). This move replaces each predictive by the Gaussian of the
same mean and covariance, finds the mode of their product (a weighted Procrustes start, then Gauss-Newton) and
proposes from the Laplace approximation N(mode, INFLATE^2 H^-1), the angle wrapped (its density summed over
the wraps). The proposal depends only on the objects and the other instances' parts, which the move does not
change, so it is an independence proposal: log ratio = log q(T_old) - log q(T_new).

Where the angle is not pinned down (one object, or a rotation sd above ``MAX_THETA_SD``), the angle is kept
and only the centre is drawn from the exact Gaussian conditional of the same approximation given the angle.
"""

import math

import numpy as np

from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M

INFLATE = 1.5
MAX_THETA_SD = 0.5
_WRAPS = 2 * math.pi * np.arange(-2, 3)


def _targets(problem, state, s, j):
    """Scene positions x_i of the instance's objects, and the Gaussian (mean, precision) in the cover frame
    matching the 5.15 predictive of each object given the other objects of its part."""
    cfg = problem.config
    inst = state.scenes[s].instances[j]
    scene = problem.data.scenes[s]
    ts = state.types[inst.type]
    xs, mus, precs = [], [], []
    for k, i in inst.parts:
        part = ts.parts[k]
        u = M.to_cover_frame(scene.xy[i], inst.pose)
        n, sx, sxx = part.n - 1, part.sx - u, part.sxx - np.outer(u, u)
        kn, vn = cfg.nw_kappa0 + n, cfg.nw_nu0 + n
        mu = sx / kn
        t_n = cfg.nw_t0 * np.eye(2) + sxx - kn * np.outer(mu, mu)
        df = vn - 1
        cov = t_n * (kn + 1) / (kn * df) * (df / (df - 2) if df > 2 else 3.0)
        xs.append(scene.xy[i])
        mus.append(mu)
        precs.append(np.linalg.inv(cov))
    return np.array(xs), np.array(mus), np.array(precs)


def _rt(theta):
    """R(theta)^T and its derivative in theta."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]]), np.array([[-s, c], [-c, -s]])


def _gauss_newton(x, mu, prec, pose, iterations=5):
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
    c = xb - M.rotation(theta) @ mb
    return (c[0], c[1], theta)


class _Laplace:
    """The proposal for one instance: full (c, theta) Gaussian, or the centre's Gaussian given the angle."""

    def __init__(self, x, mu, prec, theta_now):
        self.full = False
        if len(x) >= 2:
            try:
                mode, hess = _gauss_newton(x, mu, prec, _procrustes(x, mu, prec))
                cov = np.linalg.inv(hess)
            except np.linalg.LinAlgError:
                cov = None
            if cov is not None and np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0) \
                    and math.sqrt(cov[2, 2]) * INFLATE < MAX_THETA_SD:
                self.full, self.mean, self.cov = True, mode, cov * INFLATE**2
        if not self.full:
            r = M.rotation(theta_now)
            w = r @ prec @ r.T  # precision of x_i - c given theta
            cov = np.linalg.inv(w.sum(0))
            self.mean = cov @ np.einsum("nab,nb->a", w, x - mu @ r.T)
            self.cov = cov * INFLATE**2
        self.chol = np.linalg.cholesky(self.cov)
        self.log_norm = -0.5 * len(self.mean) * math.log(2 * math.pi) - float(np.sum(np.log(np.diag(self.chol))))

    def draw(self, rng, theta_now):
        z = self.mean + self.chol @ rng.standard_normal(len(self.mean))
        return (float(z[0]), float(z[1]), float(I._wrap(z[2]) if self.full else theta_now))

    def log_q(self, pose) -> float:
        if not self.full:
            d = np.asarray(pose[:2]) - self.mean
            return self.log_norm - 0.5 * float(d @ np.linalg.solve(self.cov, d))
        d = np.array([pose[0] - self.mean[0], pose[1] - self.mean[1], 0.0]) + np.zeros((len(_WRAPS), 3))
        d[:, 2] = I._wrap(pose[2] - self.mean[2]) + _WRAPS
        sol = np.linalg.solve(self.chol, d.T)
        return self.log_norm + float(I.logsumexp(-0.5 * np.sum(sol**2, axis=0)))


def propose_pose(rng, problem: I.Problem, state: I.State, s: int, j: int):
    """Independence proposal of instance j's pose from its Laplace fit; None for an instance without objects."""
    inst = state.scenes[s].instances[j]
    if not inst.parts:
        return None
    x, mu, prec = _targets(problem, state, s, j)
    lap = _Laplace(x, mu, prec, inst.pose[2])
    pose = lap.draw(rng, inst.pose[2])
    edit = I._Edit(problem, state)
    edit.detach(s, j)
    edit.attach(s, inst._replace(pose=pose), j)
    return edit.finish(), lap.log_q(inst.pose) - lap.log_q(pose)
