"""Signals, owned by the CLI's entry point: SIGINT, SIGTERM and SIGHUP become a stop request or Ctrl-C.

:func:`handle_signals` is installed once, around the whole command, by
:func:`cdprctl.cli.app.run_app`. While a command polls a stop request (inside
:func:`stop_request`: a run, a sweep), a signal only sets it, and the command
ends safely (a run at its next iteration, a sweep once its workers have
stopped); a second SIGINT raises KeyboardInterrupt at once, for a hung
backend. Outside such a block each of the three signals raises
KeyboardInterrupt, so every command ends through its ``finally`` blocks with
exit code 130 (SIGTERM and SIGHUP included, which by default would kill the
process without cleanup). A safe stop under way (:mod:`cdprctl.shield`: a
backend's close, the end of a run's log and metrics.json) is never cut
short by the first two signals; the third signal of a command abandons it,
and the stop reason says so. Nothing below the CLI installs a handler.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from .. import shield

if TYPE_CHECKING:  # pragma: no cover - typing only; the loop (numpy) is imported when a command needs it
    from ..runner.loop import StopRequest

SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _State:
    installed = False
    request: StopRequest | None = None  # the request being polled, None outside stop_request()


def _handler(signum: int, _frame: Any) -> None:
    name = signal.Signals(signum).name
    req = _State.request
    if shield.note_signal(name, carried=req is not None):  # a safe stop under way: it completes first
        if req is not None:
            req.reason = req.reason or name
        return
    if req is None:
        raise KeyboardInterrupt
    if req.reason is not None and signum == signal.SIGINT:
        raise KeyboardInterrupt
    req.reason = req.reason or name


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """Install the handlers for the block (main thread only; elsewhere Python delivers no signals).

    SIGINT is taken over only when it has Python's default handler (a process
    started in the background with SIGINT ignored keeps it ignored).
    """
    if threading.current_thread() is not threading.main_thread() or _State.installed:
        yield
        return
    sigs = [s for s in SIGNALS if s != signal.SIGINT or signal.getsignal(s) is signal.default_int_handler]
    shield.reset()
    previous = {s: signal.signal(s, _handler) for s in sigs}
    _State.installed = True
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _State.installed = False
        _State.request = None


@contextlib.contextmanager
def stop_request() -> Iterator[StopRequest]:
    """A stop request that the signals set for the duration of the block, instead of interrupting it."""
    from ..runner.loop import StopRequest

    req = StopRequest()
    outer, _State.request = _State.request, req
    try:
        yield req
    finally:
        _State.request = outer
