"""The "Beyond the paper" study (docs/beyond.md): smooth against classic, per seed, and its wall time.

    python benchmarks/bench_beyond.py [--jobs N] [--set task.smooth.gain=4 ...] [--latency] [--out DIR]

Runs, in simulation on the paper task (seeds 0–14):

- classic, tracking and smooth × none, V1, V2 (the Fig. 7-style matrix);
- classic and smooth × V2x2 (twice V2's magnitudes);
- with ``--latency``: classic and smooth × V1, V2 with 0.1 s of camera
  latency and a 0.2 s winch lag (``--set robot.adapters.sim.latency_s=0.1
  --set robot.cables.winch_lag_s=0.2``; needs a cdprctl whose sweeps take
  robot keys).

and prints, per perturbation, the classic/smooth ratio of each deviation
figure for the worst seed (the smallest ratio over seeds) and the mean
seed, how many smooth runs converged, finished no later than the classic
run of the same seed, and had commands clipped; then the targets of
docs/beyond.md and whether each holds, and the study's wall time (target:
under a minute). Extra ``--set`` options (task keys) apply to every run.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

FIGURES = (("image max", "image_deviation_px", "max"), ("image mean", "image_deviation_px", "mean"),
           ("3D max", "camera_deviation_m", "max"), ("3D mean", "camera_deviation_m", "mean"))
LATENCY = ("robot.adapters.sim.latency_s=0.1", "robot.cables.winch_lag_s=0.2")


def run(controllers: list[str], perturbations: list[str], sets: list[str], out: Path, jobs: int) -> dict:
    """One sweep; returns ``{(controller, perturbation, seed): metrics}`` (None for a failed run)."""
    from cdprctl import sweep

    plan = sweep.plan_sweep(controllers=controllers, perturbations=perturbations, sets=sets)
    result = sweep.run_sweep(plan, out, jobs=jobs)
    return {(r.run.controller, r.run.perturbation, r.run.seed): r.metrics for r in result.records}


def compare(res: dict, perturbation: str, ref: str = "classic", ctl: str = "smooth") -> dict[str, Any]:
    """Per-seed ref/ctl ratios of the four figures, and the smooth runs' status, times and clipping."""
    seeds = sorted(s for c, p, s in res if c == ctl and p == perturbation)
    ratios: dict[str, list[float]] = {name: [] for name, _, _ in FIGURES}
    conv = faster = clipped = 0
    worst_abs = {name: 0.0 for name, _, _ in FIGURES}
    for s in seeds:
        m, r = res[(ctl, perturbation, s)], res.get((ref, perturbation, s))
        if m is None:
            continue
        conv += m["status"] == "converged"
        clipped += m["clipped_commands"] > 0
        for name, key, stat in FIGURES:
            worst_abs[name] = max(worst_abs[name], m[key][stat])
        if r is None:
            continue
        faster += m["status"] == "converged" and m["duration_s"] <= r["duration_s"] + 1e-9
        for name, key, stat in FIGURES:
            ratios[name].append(r[key][stat] / m[key][stat] if m[key][stat] > 0 else float("inf"))
    return {"n": len(seeds), "converged": conv, "not_slower": faster, "clipped_runs": clipped,
            "worst": {k: min(v) if v else float("nan") for k, v in ratios.items()},
            "mean": {k: sum(v) / len(v) if v else float("nan") for k, v in ratios.items()},
            "worst_abs": worst_abs}


def table(title: str, res: dict, perturbations: list[str], ref: str = "classic", ctl: str = "smooth") -> list[dict]:
    """Print one ratio table; returns the comparisons."""
    print(f"\n{title}: {ref} / {ctl} per seed, worst seed (mean seed)")
    print(f"  {'perturbation':<12}" + "".join(f"{name:>16}" for name, _, _ in FIGURES)
          + f"{'converged':>11}{'time ≤ ' + ref:>15}{'clipped':>9}")
    out = []
    for p in perturbations:
        c = compare(res, p, ref, ctl)
        out.append(c)
        cells = "".join(f"{c['worst'][n]:>8.2f} ({c['mean'][n]:5.2f})" for n, _, _ in FIGURES)
        print(f"  {p:<12}{cells}{c['converged']:>8}/{c['n']}{c['not_slower']:>12}/{c['n']}{c['clipped_runs']:>9}")
    return out


def main() -> None:
    """Run the study and print its tables and targets."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="task.PATH=VALUE")
    ap.add_argument("--latency", action="store_true", help="also run the latency 0.1 s × winch lag 0.2 s matrix")
    ap.add_argument("--out", type=Path, default=None, help="keep the sweep folders here (default: a temporary one)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        base = args.out or Path(d)
        main_res = run(["classic", "tracking", "smooth"], ["none", "V1", "V2"], args.sets, base / "beyond", args.jobs)
        x2 = run(["classic", "smooth"], ["V2x2"], args.sets, base / "beyond-V2x2", args.jobs)
        lat = None
        if args.latency:
            lat = run(["classic", "smooth"], ["V1", "V2"], [*args.sets, *LATENCY], base / "beyond-latency", args.jobs)
    wall = time.perf_counter() - t0

    nominal = table("paper task, default noise and lag", main_res, ["V1", "V2"])
    table("the same, classic / tracking (the paper's controller)", main_res, ["V1", "V2"], ctl="tracking")
    none = compare(main_res, "none")
    print(f"\n  smooth, no perturbation: worst seed image max {none['worst_abs']['image max']:.2f} px, "
          f"3D max {1e3 * none['worst_abs']['3D max']:.2f} mm, converged {none['converged']}/{none['n']}")
    doubled = table("twice V2 (V2x2)", x2, ["V2x2"])
    latency = table("camera latency 0.1 s, winch lag 0.2 s", lat, ["V1", "V2"]) if lat is not None else None

    def ok(cond: bool) -> str:
        return "yes" if cond else "NO"

    print("\ntargets")
    print(f"  V1, V2: every seed's four ratios ≥ 4            "
          f"{ok(all(min(c['worst'].values()) >= 4 for c in nominal))}")
    print(f"  V1, V2: every smooth run no slower than classic   "
          f"{ok(all(c['not_slower'] == c['n'] for c in nominal))}")
    print(f"  none: ≤ 10 px and ≤ 0.01 m                        "
          f"{ok(none['worst_abs']['image max'] <= 10 and none['worst_abs']['3D max'] <= 0.01)}")
    print(f"  V2x2: all converge, worst-seed ratios ≥ 3         "
          f"{ok(all(c['converged'] == c['n'] and min(c['worst'].values()) >= 3 for c in doubled))}")
    if latency is not None:
        print(f"  latency 0.1 s, lag 0.2 s: all converge, ratios ≥ 3 "
              f"{ok(all(c['converged'] == c['n'] and min(c['worst'].values()) >= 3 for c in latency))}")
    print(f"  no clipped command                                "
          f"{ok(all(c['clipped_runs'] == 0 for c in [*nominal, none, *doubled, *(latency or [])]))}")
    print(f"\nstudy wall time {wall:.1f} s (target < 60 s), {os.cpu_count()} cores, {args.jobs} jobs")


if __name__ == "__main__":
    main()
