"""The hil loop in real time: period jitter, missed cycles, CAN frames per cycle, bus load at 1 Mbit/s.

    python benchmarks/bench_hil.py [--cycles 1000] [--mode csv|pv] [--json FILE] [--fifo PRIORITY]
                                   [--durable] [--slow-fsync-ms MS]
    python benchmarks/bench_hil.py --live all [--cycles 600] [--rounds 2]
    python benchmarks/bench_hil.py --drive-process both [--rounds 2] [--durable]

Runs ``cdprctl run --adapter hil --realtime`` in-process at the task's
Δt = 50 ms (20 Hz) for ``--cycles`` control periods (the stop threshold is
set out of reach so the run lasts), with the whole CAN path in the loop:
eight emulated CiA 402 drives, the real winch backend, heartbeats, SYNC
and PDOs. ``--drive-process on`` (what ``auto``, the default, does in a
paced run) runs the drives in a process of their own on python-can's
``udp_multicast`` bus (``adapters.hil.drive_process``); ``off`` in the
benchmark's process on python-can's ``virtual`` bus, sharing its
interpreter with the loop; ``both`` measures the two side by side,
``--rounds`` times each in alternating order, and prints each one's figures
(medians over the rounds, and every round's). Measured at each control
step, right after its command went out:

- period jitter: |period − n·Δt| between consecutive steps (p50, p99, max;
  n = 1, more after a late period whose next boundaries the period driver
  skipped), stamped when the loop reports the period (after its log
  entries, before the log's tick);
- command jitter: the same for the instants the period's command went out
  on the bus (the SYNC the loop thread sent in csv, at the period's start;
  its last RPDO in pv), what the drives see;
- lateness: how far each step is behind its slot k·Δt; a step later than
  one Δt, and each boundary skipped, is a missed cycle (``late_periods``:
  the run's own count, metrics.json);
- bunched commands: command instants (SYNCs in csv) less than half a
  period apart, a late period's sent together with the next one's;
- command send time (csv): from the period's first RPDO to its SYNC having
  gone out, on the loop thread (what the bus costs the period's start);
- the loop thread's CPU time per period (``time.thread_time`` between the
  first and the last step, over the periods between);
- CAN frames per cycle (from the run's ``/can/frames``) and the bus load
  they would be at 1 Mbit/s (standard frames, worst-case bit stuffing).

``--durable`` turns the hil run's durable log on (``adapters.hil.durable_log``:
every flushed chunk ``fsync``-ed, as on the robot; the log's writer thread
does it), and ``--slow-fsync-ms MS`` makes every ``os.fsync`` of the
benchmark's process take MS ms longer (a sleep before the real one, which
like it lets the other threads run): a disk that syncs slowly. The run's
``log_queue`` figures (the writer queue's high-water mark and how long the
loop waited for room in it) are printed with the timing.

Other processes on the machine disturb the figures; the load average is
printed with them. ``--fifo PRIORITY`` runs the benchmark (all its threads
and the viewer process) under the real-time scheduler, as a control PC
would run the loop, so that other jobs on a shared machine stay out of the
figures.

With ``--live all`` the same measurement runs with the live view
(``cdprctl run --live``, :mod:`cdprctl.live`) in three variants, side by
side, ``--rounds`` times in rotating order: ``none`` (no server),
``client`` (the server and a viewer in another process that subscribes to
every topic and reads everything, as the Foxglove app does) and ``stalled``
(a viewer that subscribes to every topic with a 4 KiB receive buffer and
never reads). It prints each variant's figures (medians over the rounds)
and the ratios of their p99 period jitter to ``none``'s; the targets are a
ratio ≤ 1.2 with a reading viewer and no missed period with a stalled one.
``--live none|client|stalled`` runs one variant.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

LIVE_VARIANTS = ("none", "client", "stalled")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print (and optionally save) its figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--mode", choices=["csv", "pv"], default="csv")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--live",
        choices=[*LIVE_VARIANTS, "all"],
        default=None,
        help="measure with the live view: one variant, or all three side by side",
    )
    ap.add_argument(
        "--rounds", type=int, default=2, help="with --live all or --drive-process both: rounds of the variants"
    )
    ap.add_argument(
        "--drive-process",
        choices=["auto", "on", "off", "both"],
        default="auto",
        help="the emulated drives in their own process (on), in the benchmark's (off), or both side by side",
    )
    ap.add_argument(
        "--fifo",
        type=int,
        default=None,
        metavar="PRIORITY",
        help="run under SCHED_FIFO at this priority (Linux, root or CAP_SYS_NICE): the figures of a shared machine",
    )
    ap.add_argument(
        "--switch-interval",
        type=float,
        default=None,
        metavar="S",
        help="the interpreter's thread switch interval (sys.setswitchinterval; Python's default 0.005 s)",
    )
    ap.add_argument("--durable", action="store_true", help="fsync the run log chunk by chunk, as on the robot")
    ap.add_argument(
        "--slow-fsync-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="make every os.fsync of this process take MS ms longer (a slow disk)",
    )
    ap.add_argument("--viewer", nargs=2, metavar=("URL", "read|stall"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.slow_fsync_ms > 0:
        slow_fsync(args.slow_fsync_ms / 1000.0)
    if args.viewer:
        return _viewer(*args.viewer)
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    if args.fifo is not None:  # before any thread starts: every thread of the run (and the viewer) inherits it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
    if args.drive_process == "both":
        result = compare_drive_process(args.cycles, args.mode, args.rounds, durable=args.durable)
        result["slow_fsync_ms"] = args.slow_fsync_ms
    elif args.live != "all":
        result = measure(
            args.cycles, args.mode, args.live, durable=args.durable, drive_process=DRIVE_PROCESS[args.drive_process]
        )
        result["durable_log"] = args.durable
        result["slow_fsync_ms"] = args.slow_fsync_ms
        result["target"] = "p99 jitter <= 2 ms, no missed cycle"
        result["target_met"] = (
            "period_jitter_ms" in result and result["period_jitter_ms"]["p99"] <= 2.0 and result["missed_cycles"] == 0
        )
    else:
        result = compare_live(args.cycles, args.mode, args.rounds, durable=args.durable)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


def slow_fsync(delay_s: float) -> None:
    """Make every ``os.fsync`` of this process wait ``delay_s`` first (a slow disk; the sleep releases the GIL
    as a real fsync does)."""
    real = os.fsync

    def fsync(fd: int) -> None:
        time.sleep(delay_s)
        real(fd)

    os.fsync = fsync


#: ``--drive-process`` → ``adapters.hil.drive_process``
DRIVE_PROCESS: dict[str, bool | str] = {"auto": "auto", "on": True, "off": False}


def compare_drive_process(cycles: int, mode: str, rounds: int, durable: bool = False) -> dict:
    """The drives in the benchmark's process and in their own, ``rounds`` times each in alternating order."""
    variants = ("off", "on")
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    load0 = os.getloadavg()
    for r in range(rounds):
        for variant in variants if r % 2 == 0 else variants[::-1]:
            _progress(f"round {r + 1}/{rounds}: drive process {variant}")
            runs[variant].append(measure(cycles, mode, durable=durable, drive_process=DRIVE_PROCESS[variant]))
    load1 = os.getloadavg()

    def fig(res: dict, key: str, stat: str) -> float | None:
        return round(res[key][stat], 3) if key in res else None

    summary = {}
    for v in variants:
        done = [res for res in runs[v] if "period_jitter_ms" in res]
        summary[v] = {
            f"{key}_{stat}": {
                "median": float(np.median([res[key][stat] for res in done])) if done else float("nan"),
                "per_round": [fig(res, key, stat) for res in runs[v]],
            }
            for key in ("command_jitter_ms", "period_jitter_ms")
            for stat in ("p50", "p99", "max")
        }
        summary[v]["cycles_per_round"] = [res.get("cycles") for res in runs[v]]
        summary[v]["command_send_ms_per_round"] = [res.get("command_send_ms") for res in runs[v]]
        summary[v]["missed_cycles_per_round"] = [res.get("missed_cycles") for res in runs[v]]
        summary[v]["late_periods_per_round"] = [res.get("late_periods") for res in runs[v]]
        summary[v]["loop_thread_cpu_ms_per_period_per_round"] = [
            res.get("loop_thread_cpu_ms_per_period") for res in runs[v]
        ]
        summary[v]["load_average_per_round"] = [res.get("load_average_before_after") for res in runs[v]]
        summary[v]["ended_early"] = [
            f"round {i + 1}: {res['status']} ({res['stop_reason']})"
            for i, res in enumerate(runs[v])
            if res["status"] != "timeout"
        ]
    _progress("the drives' process: start and close, 5 times")
    start_close = process_start_cost()
    on = summary["on"]
    met = (
        on["command_jitter_ms_p99"]["median"] <= 1.5
        and on["command_jitter_ms_max"]["median"] <= 5.0
        and all(n == 0 for n in on["missed_cycles_per_round"])
        and not on["ended_early"]
    )
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "scheduler": _scheduler(),
        "mode": mode,
        "durable_log": durable,
        "cycles_per_run": cycles,
        "rounds": rounds,
        "drive_process": summary,
        "drive_process_start_close_s": start_close,
        "load_average_before_after": [round(load0[0], 2), round(load1[0], 2)],
        "target": "drives in their own process: SYNC-interval error p99 <= 1.5 ms, max <= 5 ms, no missed cycle",
        "target_met": met,
    }


