"""Bootstrapping, the 7-state motion model, Monte Carlo localization and the GP signal-strength maps."""

import numpy as np
import pandas as pd
import pytest

from spatialzoo import cli
from spatialzoo.data import rfid as data
from spatialzoo.inference import rfid as inf
from spatialzoo.models import rfid as models


@pytest.fixture(scope="module")
def office():
    return data.load_log(None)


@pytest.fixture(scope="module")
def market():
    train = data.supermarket_logs("train", scale=0.15)
    test = data.supermarket_logs("test", scale=0.3)[:2]
    return train, test


@pytest.fixture(scope="module")
def mapped_market(market):
    """The training logs' tags mapped with the plain (thesis) likelihood: 29 of 313 end up more than 1 m off."""
    train, _ = market
    sensor = inf.semi_autonomous_model(train)
    tm = inf.map_tags(data.concatenate_logs(train), sensor, inf.MappingSettings(n_particles=200), seed=0)
    motion = models.learn_motion_model([lg.poses[["x", "y", "theta", "motion_state"]].to_numpy() for lg in train])
    return sensor, tm, motion


def test_bootstrap_improves_on_the_cone_model(office):
    _, _, records = inf.bootstrap(office, "combined", iterations=3, settings=inf.MappingSettings(n_particles=200))
    errors = [r.mean_error_m for r in records]
    kls = [r.kl_detection for r in records]
    assert len(records) == 4 and records[0].iteration == 0
    assert min(errors[1:]) < errors[0] and kls[-1] < kls[0]
    with pytest.raises(ValueError, match="iterations"):
        inf.bootstrap(office, iterations=-1)


def test_bootstrap_runner_maps_from_the_reading_range_robustly(office):
    """The runner's mapping (``READ_RANGE`` box, robust likelihood) keeps every office tag within 1 m after 3
    bootstrapping iterations of the combined model; ``MappingSettings``' 4 m box misses tag O07 (first read
    6.3 m away), which stays metres off; and with the plain likelihood the cone model (iteration 0) maps the
    tags worse (measured 0.87 m mean error against 0.54 m robust, 200 particles)."""
    from spatialzoo.experiments import rfid as experiments

    settings = inf.MappingSettings(n_particles=200, max_range=experiments.READ_RANGE,
                                   outlier=experiments.MAP_OUTLIER)
    _, tm, records = inf.bootstrap(office, "combined", iterations=3, settings=settings)
    _, small_box, _ = inf.bootstrap(office, "combined", iterations=3, settings=inf.MappingSettings(n_particles=200))
    _, _, plain = inf.bootstrap(office, "combined", iterations=0,
                                settings=inf.MappingSettings(n_particles=200, max_range=experiments.READ_RANGE))
    assert inf.tag_errors(tm, office).max() < 1.0
    assert inf.tag_errors(small_box, office)[tm.tag_ids.index("O07")] > 2.0
    assert plain[0].mean_error_m > records[0].mean_error_m + 0.2
    with pytest.raises(ValueError, match="max_range"):
        experiments.run_bootstrap(office, iterations=1, max_range=-1.0)
    with pytest.raises(ValueError, match="outlier"):
        experiments.run_bootstrap(office, iterations=1, map_outlier=1.5)


def test_negative_information_changes_the_posterior(office):
    sensor = inf.semi_autonomous_model([office])
    sub = data.validate_log(data.RFIDLog(office.readings[office.readings.t < 40], office.poses[office.poses.t < 40],
                                         office.antennas, office.world))
    a = inf.map_tags(sub, sensor, inf.MappingSettings(n_particles=200), seed=0)
    b = inf.map_tags(sub, sensor, inf.MappingSettings(n_particles=200, negative=True), seed=0)
    assert a.tag_ids == b.tag_ids and np.abs(a.mean - b.mean).max() > 0.05


def _straight(n, v=0.8, state=1):
    t = np.arange(n) * 0.1
    return np.stack([v * t, np.zeros(n), np.zeros(n), np.full(n, state)], axis=1)


