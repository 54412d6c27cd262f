"""A Monte Carlo campaign on a 2-worker Dask LocalCluster against the same runs one after
another in one process: wall time and whether every number is the same. Same machine, same
run. Target (issue 22): >= 1.9x faster on 2 workers at 400 runs, identical records.

How it is measured, and why:
- The machine's speed drifts over minutes (a shared host: the same serial runs took 0.9 s each
  one hour and 1.5 s the next); a serial half measured before a Dask half turns that drift into
  the ratio (one such 400-run measurement read 2.17x, more than two cores can give). So the runs
  go in rounds: each round's seeds serially, then the same seeds on the cluster; the ratio is
  of the sums.
- The serial runs go in a process of their own with no cluster in it (timed inside it, its
  start and imports excluded, warmed by one run first): a LocalCluster's scheduler and nannies
  live in the process that starts them, and serial runs beside them were slowed by their event
  loop (the ratio read 2.09x for a round).
- The cluster is started once, as a campaign starts it, and its start is counted on Dask's side.

Run: python bench/bench_campaign.py [--runs 400] [--rounds 4] [--controllers pi]
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import _common  # noqa: F401

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hippoloc.explore.campaigns import _client, explore_run  # noqa: E402

SCENARIO = Path(__file__).resolve().parents[1] / "hippoloc" / "examples" / "scenarios" / "thesis-table-4.1.toml"


def serial_chunk(tasks_json: str) -> None:
    """In a process of its own: warm up, then time the runs; prints {seconds, records}."""
    tasks = [tuple(t) for t in json.loads(tasks_json)]
    explore_run(tasks[0])
    t = time.perf_counter()
    records = [explore_run(task) for task in tasks]
    print(json.dumps({"seconds": time.perf_counter() - t, "records": records}))


def serial_in_own_process(chunk) -> tuple[float, list]:
    out = subprocess.run([sys.executable, __file__, "--serial-chunk", json.dumps(chunk)], check=True,
                         capture_output=True, text=True).stdout
    got = json.loads(out.strip().splitlines()[-1])
    return got["seconds"], got["records"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--controllers", default="pi")
    ap.add_argument("--serial-chunk", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serial_chunk:
        return serial_chunk(a.serial_chunk)
    ctrls = a.controllers.split(",")
    tasks = [(str(SCENARIO), c, s) for c in ctrls for s in range(a.runs)]
    t = time.perf_counter()
    client, cluster = _client(None, 2)
    t_start = t_dask = time.perf_counter() - t
    t_serial = 0.0
    serial, dask = [], []
    try:
        for r in range(a.rounds):
            chunk = tasks[r * len(tasks) // a.rounds:(r + 1) * len(tasks) // a.rounds]
            ts, recs = serial_in_own_process(chunk)
            serial += recs
            t = time.perf_counter()
            dask += client.gather(client.map(explore_run, chunk, pure=False))
            td = time.perf_counter() - t
            t_serial, t_dask = t_serial + ts, t_dask + td
            print(f"  round {r + 1}: {len(chunk)} runs, serial {ts:.1f} s, Dask {td:.1f} s ({ts / td:.2f}x)", flush=True)
    finally:
        client.close()
        cluster.close()
    # the records as JSON both ways (the serial ones came through JSON)
    same = json.loads(json.dumps(dask)) == serial
    print(f"{len(tasks)} runs x {ctrls} in {a.rounds} rounds: serial {t_serial:.1f} s (a process of its own), Dask "
          f"LocalCluster (2 workers, its start {t_start:.1f} s included) {t_dask:.1f} s = {t_serial / t_dask:.2f}x; "
          f"identical records: {same}")


if __name__ == "__main__":
    main()
