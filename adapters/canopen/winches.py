"""The winch backend on CANopen CiA 402 drives over python-can (kind ``canopen``).

Per cable one drive. :func:`create` opens the bus and, before anything is
written to a run folder, checks and configures every drive without moving
it (:meth:`CanopenWinches.connect`): it must answer SDO, be a CiA 402 device,
take the PDO mapping (RPDO1: controlword + target velocity; TPDO1: statusword
+ position actual; TPDO2: velocity actual), the mode (read back from 0x6061),
its speed limit (0x6080, motor rpm), its heartbeat (0x1017), the watch on ours
(0x1016) and what it does when ours is lost (0x6007) — every value read back.
A failure there is an :class:`~cdprctl.errors.AdapterError` (exit code 2, no
motion).

At the start of the run :meth:`~CanopenWinches.enable` starts the nodes (NMT)
and walks each drive to OPERATION ENABLED, each transition checked against
``state_timeout_s``; a drive that does not get there, or a fault seen
meanwhile, is a safety stop. While running, a drive's EMCY, a statusword
leaving OPERATION ENABLED, an NMT state other than OPERATIONAL, a heartbeat
missing longer than ``drive_heartbeat_timeout_ms``, a bus error or a control
loop that stopped commanding (``loop_timeout_periods``) flags a fault (from
the notifier or watchdog thread): the next command raises
:class:`~cdprctl.errors.SafetyStop`. The stop (on every exit path, complete
even when interrupted) sends quick stop with target velocity 0 — a frame that
enables no drive, whatever state it is in — waits for the drives to stop,
disables the voltage, returns the nodes to PRE-OPERATIONAL and records the
reason.

Every frame sent and received goes to ``/can/frames`` (written from the
control-loop thread; frames wait in :class:`~.bus.LoggedNetwork`'s deque).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from cdprctl.adapter import Backend, Clock, WallClock, Winches, WinchState
from cdprctl.errors import AdapterError, ProfileError, SafetyStop

from . import cia402, od
from .bus import LoggedNetwork
from .cia402 import Cia402Error, Command, State
from .config import ABORT_CONNECTION_CODES, BusSettings, CanopenConfig, DriveConfig

CAN_FRAMES_TOPIC = "/can/frames"
CAN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.CanFrame",
    "description": "One CAN frame sent or received by the winch backend",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "Seconds since the run start"},
        "id": {"type": "integer", "description": "CAN identifier (COB-ID)"},
        "data": {"type": "string", "description": "Payload as hex"},
        "dir": {"type": "string", "enum": ["tx", "rx"], "description": "tx: sent by cdprctl, rx: received"},
    },
    "required": ["t", "id", "data", "dir"],
}

NMT_OPERATIONAL = 5
NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
#: Below this cable speed (m/s) a quick-stopped drive counts as stopped.
STOPPED_M_S = 1e-3


@dataclass
class DriveReport:
    """What ``cdprctl hw check`` reports about one drive."""

    cable: int
    node_id: int
    nmt_state: str
    state: str
    statusword: int
    mode_display: int
    position_counts: int
    length_m: float
    velocity_m_s: float
    error_code: int
    error_register: int
    emcy: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No fault, no error code, no EMCY."""
        return (self.state not in (State.FAULT.value, State.FAULT_REACTION_ACTIVE.value)
                and not self.error_code and not self.error_register and not self.emcy)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {**asdict(self), "ok": self.ok}


