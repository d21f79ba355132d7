"""Sweeps and workspace maps on a Dask cluster (``--scheduler tcp://HOST:PORT``).

Dask (the ``distributed`` package) is an optional extra, ``pip install
"cdprctl[dask]"``, imported only when a scheduler is asked for: nothing in
this module imports it at import time.

Sweeps — one task per run. The task (:func:`run_remote`) runs the experiment
into a temporary folder on the worker and returns the bytes of its three
files (``config.yaml``, ``log.mcap``, ``metrics.json``) with the metrics;
the client writes them into the sweep folder (:func:`write_run_files`), so
workers need no shared file system and the run folders are byte-identical to
a local sweep's with the same seeds. :class:`DaskRunner` plugs into
:func:`cdprctl.sweep.run_sweep` (``runner=``), which plans, resumes (finished
run folders are skipped) and writes ``summary.csv`` and ``aggregate.csv``
exactly as for a local sweep.

Failures — a task that raises is retried ``retries`` times (Dask's
``retries=``); a worker that dies while running a task makes the scheduler
run it again elsewhere, up to ``distributed.scheduler.allowed-failures``
times (Dask's default: 3). A run that still fails is recorded ``failed`` with
the reason and the others go on; running the sweep again on the same folder
runs only what is missing.

Workspace maps — :func:`block_evaluator` returns an evaluator for
:func:`cdprctl.workspace.compute_map` that splits the poses into blocks, one
task per block, and concatenates the blocks' results in order: the map is
identical to the local one (every pose is computed independently).
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from .errors import InputError
from .experiment import RUN_FILES, atomic_write, clear_run_folder, prepare_out_dir
from .sweep import FAILED, RunRecord, _execute, error_text

if TYPE_CHECKING:  # pragma: no cover - typing only
    from distributed import Client

    from .config import RunConfig
    from .workspace import BoundsProfile, PoseResults, RobotModel

#: The optional extra that brings Dask in.
EXTRA = 'pip install "cdprctl[dask]"'
#: Retries of a task that raises (Dask's ``retries=``) by default.
DEFAULT_RETRIES = 2
#: Poses per workspace-map task by default.
DEFAULT_BLOCK_POSES = 4096
#: Seconds to wait for the scheduler to answer before giving up.
CONNECT_TIMEOUT_S = 10.0
_SCHEMES = ("tcp://", "tls://")


def import_distributed() -> Any:
    """The ``distributed`` module; an InputError (exit 2) naming the extra when it is not installed."""
    try:
        import distributed
    except ImportError:
        raise InputError(f"Dask is not installed; install the optional extra: {EXTRA}", field="--scheduler") from None
    return distributed


def check_address(address: str) -> str:
    """A scheduler address ``tcp://HOST:PORT`` (or ``tls://``), checked; bad ones are InputErrors."""
    text = address.strip()
    scheme = next((s for s in _SCHEMES if text.startswith(s)), None)
    host, _, port = text[len(scheme):].rpartition(":") if scheme else ("", "", "")
    if scheme is None or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"expected tcp://HOST:PORT, got {address!r}", field="--scheduler")
    return text


def connect(address: str, timeout: float | None = None) -> Client:
    """A Dask client of the scheduler at ``address``; InputError when Dask or the scheduler is missing.

    ``timeout`` defaults to :data:`CONNECT_TIMEOUT_S`.
    """
    address = check_address(address)
    timeout = CONNECT_TIMEOUT_S if timeout is None else timeout
    distributed = import_distributed()
    try:
        return distributed.Client(address, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler at {address} ({type(exc).__name__}: {exc})",
                         field="--scheduler") from None


def total_threads(client: Client) -> int:
    """Worker threads of the cluster (at least 1): the parallelism a sweep reports."""
    info = client.scheduler_info()
    return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))


# ------------------------------------------------------------------- sweeps


def run_remote(cfg: RunConfig, name: str) -> tuple[tuple[str, dict[str, Any] | None, str, float, float],
                                                    dict[str, bytes], str]:
    """Run one experiment on a worker: ``(result, files, where)``; never raises for a failing run.

    ``result`` is :func:`cdprctl.sweep._execute`'s (status, metrics, error,
    cpu_s, wall_s); ``files`` maps each of :data:`RUN_FILES` that the run
    wrote to its bytes (a failed run may leave only some); ``where`` is
    ``host:pid`` of the worker process.
    """
    with tempfile.TemporaryDirectory(prefix="cdprctl-run-") as tmp:
        run_dir = Path(tmp) / name
        result = _execute(cfg, str(run_dir))
        files = {f: (run_dir / f).read_bytes() for f in RUN_FILES if (run_dir / f).is_file()}
    return result, files, f"{socket.gethostname()}:{os.getpid()}"


def write_run_files(run_dir: Path, files: dict[str, bytes]) -> None:
    """Write a run folder from a task's files, as :func:`cdprctl.experiment.run_experiment` leaves it.

    Stale files of an earlier run are removed first; ``metrics.json`` is
    written last, so a folder interrupted here is not taken as finished.
    """
    clear_run_folder(run_dir)
    for name in RUN_FILES:
        if name in files:
            atomic_write(run_dir / name, files[name])


def _failed(error: str) -> tuple[str, None, str, float, float]:
    return FAILED, None, error, math.nan, math.nan


