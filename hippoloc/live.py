"""``hippoloc localize``: the live path. Estimates stream out (CSV, MAVLink) as they are made.

``--source DATASET --realtime`` plays a recorded dataset at recording speed (or ``--speed``
times it) through the same pipeline as replay, so the whole system, MAVLink included, can be
rehearsed without hardware. Ctrl-C and SIGTERM stop it cleanly: the CSV is complete up to the
last estimate and the link is closed.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np

from .csvio import ESTIMATE_COLUMNS
from .errors import HippolocError


class _Stop(Exception):
    pass


def localize_dataset(ds, realtime: bool = True, speed: float = 1.0, mavlink_url: str | None = None,
                     out: str | Path | None = None, method: str = "ekf", wait_autopilot_s: float = 10.0,
                     rate_limit_hz: float = 30.0, signing_key: bytes | None = None,
                     log=lambda *a: print(*a, file=sys.stderr)):
    from .replay import replay

    if speed <= 0:
        raise HippolocError(f"--speed must be > 0, got {speed}")
    link = None
    if mavlink_url:
        from .drivers.mavlink_link import MavlinkLink

        link = MavlinkLink(mavlink_url, rate_limit_hz=rate_limit_hz, signing_key=signing_key)
        kind = link.wait_autopilot(wait_autopilot_s)
        log(f"autopilot: {kind} on {mavlink_url}")
    stream = sys.stdout if out in (None, "-") else open(out, "w", buffering=1)
    stream.write(",".join(ESTIMATE_COLUMNS) + "\n")
    t0_wall, t0_mono = time.time(), time.monotonic()
    first: list[float] = []
    iu = np.triu_indices(3)

    def wall_time(t_s: float) -> float:
        return t0_wall + (t_s - first[0]) / speed

    def pace(t_s: float) -> None:
        if not first:
            first.append(t_s)
        if realtime:
            delay = t0_mono + (t_s - first[0]) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def on_estimate(est) -> None:
        dims = est.x.size
        p = np.append(est.x, ds.plane_depth_m) if dims == 2 else est.x
        P = np.zeros((3, 3))
        P[:dims, :dims] = est.P
        stream.write(",".join(f"{v:.7g}" for v in (est.t_s, *p, *P[iu])) + "\n")
        if link is not None:
            # stamped with when the measurement was made, not when it is sent
            link.send_position(int(round(wall_time(est.t_s) * 1e6)), p, P)

    def on_term(signum, frame):
        raise _Stop()

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        result = replay(ds, method, pace=pace, on_estimate=on_estimate)
        return result, (t0_wall, first[0] if first else 0.0)
    except (KeyboardInterrupt, _Stop):
        log("stopped")
        return None, (t0_wall, first[0] if first else 0.0)
    finally:
        signal.signal(signal.SIGTERM, previous)
        if stream is not sys.stdout:
            stream.close()
        if link is not None:
            link.close()
