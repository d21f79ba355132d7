"""The ``hil`` robot: the simulated CDPR whose winches are emulated CiA 402 drives on a virtual CAN bus.

The run talks to the drives through the real winch backend
(:class:`~.winches.CanopenWinches`) over python-can's ``virtual`` interface,
so the whole CAN path — SDO configuration, NMT, the 402 state machine, PDOs,
SYNC, heartbeats, EMCY — is inside the closed loop. The drives' actual
velocities move the plant (:class:`HilPlant`, a :class:`SimPlant` whose
cable velocities come from the drives instead of the command); the truth and
the camera are the simulation's.

Time: without ``--realtime`` the run is lock-stepped: each control period,
:class:`HilClock` waits until both sides have received every frame the other
sent (``bus settled``), advances the plant — and with it the drives — to the
next period, and waits again. Heartbeats and their watchdogs run in wall
time, as on hardware. With ``wall_clock`` the log's times are Unix epoch
times, as on the robot.

Between commands (``state_file``) the robot is kept in a JSON file: the true
platform pose and every drive's position counts, read when the backend is
made and written when it closes (:func:`load_state`, :func:`save_state`).
"""

from __future__ import annotations

import json
import math
import struct
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np

from cdprctl.adapter import Backend, Clock
from cdprctl.durable import atomic_output
from cdprctl.errors import ProfileError, SafetyStop
from cdprctl.files import NotRegular, read_regular_text
from cdprctl.seeds import RunStream, generator
from cdprctl_adapters.sim.backend import true_run
from cdprctl_adapters.sim.camera import SimCamera
from cdprctl_adapters.sim.config import SimConfig
from cdprctl_adapters.sim.plant import SimPlant
from cdprctl_adapters.sim.scene import ScenePublisher
from cdprctl_adapters.sim.sensor import TagSensor

from . import od
from .bus import LoggedNetwork
from .config import TIMED_FAULTS, DriveConfig, FaultSpec, HilConfig
from .emulator import DriveBus, EmulatedDrive
from .winches import CanopenWinches, check_cable_count, check_period, quiet_stop

#: Quick stop of an emulated drive: velocity decays with this time constant (s).
QUICK_STOP_TAU_S = 0.02
#: Longest wait for the virtual bus to deliver every frame (s); beyond it the run stops.
SETTLE_TIMEOUT_S = 1.0
#: Rated torque 0x6076 of the emulated drives (mN·m): one per mille of it, 0x6077's unit, is 0.01 N of
#: cable tension through ACROBOT's 20 mm drum and 10:1 gear (and 32767 ‰ is 327 N)
EMULATED_RATED_TORQUE_MNM = 20


