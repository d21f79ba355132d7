"""The hil robot's emulated drives in this process: built from the ``hil`` section, on a bus of their own.

:func:`build_drives` makes one :class:`~.emulator.EmulatedDrive` per cable
as the section's drives and faults say; :func:`inject` fires a timed fault
into one of them. :class:`LocalDrives` holds them on a
:class:`~.emulator.DriveBus` and is what the hil plant and clock talk to:
advance every drive by one plant step, set their motor torques, wait for the
frames the master sent, fire a fault. :class:`~.drive_process.DriveProcess`
offers the same to drives running in a process of their own.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from . import od
from .config import FaultSpec, HilConfig
from .emulator import DriveBus, EmulatedDrive

#: Quick stop of an emulated drive: velocity decays with this time constant (s).
QUICK_STOP_TAU_S = 0.02
#: Rated torque 0x6076 of the emulated drives (mN·m): one per mille of it, 0x6077's unit, is 0.01 N of
#: cable tension through ACROBOT's 20 mm drum and 10:1 gear (and 32767 ‰ is 327 N)
EMULATED_RATED_TORQUE_MNM = 20
#: Timed faults of one drive (the others, bus_error and rx_error, are the master bus's).
DRIVE_FAULTS = ("emcy", "heartbeat_stop", "self_quick_stop", "nmt_drop", "winch_stuck", "silent_tpdo")


def build_drives(cfg: HilConfig, tau_s: float, counts: list[float]) -> list[EmulatedDrive | None]:
    """One emulated drive per cable (None where the section makes it ``absent``), at ``counts`` (encoder counts).

    ``tau_s`` is the velocity loop's first-order lag (s); the power-on faults of ``cfg.faults`` are set here.
    """
    faults = {(f.kind, f.node_id): f for f in cfg.faults}
    drives: list[EmulatedDrive | None] = []
    for d, position in zip(cfg.drives, counts, strict=True):
        if ("absent", d.node_id) in faults:
            drives.append(None)
            continue
        unit = faults.get(("velocity_unit", d.node_id))
        drive = EmulatedDrive(
            d.node_id,
            tau_s=tau_s,
            position_counts=position,
            counts_per_rev=d.counts_per_rev,
            si_unit_velocity=None if unit is None else unit.si_unit,
            rated_torque_mnm=None if ("no_torque", d.node_id) in faults else EMULATED_RATED_TORQUE_MNM,
        )
        drive.quick_stop_tau = QUICK_STOP_TAU_S
        drive.refuse_enable = ("refuse_enable", d.node_id) in faults
        drive.ignore_mode = ("mode_ignored", d.node_id) in faults
        slow = faults.get(("slow_transitions", d.node_id))
        drive.transition_delay_s = slow.delay_s if slow is not None else 0.0
        slow_stop = faults.get(("slow_quick_stop", d.node_id))
        drive.slow_quick_stop_s = slow_stop.delay_s if slow_stop is not None else 0.0
        drive.strict_cob_id = ("strict_cob_id", d.node_id) in faults
        drive.fixed_mapping = ("fixed_mapping", d.node_id) in faults
        if ("self_quick_stop", d.node_id) in faults:  # a stop input, and a factory option code that stays in it
            drive.set_data(od.QUICK_STOP_OPTION, 0, struct.pack("<h", 6))
        drives.append(drive)
    return drives


def inject(drive: EmulatedDrive, fault: FaultSpec) -> None:
    """Fire a timed fault of one drive (a kind of :data:`DRIVE_FAULTS`)."""
    if fault.kind == "emcy":
        drive.inject_emcy(fault.code)
    elif fault.kind == "heartbeat_stop":
        drive.stop_heartbeat()
    elif fault.kind == "self_quick_stop":
        drive.self_quick_stop()
    elif fault.kind == "nmt_drop":
        drive.drop_to_preoperational()
    elif fault.kind == "winch_stuck":
        drive.jammed = True
    elif fault.kind == "silent_tpdo":
        drive.go_silent(fault.code)
    else:
        raise ValueError(f"'{fault.kind}' is not a fault of one drive")


def drive_state(drive: EmulatedDrive | None) -> dict[str, Any] | None:
    """What a test or a report asks of a drive after a run: its 402 state, position, velocity, history."""
    if drive is None:
        return None
    with drive.lock:
        return {
            "node_id": drive.id,
            "state": drive.state.name,
            "position": float(drive.position),
            "velocity": float(drive.velocity),
            "transitions": list(drive.transitions),
            "torque_off": list(drive.torque_off),
            "nmt": drive.nmt.state,
        }


class LocalDrives:
    """The emulated drives (cable order, None for an absent one) on a :class:`~.emulator.DriveBus` in this process."""

    def __init__(self, drives: list[EmulatedDrive | None], bus: DriveBus):
        self.drives, self.bus = drives, bus
        self._present = [(i, d) for i, d in enumerate(drives) if d is not None]
        self._by_node = {d.id: d for _, d in self._present}

    def boot(self) -> None:
        """Power every drive on."""
        self.bus.boot()

    def advance(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Integrate every drive over ``h`` s: (mean, end) velocities over the step, counts/s (0 for an absent one)."""
        v_mean, v_end = np.zeros(len(self.drives)), np.zeros(len(self.drives))
        for i, drive in self._present:
            v_mean[i], v_end[i] = drive.advance(h)
        return v_mean, v_end

    def set_torques(self, torques_nm: list[float]) -> None:
        """Each drive's motor torque (N·m, in the direction of its positive counts), as its load holds it."""
        for i, drive in self._present:
            drive.torque_nm = torques_nm[i]

    def positions(self) -> list[float]:
        """Every drive's position (counts; 0 for an absent one)."""
        return [float(d.position) if d is not None else 0.0 for d in self.drives]

    def exchange(self, count: int, timeout: float) -> tuple[bool, int, int]:
        """Wait until the drives have received ``count`` frames: (in time, frames they sent, frames they received)."""
        net = self.bus.network
        ok = net.wait_rx(count, timeout)
        return ok, net.tx_count, net.rx_count

    def inject(self, fault: FaultSpec) -> None:
        """Fire a timed fault of one drive."""
        assert fault.node_id is not None
        inject(self._by_node[fault.node_id], fault)

    def states(self) -> list[dict[str, Any] | None]:
        """Every drive's :func:`drive_state` (cable order)."""
        return [drive_state(d) for d in self.drives]

    def close(self) -> None:
        """Stop the drives' threads and leave the bus."""
        self.bus.close()
