"""The blocked pose update of inference/scene_part_params.py: its parameter draws against the normal-Wishart
posterior, and a joint-distribution ("getting it right", Geweke 2004) test of the move on a fixed structure."""

import dataclasses
import functools
import math

import numpy as np
import pytest
from scipy import stats

from spatialzoo.data.scene import Scene, SceneData
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_part_params as PP
from spatialzoo.models import conjugate as C
from spatialzoo.models import scene as M
from spatialzoo.numeric import normal_factor

CFG = M.SceneConfig(nw_t0=0.04, nw_kappa0=1.0)  # parts ~20 cm wide: poses wander over the tables within ~100 draws
TABLES = ((1.0, 0.8), (1.2, 0.6))
# per scene, per instance: (type, parts); the single-part instance is proposed in the centre-given-angle mode
LAYOUT = (((0, (0, 1, 2)), (0, (0, 1))), ((0, (1, 2)), (1, (0,))))
IW = stats.invwishart(df=CFG.nw_nu0, scale=CFG.nw_t0 * np.eye(2))


def test_part_params_follow_the_normal_wishart_posterior():
    """Mean of mu, mean of Sigma and covariance of mu against the posterior of ``models.conjugate.nw_posterior``
    (Eqs. A.1-A.6; nu_n = 11: Sigma's variance is finite)."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=(7, 2)) * [0.02, 0.01] + [0.1, -0.05]
    n, sx, sxx = np.full(4000, 7.0), np.tile(u.sum(0), (4000, 1)), np.tile(u.T @ u, (4000, 1, 1))
    mu, prec = PP.draw_part_params(rng, CFG, n, sx, sxx)
    cov = np.linalg.inv(prec)
    mun, kn, nun, tn = (np.asarray(a) for a in C.nw_posterior(CFG.nw, 7.0, u.sum(0), u.T @ u))
    expect_cov = tn / (nun - 3)
    sd_cov = np.sqrt(np.diag(expect_cov))
    assert np.all(np.abs(cov.mean(0) - expect_cov) < 5 * np.outer(sd_cov, sd_cov) / math.sqrt(4000 * (nun - 6)))
    sd_mu = np.sqrt(np.diag(expect_cov / kn))
    assert np.all(np.abs(mu.mean(0) - mun) < 4 * sd_mu / math.sqrt(4000))
    assert np.allclose(np.cov(mu.T), expect_cov / kn, rtol=0.15, atol=0.15 * sd_mu.prod())


def _draw_objects(rng, poses):
    """y ~ p(y | poses): every part's (mu, Sigma) from the prior, each object u ~ N(mu, Sigma), x = c + R u
    (numpy's normal draws, each covariance factored once: ``normal_factor``)."""
    params = {}
    scenes = []
    for s, ((w, d), insts) in enumerate(zip(TABLES, LAYOUT)):
        xy = []
        for (t, parts), (cx, cy, th) in zip(insts, poses[s]):
            for k in parts:
                if (t, k) not in params:
                    cov = IW.rvs(random_state=rng)
                    params[t, k] = rng.standard_normal(2) @ normal_factor(cov / CFG.nw_kappa0).T, normal_factor(cov)
                mu, factor = params[t, k]
                u = mu + rng.standard_normal(2) @ factor.T
                c, sn = math.cos(th), math.sin(th)
                xy.append([cx + c * u[0] - sn * u[1], cy + sn * u[0] + c * u[1]])
        xy = np.array(xy)
        scenes.append(Scene(f"s{s}", w, d, xy, np.zeros(len(xy), dtype=np.int64)))
    return SceneData(("a",), tuple(scenes))


def _structure(poses):
    out = []
    for s, insts in enumerate(LAYOUT):
        o, sc = 0, []
        for (t, parts), pose in zip(insts, poses[s]):
            sc.append({"pose": tuple(pose), "type": t, "parts": {k: o + r for r, k in enumerate(parts)}})
            o += len(parts)
        out.append(sc)
    return out


def _uniform_poses(rng):
    return [[(rng.uniform(-w / 2, w / 2), rng.uniform(-d / 2, d / 2), rng.uniform(-math.pi, math.pi))
             for _ in insts] for (w, d), insts in zip(TABLES, LAYOUT)]


def _stats(data, poses):
    """g(y, z): each instance's centre over its table's half sizes and (cos, sin) of its angle; the log of the
    spread of every part's relative positions (of both y and z), and their sum."""
    g = []
    rel: dict = {}
    for s, ((w, d), insts) in enumerate(zip(TABLES, LAYOUT)):
        o = 0
        for (t, parts), pose in zip(insts, poses[s]):
            g += [2 * pose[0] / w, 2 * pose[1] / d, math.cos(pose[2]), math.sin(pose[2])]
            u = M.to_cover_frame(data.scenes[s].xy[o:o + len(parts)], pose).reshape(-1, 2)
            for r, k in enumerate(parts):
                rel.setdefault((t, k), []).append(u[r])
            o += len(parts)
    spreads = [math.log(np.sum((u - u.mean(0)) ** 2)) for u in map(np.array, (rel[key] for key in sorted(rel)))
               if len(u) >= 2]
    return np.array(g + spreads + [sum(spreads)])


@functools.lru_cache(maxsize=2)
def _forward(draws, seed):
    """g of ``draws`` marginal-conditional draws (z uniform, y ~ p(y | z)), shared by the tests of one seed."""
    rng = np.random.default_rng([seed, 0])
    return np.array([_stats(_draw_objects(rng, p), p) for p in (_uniform_poses(rng) for _ in range(draws))])


def _geweke_z(propose, draws=8000, seed=0):
    """z-scores of the successive-conditional simulator (y ~ p(y | z), z ~ the move) against the
    marginal-conditional one (z uniform, y ~ p(y | z)), batch means for the former's standard errors."""
    forward = _forward(draws, seed)
    rng = np.random.default_rng([seed, 1])
    poses, chain, moved = _uniform_poses(rng), [], 0
    for _ in range(draws):
        data = _draw_objects(rng, poses)
        problem = I.make_problem(data, CFG)
        state = I.state_from_structure(problem, _structure(poses))
        proposal = propose(rng, problem, state)
        if proposal is not None:
            state, moved = proposal[0], moved + 1
            poses = [[inst.pose for inst in sc.instances] for sc in state.scenes]
        chain.append(_stats(data, poses))
    chain = np.array(chain)
    batches = chain.reshape(40, -1, chain.shape[1]).mean(1)
    se = np.sqrt(forward.var(0) / draws + batches.var(0, ddof=1) / 40)
    return (chain.mean(0) - forward.mean(0)) / se, moved / draws


def test_part_params_move_keeps_the_joint_of_poses_and_objects():
    z, moved = _geweke_z(PP.propose_part_params)
    assert moved > 0.5
    assert np.all(np.abs(z) < 4.0), z


def _without_proposal_ratio(rng, problem, state):
    """A planted bug: the Laplace proposal treated as symmetric (log q(T) - log q(T') dropped)."""
    lap_log_q = PP.P.Laplace.log_q
    PP.P.Laplace.log_q = lambda self, pose: 0.0
    try:
        return PP.propose_part_params(rng, problem, state)
    finally:
        PP.P.Laplace.log_q = lap_log_q


def _too_tight(rng, problem, state):
    """A planted bug: the parameters drawn with half the prior scale t0 (Sigma too small)."""
    draw = PP.draw_part_params
    PP.draw_part_params = lambda rng, cfg, n, sx, sxx: draw(rng, dataclasses.replace(cfg, nw_t0=cfg.nw_t0 / 2),
                                                             n, sx, sxx)
    try:
        return PP.propose_part_params(rng, problem, state)
    finally:
        PP.draw_part_params = draw


@pytest.mark.parametrize("propose", [_without_proposal_ratio, _too_tight])
def test_part_params_geweke_test_fails_on_planted_bugs(propose):
    z, _ = _geweke_z(propose)
    assert np.max(np.abs(z)) > 4.0, z
