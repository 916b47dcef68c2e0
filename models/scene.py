r"""The hierarchical nonparametric scene model of thesis Chapter 5 (Sec. 5.1, Eqs. 5.1-5.16), as plain functions.

Notation, resolved
------------------
The thesis uses alpha_c both for the type-CRP concentration (5.12) and for the per-area meta-object rate (5.2),
and writes alpha_m in p(n_{s,m}). Here:

* ``alpha_t``  -- concentration of the type CRP (5.1, 5.12);
* ``alpha_c``  -- expected meta-objects (covers) per m^2 of table: n_{s,m} ~ Pois(alpha_c |A_s|) (5.2);
* ``alpha_p``, ``c_p`` -- mass and concentration of each type's two-parameter part IBP (5.13, 5.14);
* ``alpha_eps`` -- mass of the per-scene noise process: n_{s,eps} ~ Pois(alpha_eps) (5.6, 5.10);
* ``nw_*`` -- the normal-(inverse-)Wishart prior of a part's relative position (5.15, Appendix A.1);
* ``label_beta`` -- the symmetric Dirichlet pseudo-count of a part's label distribution (5.16).

State and joint
---------------
Scene s has a table of area |A_s| and objects z_i = (x_i, omega_i), i = 1..N_s, labels from L classes. The latent
state is *canonical* (no arbitrary labels): each scene holds a set of instances j with pose T_j = (c_j, theta_j)
and an association d_j of some of the scene's objects to parts; the instances are partitioned into types (the
CRP tables); each type's parts are the sets of objects associated with them, at most one per instance. Objects
not associated are noise (a). Relative positions are u_i = R(theta_j)^T (x_i - c_j). The resolved joint (5.8-5.9)
with every combinatorial factor is

    log p(T, t, d, a, z) =
      sum_s [ log n_eps! + log Pois(n_eps | alpha_eps) - n_eps log(L |A_s|)                        (5.10)
            + log n_m!  + log Pois(n_m | alpha_c |A_s|) - n_m log(2 pi |A_s|) + log 1[c_j in A_s]   (5.2)
            - log N_s! ]
      + K_T log alpha_t + sum_t log Gamma(N_t) + log Gamma(alpha_t) - log Gamma(alpha_t + N)       (5.12)
      + sum_t [ K_t log(c_p alpha_p) - alpha_p sum_{i=1}^{N_t} c_p / (i - 1 + c_p)
                + sum_k log B(m_k, N_t - m_k + c_p) ]                                                (5.13-5.14)
      + sum_t sum_k [ log NW-marginal(u of part k) + log DirMult-marginal(omega of part k) ]        (5.15-5.16)

with N_t instances of type t, N = sum_t N_t, K_T types, K_t parts of type t and m_k objects in part k (= the
instances that activate it). The factorials are exactly the generative orderings that collapse onto one canonical
state: the n_m! orders of a scene's instances, the n_eps! orders of its noise objects, the (n_+)! orders of one
instance's new parts (they turn ibp_log_prob's Poisson pmf into the n_+! Pois of 5.14, so the part term above is
ibp_log_prob + sum log n_+!), and the 1 / N_s! of the uniformly random order in which a scene lists its objects
(a constant of the data). The predictive forms used by the sampler (5.12-5.16, 5.20, 5.21) are ratios of this
joint. ``sample_prior`` simulates the same model forward with the process draws and part parameters explicit.
"""

import functools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

import jax.numpy as jnp
import numpy as np
from scipy import stats
from scipy.special import gammaln

from spatialzoo.config import load_dataclass, number
from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.models import conjugate, processes
from spatialzoo.numeric import normal_factor


@dataclass(frozen=True)
class SceneConfig:
    """Hyperparameters (Sec. 5.2.1 defaults) and the sampler's proposal scales; every key can be overridden."""

    alpha_t: float = 5.0
    alpha_c: float = 1.0
    alpha_p: float = 2.5
    c_p: float = 0.25
    alpha_eps: float = 0.5
    nw_kappa0: float = 0.01  # mean of a part ~ N(0, Sigma / kappa0): parts spread ~0.2 m around the pose
    nw_nu0: float = 4.0  # E[Sigma] = nw_t0 / (nu0 - 3) I: a part's own spread ~2 cm
    nw_t0: float = 0.0004
    label_beta: float = 0.1
    shift_sd_xy: float = 0.02
    shift_sd_theta: float = 0.15
    birth_object_sd: float = 0.12
    birth_match_sd: float = 0.02
    birth_match_kappa: float = 60.0
    match_sigma: float = 0.05
    birth_w_uniform: float = 0.1
    birth_w_object: float = 0.45
    birth_w_match: float = 0.45
    frame_sd_xy: float = 0.05  # type-frame move (inference/scene_merge.py)
    frame_sd_theta: float = 0.15
    split_frame_sd: float = 0.05  # a split's new frame: t ~ N(centre of the new type's objects, sd^2 I)

    @property
    def nw(self) -> conjugate.NormalWishart:
        return conjugate.NormalWishart(jnp.zeros(2), self.nw_kappa0, self.nw_nu0, self.nw_t0 * jnp.eye(2))


