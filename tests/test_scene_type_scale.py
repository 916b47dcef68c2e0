"""The type scale move of inference/scene_type_scale.py: its mean density against scipy, its map an involution
with opposite log ratios, and a joint-distribution ("getting it right", Geweke 2004) test with planted bugs."""

import itertools

import numpy as np
import pytest
from scipy import stats
from test_scene_helpers import trained_state
from test_scene_part_params import CFG, _geweke_z

from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_part_params as PP
from spatialzoo.inference import scene_type_scale as TS


def test_mean_density_is_the_bivariate_t_of_the_normal_wishart_posterior():
    """``log_mean_density`` equals scipy's multivariate t with nu_n - 1 degrees of freedom, location mu_n and
    scale T_n / (kappa_n (nu_n - 1)), summed over parts."""
    rng = np.random.default_rng(0)
    total, ref = 0.0, 0.0
    for n in (1, 3, 12):
        u = rng.normal(size=(n, 2)) * [0.03, 0.01] + [0.1, -0.2]
        mu = u.mean(0) + rng.normal(size=2) * 0.01
        kn, nun = CFG.nw_kappa0 + n, CFG.nw_nu0 + n
        mun = u.sum(0) / kn
        tn = CFG.nw_t0 * np.eye(2) + u.T @ u - kn * np.outer(mun, mun)
        ref += stats.multivariate_t(mun, tn / (kn * (nun - 1)), df=nun - 1).logpdf(mu)
        total += TS.log_mean_density(CFG, [n], [u.sum(0)], [u.T @ u], [mu])
    assert total == pytest.approx(ref, rel=1e-12)


@pytest.fixture(scope="module")
def trained():
    return trained_state(5, 15)


def test_scale_and_its_inverse_restore_the_state_with_the_opposite_log_ratio(trained):
    """With the same means, lambda then 1 / lambda gives back every pose and the opposite log acceptance ratio
    (log p change plus log ratio); the moved state's joint is the reference model's."""
    problem, state = trained
    rng = np.random.default_rng(2)
    done = 0
    for t in sorted(state.types):
        _, n, sx, sxx, _ = I.type_arrays(problem, state.types[t])
        for mode, log_lam in itertools.product(TS.MODES, (-0.3, 0.05, 0.4)):
            mu, _ = PP.draw_part_params(rng, problem.config, n, sx, sxx)
            g = TS.Scaling(mode, log_lam, (0.6, 0.8))
            out = TS.propose_type_scale(rng, problem, state, t, mu=mu, scaling=g)
            if out is None:
                continue
            new, log_q = out
            back, log_back = TS.propose_type_scale(rng, problem, new, t, mu=mu, scaling=g._replace(log_lam=-log_lam))
            for a, b in zip(state.scenes, back.scenes):
                for p, q in zip(a.instances, b.instances):
                    assert np.allclose(p.pose, q.pose, atol=1e-9)
            forward = new.log_joint - state.log_joint + log_q
            backward = back.log_joint - new.log_joint + log_back
            assert forward == pytest.approx(-backward, abs=1e-7)
            assert new.log_joint == pytest.approx(I.M.log_joint(I.structure_of(new), problem.data, problem.config),
                                                  abs=1e-7)
            done += 1
    assert done >= 12


@pytest.mark.parametrize("mode", TS.MODES)
def test_each_map_is_undone_by_its_inverse_wherever_it_is_defined(mode):
    """For poses at any angle from their fit: where the map with lambda is defined, the map with 1 / lambda is
    defined at the image and gives the pose back (so no pose is reached by a move whose reverse is refused)."""
    rng = np.random.default_rng(5)
    done = 0
    for _ in range(2000):
        m = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(-np.pi, np.pi)])
        pose = (*rng.uniform(-0.4, 0.4, 2), rng.uniform(-np.pi, np.pi))
        g = TS.Scaling(mode, float(rng.normal(0, 0.5)), (0.6, 0.8))
        image = TS._scaled(pose, m, np.zeros(2), g)
        if image is None:
            continue
        back = TS._scaled(image, m, np.zeros(2), g._replace(log_lam=-g.log_lam))
        assert back is not None
        assert np.allclose(back[:2], pose[:2], atol=1e-9) and abs(np.angle(np.exp(1j * (back[2] - pose[2])))) < 1e-9
        done += 1
    assert done > 1000


@pytest.mark.parametrize("mode", TS.MODES)
def test_each_map_has_the_jacobian_its_log_ratio_uses(mode):
    """The determinant of step (3)'s map for one instance, by central differences, is exp of the log Jacobian
    that the move adds per instance (lambda^3 for "all", lambda otherwise)."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        m = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(-3, 3)])
        xbar = rng.uniform(-0.3, 0.3, 2)
        pose = m + rng.normal(0, [0.05, 0.05, 0.4])
        g = TS.Scaling(mode, float(rng.normal(0, 0.5)), tuple(np.array([1.0, 2.0]) / np.sqrt(5.0)))
        h, jac = 1e-6, np.zeros((3, 3))
        for a in range(3):
            step = np.eye(3)[a] * h
            jac[:, a] = (np.array(TS._scaled(pose + step, m, xbar, g)) - np.array(TS._scaled(pose - step, m, xbar, g))) / (2 * h)
        assert np.log(abs(np.linalg.det(jac))) == pytest.approx(TS._log_jacobian(1, g), abs=1e-6)


def _step(rng, problem, state):
    """Two shifts (5.19) of every instance (a trusted mixer of the poses the move leaves alone, e.g. a cover of
    one object) and six type scale moves of every type, all through the shared accept: (state, 0) for the
    Geweke harness of test_scene_part_params."""
    for s, sc in enumerate(state.scenes):
        for j in range(len(sc.instances)):
            for _ in range(2):
                state, _ = I.accept(rng, state, I.propose_shift(rng, problem, state, s, j))
    for _ in range(6):
        for t in sorted(state.types):
            state, ok = I.accept(rng, state, TS.propose_type_scale(rng, problem, state, t))
            _ACCEPTED.append(ok)
    return state, 0.0


_ACCEPTED: list = []


def test_type_scale_move_keeps_the_joint_of_poses_and_objects():
    _ACCEPTED.clear()
    z, _ = _geweke_z(_step)
    assert np.mean(_ACCEPTED) > 0.2
    assert np.all(np.abs(z) < 4.0), z


@pytest.mark.slow
@pytest.mark.parametrize("planted", [
    ("_log_jacobian", lambda n_moved, g: 0.0),  # the map's Jacobian left out (measured: max |z| 8.4)
    ("log_mean_density", lambda *args: 0.0),  # the augmented means' density ratio left out (measured: 5.2)
])
def test_type_scale_geweke_test_fails_on_planted_bugs(planted, monkeypatch):
    monkeypatch.setattr(TS, *planted)
    z, _ = _geweke_z(_step)
    assert np.max(np.abs(z)) > 4.0, z
