"""The terminal status line of ``run --realtime``, ``hw goto`` and ``hw jog``: one line, refreshed, on a TTY only.

It shows the elapsed time, the error norm, the gain, the fastest cable
against its limit, and whether commands are clipped, the robot is holding
still or a fault is flagged. On a pipe or a file nothing is written.
"""

from __future__ import annotations

import shutil
import sys
import threading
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
    """Writes :func:`format_status` over itself on ``stream`` at most every :data:`REFRESH_S`; :meth:`clear` wipes it.

    The loop's call only keeps the latest :class:`Progress`; a thread of the
    line's own formats and writes it, so a terminal that does not take its
    output (a stalled SSH session, a paused ``less``) holds up that thread,
    never the loop. A fault is shown at once.
    """

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.shown = 0  # length of the text on screen
        self._latest: Progress | None = None
        self._written: Progress | None = None
        self._wake = threading.Event()
        self._done = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None

    @classmethod
    def for_terminal(cls, stream: TextIO | None = None) -> StatusLine | None:
        """A status line on ``stream`` (default stderr) if it is a terminal, else None (nothing on a pipe)."""
        stream = stream if stream is not None else sys.stderr
        isatty = getattr(stream, "isatty", None)
        return cls(stream) if isatty is not None and isatty() else None

    def __call__(self, p: Progress) -> None:
        """Show ``p`` (the loop's thread, once per period: it is only kept for the line's thread)."""
        self._latest = p
        if self._thread is None:
            self._stopping = False
            self._thread = threading.Thread(target=self._run, name="cdprctl-status-line", daemon=True)
            self._thread.start()
        if p.fault:
            self._wake.set()

    def wait_written(self, timeout: float = 1.0) -> bool:
        """Wait until the latest progress is on the stream; False on timeout (a stalled terminal)."""
        with self._done:
            return self._done.wait_for(lambda: self._written is self._latest, timeout)

    def clear(self, timeout: float = 1.0) -> None:
        """Remove the line (call before printing anything else) and end its thread; waits at most ``timeout``.

        A later call shows the line again.
        """
        thread = self._thread
        if thread is None:
            return
        self._thread = None
        self._stopping = True
        self._wake.set()
        thread.join(timeout)  # the thread wipes the line as it ends

    # ------------------------------------------------------------ the line's thread

    def _run(self) -> None:
        while True:
            self._wake.wait(REFRESH_S)
            self._wake.clear()
            p = self._latest
            if p is not None and p is not self._written:
                self._write(p)
            if self._stopping:
                if self.shown:
                    self.stream.write("\r" + " " * self.shown + "\r")
                    self.stream.flush()
                    self.shown = 0
                return

    def _write(self, p: Progress) -> None:
        width = max(20, shutil.get_terminal_size((100, 24)).columns - 1)
        text = format_status(p)[:width]
        pad = max(0, self.shown - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self.shown = len(text)
        with self._done:
            self._written = p
            self._done.notify_all()
