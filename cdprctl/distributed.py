"""Sweeps and workspace maps on a Dask cluster (``--scheduler tcp://HOST:PORT``).

Dask (the ``distributed`` package) is an optional extra (``[dask]``, on the
client and on every worker: docs/distributed.md), imported only when a scheduler is asked for: nothing in
this module imports it at import time.

Sweeps — :class:`cdprctl.sweep.dask_executor.DaskExecutor` runs one task per
run and uses :func:`connect` and :func:`import_distributed` from here.

Workspace maps — :func:`block_evaluator` returns an evaluator for
:func:`cdprctl.workspace.compute_map` that splits the poses into blocks, one
task per block, and concatenates the blocks' results in order: the map is
identical to the local one (every pose is computed independently).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import InputError

if TYPE_CHECKING:  # pragma: no cover - typing only
    from distributed import Client

    from .workspace import BoundsProfile, PoseResults, RobotModel

#: The optional extra that brings Dask in.
EXTRA = 'pip install -e ".[dask]" in the checkout (workers: the wheel with [dask], docs/distributed.md)'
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
    host, _, port = text[len(scheme) :].rpartition(":") if scheme else ("", "", "")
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
        raise InputError(
            f"cannot reach the Dask scheduler at {address} ({type(exc).__name__}: {exc})", field="--scheduler"
        ) from None


def total_threads(client: Client) -> int:
    """Worker threads of the cluster (at least 1): the parallelism a sweep reports."""
    info = client.scheduler_info()
    return max(1, sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values()))


# ---------------------------------------------------------- workspace maps


def evaluate_block(
    model: RobotModel,
    positions: np.ndarray,
    rotations: np.ndarray,
    kinds: tuple[str, ...],
    bounds: BoundsProfile | None,
    samples: int | None,
    refine: bool = True,
) -> PoseResults:
    """One workspace-map task: :func:`cdprctl.workspace.evaluate` on a block of poses (on a worker)."""
    from .workspace import evaluate

    return evaluate(model, positions, rotations, kinds=kinds, bounds=bounds, samples=samples, refine=refine)


def block_evaluator(
    client: Client, block_poses: int = DEFAULT_BLOCK_POSES, retries: int = DEFAULT_RETRIES
) -> Callable[..., PoseResults]:
    """An ``evaluator`` for :func:`cdprctl.workspace.compute_map` that runs blocks of poses on the cluster.

    The model and bounds are sent once (scattered); each block of at most
    ``block_poses`` poses is one task, retried ``retries`` times if it
    raises. A block that still fails raises its error: a map with a hole is
    no map.
    """
    from .workspace.maps import blocks, concat_results

    blocks(1, block_poses)  # checks the size

    def evaluator(
        model: RobotModel,
        positions: np.ndarray,
        rotations: np.ndarray,
        *,
        kinds: tuple[str, ...],
        bounds: BoundsProfile | None = None,
        samples: int | None = None,
        refine: bool = True,
    ) -> PoseResults:
        """Evaluate ``positions`` × ``rotations`` block by block on the cluster."""
        if len(positions) == 0:
            return evaluate_block(model, positions, rotations, kinds, bounds, samples, refine)
        m, b = client.scatter([model, bounds], broadcast=True, hash=False)
        tag = uuid.uuid4().hex[:8]
        futures = [
            client.submit(
                evaluate_block,
                m,
                positions[lo:hi],
                rotations[lo:hi],
                kinds,
                b,
                samples,
                refine,
                key=f"cdprctl-workspace-{lo}-{tag}",
                retries=retries,
                pure=False,
            )
            for lo, hi in blocks(len(positions), block_poses)
        ]
        try:
            parts = client.gather(futures)
        finally:
            client.cancel([*futures, m, b])
        return concat_results(parts, positions, rotations)

    return evaluator


def convergence_runner(client: Client, retries: int = DEFAULT_RETRIES, stop: Any = None) -> Callable[..., Any]:
    """A block runner for :func:`cdprctl.workspace.convergence.compute` that runs each block as one Dask task.

    The blocks are the ones the local runners compute (fixed by the map, not
    by the cluster), their results gathered in order: the map is the same
    byte for byte. The run config, robot model and bounds go to the workers
    once (scattered); a block that still fails after ``retries`` raises. Once ``stop`` (a
    :class:`~cdprctl.runner.loop.StopRequest`) is set, the blocks are cancelled and KeyboardInterrupt is raised.
    """

    def run(fn: Callable[..., Any], args: list[tuple[Any, ...]]) -> list[Any]:
        if not args:
            return []
        shared = client.scatter(list(args[0][:3]), broadcast=True, hash=False)
        tag = uuid.uuid4().hex[:8]
        futures = [
            client.submit(fn, *shared, *a[3:], key=f"cdprctl-convergence-{a[5]}-{tag}", retries=retries, pure=False)
            for a in args
        ]
        try:
            if stop is not None:  # wait in short steps, so that a signal's stop request is seen
                while not all(f.done() for f in futures):
                    if stop:
                        raise KeyboardInterrupt(stop.reason)
                    time.sleep(0.05)
                if stop:
                    raise KeyboardInterrupt(stop.reason)
            return list(client.gather(futures))
        finally:
            client.cancel([*futures, *shared])

    return run
