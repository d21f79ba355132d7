"""The master's side of the drives: SDO access per drive and the drive set's per-drive constants.

:class:`DriveLink` is one drive: SDO reads and writes that fail as one-line
:class:`~cdprctl.errors.AdapterError`\\ s naming the drive and the object,
the unit conversions of its winch, and the live values its PDOs and
heartbeat bring. :class:`DriveSet` is the drives of one robot in cable order
with what every command needs (directions, metres per count, limits,
RPDO COB-IDs) built once, as arrays.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from cdprctl.errors import AdapterError

from . import od
from .cia402 import State
from .config import DriveConfig

NMT_OPERATIONAL = 5
NMT_PRE_OPERATIONAL = 127
NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}

#: SDO abort codes this backend tells apart (CiA 301).
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000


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
        return (
            self.state not in (State.FAULT.value, State.FAULT_REACTION_ACTIVE.value)
            and not self.error_code
            and not self.error_register
            and not self.emcy
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {**asdict(self), "ok": self.ok}


class DriveLink:
    """The master's side of one drive: SDO access (a :class:`~.cia402.DriveAccess`) and its live state."""

    def __init__(
        self,
        node: canopen.RemoteNode,
        cable: int,
        cfg: DriveConfig,
        sdo_timeout_s: float,
        limit_m_s: float | None = None,
    ):
        self.node, self.cable, self.cfg = node, cable, cfg
        self.name = f"drive {cfg.node_id} (cable {cable})"
        node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        node.sdo.MAX_RETRIES = 1
        self.sdo_timeout = sdo_timeout_s
        self.m_per_count = cfg.m_per_count
        self.sign = float(cfg.direction)
        #: drive velocity units per count/s (0x60A9; 1 = the velocity objects are in counts/s)
        self.velocity_scale = 1.0
        #: the cable's speed limit: the drive's, or the robot's if lower (m/s)
        self.limit_m_s = cfg.speed_limit_m_s if limit_m_s is None else min(cfg.speed_limit_m_s, limit_m_s)
        #: largest |target| sent (counts/s): rounded down, so never above the limit
        self.limit_counts = _floor_within(self.limit_m_s, self.m_per_count)
        #: max motor speed 0x6080 (rpm, as CiA 402 defines it), rounded down: never above the limit
        self.max_rpm = _floor_within(cfg.motor_rpm(self.limit_m_s), 1.0)
        self.statusword: int | None = None
        self.position: int | None = None
        #: (run-clock time the last TPDO1 arrived, its position): when the position was sampled (the SYNC, in
        #: csv), one attribute so that another thread reads the pair whole
        self.position_sample: tuple[float, int] | None = None
        self.velocity: int | None = None
        #: cable tension (N) per unit of torque actual value 0x6077, None: the drive reports no torque
        self.tension_per_unit: float | None = None
        #: whether TPDO2 carries 0x6077 (else it is read by SDO, never in the loop's steady state)
        self.torque_in_pdo = False
        #: the last torque actual value 0x6077 from TPDO2 (per mille of the rated torque)
        self.torque: int | None = None
        self.hb_time: float | None = None
        self.nmt_state: int | None = None
        self.emcy: list[EmcyError] = []
        #: TPDO1 frames received (the loop's TPDO watchdog compares it period to period)
        self.tpdo_count = 0
        self.tpdo2_count = 0  #: TPDO2 frames received

    # SDO access; an SDO failure is an AdapterError naming the drive and the object
    def _upload(self, index: int, subindex: int, *, missing_ok: bool = False) -> bytes | None:
        """The object's bytes; None when ``missing_ok`` and the drive answers "object does not exist"."""
        try:
            return bytes(self.node.sdo.upload(index, subindex))
        except SdoCommunicationError:
            raise AdapterError(
                f"{self.name} does not answer (SDO read 0x{index:04X}:{subindex} got no reply "
                f"within {self.sdo_timeout:g} s): check power, wiring, node id and bit rate"
            ) from None
        except SdoAbortedError as exc:
            if missing_ok and exc.code == ABORT_NO_OBJECT:
                return None
            raise AdapterError(f"{self.name}: SDO read 0x{index:04X}:{subindex} refused: {exc}") from None
        except can.CanError as exc:
            raise AdapterError(f"CAN bus error reading {self.name}: {exc}") from None

    def _download(self, index: int, subindex: int, data: bytes, shown: str, *, abort_ok: bool = False) -> int | None:
        """Write the object's bytes (``shown`` names the value in errors); the abort code when ``abort_ok``."""
        try:
            self.node.sdo.download(index, subindex, data)
        except SdoCommunicationError:
            raise AdapterError(
                f"{self.name} does not answer (SDO write 0x{index:04X}:{subindex} got no reply "
                f"within {self.sdo_timeout:g} s)"
            ) from None
        except SdoAbortedError as exc:
            if abort_ok:
                return int(exc.code)
            raise AdapterError(
                f"{self.name}: SDO write of {shown} to 0x{index:04X}:{subindex} refused: {exc}"
            ) from None
        except can.CanError as exc:
            raise AdapterError(f"CAN bus error writing {self.name}: {exc}") from None
        return None

    def read(self, index: int, subindex: int = 0) -> int:
        """Read an object by SDO."""
        data = self._upload(index, subindex)
        assert data is not None
        return od.unpack(index, subindex, data)

    def read_optional(self, index: int, subindex: int = 0) -> int | None:
        """Read an object the drive may lack: None when it answers "object does not exist"."""
        data = self._upload(index, subindex, missing_ok=True)
        return None if data is None else od.unpack(index, subindex, data)

    def write(self, index: int, subindex: int, value: int, *, check: bool = True) -> None:
        """Write an object by SDO and, if ``check``, read it back."""
        self._download(index, subindex, od.pack(index, subindex, value), str(value))
        if check:
            back = self.read(index, subindex)
            if back != value:
                raise AdapterError(f"{self.name}: 0x{index:04X}:{subindex} reads {back} after writing {value}")

    def read_raw(self, index: int, subindex: int) -> int:
        """Read an unsigned PDO parameter by SDO."""
        data = self._upload(index, subindex)
        assert data is not None
        return int.from_bytes(data, "little")

    def write_raw(self, index: int, subindex: int, value: int, size: int, *, ignore: int = 0) -> None:
        """Write a PDO parameter by SDO and read it back (bits in ``ignore`` may read back either way)."""
        self._download(index, subindex, value.to_bytes(size, "little"), f"0x{value:X}")
        self._check_raw(index, subindex, value, ignore)

    def write_optional_raw(self, index: int, subindex: int, value: int, size: int) -> int | None:
        """Write a PDO parameter by SDO and read it back; returns the abort code of a refused write, else None."""
        code = self._download(index, subindex, value.to_bytes(size, "little"), f"0x{value:X}", abort_ok=True)
        if code is None:
            self._check_raw(index, subindex, value, 0)
        return code

    def _check_raw(self, index: int, subindex: int, value: int, ignore: int) -> None:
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

    def speed(self, velocity: int) -> float:
        """Cable velocity (m/s) of a drive velocity (0x606C, in the drive's velocity unit)."""
        return self.sign * (velocity / self.velocity_scale) * self.m_per_count

    def velocity_units(self, cable_speed_m_s: float) -> float:
        """The drive velocity (unsigned, in its velocity unit) of a cable speed."""
        return cable_speed_m_s / self.m_per_count * self.velocity_scale


