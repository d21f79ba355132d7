"""Sweeps on a Dask cluster (``--scheduler tcp://HOST:PORT``): one task per run.

The task (:func:`run_remote`) runs the experiment into a scratch folder on the
worker (under the worker's local directory, so a dead worker's leftovers are
in Dask's temporary directory, not the system's) and returns the bytes of its
three files (``config.yaml``, ``log.mcap``, ``metrics.json``) with the
:class:`~cdprctl.sweep.execute.RunResult`; the client writes them into the
sweep folder (:func:`write_run_files`), so workers need no shared file system
and the run folders are byte-identical to a local sweep's with the same seeds.

Failures: a task that raises is retried ``retries`` times (Dask's
``retries=``); a worker that dies while running a task makes the scheduler run
it again elsewhere, up to ``distributed.scheduler.allowed-failures`` times
(Dask's default: 3). A run that still fails is recorded ``failed`` with the
reason and the others go on; running the sweep again on the same folder runs
only what is missing. Dask itself is imported only when an executor runs.
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..distributed import DEFAULT_RETRIES, import_distributed
from ..errors import InputError
from ..files import read_regular_bytes
from ..runner.experiment import RUN_FILES, STALE_FILES, atomic_write, open_run_folder, prepare_out_dir
from ..runner.loop import StopRequest
from .execute import POLL_S, Executor, Finish, RunRecord, RunResult, Started, error_text, execute_run

if TYPE_CHECKING:  # pragma: no cover - typing only
    from distributed import Client

    from ..settings.config import RunConfig


def _scratch_root() -> str | None:
    """The Dask worker's local directory when running in one, else None (the system's temp folder)."""
    try:
        from distributed import get_worker

        return get_worker().local_directory
    except (ImportError, ValueError):
        return None


def run_remote(cfg: RunConfig, name: str) -> tuple[RunResult, dict[str, bytes], str]:
    """Run one experiment on a worker: ``(result, files, where)``; never raises for a failing run.

    ``files`` maps each of :data:`~cdprctl.runner.experiment.RUN_FILES` that the run
    wrote to its bytes (a failed run may leave only some); ``where`` is
    ``host:pid`` of the worker process.
    """
    with tempfile.TemporaryDirectory(prefix="cdprctl-run-", dir=_scratch_root()) as tmp:
        run_dir = Path(tmp) / name
        result = execute_run(cfg, run_dir)
        files = {f: read_regular_bytes(run_dir / f) for f in RUN_FILES if (run_dir / f).is_file()}
    return result, files, f"{socket.gethostname()}:{os.getpid()}"


def write_run_files(run_dir: Path, files: dict[str, bytes]) -> None:
    """Write a run folder from a task's files, as :func:`cdprctl.runner.experiment.run_experiment` leaves it.

    The folder is locked while written; stale files of an earlier run are
    removed first; ``metrics.json`` is written last, so a folder interrupted
    here is not taken as finished.
    """
    with open_run_folder(run_dir, force=True, vouched=STALE_FILES):
        for name in RUN_FILES:
            if name in files:
                atomic_write(run_dir / name, files[name])


class DaskExecutor(Executor):
    """Runs a sweep's runs on a Dask cluster: ``run_sweep(plan, out, executor=DaskExecutor(client))``.

    One task per run (:func:`run_remote`), submitted with ``retries`` (for a
    task that raises; a lost worker is handled by the scheduler, see the
    module doc). At most ``max_in_flight`` tasks are on the cluster at once
    (default: all). ``where`` maps each run name to the ``host:pid`` that ran
    it, once it has come back. ``jobs`` is what the sweep reports (default:
    the cluster's threads).
    """

    def __init__(
        self,
        client: Client,
        *,
        retries: int = DEFAULT_RETRIES,
        max_in_flight: int | None = None,
        jobs: int | None = None,
    ):
        if retries < 0:
            raise InputError("must not be negative", field="retries")
        if max_in_flight is not None and max_in_flight < 1:
            raise InputError("must be at least 1", field="--jobs")
        self.client = client
        self.retries = retries
        self.max_in_flight = max_in_flight
        self.where: dict[str, str] = {}
        if jobs is None:
            from ..distributed import total_threads

            jobs = max_in_flight or total_threads(client)
        self.jobs = jobs

    def _run(self, todo: list[RunRecord], out_dir: Path, started: Started, finish: Finish, stop: StopRequest) -> None:
        distributed = import_distributed()
        from distributed.scheduler import KilledWorker

        # a run folder the client cannot write fails here, with the local sweep's message
        ready, refused = [], []
        for rec in todo:
            try:
                prepare_out_dir(rec.run.config, out_dir / rec.run.name, force=True, vouched=STALE_FILES)
                ready.append(rec)
            except InputError as exc:
                refused.append((rec, RunResult.failed(error_text(exc))))
        tag = uuid.uuid4().hex[:8]
        futures: dict[Any, RunRecord] = {}
        queue = list(reversed(ready))
        flow = distributed.as_completed()

        def submit() -> None:
            rec = queue.pop()
            fut = self.client.submit(
                run_remote,
                rec.run.config,
                rec.run.name,
                key=f"cdprctl-run-{rec.run.name}-{tag}",
                retries=self.retries,
                pure=False,
            )
            futures[fut] = rec
            flow.add(fut)

        def collect(fut: Any, rec: RunRecord) -> RunResult:
            res, files, where = fut.result()
            self.where[rec.run.name] = where
            write_run_files(out_dir / rec.run.name, files)
            return res

        try:
            for _ in range(min(len(queue), self.max_in_flight or len(queue))):
                submit()
            started()
            for rec, res in refused:
                finish(rec, res)
            while futures and not stop:
                if not flow.has_ready():
                    time.sleep(POLL_S)  # the stop request is looked at between results
                    continue
                for fut in flow.next_batch(block=False):
                    rec = futures.pop(fut)
                    try:
                        res = collect(fut, rec)
                    except KilledWorker as exc:
                        res = RunResult.failed(f"worker died while running it: {error_text(exc)}")
                    except Exception as exc:  # noqa: BLE001 - the task raised after its retries, or the write failed
                        res = RunResult.failed(error_text(exc))
                    fut.release()
                    finish(rec, res)
                    if queue and not stop:
                        submit()
        finally:
            # stopped or interrupted: runs already back still count; the rest stay pending and are cancelled
            for fut, rec in list(futures.items()):
                if fut.status == "finished":
                    try:
                        finish(rec, collect(fut, rec))
                    except Exception:  # noqa: BLE001 - left pending, run again on resume
                        pass
            if futures:
                self.client.cancel(list(futures))
