"""How the simulated platform moves under the cable velocities: two models of the cables (``plant`` of a section).

:class:`KinematicPlatform` (the default of ``sim``, the paper's reproduction):
the cables are rigid rods, the platform moves by the least-squares twist
``A⁺ l̇`` of the cable velocities at the true pose (eq. 16).

:class:`ElasticPlatform`: each cable is a one-sided spring, tension
``τᵢ = EA/Lᵢ · max(0, lᵢ − Lᵢ)`` on its free (paid-out) length ``Lᵢ``, the
integral of its winch velocity; the platform hangs at the static equilibrium
of gravity and the taut cables (:func:`cdprctl.geometry.statics.solve`),
solved at every plant step from the pose of the step before. Cables paid out
too long go slack, cables paid out too short stretch.

At the start the elastic platform is in equilibrium at the task's initial pose:
:func:`cdprctl.geometry.statics.pretension` picks the least-norm tensions that hold it there with every
cable at ``cables.tension_min_n`` or more, and the free lengths are the
geometric lengths less each cable's stretch under that tension.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from cdprctl.errors import ProfileError, SafetyStop
from cdprctl.geometry import kinematics, pulleys, se3, statics

if TYPE_CHECKING:
    from cdprctl.settings.profiles import RobotProfile

    from .dynamic import DynamicPlatform
    from .plant import SimPlant


class KinematicPlatform:
    """Rigid cables: the platform moves by ``A⁺ l̇`` (eq. 16); tensions are unknown (None)."""

    name = "kinematic"
    tensions: np.ndarray | None = None

    def place(self, plant: SimPlant, bTp: np.ndarray) -> None:
        """Put the platform at ``bTp`` with every cable's length the geometric one there."""
        plant.bTp = bTp
        plant.lengths = plant.cables.lengths(bTp)

    def kinematics(self, plant: SimPlant) -> tuple[np.ndarray, np.ndarray]:
        """True ``(A, l)`` at the plant's pose."""
        return plant.cables.jacobian_and_lengths(plant.bTp)

    def step(self, plant: SimPlant, v_mean: np.ndarray, h: float) -> None:
        """Move the plant's platform and cable lengths over ``h`` s at mean cable velocities ``v_mean``."""
        A = plant.kinematics()[0]
        twist = kinematics.platform_twist(A, v_mean)
        if plant.history is not None:
            plant.history.record(plant.t, plant.bTp, twist, h)
        plant.bTp = plant.bTp.dot(se3.exp_map(twist, h))  # .dot: half the call cost of @ on 4×4
        plant.lengths = plant.lengths + v_mean * h


def axial_stiffness(robot: RobotProfile, plant: str, section: str) -> float:
    """The cables' axial stiffness EA (N) that the ``plant`` platform model needs, or a profile error."""
    ea = robot.cables.axial_stiffness_n
    if ea is None:
        raise ProfileError(
            f"the {plant} plant (adapters.{section}.plant) needs the cables' axial stiffness EA",
            field="cables.axial_stiffness_n",
        )
    return float(ea)