class HilPlant(SimPlant):
    """The simulated plant with the emulated drives as its winches.

    Each step advances every drive by the same h and moves the platform with
    the drives' mean cable velocities over the step (encoder counts → m/s with
    the cable's drum, gear and direction); the drives' own lag replaces the
    plant's. Scheduled faults fire when the plant time reaches them.
    """

    def __init__(self, run: Any, cfg: HilConfig):
        # the drives' lag, not the plant's: lag off here
        super().__init__(run, SimConfig(lag=False, substeps=cfg.substeps, plant=cfg.plant), section=run.adapter)
        self.drives: list[tuple[EmulatedDrive | None, DriveConfig]] = []
        self.scheduled: list[FaultSpec] = []
        self.on_fault: Any = None
        self._scale = np.zeros(self.m)

    def attach(self, drives: list[tuple[EmulatedDrive | None, DriveConfig]]) -> None:
        """Use these drives (cable order; None for an absent drive, which then stays still)."""
        self.drives = drives
        self._scale = np.array([d.direction * d.m_per_count for _, d in drives])
        self._hold_tensions()

    def _step(self, h: float) -> None:
        """A plant step, then the drives' torques for the new tensions."""
        super()._step(h)
        self._hold_tensions()

    def _hold_tensions(self) -> None:
        """Each drive's motor torque: what holds its cable's tension (elastic plant; friction left out)."""
        taus = self.platform.tensions
        if taus is not None:
            for (drive, d), tau in zip(self.drives, taus.tolist(), strict=True):
                if drive is not None:
                    drive.torque_nm = -d.direction * tau * d.drum_radius_m / d.gear_ratio

    def _cable_velocities(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """The drives' mean and end velocities over the next ``h`` s (m/s), after firing the faults now due."""
        if self.scheduled:
            due = [f for f in self.scheduled if f.at_s <= self.t + 1e-9]
            for f in due:
                self.scheduled.remove(f)
                self.on_fault(f)
        v_mean, v_end = np.zeros(self.m), np.zeros(self.m)
        for i, (drive, _) in enumerate(self.drives):
            if drive is not None:
                v_mean[i], v_end[i] = drive.advance(h)
        return v_mean * self._scale, v_end * self._scale


class HilClock(Clock):
    """Simulated time that keeps the bus in step: settle, advance the plant, settle; ``realtime`` paces it."""

    def __init__(self, plant: HilPlant, master: LoggedNetwork, drives: LoggedNetwork, realtime: bool):
        self.plant, self.master, self.drives, self.realtime = plant, master, drives, realtime
        self._wall0: float | None = None  # pacing starts at the first period (after connect and enable)

    def now(self) -> float:
        """Plant time."""
        return self.plant.t

    def settle(self) -> None:
        """Wait until each side has received every frame the other has sent so far."""
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        m, d = self.master, self.drives
        while True:
            m_tx, d_tx = m.tx_count, d.tx_count
            left = deadline - time.monotonic()
            if not (d.wait_rx(m_tx, max(left, 0.0)) and m.wait_rx(d_tx, max(deadline - time.monotonic(), 0.0))):
                raise SafetyStop(
                    f"hil: the virtual bus did not deliver within {SETTLE_TIMEOUT_S:g} s "
                    f"(sent {m_tx}/{d_tx}, received {d.rx_count}/{m.rx_count})"
                )
            if m.tx_count == m_tx and d.tx_count == d_tx:
                return

    def lag(self, t: float) -> float:
        """Paced: how far the wall clock is past ``t`` (from the first period); else negative (lock-step)."""
        if self.realtime and self._wall0 is not None:
            return time.perf_counter() - self._wall0 - t
        return self.plant.t - t

    def wait_until(self, t: float) -> None:
        """Settle the bus, advance plant and drives to ``t``, settle again; sleep to ``t`` if paced."""
        if self._wall0 is None:  # the first period: the plant is still at its start time
            self._wall0 = time.perf_counter() - self.plant.t
        self.settle()
        self.plant.advance_to(t)
        self.settle()
        if self.realtime:
            delay = self._wall0 + t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)

    def advance(self, dt: float) -> None:
        """Let ``dt`` of simulated time pass (the safe stop waits with this)."""
        self.settle()
        self.plant.advance_to(self.plant.t + dt)
        self.settle()


