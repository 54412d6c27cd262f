"""The acoustic chain on a family of pyroomacoustics recordings (tests/foreign/room.py, issue
19): bursts of five families, rooms from anechoic to walls 0.95, tanks 2 x 1 x 1 to 10 x 5 x 3
m, SNR 10-30 dB, drift -50..+50 ppm, speeds 0-0.3 m/s, recordings starting mid-slot. Per
member and chain: RMSE, p95, 2-sigma coverage, share of estimates outside the tank, the drift
reported against the truth, or the one-line error. On Dask (hippoloc/explore/campaigns.py).

Chains: `baseline` (xcorr, the highest correlation peak, the schedule known: first beacon and
start given), `xcorr` (blind: schedule searched, direct-path detector), `known` (the beacons'
burst given as its file), each with the defaults otherwise; `--process-model` for all.

Run:  python studies/room_family.py [--members 40] [--duration 8] [--scheduler tcp://HOST:8786]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

CHAINS = ("baseline", "xcorr", "known")
THESIS_CHAINS = CHAINS + ("learned",)


THESIS_ROOMS = {"anechoic": None, "walls 0.32": 0.32, "walls 0.84": 0.84, "walls 0.95": 0.95}


def thesis_member(room_name: str, seed: int, burst: str = "thesis-sinusoids") -> dict:
    """Issue 19's setup: the thesis' acoustic design (every beacon the same JONSWAP-shaped 75 ms
    burst, sums of sinusoids from tests/foreign/acoustic.py, in gapless 75 ms slots), a 4 x 3 x
    1.5 m tank with a -0.95 surface, SNR 20 dB, the receiver's clock 20 ppm off, 0.1 m/s."""
    from foreign.room import Room

    return {"seed": seed, "room": Room(size_m=(4.0, 3.0, 1.5), walls=THESIS_ROOMS[room_name], surface=-0.95),
            "burst": {"kind": burst}, "snr_db": 20.0, "drift_ppm": 20.0, "speed": 0.1,
            "burst_s": 0.075, "name": room_name}


def one_member(task):
    """(member seed or (room name, seed), duration, process) -> rows (one per chain)."""
    import dataclasses

    from foreign.acoustic import sinusoid_burst
    from foreign.room import family_member, make_room_recording, member_burst
    from hippoloc.acoustic.tdoa import TdoaSettings
    from hippoloc.dataset import load_dataset
    from hippoloc.localization.replay import replay, summarize

    which, duration, process, *only = task
    chains = CHAINS
    if isinstance(which, tuple):
        m = thesis_member(*which)
        if m["burst"]["kind"] == "wideband":           # hippoloc's recommended design, 30 ms
            from hippoloc.acoustic.bursts import make_burst

            burst = make_burst("wideband", 117000, 0.030, 7)
        else:
            burst = sinusoid_burst(117000, 0.075, np.random.default_rng(m["seed"]))
        seed = m["seed"]
        chains = tuple(only[0]) if only and only[0] else THESIS_CHAINS
    else:
        seed = which
        m = family_member(seed)
        burst = member_burst(m)
    room = m["room"]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        info = make_room_recording(Path(d), room, burst, duration_s=duration, snr_db=m["snr_db"],
                                   drift_ppm=m["drift_ppm"], speed=m["speed"], seed=seed)
        ds = load_dataset(Path(d))
        start = (0.3 * room.size_m[0], 0.3 * room.size_m[1])
        for chain in chains:
            kw = {"process": process} if process else {}
            dsc = ds
            if chain == "learned":                   # no file: burst = "learned"
                sched = dataclasses.replace(ds.tank.acoustic.schedule, burst="learned", burst_file=None)
                dsc = dataclasses.replace(ds, tank=dataclasses.replace(
                    ds.tank, acoustic=dataclasses.replace(ds.tank.acoustic, schedule=sched)))
            if chain == "baseline":
                kw["tdoa_settings"] = TdoaSettings(mode="xcorr", direct_path=False)
                dsc = dataclasses.replace(ds, audio=dataclasses.replace(
                    ds.audio, first_beacon=info["first_beacon"], schedule_start_s=info["schedule_start_s"]))
            elif chain == "xcorr":
                kw["tdoa_settings"] = TdoaSettings(mode="xcorr")
            try:
                r = replay(dsc, start_near=start, **kw)
                s = summarize(r, ds.truth())
                _, x, _ = r.arrays()
                if "rmse_m" not in s:
                    raise RuntimeError("no estimates")
                size = np.asarray(room.size_m[:2])
                outside = float(np.mean(np.any((x[:, :2] < 0) | (x[:, :2] > size), axis=1)))
                rows.append({"member": seed, "chain": chain, "rmse_m": s.get("rmse_m"), "p95_m": s.get("p95_m"),
                             "within_2sigma": s.get("within_2sigma"), "outside": outside,
                             "drift_error_ppm": r.acoustic["clock_drift_ppm"] - m["drift_ppm"],
                             "detector": r.acoustic.get("detector"), "error": None,
                             # the integrity of the run (docs/replay.md): its verdict, the ok
                             # share, and the ok estimates outside their protection level
                             "integrity": s.get("integrity"), "integrity_ok": s.get("integrity_ok"),
                             "outside_hpl_ok": s.get("outside_protection_while_ok")})
            except Exception as exc:                 # a study reports what failed and goes on
                rows.append({"member": seed, "chain": chain, "rmse_m": None, "p95_m": None,
                             "within_2sigma": None, "outside": None, "drift_error_ppm": None,
                             "detector": None, "error": str(exc).splitlines()[0][-160:]})
    return m, rows


