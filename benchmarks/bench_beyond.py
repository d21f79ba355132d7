"""The "Beyond the paper" study (docs/beyond.md): smooth against classic, per seed, and its wall time.

    python benchmarks/bench_beyond.py [--jobs N] [--study all|paper|latency] [--set task.smooth.gain=3 ...] [--out DIR]

Runs three sweeps in simulation on the paper task, seeds 0–14, through
:func:`cdprctl.sweep.plan_sweep` and :func:`cdprctl.sweep.run_sweep` (what
``cdprctl sweep`` runs):

- ``paper``: classic, tracking and smooth × none, V1, V2 (the Fig. 7-style
  matrix), and classic and smooth × V2x2 (twice V2's magnitudes);
- ``latency``: classic and smooth × V1, V2 × camera latency
  (``robot.adapters.sim.latency_s``) 0, 0.05, 0.1, 0.15 s × winch lag
  (``robot.cables.winch_lag_s``) 0.05, 0.2 s — the same matrix as
  ``cdprctl sweep --controller classic --controller smooth --perturbation V1
  --perturbation V2 --seeds 0-14 --set
  robot.adapters.sim.latency_s=0,0.05,0.1,0.15 --set
  robot.cables.winch_lag_s=0.05,0.2``.

and prints, per perturbation and setting, the classic/smooth ratio of each
deviation figure computed seed by seed (worst = the smallest over seeds, and
the mean), how many smooth runs converged and finished no later than the
classic run of the same seed, the slowest runs, and the runs with a clipped
command; then the targets of docs/beyond.md with whether each holds, and the
wall time of each sweep (target: the latency sweep under a minute). Extra
``--set`` options apply to every sweep (on top of the latency axes).
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from cdprctl import sweep

FIGURES = (
    ("image max", "image_deviation_px", "max"),
    ("image mean", "image_deviation_px", "mean"),
    ("3D max", "camera_deviation_m", "max"),
    ("3D mean", "camera_deviation_m", "mean"),
)
LATENCY_AXES = ("robot.adapters.sim.latency_s=0,0.05,0.1,0.15", "robot.cables.winch_lag_s=0.05,0.2")
#: the latency grid cell the issue's robustness target is stated for
TARGET_CELL = ("0.1", "0.2")
SEEDS = range(15)

Key = tuple[str, str, tuple[str, ...], int]  # controller, perturbation, setting texts, seed


def run(
    controllers: list[str], perturbations: list[str], sets: list[str], out: Path, jobs: int
) -> tuple[dict[Key, dict[str, Any] | None], list[str], float]:
    """One sweep; returns ``{(controller, perturbation, settings, seed): metrics}`` (None: failed),
    the swept setting paths and the sweep's wall time."""
    plan = sweep.plan_sweep(controllers=controllers, perturbations=perturbations, seeds=SEEDS, sets=sets)
    t0 = time.perf_counter()
    result = sweep.run_sweep(plan, out, jobs=jobs)
    wall = time.perf_counter() - t0
    res = {
        (r.run.controller, r.run.perturbation, tuple(r.run.settings.values()), r.run.seed): r.metrics
        for r in result.records
    }
    return res, plan.setting_columns, wall


def compare(
    res: dict[Key, Any], perturbation: str, settings: tuple[str, ...] = (), ref: str = "classic", ctl: str = "smooth"
) -> dict[str, Any]:
    """Per-seed ref/ctl ratios of the four figures, and both controllers' status, times and clipping."""
    seeds = sorted(s for c, p, st, s in res if c == ctl and p == perturbation and st == settings)
    ratios: dict[str, list[float]] = {name: [] for name, _, _ in FIGURES}
    conv = ref_conv = not_slower = clipped = 0
    slowest = ref_slowest = 0.0
    worst_abs = {name: 0.0 for name, _, _ in FIGURES}
    for s in seeds:
        m, r = res[(ctl, perturbation, settings, s)], res.get((ref, perturbation, settings, s))
        if r is not None:
            ref_conv += r["status"] == "converged"
            ref_slowest = max(ref_slowest, r["duration_s"])
            clipped += r["clipped_commands"] > 0
        if m is None:
            continue
        conv += m["status"] == "converged"
        slowest = max(slowest, m["duration_s"])
        clipped += m["clipped_commands"] > 0
        for name, key, stat in FIGURES:
            worst_abs[name] = max(worst_abs[name], m[key][stat])
        if r is None:
            continue
        not_slower += m["status"] == "converged" and m["duration_s"] <= r["duration_s"] + 1e-9
        for name, key, stat in FIGURES:
            ratios[name].append(r[key][stat] / m[key][stat] if m[key][stat] > 0 else math.inf)
    return {
        "n": len(seeds),
        "converged": conv,
        "ref_converged": ref_conv,
        "not_slower": not_slower,
        "clipped_runs": clipped,
        "slowest": slowest,
        "ref_slowest": ref_slowest,
        "worst": {k: min(v) if v else math.nan for k, v in ratios.items()},
        "mean": {k: sum(v) / len(v) if v else math.nan for k, v in ratios.items()},
        "worst_abs": worst_abs,
    }


def table(
    title: str, res: dict[Key, Any], perturbations: list[str], ref: str = "classic", ctl: str = "smooth"
) -> list[dict[str, Any]]:
    """Print one ratio table of an unswept sweep; returns the comparisons."""
    print(f"\n{title}: {ref} / {ctl} per seed, worst seed (mean seed)")
    print(
        f"  {'perturbation':<12}"
        + "".join(f"{name:>16}" for name, _, _ in FIGURES)
        + f"{'converged':>11}{'time ≤ ' + ref:>15}{'clipped runs':>14}"
    )
    out = []
    for p in perturbations:
        c = compare(res, p, (), ref, ctl)
        out.append(c)
        cells = "".join(f"{c['worst'][n]:>8.2f} ({c['mean'][n]:5.2f})" for n, _, _ in FIGURES)
        print(f"  {p:<12}{cells}{c['converged']:>8}/{c['n']}{c['not_slower']:>12}/{c['n']}{c['clipped_runs']:>14}")
    return out