def test_motion_model_learns_velocities_and_transitions():
    moving = _straight(200)
    standing = _straight(100, v=0.0, state=0)
    standing[:, 0] = moving[-1, 0]
    mm = models.learn_motion_model([np.concatenate([moving, standing])])
    assert mm.velocity_mean[1, 0] == pytest.approx(0.8, abs=0.01) and mm.velocity_mean[0, 0] == pytest.approx(0)
    assert np.allclose(mm.transition.sum(1), 1.0)
    assert mm.transition[1, 1] > 0.95 and mm.transition[1, 0] > mm.transition[1, 2]


def test_mcl_tracks_the_cart_and_beats_dead_reckoning(market):
    train, test = market
    log = test[0]
    sensor = inf.semi_autonomous_model(train)
    motion = models.learn_motion_model([lg.poses[["x", "y", "theta", "motion_state"]].to_numpy() for lg in train])
    ids, xy = log.world.tags.tag.tolist(), log.world.tags[["x", "y"]].to_numpy()
    res = inf.localize(log, inf.GridObservation(sensor, xy), ids, motion, 500, seed=0)
    err = inf.localization_errors(res, log)
    assert res.mean_pose.shape == (len(log.poses), 3)
    assert err["position_error_m_mean"] < 1.0
    # without observations (empty readings) the filter drifts away
    blind = data.validate_log(data.RFIDLog(log.readings.iloc[:0], log.poses, log.antennas, log.world))
    res0 = inf.localize(blind, inf.GridObservation(sensor, xy), ids, motion, 500, seed=0)
    assert inf.localization_errors(res0, log)["position_error_m_mean"] > 2 * err["position_error_m_mean"]


def test_localization_refuses_unknown_tags(market):
    train, test = market
    ids = test[0].world.tags.tag.tolist()
    present = test[0].readings.tag.iloc[0]
    motion = models.learn_motion_model([train[0].poses[["x", "y", "theta", "motion_state"]].to_numpy()])
    with pytest.raises(ValueError, match=r"readings\.tag"):
        inf.localize(test[0], None, [t for t in ids if t != present], motion, 10)


def test_gp_maps_interpolate_training_data_and_respect_angle_wrap():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(0, 4, 60), rng.uniform(0, 2, 60), rng.uniform(-np.pi, np.pi, 60)])
    y = 6.0 + np.cos(x[:, 2]) + 0.3 * x[:, 0]
    gp = models.fit_gp_maps([x], [y], "pose", max_points=60, noise_sd=0.05)
    ll_true = models.gp_log_likelihood(gp, x[:5], 0, y[0])
    assert np.argmax(ll_true) == 0
    # angle wrap-around: theta = pi - eps and -pi + eps are neighbours
    q = np.array([[2.0, 1.0, np.pi - 0.01], [2.0, 1.0, -np.pi + 0.01]])
    k = models._gp_kernel("pose", 1.0, 1.0, 0.7)(np.c_[q[:1], [1.0]], np.c_[q[1:], [1.0]])
    assert k[0, 0] > 0.99
    point = models.fit_gp_maps([x], [y], "point", max_points=60, noise_sd=0.05)
    assert np.ptp(models.gp_log_likelihood(point, np.array([[2, 1, 0.0], [2, 1, 3.0]]), 0, 7.0)) < 1e-9
    with pytest.raises(ValueError, match="kind"):
        models.fit_gp_maps([x], [y], "circle")


def test_cli_bootstrap_writes_csv_and_figure(tmp_path):
    rc = cli.main(["rfid", "bootstrap", "--kind", "detection", "--iterations", "1", "--particles", "100",
                   "--out", str(tmp_path)])
    assert rc == 0
    table = pd.read_csv(tmp_path / "bootstrap.csv")
    assert list(table.iteration) == [0, 1] and (tmp_path / "bootstrap.png").exists()


