"""Speed of the control step, the simulated step and a whole run.

    python benchmarks/bench_run.py [--repeat 5] [--clock wall|cpu] [--json FILE]

Measures, on this machine, in one process:

- control step: features and interaction matrix, control law, Jacobian and
  cable velocities for one measurement, as the run loop calls them (what
  runs every 50 ms on hardware);
- simulated step: one full iteration of the run loop on the simulated robot,
  controller + plant + MCAP logging, from the difference of a 10-step and a
  1000-step run (so setup and teardown cancel out);
- side by side, as ratios: the same without per-step logging, and the MCAP
  message path with cdprctl's writer against ``mcap.writer.Writer``;
- one default run (``cdprctl run``'s defaults: tracking, no perturbation),
  wall time end to end;
- the elastic (and, with the extra [mujoco], the dynamic) plant beside the
  kinematic one (``adapters.sim.plant``), and the default run's wall time on
  each plant; for the elastic plant: one
  plant step alone (the platform model: ``A⁺ l̇`` against the equilibrium
  solve, the same cable velocities), and the simulated step of the run loop
  as above on each plant; the ratios are elastic over kinematic (the target:
  at most 2); and the simulated step on both without ``/scene`` (which only
  plants with tensions draw), so the drawing's cost per step is their difference.

Every figure is the best of ``--repeat`` repetitions; the short and long
runs of a step figure are interleaved, so a slow spell of the machine hits
both. ``--clock cpu`` reads every figure on the process's CPU time instead of
the wall clock: on a machine shared with other jobs the wall times of a run
vary with the load, its CPU time much less.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import shutil
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

#: the clock every figure is read on: wall time, or with ``--clock cpu`` this process's CPU time (the loop
#: runs on one thread), which leaves out the time other jobs on a shared machine take the cores
clock = time.perf_counter


def machine() -> str:
    """CPU model, cores and Python version, for quoting results."""
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def control_step_us(repeat: int) -> float:
    """µs for one controller evaluation on a realistic measurement."""
    from cdprctl.adapter import create
    from cdprctl.geometry import kinematics, se3
    from cdprctl.servo import controllers, features
    from cdprctl.servo.model import controller_model
    from cdprctl.settings import config

    cfg = config.build(controller="tracking", perturbation="V2", seed=1)
    be = create(cfg)
    meas = be.camera.measure()
    model = controller_model(cfg.robot, cfg.task, cfg.perturbation, cfg.seed)
    cables = kinematics.CableGeometry(model.exit_points, model.anchor_points)
    Ad = se3.twist_transform(model.pTc)
    cdTo = se3.pose_to_matrix(cfg.task.desired_tag_pose_camera)
    ctrl = controllers.build(cfg.controller, cfg.task, features.final_features(cfg.task.desired_center))
    s0, _ = features.servo_features(meas.cTo, cdTo, meas.center_xy)
    ctrl.start(s0)
    bTp = model.bTp_initial

    def step():
        s, L = features.servo_features(meas.cTo, cdTo, meas.center_xy)
        out = ctrl.step(1.0, s, L)
        return cables.jacobian(bTp).dot(Ad.dot(out.camera_velocity))

    n = 20000
    return min(timeit.repeat(step, number=n, repeat=repeat, timer=clock)) / n * 1e6


def _run(cfg, out: Path) -> tuple[int, float]:
    """One run: (iterations, wall s)."""
    from cdprctl.runner import experiment

    shutil.rmtree(out, ignore_errors=True)
    t0 = clock()
    o = experiment.run_experiment(cfg, out)
    return o.metrics["iterations"], clock() - t0


def plant_step_us(repeat: int) -> dict[str, float]:
    """µs per plant step of the simulated robot on each plant (one step per control period), best of ``repeat``.

    The cable velocities are the length changes of a rigid motion of the true platform (a constant body
    twist, 2 cm/s and 3°/s), the same for both plants; each repetition starts fresh plants at the task's
    initial pose and times the two in turn, so a slow spell of the machine hits both.
    """
    from cdprctl.geometry import se3
    from cdprctl.settings import config
    from cdprctl_adapters.sim.config import SimConfig
    from cdprctl_adapters.sim.plant import SimPlant

    cfg = config.build()
    n = 100
    dt = cfg.task.dt_s
    twist = np.array([0.012, -0.012, -0.01, 0.03, -0.02, 0.03])
    ref = SimPlant(cfg, SimConfig())
    poses = [ref.bTp.dot(se3.exp_map(twist, k * dt)) for k in range(n + 1)]
    commands = [(ref.cables.lengths(b) - ref.cables.lengths(a)) / dt for a, b in zip(poses, poses[1:])]
    best = {plant: np.inf for plant in PLANTS}
    for _ in range(repeat):
        for plant in best:
            sim = SimPlant(cfg, SimConfig(plant=plant))
            t0 = clock()
            for k, cmd in enumerate(commands):
                sim.cmd = cmd
                sim.advance_to((k + 1) * dt)
            best[plant] = min(best[plant], clock() - t0)
    return {plant: t / n * 1e6 for plant, t in best.items()}


def _plants() -> tuple[str, ...]:
    """The platform models this machine can run: the dynamic one needs the extra [mujoco]."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return ("kinematic", "elastic")
    return ("kinematic", "elastic", "dynamic")


