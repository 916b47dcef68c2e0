r"""The scatter of a type's cover poses about their fits, scaled in one step (issue 10, item 3; thesis 5.15).

A cover of two objects (a cereal bowl and its spoon) fixes its pose only up to the rigid motions that keep the
two objects' distance: its parts' spread in those directions is set by the normal-Wishart prior alone. So the
integrated-out spread of a type's parts (5.15) and the scatter of its covers' poses form a funnel: tight parts
with poses close to their fits, or wide parts with poses scattered (on the default tables the cereal type's
bowl and spoon parts were seen at 1 cm and at 2 cm, the log joint ~100 nats apart, each kept for hundreds of
sweeps). Single-cover pose moves and the blocked update (``scene_part_params``) cross it only slowly. This move
is ``scene_singletons.propose_scale`` for types of several parts.

For a type t (an augmented-space Metropolis-Hastings step):

(1) mu_k ~ p(mu_k | S) for every part k of t: the normal-Wishart posterior's marginal (A.1-A.6), a bivariate t
    with nu_n - 1 degrees of freedom, location mu_n = sx / kappa_n and scale T_n / (kappa_n (nu_n - 1));
(2) m_j: the least-squares rigid fit (Procrustes) of the objects of instance j onto the means mu_k of their
    parts, for the instances j of t with two or more objects in movable scenes; it depends on (x, mu) alone;
(3) log lambda ~ N(0, ``SCALE_SD``^2) and a uniform one of three maps, the same for every moved instance:
    "all": T_j' = m_j + lambda (T_j - m_j) (the angle's deviation wrapped); "shift": the centre's deviation
    from m_j, in m_j's frame, scaled by lambda along a uniform direction n (the angle kept); "turn": the angle's
    deviation scaled by lambda, the cover turning about its objects' centroid. Each is undone by the same map
    with 1 / lambda; zero density where a centre leaves its table or a scaled angle's deviation would wrap (a
    test that the image passes for 1 / lambda exactly when the pose passes it for lambda). The scatter of the
    2-object cereal covers found wide lay across the bowl-spoon axis, which "shift" scales on its own.

With n_moved such instances and d the pose coordinates each map scales (3 for "all", else 1),

    log r = log p(S') - log p(S) + sum_k [log p(mu_k | S') - log p(mu_k | S)] + d n_moved log lambda,

after which mu is dropped: the collapsed posterior of S is kept (the joint p(S) p(mu | S) is, by (1) a Gibbs
step and (3) a deterministic-map Metropolis-Hastings step).
"""

import math
from typing import NamedTuple

import numpy as np
from scipy.special import gammaln

from spatialzoo.inference import _scene_kernels as K
from spatialzoo.inference import scene as I
from spatialzoo.inference.scene_part_params import draw_part_params
from spatialzoo.models import scene as M
from spatialzoo.numeric import wrap_angle

SCALE_SD = 0.2  # sd of log lambda (acceptance ~0.3-0.4 on the default tables)
MODES = ("all", "shift", "turn")


def log_mean_density(config: M.SceneConfig, n, sx, sxx, mu) -> float:
    """sum_k log p(mu_k | part k's statistics): the bivariate t marginal of the normal-Wishart posterior (A.1-A.6;
    mu0 = 0, T0 = t0 I) at mu (P, 2), for statistics n (P,), sx (P, 2), sxx (P, 2, 2)."""
    n, sx, sxx, mu = (np.asarray(a, dtype=float) for a in (n, sx, sxx, mu))
    kn, nun = config.nw_kappa0 + n, config.nw_nu0 + n
    mun = sx / kn[:, None]
    tn = config.nw_t0 * np.eye(2) + sxx - kn[:, None, None] * mun[:, :, None] * mun[:, None, :]
    df = nun - 1
    scale = tn / (kn * df)[:, None, None]
    d = mu - mun
    maha = np.einsum("ki,kij,kj->k", d, np.linalg.inv(scale), d)
    return float(np.sum(gammaln((df + 2) / 2) - gammaln(df / 2) - np.log(df * math.pi)
                        - 0.5 * np.linalg.slogdet(scale)[1] - (df + 2) / 2 * np.log1p(maha / df)))


def _fit(x, mu) -> np.ndarray:
    """The least-squares rigid fit (c, theta) of the means mu (m, 2) onto the objects x (m, 2): the Procrustes
    start of ``_scene_kernels.laplace_fit`` with equal weights (no Gauss-Newton step)."""
    eye = np.tile(np.eye(2), (len(x), 1, 1))
    pose, _ = K.laplace_fit(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(mu), eye, 0)
    return pose


