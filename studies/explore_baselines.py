"""Issue 22's table: hippoloc's informative planner against the baselines a user tries first,
on a scenario, over many seeds, on Dask (a LocalCluster of this machine's cores by default,
``--dask ADDRESS`` for a scheduler). Prints per variant the second-half total variance
(p25/p50/p75), the median crossing time, the final RMSE, and for each variant against greedy
the share of paired seeds (the same seed: the same start and noise) it beats.

A variant is CONTROLLER[:FIELD_COST[:KEY=VALUE;...]]: the PI controller's field cost
(fleet.FIELD_COSTS) and its settings (pi_control.PISettings) overridden, e.g.
``pi:variance_reduction:horizon=3;R=0.2;seeded_rates=9``.

Run:  python studies/explore_baselines.py SCENARIO --runs 100 --variants pi,greedy,lawnmower,random
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run_variant(task) -> dict:
    """One run: (scenario path, variant, seed) -> its metrics."""
    import dataclasses

    from hippoloc.explore.scenario import load_scenario

    path, variant, seed = task
    sc = load_scenario(path)
    parts = variant.split(":")
    controller = parts[0]
    field_cost = parts[1] if len(parts) > 1 and parts[1] else "variance_reduction"
    kw = {}
    for item in (parts[2].split(";") if len(parts) > 2 and parts[2] else []):
        k, v = item.split("=")
        kw[k] = type(getattr(sc.pi, k))(float(v))
    if controller != "pi":
        field_cost = "variance_reduction"
    r = dataclasses.replace(sc, pi=dataclasses.replace(sc.pi, **kw), field_cost=field_cost).run(controller, seed)
    m = r.metrics(sc.crossing_variance)
    return {"variant": variant, "seed": seed, **m}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--variants", default="pi,greedy,lawnmower,random")
    ap.add_argument("--dask", default=None, help="scheduler address (default: a LocalCluster)")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)
    from hippoloc.explore.campaigns import run_campaign

    variants = args.variants.split(",")
    tasks = [(str(Path(args.scenario).resolve()), v, s) for v in variants for s in range(args.runs)]
    t0 = time.perf_counter()
    records = run_campaign(run_variant, tasks, args.dask, args.workers)
    print(f"{len(records)} runs in {time.perf_counter() - t0:.0f} s, {args.scenario}, seeds 0-{args.runs - 1}")
    by = {v: sorted((r for r in records if r["variant"] == v), key=lambda r: r["seed"]) for v in variants}
    greedy = by.get("greedy")
    # RMSE: of the belief's mean at the end, and averaged over the second half (as the total
    # variance is); "beats greedy": the share of paired seeds better than greedy's, on the
    # total variance and on the second-half RMSE
    print(f"{'variant':40s} {'TV p25/p50/p75':>20s} {'cross p50':>9s} {'RMSE end':>8s} {'RMSE 2nd':>8s} "
          f"{'beats greedy TV / RMSE 2nd':>26s}")
    for v in variants:
        tv = np.array([r["total_variance_second_half"] for r in by[v]])
        ct = np.array([r["crossing_time_s"] for r in by[v]])
        rm = np.array([r["rmse"] for r in by[v]])
        rm2 = np.array([r["rmse_second_half"] for r in by[v]])
        wins = ""
        if greedy is not None and v != "greedy":
            g = np.array([r["total_variance_second_half"] for r in greedy])
            g2 = np.array([r["rmse_second_half"] for r in greedy])
            wins = f"{np.mean(tv < g) * 100:.0f} % / {np.mean(rm2 < g2) * 100:.0f} %"
        cross = np.median(ct)
        print(f"{v:40s} {np.percentile(tv, 25):6.2f}/{np.median(tv):6.2f}/{np.percentile(tv, 75):6.2f} "
              f"{cross:9.0f} {np.median(rm):8.3f} {np.median(rm2):8.3f} {wins:>26s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
