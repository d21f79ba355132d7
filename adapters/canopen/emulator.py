"""Emulated CiA 402 velocity drives: canopen ``LocalNode``s that behave like the real ones on the bus.

Each :class:`EmulatedDrive` serves the object dictionary of :mod:`.od` over
SDO, runs the 402 state machine of :mod:`.cia402` on its controlword, honours
the PDO configuration the master writes (COB-IDs, mappings, transmission
types: synchronous PDOs on SYNC, event-driven ones on their event timer),
produces its heartbeat (0x1017), watches the master's (0x1016) and, when
that heartbeat is lost, sends EMCY 0x8130 and reacts as its abort connection
option code (0x6007) says (fault, disable voltage or quick stop). It
integrates its velocity into its position; its velocity loop follows the
target through a first-order lag, capped at max motor speed (0x6080, rpm).

Time: motion advances only in :meth:`EmulatedDrive.advance` (the hil plant
calls it with simulated time). Heartbeats, their monitoring and slow
transitions run in wall time, as on a real drive.

Quick stop: the drive brakes on the deceleration 0x6085 (counts/s²; with
0x6085 = 0 on the first-order lag ``quick_stop_tau``), then, as its quick
stop option code 0x605A says, goes to SWITCH ON DISABLED (1-4) or stays in
QUICK STOP ACTIVE (5-8, where ENABLE OPERATION, transition 16, takes it back).
Every entry into a state without torque is recorded with the velocity at
that moment (:attr:`~EmulatedDrive.torque_off`).

Injectable faults: :meth:`~EmulatedDrive.inject_emcy`,
:meth:`~EmulatedDrive.stop_heartbeat`, :meth:`~EmulatedDrive.self_quick_stop`
(its own stop input), :meth:`~EmulatedDrive.drop_to_preoperational`,
:meth:`~EmulatedDrive.go_silent` (TPDOs stop, FAULT without EMCY), and the
attributes ``refuse_enable``, ``transition_delay_s``, ``ignore_mode``,
``slow_quick_stop_s`` (a quick stop that takes this long from max motor speed,
whatever 0x6085 says), ``strict_cob_id`` (TPDO COB-IDs without bit 30 are
refused, 0x06090030) and ``fixed_mapping`` (read-only PDO mappings,
0x06010002).
"""

from __future__ import annotations

import math
import struct
import threading
import time

import canopen
from canopen.sdo import SdoAbortedError

from cdprctl.simulation import lag_factors

from . import cia402, od
from .bus import LoggedNetwork
from .cia402 import State
from .scheduler import FrameScheduler, ScheduledFrame

EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard / heartbeat error
#: How long after a consumer's deadline its monitor looks (s): the deadline itself is not yet a loss.
MONITOR_SLACK_S = 0.0005
EMCY_PROTOCOL = 0x8200
_ABORT_VALUE_RANGE = 0x06090030
_ABORT_PDO_LENGTH = 0x06040042
_ABORT_NOT_MAPPABLE = 0x06040041  # CiA 301: object cannot be mapped to the PDO
_ABORT_READ_ONLY = 0x06010002
#: States in which the motor produces no torque.
_NO_TORQUE = (
    State.SWITCH_ON_DISABLED,
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.FAULT,
    State.NOT_READY_TO_SWITCH_ON,
)
_COB_ID_NO_RTR = od.COB_ID_NO_RTR


class _Pdo:
    """One PDO as the drive currently has it configured."""

    def __init__(self, comm: int, mapping: int):
        self.comm, self.mapping = comm, mapping
        self.cob_id = 0
        self.valid = False
        self.trans_type = 255
        self.event_ms = 0
        self.entries: list[tuple[int, int, int]] = []  # (index, subindex, bytes)
        self.sync_count = 0
        self.elapsed = 0.0