class ElasticPlatform:
    """Elastic cables on their paid-out lengths: the platform at the static equilibrium, step by step.

    :attr:`tensions` are the cables' tensions (N) at the plant's current pose.
    A step whose equilibrium cannot be found raises
    :class:`~cdprctl.errors.SafetyStop` naming the plant and the time; the
    platform then stays where it was (the run is stopping; a hil stop still
    advances the plant while the drives brake) and no later step raises again.
    """

    name = "elastic"

    def __init__(self, robot: RobotProfile, section: str):
        self.ea = axial_stiffness(robot, "elastic", section)
        self.mass = float(robot.platform.mass_kg)
        self.com = np.array(robot.platform.center_of_mass_m, dtype=float)
        self.tension_min = float(robot.cables.tension_min_n)
        #: exit pulleys' radius (m), 0: point exits; the free lengths count from the nominal exit points
        self.pulley_radius = float(robot.geometry.pulley_radius_m)
        self.section = section
        self.tensions: np.ndarray | None = None
        self.failed: str | None = None
        self._equilibrium: statics.Equilibrium | None = None  # the last one: the plant's pose, A and lengths
        self._miss: np.ndarray | None = None  # what the last step's prediction missed (see _guess)
        self._size = 0.0  # the size of the last step's prediction (|twist|, rad and m)
        self._solver: statics.Solver | None = None  # the plant's equilibrium problem, kept from step to step

    def place(self, plant: SimPlant, bTp: np.ndarray) -> None:
        """Put the platform at ``bTp`` in equilibrium: free lengths from :func:`pretension`."""
        A, lengths = self.geometry(plant.cables, bTp)
        taus = statics.pretension(plant.cables, bTp, self.mass, self.com, self.tension_min, jacobian=A)
        if taus is None:
            raise ProfileError(
                f"elastic plant: the cables cannot hold the platform at the initial pose "
                f"{np.round(se3.matrix_to_pose(bTp), 4).tolist()} with every tension at least "
                f"cables.tension_min_n = {self.tension_min:g} N",
                field=f"adapters.{self.section}.plant",
            )
        # τ = EA/L·(l − L)  ⇔  L = l / (1 + τ/EA)
        free = lengths / (1.0 + taus / self.ea)
        try:
            eq = self._solve(plant, free, bTp)
        except statics.EquilibriumError as exc:
            raise ProfileError(
                f"elastic plant: no equilibrium at the initial pose: {exc}", field=f"adapters.{self.section}.plant"
            ) from None
        plant.bTp, plant.lengths, self.tensions = eq.bTp, free, eq.tensions
        self._equilibrium, self._miss = eq, None

    def hang(self, plant: SimPlant, bTp: np.ndarray, free_lengths: np.ndarray) -> None:
        """Cables of ``free_lengths``: the platform at their equilibrium nearest ``bTp`` (a robot kept between
        commands)."""
        try:
            eq = self._solve(plant, np.asarray(free_lengths, dtype=float), bTp)
        except statics.EquilibriumError as exc:
            raise ProfileError(
                f"elastic plant: no equilibrium for the kept free lengths: {exc}",
                field=f"adapters.{self.section}.state_file",
            ) from None
        plant.bTp, plant.lengths, self.tensions = eq.bTp, np.array(free_lengths, dtype=float), eq.tensions
        self._equilibrium, self._miss = eq, None

    def step(self, plant: SimPlant, v_mean: np.ndarray, h: float) -> None:
        """Pay the cables out by ``v_mean·h`` and move the platform to the new equilibrium."""
        lengths = plant.lengths + v_mean * h
        bTp = plant.bTp
        if self.failed is None:
            start, predicted = self._guess(plant, v_mean, h)
            try:
                eq = self._solve(plant, lengths, start)
            except statics.EquilibriumError as exc:
                self.failed = f"elastic plant at t = {plant.t + h:.3f} s: {exc}"
                raise SafetyStop(self.failed) from None
            if plant.history is not None:  # the step as the screw motion between its two poses
                twist = se3.log_map(se3.inverse(bTp).dot(eq.bTp)) / h
                plant.history.record(plant.t, bTp, twist, h)
            plant.bTp, self.tensions = eq.bTp, eq.tensions
            self._equilibrium = eq
            # what the prediction missed, for the next one (None: there was none, nothing to learn from)
            if not predicted:
                self._miss = None
            else:
                self._miss = eq.displacement if self._miss is None else self._miss + eq.displacement
        elif plant.history is not None:
            plant.history.record(plant.t, bTp, np.zeros(6), h)
        plant.lengths = lengths

    def kinematics(self, plant: SimPlant) -> tuple[np.ndarray, np.ndarray]:
        """True ``(A, l)`` at the plant's pose (over the pulleys): the last equilibrium's when the platform is
        there."""
        eq = self._equilibrium
        if eq is not None and eq.bTp is plant.bTp:
            return eq.jacobian, eq.lengths
        return self.geometry(plant.cables, plant.bTp)

    def geometry(self, cables: kinematics.CableGeometry, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, l)`` at ``bTp``: point exits, or over the pulleys (:mod:`cdprctl.geometry.pulleys`)."""
        if self.pulley_radius > 0.0:
            return pulleys.pulley_jacobian(cables.a, self.pulley_radius, cables.b, bTp)
        return cables.jacobian_and_lengths(bTp)

    def _solve(self, plant: SimPlant, free_lengths: np.ndarray, start: np.ndarray) -> statics.Equilibrium:
        solver = self._solver
        if solver is None or solver.cables is not plant.cables:
            solver = self._solver = statics.Solver(
                plant.cables, self.ea, self.mass, self.com, pulley_radius=self.pulley_radius
            )
        return solver.solve(free_lengths, start)

    def _guess(self, plant: SimPlant, v_mean: np.ndarray, h: float) -> tuple[np.ndarray, bool]:
        """Where the solve starts, and whether that is a prediction: the last pose moved so that the taut
        cables keep their stretch, corrected by what that missed at the step before.

        The least-squares twist of the taut cables' velocities (``A_t⁺ l̇_t``, eq. 16 on the taut rows)
        leaves their tensions changing only through the geometry, so Newton starts next to the equilibrium
        instead of a stretch ``l̇·h`` (60 N for 1 mm on ACROBOT) away from it. What it misses (gravity's
        turn in the platform frame, the moment arms: 1e-3 of the step on ACROBOT) grows with the step and
        changes little from one step to the next, so the last step's miss (the solves' own displacements),
        scaled by the ratio of the two predictions' sizes, is added: the solve then starts fifty times
        closer to balance (relative wrench 8e-4 against 4e-2, medians over a tracking run) and ends in one
        Newton step about half the time, two otherwise (without it: two). With fewer than six taut cables the twist is not determined: the last pose.
        """
        taus = self.tensions
        if taus is None:
            return plant.bTp, False
        taut = taus > 0.0
        count = taut.tolist().count(True)
        if count < 6:
            return plant.bTp, False
        A = plant.kinematics()[0]
        try:
            if count < len(taus):
                twist = kinematics.platform_twist(A[taut], v_mean[taut]) * h
            else:
                twist = kinematics.platform_twist(A, v_mean) * h
        except np.linalg.LinAlgError:
            return plant.bTp, False
        size = math.sqrt(float(twist.dot(twist)))  # (m and rad mixed: only the ratio of two sizes is used)
        if self._miss is not None:
            if self._size > 0.0:
                self._miss = self._miss * (size / self._size)  # the miss as applied to this step
            twist = twist + self._miss
        self._size = size
        return plant.bTp.dot(se3.exp_map(twist, 1.0)), True


def build(robot: RobotProfile, plant: str, section: str) -> KinematicPlatform | ElasticPlatform | DynamicPlatform:
    """The platform model ``plant`` (``kinematic``, ``elastic`` or ``dynamic``) of the robot, for section ``section``."""
    if plant == "elastic":
        return ElasticPlatform(robot, section)
    if plant == "dynamic":
        from .dynamic import DynamicPlatform  # imports MuJoCo, an optional extra

        return DynamicPlatform(robot, section)
    if robot.geometry.pulley_radius_m > 0.0:
        raise ProfileError(
            f"the kinematic plant's rigid cables leave point exits: exit pulleys need the elastic plant "
            f"(adapters.{section}.plant: elastic)",
            field="geometry.pulley_radius_m",
        )
    return KinematicPlatform()
