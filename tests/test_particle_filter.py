"""The generic particle filter against exact answers: a Kalman filter and a conjugate static model."""

import numpy as np
import pytest
from scipy.stats import norm

from spatialzoo.inference import particle_filter as pf

A = np.array([[1.0, 0.1], [0.0, 0.95]])  # position, velocity
Q = np.diag([0.02, 0.05]) ** 2 * 10
H = np.array([1.0, 0.0])
R_OBS = 0.3**2
M0, P0 = np.zeros(2), np.eye(2)


def _simulate(n_steps, seed=1):
    rng = np.random.default_rng(seed)
    x = rng.multivariate_normal(M0, P0)
    ys = []
    for t in range(n_steps):
        if t > 0:
            x = A @ x + rng.multivariate_normal(np.zeros(2), Q)
        ys.append(H @ x + np.sqrt(R_OBS) * rng.standard_normal())
    return np.array(ys)


def _kalman(ys):
    means, log_lik = [], 0.0
    m, p = M0, P0
    for t, y in enumerate(ys):
        if t > 0:
            m, p = A @ m, A @ p @ A.T + Q
        s = H @ p @ H + R_OBS
        log_lik += norm.logpdf(y, H @ m, np.sqrt(s))
        k = p @ H / s
        m, p = m + k * (y - H @ m), p - np.outer(k, H @ p)
        means.append(m)
    return np.array(means), log_lik


class LinearGaussian(pf.StateSpaceModel):
    def __init__(self, ys, n_batch):
        self.ys, self.n_batch, self.n_steps = ys, n_batch, len(ys)
        self.chol_q = np.linalg.cholesky(Q)

    def initial(self, rng, n):
        return rng.multivariate_normal(M0, P0, size=(self.n_batch, n))

    def transition(self, rng, t, x):
        return x @ A.T + rng.standard_normal(x.shape) @ self.chol_q.T

    def log_observation(self, t, x):
        return norm.logpdf(self.ys[t], x @ H, np.sqrt(R_OBS))


def test_pf_matches_kalman_means_and_log_likelihood():
    ys = _simulate(40)
    kf_means, kf_loglik = _kalman(ys)
    n_batch = 16
    out = pf.run(LinearGaussian(ys, n_batch), 2000, seed=3,
                 summarize=lambda t, x, lw: pf.weighted_mean_cov(x, lw)[0])
    means = np.stack(out.summaries)  # (T, B, 2)
    assert out.n_resampled.min() > 0
    # filtering means: batch average within 5 Monte Carlo standard errors at every step
    se = means.std(axis=1, ddof=1) / np.sqrt(n_batch) + 1e-12
    assert np.all(np.abs(means.mean(axis=1) - kf_means) < 5 * se + 0.01)
    # log-likelihood: each estimate close, and their average within 5 standard errors
    se_ll = out.log_evidence.std(ddof=1) / np.sqrt(n_batch)
    assert abs(out.log_evidence.mean() - kf_loglik) < 5 * se_ll + 0.02
    assert np.all(np.abs(out.log_evidence - kf_loglik) < 0.5)


def test_pf_detects_a_wrong_model():
    """The comparison above has power: the filter on the wrong observation noise misses the Kalman answer."""
    ys = _simulate(40)
    _, kf_loglik = _kalman(ys)

    class Wrong(LinearGaussian):
        def log_observation(self, t, x):
            return norm.logpdf(self.ys[t], x @ H, 0.6)

    out = pf.run(Wrong(ys, 8), 2000, seed=3)
    se_ll = out.log_evidence.std(ddof=1) / np.sqrt(8)
    assert abs(out.log_evidence.mean() - kf_loglik) > 5 * se_ll + 0.02


class StaticMean(pf.StateSpaceModel):
    """Unknown 2-D mean with a N(0, s0^2 I) prior observed in N(mu, s^2 I) noise: conjugate, static."""

    static = True

    def __init__(self, ys, s0, s, n_batch):
        self.ys, self.s0, self.s, self.n_batch, self.n_steps = ys, s0, s, n_batch, len(ys)

    def initial(self, rng, n):
        return self.s0 * rng.standard_normal((self.n_batch, n, 2))

    def log_observation(self, t, x):
        return norm.logpdf(self.ys[t], x, self.s).sum(-1)


def test_liu_west_static_filter_matches_conjugate_posterior():
    rng = np.random.default_rng(0)
    truth, s0, s = np.array([1.5, -0.7]), 2.0, 1.0
    ys = truth + s * rng.standard_normal((60, 2))
    prec = 1 / s0**2 + len(ys) / s**2
    post_mean, post_sd = ys.sum(0) / s**2 / prec, 1 / np.sqrt(prec)
    out = pf.run(StaticMean(ys, s0, s, 8), 1000, seed=2, liu_west_gamma=0.95)
    assert out.n_resampled.min() >= 3
    mean, cov = pf.weighted_mean_cov(out.particles, out.log_weights)
    assert np.allclose(mean.mean(0), post_mean, atol=4 * post_sd / np.sqrt(8 * 50))
    assert np.allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)).mean(0), post_sd, rtol=0.2)
    # exact log-evidence of the conjugate model, per coordinate
    from scipy.stats import multivariate_normal
    exact = sum(multivariate_normal(np.zeros(len(ys)), s**2 * np.eye(len(ys)) + s0**2).logpdf(ys[:, j])
                for j in range(2))
    assert abs(out.log_evidence.mean() - exact) < 0.3


