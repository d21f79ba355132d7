"""The terminal status line of ``run --realtime``, ``hw goto`` and ``hw jog``: one line, refreshed, on a TTY only.

It shows the elapsed time, the error norm, the gain, the fastest cable
against its limit, and whether commands are clipped, the robot is holding
still or a fault is flagged. On a pipe or a file nothing is written.
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:  # pragma: no cover - the loop's types load numpy; this module must not
    from ..runner.progress import Progress

#: Wall time between two refreshes (s).
REFRESH_S = 0.1


def format_status(p: Progress) -> str:
    """The status text of one period (no carriage return, not truncated)."""
    cable, speed, limit = p.fastest
    unit = f" {p.error_unit}" if p.error_unit else ""
    parts = [f"{p.t:7.2f} s", f"error {p.error:.3g}{unit}"]
    if p.gain is not None:
        parts.append(f"gain {p.gain:.3g}")
    parts.append(f"cable {cable} {speed:.3f}/{limit:.3f} m/s")
    if p.clipped:
        parts.append("CLIPPED")
    if p.holding:
        parts.append("HOLDING")
    if p.fault:
        parts.append(f"FAULT: {p.fault}")
    return "  ".join(parts)


class StatusLine:
    """Writes :func:`format_status` over itself on ``stream`` at most every :data:`REFRESH_S`; :meth:`clear` wipes it."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.shown = 0  # length of the text on screen
        self._next = 0.0

    @classmethod
    def for_terminal(cls, stream: TextIO | None = None) -> StatusLine | None:
        """A status line on ``stream`` (default stderr) if it is a terminal, else None (nothing on a pipe)."""
        stream = stream if stream is not None else sys.stderr
        isatty = getattr(stream, "isatty", None)
        return cls(stream) if isatty is not None and isatty() else None

    def __call__(self, p: Progress) -> None:
        now = time.monotonic()
        if now < self._next and not p.fault:
            return
        self._next = now + REFRESH_S
        width = max(20, shutil.get_terminal_size((100, 24)).columns - 1)
        text = format_status(p)[:width]
        pad = max(0, self.shown - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self.shown = len(text)

    def clear(self) -> None:
        """Remove the line (call before printing anything else)."""
        if self.shown:
            self.stream.write("\r" + " " * self.shown + "\r")
            self.stream.flush()
            self.shown = 0
