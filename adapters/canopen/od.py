"""The object dictionary of a CiA 402 velocity drive, as this backend uses it (built in code).

The emulated drives serve it; the master reads and writes the same entries.
Only what the backend touches is in it: identity, error register, heartbeat
producer and consumer, one RPDO and two TPDOs with their mappings, and the
402 objects of the velocity modes (max motor speed 0x6080 in rpm, as CiA 402
defines it, interpolation time period 0x60C2), of the quick stop (0x605A,
0x6085) and of the reaction to a lost master (0x6007); the communication
cycle period 0x1006; optionally the SI unit of velocity 0x60A9.
"""

from __future__ import annotations

import struct

from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

DEVICE_TYPE_402 = 0x00020192  # CiA 402 servo drive (profile 402 in the low 16 bits)

DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COMM_CYCLE_PERIOD = 0x1006
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
RPDO1_COMM, RPDO1_MAP = 0x1400, 0x1600
TPDO1_COMM, TPDO1_MAP = 0x1800, 0x1A00
TPDO2_COMM, TPDO2_MAP = 0x1801, 0x1A01
ABORT_CONNECTION = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
QUICK_STOP_OPTION = 0x605A
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
MAX_MOTOR_SPEED = 0x6080
QUICK_STOP_DECEL = 0x6085
SI_UNIT_VELOCITY = 0x60A9
RATED_TORQUE = 0x6076  # UNSIGNED32, mN·m (CiA 402)
TORQUE_ACTUAL = 0x6077  # INTEGER16, per mille of the rated torque (CiA 402)
INTERPOLATION_PERIOD = 0x60C2
TARGET_VELOCITY = 0x60FF
SUPPORTED_MODES = 0x6502

#: Value formats of the entries read and written with SDO (struct codes, little endian).
FORMATS: dict[tuple[int, int], str] = {
    (DEVICE_TYPE, 0): "<I",
    (ERROR_REGISTER, 0): "<B",
    (CONSUMER_HEARTBEAT, 1): "<I",
    (PRODUCER_HEARTBEAT, 0): "<H",
    (ABORT_CONNECTION, 0): "<h",
    (ERROR_CODE, 0): "<H",
    (CONTROLWORD, 0): "<H",
    (STATUSWORD, 0): "<H",
    (MODES_OF_OPERATION, 0): "<b",
    (MODES_DISPLAY, 0): "<b",
    (POSITION_ACTUAL, 0): "<i",
    (VELOCITY_ACTUAL, 0): "<i",
    (MAX_MOTOR_SPEED, 0): "<I",
    (TARGET_VELOCITY, 0): "<i",
    (SUPPORTED_MODES, 0): "<I",
    (COMM_CYCLE_PERIOD, 0): "<I",
    (QUICK_STOP_OPTION, 0): "<h",
    (QUICK_STOP_DECEL, 0): "<I",
    (SI_UNIT_VELOCITY, 0): "<I",
    (RATED_TORQUE, 0): "<I",
    (TORQUE_ACTUAL, 0): "<h",
    (INTERPOLATION_PERIOD, 1): "<B",
    (INTERPOLATION_PERIOD, 2): "<b",
}

#: PDO mapping entries (index << 16 | subindex << 8 | bits).
MAP_CONTROLWORD = CONTROLWORD << 16 | 16
MAP_TARGET_VELOCITY = TARGET_VELOCITY << 16 | 32
MAP_STATUSWORD = STATUSWORD << 16 | 16
MAP_POSITION = POSITION_ACTUAL << 16 | 32
MAP_VELOCITY = VELOCITY_ACTUAL << 16 | 32
MAP_TORQUE = TORQUE_ACTUAL << 16 | 16

