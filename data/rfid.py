"""RFID worlds, a ground-truth simulator that is richer than the models of Chapter 3, and validating loaders.

The simulator is NOT the model under test. Its sensor has an antenna-relative detection lobe (peak probability
``P_MAX`` = 0.3, reach of a few metres, cf. Fig. 3.1c) and log-RSSI whose mean and spread depend on the relative
position (Fig. 3.1a-b), but also location-dependent effects that every antenna-centric model of Eq. (3.2)
ignores: a per-tag gain offset and attenuation through occupied cells (walls, shelves) between antenna and tag.
A tag is detected when its noisy received log-power exceeds a threshold *and* the reader's anti-collision
protocol picks it (probability ``P_MAX``), so the RSSI of detections is truncated, as in reality.

Trajectories follow the 7 motion states of Sec. 3.4 (standing, forwards, backwards, turning left/right forwards,
turning left/right backwards) with slowly varying (Ornstein-Uhlenbeck) velocities and lateral drift, driven
along waypoints; poses and motion-state labels are logged at the 10 Hz reading cycle.

Files of a log with prefix P: P_readings.csv (t, antenna, tag, rssi), P_poses.csv (t, x, y, theta,
motion_state), P_tags.csv (tag, x, y), P_antennas.csv (antenna, dx, dy, dtheta) and P_map.npz (occupancy,
resolution, origin; 1 = occupied). Tag ids are read as text (``0042`` stays ``0042``, ``1E10`` stays ``1E10``).
The RSSI column is in ``rssi_unit``: "linear" (received power, any positive unit, the simulator's and the
thesis' scale) or "dbm" (decibel-milliwatts, any sign); the models work on the natural log of the received power,
``RFIDLog.log_rssi`` (ln s for linear readings, dBm * ln(10) / 10 = ln(P / 1 mW) for dBm). P_tags.csv is optional
where the true tags are unknown (``load_log(require_tags=False)``: bootstrapping, localization with a learned
map) and P_poses.csv where the poses are unknown (``require_poses=False``: localization; the cycles are then the
10 Hz clock from the first reading). The office log ships in data/default/ (rfid_office_*); the supermarket logs
(~74 min training, ~24 min test) are regenerated from fixed seeds by ``supermarket_logs`` (too big to ship).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from spatialzoo.data import default_path
from spatialzoo.numeric import wrap_angle

DT = 0.1  # reading cycle (10 Hz)
RSSI_UNITS = ("linear", "dbm")
P_MAX = 0.3
MOTION_STATES = ("standing", "forwards", "backwards", "left_forwards", "right_forwards", "left_backwards",
                 "right_backwards")
# antenna id -> (dx, dy, dtheta) in the cart frame: on the sides of the cart, facing outwards
CART_ANTENNAS = np.array([[0.0, 0.3, np.pi / 2], [0.0, -0.3, -np.pi / 2]])

# ground-truth velocity means (vx, vy, vtheta) per motion state and OU spreads
_STATE_VELOCITY = np.array([[0.0, 0.0, 0.0], [0.85, 0.0, 0.0], [-0.45, 0.0, 0.0], [0.25, 0.0, 0.75],
                            [0.25, 0.0, -0.75], [-0.2, 0.0, 0.6], [-0.2, 0.0, -0.6]])
_VELOCITY_SPREAD = np.array([0.12, 0.04, 0.12])


@dataclass(frozen=True)
class World:
    """An occupancy grid (ROS map_server convention: row 0 at the origin's y, resolution in m per cell) and tags."""

    name: str
    occupancy: np.ndarray  # (rows, cols) bool, True = occupied
    resolution: float
    origin: tuple[float, float]
    tags: pd.DataFrame  # tag (str), x, y

    def occupied(self, x, y) -> np.ndarray:
        """True where (x, y) is in an occupied cell or outside the map."""
        col = np.floor((np.asarray(x) - self.origin[0]) / self.resolution).astype(int)
        row = np.floor((np.asarray(y) - self.origin[1]) / self.resolution).astype(int)
        inside = (row >= 0) & (row < self.occupancy.shape[0]) & (col >= 0) & (col < self.occupancy.shape[1])
        out = np.ones(np.broadcast(col, row).shape, dtype=bool)
        out[inside] = self.occupancy[row[inside], col[inside]]
        return out

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the map."""
        rows, cols = self.occupancy.shape
        return (self.origin[0], self.origin[0] + cols * self.resolution,
                self.origin[1], self.origin[1] + rows * self.resolution)


@dataclass(frozen=True)
class RFIDLog:
    """One recorded run: readings (t, antenna, tag, rssi), poses (t, x, y, theta, motion_state) at the reading
    cycle, the antenna offsets in the cart frame (A, 3) and the world (map and true tags)."""

    readings: pd.DataFrame
    poses: pd.DataFrame
    antennas: np.ndarray
    world: World
    cycle: np.ndarray = field(default=None)  # pose row of each reading (filled by ``validate_log``)
    rssi_unit: str = "linear"  # of readings.rssi: "linear" (power) or "dbm" (module docstring)

    @property
    def duration(self) -> float:
        return float(self.poses.t.iloc[-1] - self.poses.t.iloc[0])

    @property
    def has_true_poses(self) -> bool:
        """Whether the poses are known (False for a log loaded without P_poses.csv: only the clock is known)."""
        return bool(np.all(np.isfinite(self.poses[["x", "y", "theta"]].to_numpy(float))))

    @property
    def has_true_tags(self) -> bool:
        """Whether the world lists the true tag locations (False for a log loaded without P_tags.csv)."""
        return len(self.world.tags) > 0

    def log_rssi(self) -> np.ndarray:
        """The natural log of the received power of every reading, the quantity the models of Eq. (3.3) describe:
        ln(rssi) for linear readings, rssi * ln(10) / 10 for dBm."""
        return to_log_power(self.readings.rssi.to_numpy(float), self.rssi_unit)

    def antenna_poses(self) -> np.ndarray:
        """(T, A, 3) world poses of every antenna at every cycle."""
        return antenna_poses(self.poses[["x", "y", "theta"]].to_numpy(), self.antennas)


def to_log_power(rssi, unit: str) -> np.ndarray:
    """ln of the received power from RSSI values in ``unit`` (``RSSI_UNITS``); ValueError for another unit."""
    if unit not in RSSI_UNITS:
        raise ValueError(f"rssi_unit: must be one of {RSSI_UNITS}, got {unit!r}")
    rssi = np.asarray(rssi, float)
    return np.log(rssi) if unit == "linear" else rssi * (np.log(10.0) / 10.0)


def antenna_poses(cart: np.ndarray, antennas: np.ndarray) -> np.ndarray:
    """World poses (..., A, 3) of antennas mounted at ``antennas`` (A, 3) on carts at poses ``cart`` (..., 3)."""
    x, y, th = cart[..., None, 0], cart[..., None, 1], cart[..., None, 2]
    c, s = np.cos(th), np.sin(th)
    ax = x + c * antennas[:, 0] - s * antennas[:, 1]
    ay = y + s * antennas[:, 0] + c * antennas[:, 1]
    return np.stack([ax, ay, wrap_angle(th + antennas[:, 2])], axis=-1)


def relative_position(antenna: np.ndarray, tag_xy: np.ndarray) -> np.ndarray:
    """Delta(x, l) of Eq. (3.2): the tag position (..., 2) in the frame of the antenna pose (..., 3)."""
    dx, dy = tag_xy[..., 0] - antenna[..., 0], tag_xy[..., 1] - antenna[..., 1]
    c, s = np.cos(antenna[..., 2]), np.sin(antenna[..., 2])
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


# ----------------------------------------------------------------------------------------------------- worlds
def _grid(width, height, resolution=0.05):
    rows, cols = round(height / resolution), round(width / resolution)
    ys = (np.arange(rows) + 0.5) * resolution
    xs = (np.arange(cols) + 0.5) * resolution
    return np.meshgrid(xs, ys)


def office_world() -> World:
    """A 28.5 m x 2.4 m corridor with 28 tags about 2 m apart on its two walls (Sec. 3.5.1)."""
    xx, yy = _grid(29.3, 3.2)
    free = (xx > 0.4) & (xx < 28.9) & (yy > 0.4) & (yy < 2.8)
    tags = [(f"O{k:02d}", 1.4 + 2.0 * k, 0.45) for k in range(14)]
    tags += [(f"O{14 + k:02d}", 2.4 + 2.0 * k, 2.75) for k in range(14)]
    return World("office", ~free, 0.05, (0.0, 0.0), pd.DataFrame(tags, columns=["tag", "x", "y"]))


def supermarket_world() -> World:
    """Six double-sided shelves (29 m x 1 m) with aisles 2 m wide and ~350 tags 1 m apart along the shelves."""
    xx, yy = _grid(33.0, 21.0)
    free = (xx > 0.2) & (xx < 32.8) & (yy > 0.2) & (yy < 20.8)
    tags = []
    for i in range(6):
        y0 = 2.2 + 3.0 * i
        free &= ~((xx > 2.0) & (xx < 31.0) & (yy > y0) & (yy < y0 + 1.0))
        for k in range(29):
            tags.append((f"S{len(tags):03d}", 2.5 + k, y0 - 0.05))
            tags.append((f"S{len(tags):03d}", 2.5 + k, y0 + 1.05))
    return World("supermarket", ~free, 0.05, (0.0, 0.0), pd.DataFrame(tags, columns=["tag", "x", "y"]))


# ----------------------------------------------------------------------------------------------------- sensor
@dataclass(frozen=True)
class TrueSensor:
    """The ground-truth sensor (not any model of Chapter 3); log-power in units of log(RSSI)."""

    log_power_1m: float = 7.7
    path_loss: float = 2.0
    lobe_exponent: float = 1.6
    threshold: float = 5.4
    noise_base: float = 0.12
    noise_per_m: float = 0.08
    tag_gain_sd: float = 0.3
    attenuation_per_m: float = 2.0
    p_max: float = P_MAX

    def mean_log_power(self, rel: np.ndarray, gain=0.0, blocked_m=0.0) -> np.ndarray:
        r = np.maximum(np.hypot(rel[..., 0], rel[..., 1]), 0.25)
        lobe = (1.0 + rel[..., 0] / r) / 2.0
        return (self.log_power_1m - self.path_loss * np.log(r) + self.lobe_exponent * np.log(lobe + 0.03)
                + gain - self.attenuation_per_m * blocked_m)

    def noise_sd(self, rel: np.ndarray) -> np.ndarray:
        return self.noise_base + self.noise_per_m * np.hypot(rel[..., 0], rel[..., 1])

    def detection_probability(self, rel, gain=0.0, blocked_m=0.0) -> np.ndarray:
        from scipy.special import ndtr
        z = (self.mean_log_power(rel, gain, blocked_m) - self.threshold) / self.noise_sd(rel)
        return self.p_max * ndtr(z)


def _blocked_length(world: World, a_xy: np.ndarray, t_xy: np.ndarray, n_samples: int = 24) -> np.ndarray:
    """Length (m) of the antenna-tag segment that runs through occupied cells (tag's own end excluded)."""
    f = (np.arange(n_samples) + 0.5) / n_samples * 0.92
    pts = a_xy[..., None, :] + f[:, None] * (t_xy - a_xy)[..., None, :]
    occ = world.occupied(pts[..., 0], pts[..., 1])
    return occ.mean(-1) * 0.92 * np.linalg.norm(t_xy - a_xy, axis=-1)


def simulate_readings(rng: np.random.Generator, world: World, poses: pd.DataFrame, antennas=CART_ANTENNAS,
                      sensor: TrueSensor = TrueSensor(), tag_gain: np.ndarray | None = None,
                      max_range: float = 7.0) -> pd.DataFrame:
    """Readings (t, antenna, tag, rssi) of the true sensor along ``poses``; one reading cycle per pose."""
    tag_xy = world.tags[["x", "y"]].to_numpy()
    if tag_gain is None:
        tag_gain = tag_gains(world)
    ant = antenna_poses(poses[["x", "y", "theta"]].to_numpy(), antennas)  # (T, A, 3)
    rows = []
    for a in range(len(antennas)):
        d = np.linalg.norm(ant[:, a, None, :2] - tag_xy[None], axis=-1)
        ti, gi = np.nonzero(d < max_range)
        rel = relative_position(ant[ti, a], tag_xy[gi])
        blocked = _blocked_length(world, ant[ti, a, :2], tag_xy[gi])
        log_s = sensor.mean_log_power(rel, tag_gain[gi], blocked) + sensor.noise_sd(rel) * rng.standard_normal(len(ti))
        hit = (log_s > sensor.threshold) & (rng.random(len(ti)) < sensor.p_max)
        rows.append(pd.DataFrame({"t": poses.t.to_numpy()[ti[hit]], "antenna": a,
                                  "tag": world.tags.tag.to_numpy()[gi[hit]], "rssi": np.round(np.exp(log_s[hit]), 1)}))
    out = pd.concat(rows, ignore_index=True)
    return out.sort_values(["t", "antenna", "tag"], kind="stable").reset_index(drop=True)


def tag_gains(world: World, seed: int = 7, sd: float = TrueSensor.tag_gain_sd) -> np.ndarray:
    """Fixed per-tag gain offsets of a world (material, orientation of the tag): a location effect."""
    return sd * np.random.default_rng([seed, len(world.tags)]).standard_normal(len(world.tags))


# ----------------------------------------------------------------------------------------------------- motion
def drive(rng: np.random.Generator, waypoints, start_theta=0.0, spins=(), pause_prob=0.0,
          backward_prob=0.0) -> pd.DataFrame:
    """Poses (t, x, y, theta, motion_state) of a cart pushed through ``waypoints`` at 10 Hz.

    ``spins``: indices of waypoints where the cart turns 360 degrees in place; ``pause_prob`` and
    ``backward_prob``: per-waypoint chances of standing for a while and of backing up a little.
    """
    wp = np.asarray(waypoints, dtype=float)
    x, y, th = wp[0, 0], wp[0, 1], start_theta
    v = np.zeros(3)
    out = []

    def heading_error():
        return wrap_angle(np.arctan2(goal[1] - y, goal[0] - x) - th)

    def step(state, n_max, mean=None, steer=None, until=None):
        nonlocal x, y, th
        mean = _STATE_VELOCITY[state] if mean is None else np.asarray(mean, float)
        for _ in range(int(n_max)):
            if until is not None and until():
                return
            if state == 0:
                v[:] = 0.0
            else:
                v[:] = v + 0.2 * (mean - v) + 0.08 * _VELOCITY_SPREAD * rng.standard_normal(3)
                if steer is not None:
                    v[2] = steer()
            out.append((x, y, th, state))
            x += DT * (v[0] * np.cos(th) - v[1] * np.sin(th))
            y += DT * (v[0] * np.sin(th) + v[1] * np.cos(th))
            th = wrap_angle(th + DT * v[2])

    for k in range(1, len(wp)):
        goal = wp[k]
        if k - 1 in spins:
            state = 3 if rng.random() < 0.5 else 4
            mean = [0.05, 0.0, 0.75 if state == 3 else -0.75]
            step(state, round(2 * np.pi / 0.75 / DT), mean=mean)
        if rng.random() < pause_prob:
            step(0, rng.integers(15, 50))
        if rng.random() < backward_prob:
            step(int(rng.choice([2, 5, 6])), rng.integers(8, 20))
        if abs(heading_error()) > 0.3:
            state = 3 if heading_error() > 0 else 4
            step(state, 300, until=lambda: abs(heading_error()) < 0.1)
        step(1, 20 * np.hypot(goal[0] - x, goal[1] - y) / DT + 100,
             steer=lambda: float(np.clip(1.5 * heading_error(), -0.5, 0.5)),
             until=lambda: np.hypot(goal[0] - x, goal[1] - y) < 0.3)  # noqa: B023 (used within the iteration)
    arr = np.array(out)
    return pd.DataFrame({"t": np.round(np.arange(len(arr)) * DT, 3), "x": arr[:, 0], "y": arr[:, 1],
                         "theta": arr[:, 2], "motion_state": arr[:, 3].astype(int)})


# ----------------------------------------------------------------------------------------------------- logs
def office_log(seed: int = 0) -> RFIDLog:
    """About 4 minutes up and down the office corridor with 360-degree turns at several places."""
    rng = np.random.default_rng(seed)
    world = office_world()

    waypoints = [(1.0, 1.6), (9.0, 1.6), (19.0, 1.6), (27.8, 1.6), (14.0, 1.4), (1.0, 1.4),
                 (27.8, 1.8), (1.0, 1.6), (27.8, 1.5), (14.0, 1.7), (1.5, 1.7)]
    poses = drive(rng, waypoints, start_theta=0.0, spins=(1, 2, 4, 6, 9), pause_prob=0.2)
    readings = simulate_readings(rng, world, poses)
    return validate_log(RFIDLog(readings, poses, CART_ANTENNAS.copy(), world))


def _supermarket_tour(rng, n_aisles):
    aisle_y = 1.2 + 3.0 * np.arange(7)
    j = int(rng.integers(7))
    side = int(rng.integers(2))
    wps = [(1.0 if side == 0 else 32.0, aisle_y[j])]
    for _ in range(n_aisles):
        side = 1 - side
        wps.append((1.0 if side == 0 else 32.0, aisle_y[j]))
        j = int(np.clip(j + rng.choice([-2, -1, 1, 2]), 0, 6))
        wps.append((1.0 if side == 0 else 32.0, aisle_y[j]))
    return wps


def supermarket_logs(split: str = "train", scale: float = 1.0, seed: int = 0) -> list[RFIDLog]:
    """The supermarket logs, regenerated deterministically: ``train`` (6 logs, ~74 min) or ``test`` (7 logs,
    ~24 min); ``scale`` < 1 shortens every log (fewer aisles) for quick runs."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    world = supermarket_world()
    n_logs, aisles = (6, 16) if split == "train" else (7, 4)
    logs = []
    for k in range(n_logs):
        rng = np.random.default_rng([seed, 0 if split == "train" else 1, k])
        wps = _supermarket_tour(rng, max(1, round(aisles * scale)))
        theta0 = 0.0 if wps[1][0] > wps[0][0] else np.pi
        poses = drive(rng, wps, start_theta=theta0, pause_prob=0.3, backward_prob=0.15)
        readings = simulate_readings(rng, world, poses)
        logs.append(validate_log(RFIDLog(readings, poses, CART_ANTENNAS.copy(), world)))
    return logs


# ----------------------------------------------------------------------------------------------------- files
def save_log(log: RFIDLog, prefix: str | Path) -> list[Path]:
    """Write the five files of a log under ``prefix`` (see the module docstring)."""
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    paths = {k: Path(f"{prefix}_{k}") for k in ("readings.csv", "poses.csv", "tags.csv", "antennas.csv", "map.npz")}
    log.readings.to_csv(paths["readings.csv"], index=False)
    log.poses.to_csv(paths["poses.csv"], index=False, float_format="%.4f")
    log.world.tags.to_csv(paths["tags.csv"], index=False, float_format="%.3f")
    pd.DataFrame({"antenna": np.arange(len(log.antennas)), "dx": log.antennas[:, 0], "dy": log.antennas[:, 1],
                  "dtheta": log.antennas[:, 2]}).to_csv(paths["antennas.csv"], index=False)
    np.savez_compressed(paths["map.npz"], occupancy=log.world.occupancy.astype(np.uint8),
                        resolution=np.float64(log.world.resolution), origin=np.asarray(log.world.origin, float),
                        name=np.str_(log.world.name))
    return list(paths.values())


def load_map(path: str | Path, tags: pd.DataFrame) -> World:
    """A World from a map .npz (occupancy, resolution, origin) and a tag table; ValueError naming the field."""
    try:
        with np.load(path) as f:
            fields = {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise ValueError(f"map: no such file {str(path)!r}") from None
    for key in ("occupancy", "resolution", "origin"):
        if key not in fields:
            raise ValueError(f"map.{key}: missing from {str(path)!r}")
    res = fields["resolution"]
    if res.shape != () or not np.issubdtype(res.dtype, np.number) or not np.isfinite(res) or res <= 0:
        raise ValueError(f"map.resolution: must be one positive number of metres per cell, got {res!r}")
    occ = fields["occupancy"]
    if occ.ndim != 2 or not np.all(np.isin(occ, (0, 1))):
        raise ValueError("map.occupancy: must be a 2-D array of 0 (free) and 1 (occupied)")
    origin = fields["origin"]
    if origin.shape != (2,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"map.origin: must be two finite numbers (x, y), got {origin!r}")
    name = str(fields["name"]) if "name" in fields else Path(path).stem
    return World(name, occ.astype(bool), float(res), (float(origin[0]), float(origin[1])), tags)


def _read_csv(path, columns, what, ids=()):
    """The ``columns`` of a CSV file; the id columns ``ids`` as text, exactly as written (no type guessing, no
    NaN for "NA"); ValueError naming the file for a missing file, column or id."""
    try:
        df = pd.read_csv(path, dtype={c: str for c in ids}, keep_default_na=not ids,
                         na_values={c: [""] for c in ids} if ids else None)
    except FileNotFoundError:
        raise ValueError(f"{what}: no such file {str(path)!r}") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{what}: missing columns {missing} in {str(path)!r}")
    for c in ids:
        empty = df[c].isna().to_numpy() | (df[c].astype(str).str.strip() == "").to_numpy()
        if empty.any():
            raise ValueError(f"{what}.{c}: empty id at row {int(np.flatnonzero(empty)[0])} of {str(path)!r}")
    return df[list(columns)]


def load_tag_map(path: str | Path) -> pd.DataFrame:
    """A tag map file (columns id (or tag), x, y, optionally spread and gain: ``rfid bootstrap``'s tags.csv, or a
    log's P_tags.csv) as a table tag, x, y (and spread, gain), ids as text; ValueError naming the file and the
    field for a missing file or column, duplicate ids or non-finite values."""
    path = str(path)
    try:
        head = pd.read_csv(path, nrows=0).columns
    except FileNotFoundError:
        raise ValueError(f"tags: no such file {path!r}") from None
    key = "id" if "id" in head else "tag"
    cols = (key, "x", "y") + tuple(c for c in ("spread", "gain") if c in head)
    df = _read_csv(path, cols, "tags", ids=(key,)).rename(columns={key: "tag"})
    dup = df.tag.duplicated(keep=False)
    if dup.any():
        raise ValueError(f"tags.{key}: duplicate ids {sorted(set(df.tag[dup]))[:5]} in {path!r}")
    for c in cols[1:]:
        vals = pd.to_numeric(df[c], errors="coerce").to_numpy(float)
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"tags.{c}: non-numeric or non-finite value at row "
                             f"{int(np.flatnonzero(~np.isfinite(vals))[0])} of {path!r}")
        df[c] = vals
    return df.reset_index(drop=True)


def log_prefix(prefix: str | Path | None) -> str:
    """The file prefix of a log given its prefix or the path of one of its files; None: the shipped office log."""
    if prefix is None:
        return str(default_path("rfid_office_readings.csv"))[: -len("_readings.csv")]
    prefix = str(prefix)
    for suffix in ("_readings.csv", "_poses.csv", "_tags.csv", "_antennas.csv", "_map.npz"):
        prefix = prefix.removesuffix(suffix)
    return prefix


def load_log(prefix: str | Path | None = None, *, rssi_unit: str = "linear", require_tags: bool = True,
             require_poses: bool = True) -> RFIDLog:
    """Load and validate the log with file prefix ``prefix``; None gives the shipped office log. ``rssi_unit``:
    that of readings.rssi (``RSSI_UNITS``). Without ``require_tags`` a missing P_tags.csv gives a world without
    true tags; without ``require_poses`` a missing P_poses.csv gives poses of unknown (NaN) x, y, theta on the
    10 Hz clock from the first reading to the last (``RFIDLog.has_true_poses`` False)."""
    prefix = log_prefix(prefix)
    readings = _read_csv(f"{prefix}_readings.csv", ("t", "antenna", "tag", "rssi"), "readings", ids=("tag",))
    if require_poses or Path(f"{prefix}_poses.csv").exists():
        poses = _read_csv(f"{prefix}_poses.csv", ("t", "x", "y", "theta", "motion_state"), "poses")
    else:  # the 10 Hz clock over the readings' time stamps (``validate_log`` refuses a non-finite one)
        rt = pd.to_numeric(readings.t, errors="coerce").to_numpy(float)
        rt = rt[np.isfinite(rt)]
        if not len(rt):
            raise ValueError(f"readings.t: no reading with a time stamp in {prefix + '_readings.csv'!r}")
        t = rt.min() + DT * np.arange(int(np.floor((rt.max() - rt.min()) / DT + 1e-9)) + 2)
        poses = pd.DataFrame({"t": np.round(t, 6), "x": np.nan, "y": np.nan, "theta": np.nan, "motion_state": 0})
    if require_tags or Path(f"{prefix}_tags.csv").exists():
        tags = load_tag_map(f"{prefix}_tags.csv")[["tag", "x", "y"]]
    else:
        tags = pd.DataFrame({"tag": pd.Series([], dtype=str), "x": pd.Series([], dtype=float),
                             "y": pd.Series([], dtype=float)})
    ant = _read_csv(f"{prefix}_antennas.csv", ("antenna", "dx", "dy", "dtheta"), "antennas")
    if not np.array_equal(ant.antenna.to_numpy(), np.arange(len(ant))):
        raise ValueError("antennas.antenna: ids must be 0, 1, ... in order")
    world = load_map(f"{prefix}_map.npz", tags)
    return validate_log(RFIDLog(readings, poses, ant[["dx", "dy", "dtheta"]].to_numpy(float), world,
                                rssi_unit=rssi_unit))


def validate_log(log: RFIDLog) -> RFIDLog:
    """Check every field of a log (ValueError naming it) and attach each reading's cycle (pose row)."""
    r, p = log.readings, log.poses
    known_poses = not p[["x", "y", "theta"]].isna().all().all()  # all NaN: a log without P_poses.csv
    for col in ("t", "x", "y", "theta") if known_poses else ("t",):
        vals = pd.to_numeric(p[col], errors="coerce").to_numpy(float)
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"poses.{col}: non-finite value at row {int(np.flatnonzero(~np.isfinite(vals))[0])}")
    pt = p.t.to_numpy(float)
    if len(pt) < 2 or np.any(np.diff(pt) <= 0):
        bad = int(np.flatnonzero(np.diff(pt) <= 0)[0]) + 1 if len(pt) >= 2 else 0
        raise ValueError(f"poses.t: time stamps must increase strictly (row {bad})")
    ms = p.motion_state.to_numpy()
    if not np.all(np.isin(ms, np.arange(len(MOTION_STATES)))):
        raise ValueError(f"poses.motion_state: must be integers 0..{len(MOTION_STATES) - 1}")
    rt = pd.to_numeric(r.t, errors="coerce").to_numpy(float)
    if not np.all(np.isfinite(rt)):
        raise ValueError("readings.t: non-finite time stamp")
    if np.any(np.diff(rt) < 0):
        raise ValueError(f"readings.t: time stamps not monotonic at row {int(np.flatnonzero(np.diff(rt) < 0)[0]) + 1}")
    if len(rt) and (rt[0] < pt[0] - 1e-9 or rt[-1] > pt[-1] + DT):
        raise ValueError(f"readings.t: readings from {rt[0]} to {rt[-1]} s lie outside the poses' {pt[0]}..{pt[-1]} s")
    ra = r.antenna.to_numpy()
    known = np.arange(len(log.antennas))
    if not np.all(np.isin(ra, known)):
        raise ValueError(f"readings.antenna: unknown antenna id(s) {sorted(set(ra[~np.isin(ra, known)].tolist()))}; "
                         f"known ids {known.tolist()}")
    rssi = pd.to_numeric(r.rssi, errors="coerce").to_numpy(float)
    if not np.all(np.isfinite(rssi)):
        raise ValueError(f"readings.rssi: NaN or non-numeric at row {int(np.flatnonzero(~np.isfinite(rssi))[0])}")
    if log.rssi_unit not in RSSI_UNITS:
        raise ValueError(f"rssi_unit: must be one of {RSSI_UNITS}, got {log.rssi_unit!r}")
    if log.rssi_unit == "linear" and np.any(rssi <= 0):
        raise ValueError(f"readings.rssi: must be positive with rssi_unit 'linear' (the log of the power is "
                         f"modelled; dBm readings need rssi_unit 'dbm'), row {int(np.flatnonzero(rssi <= 0)[0])}")
    tags = log.world.tags
    if tags.tag.duplicated().any():
        raise ValueError(f"tags.tag: duplicate ids {tags.tag[tags.tag.duplicated()].tolist()[:5]}")
    xmin, xmax, ymin, ymax = log.world.extent
    checked = (("poses", p[["x", "y"]].to_numpy(float)),) if known_poses else ()
    for what, xy in checked + (("tags", tags[["x", "y"]].to_numpy(float)),):
        if len(xy) and (xy[:, 0].min() < xmin or xy[:, 0].max() > xmax or xy[:, 1].min() < ymin
                        or xy[:, 1].max() > ymax):
            raise ValueError(f"map.resolution: the map covers x {xmin:.2f}..{xmax:.2f}, y {ymin:.2f}..{ymax:.2f} m "
                             f"but the {what} reach beyond it (wrong resolution or origin?)")
    cycle = np.clip(np.searchsorted(pt, rt + 1e-9, side="right") - 1, 0, len(pt) - 1)
    readings = r.assign(t=rt, antenna=ra.astype(int), rssi=rssi, tag=r.tag.astype(str)).reset_index(drop=True)
    poses = p.assign(motion_state=ms.astype(int)).reset_index(drop=True)
    return RFIDLog(readings, poses, np.asarray(log.antennas, float), log.world, cycle, log.rssi_unit)


def check_tags_known(readings: pd.DataFrame, tag_ids, tag_map: str = "the tag map") -> None:
    """ValueError when readings name tags that the tag map (at localization time) does not hold; ``tag_map``
    names the map (its file, or how it was made) in the message."""
    unknown = sorted(set(readings.tag.astype(str)) - set(map(str, tag_ids)))
    if unknown:
        raise ValueError(f"readings.tag: {len(unknown)} tag(s) not in {tag_map}, e.g. {unknown[:5]}")


def write_defaults(directory: str | Path | None = None) -> list[Path]:
    """Regenerate the shipped office log (seed 0) in ``directory`` (default: data/default)."""
    directory = Path(directory) if directory else Path(__file__).parent / "default"
    return save_log(office_log(0), directory / "rfid_office")


def concatenate_logs(logs: list[RFIDLog]) -> RFIDLog:
    """One log made of several runs in the same world, one after the other (time stamps shifted)."""
    readings, poses, offset = [], [], 0.0
    for log in logs:
        readings.append(log.readings.assign(t=log.readings.t + offset - log.poses.t.iloc[0]))
        poses.append(log.poses.assign(t=log.poses.t + offset - log.poses.t.iloc[0]))
        offset += log.duration + DT
    return validate_log(RFIDLog(pd.concat(readings, ignore_index=True), pd.concat(poses, ignore_index=True),
                                logs[0].antennas, logs[0].world, rssi_unit=logs[0].rssi_unit))
