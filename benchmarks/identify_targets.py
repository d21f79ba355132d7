"""Calibration targets in simulation, seeds 0–9 (README "Calibration", docs/identify.md).

For each seed: a believed ACROBOT off like V2 (hand-eye 0.05 m and 12.5°,
every exit and anchor point 5 mm in a random direction, drawn from the seed),
simulated as the shipped ACROBOT (``adapters.sim.truth: acrobot``) with
default noise and encoders that read the geometric lengths; one excitation
(``--poses`` poses, at most two minutes of robot time; ``--excite-by goto``,
the default: one goto move through them, with the encoder offsets set at the
home as ``hw set-lengths --pose initial`` sets them on the robot; ``servo``:
one tracking run per pose, the encoders without offsets); ``identify``; the
errors against the truth; then classic and tracking runs of the paper task
(perturbation none, the same seed) on the true robot with the believed and
with the identified profile, against the runs with the true profile.

    python benchmarks/identify_targets.py [--seeds 0-9] [--poses 24] [--excite-by goto|servo] [--out DIR]

Writes ``targets.json`` and ``targets.md`` in ``--out`` and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cdprctl.geometry import se3
from cdprctl.identify.believed import believed_robot, lengths_set_at
from cdprctl.identify.excite import run_excitation
from cdprctl.identify.logdata import load_log
from cdprctl.identify.output import identified_profile, truth_errors
from cdprctl.identify.solve import identify
from cdprctl.runner.experiment import run_experiment
from cdprctl.settings.config import RunConfig
from cdprctl.settings.profiles import load_perturbation, load_robot, load_task

GEOMETRIC = {"encoders": {"reads": "geometric", "offset_m": 0.0, "noise_m": 0.0}}


def deviations(robot, task, controller: str, seed: int, out: Path) -> dict:
    cfg = RunConfig(controller=controller, seed=seed, robot=robot, task=task, perturbation=load_perturbation("none"))
    m = run_experiment(cfg, out, force=True).metrics
    return {
        "status": m["status"],
        "image_max_px": m["image_deviation_px"]["max"],
        "image_mean_px": m["image_deviation_px"]["mean"],
        "camera_max_mm": m["camera_deviation_m"]["max"] * 1e3,
        "camera_mean_mm": m["camera_deviation_m"]["mean"] * 1e3,
        "duration_s": m["duration_s"],
    }


def one_seed(seed: int, poses: int, out: Path, by: str = "goto") -> dict:
    truth, task = load_robot("acrobot"), load_task("paper")
    bel = believed_robot(truth, "acrobot", load_perturbation("V2"), task, seed, sim_settings=GEOMETRIC)
    if by == "goto":  # an operator move needs lengths that fit the believed model: set at the home
        bel = lengths_set_at(bel, truth, se3.pose_to_matrix(task.initial_platform_pose))
    d = out / f"s{seed}"
    folders = run_excitation(bel, task, poses, d / "excite", by=by, seed=seed)
    robot_time = json.loads((d / "excite" / "excitation.json").read_text())["robot_time_s"]
    t0, c0 = time.perf_counter(), time.process_time()
    res = identify([load_log(f, bel) for f in folders], bel)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    row = {
        "seed": seed,
        "robot_time_s": robot_time,
        "samples": res.problem.N,
        "identify_wall_s": wall,
        "identify_cpu_s": cpu,
        **truth_errors(res, bel, truth),
        "weak_directions": int(np.sum(res.data_singular_values < 1.0)),
        "unseen_directions": int(np.sum(res.data_singular_values < 1e-6 * res.data_singular_values[0])),
    }
    ident = identified_profile(bel, res, [str(f) for f in folders], "benchmark")
    runs = {}
    for controller in ("classic", "tracking"):
        runs[controller] = {
            "none": deviations(truth, task, controller, seed, d / f"{controller}-true"),
            "believed": deviations(bel, task, controller, seed, d / f"{controller}-believed"),
            "identified": deviations(ident, task, controller, seed, d / f"{controller}-identified"),
        }
    row["runs"] = runs
    return row


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def tables(rows: list[dict]) -> str:
    lines = [
        "| seed | robot time | samples | exit RMS (mm) | anchor RMS (mm) | hand-eye (mm, deg) | unseen / weak "
        "directions | identify wall / CPU (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['robot_time_s']:.1f} s | {r['samples']} | {r['exit_rms_mm_after']:.3f} | "
            f"{r['anchor_rms_mm_after']:.3f} | {r['hand_eye_mm_after']:.3f}, {r['hand_eye_deg_after']:.4f} | "
            f"{r['unseen_directions']} / {r['weak_directions']} | {r['identify_wall_s']:.1f} / "
            f"{r['identify_cpu_s']:.1f} |"
        )
    worst = {
        k: max(r[k] for r in rows)
        for k in ("exit_rms_mm_after", "anchor_rms_mm_after", "hand_eye_mm_after", "hand_eye_deg_after")
    }
    lines.append(
        f"| worst | | | {worst['exit_rms_mm_after']:.3f} | {worst['anchor_rms_mm_after']:.3f} | "
        f"{worst['hand_eye_mm_after']:.3f}, {worst['hand_eye_deg_after']:.4f} | | |"
    )
    lines += [
        "",
        "| controller | model | image max / mean (px) | 3D max / mean (mm) | ratio to true model, "
        "image max / mean, 3D max / mean (worst seed) |",
        "|---|---|---|---|---|",
    ]
    for c in ("classic", "tracking"):
        for model in ("none", "believed", "identified"):
            vals = np.array(
                [
                    [
                        r["runs"][c][model][k]
                        for k in ("image_max_px", "image_mean_px", "camera_max_mm", "camera_mean_mm")
                    ]
                    for r in rows
                ]
            )
            base = np.array(
                [
                    [
                        r["runs"][c]["none"][k]
                        for k in ("image_max_px", "image_mean_px", "camera_max_mm", "camera_mean_mm")
                    ]
                    for r in rows
                ]
            )
            ratio = (vals / base).max(axis=0)
            name = {"none": "true (ACROBOT)", "believed": "believed (V2-like)", "identified": "identified"}[model]
            mean = vals.mean(axis=0)
            lines.append(
                f"| {c} | {name} | {mean[0]:.2f} / {mean[1]:.2f} | {mean[2]:.2f} / {mean[3]:.2f} | "
                + ("—" if model == "none" else " / ".join(f"{v:.2f}" for v in ratio))
                + " |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--poses", type=int, default=24)
    ap.add_argument("--excite-by", choices=("goto", "servo"), default="goto")
    ap.add_argument("--out", type=Path, default=Path("runs/identify-targets"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in _seeds(args.seeds):
        rows.append(one_seed(seed, args.poses, args.out, args.excite_by))
        r = rows[-1]
        print(
            f"seed {seed}: exit {r['exit_rms_mm_after']:.3f} mm, anchor {r['anchor_rms_mm_after']:.3f} mm, hand-eye "
            f"{r['hand_eye_mm_after']:.3f} mm {r['hand_eye_deg_after']:.4f} deg, "
            f"robot time {r['robot_time_s']:.1f} s, "
            f"identify {r['identify_wall_s']:.1f} s",
            flush=True,
        )
    (args.out / "targets.json").write_text(json.dumps(rows, indent=2) + "\n")
    text = tables(rows)
    (args.out / "targets.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
