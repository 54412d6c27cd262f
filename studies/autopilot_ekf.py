"""How closely would an ArduSub's EKF follow hippoloc's positions? Replays a dataset with each
process model, sends every estimate (as `localize --mavlink` would, at its measurement time plus
a link latency) into the model of ArduPilot's EKF3 that vehicle-sim uses
(drivers/autopilot_ekf.py), with the vehicle itself still (the bench case FACTS.md measured:
the IMU sees none of the receiver's motion), and prints, per route, the median and p95 distance
between the EKF's belief and what was sent, and the EKF's error against the truth.

Run:  python studies/autopilot_ekf.py [DATASET] [--latency-ms 50]
(default DATASET: the bundled em-rectangle-inside)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.drivers.autopilot_ekf import ExternalNavEKF  # noqa: E402
from hippoloc.localization.replay import replay  # noqa: E402

CASES = (  # (label, route, process model, EK3_POSNE_M_NSE, velocity fused)
    ("vision, random walk", "vision", "random_walk", None, False),
    ("vision, constant velocity + VISION_SPEED_ESTIMATE", "vision", "constant_velocity", None, True),
    ("GPS_INPUT, random walk, EK3_POSNE_M_NSE 0.5", "gps", "random_walk", 0.5, False),
    ("GPS_INPUT, random walk, EK3_POSNE_M_NSE 0.1", "gps", "random_walk", 0.1, False),
    ("GPS_INPUT, constant velocity + vn/ve, 0.1", "gps", "constant_velocity", 0.1, True),
)


def follow(estimates, route, floor, with_velocity, latency_s, rng):
    ekf = ExternalNavEKF(route, pos_floor_m=floor, fuse_velocity=with_velocity)
    sent, believed, at = [], [], []
    for e in estimates:
        arrival = e.t_s + latency_s * (1 + 0.2 * rng.random())
        for t in (e.t_s, arrival):
            ekf.inertial(t, [1.0, 1.0, 0.4], [0.0, 0.0, 0.0])
        err = float(np.sqrt(max(np.linalg.eigvalsh(e.P[:2, :2]).max(), 0.0)))
        v = e.v[:2] if (with_velocity and e.v is not None) else None
        v_err = float(np.sqrt(np.max(np.diag(e.Pv)[:2]))) if v is not None else None
        ekf.position(arrival, e.x[:2], err, t_stamp=e.t_s, vel_xy=v if route == "gps" else None,
                     vel_err_m_s=v_err)
        if v is not None and route == "vision":
            ekf.velocity(arrival, v, v_err, t_stamp=e.t_s)
        sent.append(e.x[:2])
        believed.append(ekf.estimate(arrival))
        at.append(arrival)
    return np.array(at), np.array(sent), np.array(believed), ekf.counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=str(ROOT / "datasets" / "em-rectangle-inside"))
    ap.add_argument("--latency-ms", type=float, default=50.0)
    args = ap.parse_args(argv)
    ds = load_dataset(args.dataset)
    truth = ds.truth()
    results = {}
    print(f"{args.dataset}: latency {args.latency_ms:.0f} ms (+ up to 20 %), the vehicle still; "
          "first 10 s left out")
    for label, route, process, floor, vel in CASES:
        if process not in results:
            results[process] = replay(ds, process=process).estimates
        est = results[process]
        at, sent, believed, counts = follow(est, route, floor, vel, args.latency_ms / 1e3,
                                            np.random.default_rng(0))
        keep = at > at[0] + 10
        d_sent = np.linalg.norm(believed - sent, axis=1)[keep]
        line = f"  {label:52s} EKF-sent median {np.median(d_sent):.3f} m p95 {np.percentile(d_sent, 95):.3f}"
        if truth is not None:
            tx = np.interp(at, truth["t_s"], truth["x_m"])
            ty = np.interp(at, truth["t_s"], truth["y_m"])
            d_true = np.hypot(believed[:, 0] - tx, believed[:, 1] - ty)[keep]
            line += f"; EKF-truth median {np.median(d_true):.3f} m"
        rate = (len(est) - 1) / (est[-1].t_s - est[0].t_s)
        print(line + f"  ({rate:.1f} Hz, {counts['fused']} fused, {counts['too soon']} too soon, "
              f"{counts['gated']} gated)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
