"""A second RFID world generator, independent of ``spatialzoo.data.rfid``'s simulator: an L-shaped corridor
read by a cart with its own antenna layout, antenna pattern, floor multipath, wall loss, per-tag gains and
heights, a forward-link (tag power-up) threshold and RSSI in dBm quantized to 0.5 dB; and its own driver.

Only the documented file formats are shared (``data.rfid.save_log``: P_readings.csv, P_poses.csv, P_tags.csv,
P_antennas.csv, P_map.npz). Tag ids are text that a type-guessing reader mangles: zero-padded numbers
("00017"), "1E10", "T-7".

    .venv/bin/python scripts/alt_rfid_generator.py --out runs/alt-rfid --seed 0   # writes map_* and test_*

Sensor (not any model of Chapter 3): forward power at the tag P_f = P_tx + G(phi) - FSPL(d) + F(d) + g_tag
- L_wall (dBm), G(phi) = 7 + 10 log10(0.93 ((1 + cos phi) / 2)^2 + 0.07) dBi (a patch antenna, ~-4.5 dBi
behind), FSPL(d) = 20 log10(4 pi d / lambda) at 915 MHz, F the two-ray floor fading 20 log10|1 + Gamma d1/d2
exp(-i k (d2 - d1))| (antenna 1.0 m high, tag height 0.4-1.6 m per tag, Gamma = -0.6), L_wall 5 dB per metre
of occupied cells crossed, g_tag ~ N(0, 2 dB) per tag. A tag answers when P_f + N(0, 1 dB) exceeds -7 dBm
and its slot does not collide (probability 0.45); its RSSI is P_f + G(phi) - FSPL(d) + F(d) - 6 dB + g_tag -
L_wall + N(0, 1.2 dB).
"""

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from spatialzoo.data import rfid as data

DT = 0.1
LAMBDA = 299.792458 / 915.0  # m
ANTENNAS = np.array([[0.1, 0.3, np.deg2rad(75)], [-0.1, -0.3, np.deg2rad(-100)]])  # dx, dy, dtheta (cart frame)
P_TX, THRESHOLD, P_SLOT = 30.0, -7.0, 0.45


def l_corridor_world() -> data.World:
    """A 20 m corridor (2.4 m wide) with a 12 m leg going up at its right end, 30 tags on the walls."""
    res = 0.05
    rows, cols = round(15.5 / res), round(21.5 / res)
    yy, xx = np.meshgrid((np.arange(rows) + 0.5) * res, (np.arange(cols) + 0.5) * res, indexing="ij")
    free = ((xx > 0.5) & (xx < 20.5) & (yy > 0.5) & (yy < 2.9)) | ((xx > 18.1) & (xx < 20.5) & (yy > 0.5)
                                                                   & (yy < 14.5))
    xy = [(1.5 + 2 * k, 0.45) for k in range(9)] + [(2.5 + 2 * k, 2.95) for k in range(8)]
    xy += [(18.05, 4.0 + 2 * k) for k in range(6)] + [(20.55, 3.0 + 2 * k) for k in range(6)] + [(20.55, 1.2)]
    ids = [f"{17 + 7 * k:05d}" for k in range(len(xy))]
    ids[5], ids[12] = "1E10", "T-7"
    tags = pd.DataFrame({"tag": ids, "x": [p[0] for p in xy], "y": [p[1] for p in xy]})
    return data.World("alt_l_corridor", ~free, res, (0.0, 0.0), tags)


def _blocked(world, a_xy, t_xy, n=20):
    f = (np.arange(n) + 0.5) / n * 0.9
    pts = a_xy[..., None, :] + f[:, None] * (t_xy - a_xy)[..., None, :]
    return world.occupied(pts[..., 0], pts[..., 1]).mean(-1) * 0.9 * np.linalg.norm(t_xy - a_xy, axis=-1)


def read_cycle_powers(world, ant, tag_xy, tag_gain, tag_height):
    """Forward power at the tags and mean RSSI (dBm) for antenna poses ``ant`` (M, 3) and tags (M, 2)."""
    d_vec = tag_xy - ant[:, :2]
    d = np.maximum(np.hypot(d_vec[:, 0], d_vec[:, 1]), 0.2)
    phi = np.arctan2(d_vec[:, 1], d_vec[:, 0]) - ant[:, 2]
    gain = 7.0 + 10 * np.log10(0.93 * ((1 + np.cos(phi)) / 2) ** 2 + 0.07)
    d1 = np.sqrt(d**2 + (1.0 - tag_height) ** 2)
    d2 = np.sqrt(d**2 + (1.0 + tag_height) ** 2)
    fade = 20 * np.log10(np.abs(1 - 0.6 * d1 / d2 * np.exp(-2j * np.pi / LAMBDA * (d2 - d1))))
    fspl = 20 * np.log10(4 * np.pi * d1 / LAMBDA)
    wall = 5.0 * _blocked(world, ant[:, :2], tag_xy)
    forward = P_TX + gain - fspl + fade + tag_gain - wall
    return forward, forward + gain - fspl + fade - 6.0 + tag_gain - wall


