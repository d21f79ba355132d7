"""The winch backend's lifecycle and its drive monitor.

:class:`Lifecycle` is one :class:`Phase` and the first fault, behind one
lock: every thread (python-can's notifier, the watchdog, the control loop)
flags a fault through :meth:`Lifecycle.flag`, an atomic check-and-set, so
one fault is recorded once.

:class:`DriveMonitor` turns what the drives say into faults: the callbacks of
their heartbeats, EMCYs and TPDOs (notifier thread), a watchdog thread for
missing heartbeats and a stalled control loop (wall time), and the TPDO
watchdog the control loop runs at every command (control periods).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from enum import Enum

from canopen.emcy import EmcyError

from cdprctl.adapter import Clock

from . import cia402, od
from .cia402 import Cia402Error, State
from .config import BusSettings
from .drives import NMT_NAMES, NMT_OPERATIONAL, DriveLink, DriveSet


class Phase(Enum):
    """Where the winches are in their life; only forward, except that a stall interrupts RUNNING."""

    NEW = "new"  #: nothing on the bus yet
    CONNECTED = "connected"  #: drives configured, nothing enabled
    STARTING = "starting"  #: NMT start sent, drives being enabled
    RUNNING = "running"  #: every drive in OPERATION ENABLED, commands go out
    STALLED = "stalled"  #: the loop watchdog quick-stopped the drives: no command goes out again
    STOPPING = "stopping"  #: the safe stop runs
    CLOSED = "closed"  #: the stop is done, the bus released


#: Phases in which the drives were started (NMT start sent): the stop must reach them.
STARTED = (Phase.STARTING, Phase.RUNNING, Phase.STALLED)


class Lifecycle:
    """The phase and the first fault, behind one re-entrant lock (held while a command is sent)."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self.lock = threading.RLock()
        self.phase = Phase.NEW
        self.fault: str | None = None
        self.fault_t: float | None = None

    def flag(self, reason: str) -> bool:
        """Record ``reason`` as the fault unless one is recorded already; True for the first one."""
        with self.lock:
            if self.fault is not None:
                return False
            self.fault = reason
            self.fault_t = self.clock.now()
            return True

    def amend(self, text: str) -> None:
        """Add what was learnt about the fault since it was flagged (its drive's error code)."""
        with self.lock:
            if self.fault is not None:
                self.fault = f"{self.fault}; {text}"

    def move(self, to: Phase, *, frm: tuple[Phase, ...] | None = None) -> Phase | None:
        """Go to ``to`` if the phase is one of ``frm`` (any, if None); returns the phase left, or None."""
        with self.lock:
            prev = self.phase
            if frm is not None and prev not in frm:
                return None
            self.phase = to
            return prev


def emcy_text(code: int) -> str:
    """An error code (EMCY, 0x603F) with canopen's description of its class."""
    desc = EmcyError(code, 0, b"", 0.0).get_desc()
    return f"0x{code:04X} ({desc or 'unknown'})"