def process_start_cost(n: int = 5) -> dict:
    """What the drives' process costs a backend (s, medians of ``n``): from its start until its eight drives
    are on the bus, and its close (told to, until it has ended)."""
    from cdprctl_adapters.canopen.config import HilConfig
    from cdprctl_adapters.canopen.drive_process import DriveProcess
    from cdprctl_adapters.canopen.multicast import fresh_group

    cfg = HilConfig()
    starts, closes = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        proc = DriveProcess(cfg, 0.05, [0.0] * len(cfg.drives), *fresh_group())
        t1 = time.perf_counter()
        proc.close()
        starts.append(t1 - t0)
        closes.append(time.perf_counter() - t1)
    return {
        "start_s": round(float(np.median(starts)), 3),
        "close_s": round(float(np.median(closes)), 3),
        "start_range_s": [round(min(starts), 3), round(max(starts), 3)],
        "load_average": round(os.getloadavg()[0], 2),
    }


def compare_live(cycles: int, mode: str, rounds: int, durable: bool = False) -> dict:
    """The three live variants, ``rounds`` times each in rotating order; medians and p99-jitter ratios."""
    runs: dict[str, list[dict]] = {v: [] for v in LIVE_VARIANTS}
    load0 = os.getloadavg()
    for r in range(rounds):
        order = LIVE_VARIANTS[r % 3 :] + LIVE_VARIANTS[: r % 3]
        for variant in order:
            _progress(f"round {r + 1}/{rounds}: live {variant}")
            runs[variant].append(measure(cycles, mode, variant, durable=durable))
    load1 = os.getloadavg()

    measured = {v: [res for res in runs[v] if "period_jitter_ms" in res] for v in LIVE_VARIANTS}

    def med(variant: str, *keys: str) -> float:
        vals = []
        for res in measured[variant]:
            v = res
            for k in keys:
                v = v[k]
            vals.append(v)
        return float(np.median(vals)) if vals else float("nan")

    summary = {}
    for v in LIVE_VARIANTS:
        summary[v] = {
            "period_jitter_ms_p50": med(v, "period_jitter_ms", "p50"),
            "period_jitter_ms_p99": med(v, "period_jitter_ms", "p99"),
            "period_jitter_ms_max": med(v, "period_jitter_ms", "max"),
            "command_jitter_ms_p99": med(v, "command_jitter_ms", "p99"),
            "lateness_ms_max": med(v, "lateness_ms", "max"),
            "missed_cycles_total": int(sum(res["missed_cycles"] for res in measured[v])),
            "cycles_total": int(sum(res["cycles"] for res in runs[v])),
            "p99_per_round": [
                round(res["period_jitter_ms"]["p99"], 3) if "period_jitter_ms" in res else None for res in runs[v]
            ],
            "ended_early": [
                f"round {i + 1}: {res['status']} ({res['stop_reason']})"
                for i, res in enumerate(runs[v])
                if res["status"] != "timeout"
            ],
            "live": [res.get("live") for res in runs[v]],
        }
    _progress("control-thread cost of the live sink: unpaced simulated runs with and without it")
    cost = live_cost_us()
    base = summary["none"]["period_jitter_ms_p99"]
    ratios = {v: round(summary[v]["period_jitter_ms_p99"] / base, 3) for v in ("client", "stalled")}
    per_round = {
        v: [
            round(a["period_jitter_ms"]["p99"] / b["period_jitter_ms"]["p99"], 3)
            if "period_jitter_ms" in a and "period_jitter_ms" in b
            else None
            for a, b in zip(runs[v], runs["none"], strict=True)
        ]
        for v in ("client", "stalled")
    }
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "scheduler": _scheduler(),
        "mode": mode,
        "cycles_per_run": cycles,
        "rounds": rounds,
        "variants": summary,
        "p99_jitter_ratio_to_none": ratios,
        "p99_jitter_ratio_per_round": per_round,
        "live_sink_cost_per_message": cost,
        "load_average_before_after": [round(load0[0], 2), round(load1[0], 2)],
        "target": "p99 jitter ratio client/none <= 1.2; no missed cycle with a stalled viewer",
        "target_met": ratios["client"] <= 1.2 and summary["stalled"]["missed_cycles_total"] == 0,
    }


