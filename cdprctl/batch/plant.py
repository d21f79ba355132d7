"""The simulated robot's true state for N runs: the kinematic plant, batched, behind a small interface.

:class:`KinematicPlant` is ``cdprctl_adapters.sim.plant.SimPlant`` for N
runs: the drives' speed limit, the winches' first-order lag followed
exactly over a step (:func:`~cdprctl.simulation.lag_factors`), the
true platform twist ``A⁺ l̇`` at the true pose with the true geometry
(eq. 16) and the pose integrated by the exponential map. The engine only
uses :class:`BatchPlant`'s members; the elastic plant
(:class:`~.elastic.ElasticPlant`) is a second implementation of that interface.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from ..geometry import kinematics
from ..simulation import lag_factors, lag_response
from . import jit, kernels


class BatchPlant(ABC):
    """What the batched engine needs of a plant: true poses, a command, time steps, dropping finished runs."""

    #: true platform poses bTp, N×4×4
    bTp: np.ndarray
    #: runs whose last :meth:`advance` could not be taken (N bools; a rank-deficient true cable Jacobian)
    failed: np.ndarray
    #: why a failed run stops (an entry of the engine's ``ABORTS``)
    failure = "singular"

    @abstractmethod
    def command(self, cable_velocities: np.ndarray) -> None:
        """The cable velocities (N×m, m/s) the winches were sent, held until the next command."""

    @abstractmethod
    def advance(self, h: float, steps: int) -> None:
        """Integrate ``steps`` steps of ``h`` s each (a control period)."""

    @abstractmethod
    def keep(self, rows: np.ndarray) -> None:
        """Keep only the runs ``rows`` (indices into the current N), in that order."""

    def stops(self, going: np.ndarray) -> np.ndarray:
        """Which of the runs ``going`` (a mask) the plant's state stops in this period (the elastic plant's
        tension guard); none here."""
        return np.zeros(len(going), dtype=bool)


class KinematicPlant(BatchPlant):
    """N kinematic plants of one robot (``SimPlant`` with the default sim settings, no faults).

    ``exit_points``/``anchor_points`` m×3 (the true geometry), ``bTp`` N×4×4
    (initial true poses), ``tau`` the winch lag (s; 0: none), ``max_speed``
    the drives' limit (m/s).
    """

    def __init__(
        self, exit_points: np.ndarray, anchor_points: np.ndarray, bTp: np.ndarray, tau: float, max_speed: float
    ):
        self.a = np.asarray(exit_points, dtype=float)
        self.b = np.asarray(anchor_points, dtype=float)
        self.cables = kinematics.CableGeometry(self.a, self.b)
        self.bTp = np.array(bTp, dtype=float)
        self.tau = float(tau)
        self.max_speed = float(max_speed)
        n, m = len(self.bTp), len(self.a)
        self.cmd = np.zeros((n, m))
        self.velocities = np.zeros((n, m))
        self._lag_h, self._lag = math.nan, (0.0, 0.0)
        self.failed = np.zeros(n, dtype=bool)

    def command(self, cable_velocities: np.ndarray) -> None:
        """Hold ``cable_velocities`` from now on (what ``SimWinches._send`` does)."""
        self.cmd = np.array(cable_velocities, dtype=float)

    def advance(self, h: float, steps: int) -> None:
        """``steps`` plant steps of ``h`` s (``SimPlant._step``)."""
        for _ in range(steps):
            v_mean, v_end = self._cable_velocities(h)
            if jit.ENABLED:  # the same step, compiled
                twist, failed = jit.platform_twists(self.a, self.b, self.bTp, v_mean)
                self.failed |= failed
                self.bTp = jit.move(self.bTp, twist, h)
                self.velocities = v_end
                continue
            A = self.cables.jacobians_and_lengths(self.bTp)[0]
            twist, failed = kernels.platform_twists_checked(A, v_mean)
            if failed.any():  # those runs stop here (platform_twist raises for them alone)
                self.failed |= failed
                twist[failed] = 0.0
            self.bTp = self.bTp @ kernels.exp_maps(twist, h)
            self.velocities = v_end

    def _cable_velocities(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean and end cable velocities over ``h``: the command, the drives' limit, the lag (``SimPlant``'s)."""
        cmd = np.clip(self.cmd, -self.max_speed, self.max_speed)  # a no-op within the limit, as there
        if self.tau > 0.0:
            if h != self._lag_h:
                self._lag_h, self._lag = h, lag_factors(h, self.tau)
            return lag_response(cmd, self.velocities, self._lag)
        return cmd, cmd

    def keep(self, rows: np.ndarray) -> None:
        """Drop the runs not in ``rows``."""
        self.bTp, self.cmd, self.velocities = self.bTp[rows], self.cmd[rows], self.velocities[rows]
        self.failed = self.failed[rows]
