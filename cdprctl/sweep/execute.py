"""Executing a sweep plan: run results, the executor protocol, local worker processes, resume.

:func:`run_sweep` locks the sweep folder, skips the runs whose folders are
whole (:func:`cdprctl.runner.runcheck.check_run`), hands the others to an
:class:`Executor` (:class:`LocalExecutor` by default; a Dask cluster with
:class:`cdprctl.sweep.dask_executor.DaskExecutor`) and writes the tables.

Stopping: the caller passes a :class:`~cdprctl.runner.loop.StopRequest` (the CLI's
entry point sets it on SIGINT, SIGTERM and SIGHUP). Once it is set no run is
started, the runs in progress end with a safe stop at their next iteration,
the summary lists them ``pending`` and :func:`run_sweep` raises
KeyboardInterrupt. Worker processes install no signal handlers: they ignore
SIGINT (the terminal sends it to the whole process group; the parent decides),
take SIGTERM and SIGHUP with the default action (a worker killed so is one
failed run, the sweep goes on) and die with their parent.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import InputError
from ..outputs import check_creatable, folder_lock
from ..runner.experiment import STALE_FILES, atomic_write, run_experiment
from ..runner.loop import StopRequest
from ..runner.runcheck import check_run, was_interrupted
from ..settings.config import RunConfig
from ..shield import shielded
from .plan import PlannedRun, SweepPlan
from .status import FAILED, PENDING
from .tables import AGGREGATE, SUMMARY, write_tables

MANIFEST = "sweep.json"
#: Seconds the workers get to end their runs after a stop before they are killed.
STOP_GRACE_S = 30.0
#: How often (s) the parent looks at the stop request while waiting for results.
POLL_S = 0.1


@dataclass(frozen=True)
class RunResult:
    """What executing one run gave: its status, its metrics (None when it failed), CPU and wall time."""

    status: str  # converged | timeout | aborted | failed | pending (interrupted)
    metrics: dict[str, Any] | None = None
    error: str = ""
    cpu_s: float = math.nan
    wall_s: float = math.nan

    @classmethod
    def failed(cls, error: str) -> RunResult:
        """A run that did not give metrics, with why (one line)."""
        return cls(FAILED, None, " ".join(error.split()))


@dataclass
class RunRecord:
    """What became of one planned run: its latest :class:`RunResult` (pending until it is run)."""

    run: PlannedRun
    result: RunResult = RunResult(PENDING)
    skipped: bool = False  # finished in an earlier invocation (resumed)

    @property
    def status(self) -> str:
        """converged | timeout | aborted | failed | pending."""
        return self.result.status

    @property
    def metrics(self) -> dict[str, Any] | None:
        """The run's metrics; None when it failed or was interrupted (its folder is run again on resume)."""
        return None if self.result.status == PENDING else self.result.metrics

    @property
    def error(self) -> str:
        """Why it failed (one line), else ''."""
        return self.result.error

    @property
    def cpu_s(self) -> float:
        """CPU time of the worker process for this run."""
        return self.result.cpu_s

    @property
    def wall_s(self) -> float:
        """Wall time of the run in its worker."""
        return self.result.wall_s


@dataclass
class SweepResult:
    """A finished (or interrupted) sweep: one record per planned run, in plan order."""

    out_dir: Path
    plan: SweepPlan
    records: list[RunRecord]
    wall_s: float
    jobs: int

    @property
    def summary_path(self) -> Path:
        """The sweep's summary.csv."""
        return self.out_dir / SUMMARY

    @property
    def aggregate_path(self) -> Path:
        """The sweep's aggregate.csv."""
        return self.out_dir / AGGREGATE

    def count(self, status: str) -> int:
        """Number of runs with this status."""
        return sum(r.status == status for r in self.records)

    @property
    def skipped(self) -> int:
        """Runs found finished from an earlier invocation and not run again."""
        return sum(r.skipped for r in self.records)

    @property
    def executed(self) -> int:
        """Runs executed by this invocation (failed ones included)."""
        return sum(not r.skipped and r.status != PENDING for r in self.records)


