"""The winch backend on CANopen CiA 402 drives over python-can (kind ``canopen``): :class:`CanopenWinches`.

Per cable one drive. Before anything is written to a run folder,
:meth:`CanopenWinches.connect` checks and configures every drive without
moving it: it must answer SDO, be a CiA 402 device, take the PDO mapping
(RPDO1: controlword + target velocity; TPDO1: statusword + position actual;
TPDO2: velocity actual), the mode (read back from 0x6061), its speed limit
(0x6080, motor rpm), its heartbeat (0x1017), the watch on ours (0x1016) and
what it does when ours is lost (0x6007) — every value read back. A failure
there is an :class:`~cdprctl.errors.AdapterError` (exit code 2, no motion).

At the start of the run :meth:`~CanopenWinches.enable` starts the nodes (NMT)
and walks the drives to OPERATION ENABLED in parallel (per step one
controlword to each, then one wait for all), each transition checked against
``state_timeout_s``; a drive that does not get there, or a fault seen
meanwhile, is a safety stop. While running, the :class:`~.monitor.DriveMonitor`
flags every fault (see there); the next command raises
:class:`~cdprctl.errors.SafetyStop`. The stop (on every exit path, complete
even when interrupted) sends quick stop with target velocity 0 — a frame that
enables no drive, whatever state it is in — waits for the drives to stop,
disables the voltage, returns the nodes to PRE-OPERATIONAL and records the
reason.

The pieces: :class:`~.drives.DriveSet` (the drives and their per-drive
constants), :class:`~.monitor.Lifecycle` (one phase and the first fault
behind one lock), :class:`~.monitor.DriveMonitor` (callbacks and watchdogs);
this class is the :class:`~cdprctl.adapter.Winches` on top. The factories and
``hw check`` are in :mod:`.backend`.

Every frame sent and received goes to ``/can/frames``, one message per
control period holding that period's frames (written from the control-loop
thread at the period's end; frames wait in :class:`~.bus.LoggedNetwork`'s
deque; :func:`can_frames` lists them back).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import canopen
import numpy as np

from cdprctl.adapter import Clock, Winches, WinchState
from cdprctl.errors import AdapterError, ProfileError, SafetyStop

from . import cia402, od
from .bus import LoggedNetwork, frame_bits
from .cia402 import Cia402Error, Command, State
from .config import ABORT_CONNECTION_CODES, BusSettings
from .drives import (
    ABORT_READ_ONLY,
    NMT_NAMES,
    NMT_OPERATIONAL,
    DriveLink,
    DriveReport,
    DriveSet,
    interpolation_period,
    velocity_scale,
)
from .monitor import STARTED, DriveMonitor, Lifecycle, Phase, emcy_text

__all__ = [
    "CAN_FRAMES_TOPIC",
    "CAN_FRAME_SCHEMA",
    "CAN_FRAMES_SCHEMA",
    "can_frames",
    "CanopenWinches",
    "DriveLink",
    "DriveReport",
    "check_cable_count",
    "check_period",
    "quiet_stop",
]

CAN_FRAMES_TOPIC = "/can/frames"
#: One frame of a ``/can/frames`` message.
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
#: A ``/can/frames`` message: the frames sent and received since the last one (a control period's, while running).
CAN_FRAMES_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.CanFrames",
    "description": "The CAN frames the winch backend sent and received since the last message, oldest first",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "Seconds since the run start of the first frame"},
        "frames": {"type": "array", "items": CAN_FRAME_SCHEMA},
    },
    "required": ["t", "frames"],
}


def can_frames(messages: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Every frame of a log's ``/can/frames`` messages (read by :func:`cdprctl.runlog.read_messages`), in order."""
    return [frame for msg in messages.get(CAN_FRAMES_TOPIC, []) for frame in msg["frames"]]


def check_cable_count(run: Any, cfg: BusSettings) -> None:
    """One drive per cable of the robot profile."""
    m = len(run.robot.geometry.exit_points_m)
    if len(cfg.drives) != m:
        raise ProfileError(f"{len(cfg.drives)} drives for {m} cables", field=f"adapters.{run.adapter}.drives")


#: Longest wait (s) of a period's start for the drives' answers to its SYNC (csv), at most a tenth of Δt.
TPDO_WAIT_S = 0.005
#: The largest share of a control period the period's own frames may take on the bus.
MAX_PERIOD_BUS_LOAD = 0.5
#: The bit rate a bus without one in its settings (the hil robot's virtual bus) is taken to run at (bit/s).
NOMINAL_BITRATE = 1_000_000


