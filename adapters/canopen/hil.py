"""The ``hil`` robot: the simulated CDPR whose winches are emulated CiA 402 drives on a CAN bus.

The run talks to the drives through the real winch backend
(:class:`~.winches.CanopenWinches`), so the whole CAN path — SDO
configuration, NMT, the 402 state machine, PDOs, SYNC, heartbeats, EMCY — is
inside the closed loop. The drives' actual velocities move the plant
(:class:`HilPlant`, a :class:`SimPlant` whose cable velocities come from the
drives instead of the command); the truth and the camera are the
simulation's.

Where the drives run (``drive_process``): in this process, on python-can's
``virtual`` bus (:class:`~.hil_drives.LocalDrives`), or in a process of their
own on python-can's ``udp_multicast`` bus (:class:`~.drive_process.DriveProcess`:
the control loop then shares its interpreter with no drive, as on the robot).
The plant and the clock talk to either through :class:`DriveSide`. By default
(``auto``) they run in their own process when the run is paced by the wall
clock, in this one when it is lock-stepped.

Time: without ``--realtime`` the run is lock-stepped: each control period,
:class:`HilClock` waits until both sides have received every frame the other
sent (``bus settled``), advances the plant — and with it the drives — to the
next period, and waits again. Heartbeats and their watchdogs run in wall
time, as on hardware. With ``--realtime`` the clock sleeps to each period's
end; with the drives in this process it still settles the bus around each
plant step, with the drives in their own process it does not: their frames
travel on their own, as on the robot's bus. With ``wall_clock`` the log's
times are Unix epoch times, as on the robot.

Between commands (``state_file``) the robot is kept in a JSON file: the true
platform pose and every drive's position counts, read when the backend is
made and written when it closes (:func:`load_state`, :func:`save_state`).
"""

from __future__ import annotations

import json
import math
import time
import uuid
from pathlib import Path
from typing import Any, Protocol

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

from .bus import LoggedNetwork
from .config import TIMED_FAULTS, DriveConfig, FaultSpec, HilConfig
from .emulator import DriveBus, EmulatedDrive
from .hil_drives import DRIVE_FAULTS, LocalDrives, build_drives
from .winches import CanopenWinches, check_cable_count, check_period, quiet_stop

#: Longest wait for the bus to deliver every frame (s); beyond it the run stops.
SETTLE_TIMEOUT_S = 1.0


