"""The simulated CDPR's true state: winches with lag and limits, the platform's motion, the ground truth.

The plant is independent of the controller's estimates: the platform moves
under the winches' cable velocities as its model says (:mod:`.platform_model`:
the twist ``A⁺ l̇`` at the true pose with the true geometry, eq. 16,
integrated by the exponential map, or the equilibrium on elastic cables), and
the tag is seen through the true hand-eye. What the camera makes of that view
is the sensor's business (:mod:`.sensor`).
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from cdprctl.adapter import Truth
from cdprctl.geometry import kinematics, se3
from cdprctl.settings.config import RunConfig

from . import platform_model
from .config import SimConfig
from .faults import ReversedWinchesFault, reversal, stuck_cables
from .lag import lag_factors
from .pinhole import Pinhole

#: two plant times closer than this are the same time (the plant lands exactly on asked times,
#: sums of its steps do not)
TIME_EPS = 1e-9


def lag_response(cmd: np.ndarray, v0: np.ndarray, factors: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and end velocities over a step of a first-order lag from ``v0`` toward ``cmd`` (any shape),
    ``factors`` from :func:`lag_factors`."""
    decay, mean_factor = factors
    lag = v0 - cmd
    return cmd + lag * mean_factor, cmd + lag * decay


class TrueView:
    """The true camera and tag poses at one instant: ``bTc``, ``cTo`` (and its rows), the ideal tag centre (px)."""

    __slots__ = ("t", "bTc", "cTo", "rows", "center")

    def __init__(
        self, t: float, bTc: np.ndarray, cTo: np.ndarray, rows: list[list[float]], center: tuple[float, float]
    ):
        self.t, self.bTc, self.cTo, self.rows, self.center = t, bTc, cTo, rows, center


class Step(NamedTuple):
    """One plant step: the pose at its start ``t0`` and the constant twist it moved with for ``h`` s."""

    t0: float
    bTp: np.ndarray
    twist: np.ndarray | None  # None: at rest (the state before the run)
    h: float


class PoseHistory:
    """The plant's recent trajectory, step by step, enough to give the true pose ``span_s`` ago.

    It starts with the platform at rest at its initial pose since forever (the
    robot stands still before a run), so a time before the first step has
    that pose. Steps too old to be asked for again are dropped as new ones
    come in, so it holds about ``span_s / h`` steps.
    """

    def __init__(self, bTp: np.ndarray, span_s: float):
        self.span = span_s
        self.steps: deque[Step] = deque([Step(-math.inf, bTp, None, math.inf)])

    def record(self, t0: float, bTp: np.ndarray, twist: np.ndarray, h: float) -> None:
        """Append the step from ``t0`` (pose ``bTp``, constant ``twist`` for ``h`` s)."""
        steps = self.steps
        steps.append(Step(t0, bTp, twist, h))
        # later queries are for times ≥ (t0 + h) − span: a step is needed until its successor starts before that
        oldest = t0 + h - self.span - 1e-6
        while len(steps) > 1 and steps[1].t0 <= oldest:
            steps.popleft()

    def pose_at(self, t: float) -> np.ndarray:
        """True ``bTp`` at time ``t`` (not after the newest step's end): the pose at a step start, or moved
        along that step's own screw motion to ``t``."""
        for step in reversed(self.steps):
            if step.t0 <= t + TIME_EPS:
                if step.twist is None or t - step.t0 <= TIME_EPS:
                    return step.bTp
                return step.bTp.dot(se3.exp_map(step.twist, t - step.t0))
        raise ValueError(f"the pose history no longer holds t = {t:g} s")


