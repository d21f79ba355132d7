"""Does each controller damp a pushed platform's swing, or excite it? The dynamic plant (MuJoCo), paired runs.

For every controller and seed, the paper's task runs twice on the dynamic
plant: undisturbed, and with the platform struck at ``--at`` s by a horizontal
impulse (``faults: push``). The swing the camera sees is the distance (px)
between the true tag centres of the two runs at the same instant; the table
gives its peak and the time after the push when it last exceeded 1 px
(``settle``), and what oscillation is left a second after the push: the
largest distance of that difference from its own 0.5 s moving average, so
that a lasting change of the trajectory (the controller's correction) is not
counted as a swing. The free swing — the same push with the winches holding still —
from the undisturbed run's pose at the push time is the reference: a controller
that settles faster damps the swing, one that settles slower (or ends farther)
excites it.

    python benchmarks/swing_study.py [--seeds 0-4] [--impulse 0.15] [--at 3.0]

Needs the extra [mujoco]. Prints a Markdown table (and --json FILE writes the rows).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cdprctl.runlog.reader import read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl_adapters.sim.plant import SimPlant

CONTROLLERS = ("classic", "tracking", "smooth")


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def _cfg(controller: str, perturbation: str, seed: int, push: dict[str, Any] | None) -> config.RunConfig:
    cfg = config.build(controller=controller, perturbation=perturbation, seed=seed)
    return cfg.with_adapter_settings("sim", {"plant": "dynamic", "faults": [push] if push else []})


def _centres(outcome: experiment.RunOutcome) -> np.ndarray:
    return np.array(outcome.result.trace.tag_center_px)


def _oscillation(diff: np.ndarray, dt: float, after_s: float = 1.0) -> float:
    """What is left of a swing ``after_s`` after the push (px): the largest distance of the difference path
    from its own 0.5 s moving average (a drift of the trajectory is not a swing; an oscillation is)."""
    k = max(1, int(round(0.5 / dt)))
    if len(diff) <= int(round(after_s / dt)) + k:
        return math.nan
    kernel = np.ones(k) / k
    smooth = np.column_stack([np.convolve(diff[:, j], kernel, mode="same") for j in range(diff.shape[1])])
    resid = np.linalg.norm(diff - smooth, axis=1)
    return float(resid[int(round(after_s / dt)) : len(diff) - k // 2].max())


def _swing(base: np.ndarray, pushed: np.ndarray, k0: int, dt: float) -> tuple[float, float, float]:
    """From period ``k0`` on: the peak distance (px) between the two runs' tag centres, when it last passed
    1 px, and the oscillation left a second after the push (:func:`_oscillation`)."""
    n = min(len(base), len(pushed))
    diff = pushed[k0:n] - base[k0:n]
    d = np.linalg.norm(diff, axis=1)
    if d.size == 0:
        return math.nan, math.nan, math.nan
    above = np.nonzero(d > 1.0)[0]
    return float(d.max()), (float(above[-1] + 1) * dt if above.size else 0.0), _oscillation(diff, dt)


def _true_pose_at(log: Path, t: float) -> np.ndarray:
    """The true platform pose the run logged at time ``t`` (the nearest ``/sim/truth``)."""
    truth = min(read_messages(log)["/sim/truth"], key=lambda m: abs(m["t"] - t))
    p, q = truth["platform_pose"]["position"], truth["platform_pose"]["orientation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    T[:3, 3] = [p["x"], p["y"], p["z"]]
    return T


def free_swing(impulse: float, bTp: np.ndarray, seconds: float = 6.0) -> tuple[float, float, float]:
    """The swing with the winches holding still from rest at ``bTp``: peak (px) and settle time (s) of the
    camera-seen tag centre."""
    cfg = _cfg("tracking", "none", 0, {"kind": "push", "at_s": 0.0, "impulse_n_s": [impulse, 0.0, 0.0]})
    plant = SimPlant(cfg, cfg.adapter_config())  # type: ignore[arg-type]
    plant.place(bTp)
    rest = np.array(plant.view().center)
    dt = cfg.task.dt_s
    d = []
    for k in range(1, int(round(seconds / dt)) + 1):
        plant.advance_to(k * dt)
        d.append(np.array(plant.view().center) - rest)
    diff = np.array(d)
    arr = np.linalg.norm(diff, axis=1)
    above = np.nonzero(arr > 1.0)[0]
    return float(arr.max()), (float(above[-1] + 1) * dt if above.size else 0.0), _oscillation(diff, dt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4", help="seeds, e.g. 0-4 or 0,3,7")
    ap.add_argument("--perturbation", default="none")
    ap.add_argument("--impulse", type=float, default=0.15, help="N·s along the base's x (0.15: 0.1 m/s on 1.5 kg)")
    ap.add_argument("--at", type=float, default=3.0, help="push time, s")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    push = {"kind": "push", "at_s": args.at, "impulse_n_s": [args.impulse, 0.0, 0.0]}
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for controller in CONTROLLERS:
            peaks, settles, swings, statuses, free = [], [], [], [], []
            for seed in _seeds(args.seeds):
                out = Path(tmp) / f"{controller}-{seed}"
                base = experiment.run_experiment(_cfg(controller, args.perturbation, seed, None), out / "base")
                pushed = experiment.run_experiment(_cfg(controller, args.perturbation, seed, push), out / "push")
                dt = base.metrics["duration_s"] / max(1, base.metrics["iterations"])
                k0 = int(round(args.at / dt))
                peak, settle, swing = _swing(_centres(base), _centres(pushed), k0, dt)
                peaks.append(peak)
                settles.append(settle)
                swings.append(swing)
                statuses.append(pushed.metrics["status"])
                free.append(free_swing(args.impulse, _true_pose_at(base.log_path, args.at)))
            rows.append(
                {
                    "controller": f"{controller}, winches held after the push",
                    "peak_px": float(np.mean([f[0] for f in free])),
                    "settle_s": float(np.mean([f[1] for f in free])),
                    "swing_1s_px": float(np.mean([f[2] for f in free])),
                    "status": "-",
                }
            )
            rows.append(
                {
                    "controller": controller,
                    "peak_px": float(np.mean(peaks)),
                    "settle_s": float(np.mean(settles)),
                    "swing_1s_px": float(np.nanmean(swings)),
                    "status": ", ".join(f"{s} {statuses.count(s)}" for s in sorted(set(statuses))),
                }
            )
    print(f"push {args.impulse:g} N·s along x at {args.at:g} s, perturbation {args.perturbation}, seeds {args.seeds}\n")
    print("| controller | peak (px) | within 1 px after (s) | oscillation left 1 s after (px) | pushed runs |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['controller']} | {r['peak_px']:.1f} | {r['settle_s']:.2f} | {r['swing_1s_px']:.2f} | {r['status']} |"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
