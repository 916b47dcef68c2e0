"""The grid sensor model (Eq. 3.3), its learning from counts, and PF versus NUTS on tag posteriors."""

import arviz as az
import numpy as np
import pandas as pd
import pytest

from spatialzoo.data import rfid as data
from spatialzoo.inference import particle_filter as pf
from spatialzoo.inference import rfid as inf
from spatialzoo.models import rfid as models

GRID = models.Grid(-2.0, 5.0, -3.5, 3.5, 0.25)


def smooth_model(kind="combined"):
    """A known, smooth sensor model on the grid (a lobe in front of the antenna)."""
    cu, cv = GRID.centres()
    u, v = np.meshgrid(cu, cv, indexing="ij")
    p = 0.02 + 0.28 * np.exp(-((u - 1.2) ** 2) / 1.5 - v**2 / 0.8)
    mu = 7.5 - 0.6 * np.hypot(u, v)
    sd = 0.25 + 0.05 * np.hypot(u, v)
    return models.SensorModel(GRID, p, mu, sd, kind)


def log_from_model(sensor, n_passes, seed, tag=(5.0, 1.3)):
    """A straight corridor with one tag, readings drawn from ``sensor`` itself (a well-specified model)."""
    rng = np.random.default_rng(seed)
    xs = np.concatenate([np.linspace(0.0, 10.0, 100) if k % 2 == 0 else np.linspace(10.0, 0.0, 100)
                         for k in range(n_passes)])
    th = np.concatenate([np.zeros(100) if k % 2 == 0 else np.full(100, np.pi) for k in range(n_passes)])
    ys = np.repeat(-0.8 + 1.4 * (np.arange(n_passes) % 8) / 7, 100)
    poses = pd.DataFrame({"t": np.arange(len(xs)) * 0.1, "x": xs, "y": ys, "theta": th, "motion_state": 1})
    world = data.World("line", np.zeros((60, 220), bool), 0.05, (-0.5, -1.5),
                       pd.DataFrame({"tag": ["A"], "x": [tag[0]], "y": [tag[1]]}))
    ant = data.antenna_poses(poses[["x", "y", "theta"]].to_numpy(), data.CART_ANTENNAS)
    rel = data.relative_position(ant, np.asarray(tag))  # (T, A, 2)
    p = models.bilinear(GRID, sensor.p_detect, rel)
    hit = rng.random(p.shape) < p
    mu = models.bilinear(GRID, sensor.rssi_mean, rel)
    sd = np.exp(models.bilinear(GRID, np.log(sensor.rssi_sd), rel))
    log_s = mu + sd * rng.standard_normal(p.shape)
    ti, ai = np.nonzero(hit)
    readings = pd.DataFrame({"t": poses.t.to_numpy()[ti], "antenna": ai, "tag": "A", "rssi": np.exp(log_s[ti, ai])})
    return data.validate_log(data.RFIDLog(readings, poses, data.CART_ANTENNAS.copy(), world))


def test_bilinear_interpolates_exactly_at_centres_and_linearly_between():
    cu, cv = GRID.centres()
    u, v = np.meshgrid(cu, cv, indexing="ij")
    plane = 2.0 * u - 3.0 * v + 1.0
    pts = np.array([[cu[3], cv[5]], [0.37, -1.21], [2.9, 0.05]])
    assert np.allclose(models.bilinear(GRID, plane, pts), 2 * pts[:, 0] - 3 * pts[:, 1] + 1)
    # clamped outside the grid
    assert models.bilinear(GRID, plane, np.array([[50.0, 0.05]]))[0] == pytest.approx(2 * cu[-1] - 0.15 + 1)


def test_likelihood_components_add_up():
    sm = smooth_model()
    rel = np.array([[1.0, 0.2], [2.5, -0.4]])
    s = np.array([7.0, 6.0])
    comb = sm.log_likelihood(rel, s, True)
    det = sm.with_kind("detection").log_likelihood(rel, s, True)
    rss = sm.with_kind("rssi").log_likelihood(rel, s, True)
    assert np.allclose(comb, det + rss)
    p = models.bilinear(GRID, sm.p_detect, rel)
    assert np.allclose(det, np.log(p))
    assert np.allclose(sm.log_likelihood(rel, s, False, negative=True), np.log1p(-p))
    assert np.allclose(sm.log_likelihood(rel, s, False, negative=False), 0.0)


def test_learning_recovers_a_known_model_from_counts():
    truth = smooth_model()
    log = log_from_model(truth, 160, seed=3)
    learned = inf.semi_autonomous_model([log], GRID, beta_prior=(0.5, 10.0))
    front = (learned.n_pos + learned.n_neg) > 100
    assert front.sum() >= 10
    assert np.abs(learned.p_detect - truth.p_detect)[front].max() < 0.12
    dense = learned.n_pos > 20
    assert np.abs(learned.rssi_mean - truth.rssi_mean)[dense].max() < 0.25
    kl = models.symmetric_kl(learned, truth)
    assert kl["detection"] < models.symmetric_kl(models.cone_model(GRID, np.log(log.readings.rssi)), truth)["detection"]
    with pytest.raises(ValueError, match="beta_prior"):
        models.learn(GRID, models.Counts(*(np.zeros(GRID.shape),) * 4), beta_prior=(0, 1))


def _pf_idata(log, sensor, chains=4, draws=1000, n_particles=3000, seed=0):
    tm = inf.map_tags(log, sensor, inf.MappingSettings(n_particles=n_particles), seed=seed, replicas=chains)
    rng = np.random.default_rng(seed)
    draws_xy = pf.resample_draws(rng, tm.particles[:, 0], tm.log_weights[:, 0], draws)  # (chains, draws, 2)
    return az.from_dict(posterior={"tag_x": draws_xy[..., 0], "tag_y": draws_xy[..., 1]})


