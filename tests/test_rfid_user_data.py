"""Chapter 3 on a user's own data (issue 13): ids as text, RSSI units, a tag filter that an early far reading
cannot strand, ``rfid bootstrap`` without true tags, ``rfid localize --tags --sensor`` and bad input."""

import dataclasses
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from spatialzoo import cli
from spatialzoo.data import default_path
from spatialzoo.data import rfid as data
from spatialzoo.inference import rfid as inf
from spatialzoo.models import rfid as models
from spatialzoo.zoo import rfid as zoo

ROOT = Path(__file__).resolve().parents[1]


def _alt_generator():
    spec = importlib.util.spec_from_file_location("alt_rfid_generator", ROOT / "scripts" / "alt_rfid_generator.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _office_files(tmp_path, with_tags=True, name="office"):
    prefix = tmp_path / name
    for suffix in ("readings.csv", "poses.csv", "antennas.csv", "map.npz") + (("tags.csv",) if with_tags else ()):
        shutil.copy(default_path(f"rfid_office_{suffix}"), f"{prefix}_{suffix}")
    return prefix


def test_tag_ids_are_read_as_text(tmp_path):
    """Leading zeros, an exponent-like id and a mix of numeric and text ids survive the round trip, in the log
    and in a tag map file."""
    office = data.load_log(None)
    ids = {t: new for t, new in zip(office.world.tags.tag, ["007", "1E10", "A1", "10"] + [f"{k:04d}" for k in
                                                                                          range(24)])}
    tags = office.world.tags.assign(tag=office.world.tags.tag.map(ids))
    log = dataclasses.replace(office, readings=office.readings.assign(tag=office.readings.tag.map(ids)),
                              world=dataclasses.replace(office.world, tags=tags))
    data.save_log(log, tmp_path / "ids")
    back = data.load_log(tmp_path / "ids")
    assert back.world.tags.tag.tolist() == tags.tag.tolist()
    assert set(back.readings.tag) == set(log.readings.tag) and "007" in set(back.readings.tag)
    assert inf.mapped_tag_ids(back)[:3] == ["007", "1E10", "A1"]
    tags.rename(columns={"tag": "id"}).to_csv(tmp_path / "map.csv", index=False)
    assert data.load_tag_map(tmp_path / "map.csv").tag.tolist()[:4] == ["007", "1E10", "A1", "10"]


def test_dbm_readings_give_the_same_model_up_to_the_offset(tmp_path):
    """RSSI in dBm (any sign) is the log power on another scale: the learned means shift by the offset, the
    spreads and detection probabilities stay; linear readings must be positive and the refusal names the unit."""
    office = data.load_log(None)
    dbm = office.readings.assign(rssi=10 * np.log10(office.readings.rssi) - 60.0)
    log = data.validate_log(dataclasses.replace(office, readings=dbm, rssi_unit="dbm"))
    assert np.allclose(log.log_rssi(), office.log_rssi() - 6.0 * np.log(10.0))
    a, b = inf.semi_autonomous_model([office]), inf.semi_autonomous_model([log])
    assert np.allclose(a.rssi_sd, b.rssi_sd) and np.allclose(a.p_detect, b.p_detect)
    assert np.allclose(a.rssi_mean - b.rssi_mean, 6.0 * np.log(10.0))
    with pytest.raises(ValueError, match="readings.rssi: must be positive with rssi_unit 'linear'.*dbm"):
        data.validate_log(dataclasses.replace(log, rssi_unit="linear"))
    with pytest.raises(ValueError, match="rssi_unit"):
        data.load_log(None, rssi_unit="dB")


def test_a_tag_first_read_far_away_during_a_spin_is_not_stranded():
    """The failure of issue 13, reproduced on the second generator: tag 00066 is first read 8 m away while the
    cart spins; the thesis' sequential filter (init "first", the default of ``fit rfid`` before the issue, and
    with the 7 m box alike) ends metres off in most seeds although the batch likelihood prefers the true spot by
    hundreds of nats. ``fit rfid``'s default filter (init "readings") maps it within 0.2 m in every seed."""
    mapping, _ = _alt_generator().alt_logs(0)
    sensor = inf.semi_autonomous_model([mapping])
    keep = (mapping.readings.tag == "00066").to_numpy()
    log = dataclasses.replace(mapping, readings=mapping.readings[keep].reset_index(drop=True),
                              cycle=np.asarray(mapping.cycle)[keep])
    ant = log.antenna_poses()[log.cycle[0], log.readings.antenna[0]]
    truth = log.world.tags.set_index("tag").loc["00066", ["x", "y"]].to_numpy(float)
    assert np.hypot(*(ant[:2] - truth)) > 4.5 and log.poses.motion_state[log.cycle[0]] in (3, 4)
    settings = zoo.mapping_settings(zoo.load_config({}))
    thesis = dataclasses.replace(settings, init="first")
    d = inf.detections(log, ["00066"])
    a = log.antenna_poses()[d.cycle, d.antenna]

    def batch_ll(xy):
        return float(sensor.log_likelihood(data.relative_position(a, xy), d.log_rssi, True).sum())

    fixed, stranded = [], []
    for seed in range(4):
        fixed.append(float(inf.tag_errors(inf.map_tags(log, sensor, settings, seed=seed), log)[0]))
        tm = inf.map_tags(log, sensor, thesis, seed=seed)
        stranded.append((float(inf.tag_errors(tm, log)[0]), batch_ll(tm.mean[0])))
    assert max(fixed) < 0.2
    far = [(e, ll) for e, ll in stranded if e > 1.0]
    assert len(far) >= 3 and all(ll < batch_ll(truth) - 100 for _, ll in far)


@pytest.fixture(scope="module")
def booted(tmp_path_factory):
    """``rfid bootstrap`` on the office log without its tags file (2 iterations, combined)."""
    tmp = tmp_path_factory.mktemp("boot")
    prefix = _office_files(tmp, with_tags=False)
    rc = cli.main(["rfid", "bootstrap", "--data", str(prefix), "--kind", "combined", "--iterations", "2",
                   "--particles", "150", "--out", str(tmp / "out")])
    assert rc == 0
    return prefix, tmp / "out"


def test_bootstrap_without_true_tags_writes_the_map_and_the_sensor_model(booted):
    _, out = booted
    tags = pd.read_csv(out / "tags.csv", dtype={"id": str})
    gains = ["gain"] if models.load_sensor(out / "sensor.json")[0].tag_gain_sd > 0 else []
    assert list(tags.columns) == ["id", "x", "y", "spread"] + gains and len(tags) == 28 and (tags.spread > 0).all()
    truth = data.load_log(None).world.tags.set_index("tag").loc[tags.id]
    err = np.hypot(tags.x - truth.x.to_numpy(), tags.y - truth.y.to_numpy())
    assert np.median(err) < 0.5
    table = pd.read_csv(out / "bootstrap.csv")
    assert table.mean_error_m.isna().all() and (out / "bootstrap.png").exists()
    raw = json.loads((out / "sensor.json").read_text())
    assert raw["format"] == models.SENSOR_FORMAT and raw["rssi_unit"] == "linear" and "motion" in raw
    sensor, unit, motion = models.load_sensor(out / "sensor.json")
    assert sensor.kind == "combined" and unit == "linear" and motion.transition.shape == (7, 7)
    assert np.isclose(sensor.rssi_sd.min(), np.min(raw["rssi_sd"]))


def test_localize_with_the_users_map_and_sensor_model(booted, tmp_path):
    prefix, boot = booted
    out = tmp_path / "loc"
    rc = cli.main(["rfid", "localize", "--data", str(prefix), "--tags", str(boot / "tags.csv"), "--sensor",
                   str(boot / "sensor.json"), "--particles", "300", "--out", str(out)])
    assert rc == 0
    traj = pd.read_csv(out / "trajectory.csv")
    assert list(traj.columns) == ["t", "x", "y", "theta", "path_x", "path_y", "path_theta"]
    poses = data.load_log(None).poses
    assert len(traj) == len(poses)
    err = np.hypot(traj.path_x - poses.x, traj.path_y - poses.y)
    table = pd.read_csv(out / "localization.csv")
    assert table.position_error_m_path[0] == pytest.approx(err.mean(), abs=1e-3) and err.mean() < 1.0
    # without true poses (no P_poses.csv): a start pose, no errors
    blind = tmp_path / "blind"
    for suffix in ("readings.csv", "antennas.csv", "map.npz"):
        shutil.copy(f"{prefix}_{suffix}", f"{blind}_{suffix}")
    start = [str(v) for v in poses[["x", "y", "theta"]].iloc[0]]
    rc = cli.main(["rfid", "localize", "--data", str(blind), "--tags", str(boot / "tags.csv"), "--sensor",
                   str(boot / "sensor.json"), "--particles", "100", "--start", *start, "--out", str(tmp_path / "b")])
    assert rc == 0
    assert not any(c.startswith("position_error") for c in pd.read_csv(tmp_path / "b" / "localization.csv"))
    assert len(pd.read_csv(tmp_path / "b" / "trajectory.csv")) >= len(poses) - 10


def _bad_inputs(boot, tmp_path):
    tags = pd.read_csv(boot / "tags.csv", dtype={"id": str})
    pd.concat([tags, tags.iloc[[3]]]).to_csv(tmp_path / "dup.csv", index=False)
    tags.iloc[1:].to_csv(tmp_path / "short.csv", index=False)
    raw = json.loads((boot / "sensor.json").read_text())
    (tmp_path / "v2.json").write_text(json.dumps({**raw, "format": "spatialzoo.rfid.sensor/2"}))
    first = tags.id[0]
    return [("dup.csv", "sensor.json", rf"tags.id: duplicate ids \['{tags.id[3]}'\] in '.*dup.csv'"),
            ("tags.csv", "v2.json", (r"sensor model: '.*v2.json': format: expected 'spatialzoo.rfid.sensor/1', got "
                                     r"'spatialzoo.rfid.sensor/2'")),
            ("short.csv", "sensor.json", (rf"readings.tag: 1 tag\(s\) not in the tag map '.*short.csv' \(readings of "
                                          rf"'.*_readings.csv'\), e.g. \['{first}'\]"))]


def test_bad_user_files_are_refused_by_file_and_field_before_anything_is_written(booted, tmp_path, capsys):
    import re

    prefix, boot = booted
    for tags, sensor, message in _bad_inputs(boot, tmp_path):
        src = {"tags.csv": boot / "tags.csv", "sensor.json": boot / "sensor.json"}
        out = tmp_path / f"out-{tags}-{sensor}"
        rc = cli.main(["rfid", "localize", "--data", str(prefix), "--tags", str(src.get(tags, tmp_path / tags)),
                       "--sensor", str(src.get(sensor, tmp_path / sensor)), "--particles", "50", "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and re.search(message, err), err
        assert not out.exists()


def test_localize_flag_combinations_are_checked(booted, tmp_path, capsys):
    prefix, boot = booted
    rc = cli.main(["rfid", "localize", "--data", str(prefix), "--tags", str(boot / "tags.csv"), "--out",
                   str(tmp_path / "x")])
    assert rc == 2 and "--tags and --sensor" in capsys.readouterr().err
    rc = cli.main(["rfid", "localize", "--data", str(prefix), "--tags", str(boot / "tags.csv"), "--sensor",
                   str(boot / "sensor.json"), "--model", "gp_pose", "--out", str(tmp_path / "x")])
    assert rc == 2 and "--train" in capsys.readouterr().err
    rc = cli.main(["rfid", "localize", "--data", str(prefix), "--tags", str(boot / "tags.csv"), "--sensor",
                   str(boot / "sensor.json"), "--rssi-unit", "dbm", "--out", str(tmp_path / "x")])
    assert rc == 2 and "learned from 'linear' readings" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_sensor_file_round_trip_and_refusals(tmp_path):
    office = data.load_log(None)
    sensor = inf.semi_autonomous_model([office])
    motion = models.learn_motion_model([office.poses[["x", "y", "theta", "motion_state"]].to_numpy(float)])
    models.save_sensor(tmp_path / "s.json", sensor.with_kind("rssi"), "dbm", motion)
    back, unit, m = models.load_sensor(tmp_path / "s.json")
    assert unit == "dbm" and back.kind == "rssi" and np.allclose(back.rssi_mean, sensor.rssi_mean)
    assert np.allclose(m.velocity_sd, motion.velocity_sd) and np.allclose(back.n_pos, sensor.n_pos)
    raw = json.loads((tmp_path / "s.json").read_text())
    for change, field in (({"p_detect": raw["p_detect"][1:]}, "p_detect: must have shape"),
                          ({"rssi_sd": (-np.asarray(raw["rssi_sd"])).tolist()}, "rssi_sd: value out of range"),
                          ({"kind": "both"}, "kind"), ({"rssi_unit": "dB"}, "rssi_unit"),
                          ({"motion": {"dt": 0.1}}, "motion")):
        (tmp_path / "bad.json").write_text(json.dumps({**raw, **change}))
        with pytest.raises(ValueError, match=f"'.*bad.json': {field}"):
            models.load_sensor(tmp_path / "bad.json")
    with pytest.raises(ValueError, match=r"sensor model: '.*none.json': no such file"):
        models.load_sensor(tmp_path / "none.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"sensor model: '.*list.json': must hold a JSON object, got list"):
        models.load_sensor(tmp_path / "list.json")


def test_fit_config_keys_of_the_issue(tmp_path):
    cfg = zoo.load_config({})
    assert cfg.max_range == models.READ_RANGE and cfg.init == "readings"
    assert zoo.mapping_settings(zoo.load_config({"map_outlier": 0.3})).outlier == 0.3
    office = data.load_log(None)
    with pytest.raises(ValueError, match="config.map_outlier"):
        zoo.fit("numpyro", office, zoo.load_config({"map_outlier": 0.3}), zoo.MODEL.demo_settings)
    with pytest.raises(ValueError, match="rssi_unit 'linear'"):
        zoo.fit("pf", dataclasses.replace(office, readings=office.readings.assign(rssi=-office.readings.rssi)),
                zoo.load_config({}), zoo.MODEL.demo_settings)


def test_mapping_from_all_readings_uses_negative_information():
    """With ``negative`` the weights of ``ReadingsTagMapping`` also hold every non-detection's 1 - p(d | Delta):
    on the first 40 s of the office log they move the posterior and bring the tags closer."""
    office = data.load_log(None)
    sensor = inf.semi_autonomous_model([office])
    sub = data.validate_log(data.RFIDLog(office.readings[office.readings.t < 40], office.poses[office.poses.t < 40],
                                         office.antennas, office.world))
    plain, negative = (inf.map_tags(sub, sensor, inf.MappingSettings(n_particles=200, negative=neg, max_range=7.0,
                                                                     init="readings"), seed=0) for neg in (False, True))
    assert plain.tag_ids == negative.tag_ids and np.abs(plain.mean - negative.mean).max() > 0.05
    assert inf.tag_errors(negative, sub).mean() < inf.tag_errors(plain, sub).mean()
    with pytest.raises(ValueError, match="init"):
        inf.MappingSettings(init="box")


def test_the_spread_floor_scales_with_the_readings():
    """The learned spread is floored relative to the global spread, so a log-RSSI on a c-times larger scale
    gives exactly c-times larger spreads, also in cells whose readings (nearly) agree."""
    grid = models.Grid()
    rng = np.random.default_rng(0)
    n = rng.integers(0, 30, grid.shape).astype(float)
    mean = rng.normal(5.0, 1.0, grid.shape)
    var = np.where(rng.random(grid.shape) < 0.3, 0.0, rng.uniform(0.01, 0.2, grid.shape))
    counts = models.Counts(n, np.full(grid.shape, 50.0), n * mean, n * (mean**2 + var))
    for c in (0.1, 4.342944819):  # a tenth; dB per neper
        scaled = models.Counts(n, counts.n_neg, c * counts.s1, c * c * counts.s2)
        assert np.allclose(models.learn(grid, scaled).rssi_sd, c * models.learn(grid, counts).rssi_sd)
    flat = models.Counts(n, counts.n_neg, n * 3.0, n * 9.0)
    with pytest.raises(ValueError, match="same RSSI"):
        models.learn(grid, flat)


def test_bootstrap_refuses_a_tags_file_with_duplicate_ids(tmp_path, capsys):
    prefix = _office_files(tmp_path)
    tags = pd.read_csv(f"{prefix}_tags.csv", dtype={"tag": str})
    pd.concat([tags, tags.iloc[[3]]]).to_csv(f"{prefix}_tags.csv", index=False)
    rc = cli.main(["rfid", "bootstrap", "--data", str(prefix), "--iterations", "1", "--out", str(tmp_path / "o")])
    assert rc == 2 and f"tags.tag: duplicate ids ['{tags.tag[3]}'] in '{prefix}_tags.csv'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    rc = cli.main(["rfid", "bootstrap", "--data", str(prefix), "--grid", "1", "5", "-3", "3", "--out",
                   str(tmp_path / "o")])
    assert rc == 2 and "--grid" in capsys.readouterr().err and not (tmp_path / "o").exists()
