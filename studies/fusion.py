"""Fused against each sensor alone, on datasets whose two sensors come from generators that
are not hippoloc's (tests/foreign/fused.py: pyroomacoustics audio, phase-accumulator I/Q with
correlated fading and a multipath ripple), the thesis acoustic design in a 4 x 3 x 1.5 m tank.
Per room and seed, `hippoloc replay --sensors em|acoustic|all` as a user runs it (defaults,
`--start-near`): RMSE, p95, 2-sigma coverage, integrity ok share, outside-HPL share, exit.

Run: python studies/fusion.py [--seeds 3] [--duration 30] [--rooms anechoic,0.84,0.95]
     [--audio-start-errors 0,1.5]    (the manifest's audio.start_s off by each; each dataset made once)
The fused run's clock check (estimation/clock_offset.py) is in the last columns: the offset
found, its sigma, whether it was taken as real.
"""

import argparse
import contextlib
import io
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from foreign.fused import fused_room  # noqa: E402
from hippoloc.cli import main as hippoloc  # noqa: E402


def run(d: Path, sensors: str, method: str) -> dict:
    out = d / f"s-{sensors}-{method}.json"
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = hippoloc(["replay", str(d), "--sensors", sensors, "--method", method, "--start-near", "1.2", "0.9",
                         "--no-progress", "--summary-json", str(out), "--out", str(out.with_suffix(".csv"))])
    s = json.loads(out.read_text()) if out.exists() else {}
    s["exit"] = code
    s["csv"] = out.with_suffix(".csv")
    s["truth"] = d / "truth.csv"
    s["stderr"] = err.getvalue().strip().splitlines()[-1:] if err.getvalue().strip() else []
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rooms", default="anechoic,0.84,0.95")
    ap.add_argument("--method", default="ekf")
    ap.add_argument("--audio-start-errors", default="0",
                    help="comma-separated: write audio.start_s this much off (the audio really starts with the I/Q)")
    a = ap.parse_args()
    print("| room | seed | start error s | EM alone | acoustic alone | fused | fused / better (same times) | fused coverage | "
          "fused ok | fused outside HPL | exits em/ac/all | clock offset s | sigma s | found |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for room in a.rooms.split(","):
            walls = None if room == "anechoic" else float(room)
            for seed in range(1, a.seeds + 1):
                made = fused_room(Path(tmp) / f"{room}-{seed}", walls, seed, duration_s=a.duration)
                for error in (float(e) for e in a.audio_start_errors.split(",")):
                    d = made
                    if error:
                        d = Path(tmp) / f"{room}-{seed}-{error}"
                        shutil.copytree(made, d)
                        m = (d / "dataset.toml").read_text()
                        (d / "dataset.toml").write_text(m.replace('medium = "water"\n',
                                                                  f'medium = "water"\nstart_s = {error}\n', 1))
                    row(room, seed, error, {s: run(d, s, a.method) for s in ("em", "acoustic", "all")})


def common_rmse(r) -> dict:
    """Each run's horizontal RMSE over the times all three have estimates, after each one's
    warm-up (a fused run starts on the EM readings a second or two before the acoustic chain's
    first estimate; its warm-up ends earlier, so the summaries' RMSEs cover different spans)."""
    tr = np.genfromtxt(r["all"]["truth"], delimiter=",", names=True)
    runs = {}
    for s in ("em", "acoustic", "all"):
        if not Path(r[s]["csv"]).exists():
            return {}
        a = np.genfromtxt(r[s]["csv"], delimiter=",", names=True, dtype=None, encoding=None)
        runs[s] = a
    lo = max(a["t_s"][0] + 1.0 for a in runs.values())
    hi = min(a["t_s"][-1] for a in runs.values())
    out = {}
    for s, a in runs.items():
        t = a["t_s"]
        k = (t >= lo) & (t <= hi) & (t >= tr["t_s"][0]) & (t <= tr["t_s"][-1])
        e = np.hypot(a["x_m"][k] - np.interp(t[k], tr["t_s"], tr["x_m"]), a["y_m"][k] - np.interp(t[k], tr["t_s"], tr["y_m"]))
        out[s] = 100 * float(np.sqrt(np.mean(e ** 2)))
    return out


def row(room, seed, error, r):
    """One line of the table: the three runs of one dataset."""
    cm = lambda s: 100 * r[s].get("rmse_m", float("nan"))
    better = min(cm("em"), cm("acoustic"))
    common = common_rmse(r)
    same = (common["all"] / min(common["em"], common["acoustic"])) if common else float("nan")
    f = r["all"]
    print(f"| {room} | {seed} | {error:g} | {cm('em'):.2f} | {cm('acoustic'):.2f} | {cm('all'):.2f} | "
          f"{cm('all') / better:.2f} ({same:.2f}) | {f.get('within_2sigma', float('nan')):.2f} | "
          f"{f.get('integrity_ok', float('nan')):.2f} | {f.get('outside_protection', float('nan')):.4f} | "
          f"{r['em']['exit']}/{r['acoustic']['exit']}/{f['exit']} | {f.get('clock_offset_s', float('nan')):+.2f} | "
          f"{f.get('clock_offset_sigma_s', float('nan')):.2f} | {f.get('clock_offset_found', '-')} |", flush=True)
    for s in ("em", "acoustic", "all"):
        if r[s]["stderr"]:
            print(f"|   {s}: {r[s]['stderr'][0][:200]} |", flush=True)


if __name__ == "__main__":
    main()