def test_liu_west_move_keeps_mean_and_covariance():
    rng = np.random.default_rng(5)
    x = rng.multivariate_normal([1.0, 2.0], [[1.0, 0.6], [0.6, 2.0]], size=(1, 200_000))
    mean, cov = pf.weighted_mean_cov(x, np.zeros((1, x.shape[1])))
    moved = pf.liu_west_move(rng, x, mean, cov, 0.95)
    m2, c2 = pf.weighted_mean_cov(moved, np.zeros((1, x.shape[1])))
    assert np.allclose(m2, mean, atol=0.01) and np.allclose(c2, cov, atol=0.03)
    a, h2 = pf.liu_west_coefficients(0.95)
    assert a == pytest.approx((3 * 0.95 - 1) / 1.9) and h2 == pytest.approx(1 - a * a)


def test_systematic_resampling_is_unbiased_and_batched():
    rng = np.random.default_rng(0)
    w = np.array([[0.1, 0.2, 0.3, 0.4], [0.97, 0.01, 0.01, 0.01]])
    counts = np.zeros_like(w)
    for _ in range(2000):
        idx = pf.systematic_resample(rng, np.log(w))
        counts += np.stack([np.bincount(row, minlength=4) for row in idx])
    assert np.allclose(counts / (2000 * 4), w, atol=0.01)
    # systematic: each count is floor or ceil of N w
    idx = pf.systematic_resample(rng, np.log(w))
    c = np.stack([np.bincount(row, minlength=4) for row in idx])
    assert np.all((c == np.floor(4 * w)) | (c == np.ceil(4 * w)))


def test_ess_and_bad_arguments():
    assert pf.effective_sample_size(np.zeros((1, 10)))[0] == pytest.approx(10)
    assert pf.effective_sample_size(np.log([[1.0, 1e-30, 1e-30]]))[0] == pytest.approx(1)
    with pytest.raises(ValueError, match="n_particles"):
        pf.run(StaticMean(np.zeros((3, 2)), 1, 1, 1), 1)
    with pytest.raises(ValueError, match="liu_west_gamma"):
        pf.run(StaticMean(np.zeros((3, 2)), 1, 1, 1), 10, liu_west_gamma=0.2)


def test_systematic_resampling_of_a_single_filter():
    """The single-filter fast path (B = 1) returns exactly the batched path's answer for the same uniform (the
    first filter of a batch draws the same uniform from the same generator), counts floor or ceil of N w, and is
    unbiased."""
    w = np.array([0.05, 0.3, 0.15, 0.02, 0.48])
    other = np.full(5, 0.2)
    for seed in range(50):
        single = pf.systematic_resample(np.random.default_rng(seed), np.log(w)[None])
        batched = pf.systematic_resample(np.random.default_rng(seed), np.log(np.stack([w, other])))
        assert single.shape == (1, 5) and np.array_equal(single[0], batched[0])
        c = np.bincount(single[0], minlength=5)
        assert np.all((c == np.floor(5 * w)) | (c == np.ceil(5 * w)))
    rng = np.random.default_rng(1)
    counts = sum(np.bincount(pf.systematic_resample(rng, np.log(w)[None], 7)[0], minlength=5) for _ in range(3000))
    assert np.allclose(counts / (3000 * 7), w, atol=0.01)


class Counter(pf.StateSpaceModel):
    """x_0 = a distinct label per particle, x_t = x_{t-1} + 1, and weights that favour some labels: resampling
    shuffles the particles, and a correct genealogy gives paths that rise by exactly 1 per step."""

    def __init__(self, n_steps):
        self.n_steps = n_steps

    def initial(self, rng, n):
        return (1000.0 * np.arange(n))[None, :, None]

    def transition(self, rng, t, x):
        return x + 1.0

    def log_observation(self, t, x):
        return -4.0 * np.sin(x[..., 0] / 1000.0 * (t + 1)) ** 2


def test_ancestral_paths_follow_the_genealogy():
    out = pf.run(Counter(30), 50, seed=0, trace=lambda x: x.copy())
    assert out.n_resampled[0] >= 3
    traces, ancestors = out.history
    assert traces.shape == (30, 1, 50, 1) and ancestors.shape == (30, 1, 50)
    best = int(np.argmax(out.log_weights[0]))
    path = pf.ancestral_path(out.history, [best])[:, 0, 0]
    assert path[-1] == out.particles[0, best, 0]
    assert np.array_equal(np.diff(path), np.ones(29)) and path[0] % 1000 == 0
    assert any(not np.array_equal(a[0], np.arange(50)) for a in ancestors)
    assert out.summaries == [] and pf.run(Counter(3), 5).history is None


def test_interrupt_keeps_the_steps_finished_and_says_so(monkeypatch, capsys, interrupt_progress):
    """A KeyboardInterrupt during the third step returns the state after that step, flagged ``interrupted``
    with ``n_steps_done`` 3 and a line saying so, the same state as a filter over the first three steps only;
    one before the first step finished is re-raised."""
    ys = _simulate(40)
    whole = pf.run(Counter(30), 50, seed=0, trace=lambda x: x.copy(), summarize=lambda t, x, lw: t)
    assert not whole.interrupted and whole.n_steps_done == 30
    interrupt_progress(3)
    out = pf.run(Counter(30), 50, seed=0, trace=lambda x: x.copy(), summarize=lambda t, x, lw: t)
    assert out.interrupted and out.n_steps_done == 3
    assert out.summaries == [0, 1, 2] and out.history[0].shape == (3, 1, 50, 1)
    assert "interrupted after 3 of 30 steps" in capsys.readouterr().out
    monkeypatch.undo()
    short = pf.run(Counter(3), 50, seed=0)
    assert np.array_equal(out.particles, short.particles) and np.array_equal(out.log_weights, short.log_weights)
    assert np.array_equal(out.log_evidence, short.log_evidence)

    class InterruptedAtOnce(LinearGaussian):
        def log_observation(self, t, x):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pf.run(InterruptedAtOnce(ys, 2), 100, seed=0)
