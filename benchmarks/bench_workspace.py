"""Speed of the workspace maps: SFW fast vs LP, and CSW pose × perturbation checks.

    python benchmarks/bench_workspace.py [--poses 2000] [--lp-poses 300] [--json FILE]

- SFW: poses per second of the polygon feasibility test (``sfw_feasible``)
  and of the tension slack (``sfw_slack``) against ``scipy.optimize.linprog``
  (HiGHS), one LP per pose, side by side with the ratio (target ≥ 50×).
- CSW: pose × perturbation checks per second (Π, its symmetric part's
  smallest eigenvalue, min over the perturbations) with fig5b's bounds, on 1
  thread and on every core (target ≥ 1e5 on 2 cores).
- Refinement: seconds of a CSW map (fig5b and fig5c bounds, 256 samples, a
  5×5×5 grid, the bounds' orientation sets) sampled only and with the worst
  cases refined, and their ratio.

Every figure is the best of three repetitions; other jobs on the machine slow it.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def best(fn, repeat: int = 3) -> float:
    """Best wall time of ``repeat`` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    """Run the benchmark and print (optionally write) the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--lp-poses", type=int, default=300)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from cdprctl import workspace as ws
    from cdprctl.geometry import kinematics
    from cdprctl.settings import profiles
    from cdprctl.workspace import pointsets, stability

    m = ws.RobotModel.from_profiles(profiles.load_robot("acrobot"), profiles.load_task("paper"))
    rng = np.random.default_rng(0)
    n = args.poses
    t = np.c_[rng.uniform(-0.45, 0.45, (n, 2)), rng.uniform(0.05, 1.05, n)]
    R = pointsets.axis_angle_batch(pointsets.fibonacci_sphere(n), np.radians(rng.uniform(0, 30, n)))
    A = kinematics.jacobians(m.exit_points, m.anchor_points, R, t)
    wg = ws.gravity_wrench(R, m.mass, m.com)
    k = args.lp_poses
    res = {"cpus": os.cpu_count()}
    res["sfw_fast_poses_s"] = n / best(lambda: ws.sfw_feasible(A, wg, m.tension_min, m.tension_max))
    res["sfw_slack_poses_s"] = n / best(lambda: ws.sfw_slack(A, wg, m.tension_min, m.tension_max))
    res["sfw_lp_poses_s"] = k / best(
        lambda: [ws.sfw_lp(A[i], wg[i], m.tension_min, m.tension_max) for i in range(k)], 1
    )
    res["sfw_slack_lp_poses_s"] = k / best(
        lambda: [ws.sfw_slack_lp(A[i], wg[i], m.tension_min, m.tension_max) for i in range(k)], 1
    )
    res["sfw_fast_vs_lp"] = res["sfw_fast_poses_s"] / res["sfw_lp_poses_s"]
    res["sfw_slack_vs_lp"] = res["sfw_slack_poses_s"] / res["sfw_slack_lp_poses_s"]

    b = ws.load_bounds("fig5b")
    d = ws.perturbations_for(b, 8, 256)
    sm = stability.StabilityModel(m.exit_points, m.anchor_points, m.pTc, m.L, criterion=b.criterion)
    checks = n * d.n
    res["csw_checks_s_1_thread"] = checks / best(lambda: sm.worst(R, t, d, workers=1))
    res["csw_checks_s_all_cores"] = checks / best(lambda: sm.worst(R, t, d))

    g = ws.parse_grid("-0.4:0.4:5,-0.4:0.4:5,0.1:0.9:5")
    for name in ("fig5b", "fig5c"):
        bb = ws.load_bounds(name)
        res[f"map_{name}_sampled_s"] = best(
            lambda bb=bb: ws.compute_map(m, g, bb.orientations, bb, "csw", refine=False), 1
        )
        res[f"map_{name}_refined_s"] = best(lambda bb=bb: ws.compute_map(m, g, bb.orientations, bb, "csw"), 1)
        res[f"map_{name}_refine_cost"] = res[f"map_{name}_refined_s"] / res[f"map_{name}_sampled_s"]

    print(f"machine: {os.cpu_count()} cores")
    print(
        f"SFW feasibility  fast {res['sfw_fast_poses_s']:10.0f} poses/s   LP {res['sfw_lp_poses_s']:8.0f} poses/s"
        f"   ratio {res['sfw_fast_vs_lp']:6.0f}x  (target >= 50x)"
    )
    print(
        f"SFW slack margin fast {res['sfw_slack_poses_s']:10.0f} poses/s   LP {res['sfw_slack_lp_poses_s']:8.0f} poses/s"
        f"   ratio {res['sfw_slack_vs_lp']:6.0f}x"
    )
    print(
        f"CSW checks/s     1 thread {res['csw_checks_s_1_thread']:.3g}   all cores {res['csw_checks_s_all_cores']:.3g}"
        f"   (target >= 1e5 on 2 cores)"
    )
    for name in ("fig5b", "fig5c"):
        print(
            f"CSW map {name} (125 positions)  sampled {res[f'map_{name}_sampled_s']:.2f} s   refined "
            f"{res[f'map_{name}_refined_s']:.2f} s   ({res[f'map_{name}_refine_cost']:.2f}x)"
        )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
