"""Wall time of the paper's full sweep (2 controllers × none/V1/V2 × 15 seeds = 90 runs, with logs).

    python benchmarks/bench_sweep.py [--jobs N] [--plant P ...] [--rounds R] [--json FILE]

Prints the sweep's wall time against the 10 s target, the sum of the runs'
own wall and CPU times (measured inside the workers), and the ratios:
parallel speed-up = Σ run wall / sweep wall, parallel efficiency = speed-up /
jobs, overhead = sweep wall − Σ run wall / jobs. Other jobs running on the
machine inflate the wall times; the per-run CPU time is the figure to compare
across machines.

``--plant`` (repeatable; default ``kinematic``) runs the same sweep on each
simulated platform model (``robot.adapters.sim.plant``); with more than one,
``--rounds`` rounds of one sweep per plant in turn (so a slow spell of the
machine hits each), the best round of each kept, and the ratios of the other
plants' sweep wall and Σ run CPU time to the first plant's (the target for the
elastic plant: at most 2).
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
from typing import Any


def sweep_once(plant: str, jobs: int) -> dict[str, Any]:
    """Plan and run the paper's sweep on ``plant`` into a temporary folder; its figures."""
    from cdprctl import sweep

    sets = () if plant == "kinematic" else (f"robot.adapters.sim.plant={plant}",)
    t0 = time.perf_counter()
    plan = sweep.plan_sweep(sets=sets)
    plan_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        t1 = time.perf_counter()
        result = sweep.run_sweep(plan, Path(d) / "sweep", jobs=jobs)
        wall = time.perf_counter() - t1
        log_bytes = sum((Path(d) / "sweep" / r.run.name / "log.mcap").stat().st_size for r in result.records)
    runs = [r for r in result.records if r.status != "failed"]
    run_wall = [r.wall_s for r in runs]
    run_cpu = [r.cpu_s for r in runs]
    speedup = sum(run_wall) / wall
    return {
        "plant": plant,
        "load_average": os.getloadavg()[0],
        "runs": len(result.records),
        "converged": result.count("converged"),
        "failed": result.count("failed"),
        "jobs": jobs,
        "plan_s": plan_s,
        "sweep_wall_s": wall,
        "target_s": 10.0,
        "sum_run_wall_s": sum(run_wall),
        "sum_run_cpu_s": sum(run_cpu),
        "run_wall_ms_median": 1e3 * statistics.median(run_wall),
        "run_cpu_ms_median": 1e3 * statistics.median(run_cpu),
        "speedup": speedup,
        "parallel_efficiency": speedup / jobs,
        "overhead_s": wall - sum(run_wall) / jobs,
        "log_mb": log_bytes / 1e6,
    }


def _table(res: dict[str, Any]) -> None:
    wall, jobs = res["sweep_wall_s"], res["jobs"]
    table = [
        ("runs (converged / failed)", f"{res['runs']} ({res['converged']} / {res['failed']})"),
        ("planning (profiles, validation)", f"{res['plan_s'] * 1e3:8.0f} ms"),
        (f"sweep wall time, {jobs} jobs", f"{wall:8.2f} s   ({wall / 10.0:.2f} × the 10 s target)"),
        ("Σ run wall time (in workers)", f"{res['sum_run_wall_s']:8.2f} s"),
        ("Σ run CPU time (in workers)", f"{res['sum_run_cpu_s']:8.2f} s"),
        ("run wall / CPU time, median", f"{res['run_wall_ms_median']:8.1f} / {res['run_cpu_ms_median']:.1f} ms"),
        ("speed-up Σ run wall / sweep wall", f"{res['speedup']:8.2f} ×"),
        ("parallel efficiency (speed-up / jobs)", f"{100 * res['parallel_efficiency']:8.0f} %"),
        ("overhead (wall − Σ run wall / jobs)", f"{res['overhead_s']:8.2f} s"),
        ("logs written", f"{res['log_mb']:8.1f} MB"),
    ]
    for k, v in table:
        print(f"  {k:40s} {v}")


def main() -> None:
    """Run the sweep (once per plant and round) and print the table(s)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--plant", action="append", choices=("kinematic", "elastic", "dynamic"), default=None)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    plants = args.plant or ["kinematic"]
    best: dict[str, dict[str, Any]] = {}
    for _ in range(max(1, args.rounds)):
        for plant in plants:
            res = sweep_once(plant, args.jobs)
            if plant not in best or res["sweep_wall_s"] < best[plant]["sweep_wall_s"]:
                best[plant] = res
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    )
    out: dict[str, Any]
    if len(plants) == 1:
        out = best[plants[0]]
        out["machine"] = f"{machine}, load average {out['load_average']:.2f}"
        print(f"machine: {out['machine']}")
        _table(out)
    else:
        first = plants[0]
        loads = ", ".join(f"{best[p]['load_average']:.2f}" for p in plants)
        out = {"machine": machine, "rounds": args.rounds, "by_plant": best}
        print(f"machine: {machine}; best of {args.rounds} rounds, load average {loads}")
        for plant in plants:
            print(f"{plant} plant:")
            _table(best[plant])
        for plant in plants[1:]:
            wall = best[plant]["sweep_wall_s"] / best[first]["sweep_wall_s"]
            cpu = best[plant]["sum_run_cpu_s"] / best[first]["sum_run_cpu_s"]
            out[f"{plant}_over_{first}"] = {"sweep_wall": wall, "sum_run_cpu": cpu}
            print(f"  {plant} / {first}: sweep wall {wall:.2f} ×, Σ run CPU {cpu:.2f} ×")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