class DriveSide(Protocol):
    """The emulated drives as the plant and the clock see them: in this process
    (:class:`~.hil_drives.LocalDrives`) or in their own (:class:`~.drive_process.DriveProcess`)."""

    def boot(self) -> None:
        """Power every drive on."""

    def advance(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Integrate every drive over ``h`` s: (mean, end) velocities, counts/s."""
        ...

    def set_torques(self, torques_nm: list[float]) -> None:
        """Each drive's motor torque (N·m)."""

    def positions(self) -> list[float]:
        """Every drive's position (counts)."""
        ...

    def exchange(self, count: int, timeout: float) -> tuple[bool, int, int]:
        """Wait until the drives received ``count`` frames: (in time, sent, received)."""
        ...

    def inject(self, fault: FaultSpec) -> None:
        """Fire a timed fault of one drive."""

    def states(self) -> list[dict[str, Any] | None]:
        """Every drive's state."""
        ...

    def close(self) -> None:
        """Stop the drives and leave the bus."""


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
        self.side: DriveSide | None = None
        self.drive_cfgs: list[DriveConfig] = []
        self.scheduled: list[FaultSpec] = []
        self.on_fault: Any = None
        self._scale = np.zeros(self.m)

    def attach(self, side: DriveSide, drive_cfgs: list[DriveConfig]) -> None:
        """Use these drives (cable order; an absent drive stays still)."""
        self.side, self.drive_cfgs = side, drive_cfgs
        self._scale = np.array([d.direction * d.m_per_count for d in drive_cfgs])
        self._hold_tensions()

    @property
    def drives(self) -> list[tuple[EmulatedDrive | None, DriveConfig]]:
        """The (emulated drive, its config) pairs in cable order, None for an absent drive: drives in this process
        only (those in their own process answer :meth:`~.drive_process.DriveProcess.states`)."""
        if not isinstance(self.side, LocalDrives):
            raise RuntimeError("the emulated drives run in their own process (adapters.hil.drive_process)")
        return list(zip(self.side.drives, self.drive_cfgs, strict=True))

    def _step(self, h: float) -> None:
        """A plant step, then the drives' torques for the new tensions."""
        super()._step(h)
        self._hold_tensions()

    def _hold_tensions(self) -> None:
        """Each drive's motor torque: what holds its cable's tension (elastic plant; friction left out)."""
        taus = self.platform.tensions
        if taus is not None and self.side is not None:
            self.side.set_torques(
                [-d.direction * tau * d.drum_radius_m / d.gear_ratio for d, tau in zip(self.drive_cfgs, taus.tolist())]
            )

    def _cable_velocities(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """The drives' mean and end velocities over the next ``h`` s (m/s), after firing the faults now due."""
        if self.scheduled:
            due = [f for f in self.scheduled if f.at_s <= self.t + 1e-9]
            for f in due:
                self.scheduled.remove(f)
                self.on_fault(f)
        assert self.side is not None
        v_mean, v_end = self.side.advance(h)
        return v_mean * self._scale, v_end * self._scale


class HilClock(Clock):
    """Simulated time that keeps the bus in step: settle, advance the plant, settle; ``realtime`` paces it."""

    def __init__(
        self, plant: HilPlant, master: LoggedNetwork, drives: DriveSide, realtime: bool, lockstep_bus: bool = True
    ):
        self.plant, self.master, self.drives, self.realtime = plant, master, drives, realtime
        #: settle the bus around every plant step (false: frames travel on their own, as on the robot's bus)
        self.lockstep_bus = lockstep_bus
        self._wall0: float | None = None  # pacing starts at the first period (after connect and enable)

    def now(self) -> float:
        """Plant time."""
        return self.plant.t

    def settle(self) -> None:
        """Wait until each side has received every frame the other has sent so far.

        Rounds of: the drives wait for every frame the master sent and say how many they sent; the master waits
        for those. Settled when a round finds neither side has sent anything since the one before.
        """
        if not self.lockstep_bus:
            return
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        m, d = self.master, self.drives
        before: tuple[int, int] | None = None
        while True:
            m_tx = m.tx_count
            ok, d_tx, d_rx = d.exchange(m_tx, max(deadline - time.monotonic(), 0.0))
            if ok and before == (m_tx, d_tx):
                return
            if not (ok and m.wait_rx(d_tx, max(deadline - time.monotonic(), 0.0))):
                raise SafetyStop(
                    f"hil: the bus did not deliver within {SETTLE_TIMEOUT_S:g} s "
                    f"(sent {m_tx}/{d_tx}, received {d_rx}/{m.rx_count})"
                )
            before = (m_tx, d_tx)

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


def _inject(fault: FaultSpec, drives: DriveSide, master_bus: can.BusABC) -> None:
    """Fire a timed fault."""
    if fault.kind in DRIVE_FAULTS:
        drives.inject(fault)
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
    assert plant.side is not None
    counts = plant.side.positions()
    doc: dict[str, Any] = {"version": STATE_VERSION, "platform_pose": plant.bTp.tolist(), "position_counts": counts}
    if plant.elastic:  # the cable each drum has paid out: slack and stretch survive to the next command
        doc["free_lengths"] = plant.lengths.tolist()
    with atomic_output(path) as f:
        f.write((json.dumps(doc, indent=1) + "\n").encode("utf-8"))


def uses_drive_process(run: Any, cfg: HilConfig) -> bool:
    """Whether the drives run in their own process: ``drive_process`` true, or ``auto`` in a paced run."""
    return cfg.drive_process is True or (cfg.drive_process == "auto" and bool(run.realtime))


def create(run: Any, cfg: HilConfig) -> Backend:
    """Build the hil robot for a run: plant, eight emulated drives on a fresh bus, the real winch backend."""
    check_cable_count(run, cfg)
    check_period(run, cfg)
    run = true_run(run, None, truth_name=cfg.truth, section=run.adapter)
    plant = HilPlant(run, cfg)
    state_file = Path(cfg.state_file) if cfg.state_file is not None else None
    state = load_state(state_file, plant.m) if state_file is not None else None
    if state is not None:  # the robot where the last command left it (at rest: the cables as they hold it there)
        plant.place(state[0], state[2])
    tau = run.robot.cables.winch_lag_s if cfg.lag else 0.0
    if state is not None:
        counts = list(state[1])
    elif cfg.homed:
        counts = [
            (plant.lengths[i] - d.length_offset_m) * d.direction / d.m_per_count for i, d in enumerate(cfg.drives)
        ]
    else:  # incremental encoders at power-on
        counts = [0.0] * len(cfg.drives)
    side: DriveSide
    in_process = not uses_drive_process(run, cfg)
    if not in_process:
        from .drive_process import DriveProcess
        from .multicast import fresh_group

        group, port = fresh_group()
        side = DriveProcess(cfg, tau, counts, group, port)
        bus: dict[str, Any] = {"interface": "udp_multicast", "channel": group, "port": port}
    else:
        channel = cfg.channel or f"cdprctl-hil-{uuid.uuid4().hex[:12]}"
        drives = build_drives(cfg, tau, counts)
        side = LocalDrives(drives, DriveBus(channel, [d for d in drives if d is not None]))
        bus = {"interface": "virtual", "channel": channel}
    plant.attach(side, cfg.drives)
    try:
        master = LoggedNetwork(time_fn=lambda: plant.t)
        master.connect(**bus)
    except BaseException:
        side.close()
        raise
    # paced, with the drives in their own process: the bus is not settled, frames travel as on the robot's
    clock = HilClock(plant, master, side, run.realtime, lockstep_bus=in_process or not run.realtime)
    if cfg.wall_clock:
        clock.epoch_ns = time.time_ns()
    plant.scheduled = [f for f in cfg.faults if f.kind in TIMED_FAULTS]
    plant.on_fault = lambda f: _inject(f, side, master.bus)
    winches = CanopenWinches(cfg, master, clock, run.task.dt_s, run.robot.cables.max_speed_m_s, settle=clock.advance)
    if not run.realtime:  # lock-step: the period senses the drives' replies to its own SYNC
        winches.after_send = clock.settle
    try:
        side.boot()
        winches.connect()
    except BaseException:
        quiet_stop(winches)
        side.close()
        raise
    camera = SimCamera(TagSensor(plant, run.robot, cfg.noise, generator(run.seed, RunStream.MEASUREMENT_NOISE)))
    hooks = [side.close]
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
