"""Speed of the elastic static equilibrium (cdprctl.geometry.statics.solve) on ACROBOT.

    python benchmarks/bench_statics.py [--steps 400] [--repeat 5] [--ea 1e5] [--pulley-radius 0]

The platform follows the paper's initial-to-goal straight line in ``--steps`` periods; the free lengths
are those that give, at each pose of the line, the tensions an LP finds at the initial pose (so they
nearly but not exactly balance along the way, and cables may slacken). Each solve is warm-started from
the previous equilibrium, either as it is or extrapolated by the last step (``statics.extrapolated_start``).
Printed beside it, measured the same way on the same poses: one ``CableGeometry.jacobian_and_lengths``
plus one ``se3.exp_map`` (the geometry a kinematic plant step evaluates), and one step of the simulated
robot's kinematic plant (``SimPlant._step``: winch lag, ``A⁺ l̇``, the pose update), with the ratios. Each figure sums, over
batches of 10 calls, the best of ``--repeat`` repetitions of the batch.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from scipy.optimize import linprog

from cdprctl.geometry import kinematics, se3, statics
from cdprctl.settings import config, profiles
from cdprctl_adapters.sim.config import SimConfig
from cdprctl_adapters.sim.plant import SimPlant


def machine() -> str:
    """CPU model, cores and Python version, for quoting results."""
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def lp_tensions(cables: kinematics.CableGeometry, bTp: np.ndarray, weight: float) -> np.ndarray:
    """Least total tensions ≥ 1 N balancing the weight at ``bTp`` (com at the platform origin)."""
    W = kinematics.wrench_matrix(cables.jacobian(bTp))
    w_g = np.zeros(6)
    w_g[:3] = -weight * bTp[2, :3]  # gravity in the platform frame
    res = linprog(np.ones(cables.m), A_eq=W, b_eq=-w_g, bounds=[(1.0, None)] * cables.m, method="highs")
    if res.status != 0:
        raise SystemExit(f"no feasible tensions at the initial pose: {res.message}")
    return res.x


def main() -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--ea", type=float, default=1e5, help="cable axial stiffness EA (N)")
    ap.add_argument("--pulley-radius", type=float, default=0.0, help="exit pulleys' radius (m), 0: point exits")
    args = ap.parse_args()

    robot = profiles.load_robot("acrobot")
    task = profiles.load_task("paper")
    cables = kinematics.CableGeometry(np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m))
    mass, com = robot.platform.mass_kg, np.array(robot.platform.center_of_mass_m)
    T0 = se3.pose_to_matrix(task.initial_platform_pose)
    T1 = se3.pose_to_matrix(task.goal_platform_pose)
    twist = se3.log_map(se3.inverse(T0) @ T1)
    path = [T0 @ se3.exp_map(twist, k / args.steps) for k in range(args.steps + 1)]
    tau = lp_tensions(cables, T0, mass * statics.GRAVITY)
    pulley = {"pulley_radius": args.pulley_radius}
    free = [statics.cable_lengths(cables, T, **pulley) / (1.0 + tau / args.ea) for T in path]

    def calls(extrapolate: bool) -> list[tuple[np.ndarray, np.ndarray]]:
        """The (free lengths, warm start) of each solve along the line."""
        eq = statics.solve(cables, free[0], args.ea, mass, com, T0, **pulley)
        previous, out = eq.bTp, []
        for L in free[1:]:
            start = statics.extrapolated_start(previous, eq.bTp) if extrapolate else eq.bTp
            previous = eq.bTp
            out.append((L, start))
            eq = statics.solve(cables, L, args.ea, mass, com, out[-1][1], **pulley)
        return out

    v = np.full(cables.m, 0.01)
    xi = np.array([0.001, 0.002, -0.001, 0.01, 0.0, 0.02])

    def geometry(L: np.ndarray, T: np.ndarray) -> None:
        cables.jacobian_and_lengths(T)
        se3.exp_map(xi, 0.05)

    plant = SimPlant(config.build(), SimConfig())
    plant.cmd = v

    def kinematic_step(L: np.ndarray, T: np.ndarray) -> None:
        plant.bTp = T  # at the same poses as the solves
        plant._step(0.05)

    def solve(L: np.ndarray, T: np.ndarray) -> None:
        statics.solve(cables, L, args.ea, mass, com, T, **pulley)

    def per_call_us(fn: object, items: list[tuple[np.ndarray, np.ndarray]]) -> float:
        """µs per call: the best of ``--repeat`` for each batch of 10 calls, summed (a shared machine's
        preemptions hit single batches, not the minimum)."""
        total = 0.0
        for i in range(0, len(items), 10):
            batch = items[i : i + 10]
            best = np.inf
            for _ in range(args.repeat):
                t = time.perf_counter()
                for L, T in batch:
                    fn(L, T)  # type: ignore[operator]
                best = min(best, time.perf_counter() - t)
            total += best
        return total / len(items) * 1e6

    print(f"machine: {machine()}")
    exits = f"pulleys of {args.pulley_radius:g} m" if args.pulley_radius > 0 else "point exits"
    print(f"ACROBOT, EA = {args.ea:g} N, {exits}, {args.steps} periods along the paper's initial-to-goal line")
    for extrapolate in (False, True):
        items = calls(extrapolate)
        results = [statics.solve(cables, L, args.ea, mass, com, T, **pulley) for L, T in items]
        geometry_us = per_call_us(geometry, items)
        kinematic_us = per_call_us(kinematic_step, items)
        solve_us = per_call_us(solve, items)
        name = "extrapolated warm start" if extrapolate else "previous pose as warm start"
        print(
            f"  {name}: {np.mean([r.iterations for r in results]):.2f} Newton steps per call, "
            f"fewest taut {min(int(r.taut.sum()) for r in results)}"
        )
        print(f"    jacobian_and_lengths + exp_map {geometry_us:7.1f} µs")
        print(f"    kinematic plant step           {kinematic_us:7.1f} µs")
        print(
            f"    solve                          {solve_us:7.1f} µs = {solve_us / geometry_us:4.1f}× geometry, "
            f"{solve_us / kinematic_us:4.1f}× kinematic plant step"
        )


if __name__ == "__main__":
    main()
