"""The same sweep locally (2 processes) and on a two-worker Dask LocalCluster (127.0.0.1): wall times and overhead.

    python benchmarks/bench_distributed.py [--seeds N] [--json FILE]

Runs classic and tracking × none, V1, V2 × N seeds (default 5: 30 runs, with
logs) twice into temporary folders: on 2 local worker processes
(``run_sweep(jobs=2)``) and on a LocalCluster of 2 worker processes × 1
thread (``executor=DaskExecutor``; cluster start-up timed apart). Both must give
byte-identical sweep folders. Per back-end: sweep wall time, Σ run wall time
measured inside the workers, and the overhead per task = (2 × sweep wall −
Σ run wall) / runs, i.e. the worker time each run costs beyond the run
itself (submission, pickling, the files' round trip, writing them). The
Dask − local difference of that figure is what the cluster adds per task.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import platform
import tempfile
import time
from pathlib import Path

WORKERS = 2


def _same(a: Path, b: Path) -> bool:
    fa = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    return fa == fb and all(filecmp.cmp(a / p, b / p, shallow=False) for p in fa)


def _row(result, wall: float) -> dict[str, float]:
    run_wall = sum(r.wall_s for r in result.records)
    n = len(result.records)
    return {
        "wall_s": wall,
        "sum_run_wall_s": run_wall,
        "converged": result.count("converged"),
        "overhead_per_task_ms": 1e3 * (WORKERS * wall - run_wall) / n,
    }


def main() -> None:
    """Run both sweeps and print the table side by side."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds per group (6 groups)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from distributed import Client, LocalCluster

    from cdprctl import sweep
    from cdprctl.sweep.dask_executor import DaskExecutor

    plan = sweep.plan_sweep(seeds=range(args.seeds))
    n = len(plan.runs)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        local = sweep.run_sweep(plan, Path(d) / "local", jobs=WORKERS)
        local_wall = time.perf_counter() - t0

        t0 = time.perf_counter()
        with (
            LocalCluster(
                n_workers=WORKERS,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",
            ) as cluster,
            Client(cluster) as client,
        ):
            startup = time.perf_counter() - t0
            client.run(
                lambda: __import__("cdprctl.runner.experiment")
            )  # imports on the workers, as a warm cluster has them
            t0 = time.perf_counter()
            dask = sweep.run_sweep(plan, Path(d) / "dask", executor=DaskExecutor(client))
            dask_wall = time.perf_counter() - t0
        identical = _same(Path(d) / "local", Path(d) / "dask")
        log_mb = sum(p.stat().st_size for p in (Path(d) / "dask").rglob("log.mcap")) / 1e6

    res = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.2f}",
        "runs": n,
        "log_mb": log_mb,
        "identical": identical,
        "cluster_startup_s": startup,
        "local": _row(local, local_wall),
        "dask": _row(dask, dask_wall),
    }
    res["dask_minus_local_per_task_ms"] = res["dask"]["overhead_per_task_ms"] - res["local"]["overhead_per_task_ms"]
    print(f"machine: {res['machine']}")
    print(f"sweep: {n} runs ({log_mb:.1f} MB of logs), {WORKERS} workers; run folders identical: {identical}")
    print(f"{'':34s} {'local (2 processes)':>20s} {'Dask LocalCluster':>20s}")
    for key, label, fmt in (
        ("wall_s", "sweep wall time (s)", ".2f"),
        ("sum_run_wall_s", "Σ run wall in workers (s)", ".2f"),
        ("converged", "converged", "d"),
        ("overhead_per_task_ms", "overhead per task (ms)", ".1f"),
    ):
        print(f"{label:34s} {format(res['local'][key], fmt):>20s} {format(res['dask'][key], fmt):>20s}")
    print(f"{'cluster start-up (s, not counted)':34s} {'':>20s} {startup:>20.2f}")
    print(f"Dask adds {res['dask_minus_local_per_task_ms']:.1f} ms per task over local processes")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