class DriveLink:
    """The master's side of one drive: SDO access (a :class:`~.cia402.DriveAccess`) and its live state."""

    def __init__(self, node: canopen.RemoteNode, cable: int, cfg: DriveConfig, sdo_timeout_s: float,
                 limit_m_s: float | None = None):
        self.node, self.cable, self.cfg = node, cable, cfg
        self.name = f"drive {cfg.node_id} (cable {cable})"
        node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        node.sdo.MAX_RETRIES = 1
        self.sdo_timeout = sdo_timeout_s
        self.m_per_count = cfg.m_per_count
        self.sign = float(cfg.direction)
        #: the cable's speed limit: the drive's, or the robot's if lower (m/s)
        self.limit_m_s = cfg.speed_limit_m_s if limit_m_s is None else min(cfg.speed_limit_m_s, limit_m_s)
        #: largest |target| sent (counts/s): rounded down, so never above the limit
        self.limit_counts = _floor_within(self.limit_m_s, self.m_per_count)
        #: max motor speed 0x6080 (rpm, as CiA 402 defines it), rounded down: never above the limit
        self.max_rpm = _floor_within(cfg.motor_rpm(self.limit_m_s), 1.0)
        self.statusword: int | None = None
        self.position: int | None = None
        self.velocity: int | None = None
        self.hb_time: float | None = None
        self.nmt_state: int | None = None
        self.emcy: list[EmcyError] = []

    # SDO access; an SDO failure is an AdapterError naming the drive and the object
    def read(self, index: int, subindex: int = 0) -> int:
        """Read an object by SDO."""
        try:
            return od.unpack(index, subindex, self.node.sdo.upload(index, subindex))
        except SdoCommunicationError:
            raise AdapterError(f"{self.name} does not answer (SDO read 0x{index:04X}:{subindex} got no reply "
                               f"within {self.sdo_timeout:g} s): check power, wiring, node id and bit rate") from None
        except SdoAbortedError as exc:
            raise AdapterError(f"{self.name}: SDO read 0x{index:04X}:{subindex} refused: {exc}") from None
        except can.CanError as exc:
            raise AdapterError(f"CAN bus error reading {self.name}: {exc}") from None

    def write(self, index: int, subindex: int, value: int, *, check: bool = True) -> None:
        """Write an object by SDO and, if ``check``, read it back."""
        try:
            self.node.sdo.download(index, subindex, od.pack(index, subindex, value))
        except SdoCommunicationError:
            raise AdapterError(f"{self.name} does not answer (SDO write 0x{index:04X}:{subindex} got no reply "
                               f"within {self.sdo_timeout:g} s)") from None
        except SdoAbortedError as exc:
            raise AdapterError(f"{self.name}: SDO write of {value} to 0x{index:04X}:{subindex} refused: {exc}") from None
        except can.CanError as exc:
            raise AdapterError(f"CAN bus error writing {self.name}: {exc}") from None
        if check:
            back = self.read(index, subindex)
            if back != value:
                raise AdapterError(f"{self.name}: 0x{index:04X}:{subindex} reads {back} after writing {value}")

    def read_raw(self, index: int, subindex: int) -> int:
        """Read an unsigned 32-bit PDO parameter by SDO."""
        try:
            return int.from_bytes(self.node.sdo.upload(index, subindex), "little")
        except SdoCommunicationError:
            raise AdapterError(f"{self.name} does not answer (SDO read 0x{index:04X}:{subindex})") from None
        except SdoAbortedError as exc:
            raise AdapterError(f"{self.name}: SDO read 0x{index:04X}:{subindex} refused: {exc}") from None
        except can.CanError as exc:
            raise AdapterError(f"CAN bus error reading {self.name}: {exc}") from None

    def write_raw(self, index: int, subindex: int, value: int, size: int, *, ignore: int = 0) -> None:
        """Write a PDO parameter by SDO and read it back (bits in ``ignore`` may read back either way)."""
        try:
            self.node.sdo.download(index, subindex, value.to_bytes(size, "little"))
        except SdoCommunicationError:
            raise AdapterError(f"{self.name} does not answer (SDO write 0x{index:04X}:{subindex})") from None
        except SdoAbortedError as exc:
            raise AdapterError(f"{self.name}: SDO write of 0x{value:X} to 0x{index:04X}:{subindex} "
                               f"refused: {exc}") from None
        except can.CanError as exc:
            raise AdapterError(f"CAN bus error writing {self.name}: {exc}") from None
        back = self.read_raw(index, subindex)
        if (back ^ value) & ~ignore:
            raise AdapterError(f"{self.name}: 0x{index:04X}:{subindex} reads 0x{back:X} after writing 0x{value:X}")

    # cia402.DriveAccess
    def read_statusword(self) -> int:
        """Statusword 0x6041 by SDO."""
        return self.read(od.STATUSWORD)

    def write_controlword(self, value: int) -> None:
        """Controlword 0x6040 by SDO."""
        self.write(od.CONTROLWORD, 0, value, check=False)

    def write_mode(self, mode: int) -> None:
        """Modes of operation 0x6060 by SDO."""
        self.write(od.MODES_OF_OPERATION, 0, mode, check=False)

    def read_mode_display(self) -> int:
        """Modes of operation display 0x6061 by SDO."""
        return self.read(od.MODES_DISPLAY)

    # units
    def length(self, counts: int) -> float:
        """Cable length (m) at an encoder position."""
        return self.cfg.length_offset_m + self.sign * counts * self.m_per_count

    def speed(self, counts_s: int) -> float:
        """Cable velocity (m/s) of an encoder velocity."""
        return self.sign * counts_s * self.m_per_count