def error_text(exc: BaseException) -> str:
    """A failure as one line (``Type: message``, whitespace collapsed), as summary.csv records it."""
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def execute_run(cfg: RunConfig, out_dir: Path, stop: StopRequest | None = None) -> RunResult:
    """Run one experiment into ``out_dir``; never raises for a failing run.

    A run ended by ``stop`` is ``pending``: its folder is whole but it is run
    again on resume. KeyboardInterrupt without a stop request is the
    caller's (a library user's Ctrl-C) and passes through.
    """
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        # the sweep answers for the run files of its own run folders (a damaged one is run again)
        outcome = run_experiment(cfg, Path(out_dir), force=True, stop=stop, vouched=STALE_FILES)
        res = RunResult(str(outcome.metrics["status"]), outcome.metrics)
    except KeyboardInterrupt:
        if not stop:
            raise
        res = RunResult(PENDING, None, f"interrupted by {stop.reason}")
    except Exception as exc:  # noqa: BLE001 - recorded in summary.csv, the sweep goes on
        res = RunResult.failed(error_text(exc))
    return RunResult(res.status, res.metrics, res.error, time.process_time() - c0, time.perf_counter() - w0)


Started = Callable[[], None]
Finish = Callable[[RunRecord, RunResult], None]


class Executor(ABC):
    """Runs a sweep's runs somewhere: ``run_sweep(plan, out, executor=...)``.

    :meth:`run` holds what every executor shares (nothing to do, the stop
    request, the ``started`` call); a backend implements :meth:`_run`.
    """

    #: The parallelism the sweep reports ("on N jobs").
    jobs: int = 1

    def run(
        self, todo: list[RunRecord], out_dir: Path, started: Started, finish: Finish, stop: StopRequest | None = None
    ) -> None:
        """Execute ``todo`` into ``out_dir``: ``started()`` once the workers are up, ``finish`` per run.

        Raises KeyboardInterrupt when ``stop`` ended the work early.
        """
        stop = stop if stop is not None else StopRequest()
        if not todo or stop:
            started()
        else:
            self._run(todo, out_dir, started, finish, stop)
        if stop:
            raise KeyboardInterrupt

    @abstractmethod
    def _run(self, todo: list[RunRecord], out_dir: Path, started: Started, finish: Finish, stop: StopRequest) -> None:
        """Execute the runs; return early (runs left pending) once ``stop`` is set."""


class SharedStop(StopRequest):
    """A stop request that lives in shared memory: set by the sweep's parent, polled by a worker's loop."""

    SIZE = 64

    def __init__(self, buf: Any) -> None:
        self._buf = buf

    @property
    def reason(self) -> str | None:
        """Why the parent asked to stop (a signal name), None until then."""
        raw = self._buf.value
        return raw.decode("utf-8", "replace") if raw else None

    @reason.setter
    def reason(self, value: str | None) -> None:
        self._buf.value = (value or "").encode("utf-8")[: self.SIZE - 1]