def test_pose_noise_keeps_resampled_copies_apart():
    """Sec. 3.4 keeps a particle's velocities while its motion state stays, and moves the pose deterministically:
    identical copies (as resampling makes them) stay identical. ``pose_noise`` roughens them apart."""
    mm = models.MotionModel(np.eye(7), np.tile([0.8, 0.0, 0.0], (7, 1)), np.full((7, 3), 0.05))
    world = data.supermarket_world()
    det = inf.Detections(*(np.zeros(0, int),) * 3, np.zeros(0))
    x = np.tile(np.array([5.0, 1.2, 0.0, 0.8, 0.0, 0.0, 1.0]), (1, 400, 1))
    spreads = {}
    for sd in (0.0, 0.05):
        loc = inf.Localization(None, mm, data.CART_ANTENNAS, world, det, 10, x[0, 0, :3],
                                     pose_noise=(sd, sd, sd / 2))
        y = x.copy()
        rng = np.random.default_rng(0)
        for t in range(1, 10):
            y = loc.transition(rng, t, y)
        spreads[sd] = y[0, :, :3].std(0)
        if sd == 0.0:
            assert np.ptp(y[0, :, :3], axis=0).max() == 0.0  # every copy still identical
        assert np.allclose(y[0, :, 0].mean(), 5.0 + 9 * 0.08, atol=0.02)
    assert spreads[0.05] == pytest.approx([0.05 * 3, 0.05 * 3, 0.025 * 3], rel=0.25)
    with pytest.raises(ValueError, match="pose_noise"):
        inf.Localization(None, mm, data.CART_ANTENNAS, world, det, 10, x[0, 0, :3], pose_noise=-0.1)


