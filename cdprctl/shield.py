"""The safe stop's protection from signals: a stop sequence, once begun, completes whatever signals arrive.

A block inside :func:`shielded` (a backend's close: zero velocity, quick
stop, standstill, disable; the end of a run's log and its ``metrics.json``)
is not interrupted by the first or the second signal of a command: the
handler of :mod:`cdprctl.cli.signals` counts them, asks the command to stop
(its stop request, when it has one) and returns. Only the **third** signal
of the command (:data:`ABANDON_AT`) abandons the block: KeyboardInterrupt
is raised in it with a message that says so, which the stop records in the
log and ``metrics.json`` (``stop_reason``). A shielded block left with
signals received and no stop request to carry them ends in
KeyboardInterrupt (exit 130) once it is complete.

Signals are delivered to the main thread only; the state here is that
thread's.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["ABANDON_AT", "ABANDONED", "Shield", "active", "shielded"]

#: The signal of a command (counting from its first) that abandons a shielded stop.
ABANDON_AT = 3
#: The start of the KeyboardInterrupt message raised when a third signal abandons a stop.
ABANDONED = "safe stop abandoned by a third signal"


class Shield:
    """One shielded block: the signals that arrived during it, and whether one abandoned it."""

    def __init__(self) -> None:
        self.signals: list[str] = []
        self.abandoned: str | None = None
        #: a signal arrived that no stop request carries: raised as KeyboardInterrupt once the block is done
        self.uncarried = False


class _State:
    stack: list[Shield] = []
    #: signals the command received so far (reset by the CLI's handler installation)
    count = 0


def active() -> Shield | None:
    """The innermost shielded block running now, if any."""
    return _State.stack[-1] if _State.stack else None


def note_signal(name: str, carried: bool) -> bool:
    """Count a signal; True when it falls inside a shielded block and must not interrupt it.

    ``carried``: a stop request took the signal (the command acts on it).

    Raises KeyboardInterrupt (:data:`ABANDONED`) when it is the command's
    :data:`ABANDON_AT`-th signal and a block is shielded.
    """
    _State.count += 1
    shield = active()
    if shield is None:
        return False
    shield.signals.append(name)
    shield.uncarried = shield.uncarried or not carried
    if _State.count >= ABANDON_AT:
        shield.abandoned = name
        raise KeyboardInterrupt(f"{ABANDONED} ({name}): the stop sequence did not complete")
    return True


def reset() -> None:
    """Start counting a new command's signals."""
    _State.count = 0
    _State.stack.clear()


@contextlib.contextmanager
def shielded() -> Iterator[Shield]:
    """Run the block to its end whatever the first two signals (see the module doc).

    A signal no stop request carried raises KeyboardInterrupt once the
    block is complete, so that the command still ends as interrupted.
    """
    shield = Shield()
    _State.stack.append(shield)
    try:
        yield shield
    finally:
        _State.stack.remove(shield)
    if shield.uncarried and not shield.abandoned:
        if _State.stack:
            _State.stack[-1].uncarried = True  # the enclosing block raises it when it is done
            return
        raise KeyboardInterrupt(f"interrupted by {shield.signals[0]} (the stop completed first)")