def period_bits(cfg: BusSettings) -> int:
    """Bits on the bus per control period: each drive's RPDO1 and TPDO1/TPDO2, SYNC in csv (worst-case stuffing)."""
    n = len(cfg.drives)
    pdos = n * (frame_bits(od.RPDO1_STRUCT.size) + frame_bits(od.TPDO1_STRUCT.size) + frame_bits(od.TPDO2_STRUCT.size))
    return pdos + (frame_bits(0) if cfg.mode == "csv" else 0)


def check_period(run: Any, cfg: BusSettings) -> None:
    """Refuse, before connecting, a control period whose frames would take more than half of it on the bus.

    A shorter period could not be held: each period sends every drive an
    RPDO (and SYNC) and gets two TPDOs back. The loop's own overruns are
    counted and stopped on while running (:mod:`cdprctl.runner.period`).
    """
    dt = run.task.dt_s
    bitrate = getattr(cfg, "bitrate", NOMINAL_BITRATE)
    bits = period_bits(cfg)
    busy = bits / bitrate
    if busy > MAX_PERIOD_BUS_LOAD * dt:
        raise ProfileError(
            f"{dt * 1000:g} ms is too short for {len(cfg.drives)} drives on the CAN bus: a period's frames "
            f"({bits} bits) take {busy * 1000:.2f} ms at {bitrate} bit/s, more than {MAX_PERIOD_BUS_LOAD:.0%} "
            f"of it (at least {busy / MAX_PERIOD_BUS_LOAD * 1000:.2f} ms)",
            field="task.dt_s",
        )


def error_code_text(link: DriveLink) -> str:
    """``error code 0x603F = 0x…: name`` of a drive, read by SDO (an AdapterError when it cannot be read)."""
    return f"error code 0x603F = {emcy_text(link.read(od.ERROR_CODE))}"


def quiet_stop(winches: CanopenWinches) -> None:
    """Stop winches whose connect failed, keeping the connect error the one reported."""
    try:
        winches.stop()
    except Exception:  # noqa: BLE001 - the connect error is the one to report
        pass


