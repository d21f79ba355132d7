"""Closed-loop runs per second per core: the batched engine (cdprctl.batch) against the per-run run loop.

    python benchmarks/bench_batch.py [--controller classic] [--per-run 24] [--batch 2048] [--repeat 3]
    python benchmarks/bench_batch.py --replay 100
    python benchmarks/bench_batch.py --plant elastic [--per-run 24] [--batch 512]
    python benchmarks/bench_batch.py --plant elastic --replay 30 [--pulley 0.03]


Both engines run the same kind of runs — from poses near the paper task's
initial pose, perturbations drawn from fig5b's D box, the default simulated
robot (lag, noise) — in this process on one core (BLAS threads pinned to 1
before numpy loads):

- per-run: :func:`cdprctl.runner.loop.run_loop` on the simulated backend with a
  log that drops every message (no MCAP, no serialisation): the controller,
  safety monitor, estimator and plant of ``cdprctl run``, one run after the other;
- batched: :func:`cdprctl.batch.simulate` on ``--batch`` runs at once, with the
  compiled kernels when numba is installed (``CDPRCTL_NUMBA=0``: the NumPy ones;
  the first line of the output says which).

With ``--replay N`` it checks agreement instead of speed: N random cells —
a pose within 5 cm and 30° of the task's start, a perturbation drawn from
fig5c's D box, the default noise, the controllers in turn — simulated as one
batch and each replayed alone by :func:`cdprctl.runner.experiment.run_experiment`
(what ``cdprctl run --config`` runs); it prints how many statuses and
iteration counts are identical and the largest relative difference of the
deviation metrics.

``--plant elastic`` runs both engines on the elastic plant (``adapters.sim.plant:
elastic``: the equilibrium on elastic cables at every step, the tension guard)
instead of the default kinematic one, for speed or for ``--replay``.

Runs/s = runs / wall time (best of ``--repeat``); the ratio is printed side
by side, with the target (≥ 50×), and the mean iterations per run of each set
so that the two workloads can be compared.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from cdprctl import adapter, workspace  # noqa: E402
from cdprctl.batch import RunSpec, run_config, simulate  # noqa: E402
from cdprctl.runner.loop import run_loop  # noqa: E402
from cdprctl.settings.config import build  # noqa: E402
from cdprctl.workspace import convergence  # noqa: E402

TARGET = 50.0


class NoLog:
    """A run log that drops everything: the per-run engine without logging."""

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: None


def specs(base: Any, n: int, seed0: int) -> list[RunSpec]:
    """``n`` runs from poses within 4 cm and 4° of the task's start, fig5b draws, seeds ``seed0…``."""
    rng = np.random.default_rng(seed0)
    b = workspace.load_bounds("fig5b")
    p0 = np.array(base.task.initial_platform_pose)
    return [
        convergence.run_spec(b, p0 + np.r_[rng.uniform(-0.04, 0.04, 3), rng.uniform(-4, 4, 3)], seed0 + j)
        for j in range(n)
    ]


def per_run(base: Any, runs: list[RunSpec]) -> tuple[float, float]:
    """Wall time and mean iterations of the runs one after the other through the run loop."""
    t0 = time.perf_counter()
    iters = 0
    for spec in runs:
        cfg = run_config(base, spec)
        with adapter.create(cfg) as backend:
            iters += run_loop(cfg, backend, NoLog()).iterations  # type: ignore[arg-type]
    return time.perf_counter() - t0, iters / len(runs)


def batched(base: Any, runs: list[RunSpec]) -> tuple[float, float]:
    """Wall time and mean iterations of the runs as one batch."""
    t0 = time.perf_counter()
    r = simulate(base, runs)
    return time.perf_counter() - t0, float(r.iterations.mean())


def sim_base(controller: str, plant: str, pulley: float = 0.0) -> Any:
    """The paper task's run config of ``controller`` on the ``plant`` simulated plant (exit pulleys of radius
    ``pulley`` m: the elastic plant only)."""
    base = build(controller=controller)
    if pulley > 0.0:
        geometry = base.robot.geometry.model_copy(update={"pulley_radius_m": pulley})
        base = base.model_copy(update={"robot": base.robot.model_copy(update={"geometry": geometry})})
    return base if plant == "kinematic" else base.with_adapter_settings("sim", {"plant": plant})