def _nuts_idata(log, sensor, chains=4, draws=400, warmup=300, seed=0):
    settings = inf.MappingSettings()  # the prior box of ``_pf_idata``'s filter
    low, high = inf.prior_boxes(log.antenna_poses(), inf.detections(log, ["A"]), 1, settings.max_range, settings.init)
    samples = inf.nuts_tag_locations(log, sensor, ["A"], low, high, chains=chains, draws=draws, warmup=warmup,
                                     seed=seed, chain_method="vectorized").posterior
    return az.from_dict(posterior={k: v[..., 0] for k, v in samples.items()})


def test_pf_and_nuts_agree_on_a_single_tag():
    sensor = smooth_model()
    log = log_from_model(sensor, 4, seed=11)
    a, b = _pf_idata(log, sensor), _nuts_idata(log, sensor)
    sa, sb = az.summary(a, round_to="none"), az.summary(b, round_to="none")
    assert (sb["r_hat"] < 1.02).all() and (sa["r_hat"] < 1.02).all()
    for var in ("tag_x", "tag_y"):
        se = np.hypot(sa.loc[var, "mcse_mean"], sb.loc[var, "mcse_mean"])
        assert abs(sa.loc[var, "mean"] - sb.loc[var, "mean"]) < 4 * se + 0.01
        assert sa.loc[var, "sd"] == pytest.approx(sb.loc[var, "sd"], rel=0.2)


def test_posteriors_concentrate_on_the_truth_as_readings_grow():
    sensor = smooth_model()
    sds, errs = [], []
    for passes in (1, 4, 16, 64):
        log = log_from_model(sensor, passes, seed=5)
        s = az.summary(_pf_idata(log, sensor, chains=2, draws=500, n_particles=2000), round_to="none")
        sds.append(float(np.hypot(s.loc["tag_x", "sd"], s.loc["tag_y", "sd"])))
        errs.append(float(np.hypot(s.loc["tag_x", "mean"] - 5.0, s.loc["tag_y", "mean"] - 1.3)))
    assert sds[0] > sds[1] > sds[2] > sds[3] and sds[3] < 0.06
    assert all(e < 3 * sd + 0.02 for e, sd in zip(errs, sds)) and errs[3] < 0.1


@pytest.mark.slow
def test_nuts_concentrates_on_the_truth():
    sensor = smooth_model()
    nuts = az.summary(_nuts_idata(log_from_model(sensor, 64, seed=5), sensor, chains=2, draws=300, warmup=200),
                      round_to="none")
    assert float(np.hypot(nuts.loc["tag_x", "mean"] - 5.0, nuts.loc["tag_y", "mean"] - 1.3)) < 0.1
    assert float(np.hypot(nuts.loc["tag_x", "sd"], nuts.loc["tag_y", "sd"])) < 0.1


def test_corner_table_interpolation_equals_bilinear():
    sensor = smooth_model()
    rel = np.random.default_rng(0).uniform(-9.0, 9.0, (400, 3, 2))  # many outside the grid (clamped)
    fast = np.moveaxis(sensor._interpolate(rel), 0, -1)
    assert np.allclose(fast, models.bilinear(GRID, sensor.stacked, rel), rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", models.KINDS)
def test_robust_likelihood_is_the_outlier_mixture(kind):
    sensor = smooth_model(kind)
    rng = np.random.default_rng(1)
    rel = np.column_stack([rng.uniform(-2, 5, 200), rng.uniform(-3.5, 3.5, 200)])
    s = rng.normal(7.0, 1.0, 200)
    plain = sensor.log_likelihood(rel, s, True)
    assert np.array_equal(sensor.robust_log_likelihood(rel, s, 0.0), plain)
    p_peak, m0, sd0 = sensor.outlier_moments
    out = np.zeros(200)
    if kind != "rssi":
        out += np.log(p_peak)
    if kind != "detection":
        out += -0.5 * ((s - m0) / sd0) ** 2 - np.log(sd0 * np.sqrt(2 * np.pi))
    robust = sensor.robust_log_likelihood(rel, s, 0.2)
    assert np.allclose(robust, np.log(0.8 * np.exp(plain) + 0.2 * np.exp(out)))
    assert np.all(robust >= np.log(0.2) + out - 1e-12)  # the floor
    far = m0 + 60.0 * sd0  # p_out underflows in the linear domain: still finite, the floor
    assert np.allclose(sensor.robust_log_likelihood(rel[:3], far, 0.2),
                       np.logaddexp(np.log(0.8) + sensor.log_likelihood(rel[:3], far, True),
                                    np.log(0.2) + sensor.outlier_log_likelihood(far)))
    # behind the antenna with a loud reading: the plain model all but rules the pose out, the robust one not
    behind = sensor.log_likelihood(np.array([[-1.9, 3.4]]), 8.5, True)[0]
    assert sensor.robust_log_likelihood(np.array([[-1.9, 3.4]]), 8.5, 0.2)[0] > behind + (kind != "rssi") * 1.0
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="outlier"):
            sensor.robust_log_likelihood(rel, s, bad)
        with pytest.raises(ValueError, match="outlier"):
            inf.GridObservation(sensor, np.zeros((1, 2)), bad)
        with pytest.raises(ValueError, match="outlier"):
            inf.MappingSettings(outlier=bad)