CONSTRAINTS = {**{f.name: number(0, low_open=True) for f in fields(SceneConfig)},
               "nw_nu0": number(1, low_open=True)}
"""Every SceneConfig key is a positive number; the normal-Wishart's nu0 must exceed the dimension minus one."""


def load_config(raw: Mapping | None = None) -> SceneConfig:
    """SceneConfig from a JSON object (``spatialzoo.config.load_dataclass`` with ``CONSTRAINTS``): unknown keys
    and bad values are refused (ValueError naming the key)."""
    return load_dataclass(SceneConfig, raw, CONSTRAINTS)


def config_dict(config: SceneConfig) -> dict:
    return asdict(config)


# --- geometry -------------------------------------------------------------------------------------------------

def rotation(theta) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def to_cover_frame(xy, pose) -> np.ndarray:
    """u = R(theta)^T (x - c): scene coordinates into the frame of an instance with pose (cx, cy, theta)."""
    return (np.asarray(xy) - np.asarray(pose[:2])) @ rotation(pose[2])


def to_scene_frame(u, pose) -> np.ndarray:
    return np.asarray(u) @ rotation(pose[2]).T + np.asarray(pose[:2])


def pose_on_table(pose, scene: Scene) -> bool:
    return abs(pose[0]) <= scene.width / 2 and abs(pose[1]) <= scene.depth / 2 and -math.pi <= pose[2] <= math.pi


# --- the joint's factors (numpy, shared by the sampler and the reference joint) --------------------------------

def scene_log_factor(n_eps: int, n_m: int, area: float, n_labels: int, alpha_eps: float, alpha_c: float) -> float:
    """log of n_eps! Pois(n_eps | alpha_eps) (L |A|)^-n_eps  n_m! Pois(n_m | alpha_c |A|) (2 pi |A|)^-n_m (5.10);
    each n! cancels the 1 / n! of its Poisson pmf. Scalars only (the config's two rates), so that the sampler can
    remember it by its arguments."""
    lam = alpha_c * area
    return (n_eps * math.log(alpha_eps) - alpha_eps - n_eps * math.log(n_labels * area)
            + n_m * math.log(lam) - lam - n_m * math.log(2 * math.pi * area))


def crp_term(type_sizes, alpha_t: float) -> float:
    """K log alpha_t + sum log Gamma(N_t) + log Gamma(alpha_t) - log Gamma(alpha_t + N) (canonical CRP, 5.12).
    Scalar math: the sampler evaluates it on every move."""
    sizes = [n for n in type_sizes if n > 0]
    if not sizes:
        return 0.0
    return (len(sizes) * math.log(alpha_t) + sum(math.lgamma(n) for n in sizes) + math.lgamma(alpha_t)
            - math.lgamma(alpha_t + sum(sizes)))


@functools.lru_cache(maxsize=4096)
def _ibp_rate(n_instances: int, alpha_p: float, c_p: float) -> float:
    """alpha_p sum_{i=1}^{N} c_p / (i - 1 + c_p): the expected number of parts of a type with N instances."""
    return alpha_p * math.fsum(c_p / (i + c_p) for i in range(n_instances))


def ibp_structure_term(n_instances: int, part_counts, alpha_p: float, c_p: float) -> float:
    """Canonical two-parameter IBP of one type (5.13, 5.14): K log(c alpha) - alpha sum_i c / (i - 1 + c)
    + sum_k log B(m_k, N - m_k + c). Equals ``processes.ibp_log_prob`` plus sum over customers of log n_+!.
    Scalar math with the harmonic sum cached: the sampler evaluates it on every move."""
    lg, big = math.lgamma, math.lgamma(n_instances + c_p)
    return (len(part_counts) * math.log(c_p * alpha_p) - _ibp_rate(int(n_instances), alpha_p, c_p)
            + sum(lg(m) + lg(n_instances - m + c_p) - big for m in part_counts))