def grid_table(res: dict[Key, Any], columns: list[str]) -> dict[tuple[str, tuple[str, ...]], dict[str, Any]]:
    """Print the latency × winch lag grid; returns the comparison of each (perturbation, settings) cell."""
    cells = sorted({(p, st) for c, p, st, s in res}, key=lambda k: (tuple(float(v) for v in k[1]), k[0]))
    print(f"\nlatency × winch lag ({', '.join(columns)}): classic / smooth per seed, worst seed")
    print(
        f"  {'latency':>8}{'lag':>6}  {'pert':<5}"
        + "".join(f"{name:>11}" for name, _, _ in FIGURES)
        + f"{'smooth conv':>13}{'≤ classic':>11}{'slowest smooth':>16}{'classic conv':>14}"
        + f"{'slowest classic':>17}{'clipped':>9}"
    )
    out = {}
    for p, st in cells:
        c = compare(res, p, st)
        out[(p, st)] = c
        ratios = "".join(f"{c['worst'][n]:>11.2f}" for n, _, _ in FIGURES)
        print(
            f"  {st[0]:>8}{st[1]:>6}  {p:<5}{ratios}{c['converged']:>10}/{c['n']}{c['not_slower']:>8}/{c['n']}"
            f"{c['slowest']:>15.2f}s{c['ref_converged']:>11}/{c['n']}{c['ref_slowest']:>16.2f}s"
            f"{c['clipped_runs']:>9}"
        )
    return out


def main() -> None:
    """Run the study and print its tables, targets and wall times."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--study",
        choices=("all", "paper", "latency"),
        default="all",
        help="paper: the Fig. 7-style matrix and V2x2; latency: the latency × winch lag grid",
    )
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="SECTION.PATH=VALUE",
        help="applied to every sweep, e.g. task.smooth.gain=3",
    )
    ap.add_argument("--out", type=Path, default=None, help="keep the sweep folders here (default: a temporary one)")
    args = ap.parse_args()
    walls: dict[str, float] = {}
    verdicts: list[tuple[str, bool]] = []
    clip_free: list[bool] = []
    with tempfile.TemporaryDirectory() as d:
        base = args.out or Path(d)
        if args.study in ("all", "paper"):
            main_res, _, walls["paper matrix (135 runs)"] = run(
                ["classic", "tracking", "smooth"], ["none", "V1", "V2"], args.sets, base / "beyond", args.jobs
            )
            x2, _, walls["V2x2 (30 runs)"] = run(
                ["classic", "smooth"], ["V2x2"], args.sets, base / "beyond-V2x2", args.jobs
            )
            nominal = table("paper task, default noise and lag", main_res, ["V1", "V2"])
            table("the same, classic / tracking (the paper's controller)", main_res, ["V1", "V2"], ctl="tracking")
            none = compare(main_res, "none")
            print(
                f"\n  smooth, no perturbation: worst seed image max {none['worst_abs']['image max']:.2f} px, "
                f"3D max {1e3 * none['worst_abs']['3D max']:.2f} mm, converged {none['converged']}/{none['n']}"
            )
            doubled = table("twice V2 (V2x2)", x2, ["V2x2"])
            verdicts += [
                ("V1, V2: every seed's four ratios ≥ 4", all(min(c["worst"].values()) >= 4 for c in nominal)),
                (
                    "V1, V2: every smooth run converged, no slower than classic",
                    all(c["not_slower"] == c["n"] for c in nominal),
                ),
                (
                    "none: smooth ≤ 10 px and ≤ 0.01 m",
                    none["worst_abs"]["image max"] <= 10 and none["worst_abs"]["3D max"] <= 0.01,
                ),
                (
                    "V2x2: all smooth runs converge, worst-seed ratios ≥ 3",
                    all(c["converged"] == c["n"] and min(c["worst"].values()) >= 3 for c in doubled),
                ),
            ]
            clip_free += [c["clipped_runs"] == 0 for c in [*nominal, none, *doubled]]
        if args.study in ("all", "latency"):
            lat, columns, walls["latency × winch lag (480 runs)"] = run(
                ["classic", "smooth"], ["V1", "V2"], [*args.sets, *LATENCY_AXES], base / "beyond-latency", args.jobs
            )
            grid = grid_table(lat, columns)
            target = [c for (p, st), c in grid.items() if st[:2] == TARGET_CELL]
            verdicts.append(
                (
                    "latency 0.1 s, lag 0.2 s: all 30 smooth runs converge, worst-seed ratios ≥ 3",
                    len(target) == 2
                    and all(c["converged"] == c["n"] and min(c["worst"].values()) >= 3 for c in target),
                )
            )
            verdicts.append(
                (
                    "every cell of the grid: all smooth runs converge",
                    all(c["converged"] == c["n"] for c in grid.values()),
                )
            )
            clip_free += [c["clipped_runs"] == 0 for c in grid.values()]
    verdicts.append(("no run with a clipped command", all(clip_free)))

    print("\ntargets")
    for text, held in verdicts:
        print(f"  {text:<80} {'yes' if held else 'NO'}")
    print(f"\nwall time ({os.cpu_count()} cores, {args.jobs} jobs)")
    for name, wall in walls.items():
        print(f"  {name:<32} {wall:6.1f} s")
    print(f"  {'total':<32} {sum(walls.values()):6.1f} s")


if __name__ == "__main__":
    main()
