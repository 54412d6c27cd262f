"""The long fuzzing run of issue 12: every input kind x N seeds through tests/fuzzing.py's
mutator and judge, in this process (the alarm needs the main thread), then the edge cases made
from the plausibility table (hippoloc/plausible.py), outputs aliased to inputs and special
files, every numeric option at the float extremes, floods of the live view, hostile
strings in install-service's unit, and issue 32's classes (fake inputs' datasets as outputs,
long output names, absent extras, Ctrl-C while importing, acknowledgements from strangers,
two writers of one folder). Prints the count of cases per kind and
outcome, then every finding (kind, seed, mutation, what happened).

Run:  python studies/fuzz.py [--seeds 40] [--kinds tank,wav,...] [--timeout 60] [--first-seed 0]
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import fuzzing  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--kinds", default=",".join(fuzzing.KINDS))
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--verbose", action="store_true", help="print every case as it ends")
    args = ap.parse_args(argv)
    fuzzing.environment()
    kinds = args.kinds.split(",")
    counts = collections.Counter()
    findings = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="hippoloc-fuzz-") as tmp:
        base = fuzzing.make_base(Path(tmp))
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            for kind in kinds:
                case = fuzzing.make_case(base, Path(tmp) / "case", kind, seed)
                out = fuzzing.run_case(case, args.timeout)
                counts[(kind, out.result)] += 1
                if args.verbose:
                    print(f"{kind:11s} {seed:4d} {out.result:9s} {out.seconds:5.1f}s {case.mutation[:60]!r} "
                          f"{out.detail.splitlines()[0][:100] if out.detail else ''}", flush=True)
                if out.finding:
                    findings.append(out)
        # the plausibility table's edges (every field, both sides of each edge, the edges themselves)
        edge_problems = []
        for edge in fuzzing.edge_cases(inside=True):
            out = fuzzing.run_case(fuzzing.make_edge_case(base, Path(tmp) / "edge", edge),
                                   min(args.timeout, 10.0) if edge.inside else args.timeout)
            problem = fuzzing.judge_edge(edge, out)
            counts[("edges", "finding" if problem else "as the table says")] += 1
            if problem:
                edge_problems.append(f"{out.case.mutation}: {problem}")
        # outputs aliased to the run's inputs and to special files: every base x every target
        for seed in range(len(fuzzing.ALIAS_BASES) * len(fuzzing.ALIAS_TARGETS)):
            alias = fuzzing.make_alias_case(base, Path(tmp) / "alias", seed)
            if alias is None:
                continue
            out, problem = fuzzing.run_alias_case(alias, args.timeout)
            counts[("aliases", "finding" if problem else "as the policy says")] += 1
            if problem:
                edge_problems.append(f"alias {alias.case.mutation}: {problem}")
        # every numeric option at every float extreme
        for command, flag, value in fuzzing.extreme_cases():
            out = fuzzing.run_case(fuzzing.make_cli_case(base, Path(tmp) / "x", command, flag, value), args.timeout)
            counts[("extremes", out.result)] += 1
            if out.finding:
                findings.append(out)
        # the live view flooded, each mode twice
        for seed in range(2 * len(fuzzing.FLOOD_MODES)):
            case, mode, n, port = fuzzing.make_flood_case(base, Path(tmp) / "flood", seed, duration_s=5)
            out = fuzzing.run_flood_case(case, mode, n, port, args.timeout)
            counts[("floods", out.result)] += 1
            if out.finding:
                findings.append(out)
        # install-service with hostile strings in each place a user's string reaches the unit
        for seed in range(len(fuzzing.SERVICE_STRINGS) * len(fuzzing.SERVICE_OPTIONS)):
            case, value = fuzzing.make_service_case(base, Path(tmp) / "svc", seed)
            problem = fuzzing.judge_service(case, value, fuzzing.run_case(case, args.timeout))
            counts[("services", "finding" if problem else "as systemd reads it")] += 1
            if problem:
                edge_problems.append(f"service {case.mutation}: {problem}")
        # the absurd inputs, each refused in one line
        for k in range(len(fuzzing.ABSURD)):
            case, said = fuzzing.make_absurd_case(base, Path(tmp) / "absurd", k)
            problem = fuzzing.judge_absurd(said, fuzzing.run_case(case, args.timeout))
            counts[("absurd", "finding" if problem else "refused")] += 1
            if problem:
                edge_problems.append(f"absurd {case.mutation}: {problem}")
        # issue 32's classes, each over its seeds
        def judged(kind, problem, what):
            counts[(kind, "finding" if problem else "held")] += 1
            if problem:
                edge_problems.append(f"{kind} {what}: {problem}")

        for seed in range(2 * args.seeds):
            out = fuzzing.run_case(fuzzing.make_fake_alias_case(base, Path(tmp) / "fake", seed), args.timeout)
            judged("fake_alias", None if out.result == "error" else f"{out.result}: {out.detail[:200]}",
                   out.case.mutation)
        for seed in range(56):                    # every length from 200 to 255 bytes
            out = fuzzing.run_case(fuzzing.make_long_name_case(base, Path(tmp) / "long", seed), args.timeout)
            judged("long_name", fuzzing.judge_long_name(out), out.case.mutation)
        for k in range(len(fuzzing.ABSENT_EXTRAS)):
            case, modules, extra = fuzzing.make_absent_extra_case(base, Path(tmp) / "absent", k)
            judged("absent", fuzzing.run_absent_extra_case(case, modules, extra, args.timeout)[1], case.mutation)
        for seed in range(len(fuzzing.IMPORT_POINTS)):
            where, problem = fuzzing.run_import_signal_case(seed, timeout_s=args.timeout)
            judged("import_sig", problem, f"SIGINT importing {where}")
        for seed in range(args.seeds):
            judged("acks", fuzzing.run_stranger_ack_case(seed), f"seed {seed}")
        for seed in range(min(args.seeds, 10)):
            judged("writers", fuzzing.run_concurrent_campaigns_case(base / "files" / "scenario.toml",
                                                                     Path(tmp) / "writers", seed), f"seed {seed}")
        kinds = kinds + ["edges", "aliases", "extremes", "floods", "services", "absurd",
                         "fake_alias", "long_name", "absent", "import_sig", "acks", "writers"]
    total = sum(counts.values())
    print(f"\n{total} cases in {time.perf_counter() - t0:.0f} s "
          f"(seeds {args.first_seed}-{args.first_seed + args.seeds - 1})")
    results = sorted({r for _, r in counts})
    print(f"{'kind':12s}" + "".join(f"{r:>14s}" for r in results))
    for kind in kinds:
        print(f"{kind:12s}" + "".join(f"{counts[(kind, r)]:14d}" for r in results))
    print("all" + " " * 9 + "".join(f"{sum(counts[(k, r)] for k in kinds):14d}" for r in results))
    for f in findings:
        print(f"\n--- {f.case.kind} seed {f.case.seed}: {f.result}: {f.case.mutation}\n    "
              f"hippoloc {' '.join(f.case.argv)}\n    " + f.detail.replace("\n", "\n    ")[:3000])
    for p in edge_problems:
        print(f"\n--- edge: {p}")
    return 1 if findings or edge_problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
