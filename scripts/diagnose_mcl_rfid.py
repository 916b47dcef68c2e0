"""Diagnose MCL divergence on the supermarket test logs (not a test; issue 5, Sec. 3.4).

Localizes the test logs with the TRUE tag positions and one observation model:
  grid     the semi-autonomous grid model of Eq. (3.3) (``--kind``) learned on the training logs, robust with
           outlier weight ``--outlier`` (0 = the plain Eq. 3.3)
  oracle   the simulator's own ground-truth likelihood of a detection (lobe, per-tag gain, shelf attenuation):
           p(s, d=1 | pose) = p_max N(log s; m, sd)
and optionally roughens the pose of every particle after each motion step by N(0, jitter^2 diag(1, 1, 0.25))
(``--pose-jitter``; 0 = the thesis' deterministic pose update; the default of ``localize`` is 0.2). Prints the
best-particle position error per log.

    .venv/bin/python scripts/diagnose_mcl_rfid.py --obs oracle --particles 1000
    .venv/bin/python scripts/diagnose_mcl_rfid.py --obs grid --pose-jitter 0.05
"""

import argparse

import numpy as np

import spatialzoo
from spatialzoo.data import rfid as data
from spatialzoo.inference import rfid as inf
from spatialzoo.models import rfid as models


class OracleObservation:
    """The ground-truth sensor's likelihood of the cycle's detections (what no learned model can beat)."""

    def __init__(self, world):
        self.world, self.xy, self.gain = world, world.tags[["x", "y"]].to_numpy(float), data.tag_gains(world)
        self.sensor = data.TrueSensor()

    def __call__(self, ant, tags, log_rssi):
        xy = np.broadcast_to(self.xy[tags][None], ant[..., :2].shape)
        rel = data.relative_position(ant, xy)
        blocked = data._blocked_length(self.world, ant[..., :2], xy)
        m = self.sensor.mean_log_power(rel, self.gain[tags][None], blocked)
        sd = self.sensor.noise_sd(rel)
        z = (log_rssi[None] - m) / sd
        return (np.log(self.sensor.p_max) - 0.5 * z * z - np.log(sd) - 0.5 * np.log(2 * np.pi)).sum(-1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--obs", choices=("grid", "oracle"), default="grid")
    ap.add_argument("--kind", default="combined", choices=models.KINDS)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--pose-jitter", type=float, default=0.0)
    ap.add_argument("--outlier", type=float, default=0.0)
    ap.add_argument("--train-scale", type=float, default=0.25)
    ap.add_argument("--test-scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    train = data.supermarket_logs("train", args.train_scale)
    test = data.supermarket_logs("test", args.test_scale)
    world = test[0].world
    ids, xy = world.tags.tag.tolist(), world.tags[["x", "y"]].to_numpy(float)
    motion = models.learn_motion_model([lg.poses[["x", "y", "theta", "motion_state"]].to_numpy(float)
                                        for lg in train])
    if args.obs == "grid":
        obs = inf.GridObservation(inf.semi_autonomous_model(train).with_kind(args.kind), xy, args.outlier)
    else:
        obs = OracleObservation(world)
    errors = []
    for lg in test:
        noise = args.pose_jitter * np.array([1.0, 1.0, 0.5])
        res = inf.localize(lg, obs, ids, motion, args.particles, seed=args.seed, pose_noise=noise)
        errors.append(inf.localization_errors(res, lg)["position_error_m_best"])
        print(f"log {len(errors) - 1}: {errors[-1]:.2f} m", flush=True)
    print(f"{args.obs} {args.kind if args.obs == 'grid' else ''} jitter={args.pose_jitter} N={args.particles}: "
          f"mean {np.mean(errors):.2f} m, logs under 1 m: {int(np.sum(np.array(errors) < 1.0))}/{len(errors)}")


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