PLANTS = _plants()


def plant_run_s(repeat: int, tmp: Path) -> dict[str, float]:
    """Wall time (s) of the default run (tracking, no perturbation) on each plant, interleaved."""
    from cdprctl.settings import config

    best = {plant: np.inf for plant in PLANTS}
    for _ in range(repeat):
        for plant in PLANTS:
            cfg = config.build()
            if plant != "kinematic":
                cfg = cfg.with_adapter_settings("sim", {"plant": plant})
            best[plant] = min(best[plant], _run(cfg, tmp / f"run-{plant}")[1])
    return best


def sim_step_us(
    repeat: int, tmp: Path, logging: bool = True, plants: tuple[str, ...] = ("kinematic",), scene: bool = True
) -> list[float]:
    """µs per run-loop iteration on the simulated robot, one figure per plant: a 10- against a 1000-step run.

    ``logging=False`` stubs out the per-step log messages; ``scene=False`` leaves ``/scene`` out of the log
    (the drawing of the plants with tensions); ``plants`` are the simulated robot's platform models, whose
    runs are interleaved (every run of a repetition, in turn) so a slow spell hits each.
    """
    from cdprctl.runlog import topics
    from cdprctl.settings import config
    from cdprctl_adapters.sim.scene import ScenePublisher

    saved: dict = {}
    if not logging:
        for cls in (topics.ControlTopic, topics.TruthTopic, topics.EstimateTopic, topics.TransformsTopic):
            saved[cls] = cls.__call__
            cls.__call__ = lambda self, *a, **k: None  # type: ignore[method-assign]
    attach = ScenePublisher.attach_log
    if not scene:
        ScenePublisher.attach_log = lambda self, log: None  # type: ignore[method-assign]
    try:
        cfgs = []
        for plant in plants:
            for horizon in (0.5, 50.0):
                cfg = config.build(controller="tracking", perturbation="V2", seed=1)
                if plant != "kinematic":
                    cfg = cfg.with_adapter_settings("sim", {"plant": plant})
                cfg.task.stop.timeout_s = horizon
                cfg.task.tracking.t_full_s = horizon
                cfgs.append(cfg)
        runs: list[list[tuple[int, float]]] = [[] for _ in cfgs]
        for _ in range(repeat):
            for i, cfg in enumerate(cfgs):
                runs[i].append(_run(cfg, tmp / "step"))
        best = [(r[0][0], min(x[1] for x in r)) for r in runs]
        return [(t2 - t1) / (n2 - n1) * 1e6 for (n1, t1), (n2, t2) in zip(best[::2], best[1::2])]
    finally:
        for cls, fn in saved.items():
            cls.__call__ = fn
        ScenePublisher.attach_log = attach  # type: ignore[method-assign]


def message_path_us(repeat: int) -> tuple[float, float]:
    """µs per message: cdprctl's McapWriter and mcap.writer.Writer on the same control payloads."""
    import orjson
    from mcap.writer import Writer

    from cdprctl.runlog.writer import McapWriter

    s = np.linspace(0.0, 1.0, 6)
    payload = orjson.dumps(
        {
            "t": 1.0,
            "s": s,
            "s_star": s,
            "error": s,
            "gain": 1.0,
            "camera_velocity_cmd": s,
            "cable_velocity_cmd": np.linspace(0, 1, 8),
            "tag_center_px": s[:2],
        },
        option=orjson.OPT_SERIALIZE_NUMPY,
    )
    n = 20000

    def ours():
        w = McapWriter(io.BytesIO())
        w.start()
        ch = w.register_channel("/a", "json", w.register_schema("a", "jsonschema", b"{}"))
        for i in range(n):
            w.add_message(ch, i, payload, i)
        w.finish()

    def library():
        w = Writer(io.BytesIO(), chunk_size=256 * 1024)
        w.start()
        ch = w.register_channel("/a", "json", w.register_schema("a", "jsonschema", b"{}"))
        for i in range(n):
            w.add_message(ch, i, payload, i)
        w.finish()

    a = min(timeit.repeat(ours, number=1, repeat=repeat, timer=clock)) / n * 1e6
    b = min(timeit.repeat(library, number=1, repeat=repeat, timer=clock)) / n * 1e6
    return a, b


