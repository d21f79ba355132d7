"""The hil robot's emulated drives in a process of their own, on a CAN bus between processes.

With ``adapters.hil.drive_process`` on (by default in a wall-clock-paced
run), the eight :class:`~.emulator.EmulatedDrive` s run in a child process:
their SDO server, PDOs, heartbeats and heartbeat consumers no longer share
the control loop's interpreter (its GIL), as on the robot, where the drives
are hardware. Two channels join the processes, as cables and shafts join a
control PC to its winches:

- the CAN bus: python-can's ``udp_multicast`` interface
  (:class:`~.multicast.ProcessBus`, a fresh group and port per backend)
  carries every CANopen frame, the master's in the parent and the drives' in
  the child;
- a socket pair (multiprocessing's :class:`~multiprocessing.connection.Connection`)
  carries the physics: per plant step, one
  round trip with the step's length out and the drives' mean and end
  velocities and positions back (:meth:`DriveProcess.advance`), the motor
  torques the plant's tensions ask for (one message, no reply), and the
  lock-step's frame counts (:meth:`DriveProcess.exchange`).

The child is a fresh interpreter (``python -m`` this module: never a fork of
a process with threads, and unlike multiprocessing's ``spawn`` it does not
import the parent's main script again), joined to the parent by a socket
pair whose end it inherits; it builds the drives from the ``hil`` section
itself (:func:`~.hil_drives.build_drives`) and ignores SIGINT and SIGTERM: a
Ctrl-C in the terminal reaches the whole process group, and the drives must
live until the parent's safe stop has quick-stopped and disabled them. It
ends when the parent closes it, or when the pipe's other end goes away (the
parent died). A child that dies or stops answering mid-run is a
:class:`~cdprctl.errors.SafetyStop` naming it and how it ended; later calls
raise the same.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from cdprctl.errors import AdapterError, SafetyStop

from .config import FaultSpec, HilConfig

#: Longest wait for the child to build its drives and open its bus (s): a fresh interpreter's imports.
START_TIMEOUT_S = 30.0
#: Longest wait for an answer beyond the request's own timeout (s); after it the child is not answering.
ANSWER_MARGIN_S = 5.0
#: Longest wait for the child to end after it was told to (s), before it is killed.
JOIN_TIMEOUT_S = 5.0
#: Signals the child ignores (the parent's safe stop still needs the drives).
IGNORED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class DriveProcess:
    """The emulated drives of a ``hil`` section in a child process, joined to the bus ``group``:``port``.

    The interface of :class:`~.hil_drives.LocalDrives` (boot, advance,
    set_torques, positions, exchange, inject, states, close) over a socket pair.
    """

    def __init__(self, cfg: HilConfig, tau_s: float, counts: list[float], group: str, port: int):
        self._positions = [float(c) for c in counts]
        self._lock = threading.Lock()
        self.dead: str | None = None
        ours, theirs = socket.socketpair()
        try:
            self.process = _start_without(
                [sys.executable, "-m", __name__, str(theirs.fileno())], theirs.fileno(), IGNORED_SIGNALS
            )
        except BaseException:
            ours.close()
            raise
        finally:
            theirs.close()  # the child's end lives in the child only: its death is an end of file here
        self._conn = Connection(ours.detach())
        try:
            self._conn.send((cfg, tau_s, counts, group, port))
            self._await_ready()
        except BaseException:
            self.close()
            raise

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.process.pid

    def _await_ready(self) -> None:
        if not self._conn.poll(START_TIMEOUT_S):
            raise AdapterError(f"hil: the drive process did not start within {START_TIMEOUT_S:g} s")
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError):
            raise AdapterError(f"hil: the drive process ended while starting ({self._how_it_ended()})") from None
        if status != "ready":
            raise AdapterError(f"hil: the drive process could not start its drives: {value}")

    # ------------------------------------------------------------------ calls

    def _call(self, op: str, *args: Any, timeout: float = 0.0) -> Any:
        """One request and its answer; a child gone or silent is a SafetyStop (this one and every later call)."""
        with self._lock:
            if self.dead is not None:
                raise SafetyStop(self.dead)
            try:
                self._conn.send((op, args))
                if not self._conn.poll(timeout + ANSWER_MARGIN_S):
                    self._died(f"did not answer '{op}' within {timeout + ANSWER_MARGIN_S:g} s")
                status, value = self._conn.recv()
            except (EOFError, OSError):
                self._died(self._how_it_ended())
        if status == "error":
            raise SafetyStop(f"hil drive process: {op}: {value}")
        return value

    def _tell(self, op: str, *args: Any) -> None:
        """A message without answer (the child handles messages in order: the next call's answer follows it)."""
        with self._lock:
            if self.dead is not None:
                raise SafetyStop(self.dead)
            try:
                self._conn.send((op, args))
            except OSError:
                self._died(self._how_it_ended())

    def _died(self, how: str) -> Any:
        self.dead = f"hil: the emulated drives' process (pid {self.pid}) {how}"
        raise SafetyStop(self.dead)

    def _how_it_ended(self) -> str:
        try:
            code: int | None = self.process.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        if code is None:
            return "closed its end of the pipe"
        if code < 0:
            return f"was killed by {signal.Signals(-code).name}"
        return f"ended with exit code {code}"

    # ------------------------------------------------------------- interface

    def boot(self) -> None:
        """Power every drive on."""
        self._call("boot")

    def advance(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Integrate every drive over ``h`` s: (mean, end) velocities over the step, counts/s (one round trip)."""
        v_mean, v_end, self._positions = self._call("advance", h)
        return np.array(v_mean), np.array(v_end)

    def set_torques(self, torques_nm: list[float]) -> None:
        """Each drive's motor torque (N·m), applied in the child before it handles the next request."""
        self._tell("torques", torques_nm)

    def positions(self) -> list[float]:
        """Every drive's position (counts) after the last step (positions move only when the drives advance)."""
        return list(self._positions)

    def exchange(self, count: int, timeout: float) -> tuple[bool, int, int]:
        """Wait until the drives have received ``count`` frames: (in time, frames they sent, frames they received)."""
        ok, tx, rx = self._call("exchange", count, timeout, timeout=timeout)
        return bool(ok), int(tx), int(rx)

    def inject(self, fault: FaultSpec) -> None:
        """Fire a timed fault of one drive."""
        self._call("inject", fault)

    def states(self) -> list[dict[str, Any] | None]:
        """Every drive's state (:func:`~.hil_drives.drive_state`, cable order)."""
        states: list[dict[str, Any] | None] = self._call("states")
        return states

    def close(self) -> None:
        """Have the child stop its drives and leave the bus, then end it (killed if it has not ended within
        :data:`JOIN_TIMEOUT_S`)."""
        deadline = time.monotonic() + JOIN_TIMEOUT_S
        try:
            with self._lock:
                if self.dead is None and self.process.poll() is None:
                    try:
                        self._conn.send(("close", ()))
                        if self._conn.poll(JOIN_TIMEOUT_S):
                            self._conn.recv()
                    except (EOFError, OSError):
                        pass
                self.dead = self.dead or f"hil: the emulated drives' process (pid {self.pid}) was closed"
        finally:
            try:
                self.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(JOIN_TIMEOUT_S)
            finally:
                self._conn.close()


def _start_without(args: list[str], fd: int, signals: tuple[signal.Signals, ...]) -> subprocess.Popen[bytes]:
    """Start ``args`` (passing it ``fd``) with ``signals`` blocked in the calling thread, so that the child
    starts with them blocked (the mask survives fork and exec) until it ignores them; one arriving meanwhile
    waits here for the mask to be put back."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        # standard output is the command's (JSON of `hw check --json`): the child writes only errors, to stderr
        return subprocess.Popen(args, pass_fds=(fd,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


# ------------------------------------------------------------------- the child


def serve(conn: Connection) -> None:
    """The child: build the drives, join the bus, answer the parent's requests until told to close."""
    for sig in IGNORED_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, IGNORED_SIGNALS)
    from .emulator import DriveBus
    from .hil_drives import LocalDrives, build_drives

    try:
        cfg, tau_s, counts, group, port = conn.recv()
    except (EOFError, OSError):
        return
    try:
        drives = build_drives(cfg, tau_s, counts)
        side = LocalDrives(drives, DriveBus(group, [d for d in drives if d is not None], "udp_multicast", port=port))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which refuses to start
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid()))
    closing = False
    try:
        while True:
            try:
                op, args = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                return
            if op == "torques":
                side.set_torques(args[0])
                continue
            if op == "close":
                closing = True
                return
            try:
                conn.send(("ok", _handle(side, op, args)))
            except Exception as exc:  # noqa: BLE001 - the parent turns it into a safety stop
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        side.close()
        if closing:
            try:
                conn.send(("closed", None))
            except OSError:
                pass
        conn.close()


def _handle(side: Any, op: str, args: tuple[Any, ...]) -> Any:
    """One request of the parent."""
    if op == "advance":
        v_mean, v_end = side.advance(args[0])
        return v_mean.tolist(), v_end.tolist(), side.positions()
    if op == "exchange":
        return side.exchange(*args)
    if op == "boot":
        return side.boot()
    if op == "inject":
        return side.inject(args[0])
    if op == "states":
        return side.states()
    raise ValueError(f"unknown request '{op}'")


if __name__ == "__main__":  # the child: python -m cdprctl_adapters.canopen.drive_process FD
    serve(Connection(int(sys.argv[1])))