class Scaling(NamedTuple):
    """One draw of step (3): the ``mode`` (one of ``MODES``), lambda = exp(``log_lam``) and, for "shift", the
    unit direction ``n`` in the fitted cover frame."""

    mode: str
    log_lam: float
    n: tuple = (1.0, 0.0)


def draw_scaling(rng) -> Scaling:
    mode = MODES[int(rng.integers(len(MODES)))]
    log_lam = float(rng.normal(0.0, SCALE_SD))
    phi = float(rng.uniform(0.0, math.pi)) if mode == "shift" else 0.0
    return Scaling(mode, log_lam, (math.cos(phi), math.sin(phi)))


def _scaled(pose, m, xbar, g: Scaling):
    """T' of step (3) for a pose T with fit m, its objects' centroid xbar: "all" scales (c - m_c, theta - m_theta)
    by lambda; "shift" scales the component along n of the centre's deviation in m's frame; "turn" scales the
    angle's deviation, turning the cover about xbar. None where the angle's deviation would wrap."""
    lam = math.exp(g.log_lam)
    dth = float(wrap_angle(pose[2] - m[2]))
    if g.mode != "shift" and abs(lam * dth) >= math.pi:  # the same test for 1 / lambda from the image
        return None
    c = np.asarray(pose[:2], dtype=float)
    if g.mode == "all":
        c, theta = m[:2] + lam * (c - m[:2]), m[2] + lam * dth
    elif g.mode == "shift":
        rot, n = M.rotation(m[2]), np.asarray(g.n)
        du = rot.T @ (c - m[:2])
        c, theta = m[:2] + rot @ (du + (lam - 1) * (n @ du) * n), pose[2]
    else:
        c, theta = xbar + M.rotation((lam - 1) * dth) @ (c - xbar), m[2] + lam * dth
    return float(c[0]), float(c[1]), float(wrap_angle(theta))


def propose_type_scale(rng, problem: I.Problem, state: I.State, t, mu=None, scaling: Scaling | None = None):
    """Steps (1)-(3) for type t: (S', log ratio of the module docstring but log p(S') - log p(S)), or None where
    t has no instance to move or a moved pose leaves the support. Given means ``mu`` (rows in the order of
    ``scene.type_arrays``) and ``scaling`` are used instead of drawn (the log ratio is then that of those)."""
    refs = [(s, j) for s in problem.movable for j, inst in enumerate(state.scenes[s].instances)
            if inst.type == t and len(inst.parts) >= 2]
    if not refs:
        return None
    cfg = problem.config
    ids, n, sx, sxx, _ = I.type_arrays(problem, state.types[t])
    if mu is None:
        try:
            mu, _ = draw_part_params(rng, cfg, n, sx, sxx)
        except np.linalg.LinAlgError:  # T_n not positive definite in floating point (a tiny nw_t0): no move
            return None
    col = {k: c for c, k in enumerate(ids)}
    g = draw_scaling(rng) if scaling is None else scaling
    edit = I.Edit(problem, state)
    for s, j in refs:
        inst = state.scenes[s].instances[j]
        x = problem.data.scenes[s].xy[[i for _, i in inst.parts]]
        pose = _scaled(inst.pose, _fit(x, mu[[col[k] for k, _ in inst.parts]]), x.mean(axis=0), g)
        if pose is None or not M.pose_on_table(pose, problem.data.scenes[s]):
            return None
        edit.replace(s, j, inst._replace(pose=pose))
    new = edit.finish()
    parts = [new.types[t].parts[k] for k in ids]  # the move keeps the parts and their n
    sx_new, sxx_new = np.array([q.sx for q in parts]), np.array([q.sxx for q in parts])
    log_q = (log_mean_density(cfg, n, sx_new, sxx_new, mu) - log_mean_density(cfg, n, sx, sxx, mu)
             + _log_jacobian(len(refs), g))
    return new, log_q


def _log_jacobian(n_moved: int, g: Scaling) -> float:
    """log |det| of step (3)'s map: lambda per scaled pose coordinate (three for "all", one otherwise; the
    "shift" map is a rotation of a scaling, the "turn" map triangular with a rotation of the centre)."""
    return (3 if g.mode == "all" else 1) * n_moved * g.log_lam
