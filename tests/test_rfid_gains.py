"""Tag gains (``SensorModel.tag_log_likelihood``): the marginal over a tag's gain, the tag filter's evidence, the
bootstrap that learns a model with tag gains and keeps its best-evidence iteration, and the gains in tag maps and
localization."""

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.special import logsumexp
from test_rfid_models import smooth_model

from spatialzoo import cli
from spatialzoo.data import rfid as data
from spatialzoo.experiments import rfid as experiments
from spatialzoo.inference import particle_filter as pf
from spatialzoo.inference import rfid as inf
from spatialzoo.models import rfid as models


def _one_tag(seed=3, k=12, m=4, gain=0.6):
    """K detections of one tag, their Delta at M candidate locations (the first the true one), and log-RSSI with
    the tag's ``gain`` and one outlier."""
    rng = np.random.default_rng(seed)
    rel = np.stack([rng.uniform(0, 3, (k, m)), rng.uniform(-1.5, 1.5, (k, m))], -1)
    z = 7.5 - 0.6 * np.hypot(rel[:, 0, 0], rel[:, 0, 1]) + gain + 0.3 * rng.standard_normal(k)
    z[0] += 3.0
    return rel, z


def _quadrature(sensor, rel, z, outlier, tau):
    """log int N(o; 0, tau^2) prod_k p(z_k | Delta_k, o) do and the posterior mean and sd of o, per location,
    on a grid of 20,001 gains over +-12 tau."""
    o = np.linspace(-12 * tau, 12 * tau, 20001)
    out = []
    for m in range(rel.shape[1]):
        ll = sensor.robust_log_likelihood(np.repeat(rel[:, m:m + 1], len(o), 1), z[:, None], outlier, o).sum(0)
        w = ll - 0.5 * (o / tau) ** 2 - np.log(tau * np.sqrt(2 * np.pi))
        post = np.exp(w - logsumexp(w))
        mean = (post * o).sum()
        out.append((logsumexp(w) + np.log(o[1] - o[0]), mean, np.sqrt((post * o * o).sum() - mean**2)))
    return np.array(out).T


@pytest.mark.parametrize("kind", ["combined", "rssi"])
@pytest.mark.parametrize("tau", [0.3, 1.0])
def test_the_gain_marginal_is_exact_without_outliers(kind, tau):
    """Closed form against quadrature (log-likelihood, posterior mean and sd of the gain) at outlier 0."""
    sensor = smooth_model(kind)
    rel, z = _one_tag()
    ll, mean, sd = sensor.tag_log_likelihood(rel, z, 0.0, tau)
    q = _quadrature(sensor, rel, z, 0.0, tau)
    assert np.allclose(ll, q[0], atol=1e-6) and np.allclose(mean, q[1], atol=1e-6) and np.allclose(sd, q[2],
                                                                                                       atol=1e-6)


def test_the_robust_gain_marginal_is_a_laplace_approximation_at_the_mode():
    """With outliers (eps 0.3): the EM steps reach a stationary point of the log integrand, and the Laplace value
    there is within 1 nat of quadrature (measured: 0.09-0.51 nats below it over these four locations at 10 steps,
    up to 1.2 at the default 3); the detection kind has no RSSI, so no gain."""
    sensor = smooth_model()
    rel, z = _one_tag()
    tau, eps = 1.0, 0.3
    ll, mean, _ = sensor.tag_log_likelihood(rel, z, eps, tau, em_steps=200)
    for m in range(rel.shape[1]):
        def log_integrand(o, m=m):
            return sensor.robust_log_likelihood(rel[:, m], z, eps, o).sum() - 0.5 * (o / tau) ** 2
        h = 1e-5
        assert abs(log_integrand(mean[m] + h) - log_integrand(mean[m] - h)) / (2 * h) < 1e-4
    q = _quadrature(sensor, rel, z, eps, tau)
    assert np.all(np.abs(sensor.tag_log_likelihood(rel, z, eps, tau, em_steps=10)[0] - q[0]) < 1.0)
    assert np.all(ll <= q[0] + 1e-9)
    detection = smooth_model("detection")
    ll_d, gain_d, _ = detection.tag_log_likelihood(rel, z, eps, tau)
    assert np.allclose(ll_d, detection.robust_log_likelihood(rel, z[:, None], eps).sum(0)) and not gain_d.any()