def default_run_s(repeat: int, tmp: Path) -> tuple[float, int]:
    """Wall time of one default run (tracking, no perturbation) and its iterations."""
    from cdprctl.settings import config

    best = min((_run(config.build(), tmp / "default") for _ in range(repeat)), key=lambda r: r[1])
    return best[1], best[0]


def main() -> None:
    """Run every benchmark and print a table (and optionally write JSON)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    args = ap.parse_args()
    global clock
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ctrl = control_step_us(args.repeat)
        full, elastic, *dynamic = sim_step_us(args.repeat, tmp, plants=PLANTS)
        runs = plant_run_s(args.repeat, tmp)
        (nolog,) = sim_step_us(args.repeat, tmp, logging=False)
        kin_noscene, elastic_noscene = sim_step_us(args.repeat, tmp, plants=("kinematic", "elastic"), scene=False)
        ours, lib = message_path_us(args.repeat)
        run_s, iters = default_run_s(args.repeat, tmp)
        plant_steps = plant_step_us(10 * args.repeat)
        plant_kin, plant_el = plant_steps["kinematic"], plant_steps["elastic"]
    results = {
        "machine": machine(),
        "clock": args.clock,
        "load_average": os.getloadavg()[0],
        "control_step_us": ctrl,
        "sim_step_us": full,
        "sim_step_no_logging_us": nolog,
        "logging_share": (full - nolog) / full,
        "mcap_message_us_cdprctl": ours,
        "mcap_message_us_library": lib,
        "mcap_library_over_cdprctl": lib / ours,
        "default_run_s": run_s,
        "default_run_iterations": iters,
        "target_sim_step_us": 100.0,
        "sim_step_over_target": full / 100.0,
        "plant_step_us_kinematic": plant_kin,
        "plant_step_us_elastic": plant_el,
        "plant_step_elastic_over_kinematic": plant_el / plant_kin,
        "sim_step_us_elastic": elastic,
        "sim_step_elastic_over_kinematic": elastic / full,
        "sim_step_us_kinematic_no_scene": kin_noscene,
        "sim_step_us_elastic_no_scene": elastic_noscene,
        "scene_us_per_step": elastic - elastic_noscene,
        "run_s_by_plant": runs,
    }
    if dynamic:
        results |= {
            "plant_step_us_dynamic": plant_steps["dynamic"],
            "plant_step_dynamic_over_kinematic": plant_steps["dynamic"] / plant_kin,
            "sim_step_us_dynamic": dynamic[0],
            "sim_step_dynamic_over_kinematic": dynamic[0] / full,
            "run_dynamic_over_kinematic": runs["dynamic"] / runs["kinematic"],
        }
    print(f"machine: {results['machine']}; {args.clock} clock, load average {results['load_average']:.2f}")
    rows = [
        ("control step (controller only)", f"{ctrl:8.1f} µs"),
        ("simulated step (controller + plant + log)", f"{full:8.1f} µs   ({full / 100.0:.2f} × the 100 µs target)"),
        (
            "simulated step without per-step logging",
            f"{nolog:8.1f} µs   (logging = {100 * (full - nolog) / full:.0f} %)",
        ),
        ("MCAP message, cdprctl McapWriter", f"{ours:8.2f} µs"),
        ("MCAP message, mcap.writer.Writer", f"{lib:8.2f} µs   ({lib / ours:.1f} × cdprctl's)"),
        (f"default run, {iters} iterations, wall", f"{run_s * 1e3:8.1f} ms"),
        ("plant step, kinematic (A+ l')", f"{plant_kin:8.1f} µs"),
        ("plant step, elastic (equilibrium solve)", f"{plant_el:8.1f} µs   ({plant_el / plant_kin:.2f} × kinematic)"),
        ("simulated step on the elastic plant", f"{elastic:8.1f} µs   ({elastic / full:.2f} × kinematic)"),
        (
            "the same without /scene (and kinematic)",
            f"{elastic_noscene:8.1f} µs   ({elastic_noscene / kin_noscene:.2f} × {kin_noscene:.1f} µs; "
            f"/scene ≈ {elastic - elastic_noscene:.0f} µs per step)",
        ),
    ]
    if dynamic:
        pd = plant_steps["dynamic"]
        rows += [
            ("plant step, dynamic (MuJoCo at 1 kHz)", f"{pd:8.1f} µs   ({pd / plant_kin:.2f} × kinematic)"),
            ("simulated step on the dynamic plant", f"{dynamic[0]:8.1f} µs   ({dynamic[0] / full:.2f} × kinematic)"),
        ]
    k = runs["kinematic"]
    rows += [
        (f"default run on the {p} plant, wall", f"{s * 1e3:8.1f} ms   ({s / k:.2f} × kinematic)")
        for p, s in runs.items()
    ]
    for k, v in rows:
        print(f"  {k:44s} {v}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
