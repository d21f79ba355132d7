"""What this machine's timer gives a periodic loop that does nothing: the floor under every paced figure.

    python benchmarks/bench_timer.py [--cycles 1000] [--hz 20] [--json FILE]

A loop sleeps to each boundary k·Δt on the monotonic clock exactly as
:class:`cdprctl.adapter.WallClock` does (``time.sleep`` of the time left),
stamps its wake-up and goes to the next; nothing else runs in it. It prints
the wake-up lateness and the period jitter (|period − Δt| between
consecutive wake-ups), p50, p99 and max, in ms, with the load average.

A paced hil run (``bench_hil.py``) cannot wake more punctually than this
loop: when this loop's worst lateness already exceeds a target, the target
is out of reach on this machine whatever the run does (a real-time kernel,
isolated cores or ``SCHED_FIFO`` move the floor; ``--fifo PRIORITY`` runs
this loop under it, where allowed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def measure(cycles: int, dt: float) -> dict[str, float]:
    """Wake up at ``cycles`` boundaries ``dt`` apart; the lateness and period jitter figures (ms)."""
    origin = time.monotonic()
    wakes = np.empty(cycles)
    for k in range(cycles):
        delay = origin + (k + 1) * dt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        wakes[k] = time.monotonic() - origin
    late = (wakes - dt * np.arange(1, cycles + 1)) * 1e3
    jitter = np.abs(np.diff(wakes) - dt) * 1e3
    return {
        "late_p50_ms": float(np.percentile(late, 50)),
        "late_p99_ms": float(np.percentile(late, 99)),
        "late_max_ms": float(late.max()),
        "jitter_p50_ms": float(np.percentile(jitter, 50)),
        "jitter_p99_ms": float(np.percentile(jitter, 99)),
        "jitter_max_ms": float(jitter.max()),
        "over_5ms": int((late > 5.0).sum()),
    }


def main() -> None:
    """Parse the options, run the loop, print (and optionally write) the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--hz", type=float, default=20.0)
    ap.add_argument("--fifo", type=int, default=None, metavar="PRIORITY", help="run under SCHED_FIFO")
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args()
    if args.fifo is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
    load = os.getloadavg()
    r = measure(args.cycles, 1.0 / args.hz)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"bare periodic loop, {args.cycles} wake-ups at {args.hz:g} Hz; load average {load[0]:.2f} before")
    print(
        f"  wake-up lateness p50 / p99 / max   {r['late_p50_ms']:.3f} / {r['late_p99_ms']:.3f} / {r['late_max_ms']:.3f} ms"
    )
    print(
        f"  period jitter    p50 / p99 / max   {r['jitter_p50_ms']:.3f} / {r['jitter_p99_ms']:.3f} / "
        f"{r['jitter_max_ms']:.3f} ms"
    )
    print(f"  wake-ups more than 5 ms late       {r['over_5ms']}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({**r, "load_average": load[0], "cycles": args.cycles, "hz": args.hz}, f, indent=1)


if __name__ == "__main__":
    main()
