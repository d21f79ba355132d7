"""The hil loop in real time: period jitter, missed cycles, CAN frames per cycle, bus load at 1 Mbit/s.

    python benchmarks/bench_hil.py [--cycles 1000] [--mode csv|pv] [--json FILE]

Runs ``cdprctl run --adapter hil --realtime`` in-process at the task's
Δt = 50 ms (20 Hz) for ``--cycles`` control periods (the stop threshold is
set out of reach so the run lasts), with the whole CAN path in the loop:
eight emulated CiA 402 drives on a python-can virtual bus, the real winch
backend, heartbeats, SYNC and PDOs. Measured at each control step, right
after its command went out:

- period jitter: |period − Δt| between consecutive steps (p50, p99, max);
- lateness: how far each step is behind its slot k·Δt; a step later than
  one Δt is a missed cycle;
- CAN frames per cycle (from the run's ``/can/frames``) and the bus load
  they would be at 1 Mbit/s (standard frames, worst-case bit stuffing).

Other processes on the machine disturb the figures; the load average is
printed with them.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print (and optionally save) its figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--mode", choices=["csv", "pv"], default="csv")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from cdprctl.runlog import read_messages
    from cdprctl.runner import experiment
    from cdprctl.runner.progress import Progress
    from cdprctl.settings import config
    from cdprctl_adapters.canopen.bus import frame_bits

    cfg = config.build(adapter="hil", realtime=True).with_adapter_settings("hil", {"mode": args.mode})
    dt = cfg.task.dt_s
    cfg.task.stop.threshold = 1e-12  # never converges: the run lasts --cycles periods
    cfg.task.stop.timeout_s = (args.cycles - 0.5) * dt
    stamps: list[float] = []

    def on_step(p: Progress) -> None:
        stamps.append(time.perf_counter())
        if (p.k + 1) % PROGRESS_EVERY == 0:  # one short line per 5 s of run: negligible next to a 50 ms period
            _progress(f"cycle {p.k + 1}/{args.cycles}")

    load0 = os.getloadavg()
    _progress(f"{args.cycles} control periods at {1 / dt:g} Hz in real time (about {args.cycles * dt:.0f} s), "
              f"mode {args.mode}")
    with tempfile.TemporaryDirectory() as tmp:
        out = experiment.run_experiment(cfg, Path(tmp) / "run", on_step=on_step)
        if out.metrics["status"] == "timeout":
            _progress("run ended by its timeout, as intended (the stop threshold is out of reach); reading the log")
        else:
            _progress(f"run ended early: {out.metrics['status']} ({out.metrics['stop_reason']}); reading the log")
        msgs = read_messages(out.log_path)
    load1 = os.getloadavg()

    w = np.array(stamps)
    n = len(w)
    jitter_ms = np.abs(np.diff(w) - dt) * 1e3
    late_ms = ((w - w[0]) - np.arange(n) * dt) * 1e3
    missed = int(np.sum(late_ms > dt * 1e3))
    frames = [f for f in msgs["/can/frames"] if 0.0 < f["t"] <= (n - 1) * dt + 1e-9]
    kinds = collections.Counter(_kind(f["id"]) for f in frames)
    span = (n - 1) * dt
    bits = sum(frame_bits(len(f["data"]) // 2) for f in frames)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                   f"Python {platform.python_version()}",
        "mode": args.mode,
        "cycles": n,
        "status": out.metrics["status"],
        "period_jitter_ms": {"p50": float(np.percentile(jitter_ms, 50)), "p99": float(np.percentile(jitter_ms, 99)),
                             "max": float(jitter_ms.max())},
        "lateness_ms": {"p50": float(np.percentile(late_ms, 50)), "p99": float(np.percentile(late_ms, 99)),
                        "max": float(late_ms.max())},
        "missed_cycles": missed,
        "frames_per_cycle": round(len(frames) / (n - 1), 2),
        "frames_per_cycle_by_kind": {k: round(v / (n - 1), 2) for k, v in sorted(kinds.items())},
        "bus_load_at_1Mbit_percent": round(100 * bits / span / 1e6, 2),
        "load_average_before_after": [round(load0[0], 2), round(load1[0], 2)],
        "target": "p99 jitter <= 2 ms, no missed cycle",
    }
    result["target_met"] = result["period_jitter_ms"]["p99"] <= 2.0 and missed == 0
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


PROGRESS_EVERY = 100  # control periods between progress lines


def _progress(text: str) -> None:
    """A progress line on standard error (the figures go to standard output)."""
    sys.stderr.write(f"bench_hil: {text}\n")
    sys.stderr.flush()


def _kind(can_id: int) -> str:
    base = can_id & 0x780
    return {0x000: "NMT", 0x080: "SYNC/EMCY", 0x180: "TPDO1", 0x200: "RPDO1", 0x280: "TPDO2", 0x580: "SDO rx",
            0x600: "SDO tx", 0x700: "heartbeat"}.get(base, hex(base))


if __name__ == "__main__":
    sys.exit(main())
