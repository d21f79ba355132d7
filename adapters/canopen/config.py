"""Configuration of the CAN winches (``kind: canopen``) and of the hardware-in-the-loop robot (``kind: hil``).

Both are sections under ``adapters:`` of a robot profile. Only pydantic is
imported here, so validating a profile never loads canopen.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    field_validator,
    model_serializer,
    model_validator,
)

from cdprctl_adapters.sim.config import NoiseConfig, PlantKind

NodeId = Annotated[int, Field(ge=1, le=127, description="CANopen node id, 1-127")]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Seconds = Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)]
Millis = Annotated[int, Field(ge=1, le=65535)]

#: CiA 301 bit rates (bit/s).
BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)


class DriveConfig(BaseModel):
    """One winch: its drive's node id and the mechanics between encoder counts and cable length.

    Cable length ``l = length_offset_m + direction * counts * 2π r / (gear_ratio * counts_per_rev)``
    (``counts`` = position actual value 0x6064, encoder on the motor side).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    node_id: NodeId
    drum_radius_m: PositiveFloat = Field(description="radius at which the cable leaves the drum (m)")
    gear_ratio: PositiveFloat = Field(description="motor turns per drum turn")
    counts_per_rev: Annotated[int, Field(gt=0)] = Field(description="encoder counts per motor turn")
    direction: Literal[1, -1] = Field(default=1, description="+1 if positive counts pay cable out (lengthen)")
    length_offset_m: float = Field(default=0.0, description="cable length at 0 counts (homing)")
    speed_limit_m_s: PositiveFloat = Field(
        description="cable speed limit; also written to the drive as max motor speed 0x6080, in motor rpm"
    )
    quick_stop_option_code: Annotated[int, Field(ge=0, le=8)] = Field(
        default=2,
        description="quick stop option code 0x605A, written and read back: 1-4 stop on a ramp and then "
        "go to SWITCH ON DISABLED (the drive drops its voltage itself, once stopped); 5-8 "
        "stop and stay in QUICK STOP ACTIVE, holding torque until this program disables "
        "the voltage (and let ENABLE OPERATION, transition 16, undo a quick stop the drive "
        "took itself); 2 = quick stop ramp 0x6085, then SWITCH ON DISABLED",
    )
    quick_stop_decel_m_s2: PositiveFloat = Field(
        default=1.0,
        description="quick stop deceleration 0x6085 as cable m/s² (written in the drive's velocity "
        "unit per second, counts/s² by default)",
    )
    rated_torque_nm: PositiveFloat | None = Field(
        default=None,
        description="the motor's rated torque (N·m), the unit of its torque actual value 0x6077 (per mille); "
        "none: read from 0x6076 (mN·m). A drive with 0x6077 reports the cable's tension "
        "(tension = torque · gear_ratio / drum_radius_m); without it the tension is unknown",
    )

    @model_serializer(mode="wrap")
    def _omit_unset(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        data = handler(self)
        if data.get("rated_torque_nm", 0) is None:  # added later: a config that does not set it stays the same
            del data["rated_torque_nm"]
        return data

    @property
    def m_per_count(self) -> float:
        """Cable metres per encoder count (unsigned)."""
        import math

        return 2.0 * math.pi * self.drum_radius_m / (self.gear_ratio * self.counts_per_rev)

    def tension_n(self, torque_nm: float) -> float:
        """The cable tension (N) the motor holds with ``torque_nm`` (in the direction of positive counts).

        The cable pulls its drum the way that pays it out, ``direction`` in counts; the motor holds it
        with the opposite torque, ``−direction · τ · r / gear`` (friction and inertia left out).
        """
        return -self.direction * torque_nm * self.gear_ratio / self.drum_radius_m

    def motor_rpm(self, cable_speed_m_s: float) -> float:
        """Motor speed (rpm) at a cable speed: ``v / (2π r) · gear_ratio · 60``."""
        import math

        return cable_speed_m_s / (2.0 * math.pi * self.drum_radius_m) * self.gear_ratio * 60.0


class BusSettings(BaseModel):
    """What the CAN winch backend needs besides the bus itself: drives, mode, timeouts, heartbeats."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["csv", "pv"] = Field(
        default="csv",
        description="csv: cyclic synchronous velocity (mode 9), SYNC every control period, synchronous PDOs; "
        "pv: profile velocity (mode 3), event-driven PDOs",
    )
    master_node_id: NodeId = Field(default=127, description="node id of this program's heartbeat")
    drives: list[DriveConfig] = Field(min_length=1, description="one drive per cable, in cable order")
    master_heartbeat_ms: Millis = Field(default=50, description="period of this program's heartbeat")
    master_heartbeat_timeout_ms: Millis = Field(
        default=200, description="drives fault when this program's heartbeat is missing this long (0x1016)"
    )
    drive_heartbeat_ms: Millis = Field(default=50, description="drives' heartbeat period (0x1017)")
    drive_heartbeat_timeout_ms: Millis = Field(
        default=200, description="safety stop when a drive's heartbeat is missing this long"
    )
    sdo_timeout_s: Seconds = Field(
        default=0.3, description="one SDO request; a drive that does not answer in time is reported as not answering"
    )
    boot_timeout_s: Seconds = Field(default=1.0, description="NMT start until every drive's heartbeat says OPERATIONAL")
    state_timeout_s: Seconds = Field(default=0.5, description="each CiA 402 state transition")
    mode_timeout_s: Seconds = Field(
        default=0.3, description="modes of operation display (0x6061) to show the mode written to 0x6060"
    )
    stop_timeout_s: Seconds = Field(
        default=1.0, description="the stop holds quick stop until every drive reports standstill, at most this long"
    )
    standstill_m_s: PositiveFloat = Field(
        default=1e-3, description="a drive slower than this (velocity actual 0x606C) is at standstill"
    )
    standstill_target_reached: bool = Field(
        default=False,
        description="also take the statusword's target reached bit (10) in QUICK STOP ACTIVE as "
        "standstill (for drives that set it when the quick stop is done)",
    )
    cut_voltage_while_moving: bool = Field(
        default=False,
        description="after stop_timeout_s, disable the voltage of drives still moving too (only "
        "for winches whose brake may engage on a turning drum); default: leave them "
        "in quick stop, powered, and report it",
    )
    tpdo_timeout_periods: Annotated[int, Field(ge=1, le=100)] = Field(
        default=2,
        description="TPDO watchdog: a drive whose TPDO1 has not arrived for this many control periods is a safety stop",
    )
    comm_loss_reaction: Literal["fault", "disable_voltage", "quick_stop"] = Field(
        default="quick_stop",
        description="what a drive does on its own when this program's heartbeat is lost (abort connection "
        "option code 0x6007: fault = 1, disable_voltage = 2, quick_stop = 3), written and read back",
    )
    loop_timeout_periods: Annotated[int, Field(ge=1, le=100)] = Field(
        default=3,
        description="loop watchdog: when no command was sent for this many control periods, the "
        "backend sends quick stop itself and ends its heartbeat (the drives' 0x1016 "
        "consumer then trips too)",
    )
    reset_faults: bool = Field(
        default=False,
        description="fault-reset drives found in FAULT when enabling (default: refuse, an operator looks first)",
    )

    @field_validator("drives")
    @classmethod
    def _unique_node_ids(cls, drives: list[DriveConfig]) -> list[DriveConfig]:
        seen: dict[int, int] = {}
        for i, d in enumerate(drives):
            if d.node_id in seen:
                raise ValueError(f"node id {d.node_id} is used by cables {seen[d.node_id] + 1} and {i + 1}")
            seen[d.node_id] = i
        return drives

    @model_validator(mode="after")
    def _consistent(self) -> BusSettings:
        if any(d.node_id == self.master_node_id for d in self.drives):
            raise ValueError(f"master_node_id {self.master_node_id} is also a drive's node id")
        if self.drive_heartbeat_timeout_ms <= self.drive_heartbeat_ms:
            raise ValueError("drive_heartbeat_timeout_ms must be longer than drive_heartbeat_ms")
        if self.master_heartbeat_timeout_ms <= self.master_heartbeat_ms:
            raise ValueError("master_heartbeat_timeout_ms must be longer than master_heartbeat_ms")
        return self


class CanopenConfig(BusSettings):
    """ACROBOT's winches: CiA 402 drives on a real CAN bus (any python-can interface)."""

    kind: Literal["canopen"] = "canopen"
    interface: str = Field(description="python-can interface, e.g. socketcan, pcan, kvaser")
    channel: str = Field(description="python-can channel, e.g. can0")
    bitrate: int = Field(default=1_000_000, description="bit/s")
    camera: str | None = Field(
        default=None, description="name of the adapter whose camera runs use (the winches backend has none)"
    )

    @field_validator("bitrate")
    @classmethod
    def _cia_bitrate(cls, v: int) -> int:
        if v not in BITRATES:
            raise ValueError(f"bitrate {v} is not a CiA 301 bit rate ({', '.join(map(str, BITRATES))})")
        return v

    @property
    def needs_confirmation(self) -> bool:
        """Real motion: the operator confirms before a run."""
        return True


#: 0x6007 abort connection option code of each ``comm_loss_reaction`` (CiA 402).
ABORT_CONNECTION_CODES = {"fault": 1, "disable_voltage": 2, "quick_stop": 3}

#: Faults of the bus, not of one drive.
BUS_FAULTS = ("bus_error", "rx_error")
#: Faults that fire at ``at_s`` (the others are the drive's from power-on).
TIMED_FAULTS = (
    "emcy",
    "heartbeat_stop",
    "bus_error",
    "rx_error",
    "self_quick_stop",
    "nmt_drop",
    "silent_tpdo",
    "winch_stuck",
)


class FaultSpec(BaseModel):
    """A fault the ``hil`` robot injects into one emulated drive (or into the bus)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: Literal[
        "emcy",
        "heartbeat_stop",
        "refuse_enable",
        "slow_transitions",
        "absent",
        "bus_error",
        "rx_error",
        "mode_ignored",
        "slow_quick_stop",
        "self_quick_stop",
        "nmt_drop",
        "silent_tpdo",
        "strict_cob_id",
        "fixed_mapping",
        "velocity_unit",
        "winch_stuck",
        "no_torque",
    ]
    node_id: NodeId | None = Field(default=None, description="the drive (bus_error, rx_error: none)")
    at_s: float = Field(
        default=0.0,
        ge=0,
        description="run time of emcy, heartbeat_stop, bus_error (every "
        "later send fails: bus-off), rx_error (one receive "
        "fails: a transient error), self_quick_stop (the drive's "
        "own stop input), nmt_drop (the drive goes to "
        "PRE-OPERATIONAL), silent_tpdo (its TPDOs stop and it "
        "faults without an EMCY) and winch_stuck (its drum stands "
        "still from then on: no cable paid in or out, the encoder "
        "stands still, the drive answers as before)",
    )
    code: int = Field(default=0x2310, ge=0x1000, le=0xFFFF, description="error code (emcy, silent_tpdo)")
    delay_s: float = Field(
        default=0.2,
        ge=0,
        description="delay of each state transition (slow_transitions); "
        "slow_quick_stop: the quick stop takes this long from "
        "max motor speed, whatever 0x6085 says",
    )

    si_unit: int = Field(
        default=0x00B44700,
        ge=0,
        le=0xFFFFFFFF,
        description="velocity_unit: the drive's SI unit velocity 0x60A9 (CiA 303-2 codes; "
        "default 0x00B44700, revolutions per minute), in which its velocity "
        "objects then are",
    )

    @model_validator(mode="after")
    def _node_given(self) -> FaultSpec:
        if self.kind not in BUS_FAULTS and self.node_id is None:
            raise ValueError(f"fault '{self.kind}' needs a node_id")
        return self


def _acrobot_drives() -> list[DriveConfig]:
    return [
        DriveConfig(
            node_id=i,
            drum_radius_m=0.02,
            gear_ratio=10.0,
            counts_per_rev=4096,
            direction=1 if i % 2 else -1,
            speed_limit_m_s=0.2,
        )
        for i in range(1, 9)
    ]


#: HilConfig fields left out of a dump while they hold this default value.
HIL_OMITTED_AT_DEFAULT: dict[str, object] = {
    "state_file": None,
    "homed": True,
    "wall_clock": False,
    "plant": "elastic",
    "durable_log": False,
    "truth": None,
    "drive_process": False,
}


class HilConfig(BusSettings):
    """The simulated robot whose winches are emulated CiA 402 drives on an emulated CAN bus.

    The run drives them through the real winch backend; the drives' actual
    velocities move the simulated plant. The drives run in the run's process
    on a python-can ``virtual`` bus, or in their own on ``udp_multicast``
    (``drive_process``).
    """

    kind: Literal["hil"] = "hil"
    drives: list[DriveConfig] = Field(
        default_factory=_acrobot_drives, min_length=1, description="one emulated drive per cable, in cable order"
    )
    channel: str | None = Field(
        default=None,
        description="virtual bus channel of drives in this process (default: a fresh one per run; drives in their "
        "own process are always on a fresh udp_multicast group and port)",
    )
    drive_process: bool | Literal["auto"] = Field(
        default=False,
        description="true: the emulated drives in a process of their own, on a CAN bus between processes (python-can's "
        "udp_multicast, a fresh group and port per run), so that they do not share the control loop's "
        "interpreter, as on the robot; false (the default): in this process, on a virtual bus, where paced runs "
        "measured steadier on a shared 2-core machine (docs/hardware.md); auto: in their own process when the "
        "run is paced by the wall clock (--realtime), in this one when it is lock-stepped, where the child's "
        "start (about half a second) would cost more than it brings",
    )
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    plant: PlantKind = Field(
        default="elastic",
        description=(
            "how the platform moves (as adapters.sim.plant): elastic by default, because the drives count the "
            "cable they pay out and only an elastic plant says what that does to the platform and the tensions"
        ),
    )
    truth: str | None = Field(
        default=None,
        description=(
            "the robot profile (shipped name or path) the simulated robot is built from, as adapters.sim.truth: "
            "its geometry, cables, camera and tag are the truth, the controller's model the profile holding this "
            "section; none: the same profile is both"
        ),
    )
    lag: bool = Field(default=True, description="the drives' velocity loop has the robot's first-order lag")
    substeps: Annotated[int, Field(ge=1, le=100)] = Field(default=1, description="plant steps per control period")
    faults: list[FaultSpec] = Field(default_factory=list, description="faults to inject")
    confirm: bool = Field(
        default=False,
        description="ask for confirmation before motion, as real hardware does (to rehearse the operator flow)",
    )
    state_file: str | None = Field(
        default=None,
        description="JSON file that keeps the simulated robot between commands: its true platform "
        "pose and every drive's position are read from it when the backend starts (if "
        "it exists) and written when it closes, so each command finds the robot where "
        "the last one left it, as on the real robot (default: every command starts a "
        "fresh robot at the task's initial pose)",
    )
    homed: bool = Field(
        default=True,
        description="at power-on (no state file yet) every drive's position "
        "matches its length_offset_m; false: every drive starts at 0 "
        "counts, as incremental encoders do, and the lengths read are "
        "wrong until 'cdprctl hw set-lengths'",
    )
    wall_clock: bool = Field(
        default=False,
        description="stamp the log's times with the wall clock (Unix epoch), as on the real robot (default: from 0)",
    )
    durable_log: bool = Field(
        default=False,
        description="fsync the run log chunk by chunk, as on the real robot (default: not synced, as the "
        "emulated drives move nothing that a power cut could leave unrecorded)",
    )

    @field_validator("drive_process", mode="before")
    @classmethod
    def _drive_process_choice(cls, v: object) -> object:
        if isinstance(v, bool) or v == "auto":
            return v
        raise ValueError(f"{v!r} is none of true, false, auto")

    @model_validator(mode="after")
    def _faults_name_drives(self) -> HilConfig:
        nodes = {d.node_id for d in self.drives}
        for j, f in enumerate(self.faults):
            if f.node_id is not None and f.node_id not in nodes:
                raise ValueError(f"faults[{j}].node_id: node id {f.node_id} is none of the drives' ({min(nodes)}..)")
        return self

    @model_serializer(mode="wrap")
    def _omit_defaults(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        # fields added after the first release are written only when set: config.yaml of a run that does not
        # use them stays the same byte for byte
        data = handler(self)
        for name, default in HIL_OMITTED_AT_DEFAULT.items():
            if name in data and data[name] == default:
                del data[name]
        return data

    @property
    def needs_confirmation(self) -> bool:
        """Only when asked to rehearse the hardware flow."""
        return self.confirm