def live_cost_us(n: int = 20000, repeat: int = 7) -> dict:
    """What the live sink costs the control thread per message (µs, best of ``repeat`` × ``n`` calls).

    ``add_message`` with a control-step payload (the bytes of one
    ``/cdpr/control`` message), on a channel with a subscriber (queued) and
    without (skipped); the publisher thread runs meanwhile and publishes into
    nothing, as with a server and no SDK cost. A step logs about 6 messages
    (``/cdpr/estimate``, ``/sim/truth``, ``/tf``, ``/cdpr/control``,
    ``/cdpr/winches`` and, on hil, one ``/can/frames`` holding the period's
    34 or so frames).
    """
    import timeit

    from cdprctl.live import LiveSink

    payload = json.dumps(
        {
            "t": 1.0,
            "s": [0.1] * 6,
            "s_star": [0.1] * 6,
            "error": [0.1] * 6,
            "gain": 0.4,
            "camera_velocity_cmd": [0.1] * 6,
            "cable_velocity_cmd": [0.1] * 8,
            "tag_center_px": [320.0, 240.0],
            "clipped": False,
            "holding": False,
        }
    ).encode()
    out = {}
    for name, subscribed in (("queued_us", True), ("unsubscribed_us", False)):
        sink = LiveSink(lambda *_: None, queue_size=n + 1)
        ch = sink.add_channel("/cdpr/control", "cdprctl.Control", b"{}")
        if subscribed:
            sink.subscribe(ch)
        add = sink.add_message

        def calls(add=add, ch=ch) -> None:  # noqa: ANN001
            for i in range(n):
                add(ch, i, payload, i, i)

        best = min(timeit.repeat(calls, number=1, repeat=repeat))
        sink.close()
        out[name] = round(best / n * 1e6, 3)
    return out