def _inject(fault: FaultSpec, drives: dict[int, EmulatedDrive], master_bus: can.BusABC) -> None:
    """Fire a timed fault."""
    if fault.kind == "emcy":
        drives[fault.node_id].inject_emcy(fault.code)
    elif fault.kind == "heartbeat_stop":
        drives[fault.node_id].stop_heartbeat()
    elif fault.kind == "self_quick_stop":
        drives[fault.node_id].self_quick_stop()
    elif fault.kind == "nmt_drop":
        drives[fault.node_id].drop_to_preoperational()
    elif fault.kind == "winch_stuck":
        drives[fault.node_id].jammed = True
    elif fault.kind == "silent_tpdo":
        drives[fault.node_id].go_silent(fault.code)
    elif fault.kind == "bus_error":

        def broken(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("transmit failed: bus-off (injected bus error)")

        master_bus.send = broken  # type: ignore[method-assign]
    elif fault.kind == "rx_error":
        receive = master_bus._recv_internal
        fired: list[bool] = []

        def flaky(timeout: float | None) -> Any:
            if not fired:  # once; no frame is lost, the next receive gets it
                fired.append(True)
                raise can.CanOperationError("receive failed (injected transient receive error)")
            return receive(timeout)

        master_bus._recv_internal = flaky  # type: ignore[method-assign]


#: Format version of the hil state file.
STATE_VERSION = 1


def load_state(path: Path, n_cables: int) -> tuple[np.ndarray, list[float], np.ndarray | None] | None:
    """The true platform pose (4×4), drive positions (counts) and, from an elastic plant, the cables' free
    lengths (m; else None) kept in ``path``, or None when it does not exist."""
    if not path.exists():
        return None
    field = "adapters.hil.state_file"
    try:
        data = json.loads(read_regular_text(path, field=field))
        if data.get("version") != STATE_VERSION:
            raise ValueError(f"version {data.get('version')!r}, expected {STATE_VERSION}")
        bTp = np.array(data["platform_pose"], dtype=float)
        counts = [float(c) for c in data["position_counts"]]
        free = data.get("free_lengths")
        free_lengths = None if free is None else np.array(free, dtype=float)
    except NotRegular as exc:
        raise ProfileError(exc.detail, file=path, field=field) from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ProfileError(f"not a hil state file: {exc}", file=path, field=field) from None
    if (
        bTp.shape != (4, 4)
        or not np.isfinite(bTp).all()
        or len(counts) != n_cables
        or not all(map(math.isfinite, counts))
        or (free_lengths is not None and (free_lengths.shape != (n_cables,) or not (free_lengths > 0).all()))
    ):
        raise ProfileError(
            f"not a hil state file: needs a 4x4 platform_pose and {n_cables} position_counts", file=path, field=field
        )
    return bTp, counts, free_lengths


def save_state(path: Path, plant: HilPlant) -> None:
    """Write the plant's true pose and its drives' positions to ``path`` (atomically)."""
    counts = [float(dr.position) if dr is not None else 0.0 for dr, _ in plant.drives]
    doc: dict[str, Any] = {"version": STATE_VERSION, "platform_pose": plant.bTp.tolist(), "position_counts": counts}
    if plant.elastic:  # the cable each drum has paid out: slack and stretch survive to the next command
        doc["free_lengths"] = plant.lengths.tolist()
    with atomic_output(path) as f:
        f.write((json.dumps(doc, indent=1) + "\n").encode("utf-8"))


def create(run: Any, cfg: HilConfig) -> Backend:
    """Build the hil robot for a run: plant, eight emulated drives on a fresh virtual bus, the real winch backend."""
    check_cable_count(run, cfg)
    check_period(run, cfg)
    run = true_run(run, None, truth_name=cfg.truth, section=run.adapter)
    plant = HilPlant(run, cfg)
    state_file = Path(cfg.state_file) if cfg.state_file is not None else None
    state = load_state(state_file, plant.m) if state_file is not None else None
    if state is not None:  # the robot where the last command left it (at rest: the cables as they hold it there)
        plant.place(state[0], state[2])
    channel = cfg.channel or f"cdprctl-hil-{uuid.uuid4().hex[:12]}"
    tau = run.robot.cables.winch_lag_s if cfg.lag else 0.0
    faults = {(f.kind, f.node_id): f for f in cfg.faults}
    drives: list[tuple[EmulatedDrive | None, DriveConfig]] = []
    for i, d in enumerate(cfg.drives):
        if ("absent", d.node_id) in faults:
            drives.append((None, d))
            continue
        if state is not None:
            counts = state[1][i]
        elif cfg.homed:
            counts = (plant.lengths[i] - d.length_offset_m) * d.direction / d.m_per_count
        else:  # incremental encoders at power-on
            counts = 0.0
        unit = faults.get(("velocity_unit", d.node_id))
        drive = EmulatedDrive(
            d.node_id,
            tau_s=tau,
            position_counts=counts,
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
        drives.append((drive, d))
    plant.attach(drives)
    present = [dr for dr, _ in drives if dr is not None]
    drive_bus = DriveBus(channel, present)
    try:
        master = LoggedNetwork(time_fn=lambda: plant.t)
        master.connect(interface="virtual", channel=channel)
    except BaseException:
        drive_bus.close()
        raise
    clock = HilClock(plant, master, drive_bus.network, run.realtime)
    if cfg.wall_clock:
        clock.epoch_ns = time.time_ns()
    plant.scheduled = [f for f in cfg.faults if f.kind in TIMED_FAULTS]
    plant.on_fault = lambda f: _inject(f, drive_bus.drives, master.bus)
    winches = CanopenWinches(cfg, master, clock, run.task.dt_s, run.robot.cables.max_speed_m_s, settle=clock.advance)
    if not run.realtime:  # lock-step: the period senses the drives' replies to its own SYNC
        winches.after_send = clock.settle
    drive_bus.boot()
    try:
        winches.connect()
    except BaseException:
        quiet_stop(winches)
        drive_bus.close()
        raise
    camera = SimCamera(TagSensor(plant, run.robot, cfg.noise, generator(run.seed, RunStream.MEASUREMENT_NOISE)))
    hooks = [drive_bus.close]
    if state_file is not None:  # after the winches' stop, before the drives go away
        hooks.insert(0, lambda: save_state(state_file, plant))
    return Backend(
        name="hil",
        winches=winches,
        camera=camera,
        clock=clock,
        truth=plant.truth,
        tensions=plant.elastic,
        close_hooks=hooks,
        log_extras=[ScenePublisher(plant, run.robot.cables.tension_max_n)],
    )
