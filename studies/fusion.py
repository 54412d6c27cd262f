"""Fused against each sensor alone, on datasets whose two sensors come from generators that
are not hippoloc's (tests/foreign/fused.py: pyroomacoustics audio, phase-accumulator I/Q with
correlated fading and a multipath ripple), the thesis acoustic design in a 4 x 3 x 1.5 m tank.
Per room and seed, `hippoloc replay --sensors em|acoustic|all` as a user runs it (defaults,
`--start-near`): RMSE, p95, 2-sigma coverage, integrity ok share, outside-HPL share, exit.

Run: python studies/fusion.py [--seeds 3] [--duration 30] [--rooms anechoic,0.84,0.95]
     [--audio-start-error 1.5]    (the manifest's audio.start_s off by that much)
"""

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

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
                         "--no-progress", "--summary-json", str(out)])
    s = json.loads(out.read_text()) if out.exists() else {}
    s["exit"] = code
    s["stderr"] = err.getvalue().strip().splitlines()[-1:] if err.getvalue().strip() else []
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rooms", default="anechoic,0.84,0.95")
    ap.add_argument("--method", default="ekf")
    ap.add_argument("--audio-start-error", type=float, default=0.0,
                    help="write audio.start_s this much off (the audio really starts with the I/Q)")
    a = ap.parse_args()
    print(f"| room | seed | EM alone | acoustic alone | fused | fused / better | fused coverage | fused ok | fused outside HPL | exits em/ac/all |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for room in a.rooms.split(","):
            walls = None if room == "anechoic" else float(room)
            for seed in range(1, a.seeds + 1):
                d = fused_room(Path(tmp) / f"{room}-{seed}", walls, seed, duration_s=a.duration)
                if a.audio_start_error:
                    m = (d / "dataset.toml").read_text()
                    (d / "dataset.toml").write_text(m.replace('medium = "water"\n',
                                                              f'medium = "water"\nstart_s = {a.audio_start_error}\n', 1))
                r = {s: run(d, s, a.method) for s in ("em", "acoustic", "all")}
                cm = lambda s: 100 * r[s].get("rmse_m", float("nan"))
                better = min(cm("em"), cm("acoustic"))
                f = r["all"]
                print(f"| {room} | {seed} | {cm('em'):.2f} | {cm('acoustic'):.2f} | {cm('all'):.2f} | "
                      f"{cm('all') / better:.2f} | {f.get('within_2sigma', float('nan')):.2f} | "
                      f"{f.get('integrity_ok', float('nan')):.2f} | {f.get('outside_protection', float('nan')):.4f} | "
                      f"{r['em']['exit']}/{r['acoustic']['exit']}/{f['exit']} |", flush=True)
                for s in ("em", "acoustic", "all"):
                    if r[s]["stderr"]:
                        print(f"|   {s}: {r[s]['stderr'][0][:200]} |", flush=True)


if __name__ == "__main__":
    main()