def _die_with_parent(parent_pid: int) -> None:
    """End this process when the parent does: PR_SET_PDEATHSIG on Linux, a watching thread elsewhere."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:  # PR_SET_PDEATHSIG
                if os.getppid() != parent_pid:  # the parent died before the call
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="cdprctl-parent-watch", daemon=True).start()


def _worker_main(conn: Connection, stop_buf: Any, parent_pid: int) -> None:
    """A sweep worker: run what the parent sends, one run at a time, until told to end."""
    _die_with_parent(parent_pid)
    # the dispositions, not handlers: the parent's (inherited by fork) are the CLI's, not the worker's
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
    stop = SharedStop(stop_buf)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        index, cfg, out_dir = job
        conn.send((index, execute_run(cfg, Path(out_dir), stop)))


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


@dataclass
class _Worker:
    proc: Any
    conn: Connection
    job: RunRecord | None = None
    index: int = -1


@dataclass
class LocalExecutor(Executor):
    """Runs on ``jobs`` local worker processes (one run at a time each); ``jobs=1`` in this process.

    Each worker has its own pipe, so a worker that dies (SIGTERM, SIGKILL, a
    crash) costs only the run it held: that run is recorded ``failed`` with
    how the worker died, and a new worker takes its place.
    """

    jobs: int = 1
    grace_s: float = STOP_GRACE_S
    _ctx: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.jobs < 1:
            raise InputError("must be at least 1", field="--jobs")
        # fork where there is one: workers inherit the imported library and start in milliseconds
        methods = multiprocessing.get_all_start_methods()
        self._ctx = multiprocessing.get_context("fork" if "fork" in methods else None)

    def _run(self, todo: list[RunRecord], out_dir: Path, started: Started, finish: Finish, stop: StopRequest) -> None:
        if self.jobs == 1 or len(todo) == 1:
            started()
            for rec in todo:
                if stop:
                    return
                finish(rec, execute_run(rec.run.config, out_dir / rec.run.name, stop))
            return
        self._pool(todo, out_dir, started, finish, stop)

    def _spawn(self, stop_buf: Any) -> _Worker:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_worker_main, args=(child, stop_buf, os.getpid()), daemon=True, name="cdprctl-sweep-worker"
        )
        proc.start()
        child.close()
        return _Worker(proc, parent)

    def _pool(self, todo: list[RunRecord], out_dir: Path, started: Started, finish: Finish, stop: StopRequest) -> None:
        stop_buf = self._ctx.Array("c", SharedStop.SIZE, lock=False)
        shared = SharedStop(stop_buf)
        queue = deque(enumerate(todo))
        # workers are forked before ``started`` (which may start the progress bar's thread)
        workers = [self._spawn(stop_buf) for _ in range(min(self.jobs, len(todo)))]

        def assign(w: _Worker) -> None:
            w.index, w.job = queue.popleft()
            w.conn.send((w.index, w.job.run.config, str(out_dir / w.job.run.name)))

        stop_at: float | None = None
        try:
            for w in workers:
                assign(w)
            started()
            while any(w.job is not None for w in workers):
                if stop and stop_at is None:
                    shared.reason = stop.reason  # the workers' runs end at their next iteration
                    queue.clear()
                    stop_at = time.monotonic() + self.grace_s
                if stop_at is not None and time.monotonic() > stop_at:
                    return  # the finally kills what is left; those runs stay pending
                busy = [w for w in workers if w.job is not None]
                wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=POLL_S)
                for i, w in enumerate(workers):
                    if w.job is None:
                        continue
                    rec = w.job
                    res: RunResult | None = None
                    if w.conn.poll():  # a result, or the end of the pipe of a worker that died
                        try:
                            _, res = w.conn.recv()
                        except (EOFError, OSError):
                            res = None
                    elif w.proc.is_alive():
                        continue
                    if res is None:
                        w.proc.join(timeout=5.0)
                        res = RunResult.failed(f"worker process died while running it ({_death(w.proc.exitcode)})")
                        w.conn.close()
                        w.job = None
                        if queue and not stop:
                            w = workers[i] = self._spawn(stop_buf)
                    w.job = None
                    finish(rec, res)
                    if queue and not stop:
                        assign(w)
        finally:
            for w in workers:
                try:
                    w.conn.send(None)
                except (OSError, ValueError):
                    pass
            deadline = time.monotonic() + 5.0
            for w in workers:
                w.proc.join(timeout=max(0.0, deadline - time.monotonic()) if w.job is None else 0.0)
                if w.proc.is_alive():
                    w.proc.kill()
                    w.proc.join()
                w.conn.close()


def finished_metrics(run_dir: Path, planned: RunConfig) -> dict[str, Any] | None:
    """The metrics of a run folder that already holds this exact run, whole, else None.

    Whole: :func:`cdprctl.runner.runcheck.check_run` finds nothing wrong (config.yaml
    the planned one, metrics.json of the right types and agreeing, log.mcap
    with its summary and every sample); a run cut short by a signal is not
    finished either.
    """
    check = check_run(run_dir, planned)
    if not check.ok or check.metrics is None or was_interrupted(check.metrics):
        return None
    return check.metrics


def _manifest(plan: SweepPlan) -> str:
    import json

    doc = {
        "cdprctl_version": __version__,
        "controllers": plan.controllers,
        "perturbations": plan.perturbations,
        "seeds": plan.seeds,
        "axes": {a.path: list(a.texts) for a in plan.axes},
        "runs": [r.name for r in plan.runs],
    }
    return json.dumps(doc, indent=2) + "\n"


def prepare_sweep_dir(out_dir: Path) -> None:
    """Check the sweep folder can be used: new, empty, or an earlier sweep's (then it is resumed)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", file=out_dir, field="--out")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / MANIFEST).is_file():
        raise InputError(f"folder is not empty and holds no sweep (no {MANIFEST})", file=out_dir, field="--out")
    check_creatable(out_dir / MANIFEST)  # a path that cannot be made: before any run