#: RPDO1: controlword + target velocity; TPDO1: statusword + position; TPDO2: velocity.
RPDO1_ENTRIES = (MAP_CONTROLWORD, MAP_TARGET_VELOCITY)
TPDO1_ENTRIES = (MAP_STATUSWORD, MAP_POSITION)
TPDO2_ENTRIES = (MAP_VELOCITY,)
RPDO1_STRUCT = struct.Struct("<Hi")
TPDO1_STRUCT = struct.Struct("<Hi")
TPDO2_STRUCT = struct.Struct("<i")
#: TPDO2 of a drive that reports its torque: velocity actual + torque actual value.
TPDO2_TORQUE_ENTRIES = (MAP_VELOCITY, MAP_TORQUE)
TPDO2_TORQUE_STRUCT = struct.Struct("<ih")

COB_ID_INVALID = 0x8000_0000
#: COB-ID bit 30: 1 = no RTR allowed on this PDO. Many drives set it on their TPDOs whatever is written.
COB_ID_NO_RTR = 0x4000_0000


def rpdo1_cob(node_id: int) -> int:
    """Default COB-ID of RPDO1."""
    return 0x200 + node_id


def tpdo1_cob(node_id: int) -> int:
    """Default COB-ID of TPDO1."""
    return 0x180 + node_id


def tpdo2_cob(node_id: int) -> int:
    """Default COB-ID of TPDO2."""
    return 0x280 + node_id


def pack(index: int, subindex: int, value: int) -> bytes:
    """SDO payload of an entry of :data:`FORMATS`."""
    return struct.pack(FORMATS[(index, subindex)], value)


def unpack(index: int, subindex: int, data: bytes) -> int:
    """Value of an entry of :data:`FORMATS` from its SDO payload (extra bytes ignored)."""
    fmt = FORMATS[(index, subindex)]
    return struct.unpack_from(fmt, bytes(data).ljust(struct.calcsize(fmt), b"\0"))[0]


def _var(name: str, index: int, subindex: int, data_type: int, access: str, default: int = 0) -> ODVariable:
    v = ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    return v


def _comm(name: str, index: int, cob_id: int, with_timer: bool) -> ODRecord:
    rec = ODRecord(name, index)
    rec.add_member(_var("Highest sub-index supported", index, 0, dt.UNSIGNED8, "const", 5 if with_timer else 2))
    rec.add_member(_var("COB-ID", index, 1, dt.UNSIGNED32, "rw", cob_id))
    rec.add_member(_var("Transmission type", index, 2, dt.UNSIGNED8, "rw", 255))
    if with_timer:
        rec.add_member(_var("Inhibit time", index, 3, dt.UNSIGNED16, "rw", 0))
        rec.add_member(_var("Event timer", index, 5, dt.UNSIGNED16, "rw", 0))
    return rec


def _mapping(name: str, index: int, entries: tuple[int, ...]) -> ODRecord:
    rec = ODRecord(name, index)
    rec.add_member(_var("Number of mapped objects", index, 0, dt.UNSIGNED8, "rw", len(entries)))
    for i in range(1, 9):
        rec.add_member(
            _var(f"Mapping entry {i}", index, i, dt.UNSIGNED32, "rw", entries[i - 1] if i <= len(entries) else 0)
        )
    return rec