class CanopenWinches(Winches):
    """ACROBOT's winches as CiA 402 drives on a canopen network (real bus or the hil virtual bus).

    ``settle(dt)`` lets time pass while the stop waits for the drives (sleep
    on hardware; the hil robot advances its simulated plant). A command is
    latched and sent at the next period's start (:meth:`start_period`).
    """

    latency_periods = 1

    def __init__(
        self,
        cfg: BusSettings,
        network: LoggedNetwork,
        clock: Clock,
        dt: float,
        robot_max_speed: float | None = None,
        settle: Callable[[float], None] = time.sleep,
    ):
        self.life = Lifecycle(clock)
        limits = np.array([d.speed_limit_m_s for d in cfg.drives])
        if robot_max_speed is not None:
            limits = np.minimum(limits, robot_max_speed)
        super().__init__(limits, len(cfg.drives))
        self.cfg, self.network, self.clock, self.dt, self.settle = cfg, network, clock, dt, settle
        self.csv = cfg.mode == "csv"
        self.drives = DriveSet([])
        self.monitor = DriveMonitor(self.drives, cfg, dt, self.life, self.flag_fault, self._loop_stall)
        self._log: Any = None
        self._frames_topic: Any = None  # /can/frames, kept from attach_log
        self._notes: list[tuple[float, str, str]] = []  # (t, level, text) for /log, written by the loop thread
        self._notes_lock = threading.Lock()
        self._hb_task: Any = None
        self._stop_from = Phase.NEW  # the phase the stop began in
        self._quick_stop_sent = False  # by the zero command of stop(): not sent again by the disable
        self._moving: list[DriveLink] = []  # drives the stop found still moving at its end
        self._unreadable: set[int] = set()  # cables whose drive the stop could not read
        self.stop_reason: str | None = None
        self._latched: np.ndarray | None = None  # the command start_period sends, cable velocities (m/s)
        self._zeros = np.zeros(self.n_cables)
        #: called after start_period's frames went out (the hil robot's lock-step settles the bus)
        self.after_send: Callable[[], None] | None = None
        network.on_error = lambda text: self.flag_fault(f"CAN bus error: {text}")

    # ------------------------------------------------------------ faults and log

    @property
    def fault(self) -> str | None:  # type: ignore[override]
        """The first fault flagged (any thread), or None."""
        return self.life.fault

    @fault.setter
    def fault(self, value: str | None) -> None:
        if value is not None:
            self.flag_fault(value)

    @property
    def fault_t(self) -> float | None:
        """Run time at which the first fault was flagged."""
        return self.life.fault_t

    @property
    def links(self) -> list[DriveLink]:
        """The drives, in cable order."""
        return self.drives.links

    def flag_fault(self, reason: str) -> bool:
        """Record a fault (any thread), once: the next command raises; the time and reason go to ``/log``.

        True when this was the first fault (the one recorded).
        """
        if self.life.flag(reason):
            self._note("ERROR", f"fault: {reason}")
            return True
        return False

    def _note(self, level: str, text: str) -> None:
        t = max(self.clock.now(), 0.0)
        with self._notes_lock:
            self._notes.append((t, level, text))

    def attach_log(self, log: Any) -> None:
        """Register ``/can/frames``; frames and notes from before the run are written at once, later ones at
        every period's end (the log's tick), and at every step of the stop."""
        self._log = log
        self._frames_topic = log.add_channel(CAN_FRAMES_TOPIC, "cdprctl.CanFrames", CAN_FRAMES_SCHEMA)
        log.every_tick(self.flush)
        self.flush()

    def flush(self) -> None:
        """Write the frames (one ``/can/frames`` message) and notes recorded since the last flush (loop thread only)."""
        log = self._log
        if log is None:
            return  # kept until a log is attached (frames are bounded by the network's deque)
        frames = self.network.drain()
        with self._notes_lock:
            notes, self._notes = self._notes, []
        if frames:
            batch = [
                {"t": t if t > 0.0 else 0.0, "id": can_id, "data": data.hex(), "dir": direction}
                for t, can_id, data, direction in frames
            ]
            t0 = batch[0]["t"]
            self._frames_topic.publish(t0, {"t": t0, "frames": batch})
        for t, level, text in notes:
            log.log(t, level, text, name="canopen")

    # ---------------------------------------------------------------- connect

    def connect(self) -> None:
        """Check and configure every drive without moving it; raises AdapterError naming the drive."""
        cfg = self.cfg
        net = self.network
        net.nmt.send_command(0x80)  # all nodes to PRE-OPERATIONAL: no PDO traffic while configuring
        self._hb_task = net.send_periodic(
            0x700 + cfg.master_node_id, bytes([NMT_OPERATIONAL]), cfg.master_heartbeat_ms / 1000.0
        )
        self.add_nodes()
        self.life.move(Phase.CONNECTED, frm=(Phase.NEW,))
        self._probe_and_configure()
        deadline = time.monotonic() + cfg.boot_timeout_s
        for link in self.links:
            while link.hb_time is None:
                if time.monotonic() >= deadline:
                    raise AdapterError(
                        f"{link.name}: no heartbeat within {cfg.boot_timeout_s:g} s after "
                        f"setting 0x1017 to {cfg.drive_heartbeat_ms} ms"
                    )
                time.sleep(0.002)
        self.start_watchdog()
        self.flush()
        if self.fault is not None:  # an EMCY or a lost heartbeat while configuring: the robot is not usable
            raise AdapterError(f"a drive faulted while connecting: {self.fault}")

    def add_nodes(self) -> None:
        """Create one remote node per drive and subscribe the monitor to it (no traffic)."""
        net = self.network
        for cable, dcfg in enumerate(self.cfg.drives, start=1):
            node = canopen.RemoteNode(dcfg.node_id, od.drive_od(dcfg.node_id))
            net.add_node(node)
            link = DriveLink(node, cable, dcfg, self.cfg.sdo_timeout_s, float(self.max_speed[cable - 1]))
            self.drives.links.append(link)
            self.monitor.subscribe(net, link)
        self.drives.refresh()

    def start_watchdog(self) -> None:
        """Start the monitor's watchdog thread (missing heartbeats, a stalled loop)."""
        self.monitor.start()

    def _probe_and_configure(self) -> None:
        for link in self.links:
            device_type = link.read(od.DEVICE_TYPE)
            if device_type & 0xFFFF != 402:
                raise AdapterError(f"{link.name}: device type 0x{device_type:08X} is not a CiA 402 drive")
            supported = link.read(od.SUPPORTED_MODES)
            mode = cia402.Mode.CYCLIC_SYNC_VELOCITY if self.csv else cia402.Mode.PROFILE_VELOCITY
            if not supported >> (int(mode) - 1) & 1:
                raise AdapterError(
                    f"{link.name}: does not support mode {int(mode)} ({mode.name}); "
                    f"supported drive modes 0x{supported:08X}"
                )
            self._configure(link, mode)
        self.drives.refresh()

    def _configure(self, link: DriveLink, mode: cia402.Mode) -> None:
        cfg, nid = self.cfg, link.cfg.node_id
        link.write(od.PRODUCER_HEARTBEAT, 0, cfg.drive_heartbeat_ms)
        link.write(od.CONSUMER_HEARTBEAT, 1, cfg.master_node_id << 16 | cfg.master_heartbeat_timeout_ms)
        link.write(od.ABORT_CONNECTION, 0, ABORT_CONNECTION_CODES[cfg.comm_loss_reaction])
        unit = link.read_optional(od.SI_UNIT_VELOCITY)
        if unit is not None:
            link.velocity_scale = velocity_scale(unit, link.cfg.counts_per_rev, link.name)
        tpdo2 = self._torque_entries(link)
        sync_type = 1 if self.csv else 255
        event_ms = 0 if self.csv else max(1, round(self.dt * 1000))
        # TPDO COB-IDs with bit 30 set (no RTR): drives that allow no RTR refuse them without it
        pdos = (
            (od.RPDO1_COMM, od.RPDO1_MAP, od.rpdo1_cob(nid), od.RPDO1_ENTRIES, False, "RPDO1"),
            (od.TPDO1_COMM, od.TPDO1_MAP, od.COB_ID_NO_RTR | od.tpdo1_cob(nid), od.TPDO1_ENTRIES, True, "TPDO1"),
            (od.TPDO2_COMM, od.TPDO2_MAP, od.COB_ID_NO_RTR | od.tpdo2_cob(nid), tpdo2, True, "TPDO2"),
        )
        for comm, mapping, cob, entries, is_tpdo, name in pdos:
            # bit 30 of an RPDO's COB-ID is the drive's to set: its read-back is ignored
            link.write_raw(comm, 1, od.COB_ID_INVALID | cob, 4, ignore=od.COB_ID_NO_RTR)  # disable (CiA 301)
            if entries is od.TPDO2_TORQUE_ENTRIES:
                try:
                    self._map(link, mapping, entries, name)
                    link.torque_in_pdo = True
                except AdapterError:  # a fixed mapping, or 0x6077 not mappable: by SDO outside the loop
                    entries = od.TPDO2_ENTRIES
            self._map(link, mapping, entries, name)
            link.write_raw(comm, 2, sync_type, 1)
            if is_tpdo:
                link.write_raw(comm, 5, event_ms, 2)
            link.write_raw(comm, 1, cob, 4, ignore=od.COB_ID_NO_RTR)
        try:
            cia402.set_mode(link, int(mode), cfg.mode_timeout_s)
        except Cia402Error as exc:
            raise AdapterError(str(exc)) from None
        if link.max_rpm < 1:
            raise AdapterError(
                f"{link.name}: speed limit {link.limit_m_s:g} m/s is below 1 motor rpm "
                "(max motor speed 0x6080 is in rpm)"
            )
        link.write(od.MAX_MOTOR_SPEED, 0, link.max_rpm)
        link.write(od.QUICK_STOP_OPTION, 0, link.cfg.quick_stop_option_code)
        link.write(od.QUICK_STOP_DECEL, 0, max(1, round(link.velocity_units(link.cfg.quick_stop_decel_m_s2))))
        if self.csv:
            try:
                value, exponent = interpolation_period(self.dt)
            except ValueError as exc:
                raise AdapterError(f"{link.name}: {exc}") from None
            link.write(od.INTERPOLATION_PERIOD, 2, exponent)
            link.write(od.INTERPOLATION_PERIOD, 1, value)
            link.write(od.COMM_CYCLE_PERIOD, 0, round(self.dt * 1e6))
        link.write(od.TARGET_VELOCITY, 0, 0)

    @staticmethod
    def _torque_entries(link: DriveLink) -> tuple[int, ...]:
        """TPDO2's entries for this drive: with torque actual value 0x6077 when the drive has it and its unit
        is known (``rated_torque_nm``, else rated torque 0x6076), the tension it converts to set on ``link``."""
        link.torque_in_pdo, link.tension_per_unit = False, None
        if link.read_optional(od.TORQUE_ACTUAL) is None:
            return od.TPDO2_ENTRIES
        rated = link.cfg.rated_torque_nm
        if rated is None:
            mnm = link.read_optional(od.RATED_TORQUE)
            if not mnm:
                return od.TPDO2_ENTRIES
            rated = mnm / 1000.0
        link.tension_per_unit = link.cfg.tension_n(rated / 1000.0)  # one per mille of the rated torque
        return od.TPDO2_TORQUE_ENTRIES

    @staticmethod
    def _map(link: DriveLink, mapping: int, entries: tuple[int, ...], name: str) -> None:
        """Map ``entries`` into a PDO, unless it maps exactly them already (a fixed, read-only mapping may)."""
        count = link.read_raw(mapping, 0) & 0xFF
        if count == len(entries) and all(link.read_raw(mapping, i) == e for i, e in enumerate(entries, start=1)):
            return
        if link.write_optional_raw(mapping, 0, 0, 1) == ABORT_READ_ONLY:
            have = [f"0x{link.read_raw(mapping, i):08X}" for i in range(1, count + 1)]
            want = [f"0x{e:08X}" for e in entries]
            raise AdapterError(
                f"{link.name}: {name} mapping 0x{mapping:04X} is read-only and maps "
                f"[{', '.join(have)}], not [{', '.join(want)}]"
            )
        for i, entry in enumerate(entries, start=1):
            link.write_raw(mapping, i, entry, 4)
        link.write_raw(mapping, 0, len(entries), 1)

    # ------------------------------------------------------------ the loop watchdog

    def _loop_stall(self, idle_s: float) -> None:
        """The control loop stopped commanding: fault, end our heartbeat, quick stop every drive (watchdog thread).

        The heartbeat goes first (it cannot block): if this thread then blocks
        in a send, the drives' heartbeat consumers (0x1016) still trip and the
        drives stop themselves (0x6007). Under the lifecycle lock, so no
        command of a loop waking up can slip in after the quick stop.
        """
        with self.life.lock:
            if self.life.move(Phase.STALLED, frm=(Phase.RUNNING,)) is None:
                return
            n = self.cfg.loop_timeout_periods
            self.flag_fault(
                f"control loop stalled: no command for {1000 * idle_s:.0f} ms (limit {n} control "
                f"periods, {1000 * n * self.dt:.0f} ms); quick stop sent, heartbeat ended"
            )
            if self._hb_task is not None:
                self._hb_task.stop()
            try:
                self._send_rpdos(int(Command.QUICK_STOP), np.zeros(self.n_cables))
            except SafetyStop:
                pass  # flagged as a bus error; the drives stop on their heartbeat consumers

    # ------------------------------------------------------------ the Winches API

    def _enable(self) -> None:
        if self.life.move(Phase.STARTING, frm=(Phase.CONNECTED,)) is None:
            raise SafetyStop(
                "winches enabled before connect()"
                if self.life.phase is Phase.NEW
                else f"winches enabled in phase {self.life.phase.value}"
            )
        cfg = self.cfg
        try:
            for link in self.links:
                link.node.nmt.send_command(0x01)  # NMT start
            deadline = time.monotonic() + cfg.boot_timeout_s
            for link in self.links:
                while link.nmt_state != NMT_OPERATIONAL:
                    if time.monotonic() >= deadline:
                        state = NMT_NAMES.get(link.nmt_state, link.nmt_state)
                        raise SafetyStop(
                            f"{link.name} did not report OPERATIONAL within {cfg.boot_timeout_s:g} s "
                            f"of NMT start (heartbeat says {state})"
                        )
                    time.sleep(0.002)
            timeouts = cia402.Timeouts(state=cfg.state_timeout_s, mode=cfg.mode_timeout_s)
            self._check_fault()
            # all drives in parallel, step by step; a fault seen meanwhile: no drive gets the next step
            seen = cia402.drive_all_to(
                self.links, State.OPERATION_ENABLED, timeouts, reset_faults=cfg.reset_faults, between=self._check_fault
            )
            for link, words in zip(self.links, seen):
                self._note(
                    "INFO", f"{link.name}: OPERATION ENABLED (statuswords {' '.join(f'0x{s:04X}' for s in words)})"
                )
        except Cia402Error as exc:
            raise SafetyStop(f"enable failed: {exc}") from None
        except AdapterError as exc:
            raise SafetyStop(f"enable failed: {exc}") from None
        self._prime_readings()
        with self.life.lock:
            self._check_fault()
            self.monitor.arm()  # the loop watchdog is armed from here: no SDO from the loop after this
            self.life.move(Phase.RUNNING, frm=(Phase.STARTING,))
        self.flush()

    def start_period(self) -> None:
        """Send the command latched in the previous period (zero in the first): RPDOs, then SYNC in csv.

        The period's first act, so the drives get their SYNC every Δt
        whatever the period's sensing costs; the command computed in a
        period acts from the next one (``latency_periods`` = 1). With a fault
        flagged nothing goes out: a safety stop naming it. Then, in csv, the
        period waits up to :data:`TPDO_WAIT_S` (at most a tenth of Δt) for
        every drive's answers to its SYNC, so that it senses the positions
        of its own start; a drive that answers later is read from its last
        TPDO (the reading's stamp says when). ``after_send`` (the hil robot's
        lock-step: wait until the bus delivered everything) replaces that
        wait.
        """
        monitor = self.monitor
        with self.life.lock:
            phase = self.life.phase
            if phase is Phase.STALLED:
                raise SafetyStop(self.fault or "control loop stalled")
            if phase is not Phase.RUNNING:
                return
            if self.fault is not None:
                self._name_error_codes()
                raise SafetyStop(self.fault)
            latched = self._latched
            before = monitor.tpdo_counts() if self.csv else None
            self._send_rpdos(int(Command.ENABLE_OPERATION), self._zeros if latched is None else latched)
            monitor.commanded()
        if self.after_send is not None:
            self.after_send()
        elif before is not None:
            monitor.await_tpdos(before, min(TPDO_WAIT_S, 0.1 * self.dt))

    def command(self, cable_velocities: np.ndarray) -> np.ndarray:
        """Check the TPDOs and name a FAULT's error code (loop thread), then latch the command as every winch checks it.

        While running, the command goes out at the next :meth:`start_period`.
        """
        if self.life.phase is Phase.RUNNING:
            self.monitor.check_tpdos()
        self._name_error_codes()
        return super().command(cable_velocities)

    def _name_error_codes(self) -> None:
        """Add the error code 0x603F (read by SDO) of each drive the monitor saw in FAULT to the fault."""
        monitor = self.monitor
        while monitor.faulted:
            link = monitor.faulted.pop(0)
            try:
                text = f"{link.name}: {error_code_text(link)}"
            except AdapterError as exc:
                text = f"{link.name}: error code 0x603F unreadable ({exc})"
            self.life.amend(text)
            self._note("ERROR", text)

    def _check_fault(self) -> None:
        if self.fault is not None:
            raise SafetyStop(self.fault)

    def stop(self) -> None:
        """The safe stop (see :meth:`_disable`); its first frame, target 0, is a quick stop, not ENABLE OPERATION."""
        prev = self.life.move(Phase.STOPPING, frm=(Phase.NEW, Phase.CONNECTED, *STARTED))
        if prev is not None:
            self._stop_from = prev
        super().stop()

    def _send(self, cable_velocities: np.ndarray) -> None:
        with self.life.lock:
            phase = self.life.phase
            if phase is Phase.RUNNING:
                self._latched = cable_velocities.copy()  # sent at the next period's start (start_period)
                return
            if phase is Phase.STALLED:
                raise SafetyStop(self.fault or "control loop stalled")
            # the stop's zero command: quick stop with target 0, which enables no drive, whatever its
            # state (one a failed enable left in READY TO SWITCH ON or SWITCHED ON goes to SWITCH ON
            # DISABLED; one in QUICK STOP ACTIVE stays there)
            self._send_rpdos(int(Command.QUICK_STOP), np.zeros(self.n_cables))
            self._quick_stop_sent = True
        self.flush()

    def _send_rpdos(self, controlword: int, cable_velocities: np.ndarray) -> None:
        pack = od.RPDO1_STRUCT.pack
        self._send_frames(
            (cob, pack(controlword, c)) for cob, c in zip(self.drives.rpdo_cobs, self.drives.targets(cable_velocities))
        )

    def _send_frames(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Send RPDO frames ``(cob_id, data)``, then SYNC in csv (the drives act on them and answer with TPDOs).

        Any failure to send is a bus error: flagged, and a SafetyStop.
        """
        send = self.network.send_message
        sent = False
        try:
            for cob, data in frames:
                send(cob, data)
                sent = True
            if self.csv and sent:
                send(0x80, b"")  # SYNC
        except Exception as exc:  # noqa: BLE001 - any failure to send is a bus error: stop
            reason = f"CAN bus error while sending: {type(exc).__name__}: {exc}"
            self.flag_fault(reason)
            raise SafetyStop(reason) from None

    def _prime_readings(self) -> None:
        """Position and velocity of every drive not yet heard from by TPDO, by SDO: before the watchdog is armed.

        From then on :meth:`_read` takes PDO values only; a drive whose
        TPDOs stop is the monitor's to flag (``tpdo_timeout_periods``).
        """
        now = self.clock.now()
        for link in self.links:
            if link.position_sample is None:
                link.position_sample = (now, link.read(od.POSITION_ACTUAL))
            if link.velocity is None:
                link.velocity = link.read(od.VELOCITY_ACTUAL)

    def _read(self) -> WinchState:
        """The latest TPDO values while running (never an SDO read then), else SDO reads; stamped when sampled.

        The reading carries the time its oldest position arrived, so that a
        calibration pairs it with the camera frame of the same instant (a
        position primed by SDO before the run: the time it was read). An SDO
        read is stamped now.
        """
        running = self.life.phase is Phase.RUNNING
        now = self.clock.now()
        stamp = now
        lengths, velocities = np.empty(self.n_cables), np.empty(self.n_cables)
        tensions: np.ndarray | None = np.empty(self.n_cables)
        for i, link in enumerate(self.links):
            if running:
                sample, vel = link.position_sample, link.velocity
                if sample is None or vel is None:  # primed before RUNNING: cannot happen
                    raise SafetyStop(f"{link.name}: no position or velocity received")
                sampled_at, pos = sample
                stamp = min(stamp, sampled_at)
            else:
                pos = link.read(od.POSITION_ACTUAL)
                vel = link.read(od.VELOCITY_ACTUAL)
            lengths[i], velocities[i] = link.length(pos), link.speed(vel) + 0.0
            if tensions is not None:
                torque = self._torque(link, running)
                if torque is None or link.tension_per_unit is None:
                    tensions = None  # unknown for one cable: unknown
                else:
                    tensions[i] = torque * link.tension_per_unit + 0.0
        return WinchState(stamp, lengths, velocities, tensions)

    @staticmethod
    def _torque(link: DriveLink, running: bool) -> int | None:
        """The drive's torque actual value 0x6077: from TPDO2 while running, by SDO otherwise; None: unknown
        (no 0x6077, or not in a TPDO while running: no SDO in the loop's steady state)."""
        if link.tension_per_unit is None:
            return None
        if running:
            return link.torque if link.torque_in_pdo else None
        return link.read(od.TORQUE_ACTUAL)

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
            reports.append(
                DriveReport(
                    cable=link.cable,
                    node_id=link.cfg.node_id,
                    nmt_state=str(NMT_NAMES.get(link.nmt_state, link.nmt_state)),
                    state=state,
                    statusword=sw,
                    mode_display=link.read(od.MODES_DISPLAY),
                    position_counts=pos,
                    length_m=link.length(pos),
                    velocity_m_s=link.speed(vel) + 0.0,
                    error_code=link.read(od.ERROR_CODE),
                    error_register=link.read(od.ERROR_REGISTER),
                    emcy=[str(e) for e in link.emcy],
                )
            )
        return reports

    # ------------------------------------------------------------ the safe stop

    def _disable(self) -> None:
        """The safe stop: quick stop, wait until stopped, disable voltage, PRE-OPERATIONAL, release the bus.

        Every step runs, even when one fails or is interrupted (a second
        Ctrl-C): failures are collected and raised at the end as an
        AdapterError; an interrupt (KeyboardInterrupt, SystemExit) is
        re-raised at the end, after the last step. When a step failed, the
        drives' heartbeat consumers stay on: when our heartbeat ends they stop
        themselves (0x6007).
        """
        if self.life.move(Phase.CLOSED, frm=(Phase.STOPPING,)) is None:
            return
        started = self._stop_from in STARTED
        connected = self._stop_from is not Phase.NEW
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

        if started:
            zeros = np.zeros(self.n_cables)
            self._moving, self._unreadable = [], set()
            if not self._quick_stop_sent:  # the zero command of stop() is the quick stop, unless it failed
                attempt("quick stop", lambda: self._send_rpdos(int(Command.QUICK_STOP), zeros))
            attempt("quick stop by SDO", self._quick_stop_by_sdo)
            attempt("waiting for the drives to stop", self._wait_stopped)
            attempt("disable voltage", self._disable_voltage)
            attempt("NMT pre-operational", lambda: self.network.nmt.send_command(0x80))
        consumers_on = bool(errors)
        if connected and not consumers_on:
            for link in self.links:  # stop watching us before our heartbeat ends
                attempt(
                    f"{link.name}: heartbeat consumer off",
                    lambda link=link: link.write(od.CONSUMER_HEARTBEAT, 1, 0, check=False),
                )
        attempt("watchdog", self.monitor.stop)
        if self._hb_task is not None:
            self._hb_task.stop()
        level = "INFO" if self.fault is None and not errors else "WARNING"
        self._note(
            level,
            f"safe stop ({reason}): target velocity 0, quick stop, voltage disabled"
            + (f"; failed: {'; '.join(errors)}" if errors else "")
            + (
                "; heartbeat consumers left on: the drives react (0x6007) when our heartbeat ends"
                if consumers_on and connected
                else ""
            ),
        )
        attempt("log", self.flush)
        attempt("disconnect", self.network.disconnect)
        if interrupt is not None:
            raise interrupt
        if errors:
            raise AdapterError(f"safe stop incomplete: {'; '.join(errors)}")

    def _by_rpdo(self, link: DriveLink) -> bool:
        """Whether RPDOs reach this drive: its heartbeat says OPERATIONAL and its TPDOs did not stop."""
        return link.nmt_state == NMT_OPERATIONAL and (link.cable - 1) not in self.monitor.silent

    def _quick_stop_by_sdo(self) -> None:
        """Quick stop by SDO to the drives RPDOs may not reach (not OPERATIONAL, or silent)."""
        problems = []
        for link in self.links:
            if not self._by_rpdo(link):
                try:
                    link.write_controlword(int(Command.QUICK_STOP))
                except AdapterError as exc:
                    problems.append(str(exc))
        if problems:
            raise SafetyStop("; ".join(problems))

    def _at_standstill(self, state: State, statusword: int, velocity_m_s: float) -> bool:
        if abs(velocity_m_s) < self.cfg.standstill_m_s:
            return True
        return (
            self.cfg.standstill_target_reached
            and state is State.QUICK_STOP_ACTIVE
            and bool(statusword & cia402.Bit.TARGET_REACHED)
        )

    def _wait_stopped(self) -> None:
        """Hold quick stop until every drive reports standstill (0x606C, by SDO), at most ``stop_timeout_s``.

        A drive still in OPERATION ENABLED did not take the quick stop: it
        gets it again by SDO. A drive whose statusword or velocity cannot be
        read is reported and no longer waited for; the others still are.
        Those still moving at the end are kept in ``_moving``: their voltage
        stays on unless ``cut_voltage_while_moving``.
        """
        cfg = self.cfg
        clock = self.clock  # the run's time: on the hil robot the plant's, which the waiting advances
        deadline = clock.now() + cfg.stop_timeout_s
        pending = list(self.links)
        failed: list[str] = []
        speeds: dict[int, float] = {}
        fault_noted: set[int] = set()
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
                    v = link.speed(link.read(od.VELOCITY_ACTUAL))
                    if state is State.FAULT and link.cable not in fault_noted:
                        fault_noted.add(link.cable)
                        self._note("WARNING", f"{link.name} in FAULT, {error_code_text(link)}")
                    if state is State.OPERATION_ENABLED:
                        link.write_controlword(int(Command.QUICK_STOP))  # not taken yet: again, by SDO
                except AdapterError as exc:
                    failed.append(str(exc))
                    self._unreadable.add(link.cable)
                    continue
                speeds[link.cable] = v
                if state is State.OPERATION_ENABLED or state is State.FAULT_REACTION_ACTIVE:
                    still.append(link)
                elif state is State.QUICK_STOP_ACTIVE and not self._at_standstill(state, sw, v):
                    still.append(link)
            pending = still
            if not pending or clock.now() >= deadline - 1e-9:
                break
            self.settle(step)
        self._moving = pending
        problems = list(failed)
        if pending:
            problems.append(
                ", ".join(f"{link.name} still moving ({abs(speeds.get(link.cable, 0.0)):.3f} m/s)" for link in pending)
                + f" {cfg.stop_timeout_s:g} s after quick stop"
            )
        if problems:
            raise SafetyStop("; ".join(problems))

    def _disable_voltage(self) -> None:
        """Disable the voltage of every drive at standstill (RPDO, or SDO where RPDOs do not reach), confirmed by SDO.

        A drive still moving keeps its voltage (and its quick stop) unless
        ``cut_voltage_while_moving``.
        """
        moving = set() if self.cfg.cut_voltage_while_moving else {link.cable for link in self._moving}
        targets = [link for link in self.links if link.cable not in moving]
        by_rpdo = [link for link in targets if self._by_rpdo(link)]
        self._send_controlword(int(Command.DISABLE_VOLTAGE), by_rpdo)
        problems = []
        for link in targets:
            if link.cable in self._unreadable and link in by_rpdo:
                continue  # reported by the wait already; the RPDO went out
            try:
                if link not in by_rpdo:
                    link.write_controlword(int(Command.DISABLE_VOLTAGE))
                state = cia402.decode(link.read(od.STATUSWORD))
                if link in by_rpdo and state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
                    link.write_controlword(int(Command.DISABLE_VOLTAGE))  # the RPDO did not reach it: by SDO
                    state = cia402.decode(link.read(od.STATUSWORD))
                if state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
                    problems.append(f"{link.name} still in {state.value} after disable voltage")
            except (AdapterError, Cia402Error) as exc:
                problems.append(str(exc))
        if moving:
            problems.append(
                ", ".join(link.name for link in self.links if link.cable in moving)
                + ": voltage left on, quick stop held (still moving; cut_voltage_while_moving is off)"
            )
        if problems:
            raise SafetyStop("; ".join(problems))

    def _send_controlword(self, controlword: int, links: list[DriveLink]) -> None:
        """One RPDO (target 0) to each of ``links``, then SYNC in csv."""
        pack = od.RPDO1_STRUCT.pack
        cobs = self.drives.rpdo_cobs
        self._send_frames((cobs[link.cable - 1], pack(controlword, 0)) for link in links)