class SimPlant:
    """True state of the simulated CDPR and its time integration.

    Subclasses change where the cable velocities come from by overriding
    :meth:`_cable_velocities` (the hil robot's emulated drives). How the
    platform moves under them is :attr:`platform`'s business
    (:mod:`.platform_model`: rigid or elastic cables, ``plant`` of the
    section named ``section``).
    """

    def __init__(self, run: RunConfig, cfg: SimConfig, section: str = "sim"):
        robot, task = run.robot, run.task
        self.cables = kinematics.CableGeometry(robot.geometry.exit_points_m, robot.geometry.anchor_points_m)
        self.m = self.cables.m
        self.pTc = se3.pose_to_matrix(robot.camera.hand_eye)
        self.bTo = se3.pose_to_matrix(task.tag_pose_base)
        self.bTp = se3.pose_to_matrix(task.initial_platform_pose)
        self.pinhole = Pinhole.of(robot.camera.intrinsics)
        self._view: TrueView | None = None
        self._kin: tuple[np.ndarray, np.ndarray] = (np.empty((0, 6)), np.empty(0))
        self._kin_pose: np.ndarray | None = None  # the pose _kin is of
        self.dt = task.dt_s / cfg.substeps
        self.control_dt = task.dt_s
        self.tau = robot.cables.winch_lag_s if cfg.lag else 0.0
        self._lag_h, self._lag = math.nan, (0.0, 0.0)  # step length and its (decay, mean factor)
        self.max_speed = robot.cables.max_speed_m_s
        self.reversal: ReversedWinchesFault | None = reversal(cfg.faults)
        self.stuck = stuck_cables(cfg.faults)  # (cable index, from when) of the winches that stand still
        self.history: PoseHistory | None = None
        self.t = 0.0
        self.cmd = np.zeros(self.m)
        self.velocities = np.zeros(self.m)
        self.lengths = self.cables.lengths(self.bTp)
        self.platform = platform_model.build(robot, cfg.plant, section)
        self.platform.place(self, self.bTp)

    @property
    def elastic(self) -> bool:
        """Whether the platform hangs on elastic cables (tensions and free lengths known)."""
        return self.platform.tensions is not None

    def place(self, bTp: np.ndarray, free_lengths: np.ndarray | None = None) -> None:
        """Put the platform at ``bTp`` at rest (the cable lengths as the platform model holds it there), or,
        on elastic cables of known ``free_lengths``, where they hold it starting from ``bTp``."""
        if free_lengths is not None and isinstance(self.platform, platform_model.ElasticPlatform):
            self.platform.hang(self, bTp, free_lengths)
        else:
            self.platform.place(self, bTp)

    def keep_history(self, span_s: float) -> PoseHistory:
        """From now on, record the trajectory so that the true pose up to ``span_s`` ago can be asked for."""
        if self.history is None:
            self.history = PoseHistory(self.bTp, span_s)
        else:  # one history for every sensor: a longer span keeps what is recorded and drops less from now on
            self.history.span = max(self.history.span, span_s)
        return self.history

    # -- dynamics
    def advance_to(self, t: float) -> None:
        """Integrate the plant from its current time to ``t`` in equal steps of at most dt."""
        span = t - self.t
        if span <= 1e-12:
            return
        n = max(1, math.ceil(span / self.dt - 1e-9))
        h = span / n
        for _ in range(n):
            self._step(h)
            self.t += h
        self.t = t  # no drift: the plant is exactly at the time asked for

    def _step(self, h: float) -> None:
        v_mean, v_end = self._cable_velocities(h)
        if self.stuck:
            v_mean, v_end = self._stop_stuck(v_mean, v_end)
        self.platform.step(self, v_mean, h)
        self.velocities = v_end

    def _stop_stuck(self, v_mean: np.ndarray, v_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The velocities with every winch stuck by now at zero (the fault ``winch_stuck``)."""
        stuck = [i for i, start in self.stuck if self.t >= start - TIME_EPS]
        if stuck:
            v_mean, v_end = v_mean.copy(), v_end.copy()
            v_mean[stuck] = 0.0
            v_end[stuck] = 0.0
        return v_mean, v_end

    def _cable_velocities(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean and end cable velocities over the next ``h`` s: the command, the drives' limit, the winch lag."""
        cmd = self.cmd
        if self.reversal is not None and self.reversal.active(self.t):
            cmd = -cmd
        if max(map(abs, cmd.tolist())) > self.max_speed:  # the drives' own limit
            cmd = np.clip(cmd, -self.max_speed, self.max_speed)
        if self.tau > 0.0:
            # exact first-order response over h: end velocity and mean velocity
            if h != self._lag_h:
                self._lag_h, self._lag = h, lag_factors(h, self.tau)
            return lag_response(cmd, self.velocities, self._lag)
        return cmd, cmd

    # -- the true view
    def view_of(self, bTp: np.ndarray, t: float) -> TrueView:
        """The true camera and tag poses when the platform is at ``bTp`` (labelled with time ``t``)."""
        bTc = bTp.dot(self.pTc)
        cTo = se3.inverse(bTc).dot(self.bTo)
        rows = cTo.tolist()
        return TrueView(t, bTc, cTo, rows, self.pinhole.project(rows[0][3], rows[1][3], rows[2][3]))

    def view(self) -> TrueView:
        """The true view now (computed once per plant time)."""
        v = self._view
        if v is None or v.t != self.t:
            v = self._view = self.view_of(self.bTp, self.t)
        return v

    def kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """True ``(A, l)`` at the current pose, as the platform model has the cables (over the pulleys where it
        has them), computed once per pose (:attr:`bTp` is replaced, never modified in place)."""
        if self._kin_pose is not self.bTp:
            self._kin = self.platform.kinematics(self)
            self._kin_pose = self.bTp
        return self._kin

    def truth(self) -> Truth:
        """Ground truth now."""
        v = self.view()
        taus = self.platform.tensions
        return Truth(
            bTp=self.bTp,  # replaced, never modified in place, by the plant
            bTc=v.bTc,
            bTo=self.bTo,
            tag_center_px=np.array(v.center),
            cable_lengths=self.kinematics()[1],
            tensions=None if taus is None else taus.copy(),
            free_lengths=None if taus is None else self.lengths.copy(),
            twist=getattr(self.platform, "twist", None),
        )
