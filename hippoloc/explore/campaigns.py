"""Monte Carlo campaigns on Dask: many seeded runs of one function, on a LocalCluster of this
machine's cores by default or on an existing scheduler given by its address.

Exploration campaigns (``explore_campaign``) write each run's record as one JSON line to
``runs.jsonl`` in the output folder as soon as it ends (flushed and fsynced), so a killed
campaign keeps what it finished and a re-run does only the missing (controller, seed) pairs.
A run depends only on the scenario, the controller and the seed, so the numbers are the same
on Dask, serially, and across restarts. Dask (``pip install 'hippoloc[campaign]'``) is
imported only here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import HippolocError


def _client(scheduler: str | None, workers: int | None):
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise HippolocError("Dask is not installed: pip install 'hippoloc[campaign]'") from None
    if scheduler:
        try:
            return Client(scheduler, timeout=10), None
        except OSError as exc:
            raise HippolocError(f"--dask {scheduler}: cannot reach the scheduler ({exc})") from None
    import dask

    # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 so that long-lived workers
    # hand memory back; a run here allocates and frees small arrays all the time and was 12 %
    # slower under it (0.68 -> 0.76 s per thesis run, bench/bench_campaign.py). A campaign's
    # workers live for one campaign, so glibc's default is kept for them. The statistical
    # profiler (a stack sample every 10 ms) and the 0.5 s system monitor are diagnostics
    # nobody reads in a campaign; on two cores their CPU comes out of the runs.
    # The event loops' health tick (every 20 ms in the scheduler, each worker and each nanny)
    # and the nannies' memory poll (every 100 ms) are wake-ups on the cores the runs need; a
    # campaign's tasks run for seconds, so once a second is plenty for both.
    quiet = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
             "distributed.worker.profile.enabled": False,
             "distributed.admin.system-monitor.interval": "2s",
             "distributed.admin.tick.interval": "1s",
             "distributed.worker.memory.monitor-interval": "1s"}
    with dask.config.set(quiet):
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0")
    return Client(cluster), cluster


def run_campaign(fn: Callable, tasks: Sequence, scheduler: str | None = None,
                 workers: int | None = None) -> list:
    """``[fn(t) for t in tasks]`` computed on Dask. ``scheduler``: an address such as
    ``tcp://10.0.0.5:8786``; without one a LocalCluster with one single-threaded process per
    core (``workers``) is started and closed again."""
    client, cluster = _client(scheduler, workers)
    try:
        futures = client.map(fn, list(tasks), pure=False)
        return client.gather(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def explore_run(task) -> dict:
    """One exploration run, a record for runs.jsonl: (scenario file, controller, seed) in."""
    from .scenario import load_scenario

    path, controller, seed = task
    sc = load_scenario(path)
    res = sc.run(controller, seed)
    metrics = res.metrics(sc.crossing_variance)
    metrics.pop("step_ms_p50")          # wall time: not a result (bench/bench_explore.py measures it)
    rec = {"controller": controller, "seed": seed, **metrics,
           "total_variance": [round(float(v), 6) for v in res.total_variance]}
    return rec


def _done(runs_file: Path) -> list[dict]:
    """The records already written; a line cut short by a kill is dropped (and redone)."""
    if not runs_file.exists():
        return []
    out = []
    for line in runs_file.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _append(f, rec: dict) -> dict:
    """Write one record as a line; return it as the file now holds it (never crossed: null),
    so that a campaign's records are the same whether computed now or read back."""
    from ..atomic import json_safe

    line = json.dumps(json_safe(rec), allow_nan=False)
    f.write(line + "\n")
    f.flush()
    os.fsync(f.fileno())
    return json.loads(line)


def explore_campaign(scenario_path, controllers, runs: int, out_dir, scheduler: str | None = None,
                     serial: bool = False, workers: int | None = None, progress=None) -> list[dict]:
    """All (controller, seed < runs) records of the campaign, the missing ones computed now."""
    out_dir = Path(out_dir)
    made_dir, made_file = not out_dir.exists(), not (out_dir / "runs.jsonl").exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    from ..ops.writer_lock import one_writer

    # two campaigns appending to one runs.jsonl would compute and record each run twice
    with one_writer(out_dir, "a campaign"):
        try:
            return _explore_campaign(scenario_path, controllers, runs, out_dir, scheduler, serial, workers, progress)
        except BaseException:
            # a campaign that failed before its first run ended leaves nothing it made: an empty
            # runs.jsonl (and folder) was all a failing scenario left (issue 32)
            runs_file = out_dir / "runs.jsonl"
            if made_file and runs_file.exists() and runs_file.stat().st_size == 0:
                runs_file.unlink()
            if made_dir and not any(out_dir.iterdir()):
                out_dir.rmdir()
            raise


def _explore_campaign(scenario_path, controllers, runs: int, out_dir: Path, scheduler, serial: bool,
                      workers, progress) -> list[dict]:
    runs_file = out_dir / "runs.jsonl"
    existing = _done(runs_file)
    records = [r for r in existing if r["controller"] in controllers and r["seed"] < runs]
    if runs_file.exists():
        # rewritten without a line a kill cut short (under a temporary name, then renamed:
        # a kill now loses nothing), so that appends start on a clean line
        from ..atomic import atomic_path

        with atomic_path(runs_file) as tmp, open(tmp, "w") as f:
            for r in existing:
                _append(f, r)
    have = {(r["controller"], r["seed"]) for r in records}
    tasks = [(str(scenario_path), c, s) for c in controllers for s in range(runs) if (c, s) not in have]
    total = len(controllers) * runs
    if progress:
        progress(len(records), total)
    with open(runs_file, "a") as f:
        if serial or not tasks:
            for t in tasks:
                records.append(_append(f, explore_run(t)))
                if progress:
                    progress(len(records), total)
        else:
            from dask.distributed import as_completed

            client, cluster = _client(scheduler, workers)
            try:
                futures = client.map(explore_run, tasks, pure=False)
                for fut in as_completed(futures):
                    records.append(_append(f, fut.result()))
                    if progress:
                        progress(len(records), total)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    return sorted(records, key=lambda r: (controllers.index(r["controller"]), r["seed"]))


def _column(records: list[dict], key: str, missing: float) -> np.ndarray:
    """One figure over the records, with ``missing`` where the file has null."""
    return np.array([missing if r[key] is None else r[key] for r in records], float)


def summarize_campaign(records: list[dict]) -> dict:
    """Per controller: runs, the second-half total variance's quartiles over the runs, the
    median crossing time and RMSE (issue 10's keys)."""
    out = {}
    for c in dict.fromkeys(r["controller"] for r in records):
        rs = [r for r in records if r["controller"] == c]
        tv = np.array([r["total_variance_second_half"] for r in rs])
        ct = _column(rs, "crossing_time_s", np.inf)          # null in the file: never crossed
        out[c] = {"runs": len(rs),
                  "total_variance_p25": float(np.percentile(tv, 25)),
                  "total_variance_p50": float(np.percentile(tv, 50)),
                  "total_variance_p75": float(np.percentile(tv, 75)),
                  "crossing_time_p50_s": float(np.median(ct)),
                  "crossed_fraction": float(np.mean(np.isfinite(ct))),
                  "rmse_p50": float(np.median([r["rmse"] for r in rs])),
                  "rmse_second_half_p50": float(np.median(_column(rs, "rmse_second_half", np.nan))),
                  "weighted_rmse_p50": float(np.median(_column(rs, "weighted_rmse", np.nan))),
                  "path_length_p50_m": float(np.median([r["path_length_m"] for r in rs]))}
    return out