def _floor_within(value: float, unit: float) -> int:
    """The largest n with n · unit <= value (floor, guarded against rounding up in floating point)."""
    n = int(math.floor(value / unit))
    while n > 0 and n * unit > value:
        n -= 1
    return n


#: CiA 303-2 unit codes of 0x60A9 this backend converts from.
UNIT_INCREMENTS, UNIT_REVOLUTION, UNIT_SECOND, UNIT_MINUTE = 0xB5, 0xB4, 0x03, 0x47


def velocity_scale(si_unit: int, counts_per_rev: int, name: str) -> float:
    """Drive velocity units per encoder count/s for an SI unit velocity 0x60A9 value.

    0x60A9 holds (CiA 402 / CiA 303-2) the prefix exponent in bits 31-24
    (signed), the numerator unit in 23-16 and the denominator unit in 15-8.
    Increments per second (``inc/s``) and revolutions per minute (``rpm``),
    with any prefix, convert; any other unit is refused with an
    :class:`AdapterError` naming the drive.
    """
    prefix = (si_unit >> 24) & 0xFF
    prefix = prefix - 256 if prefix >= 128 else prefix
    num, den = (si_unit >> 16) & 0xFF, (si_unit >> 8) & 0xFF
    if num == UNIT_INCREMENTS and den == UNIT_SECOND:
        return 10.0**-prefix
    if num == UNIT_REVOLUTION and den == UNIT_MINUTE:
        return 60.0 / counts_per_rev * 10.0**-prefix
    raise AdapterError(
        f"{name}: SI unit velocity 0x60A9 = 0x{si_unit:08X} (unit 0x{num:02X}/0x{den:02X}, prefix "
        f"10^{prefix}) is neither increments/s nor revolutions/min: set the drive's velocity unit "
        "to one of them"
    )


def interpolation_period(dt: float) -> tuple[int, int]:
    """0x60C2 (value, index) with value · 10^index = dt s exactly, value <= 255; ValueError if none is."""
    for exponent in (-3, -2, -1, 0, -4, -5, -6):
        value = round(dt / 10.0**exponent)
        if 1 <= value <= 255 and abs(value * 10.0**exponent - dt) <= 1e-9 * max(dt, 1e-9):
            return value, exponent
    raise ValueError(f"control period {dt:g} s has no interpolation time period 0x60C2 (value · 10^index)")


class DriveSet:
    """The drives of one robot, in cable order, with the per-drive constants of every command built once."""

    def __init__(self, links: list[DriveLink]):
        self.links = links
        self.refresh()

    def refresh(self) -> None:
        """Rebuild the command constants (after configuration has read each drive's velocity unit)."""
        links = self.links
        self.signs = np.array([link.sign for link in links])
        self.m_per_count = np.array([link.m_per_count for link in links])
        self.limit_counts = np.array([link.limit_counts for link in links], dtype=np.int64)
        scales = np.array([link.velocity_scale for link in links])
        #: drive velocity units per count/s; None when every drive counts in counts/s
        self.velocity_scale = None if np.all(scales == 1.0) else scales
        self.rpdo_cobs = [od.rpdo1_cob(link.cfg.node_id) for link in links]

    def __iter__(self) -> Iterator[DriveLink]:
        return iter(self.links)

    def __len__(self) -> int:
        return len(self.links)

    def __getitem__(self, i: int) -> DriveLink:
        return self.links[i]

    def targets(self, cable_velocities: np.ndarray) -> list[int]:
        """Target velocities (drive units) of cable velocities: rounded, clipped to each drive's limit."""
        counts = np.rint(cable_velocities * self.signs / self.m_per_count).astype(np.int64)
        np.clip(counts, -self.limit_counts, self.limit_counts, out=counts)
        if self.velocity_scale is not None:  # a drive in other units: its target in them, never above the limit
            return np.trunc(counts * self.velocity_scale).astype(np.int64).tolist()
        return counts.tolist()