def test_no_gain_is_the_plain_robust_likelihood():
    sensor = smooth_model()
    rel, z = _one_tag()
    for eps in (0.0, 0.2):
        ll, gain, _ = sensor.tag_log_likelihood(rel, z, eps, 0.0)
        assert np.allclose(ll, sensor.robust_log_likelihood(rel, z[:, None], eps).sum(0)) and not gain.any()
    with pytest.raises(ValueError, match="tag_gain_sd"):
        models.SensorModel(sensor.grid, sensor.p_detect, sensor.rssi_mean, sensor.rssi_sd, tag_gain_sd=-0.1)


@pytest.fixture(scope="module")
def office():
    return data.office_log()


@pytest.mark.parametrize("gain_sd", [0.0, 0.5])
def test_the_tag_filter_estimates_the_evidence_of_each_tag(office, gain_sd):
    """``TagMap.log_evidence`` of the one-step tag filter (init readings) against log int L(l) / area dl over its
    prior box on a 1 cm grid, for two tags, with and without tag gains (robust likelihood, eps 0.3), within four
    standard errors of the importance-sampling estimate, sqrt(1 / ESS - 1 / N)."""
    sensor = replace(inf.semi_autonomous_model([office]), tag_gain_sd=gain_sd)
    settings = inf.MappingSettings(n_particles=4000, max_range=experiments.READ_RANGE, outlier=0.3, init="readings")
    tm = inf.map_tags(office, sensor, settings, seed=1)
    d = inf.detections(office, tm.tag_ids)
    low, high = inf.prior_boxes(office.antenna_poses(), d, len(tm.tag_ids), settings.max_range, "readings")
    ant = office.antenna_poses()[d.cycle, d.antenna]
    for g in (0, 5):
        rows = d.tag == g
        centre = tm.mean[g]  # the likelihood's mass lies within a few cm of the estimate: integrate +-1 m there
        xs = np.arange(centre[0] - 1.0, centre[0] + 1.0, 0.01) + 0.005
        ys = np.arange(centre[1] - 1.0, centre[1] + 1.0, 0.01) + 0.005
        pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
        ll = inf.gain_fit(sensor, ant[rows], d.log_rssi[rows], pts, 0.3)[0]
        exact = logsumexp(ll) + np.log(0.01**2) - np.log(np.prod(high[g] - low[g]))
        se = np.sqrt(1.0 / pf.effective_sample_size(tm.log_weights[0, g]) - 1.0 / settings.n_particles)
        assert abs(tm.log_evidence[0, g] - exact) < 4 * se, (g, tm.log_evidence[0, g], exact, se)
    if gain_sd > 0:
        assert tm.gain is not None and tm.gain.shape == (len(tm.tag_ids),)
        mean, _ = inf.tag_gains(office, sensor, tm.tag_ids, tm.mean, 0.3)
        assert np.allclose(tm.gain, mean)
    else:
        assert tm.gain is None


def test_bootstrap_with_tag_gains_keeps_the_iteration_of_highest_evidence(office):
    settings = inf.MappingSettings(n_particles=100, max_range=experiments.READ_RANGE, outlier=0.3, init="readings")
    sensor, tm, records = inf.bootstrap(office, "combined", iterations=3, settings=settings, tag_gain_sd=0.5)
    evidence = [r.log_evidence for r in records]
    chosen = [r.iteration for r in records if r.selected]
    assert chosen == [int(np.argmax(evidence))]
    assert records[0].tag_gain_sd == 0.0 and all(r.tag_gain_sd > 0 for r in records[1:])
    assert sensor.tag_gain_sd == records[chosen[0]].tag_gain_sd
    assert np.isclose(tm.log_evidence[0].sum(), evidence[chosen[0]])
    assert (tm.gain is not None) == (chosen[0] > 0)
    # the model of the chosen iteration maps its own map again (same seed): the selection returns that pair
    again = inf.map_tags(office, sensor, settings, seed=chosen[0])
    assert np.allclose(again.mean, tm.mean)
    with pytest.raises(ValueError, match="tag_gain_sd"):
        inf.bootstrap(office, "combined", 1, inf.MappingSettings(n_particles=50, init="first"), tag_gain_sd=0.5)
    with pytest.raises(ValueError, match="tag_gain_sd"):
        inf.bootstrap(office, "detection", 1, settings, tag_gain_sd=0.5)
    with pytest.raises(ValueError, match="tag_gain_sd"):
        inf.bootstrap(office, "combined", 1, settings, tag_gain_sd=-1.0)
    with pytest.raises(ValueError, match="init 'first'"):
        inf.map_tags(office, replace(sensor, tag_gain_sd=0.5), inf.MappingSettings(n_particles=50))