def drive_od(
    node_id: int, si_unit_velocity: int | None = None, rated_torque_mnm: int | None = None
) -> ObjectDictionary:
    """A fresh object dictionary of a CiA 402 velocity drive with node id ``node_id``.

    ``si_unit_velocity``: the drive has 0x60A9 with this value (by default it has no such object).
    ``rated_torque_mnm``: the drive reports its torque, torque actual value 0x6077 in per mille of
    rated torque 0x6076 (mN·m), which holds this value (by default it has neither).
    """
    od = ObjectDictionary()
    od.node_id = node_id
    od.add_object(_var("Device type", DEVICE_TYPE, 0, dt.UNSIGNED32, "ro", DEVICE_TYPE_402))
    od.add_object(_var("Error register", ERROR_REGISTER, 0, dt.UNSIGNED8, "ro", 0))
    hb = ODArray("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    hb.add_member(_var("Number of entries", CONSUMER_HEARTBEAT, 0, dt.UNSIGNED8, "const", 1))
    hb.add_member(_var("Consumer heartbeat time 1", CONSUMER_HEARTBEAT, 1, dt.UNSIGNED32, "rw", 0))
    od.add_object(hb)
    od.add_object(_var("Producer heartbeat time", PRODUCER_HEARTBEAT, 0, dt.UNSIGNED16, "rw", 0))
    od.add_object(_comm("RPDO1 communication", RPDO1_COMM, rpdo1_cob(node_id), False))
    od.add_object(_mapping("RPDO1 mapping", RPDO1_MAP, RPDO1_ENTRIES))
    od.add_object(_comm("TPDO1 communication", TPDO1_COMM, tpdo1_cob(node_id), True))
    od.add_object(_mapping("TPDO1 mapping", TPDO1_MAP, TPDO1_ENTRIES))
    od.add_object(_comm("TPDO2 communication", TPDO2_COMM, tpdo2_cob(node_id), True))
    od.add_object(_mapping("TPDO2 mapping", TPDO2_MAP, TPDO2_ENTRIES))
    od.add_object(_var("Abort connection option code", ABORT_CONNECTION, 0, dt.INTEGER16, "rw", 1))
    od.add_object(_var("Error code", ERROR_CODE, 0, dt.UNSIGNED16, "ro", 0))
    od.add_object(_var("Controlword", CONTROLWORD, 0, dt.UNSIGNED16, "rw", 0))
    od.add_object(_var("Statusword", STATUSWORD, 0, dt.UNSIGNED16, "ro", 0))
    od.add_object(_var("Modes of operation", MODES_OF_OPERATION, 0, dt.INTEGER8, "rw", 0))
    od.add_object(_var("Modes of operation display", MODES_DISPLAY, 0, dt.INTEGER8, "ro", 0))
    od.add_object(_var("Position actual value", POSITION_ACTUAL, 0, dt.INTEGER32, "ro", 0))
    od.add_object(_var("Velocity actual value", VELOCITY_ACTUAL, 0, dt.INTEGER32, "ro", 0))
    od.add_object(_var("Max motor speed", MAX_MOTOR_SPEED, 0, dt.UNSIGNED32, "rw", 0x7FFF_FFFF))
    od.add_object(_var("Target velocity", TARGET_VELOCITY, 0, dt.INTEGER32, "rw", 0))
    od.add_object(_var("Communication cycle period", COMM_CYCLE_PERIOD, 0, dt.UNSIGNED32, "rw", 0))
    od.add_object(_var("Quick stop option code", QUICK_STOP_OPTION, 0, dt.INTEGER16, "rw", 2))
    od.add_object(_var("Quick stop deceleration", QUICK_STOP_DECEL, 0, dt.UNSIGNED32, "rw", 0))
    ip = ODRecord("Interpolation time period", INTERPOLATION_PERIOD)
    ip.add_member(_var("Highest sub-index supported", INTERPOLATION_PERIOD, 0, dt.UNSIGNED8, "const", 2))
    ip.add_member(_var("Interpolation time period value", INTERPOLATION_PERIOD, 1, dt.UNSIGNED8, "rw", 1))
    ip.add_member(_var("Interpolation time index", INTERPOLATION_PERIOD, 2, dt.INTEGER8, "rw", -3))
    od.add_object(ip)
    if si_unit_velocity is not None:
        od.add_object(_var("SI unit velocity", SI_UNIT_VELOCITY, 0, dt.UNSIGNED32, "rw", si_unit_velocity))
    if rated_torque_mnm is not None:
        od.add_object(_var("Motor rated torque", RATED_TORQUE, 0, dt.UNSIGNED32, "ro", rated_torque_mnm))
        od.add_object(_var("Torque actual value", TORQUE_ACTUAL, 0, dt.INTEGER16, "ro", 0))
    od.add_object(_var("Supported drive modes", SUPPORTED_MODES, 0, dt.UNSIGNED32, "ro", (1 << 2) | (1 << 8)))
    return od
