"""A Monte Carlo campaign on a 2-worker Dask LocalCluster against the same runs one after
another in one process: wall time and whether every number is the same. Same machine, same
run. Target: >= 1.7x faster on 2 workers, identical records.

Run: python bench/bench_campaign.py [--runs 100] [--controllers pi]
"""

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.explore.campaigns import explore_campaign  # noqa: E402

SCENARIO = Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--controllers", default="pi")
    a = ap.parse_args()
    ctrls = a.controllers.split(",")
    tmp = Path(tempfile.mkdtemp())
    try:
        explore_campaign(SCENARIO, ctrls, 1, tmp / "warm", serial=True)       # compile once
        t = time.perf_counter()
        serial = explore_campaign(SCENARIO, ctrls, a.runs, tmp / "serial", serial=True)
        t_serial = time.perf_counter() - t
        t = time.perf_counter()
        dask = explore_campaign(SCENARIO, ctrls, a.runs, tmp / "dask", workers=2)
        t_dask = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"{a.runs} runs x {ctrls}: serial {t_serial:.1f} s, Dask LocalCluster (2 workers, its start "
          f"included) {t_dask:.1f} s = {t_serial / t_dask:.2f}x; identical records: {serial == dask}")


if __name__ == "__main__":
    main()