def test_localization_steps_match_the_thesis_update_draw_for_draw():
    """The vectorized transition is Sec. 3.4's update (new motion state; new velocities from Eqs. 3.13-3.15
    only where it changed; deterministic pose step; then the roughening), drawing the same numbers from the
    same seed; antenna poses and the occupancy term equal the data module's."""
    rng = np.random.default_rng(3)
    mm = models.MotionModel(rng.dirichlet(np.ones(7), 7), rng.normal(0, 0.5, (7, 3)), rng.uniform(0.05, 0.3, (7, 3)))
    world = data.supermarket_world()
    det = inf.Detections(*(np.zeros(0, int),) * 3, np.zeros(0))
    loc = inf.Localization(None, mm, data.CART_ANTENNAS, world, det, 5, np.array([5.0, 1.2, 0.0]),
                           pose_noise=(0.1, 0.2, 0.05))
    x = loc.initial(np.random.default_rng(0), 300)
    x[0, :, 2] = rng.uniform(-np.pi, np.pi, 300)
    got = loc.transition(np.random.default_rng(7), 1, x)
    r = np.random.default_rng(7)
    m = x[0, :, 6].astype(int)
    u = r.random((300, 1))
    new = np.array([min(int(np.sum(np.cumsum(mm.transition[k]) < ui)), 6) for k, ui in zip(m, u[:, 0])])
    v = x[0, :, 3:6].copy()
    ch = new != m
    v[ch] = mm.velocity_mean[new[ch]] + mm.velocity_sd[new[ch]] * r.standard_normal((ch.sum(), 3))
    th = x[0, :, 2]
    pose = np.column_stack([x[0, :, 0] + 0.1 * (np.cos(th) * v[:, 0] - np.sin(th) * v[:, 1]),
                            x[0, :, 1] + 0.1 * (np.sin(th) * v[:, 0] + np.cos(th) * v[:, 1]), th + 0.1 * v[:, 2]])
    pose += np.array([0.1, 0.2, 0.05]) * r.standard_normal((300, 3))
    pose[:, 2] = (pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.array_equal(got[0, :, 6], new) and np.array_equal(got[0, :, 3:6], v)
    assert np.allclose(got[0, :, :3], pose, rtol=0, atol=1e-12)
    ant = inf._antenna_poses(got[0], data.CART_ANTENNAS[[1, 0, 1]])
    ref = data.antenna_poses(got[0, :, :3], data.CART_ANTENNAS)[:, [1, 0, 1]]
    assert np.allclose(ant, ref, rtol=0, atol=1e-12)
    px, py = rng.uniform(-2, 35, 2000), rng.uniform(-2, 23, 2000)  # some outside the map (occupied)
    assert np.array_equal(loc._log_occupancy(px, py), np.where(world.occupied(px, py), -20.0, 0.0))


def test_mcl_with_mapped_tags_tracks_only_with_the_robust_likelihood_and_roughening(market, mapped_market):
    """Issue 5: with mapped tags (some metres off) the thesis' MCL (plain Eq. 3.3, deterministic pose update)
    loses the cart on this 50 s log in some of three seeds (whether seed 0 does is a coin flip: measured 0.28,
    5.8 and 7.9 m mean error for seeds 0-2); the defaults (robust likelihood, pose roughening) track it."""
    _, test = market
    sensor, tm, motion = mapped_market
    log = test[1]

    def errors(outlier, noise, seed):
        res = inf.localize(log, inf.GridObservation(sensor, tm.mean, outlier), tm.tag_ids, motion, 500, seed=seed,
                           unknown_tags="ignore", pose_noise=noise)
        return inf.localization_errors(res, log)

    default = errors(inf.DEFAULT_OUTLIER, inf.DEFAULT_POSE_NOISE, 0)
    assert default["position_error_m_mean"] < 0.5 and default["position_error_m_best"] < 0.7
    assert max(errors(0.0, (0.0, 0.0, 0.0), seed)["position_error_m_mean"] for seed in range(3)) > 1.0


def test_grid_observation_from_the_carts_equals_the_antenna_pose_path():
    """``GridObservation.from_cart`` (what ``Localization`` calls) is the log-likelihood at the antenna poses of
    ``_antenna_poses``; the headings' cached cos/sin follow headings changed in place."""
    rng = np.random.default_rng(1)
    g = models.DEFAULT_GRID
    sensor = models.SensorModel(g, rng.uniform(0.01, 0.9, g.shape), rng.normal(3.0, 0.5, g.shape),
                                rng.uniform(0.1, 0.5, g.shape))
    cart = np.column_stack([rng.uniform(0, 10, (500, 2)), rng.uniform(-np.pi, np.pi, 500)])
    tag_xy = cart[:20, :2] + rng.uniform(-3, 3, (20, 2))
    offsets, tags, log_rssi = data.CART_ANTENNAS[[1, 0, 1, 0]], rng.integers(0, 20, 4), rng.normal(3.0, 1.0, 4)
    for outlier in (0.0, 0.1):
        obs = inf.GridObservation(sensor, tag_xy, outlier)
        for k in (1, 4):
            want = obs(inf._antenna_poses(cart, offsets[:k]), tags[:k], log_rssi[:k])
            got = obs.from_cart(cart, (np.cos(cart[:, 2]), np.sin(cart[:, 2])), offsets[:k], tags[:k], log_rssi[:k])
            assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    mm = models.MotionModel(np.eye(7), np.zeros((7, 3)), np.ones((7, 3)))
    det = inf.Detections(*(np.zeros(0, int),) * 3, np.zeros(0))
    loc = inf.Localization(None, mm, data.CART_ANTENNAS, data.supermarket_world(), det, 5, cart[0])
    th = cart[:, 2].copy()
    loc._cos_sin(th)
    th += 0.5
    assert np.array_equal(loc._cos_sin(th)[1], np.sin(th))


def test_bootstrap_stops_at_an_interrupt_and_keeps_what_it_did(office, interrupt_progress):
    """A KeyboardInterrupt in the second iteration's filters (after its third step; each filter step is one
    progress update, as in ``test_fit_pf_reports_an_interrupt``) ends the bootstrap there with a warning: two
    records (iterations 0 and 1) and the partly filtered map."""
    settings = inf.MappingSettings(n_particles=50)
    n_steps = inf.map_tags(office, inf.semi_autonomous_model([office]), settings).n_steps
    interrupt_progress(n_steps + 3)
    with pytest.warns(RuntimeWarning, match="interrupted in iteration 1 after 3 of"):
        _, tm, records = inf.bootstrap(office, "combined", iterations=3, settings=settings)
    assert [r.iteration for r in records] == [0, 1] and tm.interrupted and tm.n_steps_done == 3