def replay(n: int, plant: str = "kinematic", pulley: float = 0.0) -> None:
    """Batch N random cells, replay each through the run loop, print the agreement."""
    import tempfile
    from pathlib import Path

    from cdprctl.batch import ABORTS, STATUSES
    from cdprctl.runner.experiment import run_experiment

    rng = np.random.default_rng(2026)
    b = workspace.load_bounds("fig5c")
    names = ("classic", "tracking", "smooth")
    same_status = same_iter = 0
    outcomes: dict[str, int] = {}
    worst = 0.0
    for name in names:
        base = sim_base(name, plant, pulley)
        p0 = np.array(base.task.initial_platform_pose)
        k = len(range(names.index(name), n, len(names)))
        cells = [
            convergence.run_spec(b, p0 + np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-30, 30, 3)], 5000 + j)
            for j in range(k)
        ]
        res = simulate(base, cells)
        for st, ab in zip(res.status.tolist(), res.abort.tolist()):
            key = STATUSES[st] + (f" ({ABORTS[ab]})" if ab else "")
            outcomes[key] = outcomes.get(key, 0) + 1
        with tempfile.TemporaryDirectory() as d:
            for i, spec in enumerate(cells):
                m = run_experiment(run_config(base, spec), Path(d) / f"r{i}").metrics
                same_status += m["status"] == STATUSES[res.status[i]]
                same_iter += m["iterations"] == res.iterations[i]
                for key, got in (
                    ("image_deviation_px", res.image_deviation_px),
                    ("camera_deviation_m", res.camera_deviation_m),
                ):
                    ref = m[key]["max"]
                    if ref is not None and np.isfinite(ref) and ref > 0:
                        worst = max(worst, abs(got[i] - ref) / ref)
                if m["status"] != STATUSES[res.status[i]] or m["iterations"] != res.iterations[i]:
                    print(
                        f"  differs: {name} seed {spec.seed}: run {m['status']} {m['iterations']}, "
                        f"batch {STATUSES[res.status[i]]} {res.iterations[i]}"
                    )
        print(f"  {name}: {k} cells, statuses so far {same_status}, iterations so far {same_iter}")
    print(
        f"replay of {n} random cells ({plant} plant{f', {pulley:g} m pulleys' if pulley else ''}, fig5c draws, "
        "default noise): "
        f"statuses identical {same_status}/{n}, "
        f"iterations identical {same_iter}/{n}, largest relative deviation difference {worst:.2g}"
    )
    print("  outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))


def main() -> None:
    """Measure both engines and print runs/s and their ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="classic")
    ap.add_argument("--per-run", type=int, default=24, help="runs through the per-run loop")
    ap.add_argument("--batch", type=int, default=2048, help="runs in the batch")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--replay", type=int, default=0, help="check N random cells against the run loop instead")
    ap.add_argument("--plant", choices=("kinematic", "elastic"), default="kinematic", help="the simulated plant")
    ap.add_argument("--pulley", type=float, default=0.0, help="exit pulleys' radius (m), elastic plant only")
    args = ap.parse_args()
    if args.replay:
        replay(args.replay, args.plant, args.pulley)
        return
    base = sim_base(args.controller, args.plant, args.pulley)
    small, large = specs(base, args.per_run, 0), specs(base, args.batch, 0)
    a = min((per_run(base, small) for _ in range(args.repeat)), key=lambda r: r[0])
    b = min((batched(base, large) for _ in range(args.repeat)), key=lambda r: r[0])
    c = min((batched(base, small) for _ in range(args.repeat)), key=lambda r: r[0])
    rate_a, rate_b, rate_c = args.per_run / a[0], args.batch / b[0], args.per_run / c[0]
    from cdprctl.batch import jit

    kernels = f"compiled kernels (numba {jit.numba.__version__})" if jit.ENABLED else "NumPy kernels"
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"numpy {np.__version__}; one core; batched engine: {kernels}"
    )
    print(
        f"controller {args.controller}, fig5b draws near the paper's start, default sim (lag, noise), "
        f"{args.plant} plant{f' ({args.pulley:g} m pulleys)' if args.pulley else ''}; "
        f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}"
    )
    print(f"  per-run loop, no logging   {args.per_run:6d} runs  {rate_a:9.1f} runs/s  ({a[1]:.0f} iterations/run)")
    print(f"  batched, same runs         {args.per_run:6d} runs  {rate_c:9.1f} runs/s  ({c[1]:.0f} iterations/run)")
    print(f"  batched                    {args.batch:6d} runs  {rate_b:9.1f} runs/s  ({b[1]:.0f} iterations/run)")
    ratio = rate_b / rate_a
    target = (
        f"   (target >= {TARGET:g} x: {'met' if ratio >= TARGET else 'NOT met'})" if args.plant == "kinematic" else ""
    )
    print(f"  ratio batched / per-run    {ratio:9.1f} x{target}")


if __name__ == "__main__":
    main()