def _floor_within(value: float, unit: float) -> int:
    """The largest n with n · unit <= value (floor, guarded against rounding up in floating point)."""
    n = int(math.floor(value / unit))
    while n > 0 and n * unit > value:
        n -= 1
    return n


class CanopenWinches(Winches):
    """ACROBOT's winches as CiA 402 drives on a canopen network (real bus or the hil virtual bus).

    ``settle(dt)`` lets time pass while the stop waits for the drives (sleep
    on hardware; the hil robot advances its simulated plant).
    """

    def __init__(self, cfg: BusSettings, network: LoggedNetwork, clock: Clock, dt: float,
                 robot_max_speed: float | None = None, settle: Callable[[float], None] = time.sleep):
        limits = np.array([d.speed_limit_m_s for d in cfg.drives])
        if robot_max_speed is not None:
            limits = np.minimum(limits, robot_max_speed)
        super().__init__(limits, len(cfg.drives))
        self.cfg, self.network, self.clock, self.dt, self.settle = cfg, network, clock, dt, settle
        self.csv = cfg.mode == "csv"
        self.links: list[DriveLink] = []
        self._cache_command_constants()
        self._log: Any = None
        self._notes: list[tuple[float, str, str]] = []  # (t, level, text) for /log, written by the loop thread
        self._notes_lock = threading.Lock()
        self.fault_t: float | None = None
        self.stop_reason: str | None = None
        self._connected = self._started = self._running = self._closed = False
        self._watchdog: threading.Thread | None = None
        self._watch_stop = threading.Event()
        self._hb_task: Any = None
        self._stopping = False
        # loop watchdog: wall time of the last command; once stalled, no command frame goes out again
        self._send_lock = threading.Lock()
        self._last_command: float | None = None
        self.loop_stalled = False
        network.on_error = lambda text: self.flag_fault(f"CAN bus error: {text}")

    # ------------------------------------------------------------ faults and log

    def flag_fault(self, reason: str) -> None:
        """Record a fault (any thread): the next command raises; the time and reason go to ``/log``."""
        if self.fault is None:
            self.fault_t = self.clock.now()
            self._note("ERROR", f"fault: {reason}")
        super().flag_fault(reason)

    def _note(self, level: str, text: str) -> None:
        t = max(self.clock.now(), 0.0)
        with self._notes_lock:
            self._notes.append((t, level, text))

    def attach_log(self, log: Any) -> None:
        """Register ``/can/frames``; frames and notes from before the run are written at once."""
        self._log = log
        log.add_channel(CAN_FRAMES_TOPIC, "cdprctl.CanFrame", CAN_FRAME_SCHEMA)
        self.flush()

    def flush(self) -> None:
        """Write the frames and notes recorded since the last flush (control-loop thread only)."""
        log = self._log
        if log is None:
            return  # kept until a log is attached (frames are bounded by the network's deque)
        frames = self.network.drain()
        with self._notes_lock:
            notes, self._notes = self._notes, []
        write = log.write
        for t, can_id, data, direction in frames:
            t = max(t, 0.0)
            write(CAN_FRAMES_TOPIC, t, {"t": t, "id": can_id, "data": data.hex(), "dir": direction})
        for t, level, text in notes:
            log.log(t, level, text, name="canopen")

    # ---------------------------------------------------------------- connect

    def connect(self) -> None:
        """Check and configure every drive without moving it; raises AdapterError naming the drive."""
        cfg = self.cfg
        net = self.network
        net.nmt.send_command(0x80)  # all nodes to PRE-OPERATIONAL: no PDO traffic while configuring
        self._hb_task = net.send_periodic(0x700 + cfg.master_node_id, bytes([NMT_OPERATIONAL]),
                                          cfg.master_heartbeat_ms / 1000.0)
        self.add_nodes()
        self._connected = True
        self._probe_and_configure()
        deadline = time.monotonic() + cfg.boot_timeout_s
        for link in self.links:
            while link.hb_time is None:
                if time.monotonic() >= deadline:
                    raise AdapterError(f"{link.name}: no heartbeat within {cfg.boot_timeout_s:g} s after "
                                       f"setting 0x1017 to {cfg.drive_heartbeat_ms} ms")
                time.sleep(0.002)
        self.start_watchdog()
        self.flush()

    def add_nodes(self) -> None:
        """Create one remote node per drive and subscribe to its heartbeat, EMCY and TPDOs (no traffic)."""
        net = self.network
        for cable, dcfg in enumerate(self.cfg.drives, start=1):
            node = canopen.RemoteNode(dcfg.node_id, od.drive_od(dcfg.node_id))
            net.add_node(node)
            link = DriveLink(node, cable, dcfg, self.cfg.sdo_timeout_s, float(self.max_speed[cable - 1]))
            self.links.append(link)
            node.nmt.add_heartbeat_callback(lambda state, link=link: self._on_heartbeat(link, state))
            node.emcy.add_callback(lambda err, link=link: self._on_emcy(link, err))
            net.subscribe(od.tpdo1_cob(dcfg.node_id), lambda i, d, ts, link=link: self._on_tpdo1(link, d))
            net.subscribe(od.tpdo2_cob(dcfg.node_id), lambda i, d, ts, link=link: self._on_tpdo2(link, d))
        self._cache_command_constants()

    def _cache_command_constants(self) -> None:
        """What every command needs, built once per drive set: directions, m per count, limits, COB-IDs."""
        self._signs = np.array([link.sign for link in self.links])
        self._m_per_count = np.array([link.m_per_count for link in self.links])
        self._limit_counts = np.array([link.limit_counts for link in self.links], dtype=np.int64)
        self._rpdo_cobs = [od.rpdo1_cob(link.cfg.node_id) for link in self.links]

    def _probe_and_configure(self) -> None:
        for link in self.links:
            device_type = link.read(od.DEVICE_TYPE)
            if device_type & 0xFFFF != 402:
                raise AdapterError(f"{link.name}: device type 0x{device_type:08X} is not a CiA 402 drive")
            supported = link.read(od.SUPPORTED_MODES)
            mode = cia402.Mode.CYCLIC_SYNC_VELOCITY if self.csv else cia402.Mode.PROFILE_VELOCITY
            if not supported >> (int(mode) - 1) & 1:
                raise AdapterError(f"{link.name}: does not support mode {int(mode)} ({mode.name}); "
                                   f"supported drive modes 0x{supported:08X}")
            self._configure(link, mode)

    def start_watchdog(self) -> None:
        """Start the thread that flags a drive whose heartbeat stays away too long, and a stalled loop."""
        self._watchdog = threading.Thread(target=self._watch, name="canopen-heartbeat-watch", daemon=True)
        self._watchdog.start()

    def _configure(self, link: DriveLink, mode: cia402.Mode) -> None:
        cfg, nid = self.cfg, link.cfg.node_id
        link.write(od.PRODUCER_HEARTBEAT, 0, cfg.drive_heartbeat_ms)
        link.write(od.CONSUMER_HEARTBEAT, 1, cfg.master_node_id << 16 | cfg.master_heartbeat_timeout_ms)
        link.write(od.ABORT_CONNECTION, 0, ABORT_CONNECTION_CODES[cfg.comm_loss_reaction])
        sync_type = 1 if self.csv else 255
        event_ms = 0 if self.csv else max(1, round(self.dt * 1000))
        pdos = ((od.RPDO1_COMM, od.RPDO1_MAP, od.rpdo1_cob(nid), od.RPDO1_ENTRIES, False),
                (od.TPDO1_COMM, od.TPDO1_MAP, od.tpdo1_cob(nid), od.TPDO1_ENTRIES, True),
                (od.TPDO2_COMM, od.TPDO2_MAP, od.tpdo2_cob(nid), od.TPDO2_ENTRIES, True))
        for comm, mapping, cob, entries, is_tpdo in pdos:
            # COB-ID bit 30 (no RTR) is the drive's to set: its read-back is ignored
            link.write_raw(comm, 1, od.COB_ID_INVALID | cob, 4, ignore=od.COB_ID_NO_RTR)  # disable (CiA 301)
            link.write_raw(mapping, 0, 0, 1)
            for i, entry in enumerate(entries, start=1):
                link.write_raw(mapping, i, entry, 4)
            link.write_raw(mapping, 0, len(entries), 1)
            link.write_raw(comm, 2, sync_type, 1)
            if is_tpdo:
                link.write_raw(comm, 5, event_ms, 2)
            link.write_raw(comm, 1, cob, 4, ignore=od.COB_ID_NO_RTR)
        try:
            cia402.set_mode(link, int(mode), cfg.mode_timeout_s)
        except Cia402Error as exc:
            raise AdapterError(str(exc)) from None
        if link.max_rpm < 1:
            raise AdapterError(f"{link.name}: speed limit {link.limit_m_s:g} m/s is below 1 motor rpm "
                               "(max motor speed 0x6080 is in rpm)")
        link.write(od.MAX_MOTOR_SPEED, 0, link.max_rpm)
        link.write(od.TARGET_VELOCITY, 0, 0)

    # -------------------------------------------------------- monitor callbacks

    def _on_heartbeat(self, link: DriveLink, state: int) -> None:
        link.hb_time = time.monotonic()
        link.nmt_state = state
        if self._running and state != NMT_OPERATIONAL:
            self.flag_fault(f"{link.name} left OPERATIONAL: NMT state {NMT_NAMES.get(state, state)}")

    def _on_emcy(self, link: DriveLink, err: EmcyError) -> None:
        link.emcy.append(err)
        if err.code & 0xFF00:
            self.flag_fault(f"{link.name}: EMCY 0x{err.code:04X} ({err.get_desc() or 'unknown'}), "
                            f"error register 0x{err.register:02X}")

    def _on_tpdo1(self, link: DriveLink, data: bytearray) -> None:
        if len(data) < od.TPDO1_STRUCT.size:
            self.flag_fault(f"{link.name}: TPDO1 of {len(data)} bytes, expected {od.TPDO1_STRUCT.size}")
            return
        link.statusword, link.position = od.TPDO1_STRUCT.unpack_from(data)
        if self._running:
            try:
                state = cia402.decode(link.statusword)
            except Cia402Error as exc:
                self.flag_fault(f"{link.name}: {exc}")
                return
            if state is not State.OPERATION_ENABLED:
                self.flag_fault(f"{link.name} left OPERATION ENABLED: {state.value} "
                                f"(statusword 0x{link.statusword:04X})")

    def _on_tpdo2(self, link: DriveLink, data: bytearray) -> None:
        if len(data) >= od.TPDO2_STRUCT.size:
            (link.velocity,) = od.TPDO2_STRUCT.unpack_from(data)

    def _watch(self) -> None:
        limit = self.cfg.drive_heartbeat_timeout_ms / 1000.0
        loop_limit = self.cfg.loop_timeout_periods * self.dt
        while not self._watch_stop.wait(min(limit / 4, loop_limit / 4, 0.01)):
            now = time.monotonic()
            for link in self.links:
                if link.hb_time is not None and now - link.hb_time > limit:
                    self.flag_fault(f"{link.name}: heartbeat lost (none for {1000 * (now - link.hb_time):.0f} ms, "
                                    f"limit {self.cfg.drive_heartbeat_timeout_ms} ms)")
            last = self._last_command
            if (self._running and not self._stopping and not self.loop_stalled and last is not None
                    and now - last > loop_limit):
                self._loop_stall(now - last)

    def _loop_stall(self, idle_s: float) -> None:
        """The control loop stopped commanding: fault, end our heartbeat, quick stop every drive (watchdog thread).

        The heartbeat goes first (it cannot block): if this thread then blocks
        in a send, the drives' heartbeat consumers (0x1016) still trip and the
        drives stop themselves (0x6007). Under the send lock, so no command of
        a loop waking up can slip in after the quick stop.
        """
        with self._send_lock:
            if self.loop_stalled or self._stopping:
                return
            self.loop_stalled = True
            n = self.cfg.loop_timeout_periods
            self.flag_fault(f"control loop stalled: no command for {1000 * idle_s:.0f} ms (limit {n} control "
                            f"periods, {1000 * n * self.dt:.0f} ms); quick stop sent, heartbeat ended")
            if self._hb_task is not None:
                self._hb_task.stop()
            try:
                self._send_rpdos(int(Command.QUICK_STOP), np.zeros(self.n_cables))
            except SafetyStop:
                pass  # flagged as a bus error; the drives stop on their heartbeat consumers

    # ------------------------------------------------------------ the Winches API

    def _enable(self) -> None:
        if not self._connected:
            raise SafetyStop("winches enabled before connect()")
        cfg = self.cfg
        try:
            self._started = True
            for link in self.links:
                link.node.nmt.send_command(0x01)  # NMT start
            deadline = time.monotonic() + cfg.boot_timeout_s
            for link in self.links:
                while link.nmt_state != NMT_OPERATIONAL:
                    if time.monotonic() >= deadline:
                        state = NMT_NAMES.get(link.nmt_state, link.nmt_state)
                        raise SafetyStop(f"{link.name} did not report OPERATIONAL within {cfg.boot_timeout_s:g} s "
                                         f"of NMT start (heartbeat says {state})")
                    time.sleep(0.002)
            timeouts = cia402.Timeouts(state=cfg.state_timeout_s, mode=cfg.mode_timeout_s)
            self._check_fault()
            for link in self.links:
                seen = cia402.drive_to(link, State.OPERATION_ENABLED, timeouts, reset_faults=cfg.reset_faults)
                self._note("INFO", f"{link.name}: OPERATION ENABLED (statuswords "
                                   f"{' '.join(f'0x{s:04X}' for s in seen)})")
                self._check_fault()  # a fault seen meanwhile: enable no further drive
        except Cia402Error as exc:
            raise SafetyStop(f"enable failed: {exc}") from None
        except AdapterError as exc:
            raise SafetyStop(f"enable failed: {exc}") from None
        if self.fault is not None:
            raise SafetyStop(self.fault)
        self._last_command = time.monotonic()  # the loop watchdog is armed from here
        self._running = True
        self.flush()

    def _check_fault(self) -> None:
        if self.fault is not None:
            raise SafetyStop(self.fault)

    def stop(self) -> None:
        """The safe stop (see :meth:`_disable`); its first frame, target 0, is a quick stop, not ENABLE OPERATION."""
        self._stopping = True
        super().stop()

    def _send(self, cable_velocities: np.ndarray) -> None:
        if self._stopping or not self._running:
            # the stop's zero command: quick stop with target 0, which enables no drive, whatever its
            # state (one a failed enable left in READY TO SWITCH ON or SWITCHED ON goes to SWITCH ON
            # DISABLED; one in QUICK STOP ACTIVE stays there)
            self._send_rpdos(int(Command.QUICK_STOP), np.zeros(self.n_cables))
        else:
            with self._send_lock:
                if self.loop_stalled:
                    raise SafetyStop(self.fault or "control loop stalled")
                self._send_rpdos(int(Command.ENABLE_OPERATION), cable_velocities)
                self._last_command = time.monotonic()
        self.flush()

    def _send_rpdos(self, controlword: int, cable_velocities: np.ndarray) -> None:
        counts = np.rint(cable_velocities * self._signs / self._m_per_count).astype(np.int64)
        np.clip(counts, -self._limit_counts, self._limit_counts, out=counts)
        pack = od.RPDO1_STRUCT.pack
        send = self.network.send_message
        try:
            for cob, c in zip(self._rpdo_cobs, counts.tolist()):
                send(cob, pack(controlword, c))
            if self.csv:
                send(0x80, b"")  # SYNC: the drives act on the new targets and answer with TPDOs
        except Exception as exc:  # noqa: BLE001 - any failure to send is a bus error: stop
            reason = f"CAN bus error while sending: {type(exc).__name__}: {exc}"
            self.flag_fault(reason)
            raise SafetyStop(reason) from None

    def _read(self) -> WinchState:
        lengths, velocities = np.empty(self.n_cables), np.empty(self.n_cables)
        for i, link in enumerate(self.links):
            pos = link.position if self._running and link.position is not None else link.read(od.POSITION_ACTUAL)
            vel = link.velocity if self._running and link.velocity is not None else link.read(od.VELOCITY_ACTUAL)
            lengths[i], velocities[i] = link.length(pos), link.speed(vel) + 0.0
        return WinchState(self.clock.now(), lengths, velocities)

    def check(self) -> list[DriveReport]:
        """Each drive's state, encoder length and errors, read by SDO; moves nothing."""
        reports = []
        for link in self.links:
            sw = link.read(od.STATUSWORD)
            try:
                state = cia402.decode(sw).value
            except Cia402Error:
                state = "UNKNOWN"
            pos, vel = link.read(od.POSITION_ACTUAL), link.read(od.VELOCITY_ACTUAL)
            reports.append(DriveReport(
                cable=link.cable, node_id=link.cfg.node_id,
                nmt_state=str(NMT_NAMES.get(link.nmt_state, link.nmt_state)), state=state, statusword=sw,
                mode_display=link.read(od.MODES_DISPLAY), position_counts=pos, length_m=link.length(pos),
                velocity_m_s=link.speed(vel) + 0.0, error_code=link.read(od.ERROR_CODE),
                error_register=link.read(od.ERROR_REGISTER), emcy=[str(e) for e in link.emcy],
            ))
        return reports

    def _disable(self) -> None:
        """The safe stop: quick stop, wait until stopped, disable voltage, PRE-OPERATIONAL, release the bus.

        Every step runs, even when one fails or is interrupted (a second
        Ctrl-C): failures are collected and raised at the end as an
        AdapterError; an interrupt (KeyboardInterrupt, SystemExit) is
        re-raised at the end, after the last step. When a step failed, the
        drives' heartbeat consumers stay on: when our heartbeat ends they stop
        themselves (0x6007).
        """
        if self._closed:
            return
        self._closed = True
        self._running = False
        self._stopping = True
        reason = self.fault or "end of run"
        self.stop_reason = reason
        errors: list[str] = []
        interrupt: BaseException | None = None

        def attempt(what: str, fn: Callable[[], None]) -> None:
            nonlocal interrupt
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - every step of a stop is tried; failures are reported
                errors.append(f"{what}: {type(exc).__name__}: {exc}")
            except BaseException as exc:  # noqa: BLE001 - an interrupt must not cut the stop short
                errors.append(f"{what}: interrupted ({type(exc).__name__})")
                interrupt = interrupt or exc

        if self._started:
            zeros = np.zeros(self.n_cables)
            attempt("quick stop", lambda: self._send_rpdos(int(Command.QUICK_STOP), zeros))
            attempt("waiting for the drives to stop", self._wait_stopped)
            attempt("disable voltage", lambda: self._send_rpdos(int(Command.DISABLE_VOLTAGE), zeros))
            attempt("NMT pre-operational", lambda: self.network.nmt.send_command(0x80))
        consumers_on = bool(errors)
        if self._connected and not consumers_on:
            for link in self.links:  # stop watching us before our heartbeat ends
                attempt(f"{link.name}: heartbeat consumer off",
                        lambda link=link: link.write(od.CONSUMER_HEARTBEAT, 1, 0, check=False))

        def end_threads() -> None:
            self._watch_stop.set()
            if self._watchdog is not None:
                self._watchdog.join(timeout=1.0)

        attempt("watchdog", end_threads)
        if self._hb_task is not None:
            self._hb_task.stop()
        level = "INFO" if self.fault is None and not errors else "WARNING"
        self._note(level, f"safe stop ({reason}): target velocity 0, quick stop, voltage disabled"
                          + (f"; failed: {'; '.join(errors)}" if errors else "")
                          + ("; heartbeat consumers left on: the drives react (0x6007) when our heartbeat "
                             "ends" if consumers_on and self._connected else ""))
        attempt("log", self.flush)
        attempt("disconnect", self.network.disconnect)
        if interrupt is not None:
            raise interrupt
        if errors:
            raise AdapterError(f"safe stop incomplete: {'; '.join(errors)}")

    def _wait_stopped(self) -> None:
        """Wait until every drive has stopped (quick stop done, or out of OPERATION ENABLED), drive by drive.

        A drive whose statusword or velocity cannot be read is reported and
        no longer waited for; the others still are, up to ``stop_timeout_s``.
        """
        deadline = time.monotonic() + self.cfg.stop_timeout_s
        pending = list(self.links)
        failed: list[str] = []
        step = min(self.dt, 0.01)
        while pending:
            still = []
            for link in pending:
                try:
                    sw = link.read(od.STATUSWORD)
                    try:
                        state = cia402.decode(sw)
                    except Cia402Error as exc:
                        raise AdapterError(f"{link.name}: {exc}") from None
                    moving = abs(link.speed(link.read(od.VELOCITY_ACTUAL))) >= STOPPED_M_S
                except AdapterError as exc:
                    failed.append(str(exc))
                    continue
                if state is State.QUICK_STOP_ACTIVE and moving:
                    still.append(link)
                elif state is State.OPERATION_ENABLED:
                    still.append(link)  # quick stop not taken yet
            pending = still
            if not pending or time.monotonic() >= deadline:
                break
            self.settle(step)
        problems = list(failed)
        if pending:
            problems.append(", ".join(link.name for link in pending)
                            + f" not stopped {self.cfg.stop_timeout_s:g} s after quick stop")
        if problems:
            raise SafetyStop("; ".join(problems))