def part_predictive(config: SceneConfig, n, sx, sxx) -> tuple:
    """(df, mean, scale) of the 5.15 predictive t of a part's relative positions (Eq. A.7 with mu0 = 0,
    T0 = t0 I, d = 2) from its statistics (n, sx, sxx): the numpy scalar form of ``conjugate.nw_predictive``
    that the sampler calls in its inner loop (tests/test_scene_model.py checks them equal)."""
    kn = config.nw_kappa0 + n
    mu = sx / kn
    t_n = config.nw_t0 * np.eye(2) + sxx - kn * np.outer(mu, mu)
    df = config.nw_nu0 + n - 1
    return df, mu, t_n * (kn + 1) / (kn * df)


@functools.lru_cache(maxsize=16)
def nw_gamma_table(nu0: float, size: int = 4096) -> np.ndarray:
    v = nu0 + np.arange(size)
    return gammaln(v / 2) + gammaln(v / 2 - 0.5) - gammaln(nu0 / 2) - gammaln(nu0 / 2 - 0.5)


# --- the reference joint ------------------------------------------------------------------------------------

def _check_structure(structure, data: SceneData):
    if len(structure) != len(data.scenes):
        raise ValueError(f"structure: {len(structure)} scenes for {len(data.scenes)} in the data")
    for s, (sc, scene) in enumerate(zip(structure, data.scenes)):
        used = [i for inst in sc for i in inst["parts"].values()]
        if len(used) != len(set(used)) or any(not 0 <= i < scene.n_objects for i in used):
            raise ValueError(f"structure[{s}]: objects must be associated at most once and exist")


def log_joint(structure, data: SceneData, config: SceneConfig) -> float:
    """The resolved joint of the module docstring, computed from scratch with the conjugate building blocks.

    ``structure``: one list per scene of instances ``{"pose": (cx, cy, theta), "type": hashable, "parts":
    {part: object index}}``; unassociated objects are noise. Type and part names are arbitrary labels."""
    _check_structure(structure, data)
    n_labels = len(data.labels)
    total = 0.0
    type_sizes: dict = {}
    parts: dict = {}
    for sc, scene in zip(structure, data.scenes):
        n_assoc = sum(len(inst["parts"]) for inst in sc)
        used = {i for inst in sc for i in inst["parts"].values()}
        off = np.any(np.abs(scene.xy) > np.array([scene.width, scene.depth]) / 2, axis=1)
        if any(off[i] and i not in used for i in range(scene.n_objects)):
            return -math.inf  # a noise object off the table: the noise process' density is zero there
        total += scene_log_factor(scene.n_objects - n_assoc, len(sc), scene.area, n_labels, config.alpha_eps,
                                  config.alpha_c)
        total -= float(gammaln(scene.n_objects + 1))
        for inst in sc:
            if not pose_on_table(inst["pose"], scene):
                return -math.inf
            type_sizes[inst["type"]] = type_sizes.get(inst["type"], 0) + 1
            for k, i in inst["parts"].items():
                u = to_cover_frame(scene.xy[i], inst["pose"])
                parts.setdefault((inst["type"], k), []).append((u, scene.labels[i]))
    if type_sizes:
        assignment = np.concatenate([[n] * size for n, size in enumerate(type_sizes.values())])
        total += processes.crp_log_prob(assignment, config.alpha_t)
    prior = config.nw
    for t, size in type_sizes.items():
        counts = [len(v) for (tt, _), v in parts.items() if tt == t]
        total += ibp_structure_term(size, counts, config.alpha_p, config.c_p)
    for members in parts.values():
        u = np.array([m[0] for m in members])
        lab = np.bincount([m[1] for m in members], minlength=n_labels)
        total += float(conjugate.nw_log_marginal(prior, float(len(u)), jnp.asarray(u.sum(0)),
                                                 jnp.asarray(u.T @ u)))
        total += float(conjugate.dirmult_log_marginal(jnp.asarray(lab), config.label_beta))
    return total


# --- forward simulation -----------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _part_covariance_prior(nu0: float, t0: float):
    """Sigma ~ IW(T0 = t0 I, nu0) (5.15), frozen once: scipy builds a frozen distribution's docstrings anew each
    time, which cost more than the draws of a small simulation."""
    return stats.invwishart(df=nu0, scale=t0 * np.eye(2))


