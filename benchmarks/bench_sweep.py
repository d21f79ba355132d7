"""Wall time of the paper's full sweep (2 controllers × none/V1/V2 × 15 seeds = 90 runs, with logs).

    python benchmarks/bench_sweep.py [--jobs N] [--json FILE]

Prints the sweep's wall time against the 10 s target, the sum of the runs'
own wall and CPU times (measured inside the workers), and the ratios:
parallel speed-up = Σ run wall / sweep wall, parallel efficiency = speed-up /
jobs, overhead = sweep wall − Σ run wall / jobs. Other jobs running on the
machine inflate the wall times; the per-run CPU time is the figure to compare
across machines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    """Run the default sweep once into a temporary folder and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from cdprctl import sweep

    t0 = time.perf_counter()
    plan = sweep.plan_sweep()
    plan_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        result = sweep.run_sweep(plan, Path(d) / "sweep", jobs=args.jobs)
        wall = time.perf_counter() - t1
        log_bytes = sum((Path(d) / "sweep" / r.run.name / "log.mcap").stat().st_size for r in result.records)
    runs = [r for r in result.records if r.status != "failed"]
    run_wall = [r.wall_s for r in runs]
    run_cpu = [r.cpu_s for r in runs]
    speedup = sum(run_wall) / wall
    res = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.2f}",
        "runs": len(result.records),
        "converged": result.count("converged"),
        "failed": result.count("failed"),
        "jobs": args.jobs,
        "plan_s": plan_s,
        "sweep_wall_s": wall,
        "target_s": 10.0,
        "sum_run_wall_s": sum(run_wall),
        "sum_run_cpu_s": sum(run_cpu),
        "run_wall_ms_median": 1e3 * statistics.median(run_wall),
        "run_cpu_ms_median": 1e3 * statistics.median(run_cpu),
        "speedup": speedup,
        "parallel_efficiency": speedup / args.jobs,
        "overhead_s": wall - sum(run_wall) / args.jobs,
        "log_mb": log_bytes / 1e6,
    }
    print(f"machine: {res['machine']}")
    table = [
        ("runs (converged / failed)", f"{res['runs']} ({res['converged']} / {res['failed']})"),
        ("planning (profiles, validation)", f"{plan_s * 1e3:8.0f} ms"),
        (f"sweep wall time, {args.jobs} jobs", f"{wall:8.2f} s   ({wall / 10.0:.2f} × the 10 s target)"),
        ("Σ run wall time (in workers)", f"{sum(run_wall):8.2f} s"),
        ("Σ run CPU time (in workers)", f"{sum(run_cpu):8.2f} s"),
        ("run wall / CPU time, median", f"{res['run_wall_ms_median']:8.1f} / {res['run_cpu_ms_median']:.1f} ms"),
        ("speed-up Σ run wall / sweep wall", f"{speedup:8.2f} ×"),
        ("parallel efficiency (speed-up / jobs)", f"{100 * res['parallel_efficiency']:8.0f} %"),
        ("overhead (wall − Σ run wall / jobs)", f"{res['overhead_s']:8.2f} s"),
        ("logs written", f"{res['log_mb']:8.1f} MB"),
    ]
    for k, v in table:
        print(f"  {k:40s} {v}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
