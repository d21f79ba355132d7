"""One experiment end to end: backend, run folder, log, loop, metrics.

Run folder (README, "What a run is"): ``log.mcap``, ``metrics.json``, ``config.yaml``.
Everything that can be checked is checked before the folder is created, so
bad input leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import adapter
from ..durable import atomic_output
from ..outputs import check_folder_target, claim_folder
from ..runlog import RunLog, Sink
from ..settings.config import RunConfig
from ..shield import shielded
from .heap import frozen_heap
from .loop import LoopResult, StopRequest, close_backend, run_loop
from .metrics import run_metrics, tension_metrics
from .progress import Progress

DEFAULT_RUNS_DIR = Path("runs")


@dataclass
class RunOutcome:
    """What a finished run left: its folder, metrics and loop result."""

    out_dir: Path
    metrics: dict[str, Any]
    result: LoopResult

    @property
    def log_path(self) -> Path:
        """The run's MCAP log."""
        return self.out_dir / "log.mcap"


def default_run_name(cfg: RunConfig) -> str:
    """``YYYYmmdd-HHMMSS-<controller>-<perturbation>-s<seed>``, safe as a folder name."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return sanitize(f"{stamp}-{cfg.controller}-{cfg.perturbation.name}-s{cfg.seed}")


#: Longest folder name :func:`sanitize` makes (bytes; file systems allow 255).
MAX_NAME = 120


def sanitize(name: str) -> str:
    """A folder name with only letters, digits, ``.``, ``_`` and ``-``, at most :data:`MAX_NAME` long.

    A longer name (a swept value of 300 digits) keeps its start and ends in
    a hash of the whole, so distinct names stay distinct and the same name
    is made again on a resume.
    """
    import hashlib

    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "run"
    if len(safe) <= MAX_NAME:
        return safe
    return f"{safe[: MAX_NAME - 17]}-{hashlib.sha256(name.encode()).hexdigest()[:16]}"


def atomic_write(path: Path, data: str | bytes) -> None:
    """Write text (UTF-8) or bytes so that ``path`` is never seen half-written, not even after a power cut."""
    with atomic_output(path) as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)


#: Adapters that move nothing real (a simulation, emulated drives on a virtual bus): their logs are not synced.
EMULATED_ADAPTERS = frozenset({"sim", "hil"})


def log_is_durable(cfg: RunConfig) -> bool:
    """Whether the run's log is synced chunk by chunk: on real hardware (any adapter but ``sim`` and ``hil``),
    and on ``hil`` when its ``durable_log`` setting asks for it (to rehearse the hardware's disk path).

    ``fsync`` runs on the log's writer thread in a paced run (median 9.6 ms,
    worst 131 ms per flush on a loaded disk, ``benchmarks/bench_log_sync.py``);
    emulated runs do without it unless asked.
    """
    if cfg.adapter == "hil":
        return bool(getattr(cfg.adapter_config(), "durable_log", False))
    return cfg.adapter not in EMULATED_ADAPTERS


def start_time_fields(epoch_ns: int) -> dict[str, str]:
    """A log's start (its time 0) as Unix ns and UTC ISO 8601 text, when its clock is the wall clock; else nothing.

    A simulation's log counts from 0 (``epoch_ns = 0``, no start time), so
    that the same run writes the same bytes; hardware, realtime and
    ``--wall-clock`` runs record when they started (metrics.json, the
    ``cdprctl.run`` metadata of the log, ``start_time_unix_ns`` in
    config.yaml).
    """
    if not epoch_ns:
        return {}
    import datetime

    utc = datetime.datetime.fromtimestamp(epoch_ns / 1e9, tz=datetime.UTC)
    return {"start_time_unix_ns": str(epoch_ns), "start_time_utc": utc.isoformat(timespec="milliseconds")}


def start_time_json(epoch_ns: int) -> dict[str, Any]:
    """:func:`start_time_fields` for a JSON document (metrics.json): the Unix time as an integer."""
    fields: dict[str, Any] = start_time_fields(epoch_ns)
    if fields:
        fields["start_time_unix_ns"] = int(epoch_ns)
    return fields


def prepare_out_dir(cfg: RunConfig, out: Path | None, force: bool = False, vouched: Sequence[str] = ()) -> Path:
    """Choose the run folder and check it can be used, without creating it (``vouched``: :func:`check_out_dir`)."""
    if out is None:
        base = DEFAULT_RUNS_DIR / default_run_name(cfg)
        out, n = base, 1
        while out.exists():
            n += 1
            out = base.with_name(f"{base.name}-{n}")
    out = Path(out)
    check_out_dir(out, force, vouched)
    return out


def check_out_dir(out: Path, force: bool, vouched: Sequence[str] = ()) -> None:
    """Refuse a run folder that cannot be used: not a folder, not empty without ``force``, holding files
    cdprctl did not write, or one that cannot be made (:func:`cdprctl.outputs.check_folder_target`).

    ``vouched``: file names that count as cdprctl's even when its manifest does not list them as they are
    (a sweep resuming its own run folders, whose damaged files it replaces).
    """
    check_folder_target(out, force=force, what="run folder", names=RUN_FILES, vouched=vouched)


@contextlib.contextmanager
def open_run_folder(out_dir: Path, force: bool, vouched: Sequence[str] = ()) -> Iterator[None]:
    """Create and lock ``out_dir``, check it again under the lock and clear cdprctl's earlier files, for the block.

    The check is repeated under the lock because another writer may have
    been first since the caller chose the folder; the files written during
    the block are entered in the folder's manifest, and a folder the block
    created and left empty (a full disk) is removed (:func:`cdprctl.outputs.claim_folder`).
    """
    with claim_folder(out_dir, force=force, what="run folder", names=RUN_FILES, vouched=vouched):
        yield


def _json_safe(value: Any) -> Any:
    """NaN and infinities become null: metrics.json must be strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


