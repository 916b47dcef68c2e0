r"""An independence proposal for one instance's pose at the scale of its posterior (a Laplace fit).

Given its associations, an instance's pose T_j = (c, theta) has the conditional posterior

    p(T_j | rest) propto 1[c in A_s] prod_{i in d_j} p(u_i | the other objects of part k_i),

a product of the 5.15 predictives (multivariate t, Appendix A.7) of the relative positions u_i = R(theta)^T
(x_i - c). The shift move (5.19) explores it by a random walk whose steps are either too wide (most are
rejected) or too short (many sweeps to cross it). This move replaces each predictive by the Gaussian of the
same mean and covariance, finds the mode of their product (a weighted Procrustes start, then Gauss-Newton) and
proposes from the Laplace approximation (``_scene_kernels.laplace_fit``) N(mode, INFLATE^2 H^-1), the angle wrapped (its density summed over
the wraps). The proposal depends only on the objects and the other instances' parts, which the move does not
change, so it is an independence proposal: log ratio = log q(T_old) - log q(T_new).

Where the angle is not pinned down (one object, or a rotation sd above ``MAX_THETA_SD``), the angle is kept
and only the centre is drawn from the exact Gaussian conditional of the same approximation given the angle.
"""

import math

import numpy as np

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.models import scene as M
from spatialzoo.numeric import wrap_angle

INFLATE = 1.5
GAUSS_NEWTON_STEPS = 3
MAX_THETA_SD = 0.5
_WRAPS = 2 * math.pi * np.arange(-2, 3)


def predictive_gaussian(config, n, sx, sxx):
    """Mean and precision of the Gaussian with the mean and covariance of the 5.15 predictive (Appendix A.7)
    of a part with statistics (n, sx, sxx); where that t has no finite covariance (df <= 2), three times its
    scale."""
    df, mu, scale = M.part_predictive(config, n, sx, sxx)
    return mu, np.linalg.inv(scale * (df / (df - 2) if df > 2 else 3.0))


def _targets(problem, state, s, j):
    """Scene positions x_i of the instance's objects, and the Gaussian (mean, precision) in the cover frame
    matching the 5.15 predictive of each object given the other objects of its part."""
    inst = state.scenes[s].instances[j]
    scene = problem.data.scenes[s]
    ts = state.types[inst.type]
    xs, mus, precs = [], [], []
    for k, i in inst.parts:
        part = ts.parts[k]
        u = M.to_cover_frame(scene.xy[i], inst.pose)
        mu, prec = predictive_gaussian(problem.config, part.n - 1, part.sx - u, part.sxx - np.outer(u, u))
        xs.append(scene.xy[i])
        mus.append(mu)
        precs.append(prec)
    return np.array(xs), np.array(mus), np.array(precs)


class Laplace:
    """The proposal for one instance: full (c, theta) Gaussian, or the centre's Gaussian given the angle."""

    def __init__(self, x, mu, prec, theta_now):
        self.full = False
        if len(x) >= 2:
            try:
                mode, hess = K.laplace_fit(np.ascontiguousarray(x, float), np.ascontiguousarray(mu, float),
                                           np.ascontiguousarray(prec, float), GAUSS_NEWTON_STEPS)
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
        return (float(z[0]), float(z[1]), float(wrap_angle(z[2]) if self.full else theta_now))

    def log_q(self, pose) -> float:
        if not self.full:
            d = np.asarray(pose[:2]) - self.mean
            return self.log_norm - 0.5 * float(d @ np.linalg.solve(self.cov, d))
        d = np.array([pose[0] - self.mean[0], pose[1] - self.mean[1], 0.0]) + np.zeros((len(_WRAPS), 3))
        d[:, 2] = wrap_angle(pose[2] - self.mean[2]) + _WRAPS
        sol = np.linalg.solve(self.chol, d.T)
        return self.log_norm + float(I.logsumexp(-0.5 * np.sum(sol**2, axis=0)))


def propose_pose(rng, problem: I.Problem, state: I.State, s: int, j: int):
    """Independence proposal of instance j's pose from its Laplace fit; None for an instance without objects."""
    inst = state.scenes[s].instances[j]
    if not inst.parts:
        return None
    x, mu, prec = _targets(problem, state, s, j)
    lap = Laplace(x, mu, prec, inst.pose[2])
    pose = lap.draw(rng, inst.pose[2])
    edit = I.Edit(problem, state)
    edit.detach(s, j)
    edit.attach(s, inst._replace(pose=pose), j)
    return edit.finish(), lap.log_q(inst.pose) - lap.log_q(pose)
