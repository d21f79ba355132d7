"""Speed of ``identify``: a two-minute excitation, and ten paper-task logs (README "Calibration").

    python benchmarks/bench_identify.py [--out runs/bench-identify] [--poses 28] [--excite-by goto|servo]

Makes the logs first (simulation, a V2-like believed ACROBOT simulated as the
shipped one; the goto excitation with the encoder offsets set at the home,
one log of about two minutes), then times the calibration alone: loading the logs, the
solve and the analysis (wall and CPU time; the machine's other load shows in
the wall time). Targets: under 10 s for two minutes of robot time, under a
minute for ten logs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cdprctl.geometry import se3
from cdprctl.identify.believed import believed_robot, lengths_set_at
from cdprctl.identify.excite import run_excitation
from cdprctl.identify.logdata import load_log
from cdprctl.identify.solve import identify
from cdprctl.runner.experiment import run_experiment
from cdprctl.settings.config import RunConfig
from cdprctl.settings.profiles import load_perturbation, load_robot, load_task

GEOMETRIC = {"encoders": {"reads": "geometric", "offset_m": 0.0, "noise_m": 0.0}}


def timed(folders, bel) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    logs = [load_log(f, bel) for f in folders]
    t1 = time.perf_counter()
    res = identify(logs, bel)
    return {
        "logs": len(folders),
        "samples": res.problem.N,
        "load_s": t1 - t0,
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
        "evaluations": res.solver["nfev"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench-identify"))
    ap.add_argument("--poses", type=int, default=28, help="excitation poses (about 4 s of robot time each)")
    ap.add_argument("--excite-by", choices=("goto", "servo"), default="goto")
    args = ap.parse_args()
    truth, task = load_robot("acrobot"), load_task("paper")
    bel = believed_robot(truth, "acrobot", load_perturbation("V2"), task, 0, sim_settings=GEOMETRIC)
    if args.excite_by == "goto":
        bel = lengths_set_at(bel, truth, se3.pose_to_matrix(task.initial_platform_pose))
    folders = run_excitation(bel, task, args.poses, args.out / "excite", by=args.excite_by, seed=0)
    robot_time = json.loads((args.out / "excite" / "excitation.json").read_text())["robot_time_s"]
    ten = []
    for seed in range(5):
        for controller in ("classic", "tracking"):
            cfg = RunConfig(
                controller=controller, seed=seed, robot=bel, task=task, perturbation=load_perturbation("none")
            )
            ten.append(run_experiment(cfg, args.out / f"paper-{controller}-s{seed}", force=True).out_dir)
    a = {"robot_time_s": robot_time, **timed(folders, bel)}
    paper_time = sum(json.loads((f / "metrics.json").read_text())["duration_s"] for f in ten)
    b = {"robot_time_s": paper_time, **timed(ten, bel)}
    for label, r, target in (("excitation", a, 10.0), ("ten paper logs", b, 60.0)):
        print(
            f"{label:15s} {r['logs']:3d} logs, {r['robot_time_s']:6.1f} s of robot time, {r['samples']:5d} samples: "
            f"identify {r['wall_s']:.2f} s wall ({r['load_s']:.2f} s reading the logs), {r['cpu_s']:.2f} s CPU, "
            f"{r['evaluations']} evaluations; target < {target:g} s: {'met' if r['wall_s'] < target else 'MISSED'}"
        )
    (args.out / "bench.json").write_text(json.dumps({"excitation": a, "ten_logs": b}, indent=2) + "\n")


if __name__ == "__main__":
    main()