def sample_prior(rng: np.random.Generator, tables, labels, config: SceneConfig):
    """Simulate scenes from the model (5.1-5.7) on tables [(width, depth), ...]: (SceneData, structure).

    Instances are seated in the type CRP in scene order; each type's part IBP takes its instances in the same
    order; each new part draws Sigma ~ IW(T0, nu0), mu ~ N(0, Sigma / kappa0), gamma ~ Dir(beta). Objects of a
    scene are listed in uniformly random order. The structure uses the format of ``log_joint``."""
    n_labels = len(labels)
    type_sizes: list[int] = []
    type_parts: list[list[dict]] = []  # per type, per part: {"m", "mu", "factor" (of Sigma), "gamma"}
    scenes, structure = [], []
    iw = _part_covariance_prior(config.nw_nu0, config.nw_t0)
    for s, (width, depth) in enumerate(tables):
        area = width * depth
        objects, insts = [], []
        for _ in range(rng.poisson(config.alpha_c * area)):
            weights = np.array(type_sizes + [config.alpha_t], dtype=float)
            t = int(rng.choice(len(weights), p=weights / weights.sum()))
            if t == len(type_sizes):
                type_sizes.append(0)
                type_parts.append([])
            n_t = type_sizes[t]
            active = [k for k, p in enumerate(type_parts[t]) if rng.random() < p["m"] / (n_t + config.c_p)]
            for _ in range(rng.poisson(config.c_p * config.alpha_p / (n_t + config.c_p))):
                cov = np.atleast_2d(iw.rvs(random_state=rng))
                mu = rng.standard_normal(2) @ normal_factor(cov / config.nw_kappa0).T
                type_parts[t].append({"m": 0, "mu": mu, "factor": normal_factor(cov),
                                      "gamma": rng.dirichlet(np.full(n_labels, config.label_beta))})
                active.append(len(type_parts[t]) - 1)
            type_sizes[t] += 1
            pose = (rng.uniform(-width / 2, width / 2), rng.uniform(-depth / 2, depth / 2), rng.uniform(-np.pi, np.pi))
            assoc = {}
            for k in active:
                part = type_parts[t][k]
                part["m"] += 1
                u = part["mu"] + rng.standard_normal(2) @ part["factor"].T
                lab = int(rng.choice(n_labels, p=part["gamma"] / part["gamma"].sum()))
                assoc[k] = len(objects)
                objects.append((to_scene_frame(u[None], pose)[0], lab))
            insts.append({"pose": pose, "type": t, "parts": assoc})
        for _ in range(rng.poisson(config.alpha_eps)):
            objects.append((np.array([rng.uniform(-width / 2, width / 2), rng.uniform(-depth / 2, depth / 2)]),
                            int(rng.integers(n_labels))))
        order = rng.permutation(len(objects))
        where = np.empty(len(objects), dtype=np.int64)
        where[order] = np.arange(len(objects))
        for inst in insts:
            inst["parts"] = {k: int(where[i]) for k, i in inst["parts"].items()}
        xy = np.array([objects[i][0] for i in order]).reshape(-1, 2)
        labs = np.array([objects[i][1] for i in order], dtype=np.int64)
        scenes.append(Scene(f"prior{s}", float(width), float(depth), xy, labs))
        structure.append(insts)
    return SceneData(tuple(labels), tuple(scenes)), structure


def sample_objects(rng: np.random.Generator, structure, data: SceneData, config: SceneConfig) -> SceneData:
    """Redraw every object's location and label from p(z | T, t, d, a): noise objects uniform over their table
    and the labels, each part's objects from fresh part parameters (the collapsed likelihood's generative form).
    Object counts and indices are kept; used by the joint-distribution (Geweke) test."""
    _check_structure(structure, data)
    n_labels = len(data.labels)
    iw = _part_covariance_prior(config.nw_nu0, config.nw_t0)
    members: dict = {}
    for s, sc in enumerate(structure):
        for inst in sc:
            for k, i in inst["parts"].items():
                members.setdefault((inst["type"], k), []).append((s, i, inst["pose"]))
    xy = [np.column_stack([rng.uniform(-sc.width / 2, sc.width / 2, sc.n_objects),
                           rng.uniform(-sc.depth / 2, sc.depth / 2, sc.n_objects)]) for sc in data.scenes]
    labs = [rng.integers(n_labels, size=sc.n_objects) for sc in data.scenes]
    for key in sorted(members, key=repr):
        cov = np.atleast_2d(iw.rvs(random_state=rng))
        mu = rng.standard_normal(2) @ normal_factor(cov / config.nw_kappa0).T
        gamma = rng.dirichlet(np.full(n_labels, config.label_beta))
        factor = normal_factor(cov)
        for s, i, pose in members[key]:
            xy[s][i] = to_scene_frame((mu + rng.standard_normal(2) @ factor.T)[None], pose)[0]
            labs[s][i] = rng.choice(n_labels, p=gamma / gamma.sum())
    scenes = tuple(Scene(sc.id, sc.width, sc.depth, x.reshape(-1, 2), np.asarray(lab, dtype=np.int64))
                   for sc, x, lab in zip(data.scenes, xy, labs))
    return SceneData(data.labels, scenes)
