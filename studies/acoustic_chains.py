"""What each part of the acoustic chain contributes, on simulated tanks.

For each tank (water with the default reverberation at 117 kHz, with the recommended wide-band
burst and with the thesis burst) and each chain variant, the position RMSE, median and 95th
percentile and the share of TDOAs flagged. Variants:
  thesis        cross-correlation of consecutive slots, highest peak (the thesis chain)
  +direct       ... with the earliest significant peak instead of the highest
  +phat         ... PHAT-weighted over the burst band
  known         matched filter with the known burst, direct path = earliest envelope peak
  known+echo    ... with the surface echo fitted jointly from the geometry and the depth
Run:  python studies/acoustic_chains.py [--duration 30] [--seeds 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hippoloc.acoustic.simulate import AcousticSimSettings, simulate_acoustic  # noqa: E402
from hippoloc.acoustic.tdoa import TdoaSettings  # noqa: E402
from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.localization.replay import replay, summarize  # noqa: E402

VARIANTS = {
    "thesis": (TdoaSettings(mode="xcorr", direct_path=False), "off"),
    "+direct": (TdoaSettings(mode="xcorr", direct_path=True), "off"),
    "+phat": (TdoaSettings(mode="xcorr", direct_path=False, phat=True), "off"),
    "+phat+direct": (TdoaSettings(mode="xcorr", direct_path=True, phat=True), "off"),
    "known": (TdoaSettings(mode="known"), "off"),
    "known+echo": (TdoaSettings(mode="known"), "on"),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seeds", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for burst in ("wideband", "thesis"):
            rows = {v: [] for v in VARIANTS}
            for seed in range(a.seeds):
                d = simulate_acoustic(Path(tmp) / f"{burst}-{seed}", AcousticSimSettings(
                    reverb=True, burst=burst, duration_s=a.duration, seed=100 + seed))
                ds = load_dataset(d)
                for name, (settings, echo) in VARIANTS.items():
                    s = summarize(replay(ds, tdoa_settings=settings, surface_echo=echo), ds.truth())
                    flagged = (s["tdoas_poor"] + s["tdoas_outlier"]) / max(s["tdoas"], 1)
                    rows[name].append((s.get("rmse_m", np.nan), s.get("median_m", np.nan),
                                       s.get("p95_m", np.nan), flagged))
            print(f"\nreverberant water tank, 117 kHz, {burst} burst, {a.seeds} seeds x {a.duration:g} s "
                  f"(mean over seeds)")
            print(f"{'chain':<14} {'RMSE':>9} {'median':>9} {'p95':>9} {'flagged':>8}")
            for name, r in rows.items():
                r = np.array(r)
                m = np.nanmean(r, axis=0)
                print(f"{name:<14} {m[0] * 100:7.1f}cm {m[1] * 100:7.1f}cm {m[2] * 100:7.1f}cm {m[3]:8.0%}")


if __name__ == "__main__":
    main()