def test_localization_takes_each_tags_gain_off_its_readings(office):
    sensor = inf.semi_autonomous_model([office])
    rng = np.random.default_rng(0)
    xy = office.world.tags[["x", "y"]].to_numpy(float)
    gain = rng.normal(0.0, 0.5, len(xy))
    poses = np.column_stack([rng.uniform(2, 8, (50, 2)), rng.uniform(-3, 3, 50)])[:, None, :].repeat(3, 1)
    tags, z = np.array([0, 4, 9]), rng.normal(-3.0, 1.0, 3)
    with_gain = inf.GridObservation(sensor, xy, 0.1, gain)(poses, tags, z)
    rel = np.stack([data.relative_position(poses[:, k], xy[t]) for k, t in enumerate(tags)])  # (K, N, 2)
    expected = np.logaddexp(np.log(0.9) + sensor.log_likelihood(rel, (z - gain[tags])[:, None], True),
                            np.log(0.1) + sensor.outlier_log_likelihood(z)[:, None]).sum(0)
    assert np.allclose(with_gain, expected)
    assert not np.allclose(with_gain, inf.GridObservation(sensor, xy, 0.1)(poses, tags, z))
    with pytest.raises(ValueError, match="tag_gain"):
        inf.GridObservation(sensor, xy, 0.1, gain[:3])


def test_cli_bootstrap_writes_gains_and_localize_needs_them(tmp_path, capsys):
    out = tmp_path / "boot"
    rc = cli.main(["rfid", "bootstrap", "--kind", "combined", "--iterations", "1", "--particles", "100",
                   "--out", str(out)])
    assert rc == 0
    sensor, _, _ = models.load_sensor(out / "sensor.json")
    tags = data.load_tag_map(out / "tags.csv")
    table = pd.read_csv(out / "bootstrap.csv")
    assert table.selected.sum() == 1 and {"log_evidence", "tag_gain_sd"} <= set(table.columns)
    chosen = int(table[table.selected].iteration.iloc[0])
    assert sensor.tag_gain_sd == pytest.approx(table.tag_gain_sd[chosen])
    assert ("gain" in tags) == (sensor.tag_gain_sd > 0)
    raw = json.loads((out / "sensor.json").read_text())
    raw["tag_gain_sd"] = 0.5
    (tmp_path / "gain.json").write_text(json.dumps(raw))
    tags[["tag", "x", "y"]].rename(columns={"tag": "id"}).to_csv(tmp_path / "plain.csv", index=False)
    rc = cli.main(["rfid", "localize", "--data", str(data.log_prefix(None)), "--tags", str(tmp_path / "plain.csv"),
                   "--sensor", str(tmp_path / "gain.json"), "--model", "combined", "--out", str(tmp_path / "loc")])
    assert rc != 0 and "gain: missing" in capsys.readouterr().err and not (tmp_path / "loc").exists()
    for flags in (["--tag-gain-sd", "-1"], ["--init", "first", "--tag-gain-sd", "0.5"]):
        rc = cli.main(["rfid", "bootstrap", "--iterations", "1", *flags, "--out", str(tmp_path / "bad")])
        assert rc != 0 and "--tag-gain-sd" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_a_model_with_tag_gains_maps_the_office_tags_better(office):
    """Semi-autonomous learning with tag gains (the office simulator gives its tags gains of sd 0.3): mapping
    with known poses, init readings, 300 particles (measured 0.069 m without, 0.033 m with tau 0.3 at 500)."""
    settings = inf.MappingSettings(n_particles=300, max_range=experiments.READ_RANGE, init="readings")
    plain = inf.tag_errors(inf.map_tags(office, inf.semi_autonomous_model([office]), settings), office)
    gains = inf.semi_autonomous_model([office], tag_gain_sd=0.3)
    assert gains.tag_gain_sd == 0.3
    with_gains = inf.tag_errors(inf.map_tags(office, gains, settings), office)
    assert with_gains.mean() < 0.75 * plain.mean()


