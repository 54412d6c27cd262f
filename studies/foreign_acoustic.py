"""The acoustic chain on recordings from the independent generator (tests/foreign/acoustic.py):
the thesis' gapless schedule, blind schedule search, the beacons' own burst given as a file.
Per case and seed: RMSE, p95, 2-sigma coverage, share of estimates outside the tank; with
--per-run each run's line with its integrity (ok share, ok estimates outside their protection
level, verdict) and drift error.

Run: python studies/foreign_acoustic.py [--seeds 5] [--duration 20] [--first-seed 100]
     [--chains "known, surface echo (default)"] [--per-run]
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from foreign.acoustic import TANK, make_recording, write_manifest  # noqa: E402
from hippoloc.acoustic.bursts import write_burst_file  # noqa: E402
from hippoloc.acoustic.tdoa import TdoaSettings  # noqa: E402
from hippoloc.dataset import load_dataset  # noqa: E402
from hippoloc.localization.replay import replay, summarize  # noqa: E402

CASES = {"anechoic": dict(), "walls 0.84 + surface": dict(walls=0.84, surface=-0.95),
         "walls 0.95 + surface": dict(walls=0.95, surface=-0.95)}
CHAINS = {"xcorr": dict(tdoa_settings=TdoaSettings(mode="xcorr")),
          "known (burst file), no echo fit": dict(surface_echo="off"),
          "known, surface echo (default)": dict(surface_echo="on"),
          "known, constant velocity": dict(process="constant_velocity")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--burst", choices=("jonswap", "wideband"), default="jonswap",
                    help="the beacons' burst: the generator's own sum-of-sinusoids JONSWAP burst "
                         "(thesis design) or hippoloc's wide-band design, both given as a file")
    ap.add_argument("--first-seed", type=int, default=100, help="the generator's seed of the first run")
    ap.add_argument("--chains", default="", help="chain names separated by ; (default: all)")
    ap.add_argument("--per-run", action="store_true", help="print each run's line, integrity included")
    a = ap.parse_args()
    if a.chains:
        for c in list(CHAINS):
            if c not in a.chains.split(";"):
                CHAINS.pop(c)
    if a.burst == "wideband":
        from hippoloc.acoustic.bursts import make_burst

        CHAINS.pop("xcorr")
        burst_of = lambda seed: make_burst("wideband", 117e3, 0.075, seed)  # noqa: E731
    else:
        burst_of = lambda seed: None  # noqa: E731
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case, kw in CASES.items():
            for seed in range(a.seeds):
                d = Path(tmp) / f"{case[:5]}{seed}"
                info = make_recording(d, duration_s=a.duration, seed=a.first_seed + seed,
                                      burst=burst_of(seed), **kw)
                write_burst_file(d / "burst.wav", info["burst"], 117e3)
                write_manifest(d, 117e3, 0.075, burst_file="burst.wav")
                ds = load_dataset(d)
                for chain, ckw in CHAINS.items():
                    if chain == "xcorr" and case != "anechoic":
                        continue
                    try:
                        r = replay(ds, start_near=(0.8, 0.8), **ckw)
                        s = summarize(r, ds.truth())
                        _, x, _ = r.arrays()
                        outside = np.mean((x[:, 0] < 0) | (x[:, 0] > TANK[0]) | (x[:, 1] < 0) | (x[:, 1] > TANK[1]))
                        rows.append((case, chain, seed, s["rmse_m"], s["p95_m"], s["within_2sigma"], outside))
                        if a.per_run:
                            drift = r.acoustic["clock_drift_ppm"] - info.get("drift_ppm", 20.0)
                            print(f"{case:<22} {chain:<32} seed {a.first_seed + seed}: RMSE {100 * s['rmse_m']:.2f} "
                                  f"p95 {100 * s['p95_m']:.2f} cm, 2-sigma {s['within_2sigma']:.2f}, integrity ok "
                                  f"{s['integrity_ok']:.2f}, outside HPL while ok {s['outside_protection_while_ok']:.4f}, "
                                  f"{s['integrity']}, drift error {drift:+.1f} ppm", flush=True)
                    except Exception as exc:            # a study reports what failed and goes on
                        rows.append((case, chain, seed, np.nan, np.nan, np.nan, np.nan))
                        print(f"{case} / {chain} / seed {seed}: {exc}", file=sys.stderr)
    print(f"{'case':<22} {'chain':<32} {'RMSE cm':>8} {'p95 cm':>8} {'p95 max':>8} {'2-sigma':>8} {'outside':>8}")
    for case in CASES:
        for chain in CHAINS:
            sel = [r for r in rows if r[0] == case and r[1] == chain]
            if not sel:
                continue
            rm, p95, cov, out = (np.array([r[k] for r in sel]) for k in (3, 4, 5, 6))
            print(f"{case:<22} {chain:<32} {100 * np.nanmedian(rm):8.2f} {100 * np.nanmedian(p95):8.2f} "
                  f"{100 * np.nanmax(p95):8.2f} {np.nanmedian(cov):8.2f} {np.nanmax(out):8.3f}")
    print(f"({a.burst} burst; medians over seeds {a.first_seed}..{a.first_seed + a.seeds - 1}, {a.duration:g} s each; "
          "p95 max: the worst seed)")


if __name__ == "__main__":
    main()