def simulate(rng, world, poses, tag_gain, tag_height, max_range=9.0):
    """Readings (t, antenna, tag, rssi in dBm) along ``poses``."""
    cart = poses[["x", "y", "theta"]].to_numpy()
    txy = world.tags[["x", "y"]].to_numpy()
    rows = []
    for a, (dx, dy, dth) in enumerate(ANTENNAS):
        c, s = np.cos(cart[:, 2]), np.sin(cart[:, 2])
        ant = np.stack([cart[:, 0] + c * dx - s * dy, cart[:, 1] + s * dx + c * dy, cart[:, 2] + dth], axis=1)
        ti, gi = np.nonzero(np.linalg.norm(ant[:, None, :2] - txy[None], axis=-1) < max_range)
        forward, rssi = read_cycle_powers(world, ant[ti], txy[gi], tag_gain[gi], tag_height[gi])
        hit = (forward + rng.normal(0, 1.0, len(ti)) > THRESHOLD) & (rng.random(len(ti)) < P_SLOT)
        value = np.round((rssi + rng.normal(0, 1.2, len(ti)))[hit] * 2) / 2
        rows.append(pd.DataFrame({"t": poses.t.to_numpy()[ti[hit]], "antenna": a,
                                  "tag": world.tags.tag.to_numpy()[gi[hit]], "rssi": value}))
    out = pd.concat(rows, ignore_index=True)
    return out.sort_values(["t", "antenna", "tag"], kind="stable").reset_index(drop=True)


def push(rng, waypoints, spins=(), stop_prob=0.25, back_prob=0.15, speed=0.7):
    """Poses (t, x, y, theta, motion_state) of a cart turned on the spot towards each waypoint and pushed there
    at a wandering speed, with 360-degree spins after the waypoints in ``spins``, stops and short reversals."""
    wp = np.asarray(waypoints, float)
    x, y = wp[0]
    th = np.arctan2(wp[1, 1] - y, wp[1, 0] - x)
    out = []

    def emit(n, v, w, state):
        nonlocal x, y, th
        for _ in range(int(n)):
            out.append((x, y, th, state))
            vi = v + 0.04 * rng.standard_normal() if v else 0.0
            x += DT * vi * np.cos(th)
            y += DT * vi * np.sin(th)
            th = (th + DT * (w + (0.05 * rng.standard_normal() if w or v else 0.0)) + np.pi) % (2 * np.pi) - np.pi

    for k in range(1, len(wp)):
        goal = wp[k]
        err = (np.arctan2(goal[1] - y, goal[0] - x) - th + np.pi) % (2 * np.pi) - np.pi
        emit(abs(err) / 0.8 / DT, 0.05, 0.8 * np.sign(err), 3 if err > 0 else 4)
        if rng.random() < stop_prob:
            emit(rng.integers(10, 40), 0.0, 0.0, 0)
        if rng.random() < back_prob:
            emit(rng.integers(8, 16), -0.35, 0.0, 2)
        v = speed
        while np.hypot(goal[0] - x, goal[1] - y) > 0.15:
            err = (np.arctan2(goal[1] - y, goal[0] - x) - th + np.pi) % (2 * np.pi) - np.pi
            v = float(np.clip(v + 0.2 * (speed - v) + 0.05 * rng.standard_normal(), 0.3, 1.1))
            emit(1, v, float(np.clip(2.0 * err, -0.6, 0.6)), 1)
        if k in spins:
            w = 0.8 if rng.random() < 0.5 else -0.8
            emit(2 * np.pi / 0.8 / DT, 0.02, w, 3 if w > 0 else 4)
    arr = np.array(out)
    return pd.DataFrame({"t": np.round(np.arange(len(arr)) * DT, 3), "x": arr[:, 0], "y": arr[:, 1],
                         "theta": arr[:, 2], "motion_state": arr[:, 3].astype(int)})


def alt_logs(seed: int = 0) -> tuple[data.RFIDLog, data.RFIDLog]:
    """(mapping log, second log) in the L corridor, RSSI in dBm (``rssi_unit="dbm"``)."""
    world = l_corridor_world()
    rng = np.random.default_rng([seed, 31])
    gain = rng.normal(0.0, 2.0, len(world.tags))
    height = rng.uniform(0.4, 1.6, len(world.tags))
    tours = ([(1.2, 1.7), (7.0, 1.6), (13.0, 1.8), (19.3, 1.7), (19.3, 8.0), (19.2, 13.8), (19.4, 6.0),
              (19.3, 1.8), (10.0, 1.6), (1.2, 1.8), (10.0, 1.7), (19.3, 1.6), (19.3, 13.7), (19.3, 1.7),
              (1.3, 1.7)], (1, 2, 4, 5, 8, 12))
    test = ([(19.3, 13.5), (19.2, 6.0), (19.4, 1.7), (12.0, 1.6), (3.0, 1.8), (11.0, 1.7), (19.2, 1.8),
             (19.3, 9.0)], (2, 5))
    logs = []
    for k, (wps, spins) in enumerate((tours, test)):
        r = np.random.default_rng([seed, k])
        poses = push(r, wps, spins)
        readings = simulate(r, world, poses, gain, height)
        logs.append(data.validate_log(data.RFIDLog(readings, poses, ANTENNAS.copy(), world, rssi_unit="dbm")))
    return logs[0], logs[1]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    mapping, test = alt_logs(args.seed)
    for name, log in (("map", mapping), ("test", test)):
        paths = data.save_log(log, args.out / name)
        print(f"{name}: {log.duration:.0f} s, {len(log.readings)} readings of {log.readings.tag.nunique()} tags -> "
              f"{paths[0].parent}/{name}_*")


if __name__ == "__main__":
    main()