def test_fit_rfid_takes_tag_gains_from_its_config_and_refuses_them_where_they_do_not_apply(office):
    """pf and the numpyro twin with tag gains (the twin samples them: tag_gain); init first and the cone model
    have none."""
    from spatialzoo.zoo import RunSettings
    from spatialzoo.zoo import rfid as zoo

    run = RunSettings(chains=1, draws=20, warmup=20, seed=0, progress=False)
    idata = zoo.fit("pf", office, zoo.load_config({"tag_gain_sd": 0.3, "n_particles": 100}), run)
    assert idata.posterior.tag_x.shape[-1] == len(inf.mapped_tag_ids(office))
    twin = zoo.fit("numpyro", office, zoo.load_config({"tag_gain_sd": 0.3}), run)
    assert twin.posterior.tag_gain.shape == twin.posterior.tag_x.shape
    for cfg, sampler in (({"tag_gain_sd": 0.3, "init": "first"}, "pf"), ({"tag_gain_sd": 0.3, "sensor": "cone"}, "pf")):
        with pytest.raises(ValueError, match="tag_gain_sd"):
            zoo.fit(sampler, office, zoo.load_config(cfg), run)
    with pytest.raises(ValueError, match="tag_gain_sd"):
        zoo.load_config({"tag_gain_sd": -0.1})


def test_the_tag_filter_and_the_numpyro_twin_agree_with_tag_gains():
    """One tag whose readings carry a gain of 0.8 (log units), a model with tag gains (tau 0.5), outlier 0: the
    tag filter (gains integrated out, init readings) and NUTS (gains sampled) give the same location posterior,
    and NUTS' mean gain is the filter's posterior mean gain at its mapped location."""
    import arviz as az
    from test_rfid_models import log_from_model

    sensor = replace(smooth_model(), tag_gain_sd=0.5)
    log = log_from_model(smooth_model(), 4, seed=11)
    log = replace(log, readings=log.readings.assign(rssi=log.readings.rssi * np.exp(0.8)))
    settings = inf.MappingSettings(n_particles=3000, max_range=experiments.READ_RANGE, init="readings")
    tm = inf.map_tags(log, sensor, settings, seed=0, replicas=4)
    xy = pf.resample_draws(np.random.default_rng(0), tm.particles[:, 0], tm.log_weights[:, 0], 1000)
    filt = az.summary(az.from_dict(posterior={"tag_x": xy[..., 0], "tag_y": xy[..., 1]}), round_to="none")
    low, high = inf.prior_boxes(log.antenna_poses(), inf.detections(log, ["A"]), 1, settings.max_range, "readings")
    draws = inf.nuts_tag_locations(log, sensor, ["A"], low, high, chains=4, draws=400, warmup=300, seed=0,
                                   chain_method="vectorized").posterior
    nuts = az.summary(az.from_dict(posterior={k: v[..., 0] for k, v in draws.items()}), round_to="none")
    assert (nuts["r_hat"] < 1.02).all() and (filt["r_hat"] < 1.02).all()
    for var in ("tag_x", "tag_y"):
        se = np.hypot(filt.loc[var, "mcse_mean"], nuts.loc[var, "mcse_mean"])
        assert abs(filt.loc[var, "mean"] - nuts.loc[var, "mean"]) < 4 * se + 0.01
        assert filt.loc[var, "sd"] == pytest.approx(nuts.loc[var, "sd"], rel=0.2)
    assert nuts.loc["tag_gain", "mean"] == pytest.approx(tm.gain[0], abs=4 * nuts.loc["tag_gain", "mcse_mean"] + 0.02)