def measure(
    cycles: int, mode: str, live: str | None = None, durable: bool = False, drive_process: bool | str = "auto"
) -> dict:
    """One hil run of ``cycles`` periods in real time; ``live``: None/"none", "client" or "stalled";
    ``drive_process``: ``adapters.hil.drive_process``."""
    from cdprctl.runlog import read_messages
    from cdprctl.runner import experiment
    from cdprctl.runner.loop import StopRequest
    from cdprctl.runner.progress import Progress
    from cdprctl.settings import config
    from cdprctl_adapters.canopen.bus import frame_bits

    settings: dict[str, object] = {"mode": mode}
    if durable:
        settings["durable_log"] = True
    if drive_process != "auto":
        settings["drive_process"] = drive_process
    cfg = config.build(adapter="hil", realtime=True).with_adapter_settings("hil", settings)
    dt = cfg.task.dt_s
    cfg.task.stop.threshold = 1e-12  # never converges: the run lasts --cycles periods
    cfg.task.stop.timeout_s = (cycles - 0.5) * dt
    stamps: list[float] = []
    cpu: list[float] = []
    ks: list[int] = []  # the period index of each stamp: a late period makes the driver skip boundaries
    commands = _CommandInstants(mode)

    def on_step(p: Progress) -> None:
        stamps.append(time.perf_counter())
        ks.append(p.k)
        cpu.append(time.thread_time())  # the loop thread's CPU time
        if (p.k + 1) % PROGRESS_EVERY == 0:  # one short line per 5 s of run: negligible next to a 50 ms period
            _progress(f"cycle {p.k + 1}/{cycles}")

    server = viewer = None
    sinks = []
    if live in ("client", "stalled"):
        from cdprctl.live import LiveServer

        server = LiveServer("127.0.0.1:0", StopRequest())
        sinks = [server.sink]
        viewer = subprocess.Popen(
            [sys.executable, __file__, "--viewer", server.url, "read" if live == "client" else "stall"]
        )
    load0 = os.getloadavg()
    _progress(
        f"{cycles} control periods at {1 / dt:g} Hz in real time (about {cycles * dt:.0f} s), "
        f"mode {mode}, live {live or 'none'}"
    )
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = experiment.run_experiment(cfg, Path(tmp) / "run", on_step=on_step, log_sinks=sinks)
            if out.metrics["status"] == "timeout":
                _progress("run ended by its timeout, as intended (the stop threshold is out of reach); reading the log")
            else:
                _progress(f"run ended early: {out.metrics['status']} ({out.metrics['stop_reason']}); reading the log")
            msgs = read_messages(out.log_path)
    finally:
        commands.remove()
        live_stats = server.close() if server is not None else None
        if viewer is not None:
            viewer.terminate()
            viewer.wait(10)
    load1 = os.getloadavg()

    w = np.array(stamps)
    n = len(w)
    if n < 3:  # ended (a safety stop on a stalled machine) before there was anything to measure
        return {
            "live": live or "none",
            "cycles": n,
            "status": out.metrics["status"],
            "stop_reason": out.metrics["stop_reason"],
        }
    k = np.array(ks)
    steps = np.diff(k)  # 1, or more after a late period (the boundaries skipped)
    jitter_ms = np.abs(np.diff(w) - steps * dt) * 1e3
    # each period's command: the last command frame the loop sent before it reported the period
    cmd = np.array(commands.times)
    cmd_w = cmd[np.searchsorted(cmd, w, side="right") - 1]
    cmd_jitter_ms = np.abs(np.diff(cmd_w) - steps * dt) * 1e3
    late_ms = ((w - w[0]) - (k - k[0]) * dt) * 1e3
    missed = int(np.sum(late_ms > dt * 1e3) + np.sum(steps - 1))
    frames = [f for f in _frames(msgs) if 0.0 < f["t"] <= (n - 1) * dt + 1e-9]
    kinds = collections.Counter(_kind(f["id"]) for f in frames)
    span = (n - 1) * dt
    bits = sum(frame_bits(len(f["data"]) // 2) for f in frames)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}",
        "scheduler": _scheduler(),
        "mode": mode,
        "live": live or "none",
        "drive_process": drive_process,
        "cycles": n,
        "status": out.metrics["status"],
        "stop_reason": out.metrics["stop_reason"],
        "period_jitter_ms": {
            "p50": float(np.percentile(jitter_ms, 50)),
            "p90": float(np.percentile(jitter_ms, 90)),
            "p95": float(np.percentile(jitter_ms, 95)),
            "p99": float(np.percentile(jitter_ms, 99)),
            "max": float(jitter_ms.max()),
        },
        "command_jitter_ms": {
            "p50": float(np.percentile(cmd_jitter_ms, 50)),
            "p90": float(np.percentile(cmd_jitter_ms, 90)),
            "p95": float(np.percentile(cmd_jitter_ms, 95)),
            "p99": float(np.percentile(cmd_jitter_ms, 99)),
            "max": float(cmd_jitter_ms.max()),
        },
        "lateness_ms": {
            "p50": float(np.percentile(late_ms, 50)),
            "p99": float(np.percentile(late_ms, 99)),
            "max": float(late_ms.max()),
        },
        "missed_cycles": missed,
        # csv: the loop thread's time to put the period's RPDOs and SYNC on the bus
        "command_send_ms": {
            "p50": float(np.percentile(commands.send_s, 50)) * 1e3 if commands.send_s else None,
            "p99": float(np.percentile(commands.send_s, 99)) * 1e3 if commands.send_s else None,
        },
        # two command instants closer than half a period: a late period's SYNC sent with the next one's
        "bunched_commands": int(np.sum(np.diff(cmd[cmd <= w[-1]]) < 0.5 * dt)),
        "loop_thread_cpu_ms_per_period": round((cpu[-1] - cpu[0]) / (n - 1) * 1e3, 3),
        "late_periods": out.metrics.get("late_periods"),
        "frames_per_cycle": round(len(frames) / (n - 1), 2),
        "frames_per_cycle_by_kind": {k: round(v / (n - 1), 2) for k, v in sorted(kinds.items())},
        "bus_load_at_1Mbit_percent": round(100 * bits / span / 1e6, 2),
        "load_average_before_after": [round(load0[0], 2), round(load1[0], 2)],
        "log_queue": out.metrics.get("log_queue"),
    }
    if live_stats is not None:
        result["live"] = {
            "variant": live,
            "published": live_stats.published,
            "dropped": live_stats.dropped,
            "throttled": live_stats.throttled,
            "unsubscribed": live_stats.unsubscribed,
        }
    return result


class _CommandInstants:
    """Wall times (``perf_counter``) at which the loop thread sent a command frame: SYNC in csv, else an RPDO.

    Wraps ``LoggedNetwork.send_message`` for the benchmark's run; the frames
    the emulated drives send, and the stop's, are on other threads or after
    the last period.
    """

    def __init__(self, mode: str) -> None:
        import threading

        from cdprctl_adapters.canopen.bus import LoggedNetwork

        self.times: list[float] = []
        #: csv: how long the loop thread took from the period's first RPDO to its SYNC having gone out (s)
        self.send_s: list[float] = []
        self._cls, self._send = LoggedNetwork, LoggedNetwork.send_message
        loop_thread, send, times, send_s = threading.get_ident(), self._send, self.times, self.send_s
        is_command = (lambda i: i == 0x80) if mode == "csv" else (lambda i: 0x200 < i < 0x280)
        clock, ident = time.perf_counter, threading.get_ident
        first: list[float] = []

        def timed(net: LoggedNetwork, can_id: int, data: bytes, remote: bool = False) -> None:
            if ident() != loop_thread:
                send(net, can_id, data, remote)
                return
            if mode == "csv" and 0x200 < can_id < 0x280 and not first:
                first.append(clock())
            send(net, can_id, data, remote)
            if is_command(can_id):
                now = clock()
                times.append(now)
                if first:
                    send_s.append(now - first.pop())

        LoggedNetwork.send_message = timed  # type: ignore[method-assign]

    def remove(self) -> None:
        self._cls.send_message = self._send  # type: ignore[method-assign]


def _frames(msgs: dict) -> list[dict]:
    """The frames of a log's ``/can/frames``: one message per period holding them, or (older logs) one per frame."""
    return [f for m in msgs["/can/frames"] for f in (m["frames"] if "frames" in m else [m])]


def _viewer(url: str, how: str) -> int:
    """A viewer process: subscribe to every advertised topic, then read everything (``read``) or nothing (``stall``).

    Speaks the Foxglove WebSocket protocol directly (``websockets``); the
    server starts with the run's first message, so it retries until then.
    """
    import socket

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    host, port = url.removeprefix("ws://").rsplit(":", 1)
    deadline = time.monotonic() + 30
    while True:
        sock = socket.socket()
        if how == "stall":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            sock.connect((host, int(port)))
            break
        except ConnectionRefusedError:
            sock.close()
            if time.monotonic() > deadline:
                return 1
            time.sleep(0.05)
    try:
        _view(
            connect(
                url,
                sock=sock,
                subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                max_size=None,
                ping_interval=None,
            ),
            how,
        )
    except ConnectionClosed:  # the run ended and its server went away
        pass
    return 0


def _view(connection: object, how: str) -> None:
    with connection as ws:  # type: ignore[attr-defined]
        subscribed: set[int] = set()
        settled = time.monotonic() + 1.0  # a stalled viewer subscribes to what is advertised in its first second
        while True:
            if how == "stall" and time.monotonic() >= settled:
                time.sleep(3600)  # never read again (websockets stops reading at 16 queued frames); terminated
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    new = [c["id"] for c in msg["channels"] if c["id"] not in subscribed]
                    subscribed.update(new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in new]}))


PROGRESS_EVERY = 100  # control periods between progress lines


def _progress(text: str) -> None:
    """A progress line on standard error (the figures go to standard output)."""
    sys.stderr.write(f"bench_hil: {text}\n")
    sys.stderr.flush()


def _scheduler() -> str:
    """The scheduling policy the benchmark ran under (``--fifo``)."""
    if os.sched_getscheduler(0) == os.SCHED_FIFO:
        return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
    return "SCHED_OTHER"


def _kind(can_id: int) -> str:
    base = can_id & 0x780
    return {
        0x000: "NMT",
        0x080: "SYNC/EMCY",
        0x180: "TPDO1",
        0x200: "RPDO1",
        0x280: "TPDO2",
        0x580: "SDO rx",
        0x600: "SDO tx",
        0x700: "heartbeat",
    }.get(base, hex(base))


if __name__ == "__main__":
    sys.exit(main())
