"""What syncing each flushed chunk of a hardware log costs: µs per flush with and without ``fsync``.

A hardware run logs at 20 Hz: per step one ``/cdpr/control``, one
``/cdpr/estimate``, one ``/tf`` and, with CANopen winches, the step's CAN
frames (8 RPDOs sent, 8 TPDOs received) on ``/can/frames``; the log closes
and flushes a chunk every 0.5 s of wall time, i.e. every 10 steps. This
replays that load unpaced into a file on the disk of ``--dir`` (default: a
temporary folder under the current directory, where ``runs/`` goes) and
times each ``RunLog.flush()``, plain (``durable=False``) and synced
(``durable=True``). Prints one table; ``--json FILE`` also writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

STEP_S = 0.05
STEPS_PER_FLUSH = 10
CAN_SCHEMA = {"title": "cdprctl.CanFrame", "type": "object"}


def flush_us(folder: Path, durable: bool, flushes: int) -> list[float]:
    """µs of each of ``flushes`` chunk flushes of a 20 Hz hardware-like log."""
    from cdprctl.runlog import RunLog

    s = np.linspace(0.0, 1.0, 6)
    T = np.eye(4)
    out = []
    path = folder / f"log-{'durable' if durable else 'plain'}.mcap"
    with RunLog(path, config_yaml="x: 1\n", flush_interval_s=None, durable=durable) as log:
        can = log.add_channel("/can/frames", "cdprctl.CanFrame", CAN_SCHEMA)
        step = 0
        for _ in range(flushes):
            for _ in range(STEPS_PER_FLUSH):
                t = step * STEP_S
                log.control(
                    t,
                    s=s,
                    s_star=s,
                    error=s,
                    gain=0.5,
                    camera_velocity_cmd=s,
                    cable_velocity_cmd=np.zeros(8),
                    tag_center_px=s[:2],
                )
                log.estimate(t, bTp=T)
                log.transforms(t, [("base", "platform_estimate", T)])
                for node in range(8):
                    can.publish(t, {"t": t, "id": 0x200 + node, "data": "0000000000000000", "dir": "tx"})
                    can.publish(t, {"t": t, "id": 0x180 + node, "data": "0000000000000000", "dir": "rx"})
                step += 1
            t0 = time.perf_counter()
            log.flush()
            out.append((time.perf_counter() - t0) * 1e6)
    return out


def main() -> None:
    """Time the flushes both ways and print a table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flushes", type=int, default=200, help="flushes per variant (0.5 s of log each)")
    ap.add_argument("--dir", type=Path, default=None, help="folder on the disk to measure (default: under .)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir or Path.cwd(), prefix=".bench-log-sync-") as d:
        plain = flush_us(Path(d), False, args.flushes)
        synced = flush_us(Path(d), True, args.flushes)
    res = {
        "flushes": args.flushes,
        "plain_median_us": statistics.median(plain),
        "durable_median_us": statistics.median(synced),
        "durable_p95_us": sorted(synced)[int(0.95 * len(synced))],
        "durable_max_us": max(synced),
    }
    res["fsync_cost_us"] = res["durable_median_us"] - res["plain_median_us"]
    res["fsync_share_of_step"] = res["fsync_cost_us"] / (STEP_S * 1e6)
    print(f"{args.flushes} flushes of {STEPS_PER_FLUSH} steps at 20 Hz, in {args.dir or Path.cwd()}")
    print(f"  flush, no fsync (median)          {res['plain_median_us']:9.1f} µs")
    print(f"  flush + fsync (median)            {res['durable_median_us']:9.1f} µs")
    print(f"  flush + fsync (95th pct, max)     {res['durable_p95_us']:9.1f} µs, {res['durable_max_us']:.1f} µs")
    print(
        f"  fsync per flush                   {res['fsync_cost_us']:9.1f} µs  "
        f"({100 * res['fsync_share_of_step']:.2f} % of the 50 ms step it falls in, once per 10 steps)"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