#: What a run writes in its folder, in writing order: metrics.json, the "finished" mark, last.
RUN_FILES: tuple[str, ...] = ("config.yaml", "log.mcap", "metrics.json")
#: A run's files and what its report and its recovery add beside them (figures ``fig*.png`` too).
STALE_FILES = (*RUN_FILES, "report.md", "log.recovered.mcap")


def run_experiment(
    cfg: RunConfig,
    out: Path | None = None,
    *,
    force: bool = False,
    on_step: Callable[[Progress], None] | None = None,
    stop: StopRequest | None = None,
    log_sinks: Sequence[Sink] = (),
    vouched: Sequence[str] = (),
) -> RunOutcome:
    """Run ``cfg`` and write its run folder; returns the outcome (raises KeyboardInterrupt after writing it).

    ``stop``, once set (the CLI's entry point sets it on SIGINT, SIGTERM and
    SIGHUP; a sweep's parent sets its workers'; a live view's stop service),
    ends the run with a safe stop: the folder is still written in full, then
    KeyboardInterrupt is raised. The run folder is locked while the run
    writes it. ``log_sinks`` receive every message of the run log as well as
    the file (a live view, :mod:`cdprctl.live`); ``vouched``: :func:`check_out_dir`.
    """
    out_dir = prepare_out_dir(cfg, out, force, vouched)
    stop = stop if stop is not None else StopRequest()
    # the folder is claimed first (a second run into it is refused before connecting; a folder the run
    # leaves empty is removed again), then the backend; leaving the block closes it (a no-op after the
    # loop's own safe stop)
    with open_run_folder(out_dir, force, vouched), frozen_heap(), adapter.create(cfg) as backend:
        epoch_ns = backend.clock.epoch_ns
        # a config read back from an earlier run (--config) holds that run's start: this one has its own
        cfg = cfg.model_copy(update={"start_time_unix_ns": epoch_ns or None})
        started = start_time_fields(epoch_ns)
        config_yaml = cfg.to_yaml()
        atomic_write(out_dir / "config.yaml", config_yaml)
        with contextlib.ExitStack() as finishing:
            with RunLog(
                out_dir / "log.mcap",
                config_yaml=config_yaml,
                epoch_ns=epoch_ns,
                flush_interval_s=0.5 if backend.clock.paced else None,
                durable=log_is_durable(cfg),
                tensions=backend.tensions,
                writer_thread=backend.clock.paced,
                metadata={
                    "controller": cfg.controller,
                    "perturbation": cfg.perturbation.name,
                    "seed": str(cfg.seed),
                    "adapter": cfg.adapter,
                    **started,
                },
            ) as log:
                for sink in log_sinks:
                    log.attach_sink(sink)
                backend.attach_log(log)
                try:
                    result = run_loop(cfg, backend, log, on_step=on_step, stop=stop)
                except BaseException:  # a signal before the loop's own stop began: the stop first, the log open
                    close_backend(backend, log, 0.0)
                    raise
                # the log's end and metrics.json complete whatever the next two signals (cdprctl.shield)
                finishing.enter_context(shielded())
            queue = log.queue_stats  # final once the log is closed
            metrics = run_metrics(
                status=result.status,
                stop_reason=result.stop_reason,
                controller=cfg.controller,
                perturbation=cfg.perturbation.name,
                seed=cfg.seed,
                adapter=cfg.adapter,
                iterations=result.iterations,
                duration_s=result.duration_s,
                final_error_norm=result.final_error_norm,
                tag_center_px=result.trace.tag_center_px,
                desired_center_px=result.desired_center_px,
                camera_position=result.trace.camera_position,
                goal_camera_position=result.goal_camera_position,
                metric_source=result.metric_source,
                extra={
                    "clipped_commands": result.clipped_commands,
                    **result.overruns,
                    **start_time_json(epoch_ns),
                    **tension_metrics(result.trace.tensions, result.trace.slack_m(), cfg.robot.cables.tension_min_n),
                    **({"log_queue": queue.as_dict()} if queue is not None else {}),
                },
            )
            metrics = _json_safe(metrics)
            atomic_write(out_dir / "metrics.json", json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    outcome = RunOutcome(out_dir, metrics, result)
    if result.interrupted or stop:
        raise KeyboardInterrupt
    return outcome
