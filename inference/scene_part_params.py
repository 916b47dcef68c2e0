r"""A blocked pose update through explicit part parameters (issue 10, item 3; thesis Eqs. 5.15, A.1-A.6).

The sampler integrates every part's Gaussian (mu_k, Sigma_k) out (5.15), which couples the poses of all
instances of a type: a pose move sees the other instances' relative positions through the part statistics, so
the joint spread of a type's parts (and with it the log joint) can change only a little per move. This move
brings the parameters back for one step (data augmentation):

(1) for every part k of every type, (mu_k, Sigma_k) ~ p(mu, Sigma | its relative positions), the normal-inverse-
    Wishart posterior of Eqs. A.1-A.6: Sigma_k ~ IW(nu0 + n, T_n), mu_k | Sigma_k ~ N(mu_n, Sigma_k / kappa_n),
    mu_n = sx / kappa_n, kappa_n = kappa0 + n, T_n = t0 I + sxx - kappa_n mu_n mu_n^T (drawn as the precision
    W_k = Sigma_k^-1 ~ Wishart(nu0 + n, T_n^-1) by the Bartlett decomposition);
(2) given them the poses are independent: each instance j with objects (of a movable scene) proposes T' from
    the Laplace fit (``scene_pose.Laplace``, scale ``INFLATE``) onto the Gaussians N(mu_k, Sigma_k) of its
    parts, an independence proposal for p(T | theta) propto 1[c in A_s] prod_i N(R(theta)^T (x_i - c); mu_k_i,
    Sigma_k_i), accepted with probability min(1, p(T' | theta) q(T) / (p(T | theta) q(T'))). Where the fit does
    not pin the angle (one object, or a wide angle), q draws the angle uniformly and the centre from the fit
    given that angle (q(T) = q(c | angle) / 2 pi, the 1 / 2 pi cancelling);
(3) the parameters are dropped and the statistics rebuilt from the new poses.

Steps (1)-(2) are a Gibbs step and Metropolis-Hastings steps on the joint of poses and parameters; marginally,
the chain keeps the collapsed posterior of the poses invariant (for any fixed structure). The whole move is one
proposal whose log ratio makes the shared accept step take it (log r = log p(S) - log p(S')).
"""

import math

import numpy as np

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_pose as P
from spatialzoo.models import scene as M

INFLATE = 1.1  # the Laplace fit's scale: the conditional given the parameters is nearly Gaussian


def draw_part_params(rng, config: M.SceneConfig, n, sx, sxx):
    """(mu (P, 2), precision (P, 2, 2)) drawn from the normal-Wishart posteriors (A.1-A.6) of parts with
    statistics n (P,), sx (P, 2), sxx (P, 2, 2): the numpy form of ``models.conjugate.nw_posterior_sample``
    (mu0 = 0, T0 = t0 I) with the sampler's generator; jax's dispatch (~1 ms a call) stays off the sweep."""
    n, sx, sxx = (np.asarray(a, dtype=float) for a in (n, sx, sxx))
    kn, nun = config.nw_kappa0 + n, config.nw_nu0 + n
    mun = sx / kn[:, None]
    tn = config.nw_t0 * np.eye(2) + sxx - kn[:, None, None] * mun[:, :, None] * mun[:, None, :]
    chol = np.linalg.cholesky(np.linalg.inv(tn))  # W ~ Wishart(nun, tn^-1) = (L A)(L A)^T, Bartlett
    a = np.zeros((len(n), 2, 2))
    a[:, 0, 0] = np.sqrt(rng.chisquare(nun))
    a[:, 1, 1] = np.sqrt(rng.chisquare(nun - 1))
    a[:, 1, 0] = rng.standard_normal(len(n))
    la = chol @ a
    prec = la @ np.swapaxes(la, 1, 2)
    # mu ~ N(mun, (kn W)^-1): mun + (L A)^-T z / sqrt(kn), since W = (L A)(L A)^T
    z = rng.standard_normal((len(n), 2)) / np.sqrt(kn)[:, None]
    mu = mun + np.linalg.solve(np.swapaxes(la, 1, 2), z[:, :, None])[:, :, 0]
    return mu, prec


def log_lik(x, pose, mu, prec) -> float:
    """log prod_i N(R(theta)^T (x_i - c); mu_i, prec_i^-1) without its pose-free constants."""
    r = K.cover_frame(x, *pose) - mu
    return -0.5 * float(np.einsum("ni,nij,nj->", r, prec, r))


def propose_part_params(rng, problem: I.Problem, state: I.State):
    """Steps (1)-(3) for every instance with objects in a movable scene: (S', log p(S) - log p(S')), or None
    when no pose moved."""
    refs = [(s, j) for s in problem.movable for j, inst in enumerate(state.scenes[s].instances) if inst.parts]
    if not refs:
        return None
    params = {}
    for t in sorted(state.types):
        ids, n, sx, sxx, _ = I.type_arrays(problem, state.types[t])
        if len(ids):
            try:
                mu, prec = draw_part_params(rng, problem.config, n, sx, sxx)
            except np.linalg.LinAlgError:  # T_n not positive definite in floating point (a tiny nw_t0): no move
                return None
            params[t] = {k: c for c, k in enumerate(ids)}, mu, prec
    edit, moved = I.Edit(problem, state), 0
    for s, j in refs:
        inst = state.scenes[s].instances[j]
        col, mu, prec = params[inst.type]
        rows = [col[k] for k, _ in inst.parts]
        x = problem.data.scenes[s].xy[[i for _, i in inst.parts]]
        try:
            old = P.Laplace(x, mu[rows], prec[rows], inst.pose[2], INFLATE)
            theta = inst.pose[2] if old.full else rng.uniform(-math.pi, math.pi)
            lap = old if old.full else P.Laplace(x, mu[rows], prec[rows], theta, INFLATE)
        except np.linalg.LinAlgError:
            continue
        pose = lap.draw(rng, theta)
        log_a = -math.inf  # off the table: zero prior
        if M.pose_on_table(pose, problem.data.scenes[s]):
            log_a = (log_lik(x, pose, mu[rows], prec[rows]) - log_lik(x, inst.pose, mu[rows], prec[rows])
                     + old.log_q(inst.pose) - lap.log_q(pose))
        if I.mh_accept(rng, log_a):
            edit.replace(s, j, inst._replace(pose=pose))
            moved += 1
    if not moved:
        return None
    new = edit.finish()
    return new, state.log_joint - new.log_joint
