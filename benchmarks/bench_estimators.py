"""The pose estimators against each other in simulation (docs/estimation.md): estimate error and deviations.

    python benchmarks/bench_estimators.py [--seeds 0-4] [--controller classic --controller tracking] [--out DIR]

Runs the paper task on the acrobot simulation, in this process, for every
controller × perturbation × estimator × seed:

- perturbations ``none``, ``V1``, ``V2`` and ``V1-pose``, ``V2-pose`` (only
  the initial-pose error of V1 / V2: no hand-eye or geometry error);
- estimators ``integrate`` (eq. 33), ``kinematics``, ``fused`` (the
  defaults: the controller maps twists with the filter's hand-eye) and
  ``fused-pose`` (``fused`` with ``correct_hand_eye: false``: the filter's
  pose only).

Per run it reads the log's ``/cdpr/estimate`` against ``/sim/truth`` and
keeps the largest position and rotation error from t = 1 s on; with the
run's deviations (metrics.json). It prints Markdown tables — mean over seeds
of each deviation, worst over seeds of the estimate error, converged runs —
then the targets of docs/estimation.md with whether each holds.
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cdprctl.runlog.reader import read_messages
from cdprctl.runner.experiment import run_experiment
from cdprctl.runner.metrics import estimate_errors
from cdprctl.settings import config
from cdprctl.settings.profiles import EstimationSettings, load_perturbation

PERTURBATIONS = ("none", "V1", "V2", "V1-pose", "V2-pose")
#: label → (task.estimator, task.estimation.fused changes)
ESTIMATORS: dict[str, tuple[str, dict[str, Any]]] = {
    "integrate": ("integrate", {}),
    "kinematics": ("kinematics", {}),
    "fused": ("fused", {}),
    "fused-pose": ("fused", {"correct_hand_eye": False}),
}
TARGET_MM, TARGET_DEG = 5.0, 0.5


def seeds_of(text: str) -> list[int]:
    """``0-4`` or ``0,3,7``."""
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def pose_only_profiles(folder: Path) -> dict[str, Path]:
    """``V1-pose`` / ``V2-pose``: the shipped V1 / V2 with only their initial-pose error, as files in ``folder``."""
    out = {}
    for name in ("V1", "V2"):
        p = load_perturbation(name)
        path = folder / f"{name}-pose.yaml"
        doc = {
            "name": f"{name}-pose",
            "description": f"{name}'s initial-pose error only",
            "initial_pose": p.initial_pose.model_dump(mode="json"),
        }
        path.write_text(yaml.safe_dump(doc))
        out[f"{name}-pose"] = path
    return out


def one_run(controller: str, perturbation: str | Path, label: str, seed: int, out: Path) -> dict[str, Any]:
    """One run; its metrics with the estimate error from t = 1 s on (``est_mm``, ``est_deg``)."""
    cfg = config.build(controller=controller, perturbation=perturbation, seed=seed)
    kind, fused = ESTIMATORS[label]
    task = cfg.task.model_copy(
        update={"estimator": kind, "estimation": EstimationSettings.model_validate({"fused": fused})}
    )
    cfg = cfg.model_copy(update={"task": task})
    outcome = run_experiment(cfg, out)
    msgs = read_messages(out / "log.mcap")
    err = estimate_errors(msgs["/cdpr/estimate"], msgs["/sim/truth"])
    late = err[err[:, 0] >= 1.0]
    m = dict(outcome.metrics)
    m["est_mm"] = float(late[:, 1].max()) * 1000 if len(late) else math.nan
    m["est_deg"] = math.degrees(float(late[:, 2].max())) if len(late) else math.nan
    return m


def table(results: dict[tuple[str, str, str, int], dict[str, Any]], controller: str, seeds: list[int]) -> list[str]:
    """The Markdown table of one controller."""
    lines = [
        f"\n### {controller} (seeds {seeds[0]}–{seeds[-1]}; deviations: mean over seeds; "
        "estimate error from t = 1 s: worst over seeds)\n",
        "| perturbation | estimator | image max px | image mean px | 3D max mm | 3D mean mm "
        "| estimate error mm | estimate error ° | converged |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for pert in PERTURBATIONS:
        for label in ESTIMATORS:
            rs = [results[(controller, pert, label, s)] for s in seeds]

            def mean(key: str, sub: str, scale: float = 1.0, rs: list[dict[str, Any]] = rs) -> str:
                return f"{statistics.fmean(r[key][sub] for r in rs) * scale:.1f}"

            conv = sum(r["status"] == "converged" for r in rs)
            lines.append(
                f"| {pert} | {label} | {mean('image_deviation_px', 'max')} | {mean('image_deviation_px', 'mean')} "
                f"| {mean('camera_deviation_m', 'max', 1000)} | {mean('camera_deviation_m', 'mean', 1000)} "
                f"| {max(r['est_mm'] for r in rs):.1f} | {max(r['est_deg'] for r in rs):.2f} | {conv}/{len(rs)} |"
            )
    return lines


def targets(
    results: dict[tuple[str, str, str, int], dict[str, Any]], controllers: list[str], seeds: list[int]
) -> list[str]:
    """The targets: fused's estimate error under V1/V2 (and their pose-only parts), the deviations' change."""
    lines = ["\n### Targets\n"]
    for pert in ("V1", "V2", "V1-pose", "V2-pose"):
        worst_mm = max(results[(c, pert, "fused", s)]["est_mm"] for c in controllers for s in seeds)
        worst_deg = max(results[(c, pert, "fused", s)]["est_deg"] for c in controllers for s in seeds)
        ok = worst_mm < TARGET_MM and worst_deg < TARGET_DEG
        lines.append(
            f"- fused, {pert}: estimate error after 1 s at most {worst_mm:.2f} mm and {worst_deg:.3f}° "
            f"(target < {TARGET_MM:g} mm and {TARGET_DEG:g}°): {'holds' if ok else 'MISSED'}"
        )
    for c in controllers:
        for pert in ("V1", "V2"):
            for label in ("kinematics", "fused", "fused-pose"):
                parts = []
                for key in ("image_deviation_px", "camera_deviation_m"):
                    for sub in ("max", "mean"):
                        base = statistics.fmean(results[(c, pert, "integrate", s)][key][sub] for s in seeds)
                        new = statistics.fmean(results[(c, pert, label, s)][key][sub] for s in seeds)
                        parts.append(f"{'image' if key.startswith('image') else '3D'} {sub} ×{new / base:.2f}")
                lines.append(f"- {c}, {pert}, {label} against integrate: " + ", ".join(parts))
    return lines


def estimator_cost() -> dict[str, float]:
    """µs per :meth:`~cdprctl.servo.estimation.PoseEstimator.correct` + ``update`` of each estimator (V2 model,
    a platform moving at 2 cm/s and 2°/s, exact lengths, a tag measurement every period)."""
    from cdprctl.adapter import TagMeasurement, WinchState
    from cdprctl.geometry import kinematics, se3
    from cdprctl.servo import estimation
    from cdprctl.servo.model import controller_model

    cfg = config.build(perturbation="V2")
    model = controller_model(cfg.robot, cfg.task, cfg.perturbation, 0)
    cables = kinematics.CableGeometry(cfg.robot.geometry.exit_points_m, cfg.robot.geometry.anchor_points_m)
    pTc, bTo = se3.pose_to_matrix(cfg.robot.camera.hand_eye), se3.pose_to_matrix(cfg.task.tag_pose_base)
    twist, dt, n = np.array([0.02, 0.0, -0.01, 0.0, 0.035, 0.0]), cfg.task.dt_s, 200
    poses = [se3.pose_to_matrix(cfg.task.initial_platform_pose)]
    for _ in range(n):
        poses.append(poses[-1] @ se3.exp_map(twist, dt))
    winches = [WinchState(k * dt, cables.lengths(T), np.zeros(8)) for k, T in enumerate(poses)]
    tags = [
        TagMeasurement(k * dt, 0, se3.inverse(T @ pTc) @ bTo, np.zeros(2), np.zeros(2)) for k, T in enumerate(poses)
    ]
    out = {}
    for label, (kind, fused) in ESTIMATORS.items():
        task = cfg.task.model_copy(
            update={"estimator": kind, "estimation": EstimationSettings.model_validate({"fused": fused})}
        )
        best = math.inf
        for _ in range(5):
            est = estimation.build(task, model)
            t0 = time.perf_counter()
            for k in range(n):
                est.correct(k * dt, winches[k] if est.uses_winches else None, tags[k])
                est.update(twist, dt)
            best = min(best, time.perf_counter() - t0)
        out[label] = best / n * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-4", help="seeds, e.g. 0-4 or 0,3,7")
    ap.add_argument("--controller", action="append", help="classic, tracking (default both)")
    ap.add_argument("--out", type=Path, help="keep the run folders here (default: a temporary folder)")
    args = ap.parse_args()
    seeds = seeds_of(args.seeds)
    controllers = args.controller or ["classic", "tracking"]
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        perts: dict[str, str | Path] = {p: p for p in PERTURBATIONS}
        perts.update(pose_only_profiles(root))
        results = {}
        t0 = time.perf_counter()
        for c in controllers:
            for pert in PERTURBATIONS:
                for label in ESTIMATORS:
                    for s in seeds:
                        results[(c, pert, label, s)] = one_run(
                            c, perts[pert], label, s, root / f"{c}-{pert}-{label}-{s}"
                        )
        wall = time.perf_counter() - t0
    lines = []
    for c in controllers:
        lines += table(results, c, seeds)
    lines += targets(results, controllers, seeds)
    lines.append(
        "\nOne correct + update of the estimate, best of 5 × 200 periods (µs): "
        + ", ".join(f"{k} {v:.1f}" for k, v in estimator_cost().items())
    )
    lines.append(f"{len(results)} runs in {wall:.0f} s")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