# ---------------------------------------------------------------- factories


def open_network(cfg: CanopenConfig, clock: Clock) -> LoggedNetwork:
    """Open the configured python-can bus; AdapterError (exit 2) when it cannot be opened."""
    net = LoggedNetwork(time_fn=clock.now)
    try:
        net.connect(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
    except Exception as exc:  # noqa: BLE001 - python-can raises many types for a missing interface
        raise AdapterError(f"cannot open CAN interface '{cfg.interface}' channel '{cfg.channel}' at "
                           f"{cfg.bitrate} bit/s: {type(exc).__name__}: {exc}") from None
    return net


def check_cable_count(run: Any, cfg: BusSettings) -> None:
    """One drive per cable of the robot profile."""
    m = len(run.robot.geometry.exit_points_m)
    if len(cfg.drives) != m:
        raise ProfileError(f"{len(cfg.drives)} drives for {m} cables", field=f"adapters.{run.adapter}.drives")


def connect_winches(run: Any, cfg: CanopenConfig) -> CanopenWinches:
    """Open the bus and connect the winches (no camera): what ``hw check`` and :func:`create` use."""
    check_cable_count(run, cfg)
    clock = WallClock()
    net = open_network(cfg, clock)
    winches = CanopenWinches(cfg, net, clock, run.task.dt_s, run.robot.cables.max_speed_m_s)
    try:
        winches.connect()
    except BaseException:
        _quiet_stop(winches)
        raise
    return winches


def _quiet_stop(winches: CanopenWinches) -> None:
    try:
        winches.stop()
    except Exception:  # noqa: BLE001 - the connect error is the one to report
        pass


def create(run: Any, cfg: CanopenConfig) -> Backend:
    """The ``canopen`` backend: these winches plus the camera of the adapter ``cfg.camera``."""
    from cdprctl import adapter

    if cfg.camera is None:
        raise ProfileError("the canopen winches have no camera: name the camera adapter here",
                           field=f"adapters.{run.adapter}.camera")
    cam_backend = adapter.create(run, cfg.camera)
    try:
        winches = connect_winches(run, cfg)
    except BaseException:
        cam_backend.close()
        raise
    use_origin = getattr(cam_backend.camera, "use_time_origin", None)
    if use_origin is not None:  # one time base for the whole log: the winches' clock
        use_origin(winches.clock.origin)
    return Backend(name=run.adapter, winches=winches, camera=cam_backend.camera, clock=winches.clock,
                   truth=None, parts=[cam_backend])


def check(run: Any) -> list[DriveReport]:
    """``cdprctl hw check``: connect to the run's adapter (canopen or hil), report every drive, move nothing."""
    from cdprctl import adapter

    cfg = adapter.resolve_config(run.robot.adapters, run.adapter)
    kind = getattr(cfg, "kind", None)
    if kind == "hil":
        from .hil import create as create_hil

        backend = create_hil(run, cfg)
        winches = backend.winches
        closer: Callable[[], None] = backend.close
    elif kind == "canopen":
        winches = connect_winches(run, cfg)
        closer = winches.stop
    else:
        raise ProfileError(f"adapter '{run.adapter}' is of kind '{kind}', not a CAN backend (canopen or hil)",
                           field="--adapter")
    try:
        assert isinstance(winches, CanopenWinches)
        return winches.check()
    finally:
        closer()
