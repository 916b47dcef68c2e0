"""The RFID simulator and loaders: determinism, plausibility of the ground-truth sensor, bad input refused."""

import shutil

import numpy as np
import pandas as pd
import pytest

from spatialzoo.data import default_path, rfid


@pytest.fixture(scope="module")
def office():
    return rfid.load_log(None)


def test_default_log_is_the_seeded_simulation(office):
    fresh = rfid.office_log(0)
    assert len(office.readings) == len(fresh.readings)
    assert np.allclose(office.readings.rssi, fresh.readings.rssi, atol=0.051)
    assert np.allclose(office.poses[["x", "y", "theta"]], fresh.poses[["x", "y", "theta"]], atol=1e-3)
    assert 200 < office.duration < 300 and 3000 < len(office.readings) < 5000
    assert len(office.world.tags) == 28
    assert not office.world.occupied(office.poses.x, office.poses.y).any()


def test_true_sensor_lobe_peaks_near_p_max_and_faces_forwards():
    s = rfid.TrueSensor()
    front = s.detection_probability(np.array([[1.0, 0.0]]))[0]
    behind = s.detection_probability(np.array([[-1.0, 0.0]]))[0]
    far = s.detection_probability(np.array([[6.0, 0.0]]))[0]
    assert 0.25 < front <= rfid.P_MAX and behind < 0.1 * front and far < 0.05
    # attenuation and per-tag gain move detection: the location effects the models ignore
    assert s.detection_probability(np.array([[2.5, 0.0]]), blocked_m=0.5)[0] < 0.5 * s.detection_probability(
        np.array([[2.5, 0.0]]))[0]


def test_relative_position_inverts_antenna_pose():
    ant = np.array([2.0, 1.0, np.pi / 2])
    rel = rfid.relative_position(ant, np.array([2.0, 3.0]))
    assert np.allclose(rel, [2.0, 0.0])
    cart = np.array([[0.0, 0.0, 0.0]])
    poses = rfid.antenna_poses(cart, rfid.CART_ANTENNAS)
    assert np.allclose(poses[0, 0], [0.0, 0.3, np.pi / 2]) and np.allclose(poses[0, 1], [0.0, -0.3, -np.pi / 2])


def test_supermarket_world_and_short_log():
    logs = rfid.supermarket_logs("test", scale=0.25)
    assert len(logs) == 7 and len(logs[0].world.tags) >= 340
    log = logs[0]
    assert not log.world.occupied(log.poses.x, log.poses.y).any()
    assert set(log.poses.motion_state.unique()) <= set(range(7))
    with pytest.raises(ValueError, match="split"):
        rfid.supermarket_logs("validation")


def _copy_default(tmp_path):
    prefix = tmp_path / "log"
    for suffix in ("readings.csv", "poses.csv", "tags.csv", "antennas.csv", "map.npz"):
        shutil.copy(default_path(f"rfid_office_{suffix}"), f"{prefix}_{suffix}")
    return prefix


def test_loader_round_trip(tmp_path):
    prefix = _copy_default(tmp_path)
    log = rfid.load_log(prefix)
    assert len(log.cycle) == len(log.readings)
    assert np.all(log.poses.t.to_numpy()[log.cycle] <= log.readings.t.to_numpy() + 1e-9)


@pytest.mark.parametrize("field, corrupt", [
    ("readings.t", lambda r: r.assign(t=r.t.to_numpy()[::-1])),
    ("readings.antenna", lambda r: r.assign(antenna=np.where(np.arange(len(r)) == 5, 3, r.antenna))),
    ("readings.rssi", lambda r: r.assign(rssi=np.where(np.arange(len(r)) == 7, np.nan, r.rssi))),
    ("readings.rssi", lambda r: r.assign(rssi=np.where(np.arange(len(r)) == 7, -3.0, r.rssi))),
])
def test_bad_readings_are_refused(tmp_path, field, corrupt):
    prefix = _copy_default(tmp_path)
    path = f"{prefix}_readings.csv"
    corrupt(pd.read_csv(path)).to_csv(path, index=False)
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        rfid.load_log(prefix)


def test_non_monotonic_poses_refused(tmp_path):
    prefix = _copy_default(tmp_path)
    path = f"{prefix}_poses.csv"
    p = pd.read_csv(path)
    p.loc[10, "t"] = p.loc[9, "t"]
    p.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"poses\.t"):
        rfid.load_log(prefix)


@pytest.mark.parametrize("resolution", [np.float64(-0.05), np.array([0.05, 0.05]), np.float64(0.005)])
def test_map_with_wrong_resolution_refused(tmp_path, resolution):
    prefix = _copy_default(tmp_path)
    path = f"{prefix}_map.npz"
    with np.load(path) as f:
        fields = {k: f[k] for k in f.files}
    fields["resolution"] = resolution
    np.savez(path, **fields)
    with pytest.raises(ValueError, match=r"map\.resolution"):
        rfid.load_log(prefix)


def test_unknown_tag_at_localization_time(office):
    tags = office.world.tags.tag.tolist()
    rfid.check_tags_known(office.readings, tags)
    with pytest.raises(ValueError, match=r"readings\.tag.*O03"):
        rfid.check_tags_known(office.readings, [t for t in tags if t != "O03"])
