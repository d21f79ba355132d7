"""The dynamic plant: the platform as a rigid body on elastic cables, integrated by MuJoCo (``plant: dynamic``).

The elastic plant (:mod:`.platform_model`) puts the platform where the forces
balance at every step. This one lets it *move*: a free body of the profile's
mass, centre of mass and inertia, hanging from one spatial tendon per cable
(exit site on the frame → anchor site on the platform). Each tendon is a
one-sided spring: MuJoCo's spring dead band ``springlength = [0, Lᵢ]`` makes it
pull with ``kᵢ·(lᵢ − Lᵢ)`` when stretched past its free length ``Lᵢ`` and
nothing when shorter, ``kᵢ = EA / Lᵢ`` as on the elastic plant, plus a viscous
term ``cᵢ·l̇ᵢ`` (``cᵢ = cables.axial_damping_n_s / Lᵢ``) only while the cable
is taut (a slack cable transmits nothing). Gravity acts at the centre of mass;
a floor plane and a box the size of the platform give contact with the floor.

The winches pay the cables out at their velocities (lag, limits and faults as
on the other plants, :class:`~adapters.sim.plant.SimPlant`): the free lengths
move linearly over each plant step and are handed to MuJoCo at every one of
its own steps (``rate_hz``, default 1 kHz). The model is built in code from
the robot profile (:func:`build_model`): there is no XML file to keep in sync.

``mujoco`` is an optional extra (``pip install "cdprctl[mujoco]"``); without
it, choosing this plant is a one-line profile error naming the extra.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from cdprctl.errors import ProfileError, SafetyStop
from cdprctl.geometry import kinematics, se3, statics

from .config import Push
from .faults import pushes
from .platform_model import axial_stiffness

if TYPE_CHECKING:
    from cdprctl.settings.profiles import RobotProfile

    from .plant import SimPlant

#: MuJoCo steps per second inside each plant step
RATE_HZ = 1000.0
#: the platform's box (m, full sizes) for contact with the floor: ACROBOT's 0.10 × 0.10 × 0.07 m
PLATFORM_BOX_M = (0.10, 0.10, 0.07)
#: a state past these speeds is a numerical blow-up, not a motion of a 1.5 kg platform on 0.2 m/s winches
MAX_SPEED_M_S = 20.0
MAX_RATE_RAD_S = 200.0


def _mujoco(section: str) -> Any:
    """The ``mujoco`` module, or a profile error naming the extra that brings it."""
    try:
        import mujoco
    except ImportError:
        raise ProfileError(
            'the dynamic plant needs MuJoCo, the optional extra [mujoco]: pip install "cdprctl[mujoco]"',
            field=f"adapters.{section}.plant",
        ) from None
    return mujoco


class BodyModel:
    """What the MuJoCo model is made of, read from a robot profile (SI units, platform frame)."""

    def __init__(self, robot: RobotProfile, section: str):
        ea = axial_stiffness(robot, "dynamic", section)
        inertia = robot.platform.inertia_kg_m2
        if inertia is None:
            raise ProfileError(
                f"the dynamic plant (adapters.{section}.plant) needs the platform's principal moments of inertia",
                field="platform.inertia_kg_m2",
            )
        self.exit_points = np.asarray(robot.geometry.exit_points_m, dtype=float)
        self.anchor_points = np.asarray(robot.geometry.anchor_points_m, dtype=float)
        self.ea = ea
        self.axial_damping = float(robot.cables.axial_damping_n_s or 0.0)
        self.mass = float(robot.platform.mass_kg)
        self.com = np.array(robot.platform.center_of_mass_m, dtype=float)
        self.inertia = np.array(inertia, dtype=float)


def build_model(body: BodyModel, free_lengths: np.ndarray, *, rate_hz: float = RATE_HZ, section: str = "sim") -> Any:
    """The MuJoCo model (``mujoco.MjModel``) of the robot: frame sites, the platform body, one tendon per cable.

    The platform body's frame is the platform frame F_p (its inertial frame at the
    centre of mass, principal axes along F_p's); tendon ``i`` runs from site
    ``exit{i}`` (world) to site ``anchor{i}`` (platform) with the spring dead
    band ``[0, free_lengths[i]]``. The integrator is MuJoCo's ``implicitfast``
    (damping implicit, springs explicit: stable while the fastest cable mode
    ω satisfies ω·Δt < 2; ACROBOT's is about 0.9 at 1 kHz).
    """
    mujoco = _mujoco(section)
    spec = mujoco.MjSpec()
    spec.modelname = "cdprctl_cdpr"
    spec.option.timestep = 1.0 / rate_hz
    spec.option.gravity = [0.0, 0.0, -statics.GRAVITY]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.1])
    for i, a in enumerate(body.exit_points):
        world.add_site(name=f"exit{i}", pos=a.tolist())
    platform = world.add_body(name="platform")
    platform.add_freejoint(name="platform")
    platform.explicitinertial = True
    platform.mass = body.mass
    platform.ipos = body.com.tolist()
    platform.inertia = body.inertia.tolist()
    half = [s / 2.0 for s in PLATFORM_BOX_M]
    platform.add_geom(name="platform_box", type=mujoco.mjtGeom.mjGEOM_BOX, size=half, mass=0.0)
    for i, b in enumerate(body.anchor_points):
        platform.add_site(name=f"anchor{i}", pos=b.tolist())
    L = np.asarray(free_lengths, dtype=float)
    for i in range(len(body.exit_points)):
        tendon = spec.add_tendon(
            name=f"cable{i}",
            stiffness=body.ea / L[i],
            springlength=[0.0, float(L[i])],
            damping=body.axial_damping / L[i],
        )
        tendon.wrap_site(f"exit{i}")
        tendon.wrap_site(f"anchor{i}")
    return spec.compile()


class MujocoPlatform:
    """One platform on its cables in MuJoCo: set the free lengths, step, read pose, twist and tensions.

    ``extra_damping`` (N·s/m and N·m·s/rad on the platform's six velocities)
    damps the body itself without moving its equilibrium: the cross-checks use
    it to let the platform settle; runs keep it 0.
    """

    def __init__(
        self,
        body: BodyModel,
        free_lengths: np.ndarray,
        bTp: np.ndarray,
        *,
        rate_hz: float = RATE_HZ,
        extra_damping: float = 0.0,
        section: str = "sim",
    ):
        self.mujoco = _mujoco(section)
        self.body = body
        self.model = build_model(body, free_lengths, rate_hz=rate_hz, section=section)
        self.data = self.mujoco.MjData(self.model)
        self.model.dof_damping[:] = extra_damping
        self.h = self.model.opt.timestep
        self.free_lengths = np.array(free_lengths, dtype=float)
        self.steps = 0
        #: the spring tensions averaged over the last :meth:`advance` (N), as a drive's filtered torque reads them
        self.mean_tensions = np.zeros(len(self.free_lengths))
        self.set_pose(bTp)

    # -- state
    def set_pose(self, bTp: np.ndarray, twist: np.ndarray | None = None) -> None:
        """Put the platform at ``bTp``, at rest or moving with the body twist ``twist`` (v, ω in F_p)."""
        d = self.data
        d.qpos[:3] = bTp[:3, 3]
        x, y, z, w = se3.quaternion_xyzw(bTp[:3, :3])
        d.qpos[3:7] = (w, x, y, z)  # MuJoCo's order
        d.qvel[:] = 0.0
        if twist is not None:  # the free joint's velocity: linear in the world frame, angular in the body's
            d.qvel[:3] = bTp[:3, :3].dot(twist[:3])
            d.qvel[3:] = twist[3:]
        self.set_free_lengths(self.free_lengths)
        self.mujoco.mj_forward(self.model, d)

    def pose(self) -> np.ndarray:
        """The platform pose ``bTp`` now."""
        d = self.data
        T = np.eye(4)
        T[:3, :3] = d.xmat[1].reshape(3, 3)
        T[:3, 3] = d.xpos[1]
        return T

    def twist(self) -> np.ndarray:
        """The platform's body twist (v, ω), both in F_p (v of the platform origin)."""
        d = self.data
        R = d.xmat[1].reshape(3, 3)
        return np.concatenate([R.T.dot(d.qvel[:3]), d.qvel[3:6]])

    def lengths(self) -> np.ndarray:
        """The cables' geometric lengths (exit → anchor) now."""
        return np.array(self.data.ten_length)

    def tensions(self) -> np.ndarray:
        """The cables' spring tensions (N) now: ``kᵢ·max(0, lᵢ − Lᵢ)`` (the damping force left out)."""
        L = self.free_lengths
        return (self.body.ea / L) * np.maximum(self.data.ten_length - L, 0.0)

    def energy(self) -> float:
        """Kinetic plus potential energy (J, gravity and the cables' springs) now."""
        e = self.data.energy
        return float(e[0] + e[1])

    # -- time
    def set_free_lengths(self, free_lengths: np.ndarray) -> None:
        """The cables' free lengths (m): spring dead bands, stiffness EA/L and damping (taut cables only)."""
        m = self.model
        L = self.free_lengths = np.asarray(free_lengths, dtype=float)
        m.tendon_lengthspring[:, 1] = L
        m.tendon_stiffness[:] = self.body.ea / L
        m.tendon_damping[:] = np.where(self.data.ten_length > L, self.body.axial_damping / L, 0.0)

    def advance(self, start: np.ndarray, rate: np.ndarray, duration: float) -> int:
        """Integrate ``duration`` s while the free lengths move from ``start`` at ``rate`` (m/s); the steps taken.

        Raises :class:`~cdprctl.errors.SafetyStop` when the state stops being
        finite or runs away (the step is named); the state is then left as it was
        before that step's failure was found.
        """
        n = max(1, math.ceil(duration / self.h - 1e-9))
        step = duration / n
        model, data, mj_step = self.model, self.data, self.mujoco.mj_step
        saved = model.opt.timestep
        model.opt.timestep = step
        # the loop below is set_free_lengths, mj_step, the checks and the tensions' sum, in place: at 1 kHz
        # numpy's per-call cost, not MuJoCo, is what a period pays
        ea, c = self.body.ea, self.body.axial_damping
        springs, stiffness, damping = model.tendon_lengthspring, model.tendon_stiffness, model.tendon_damping
        ten_length, qvel = data.ten_length, data.qvel
        L, taut, stretch = np.empty(len(start)), np.empty(len(start), dtype=bool), np.empty(len(start))
        total = np.zeros(len(start))
        limit = MAX_SPEED_M_S**2  # |q̇|² under it: both speeds within bounds; over it (or NaN): the full check
        try:
            for j in range(n):
                np.multiply(rate, (j + 0.5) * step, out=L)
                L += start
                springs[:, 1] = L
                np.divide(ea, L, out=stiffness)
                np.greater(ten_length, L, out=taut)
                np.divide(c, L, out=damping)
                damping *= taut
                mj_step(model, data)
                self.steps += 1
                if not float(np.dot(qvel, qvel)) < limit:  # False for NaN too
                    self._check()
                np.subtract(ten_length, L, out=stretch)
                np.maximum(stretch, 0.0, out=stretch)
                stretch *= stiffness
                total += stretch
        finally:
            model.opt.timestep = saved
        self.set_free_lengths(start + rate * duration)
        self._check()
        self.mean_tensions = total / n
        return n

    def _check(self) -> None:
        d = self.data
        v = d.qvel
        if not (np.isfinite(d.qpos).all() and np.isfinite(v).all()):
            raise SafetyStop(f"dynamic plant: the MuJoCo state is not finite at step {self.steps}")
        if np.linalg.norm(v[:3]) > MAX_SPEED_M_S or np.linalg.norm(v[3:]) > MAX_RATE_RAD_S:
            raise SafetyStop(
                f"dynamic plant: the platform runs away at MuJoCo step {self.steps} "
                f"(|v| {np.linalg.norm(v[:3]):.3g} m/s, |ω| {np.linalg.norm(v[3:]):.3g} rad/s): the model is unstable"
            )

    # -- linearisation (the cross-checks)
    def acceleration_jacobian(self, eps: float = 1e-7) -> np.ndarray:
        """``∂q̈/∂q`` (6×6) at the current pose, at rest, by central differences of MuJoCo's forward dynamics.

        Position perturbations along the free joint's velocity coordinates
        (``mj_integratePos``: world-frame translation, body-frame rotation).
        """
        mj = self.mujoco
        m, d = self.model, self.data
        q0, v0 = d.qpos.copy(), d.qvel.copy()
        J = np.zeros((6, 6))
        for j in range(6):
            acc = []
            for sign in (1.0, -1.0):
                d.qpos[:] = q0
                dq = np.zeros(6)
                dq[j] = sign * eps
                mj.mj_integratePos(m, d.qpos, dq, 1.0)
                d.qvel[:] = 0.0
                mj.mj_forward(m, d)
                acc.append(d.qacc.copy())
            J[:, j] = (acc[0] - acc[1]) / (2 * eps)
        d.qpos[:], d.qvel[:] = q0, v0
        mj.mj_forward(m, d)
        return J


class DynamicPlatform:
    """The plant's platform model ``dynamic``: MuJoCo's rigid body on the elastic cables (:class:`MujocoPlatform`).

    It starts at rest in the elastic plant's equilibrium at the initial pose
    (the same pretension, :func:`~cdprctl.geometry.statics.pretension`).
    :attr:`tensions` are the spring tensions averaged over the last plant
    step (what a drive's filtered torque reading reports; the instantaneous
    ones ring with the cables); :attr:`twist` the platform's body twist now.
    """

    name = "dynamic"

    def __init__(self, robot: RobotProfile, section: str, *, rate_hz: float = RATE_HZ):
        from .platform_model import ElasticPlatform

        _mujoco(section)  # the extra first: its absence is the first thing to say
        if robot.geometry.pulley_radius_m > 0.0:
            raise ProfileError(
                f"the dynamic plant (adapters.{section}.plant) has straight cables from point exits: MuJoCo's "
                "tendons cannot wrap a swivelling pulley (use the elastic plant, or pulley radius 0)",
                field="geometry.pulley_radius_m",
            )
        self.body = BodyModel(robot, section)
        self.elastic = ElasticPlatform(robot, section)  # the start: its equilibrium
        self.pushes = pushes(getattr(robot.adapters.get(section), "faults", None) or ())
        self.section = section
        self.rate_hz = rate_hz
        self.sim: MujocoPlatform | None = None
        self.tensions: np.ndarray | None = None
        self.twist: np.ndarray = np.zeros(6)
        self.failed: str | None = None

    def place(self, plant: SimPlant, bTp: np.ndarray) -> None:
        """Put the platform at rest at the elastic equilibrium of its pretensioned cables near ``bTp``."""
        self.elastic.place(plant, bTp)  # plant.bTp, plant.lengths (the free lengths) at the equilibrium
        self._start(plant)

    def hang(self, plant: SimPlant, bTp: np.ndarray, free_lengths: np.ndarray) -> None:
        """Cables of ``free_lengths``: the platform at rest at their equilibrium nearest ``bTp`` (a robot kept
        between commands)."""
        self.elastic.hang(plant, bTp, free_lengths)
        self._start(plant)

    def kinematics(self, plant: SimPlant) -> tuple[np.ndarray, np.ndarray]:
        """True ``(A, l)`` at the plant's pose (point exits: MuJoCo's tendons run straight from them)."""
        return plant.cables.jacobian_and_lengths(plant.bTp)

    def _start(self, plant: SimPlant) -> None:
        self.sim = MujocoPlatform(self.body, plant.lengths, plant.bTp, rate_hz=self.rate_hz, section=self.section)
        self.tensions = self.sim.tensions()
        self.sim.mean_tensions = self.tensions.copy()
        self.twist = np.zeros(6)

    def _advance(self, sim: MujocoPlatform, t0: float, start: np.ndarray, rate: np.ndarray, h: float) -> None:
        """Advance ``h`` s from plant time ``t0``, striking the platform at each push that falls inside."""
        t, done = t0, 0.0
        while self.pushes and self.pushes[0].at_s < t0 + h - 1e-9:
            push = self.pushes.pop(0)
            before = max(0.0, push.at_s - t)
            if before > 1e-9:
                sim.advance(start + rate * done, rate, before)
                t, done = t + before, done + before
            _struck(sim, push)
        if h - done > 1e-9:
            sim.advance(start + rate * done, rate, h - done)
        else:
            sim.set_free_lengths(start + rate * h)

    def step(self, plant: SimPlant, v_mean: np.ndarray, h: float) -> None:
        """Pay the cables out at ``v_mean`` for ``h`` s while MuJoCo moves the platform."""
        sim = self.sim
        assert sim is not None, "place() first"
        start = plant.lengths
        bTp = plant.bTp
        if self.failed is None:
            try:
                self._advance(sim, plant.t, start, v_mean, h)
            except SafetyStop as exc:
                self.failed = f"{exc} (t = {plant.t + h:.3f} s)"
                raise SafetyStop(self.failed) from None
            new = sim.pose()
            if plant.history is not None:  # the step as the screw motion between its two poses
                plant.history.record(plant.t, bTp, se3.log_map(se3.inverse(bTp).dot(new)) / h, h)
            # the tensions over the step, not at its last instant: the taut cables ring at 20-140 Hz with
            # micrometre amplitudes that swing a 7e4 N/m cable's tension by a newton
            plant.bTp, self.tensions, self.twist = new, sim.mean_tensions.copy(), sim.twist()
        elif plant.history is not None:
            plant.history.record(plant.t, bTp, np.zeros(6), h)
        plant.lengths = start + v_mean * h


def _struck(sim: MujocoPlatform, push: Push) -> None:
    """Apply a push's impulses to the platform now (linear through the centre of mass, angular about it)."""
    body, d = sim.body, sim.data
    R = d.xmat[1].reshape(3, 3)
    I_c = np.diag(body.inertia)
    # the free joint's linear velocity is the platform origin's (world frame), its angular one body-frame
    omega_b = np.linalg.solve(I_c, R.T.dot(np.asarray(push.angular_impulse_n_m_s)))
    dv_com = np.asarray(push.impulse_n_s) / body.mass
    d.qvel[:3] += dv_com - R.dot(np.cross(omega_b, body.com))
    d.qvel[3:6] += omega_b
    sim.mujoco.mj_forward(sim.model, d)


def mass_matrix(mass: float, com_p: np.ndarray, inertia_com: np.ndarray) -> np.ndarray:
    """The platform's 6×6 spatial inertia for body twists (v of the platform origin, ω), in F_p.

    ``[[m I, −m [c]×], [m [c]×, I_c − m [c]×²]]`` with ``I_c`` the inertia about the
    centre of mass ``c`` (principal axes along F_p's).
    """
    c = np.asarray(com_p, dtype=float)
    C = se3.skew(c)
    M = np.zeros((6, 6))
    M[:3, :3] = mass * np.eye(3)
    M[:3, 3:] = -mass * C
    M[3:, :3] = mass * C
    M[3:, 3:] = np.diag(inertia_com) - mass * C.dot(C)
    return M


def small_oscillation_frequencies(
    cables: kinematics.CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float,
    mass: float,
    com_p: np.ndarray,
    inertia_com: np.ndarray,
) -> np.ndarray:
    """Natural frequencies (Hz, ascending) of the platform about the elastic equilibrium ``bTp``.

    The generalised eigenvalues ω² of ``K v = ω² M v``, ``K`` minus the elastic
    plant's stiffness (:func:`cdprctl.geometry.statics.stiffness`), ``M`` the
    spatial inertia (:func:`mass_matrix`).
    """
    K = -statics.stiffness(cables, bTp, free_lengths, ea, mass, com_p)
    K = 0.5 * (K + K.T)  # symmetric at an equilibrium; remove round-off
    M = mass_matrix(mass, com_p, inertia_com)
    w2 = np.linalg.eigvals(np.linalg.solve(M, K)).real
    return np.sort(np.sqrt(np.maximum(w2, 0.0))) / (2 * math.pi)