class DaskRunner:
    """Runs a sweep's runs on a Dask cluster: ``run_sweep(plan, out, runner=DaskRunner(client))``.

    One task per run (:func:`run_remote`), submitted with ``retries`` (for a
    task that raises; a lost worker is handled by the scheduler, see the
    module doc). At most ``max_in_flight`` tasks are on the cluster at once
    (default: all). ``where`` maps each run name to the ``host:pid`` that ran
    it, once it has come back.
    """

    def __init__(self, client: Client, *, retries: int = DEFAULT_RETRIES, max_in_flight: int | None = None):
        if retries < 0:
            raise InputError("must not be negative", field="retries")
        if max_in_flight is not None and max_in_flight < 1:
            raise InputError("must be at least 1", field="--jobs")
        self.client = client
        self.retries = retries
        self.max_in_flight = max_in_flight
        self.where: dict[str, str] = {}

    def __call__(self, todo: list[RunRecord], out_dir: Path, started: Callable[[], None],
                 finish: Callable[[RunRecord, Any], None]) -> None:
        """Run ``todo`` (the ``runner`` protocol of :func:`cdprctl.sweep.run_sweep`)."""
        distributed = import_distributed()
        from distributed.scheduler import KilledWorker

        # a run folder the client cannot write fails here, with the local sweep's message
        ready, refused = [], []
        for rec in todo:
            try:
                prepare_out_dir(rec.run.config, out_dir / rec.run.name, force=True)
                ready.append(rec)
            except InputError as exc:
                refused.append((rec, _failed(error_text(exc))))
        tag = uuid.uuid4().hex[:8]
        futures: dict[Any, RunRecord] = {}
        queue = list(reversed(ready))
        flow = distributed.as_completed()

        def submit() -> None:
            rec = queue.pop()
            fut = self.client.submit(run_remote, rec.run.config, rec.run.name, key=f"cdprctl-run-{rec.run.name}-{tag}",
                                     retries=self.retries, pure=False)
            futures[fut] = rec
            flow.add(fut)

        try:
            for _ in range(min(len(queue), self.max_in_flight or len(queue))):
                submit()
            started()
            for rec, res in refused:
                finish(rec, res)
            for fut in flow:
                rec = futures.pop(fut)
                try:
                    res, files, where = fut.result()
                    self.where[rec.run.name] = where
                    write_run_files(out_dir / rec.run.name, files)
                except KilledWorker as exc:
                    res = _failed(f"worker died while running it: {error_text(exc)}")
                except Exception as exc:  # noqa: BLE001 - the task raised after its retries, or the write failed
                    res = _failed(error_text(exc))
                fut.release()
                finish(rec, res)
                if queue:
                    submit()
        except BaseException:
            # Ctrl-C: runs already back still count; the rest stay pending and are cancelled
            for fut, rec in list(futures.items()):
                if fut.status == "finished":
                    try:
                        res, files, where = fut.result()
                        write_run_files(out_dir / rec.run.name, files)
                        finish(rec, res)
                    except Exception:  # noqa: BLE001 - left pending, run again on resume
                        pass
            self.client.cancel(list(futures))
            raise


# ---------------------------------------------------------- workspace maps


def evaluate_block(model: RobotModel, positions: np.ndarray, rotations: np.ndarray, kinds: tuple[str, ...],
                   bounds: BoundsProfile | None, samples: int | None, refine: bool = True) -> PoseResults:
    """One workspace-map task: :func:`cdprctl.workspace.evaluate` on a block of poses (on a worker)."""
    from .workspace import evaluate

    return evaluate(model, positions, rotations, kinds=kinds, bounds=bounds, samples=samples, refine=refine)


def blocks(n: int, size: int) -> list[tuple[int, int]]:
    """``[lo, hi)`` ranges covering ``0…n`` in order, each at most ``size`` long."""
    if size < 1:
        raise InputError("must be at least 1", field="block size")
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]


def concat_results(parts: Sequence[PoseResults], positions: np.ndarray, rotations: np.ndarray) -> PoseResults:
    """The blocks' results joined in order into the results for all ``positions`` and ``rotations``."""
    from .workspace import PoseResults

    out = PoseResults(positions, rotations)
    for name in ("sfw", "sfw_slack", "csw", "csw_margin", "worst"):
        values = [getattr(p, name) for p in parts]
        if values and all(v is not None for v in values):
            setattr(out, name, np.concatenate(values))
    return out


def block_evaluator(client: Client, block_poses: int = DEFAULT_BLOCK_POSES,
                    retries: int = DEFAULT_RETRIES) -> Callable[..., PoseResults]:
    """An ``evaluator`` for :func:`cdprctl.workspace.compute_map` that runs blocks of poses on the cluster.

    The model and bounds are sent once (scattered); each block of at most
    ``block_poses`` poses is one task, retried ``retries`` times if it
    raises. A block that still fails raises its error: a map with a hole is
    no map.
    """
    blocks(1, block_poses)  # checks the size

    def evaluator(model: RobotModel, positions: np.ndarray, rotations: np.ndarray, *, kinds: tuple[str, ...],
                  bounds: BoundsProfile | None = None, samples: int | None = None, refine: bool = True) -> PoseResults:
        """Evaluate ``positions`` × ``rotations`` block by block on the cluster."""
        if len(positions) == 0:
            return evaluate_block(model, positions, rotations, kinds, bounds, samples, refine)
        m, b = client.scatter([model, bounds], broadcast=True, hash=False)
        tag = uuid.uuid4().hex[:8]
        futures = [client.submit(evaluate_block, m, positions[lo:hi], rotations[lo:hi], kinds, b, samples, refine,
                                 key=f"cdprctl-workspace-{lo}-{tag}", retries=retries, pure=False)
                   for lo, hi in blocks(len(positions), block_poses)]
        try:
            parts = client.gather(futures)
        finally:
            client.cancel([*futures, m, b])
        return concat_results(parts, positions, rotations)

    return evaluator