def default_jobs() -> int:
    """Worker processes by default and at most: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def run_sweep(
    plan: SweepPlan,
    out_dir: Path,
    *,
    jobs: int | None = None,
    on_start: Callable[[int, int], None] | None = None,
    on_result: Callable[[RunRecord], None] | None = None,
    executor: Executor | None = None,
    stop: StopRequest | None = None,
) -> SweepResult:
    """Execute ``plan`` into ``out_dir`` and write summary.csv and aggregate.csv.

    ``jobs`` local worker processes (default and at most: the cores; never
    more than the runs to do); ``jobs=1`` runs in this process. ``executor``,
    when given, runs them instead (``jobs`` is then ignored). The folder is
    locked for the duration: a second sweep into it is refused.
    ``on_start(total, to_run)`` is called once the finished runs are known,
    ``on_result`` after each run (resumed ones first). When ``stop`` is set
    (or on KeyboardInterrupt), the summary is written with the runs not done
    ``pending`` and KeyboardInterrupt is raised.
    """
    out_dir = Path(out_dir)
    if jobs is not None and jobs < 1:
        raise InputError("must be at least 1", field="--jobs")
    prepare_sweep_dir(out_dir)
    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    with folder_lock(out_dir, "sweep folder"):
        atomic_write(out_dir / MANIFEST, _manifest(plan))
        records = [RunRecord(r) for r in plan.runs]
        todo: list[RunRecord] = []
        for rec in records:
            done = finished_metrics(out_dir / rec.run.name, rec.run.config)
            if done is not None:
                rec.result, rec.skipped = RunResult(str(done["status"]), done), True
            else:
                todo.append(rec)
        if executor is None:
            executor = LocalExecutor(min(jobs or default_jobs(), default_jobs(), max(1, len(todo))))

        def started() -> None:
            if on_start is not None:
                on_start(len(records), len(todo))
            if on_result is not None:
                for rec in records:
                    if rec.skipped:
                        on_result(rec)

        def finish(rec: RunRecord, res: RunResult) -> None:
            rec.result = res
            if on_result is not None:
                on_result(rec)

        interrupted = False
        try:
            executor.run(todo, out_dir, started, finish, stop)
        except KeyboardInterrupt:
            interrupted = True
        result = SweepResult(out_dir, plan, records, time.perf_counter() - t0, executor.jobs)
        with shielded():  # the summary of what ran is written whatever the next two signals (cdprctl.shield)
            write_tables(result)
    if interrupted:
        raise KeyboardInterrupt
    return result