class DriveMonitor:
    """Watches the drives for the winches and flags every fault it sees through ``flag``.

    ``on_stall(idle_s)`` is called (watchdog thread) when the control loop
    has not commanded for ``loop_timeout_periods``; ``commanded()`` is called
    by the loop after every command.
    """

    def __init__(
        self,
        drives: DriveSet,
        cfg: BusSettings,
        dt: float,
        life: Lifecycle,
        flag: Callable[[str], bool],
        on_stall: Callable[[float], None],
    ):
        self.drives, self.cfg, self.dt, self.life = drives, cfg, dt, life
        self.flag, self.on_stall = flag, on_stall
        self.thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_command: float | None = None
        self._tpdo_armed = False
        #: per drive: TPDO1 count at the last command, and control periods since one last arrived
        self._tpdo_seen: list[int] = []
        self._tpdo_missed: list[int] = []
        #: drives seen in FAULT whose error code 0x603F the loop thread has still to read
        self.faulted: list[DriveLink] = []
        #: drives whose TPDOs stopped (the stop also reaches them by SDO)
        self.silent: set[int] = set()
        #: notified at every TPDO: the period's start waits on it for the answers to its SYNC
        self.tpdo_arrived = threading.Condition()

    # ------------------------------------------------------------ callbacks

    def subscribe(self, network, link: DriveLink) -> None:
        """Listen to one drive's heartbeat, EMCY and TPDOs."""
        nid = link.cfg.node_id
        link.node.nmt.add_heartbeat_callback(lambda state: self._on_heartbeat(link, state))
        link.node.emcy.add_callback(lambda err: self._on_emcy(link, err))
        network.subscribe(od.tpdo1_cob(nid), lambda i, d, ts: self._on_tpdo1(link, d))
        network.subscribe(od.tpdo2_cob(nid), lambda i, d, ts: self._on_tpdo2(link, d))

    @property
    def running(self) -> bool:
        """Commands go out: drive states are checked."""
        return self.life.phase is Phase.RUNNING

    def _on_heartbeat(self, link: DriveLink, state: int) -> None:
        link.hb_time = time.monotonic()
        link.nmt_state = state
        if self.running and state != NMT_OPERATIONAL:
            self.flag(f"{link.name} left OPERATIONAL: NMT state {NMT_NAMES.get(state, state)}")

    def _on_emcy(self, link: DriveLink, err: EmcyError) -> None:
        link.emcy.append(err)
        if err.code & 0xFF00:
            self.flag(
                f"{link.name}: EMCY 0x{err.code:04X} ({err.get_desc() or 'unknown'}), "
                f"error register 0x{err.register:02X}"
            )

    def _on_tpdo1(self, link: DriveLink, data: bytearray) -> None:
        if len(data) < od.TPDO1_STRUCT.size:
            self.flag(f"{link.name}: TPDO1 of {len(data)} bytes, expected {od.TPDO1_STRUCT.size}")
            return
        link.statusword, link.position = od.TPDO1_STRUCT.unpack_from(data)
        link.position_sample = (self.life.clock.now(), link.position)
        link.tpdo_count += 1
        with self.tpdo_arrived:
            self.tpdo_arrived.notify_all()
        if self.running:
            try:
                state = cia402.decode(link.statusword)
            except Cia402Error as exc:
                self.flag(f"{link.name}: {exc}")
                return
            # OPERATION ENABLED decodes only with the quick stop bit (5) set: quick stop not active
            if state is not State.OPERATION_ENABLED:
                first = self.flag(
                    f"{link.name} left OPERATION ENABLED: {state.value} (statusword 0x{link.statusword:04X})"
                )
                if first and state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                    self.faulted.append(link)  # the loop thread reads its error code 0x603F

    def _on_tpdo2(self, link: DriveLink, data: bytearray) -> None:
        if link.torque_in_pdo and len(data) >= od.TPDO2_TORQUE_STRUCT.size:
            link.velocity, link.torque = od.TPDO2_TORQUE_STRUCT.unpack_from(data)
        elif len(data) >= od.TPDO2_STRUCT.size:
            (link.velocity,) = od.TPDO2_STRUCT.unpack_from(data)
            link.tpdo2_count += 1
            with self.tpdo_arrived:
                self.tpdo_arrived.notify_all()

    # ------------------------------------------------------- the loop's side

    def arm(self) -> None:
        """Start watching the loop and the TPDOs (the first command is due now)."""
        self._tpdo_armed = False  # the first period has no reply due yet: check_tpdos takes its counts then
        self._last_command = time.monotonic()

    def commanded(self) -> None:
        """The loop sent a command now."""
        self._last_command = time.monotonic()

    def tpdo_counts(self) -> list[tuple[int, int]]:
        """Each drive's TPDO1 and TPDO2 counts now (before a SYNC, for :meth:`await_tpdos`)."""
        return [(link.tpdo_count, link.tpdo2_count) for link in self.drives]

    def await_tpdos(self, before: list[tuple[int, int]], timeout: float) -> bool:
        """Wait until every drive sent a TPDO1 and a TPDO2 since ``before``, at most ``timeout`` s; True if all did."""

        def answered() -> bool:
            return all(link.tpdo_count > n1 and link.tpdo2_count > n2 for link, (n1, n2) in zip(self.drives, before))

        with self.tpdo_arrived:
            return self.tpdo_arrived.wait_for(answered, timeout)

    def check_tpdos(self) -> None:
        """Once per control period, before the command: flag a drive whose TPDO1 stayed away too long.

        The reply to the previous period's SYNC (csv) or event timer (pv) is
        due by now; ``tpdo_timeout_periods`` periods in a row without one is a
        fault naming the drive.
        """
        limit = self.cfg.tpdo_timeout_periods
        if not self._tpdo_armed:
            self._tpdo_armed = True
            self._tpdo_seen = [link.tpdo_count for link in self.drives]
            self._tpdo_missed = [0] * len(self.drives)
            return
        for i, link in enumerate(self.drives):
            n = link.tpdo_count
            if n != self._tpdo_seen[i]:
                self._tpdo_seen[i], self._tpdo_missed[i] = n, 0
                continue
            self._tpdo_missed[i] += 1
            if self._tpdo_missed[i] >= limit:
                self.silent.add(i)
                self.flag(
                    f"{link.name}: no TPDO for {self._tpdo_missed[i]} control periods "
                    f"(limit {limit}, {1000 * limit * self.dt:.0f} ms)"
                )

    # ------------------------------------------------------------ watchdog

    def start(self) -> None:
        """Start the thread that flags a drive whose heartbeat stays away too long, and a stalled loop."""
        self.thread = threading.Thread(target=self._watch, name="canopen-heartbeat-watch", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        """End the watchdog thread."""
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=1.0)

    def _watch(self) -> None:
        limit = self.cfg.drive_heartbeat_timeout_ms / 1000.0
        loop_limit = self.cfg.loop_timeout_periods * self.dt
        while not self._stop.wait(min(limit / 4, loop_limit / 4, 0.01)):
            now = time.monotonic()
            for link in self.drives:
                if link.hb_time is not None and now - link.hb_time > limit:
                    self.flag(
                        f"{link.name}: heartbeat lost (none for {1000 * (now - link.hb_time):.0f} ms, "
                        f"limit {self.cfg.drive_heartbeat_timeout_ms} ms)"
                    )
            last = self._last_command
            if self.running and last is not None and now - last > loop_limit:
                self.on_stall(now - last)