class EmulatedDrive(canopen.LocalNode):
    """One emulated CiA 402 drive (velocity modes 3 and 9), position and velocity in encoder counts."""

    def __init__(
        self,
        node_id: int,
        *,
        tau_s: float = 0.0,
        position_counts: float = 0.0,
        counts_per_rev: int = 4096,
        si_unit_velocity: int | None = None,
        rated_torque_mnm: int | None = None,
    ):
        super().__init__(node_id, od.drive_od(node_id, si_unit_velocity, rated_torque_mnm))
        self.rated_torque_mnm = rated_torque_mnm
        #: the motor's torque (N·m, positive in the direction of positive counts), set by what it drives
        self.torque_nm = 0.0
        self.counts_per_rev = counts_per_rev  # the drive knows its encoder: rpm <-> counts/s
        self.lock = threading.RLock()
        self.tau = tau_s
        self.quick_stop_tau = tau_s / 4  # quick stop decelerates faster than the velocity loop's lag
        self.position = float(position_counts)
        self.velocity = 0.0
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self.mode_display = 0
        self.error_code = 0
        self.error_register = 0
        self.target = 0  # the target velocity the drive acts on (counts/s)
        self.refuse_enable = False
        self.transition_delay_s = 0.0
        self.ignore_mode = False
        self.slow_quick_stop_s = 0.0
        self.strict_cob_id = False
        self.fixed_mapping = False
        self.tpdo_silent = False
        self.jammed = False  # the drum is stuck: no motion whatever the drive wants (winch_stuck)
        #: (transition number, |velocity| counts/s) at every entry into a state without torque
        self.torque_off: list[tuple[int, float]] = []
        self.heartbeat_stopped = False
        self.transitions: list[int] = []
        self._pending: tuple[float, State, int] | None = None
        self._latched: list[tuple[int, int, bytes]] | None = None
        self.master_hb_id = 0
        self.master_hb_timeout = 0.0
        self.master_hb_last: float | None = None
        self._rpdos = [_Pdo(od.RPDO1_COMM, od.RPDO1_MAP)]
        self._tpdos = [_Pdo(od.TPDO1_COMM, od.TPDO1_MAP), _Pdo(od.TPDO2_COMM, od.TPDO2_MAP)]
        self.add_read_callback(self._on_read)
        self.add_write_callback(self._on_write)
        self.sync_received = 0
        self.rpdo_received = 0
        self._reload_after: _Pdo | None = None

    # ------------------------------------------------------------ network

    def associate_network(self, network: canopen.Network) -> None:
        """Join the network: SDO server, NMT slave, SYNC, and the default PDO COB-IDs."""
        super().associate_network(network)
        network.subscribe(0x80, self._on_sync)
        for pdo in (*self._rpdos, *self._tpdos):
            self._load_pdo(pdo)

    def boot(self) -> None:
        """Power on: boot-up message, PRE-OPERATIONAL, heartbeat, then SWITCH ON DISABLED (transition 1)."""
        self.nmt.send_command(0x81)  # reset node: boot-up frame
        self.nmt.send_command(0x80)  # to PRE-OPERATIONAL; starts the heartbeat if 0x1017 is set
        with self.lock:
            self.state = State.SWITCH_ON_DISABLED
            self.transitions.append(1)

    # -------------------------------------------------------- object access

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        with self.lock:
            self._apply_pending()
            if index == 0x6041:
                return self.statusword()
            if index == 0x6061:
                return self.mode_display
            if index == 0x6064:
                return int(round(self.position))
            if index == 0x606C:
                return int(round(self.velocity / self.velocity_unit_counts()))
            if index == 0x603F:
                return self.error_code
            if index == 0x6077 and self.rated_torque_mnm:  # per mille of the rated torque, INTEGER16
                return max(-32768, min(32767, int(round(1e6 * self.torque_nm / self.rated_torque_mnm))))
            if index == 0x1001:
                return self.error_register
            if index in (0x1800, 0x1801) and subindex == 1:  # (``od`` is the entry here, not the module)
                return self._stored(index, 1) | _COB_ID_NO_RTR  # as many drives: no RTR on TPDOs
        return None

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        with self.lock:
            if index == 0x6040:
                self._controlword(struct.unpack_from("<H", data)[0])
            elif index == 0x60FF:
                if self.state is State.OPERATION_ENABLED:
                    self.target = struct.unpack_from("<i", data)[0] * self.velocity_unit_counts()
            elif index == 0x6060:
                mode = struct.unpack_from("<b", data)[0]
                if mode not in (cia402.Mode.PROFILE_VELOCITY, cia402.Mode.CYCLIC_SYNC_VELOCITY):
                    raise SdoAbortedError(_ABORT_VALUE_RANGE)
                if not self.ignore_mode:
                    self.mode_display = mode
            elif index == 0x1016 and subindex == 1:
                value = struct.unpack_from("<I", data)[0]
                self.master_hb_id = (value >> 16) & 0x7F
                self.master_hb_timeout = (value & 0xFFFF) / 1000.0
                self.master_hb_last = None  # monitoring starts with the first heartbeat
                if self.master_hb_id:
                    self.network.subscribe(0x700 + self.master_hb_id, self._on_master_heartbeat)
            elif index == 0x6007:
                if not 0 <= struct.unpack_from("<h", data)[0] <= 3:
                    raise SdoAbortedError(_ABORT_VALUE_RANGE)
            elif index == 0x1017 and self.heartbeat_stopped:
                raise SdoAbortedError(0x08000020)  # cannot be stored: this drive's heartbeat is dead
            elif index == 0x605A:
                if not 0 <= struct.unpack_from("<h", data)[0] <= 8:
                    raise SdoAbortedError(_ABORT_VALUE_RANGE)
            elif 0x1400 <= index <= 0x1A01:
                self._check_pdo_write(index, subindex, data)

    def _check_pdo_write(self, index: int, subindex: int, data: bytes) -> None:
        pdo = next((p for p in (*self._rpdos, *self._tpdos) if index in (p.comm, p.mapping)), None)
        if pdo is None:
            return
        if index == pdo.mapping and self.fixed_mapping:
            raise SdoAbortedError(_ABORT_READ_ONLY)
        if (
            index == pdo.comm
            and subindex == 1
            and pdo in self._tpdos
            and self.strict_cob_id
            and not struct.unpack_from("<I", data)[0] & _COB_ID_NO_RTR
        ):
            raise SdoAbortedError(_ABORT_VALUE_RANGE)  # this drive allows no RTR: bit 30 must be written as 1
        if index == pdo.mapping and subindex >= 1:
            entry = struct.unpack_from("<I", data)[0]
            if entry:
                try:
                    self._find_object(entry >> 16, (entry >> 8) & 0xFF)
                except SdoAbortedError:
                    raise SdoAbortedError(_ABORT_NOT_MAPPABLE) from None
        if index == pdo.mapping and subindex == 0:
            count = data[0]
            bits = sum(self._stored(pdo.mapping, i) & 0xFF for i in range(1, count + 1))
            if bits > 64:
                raise SdoAbortedError(_ABORT_PDO_LENGTH)
        self._reload_after = pdo  # the value is stored after this callback: reload in set_data

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        """Store an entry (SDO or PDO), running the drive's reaction; PDO parameters take effect at once."""
        self._reload_after = None
        super().set_data(index, subindex, data, check_writable)
        if self._reload_after is not None:
            with self.lock:
                self._load_pdo(self._reload_after)
            self._reload_after = None

    def _stored(self, index: int, subindex: int) -> int:
        """The stored value of an entry (unsigned; the read callbacks bypassed)."""
        try:
            raw = self.data_store[index][subindex]
        except KeyError:
            obj = self._find_object(index, subindex)
            raw = obj.encode_raw(obj.default)
        return int.from_bytes(raw, "little")

    def _load_pdo(self, pdo: _Pdo) -> None:
        old_cob, old_valid = pdo.cob_id, pdo.valid
        cob = self._stored(pdo.comm, 1)
        pdo.valid = not cob & od.COB_ID_INVALID
        pdo.cob_id = cob & 0x7FF
        pdo.trans_type = self._stored(pdo.comm, 2)
        pdo.event_ms = self._stored(pdo.comm, 5) if pdo in self._tpdos else 0
        n = self._stored(pdo.mapping, 0)
        pdo.entries = []
        for i in range(1, n + 1):
            e = self._stored(pdo.mapping, i)
            pdo.entries.append((e >> 16, (e >> 8) & 0xFF, (e & 0xFF) // 8))
        if pdo in self._rpdos and self.has_network():
            if old_valid and old_cob and (old_cob != pdo.cob_id or not pdo.valid):
                self.network.unsubscribe(old_cob, self._on_rpdo)
            if pdo.valid and (not old_valid or old_cob != pdo.cob_id):
                self.network.subscribe(pdo.cob_id, self._on_rpdo)

    # ------------------------------------------------------- state machine

    def statusword(self) -> int:
        """The statusword (0x6041) now."""
        sw = cia402.STATUSWORD[self.state]
        if self.state is State.OPERATION_ENABLED and abs(self.velocity - self.target) < 1.0:
            sw |= cia402.Bit.TARGET_REACHED
        return sw

    def _controlword(self, cw: int) -> None:
        prev, self.controlword = self.controlword, cw
        self._apply_pending()
        new, number = cia402.next_state(self.state, cw, prev)
        if number is None or new is self.state:
            return
        if new is State.OPERATION_ENABLED and self.refuse_enable:
            return
        if number == 16 and not 5 <= self.quick_stop_option() <= 8:
            return  # with option codes 0-4 a quick stop ends in SWITCH ON DISABLED, never back in OPERATION ENABLED
        if self.transition_delay_s > 0:
            self._pending = (time.monotonic() + self.transition_delay_s, new, number)
        else:
            self._enter(new, number)

    def _enter(self, new: State, number: int) -> None:
        if new is State.OPERATION_ENABLED and self.state is not State.OPERATION_ENABLED:
            self.target = 0  # a freshly enabled drive holds still until its first target
        if new in _NO_TORQUE and self.state not in _NO_TORQUE:
            self.torque_off.append((number, abs(self.velocity)))
        self.state = new
        self.transitions.append(number)
        if number == 15:
            self.error_code = self.error_register = 0
            self.emcy.reset()

    def _apply_pending(self) -> None:
        if self._pending is not None and time.monotonic() >= self._pending[0]:
            _, new, number = self._pending
            self._pending = None
            self._enter(new, number)

    # ------------------------------------------------------------ faults

    def inject_emcy(self, code: int, register: int = 0x01) -> None:
        """A drive fault: FAULT state (transitions 13, 14), error code 0x603F, EMCY frame."""
        with self.lock:
            self.state = State.FAULT
            self.transitions += [13, 14]
            self.error_code = code
            self.error_register = register
        self.emcy.send(code, register)

    def quick_stop_option(self) -> int:
        """Quick stop option code 0x605A."""
        return struct.unpack("<h", self.get_data(od.QUICK_STOP_OPTION, 0))[0]

    def self_quick_stop(self) -> None:
        """The drive's own quick stop input: OPERATION ENABLED to QUICK STOP ACTIVE (no command on the bus)."""
        with self.lock:
            if self.state is State.OPERATION_ENABLED:
                self._enter(State.QUICK_STOP_ACTIVE, 11)

    def drop_to_preoperational(self) -> None:
        """The drive leaves NMT OPERATIONAL by itself: PDOs stop both ways, its 402 state and motion go on."""
        self.nmt.state = "PRE-OPERATIONAL"

    def go_silent(self, code: int) -> None:
        """Its TPDOs stop (the heartbeat goes on) and it faults without sending an EMCY."""
        with self.lock:
            self.tpdo_silent = True
            if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                self._enter(State.FAULT_REACTION_ACTIVE, 13)
                self._enter(State.FAULT, 14)
            self.error_code, self.error_register = code, 0x01

    def stop_heartbeat(self) -> None:
        """The drive's heartbeat stops (and cannot be restarted)."""
        self.heartbeat_stopped = True
        self.nmt.stop_heartbeat()

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # the frame's time on the bus (python-can's virtual bus stamps it with time.time() when sent, the
        # udp_multicast bus with the kernel's time.time() of its arrival), not when this process's listener
        # thread gets to it: a real drive's consumer sees the frame on the wire
        self.master_hb_last = timestamp

    def check_master_heartbeat(self, now: float) -> None:
        """React when the master's heartbeat is missing longer than 0x1016 allows (once per loss).

        ``now`` is on the clock of the bus's frame timestamps (``time.time()`` on the virtual bus).
        """
        last = self.master_hb_last
        if (
            self.master_hb_timeout > 0
            and last is not None
            and now - last > self.master_hb_timeout
            and self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE)
        ):
            self.master_hb_last = None
            self.communication_lost()

    def communication_lost(self) -> None:
        """EMCY 0x8130, then the reaction of the abort connection option code 0x6007 (CiA 402).

        1: fault (transitions 13, 14); 2: disable voltage; 3: quick stop (from
        OPERATION ENABLED to QUICK STOP ACTIVE, which brakes and then disables;
        from the other powered states to SWITCH ON DISABLED); 0: nothing.
        """
        option = struct.unpack("<h", self.get_data(od.ABORT_CONNECTION, 0))[0]
        if option == 1:
            self.inject_emcy(EMCY_HEARTBEAT, 0x11)
            return
        with self.lock:
            self._apply_pending()
            self._pending = None  # a transition under way is overtaken by the reaction
            if option in (2, 3):
                cw = int(cia402.Command.DISABLE_VOLTAGE if option == 2 else cia402.Command.QUICK_STOP)
                new, number = cia402.next_state(self.state, cw)
                if number is not None and new is not self.state:
                    self._enter(new, number)
            self.error_code, self.error_register = EMCY_HEARTBEAT, 0x11
        self.emcy.send(EMCY_HEARTBEAT, 0x11)

    # -------------------------------------------------------------- PDOs

    def _operational(self) -> bool:
        return self.nmt.state == "OPERATIONAL"

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        pdo = self._rpdos[0]
        if not self._operational() or not pdo.valid:
            return
        need = sum(n for _, _, n in pdo.entries)
        if len(data) < need:
            self.emcy.send(EMCY_PROTOCOL + 0x10, 0x10)  # PDO not processed: length error
            return
        fields, pos = [], 0
        for index, sub, n in pdo.entries:
            fields.append((index, sub, bytes(data[pos : pos + n])))
            pos += n
        self.rpdo_received += 1
        if pdo.trans_type <= 240:
            self._latched = fields  # actuated at the next SYNC
        else:
            self._actuate(fields)

    def _actuate(self, fields: list[tuple[int, int, bytes]]) -> None:
        for index, sub, raw in fields:
            self.set_data(index, sub, raw)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self._operational():
            return
        self.sync_received += 1
        for pdo in self._tpdos:
            if pdo.valid and 1 <= pdo.trans_type <= 240:
                pdo.sync_count += 1
                if pdo.sync_count >= pdo.trans_type:
                    pdo.sync_count = 0
                    self._transmit(pdo)
        fields, self._latched = self._latched, None
        if fields is not None:
            self._actuate(fields)

    def _transmit(self, pdo: _Pdo) -> None:
        if self.tpdo_silent:
            return
        payload = b"".join(self.get_data(i, s)[:n] for i, s, n in pdo.entries)
        self.network.send_message(pdo.cob_id, payload)

    # ------------------------------------------------------------ motion

    def _quick_stop_decel(self) -> float:
        """The quick stop's deceleration (counts/s²; 0: the first-order lag instead)."""
        if self.slow_quick_stop_s > 0.0:
            return self.max_speed_counts() / self.slow_quick_stop_s
        return float(self._stored(od.QUICK_STOP_DECEL, 0)) * self.velocity_unit_counts()  # velocity units/s

    def velocity_unit_counts(self) -> float:
        """Encoder counts/s in one unit of the velocity objects (0x60FF, 0x606C; 0x6085 per second).

        Counts/s unless the drive has 0x60A9 (SI unit velocity, CiA 402 with
        the CiA 303-2 codes: bits 31-24 the power of ten, signed; 23-16 the
        numerator, 0xB5 increments or 0xB4 revolutions; 15-8 the
        denominator, 0x03 second or 0x47 minute). A unit this drive cannot
        relate to its encoder (a length, an angle) leaves its velocity
        objects in counts/s: a master must refuse such a drive before moving it.
        """
        if 0x60A9 not in self.object_dictionary:
            return 1.0
        value = self._stored(0x60A9, 0)
        power = struct.unpack("<b", bytes([value >> 24 & 0xFF]))[0]
        numerator, denominator = value >> 16 & 0xFF, value >> 8 & 0xFF
        per_numerator = {0xB5: 1.0, 0xB4: float(self.counts_per_rev)}.get(numerator)
        per_second = {0x03: 1.0, 0x47: 1.0 / 60.0}.get(denominator)
        if per_numerator is None or per_second is None:
            return 1.0
        return 10.0**power * per_numerator * per_second

    def max_speed_counts(self) -> float:
        """Max motor speed 0x6080 (rpm) as an encoder velocity (counts/s)."""
        return self._stored(od.MAX_MOTOR_SPEED, 0) * self.counts_per_rev / 60.0

    def advance(self, h: float) -> tuple[float, float]:
        """Integrate the drive over ``h`` s; returns (mean, end) velocity over the step in counts/s.

        Only OPERATION ENABLED follows the target; QUICK STOP ACTIVE brakes to
        zero and then, as 0x605A says, goes to SWITCH ON DISABLED or stays;
        every other state holds the motor at zero (brake).
        """
        with self.lock:
            self._apply_pending()
            if self.state is State.OPERATION_ENABLED:
                limit = self.max_speed_counts()
                goal = float(max(-limit, min(limit, self.target)))
            else:
                goal = 0.0
            v0 = self.velocity
            decel = self._quick_stop_decel() if self.state is State.QUICK_STOP_ACTIVE else 0.0
            tau = {State.OPERATION_ENABLED: self.tau, State.QUICK_STOP_ACTIVE: self.quick_stop_tau}.get(self.state, 0.0)
            if decel > 0.0 and h > 0.0:  # a linear ramp to zero
                t_stop = abs(v0) / decel
                if t_stop >= h:
                    v_end = v0 - math.copysign(decel * h, v0)
                    v_mean = 0.5 * (v0 + v_end)
                else:
                    v_end, v_mean = 0.0, 0.5 * v0 * t_stop / h
            elif tau > 0.0 and h > 0.0:
                decay, mean_factor = lag_factors(h, tau)
                v_end = goal + (v0 - goal) * decay
                v_mean = goal + (v0 - goal) * mean_factor
            else:
                v_end = v_mean = goal
            if self.jammed:  # the drum stands still whatever the drive wants (winch_stuck)
                v_end = v_mean = 0.0
            self.position += v_mean * h
            self.velocity = v_end
            if self.state is State.QUICK_STOP_ACTIVE and abs(v_end) < 1.0:
                self.velocity = 0.0
                if not 5 <= self.quick_stop_option() <= 8:  # 1-4: the drive disables itself once stopped
                    self._enter(State.SWITCH_ON_DISABLED, 12)
            due = [p for p in self._tpdos if p.valid and p.trans_type >= 254 and p.event_ms > 0]
        for pdo in due:
            pdo.elapsed += h
            if pdo.elapsed + 1e-9 >= pdo.event_ms / 1000.0:
                pdo.elapsed = 0.0
                if self._operational():
                    self._transmit(pdo)
        return v_mean, v_end


class DrivesNetwork(LoggedNetwork):
    """The emulated drives' side of the bus: their heartbeats from one shared thread (:mod:`.scheduler`),
    sent and counted through :meth:`send_message` as any other frame of theirs."""

    def __init__(self) -> None:
        super().__init__(record=False)
        self._scheduler = FrameScheduler(self.send_message, self._report_error)

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> ScheduledFrame:  # type: ignore[override]
        """Send a frame every ``period`` s from the shared thread."""
        return self._scheduler.add(can_id, data, period)

    def disconnect(self) -> None:
        """Stop the heartbeats, then disconnect."""
        self._scheduler.close()
        super().disconnect()


class DriveBus:
    """Emulated drives on one python-can bus (``virtual`` by default), with a wall-time monitor thread.

    The monitor checks each drive's master-heartbeat consumer: it wakes when the earliest consumer would
    time out (the last heartbeat plus 0x1016's time), at least every quarter of the shortest consumer time
    (to see one set or started meanwhile) and every ``monitor_period_s``, not every few milliseconds: a
    thread that wakes less takes the interpreter (and, in the drives' own process, the processor) less.
    ``bus_options`` go to the bus (``port`` of ``udp_multicast``).
    """

    def __init__(
        self,
        channel: str,
        drives: list[EmulatedDrive],
        interface: str = "virtual",
        monitor_period_s: float = 0.05,
        **bus_options: object,
    ):
        self.network = DrivesNetwork()
        self.network.connect(interface=interface, channel=channel, **bus_options)
        self.drives = {d.id: d for d in drives}
        for d in drives:
            self.network.add_node(d)
        self._period = monitor_period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._monitor, name="drive-emulator", daemon=True)
        self._thread.start()

    def boot(self) -> None:
        """Power every drive on."""
        for d in self.drives.values():
            d.boot()

    def _monitor(self) -> None:
        wait = self._period
        while not self._stop.wait(wait):
            now = time.time()  # the clock of the frames' timestamps
            due = now + self._period
            for d in self.drives.values():
                try:
                    d.check_master_heartbeat(now)
                except Exception:  # noqa: BLE001 - a send on a closing bus; the drive just goes quiet
                    pass
                limit, last = d.master_hb_timeout, d.master_hb_last
                if limit > 0:
                    due = min(due, now + limit / 4 if last is None else last + limit + MONITOR_SLACK_S)
            wait = max(MONITOR_SLACK_S, due - time.time())

    def close(self) -> None:
        """Stop the monitor, the heartbeats and the bus."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for d in self.drives.values():
            d.nmt.stop_heartbeat()
        self.network.disconnect()
