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

import numpy as np

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.numeric import wrap_angle

INFLATE = 1.5
GAUSS_NEWTON_STEPS = 3
MAX_THETA_SD = 0.5


def predictive_gaussians(config, n, sx, sxx):
    """Means (m, 2) and precisions (m, 2, 2) of the Gaussians with the mean and covariance of the 5.15
    predictive (Appendix A.7) of parts with statistics (n, sx, sxx) stacked on the leading axis; where that t has
    no finite covariance (df <= 2), three times its scale (``_scene_kernels.predictive_gaussians``)."""
    return K.predictive_gaussians(np.asarray(n, dtype=float).reshape(-1), np.asarray(sx, dtype=float).reshape(-1, 2),
                                  np.asarray(sxx, dtype=float).reshape(-1, 2, 2), float(config.nw_kappa0),
                                  float(config.nw_nu0), float(config.nw_t0))


def _targets(problem, state, s, j):
    """Scene positions x_i of the instance's objects, and the Gaussian (mean, precision) in the cover frame
    matching the 5.15 predictive of each object given the other objects of its part."""
    inst = state.scenes[s].instances[j]
    scene = problem.data.scenes[s]
    ts = state.types[inst.type]
    idx = [i for _, i in inst.parts]
    parts = [ts.parts[k] for k, _ in inst.parts]
    x = scene.xy[idx]
    u = K.cover_frame(x, *inst.pose)
    n = np.array([q.n for q in parts], dtype=float) - 1
    sx = np.array([q.sx for q in parts]) - u
    sxx = np.array([q.sxx for q in parts]) - u[:, :, None] * u[:, None, :]
    mu, prec = predictive_gaussians(problem.config, n, sx, sxx)
    return x, mu, prec


class Laplace:
    """The proposal for one instance: full (c, theta) Gaussian, or the centre's Gaussian given the angle
    (``_scene_kernels.laplace_full`` / ``laplace_given_angle``; ``mean`` and the Cholesky factor ``chol`` of the
    inflated covariance)."""

    def __init__(self, x, mu, prec, theta_now, inflate=INFLATE):
        x, mu, prec = (np.ascontiguousarray(a, dtype=float) for a in (x, mu, prec))
        self.full = False
        if len(x) >= 2:
            try:
                mode, hess = K.laplace_fit(x, mu, prec, GAUSS_NEWTON_STEPS)
                self.full, self.chol, self.log_norm = K.laplace_full(hess, inflate, MAX_THETA_SD)
                self.mean = mode
            except np.linalg.LinAlgError:
                pass
        if not self.full:
            self.mean, self.chol, self.log_norm, ok = K.laplace_given_angle(x, mu, prec, float(theta_now), inflate)
            if not ok:
                raise np.linalg.LinAlgError("the summed precision of the instance's objects is not positive definite")

    @property
    def cov(self) -> np.ndarray:
        return self.chol @ self.chol.T

    def draw(self, rng, theta_now):
        z = self.mean + self.chol @ rng.standard_normal(len(self.mean))
        return (float(z[0]), float(z[1]), float(wrap_angle(z[2]) if self.full else theta_now))

    def log_q(self, pose) -> float:
        return K.laplace_log_q(float(pose[0]), float(pose[1]), float(pose[2]), self.mean, self.chol, self.log_norm)


def propose_pose(rng, problem: I.Problem, state: I.State, s: int, j: int):
    """Independence proposal of instance j's pose from its Laplace fit; None for an instance without objects."""
    inst = state.scenes[s].instances[j]
    if not inst.parts:
        return None
    x, mu, prec = _targets(problem, state, s, j)
    lap = Laplace(x, mu, prec, inst.pose[2])
    pose = lap.draw(rng, inst.pose[2])
    edit = I.Edit(problem, state)
    edit.replace(s, j, inst._replace(pose=pose))
    return edit.finish(), lap.log_q(inst.pose) - lap.log_q(pose)