def describe(m: dict) -> str:
    b = m["burst"]
    burst = b["kind"] + (f" {b['width']}" if "width" in b else "")
    room = "anechoic" if m["room"].walls is None else f"walls {m['room'].walls}"
    size = "x".join(f"{v:g}" for v in m["room"].size_m)
    return f"{burst:<12} {room:<11} {size:<16} {m['snr_db']:4.0f} dB {m['drift_ppm']:+5.0f} ppm {m['speed']:.2f} m/s"


def main():
    from hippoloc.explore.campaigns import run_campaign

    ap = argparse.ArgumentParser()
    ap.add_argument("--members", type=int, default=40)
    ap.add_argument("--first", type=int, default=0, help="the first member's seed")
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--process-model", choices=("random-walk", "constant-velocity"), default=None,
                    help="the filter's process model (default constant-velocity, `replay`'s for audio)")
    ap.add_argument("--thesis", action="store_true",
                    help="issue 19's thesis setup instead: four rooms x seeds 1..--members")
    ap.add_argument("--burst", choices=("thesis", "wideband"), default="thesis",
                    help="with --thesis: the beacons' burst (wideband: hippoloc's recommended design)")
    ap.add_argument("--scheduler", help="a Dask scheduler address (default: a LocalCluster)")
    ap.add_argument("--chains", default="", help="with --thesis: comma-separated chains to run (default all)")
    a = ap.parse_args()
    if a.thesis:
        return thesis_table(a)
    # replay's default for an acoustic recording (hippoloc.cli._process_model)
    process = (a.process_model or "constant-velocity").replace("-", "_")
    tasks = [(s, a.duration, process) for s in range(a.first, a.first + a.members)]
    results = run_campaign(one_member, tasks, a.scheduler)
    cm = lambda v: "   -   " if v is None else f"{100 * v:7.2f}"  # noqa: E731
    print(f"{'member':>6} {'burst':<12} {'room':<11} {'tank':<16} {'SNR':>7} {'drift':>9} {'speed':>8} | "
          + " | ".join(f"{c + ' RMSE/p95 cm':>22}" for c in CHAINS))
    worse, exit2 = [], []
    for m, rows in sorted(results, key=lambda r: r[0]["seed"]):
        by = {r["chain"]: r for r in rows}
        cells = []
        for c in CHAINS:
            r = by[c]
            cells.append(f"{'exit 2':>22}" if r["error"] else f"{cm(r['rmse_m'])} {cm(r['p95_m'])} {r['within_2sigma']:5.2f}")
        print(f"{m['seed']:6d} {describe(m)} | " + " | ".join(cells))
        base = by["baseline"]
        for c in ("xcorr", "known"):
            r = by[c]
            if r["error"] and not base["error"]:
                exit2.append((m["seed"], c, r["error"]))
            elif not r["error"] and not base["error"] and r["rmse_m"] > 1.1 * base["rmse_m"]:
                worse.append((m["seed"], c, r["rmse_m"], base["rmse_m"]))
    print(f"(columns: RMSE, p95 in cm, 2-sigma coverage; {a.duration:g} s each; members {a.first}.."
          f"{a.first + a.members - 1}; process model {process or 'default'})")
    print(f"worse than the baseline by more than 10 %: {len(worse)}; exit 2 where the baseline gave positions: {len(exit2)}")
    for w in worse:
        print(f"  member {w[0]} {w[1]}: {100 * w[2]:.2f} cm against {100 * w[3]:.2f} cm")
    for e in exit2:
        print(f"  member {e[0]} {e[1]}: {e[2]}")


def thesis_table(a) -> None:
    from hippoloc.explore.campaigns import run_campaign

    process = (a.process_model or "constant-velocity").replace("-", "_")
    kind = "wideband" if a.burst == "wideband" else "thesis-sinusoids"
    chains = tuple(c for c in a.chains.split(",") if c) or THESIS_CHAINS
    tasks = [((room, seed, kind), a.duration, process, chains) for room in THESIS_ROOMS
             for seed in range(1, a.members + 1)]
    results = run_campaign(one_member, tasks, a.scheduler)
    print(f"{'room':<11} {'seed':>4} | " + " | ".join(
        f"{c + ' RMSE/p95 cm, 2-sigma, outside, drift err, integrity ok, outside HPL while ok':>70}" for c in chains))
    for m, rows in results:
        by = {r["chain"]: r for r in rows}
        cells = []
        for c in chains:
            r = by[c]
            cells.append(f"{'exit 2':>70}" if r["error"] else
                         f"{100 * r['rmse_m']:8.2f} {100 * r['p95_m']:8.2f} {r['within_2sigma']:6.2f} "
                         f"{r['outside']:6.3f} {r['drift_error_ppm']:+7.1f} {r['integrity_ok']:6.2f} "
                         f"{r['outside_hpl_ok']:7.4f}{' (not held)' if r['integrity'] == 'not held' else '           '}")
        print(f"{m['name']:<11} {m['seed']:4d} | " + " | ".join(cells))
    what = ("hippoloc's wide-band design, 30 ms, seed 7" if a.burst == "wideband"
            else "the thesis' design, sums-of-sinusoids JONSWAP burst")
    print(f"({what}; {a.duration:g} s each; process model {process}; drift error in ppm, reported - true)")


if __name__ == "__main__":
    main()
