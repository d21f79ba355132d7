"""Static equilibrium of a suspended CDPR with elastic cables that go slack.

Each cable is a one-sided spring: tension ``τ_i = k_i·max(0, l_i(x) − L_i)`` with ``k_i = EA_i / L_i``,
``L_i`` the free (paid-out) length and ``l_i`` the geometric exit→anchor distance of
:class:`~cdprctl.geometry.kinematics.CableGeometry`. The platform (mass ``m``, centre of mass ``c`` in
its own frame) hangs where the cables and gravity (``g`` along −z of the base) balance: the minimum of

    U(x) = Σ ½ k_i (l_i − L_i)₊² + m g z_G(x),

found by Newton's method on SE(3): at a pose ``T`` the step is a body twist ``ξ`` (``T ← T·exp(ξ)``,
:func:`~cdprctl.geometry.se3.exp_map`) minimising the second-order model of ``ξ ↦ U(T·exp(ξ))``.

Frames and signs. Wrenches are in the platform frame, ``(force, moment about the platform origin)``.
The gradient of ``ξ ↦ U(T·exp(ξ))`` at 0 is ``Aᵀτ + m g [e, c × e]`` (``A`` the forward Jacobian,
``e = pRb·e_z`` the base's up axis in the platform frame), and the net wrench on the platform is its
opposite: the cables pull with ``Wτ = −Aᵀτ``, gravity pushes with ``−m g [e, c × e]``.

Convergence is measured by the relative residual
``√(|f|² + (|n| / ℓ)²) / (m g)`` of the net wrench ``(f, n)``, with ``ℓ`` the characteristic length of
the platform: the largest distance of an anchor or the centre of mass from the platform origin (1 m for
a point platform). The second derivatives below are in exp coordinates, from
``exp(ξ) ≈ I + ξ^ + ½ξ^²``: a platform point ``b`` moves by ``δ = (v + ω×b) + ½ ω×(v + ω×b)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from scipy.linalg import lapack

from . import pulleys, se3
from .kinematics import CableGeometry

#: standard gravity (m/s²), along −z of the base frame
GRAVITY = 9.81
#: residual of the pretension's force and moment balance, relative to the weight, above which it failed
PRETENSION_TOL = 1e-8

_EPS = float(np.finfo(float).eps)
_F = TypeVar("_F", float, np.ndarray)  # one value, or one per run
#: relative wrench below which a step is Newton's on the balance rather than on the energy (see _model_step)
POLISH_RESIDUAL = 1e-2
#: :func:`solve`'s defaults: relative wrench residual, Newton steps, travel from the start (m)
TOL, MAX_ITER, MAX_TRAVEL = 1e-10, 50, 0.25
#: trust region of a Newton step: at most this far (m) and this much rotation (rad)
STEP_MAX_M, STEP_MAX_RAD = 0.1, 0.5
#: the line search: sufficient decrease (Armijo) factor and at most this many halvings
ARMIJO, HALVINGS = 1e-4, 40


@dataclass(frozen=True)
class Equilibrium:
    """A static equilibrium found by :func:`solve`."""

    bTp: np.ndarray  # 4×4 pose at equilibrium
    tensions: np.ndarray  # (m,) N
    lengths: np.ndarray  # (m,) geometric lengths at bTp, m
    taut: np.ndarray  # (m,) bool, tension > 0
    iterations: int  # Newton steps taken (0: the start pose already balanced)
    residual: float  # relative net wrench at bTp (see the module docstring)
    jacobian: np.ndarray  # (m, 6) forward Jacobian A at bTp (rows dl_i/dξ; over the pulleys where there are)
    displacement: np.ndarray  # (6,) the sum of the Newton steps' body twists: to first order the twist from the start pose to bTp (a warm start's correction, not its log map)


class EquilibriumError(ValueError):
    """No static equilibrium: the solve did not converge, or the cables cannot hold the platform."""


def cable_lengths(
    cables: CableGeometry, bTp: np.ndarray, *, pulley_radius: float | np.ndarray = 0.0, pulley_entry: str = "above"
) -> np.ndarray:
    """Geometric cable lengths (m) at ``bTp``: exit→anchor distances, or over the pulleys when
    ``pulley_radius`` > 0 (:mod:`.pulleys`, measured from the nominal exit points)."""
    if not np.any(np.asarray(pulley_radius) > 0.0):
        return cables.lengths(bTp)
    anchors = cables.b @ bTp[:3, :3].T + bTp[:3, 3]
    return pulleys.pulley_paths(cables.a, pulley_radius, anchors, entry=pulley_entry).lengths


def _springs(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    pulley_radius: float | np.ndarray,
    pulley_entry: str,
) -> tuple[np.ndarray, np.ndarray]:
    """The cables as one-sided springs at ``bTp``: stiffnesses ``EA_i / L_i`` (N/m), stretches ``(l_i − L_i)₊`` (m)."""
    L = np.asarray(free_lengths, dtype=float)
    lengths = cable_lengths(cables, bTp, pulley_radius=pulley_radius, pulley_entry=pulley_entry)
    return np.asarray(ea, dtype=float) / L, np.maximum(lengths - L, 0.0)


def tensions(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    *,
    pulley_radius: float | np.ndarray = 0.0,
    pulley_entry: str = "above",
) -> np.ndarray:
    """Cable tensions (N) at pose ``bTp``: ``k_i·max(0, l_i − L_i)``, ``k_i = EA_i / L_i``."""
    k, stretch = _springs(cables, bTp, free_lengths, ea, pulley_radius, pulley_entry)
    return k * stretch


def potential(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
    *,
    pulley_radius: float | np.ndarray = 0.0,
    pulley_entry: str = "above",
) -> float:
    """Potential energy (J) at ``bTp``: the cables' elastic energy plus ``m g z_G`` (z_G in the base frame)."""
    k, stretch = _springs(cables, bTp, free_lengths, ea, pulley_radius, pulley_entry)
    z_g = float(bTp[2, :3] @ np.asarray(com_p, dtype=float)) + float(bTp[2, 3])
    return 0.5 * float(np.sum(k * stretch * stretch)) + mass * GRAVITY * z_g


def wrench(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
    *,
    pulley_radius: float | np.ndarray = 0.0,
    pulley_entry: str = "above",
) -> np.ndarray:
    """Net wrench (6,) on the platform at ``bTp``, cables plus gravity, in the platform frame.

    ``(force (N), moment about the platform origin (N·m))``, both expressed in the platform frame; it is
    ``−∇U`` with respect to a body twist displacement ``bTp·exp(ξ)``.
    """
    model = _Model(cables, free_lengths, ea, mass, com_p, pulley_radius, pulley_entry)
    return -model.evaluate(bTp).gradient


def stiffness(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
    *,
    pulley_radius: float | np.ndarray = 0.0,
    pulley_entry: str = "above",
) -> np.ndarray:
    """Stiffness (6×6): ``d wrench(bTp·exp(ξ)) / dξ`` at ξ = 0, ξ a body twist displacement.

    The wrench is :func:`wrench`'s (platform frame at the displaced pose). At an equilibrium this is
    minus the (symmetric) Hessian of ``ξ ↦ U(bTp·exp(ξ))``; away from one it differs from it by the
    term that the frame's own rotation gives the (non-zero) wrench, so it is not symmetric there.
    """
    model = _Model(cables, free_lengths, ea, mass, com_p, pulley_radius, pulley_entry)
    return -model.evaluate(bTp).wrench_derivative()


def solve(
    cables: CableGeometry,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
    bTp0: np.ndarray,
    *,
    tol: float = TOL,
    max_iter: int = MAX_ITER,
    max_travel: float = MAX_TRAVEL,
    pulley_radius: float | np.ndarray = 0.0,
    pulley_entry: str = "above",
) -> Equilibrium:
    """The static equilibrium nearest ``bTp0`` (a warm start), by a damped Newton method on SE(3).

    Each iteration re-evaluates which cables are taut and steps by ``ξ = −H⁻¹∇U`` (body exp
    coordinates) on the local model in which every cable is a one-sided spring along its linearised
    length, its taut set iterated to consistency (so a step that slackens or tightens cables lands
    near the true minimum). Where ``H`` is not positive definite (fewer than six taut cables away
    from the hanging pose) the step is saddle-free Newton (``|H|``: eigenvalues by their absolute
    values), continued while the energy falls. Steps are limited to 0.1 m / 0.5 rad and backtracked
    until ``U`` decreases. With no cable taut the platform drops straight down to where the first
    cable takes its weight. Within 1 % of balance (:data:`POLISH_RESIDUAL`), six cables or more taut and
    the taut set settled, the step is Newton's on the wrench balance itself (its derivative ``D`` in the
    moving frame), and the steps after it reuse ``D``'s LU factors (chord steps) while the taut set holds
    and each cuts the residual tenfold.

    Converged when the relative wrench residual (module docstring) is at most ``tol``, or, for cables
    so stiff that ``tol`` is below the rounding of the tensions, at most ``ε·Σ k_i l_i / (m g)`` (the
    residual that one ulp of every length gives; 1e-11 for ACROBOT at EA = 1e5 N).

    ``bTp0`` must be a rigid transform. From the last two equilibria of a smooth motion, the start
    :func:`extrapolated_start` typically needs 1–2 iterations where the last equilibrium itself needs
    3–4 (with free lengths paid out the platform starts with every cable slack there and drops first).

    ``pulley_radius`` > 0 (m, one or per cable) puts the exits on swivelling pulleys (:mod:`.pulleys`,
    the cable entering along the swivel axis from ``pulley_entry``); free lengths then count from the
    nominal exit points ``A_i``.

    Raises :class:`EquilibriumError` (one-line reason) when not converged in ``max_iter`` steps or
    when the pose moves more than ``max_travel`` m from ``bTp0`` (the cables cannot hold it there).
    """
    model = _Model(cables, free_lengths, ea, mass, com_p, pulley_radius, pulley_entry)
    return model.solve(np.array(bTp0, dtype=float), tol, max_iter, max_travel)  # a copy: the result owns it


def energy_noise(tension_length: _F, weight: float, z: _F) -> _F:
    """Rounding level of ``U`` (J) where ``Σ τ_i l_i = tension_length`` and the platform is at height ``z``:
    energy changes below it are not resolvable (one value or one per run)."""
    return 64.0 * _EPS * (tension_length + weight * (abs(z) + 1.0))


def tolerance_floor(stiffness_length: _F, weight: float) -> _F:
    """The relative residual that one ulp of every length gives, ``ε·Σ k_i l_i / (m g)`` (see :func:`solve`)."""
    return _EPS * stiffness_length / weight


class Solver:
    """:func:`solve` for one robot, again and again (a plant's every step): the constants, the checks of
    stiffness and pulleys and the problem's object are made at the first call and kept; each call is
    :func:`solve` with the same arguments, to the bit."""

    def __init__(
        self,
        cables: CableGeometry,
        ea: float | np.ndarray,
        mass: float,
        com_p: np.ndarray,
        *,
        pulley_radius: float | np.ndarray = 0.0,
        pulley_entry: str = "above",
    ):
        self.cables, self.ea, self.mass, self.com = cables, ea, mass, np.array(com_p, dtype=float)
        self.pulley_radius, self.pulley_entry = pulley_radius, pulley_entry
        self._model: _Model | None = None

    def solve(
        self,
        free_lengths: np.ndarray,
        bTp0: np.ndarray,
        *,
        tol: float = TOL,
        max_iter: int = MAX_ITER,
        max_travel: float = MAX_TRAVEL,
    ) -> Equilibrium:
        """:func:`solve` of these cables on ``free_lengths`` from ``bTp0``."""
        model = self._model
        if model is None:
            model = self._model = _Model(
                self.cables, free_lengths, self.ea, self.mass, self.com, self.pulley_radius, self.pulley_entry
            )
        else:
            model.reset(free_lengths)
        return model.solve(np.array(bTp0, dtype=float), tol, max_iter, max_travel)  # a copy: the result owns it


def extrapolated_start(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Warm start for the next :func:`solve` of a smooth motion: ``current`` moved again by the last step.

    ``current·exp(log(previous⁻¹·current))``: through log/exp, so the rotation stays orthonormal (the
    plain product ``current·previous⁻¹·current``, repeated step after step, loses that geometrically).
    """
    return current.dot(se3.exp_map(se3.log_map(se3.inverse(previous).dot(current)), 1.0))


class _State:
    """Everything at one pose: lengths, Jacobian, tensions, energy, gradient."""

    __slots__ = (
        "model",
        "bTp",
        "A",
        "lengths",
        "free",
        "swivel",
        "excess",
        "stretch",
        "tensions",
        "energy",
        "gradient",
        "up",
        "geometric",
    )

    def __init__(self, model: _Model, bTp: np.ndarray):
        self.model = model
        self.bTp = bTp
        self.swivel: tuple[np.ndarray, np.ndarray] | None = None
        self.geometric: tuple[np.ndarray, np.ndarray] | None = None  # see hessian()
        if model.pulley_radius is None:
            A, lengths = model.cables.jacobian_and_lengths(bTp)
            self.free = lengths  # the straight part: all of it
        else:
            A, lengths = self._over_pulleys(model, model.pulley_radius, bTp)
        self.A, self.lengths = A, lengths
        self.excess = excess = lengths - model.L  # < 0: slack by that much
        self.stretch = stretch = np.maximum(excess, 0.0)
        self.tensions = t = model.k * stretch
        self.up = up = bTp[2, :3]  # pRb e_z: the base's z axis in the platform frame (third row of bTp)
        self.energy = 0.5 * float(t.dot(stretch)) + float(model.gravity_energy.dot(bTp[2]))
        self.gradient = A.T.dot(t) + model.gravity_gradient.dot(up)

    def _over_pulleys(self, model: _Model, radius: np.ndarray, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, lengths)`` over the pulleys; sets the straight parts and the swivel term of the Hessian."""
        b, R = model.cables.b, bTp[:3, :3]
        paths = pulleys.pulley_paths(model.cables.a, radius, b.dot(R.T) + bTp[:3, 3], entry=model.entry)
        # rows [u_i, b_i × u_i] and [n_i, b_i × n_i] (u, n in the platform frame) from one batched product
        un = np.stack((paths.units.dot(R), paths.normals.dot(R)), axis=2)  # m×3×2: Rᵀu_i, Rᵀn_i
        rows = np.matmul(model.point_rows, un)  # m×6×2
        self.free = paths.straight
        # the swivel's part of the length's Hessian, −(ρ_T/ρ_B) n nᵀ / f, as rows [n, b × n] and factors
        self.swivel = (rows[:, :, 1], paths.swivel_ratio / paths.straight)
        return rows[:, :, 0], paths.lengths

    @property
    def taut(self) -> np.ndarray:
        """Which cables carry tension."""
        return self.stretch > 0.0

    def residual(self) -> float:
        """The relative net wrench (module docstring)."""
        g = self.gradient
        return math.sqrt(float(g.dot(g * self.model.residual_metric))) / self.model.weight

    def _geometric(self, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(s, G)``: the tensions per (straight) length ``s_i`` and the Hessian's terms linear in ``s_i``,
        ``τ_i u_i`` and ``e`` (constants ``C``) plus the pulleys' swivel term; the Hessian is then
        ``Σ (axial_i − s_i) A_iᵀA_i + G``."""
        t = self.tensions
        s = t / self.free  # the geometric stiffness of a taut cable
        A = self.A
        tu = A[:, :3] * t[:, None]
        G = np.concatenate((s, tu.ravel(), self.up)).dot(C).reshape(6, 6)
        if self.swivel is not None:
            rows, factor = self.swivel
            G -= (rows.T * (t * factor)).dot(rows)
        return s, G

    def hessian(self, axial: np.ndarray | None = None) -> np.ndarray:
        """Symmetric Hessian of ``ξ ↦ U(bTp·exp(ξ))`` at 0.

        ``axial``: the cables' axial stiffness in a model of which cables are taut (by default ``k_i``
        for the taut ones: the true Hessian). The rest is computed once per state.
        """
        if self.geometric is None:
            self.geometric = self._geometric(self.model.hessian_terms)
        s, G = self.geometric
        if axial is None:
            axial = self.model.k * (self.stretch > 0.0)
        A = self.A
        return (A.T * (axial - s)).dot(A) + G

    def wrench_derivative(self) -> np.ndarray:
        """``d gradient(bTp·exp(ξ)) / dξ`` at 0: the Hessian plus the frame-rotation term of the gradient."""
        s, G = self._geometric(self.model.derivative_terms)
        A = self.A
        return (A.T * (self.model.k * (self.stretch > 0.0) - s)).dot(A) + G


def _coupling(x: np.ndarray, b: np.ndarray, symmetric: bool) -> np.ndarray:
    """Second-order terms of a force ``x`` applied at platform point ``b`` (6×6), in exp coordinates.

    Symmetric (Hessian): ``[[0, ½[x]×], [−½[x]×, ½(x bᵀ + b xᵀ) − (x·b) I]]``, from ``½ x·(ω × δ₁)``.
    Otherwise (derivative of the gradient in the moving frame): ``[[0, [x]×], [0, x bᵀ − (x·b) I]]``.
    """
    out = np.zeros((6, 6))
    X = _skew(x)
    if symmetric:
        out[:3, 3:] = 0.5 * X
        out[3:, :3] = -0.5 * X
        out[3:, 3:] = 0.5 * (np.outer(x, b) + np.outer(b, x)) - float(x @ b) * np.eye(3)
    else:
        out[:3, 3:] = X
        out[3:, 3:] = np.outer(x, b) - float(x @ b) * np.eye(3)
    return out


class _Constants:
    """What depends only on the geometry, the mass and the centre of mass: built once, reused by every call."""

    def __init__(self, cables: CableGeometry, mass: float, com_p: np.ndarray):
        self.cables, self.b, self.mass = cables, cables.b, mass
        self.com = com = np.array(com_p, dtype=float)
        self.com_list = com.tolist()
        self.weight = weight = mass * GRAVITY
        if not weight > 0.0:
            raise ValueError(f"platform mass must be positive, got {mass}")
        b = cables.b
        radius = max(float(np.sqrt((b * b).sum(axis=1)).max(initial=0.0)), float(np.linalg.norm(com)))
        self.scale = scale = radius if radius > 0.0 else 1.0
        self.residual_metric = np.array([1.0, 1.0, 1.0, scale**-2, scale**-2, scale**-2])
        # metric of the saddle-free step (its square root): rotations weighted by the platform's size
        self.damping_sqrt = np.array([1.0, 1.0, 1.0, scale, scale, scale])
        # U_gravity = m g (e·c + z) = gravity_energy · (third row of bTp)
        self.gravity_energy = weight * np.append(com, 1.0)
        # its gradient m g [e, c × e] = gravity_gradient · e
        self.gravity_gradient = weight * np.vstack([np.eye(3), _skew(com)])
        eye = np.eye(3)
        # [I; [b_i]×] per cable (m×6×3): a unit vector x at anchor b_i → the row [x, b_i × x]
        self.point_rows = np.array([np.vstack([eye, _skew(bi)]) for bi in b]).reshape(len(b), 6, 3)
        terms = {}
        for symmetric in (True, False):
            rows = []
            for bi in b:  # J_iᵀJ_i, J_i = [I, −[b_i]×]: δ₁ = J_i ξ
                J = np.hstack([eye, -_skew(bi)])
                rows.append((J.T @ J).ravel())
            for bi in b:
                rows.extend(_coupling(eye[k], bi, symmetric).ravel() for k in range(3))
            rows.extend(weight * _coupling(eye[k], com, symmetric).ravel() for k in range(3))
            terms[symmetric] = np.array(rows)
        self.hessian_terms, self.derivative_terms = terms[True], terms[False]

    def matches(self, cables: CableGeometry, mass: float, com_p: np.ndarray) -> bool:
        """Whether these constants are those of ``(cables, mass, com_p)``."""
        return (
            cables is self.cables
            and cables.b is self.b
            and mass == self.mass
            and np.asarray(com_p, dtype=float).tolist() == self.com_list
        )


_last_constants: list[_Constants] = []  # the plant calls with one geometry: a one-entry cache


def _constants(cables: CableGeometry, mass: float, com_p: np.ndarray) -> _Constants:
    """The :class:`_Constants` of ``(cables, mass, com_p)``, from the one-entry cache when they match."""
    if _last_constants and _last_constants[0].matches(cables, mass, com_p):
        return _last_constants[0]
    c = _Constants(cables, float(mass), com_p)
    _last_constants[:] = [c]
    return c


class _Model:
    """One equilibrium problem: the constants plus the free lengths and stiffnesses."""

    def __init__(
        self,
        cables: CableGeometry,
        free_lengths: np.ndarray,
        ea: float | np.ndarray,
        mass: float,
        com_p: np.ndarray,
        pulley_radius: float | np.ndarray = 0.0,
        pulley_entry: str = "above",
    ):
        const = _constants(cables, mass, com_p)
        self.pulley_radius: np.ndarray | None = None
        if isinstance(pulley_radius, float | int):
            if pulley_radius < 0.0:
                raise ValueError(f"pulley radius must not be negative, got {pulley_radius}")
            if pulley_radius > 0.0:
                self.pulley_radius = np.asarray(float(pulley_radius))
        else:
            radius = np.asarray(pulley_radius, dtype=float)
            if (radius < 0.0).any():
                raise ValueError(f"pulley radius must not be negative, got {pulley_radius}")
            if (radius > 0.0).any():
                self.pulley_radius = radius
        self.entry = pulley_entry
        self.cables = cables
        self.ea = ea
        self.reset(free_lengths)
        self.weight = const.weight
        self.scale = const.scale
        self.residual_metric = const.residual_metric
        self.damping_sqrt = const.damping_sqrt
        self.gravity_energy = const.gravity_energy
        self.gravity_gradient = const.gravity_gradient
        self.point_rows = const.point_rows
        self.hessian_terms = const.hessian_terms
        self.derivative_terms = const.derivative_terms

    def reset(self, free_lengths: np.ndarray) -> None:
        """The problem of other free lengths (the rest of the model as it is), nothing kept of the last solve."""
        self.L = L = np.asarray(free_lengths, dtype=float)
        if not min(L.tolist()) > 0.0:  # (a list's min: a third of an array reduction's cost at this size)
            raise ValueError(f"free lengths must be positive, got {L.min()} m")
        k = np.asarray(self.ea, dtype=float) / L
        if not min(k.tolist()) > 0.0:
            raise ValueError("axial stiffnesses EA must be positive")
        self.k = k if k.shape == L.shape else np.broadcast_to(k, L.shape)
        # the LU factors of the last near-balance step's D and its taut set, while its full step held (_chord_step)
        self._chord: tuple[np.ndarray, np.ndarray, list[bool]] | None = None

    def evaluate(self, bTp: np.ndarray) -> _State:
        """The state at pose ``bTp``."""
        return _State(self, bTp)

    def energy_noise(self, state: _State) -> float:
        """Rounding level of ``U`` at ``state``: energy changes below it are not resolvable."""
        return energy_noise(float(state.tensions.dot(state.lengths)), self.weight, float(state.bTp[2, 3]))

    def solve(self, bTp0: np.ndarray, tol: float, max_iter: int, max_travel: float) -> Equilibrium:
        """:func:`solve` on this model."""
        state = self.evaluate(bTp0)
        x0, y0, z0 = bTp0[:3, 3].tolist()
        tol = max(tol, tolerance_floor(float(self.k.dot(state.lengths)), self.weight))
        guess: list[bool] | None = None  # the taut set of the last step's model
        moved: np.ndarray | None = None  # the sum of the steps taken
        for it in range(max_iter + 1):
            residual = state.residual()
            if residual <= tol:
                if moved is None:
                    moved = np.zeros(6)
                return Equilibrium(state.bTp, state.tensions, state.lengths, state.taut, it, residual, state.A, moved)
            if it == max_iter:
                break
            chord = self._chord_step(state, residual) if self._chord is not None else None
            if chord is None:
                state, guess, taken = self._step(state, guess, residual)
            else:
                state, taken = chord
            moved = taken if moved is None else moved + taken
            x, y, z = state.bTp[:3, 3].tolist()
            travel = math.sqrt((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2)
            if travel > max_travel:
                raise EquilibriumError(
                    f"the cables cannot hold the platform: it ran {travel:.3f} m from the start pose "
                    f"(limit {max_travel} m) with {int(state.taut.sum())} of {len(self.L)} cables taut"
                )
        raise EquilibriumError(
            f"static equilibrium did not converge in {max_iter} Newton steps "
            f"(relative wrench residual {residual:.1e} > {tol:.0e}, {int(state.taut.sum())} cables taut)"
        )

    def _step(
        self, state: _State, guess: list[bool] | None, residual: float
    ) -> tuple[_State, list[bool] | None, np.ndarray]:
        """One damped Newton step from ``state`` (of relative wrench ``residual``), or the drop to the first
        taut cable when none is; with the taut set of the step's model (``guess``: the last one's) and the
        body twist of the step."""
        taut = (state.excess > 0.0).tolist()
        if not any(taut):
            if guess is not None:  # still none taut after the model's step: drop to where one is
                drop = self._drop(state)
                return self.evaluate(state.bTp.dot(se3.exp_map(drop, 1.0))), None, drop
            # first try the model with every cable in it: free lengths paid out since the last pose
            guess = [True] * len(self.L)
        # next to balance with the platform held in every direction (six taut cables or more)
        near = residual <= POLISH_RESIDUAL and taut.count(True) >= 6
        xi, curved, guess = self._model_step(state, taut, guess, near)
        slope = float(state.gradient.dot(xi))
        if slope >= 0.0:  # the active-set model's step is not downhill: today's taut set
            xi, curved = self._newton(state.hessian(), state.gradient)
            slope, guess = float(state.gradient.dot(xi)), None
        vx, vy, vz, wx, wy, wz = xi.tolist()
        # trust region: 0.1 m, 0.5 rad per step
        v2, w2 = vx * vx + vy * vy + vz * vz, wx * wx + wy * wy + wz * wz
        if not math.isfinite(v2 + w2):
            raise EquilibriumError("static equilibrium: non-finite Newton step (singular stiffness)")
        reach = min(
            STEP_MAX_M / math.sqrt(v2) if v2 > 0.0 else math.inf, STEP_MAX_RAD / math.sqrt(w2) if w2 > 0.0 else math.inf
        )
        scale = min(1.0, reach)
        noise = self.energy_noise(state)
        for _ in range(HALVINGS):
            trial = self.evaluate(state.bTp.dot(se3.exp_map(xi, scale)))
            if trial.energy - state.energy <= ARMIJO * scale * slope + noise:
                break
            scale *= 0.5
        else:
            raise EquilibriumError("static equilibrium: the line search found no decrease of the potential energy")
        if scale != 1.0:
            self._chord = None
        if curved and scale == 1.0:
            # negative curvature: the model has no minimum that way, so go on while the energy falls
            while 2.0 * scale <= reach:
                further = self.evaluate(state.bTp.dot(se3.exp_map(xi, 2.0 * scale)))
                if further.energy >= trial.energy:
                    break
                trial, scale = further, 2.0 * scale
        return trial, guess, xi if scale == 1.0 else xi * scale

    def _model_step(
        self, state: _State, taut: list[bool], guess: list[bool] | None, near: bool = False
    ) -> tuple[np.ndarray, bool, list[bool]]:
        """Minimiser of the local piecewise-quadratic model: cables ``½k_i(e_i + A_iξ)₊²`` plus the rest.

        The taut set of the model is found by iterating it on the predicted stretches ``e_i + A_iξ``
        (an active-set Newton method): a step that slackens or tightens cables then lands near the true
        minimum instead of on the far side of a kink. It starts from ``guess`` (the last step's set) where
        given (``taut``: today's). Returns the step, whether the model had negative curvature, and the
        model's taut set.

        ``near`` (the wrench within :data:`POLISH_RESIDUAL` of balance): the first step is Newton's on the
        balance itself, ``ξ = −D⁻¹∇U`` with ``D`` the derivative of the gradient in the moving frame
        (:meth:`_State.wrench_derivative`), not on the quadratic model of ``U``: the model's symmetric
        Hessian leaves out the turn of the frame under the residual wrench, so its step misses the
        balance by a term of the residual squared that ``D``'s does not (on ACROBOT's warm-started plant
        steps ``H``'s step leaves 3–5 times the residual ``D``'s does).
        """
        A, e = state.A, state.excess
        active = taut
        self._chord = None
        if guess is None or guess == active:
            info = 1
            if near:
                lu, piv, x, info = lapack.dgesv(state.wrench_derivative(), state.gradient)
            if info == 0:
                xi, curved = -x, False
                self._chord = (lu, piv, active)
            else:
                xi, curved = self._newton(state.hessian(), state.gradient)
        else:
            # the last step's model set, where it differs from today's taut set: a cable on the verge of
            # going taut again then stays in the model rather than flip in and out from step to step
            active = guess
            xi, curved = self._model_newton(state, np.array(guess))
        for _ in range(8):
            predicted = e + A.dot(xi) > 0.0
            as_list = predicted.tolist()
            if as_list == active or not any(as_list):
                break
            active = as_list
            xi, curved = self._model_newton(state, predicted)
            self._chord = None
        return xi, curved, active

    def _chord_step(self, state: _State, residual: float) -> tuple[_State, np.ndarray] | None:
        """The last near-balance step's ``D`` again, on today's gradient (a chord step); None where its taut set
        no longer holds or the step does not lower the energy.

        Next to the balance, ``D`` changes by about the step just taken (1e-7 of it on ACROBOT's warm-started
        solves), so the chord step converges as Newton's would, without a new ``D``. A chord step that does
        not cut the residual (``residual`` at ``state``) tenfold is the last: the next step is Newton's.
        """
        assert self._chord is not None
        lu, piv, active = self._chord
        if (state.excess > 0.0).tolist() != active:
            self._chord = None
            return None
        x, info = lapack.dgetrs(lu, piv, state.gradient)
        xi = -x
        slope = float(state.gradient.dot(xi))
        if info != 0 or not slope < 0.0:
            self._chord = None
            return None
        trial = self.evaluate(state.bTp.dot(se3.exp_map(xi, 1.0)))
        if trial.energy - state.energy > ARMIJO * slope + self.energy_noise(state):
            self._chord = None
            return None
        if trial.residual() > 0.1 * residual:
            self._chord = None
        return trial, xi

    def _model_newton(self, state: _State, active: np.ndarray) -> tuple[np.ndarray, bool]:
        """:meth:`_newton` on the model whose taut cables are ``active``."""
        A = state.A
        axial = self.k * active
        g0 = state.gradient - A.T.dot(state.tensions)  # gravity's part
        return self._newton(state.hessian(axial), g0 + A.T.dot(axial * state.excess))

    def _newton(self, H: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, bool]:
        """``(−H⁻¹g, False)`` by Cholesky; where ``H`` is not positive definite, ``(−|H|⁻¹g, True)``.

        ``|H|``: ``H`` with its eigenvalues replaced by their absolute values (floored at 1e-9 of the
        largest), in the metric that weights rotations by the platform's size — a saddle-free Newton
        step, downhill along directions of negative curvature.
        """
        xi = _solve_spd(H, g)
        if xi is not None:
            return -xi, False
        d = self.damping_sqrt
        lam, Q = np.linalg.eigh(H / np.outer(d, d))
        if not np.isfinite(lam).all():
            raise EquilibriumError("static equilibrium: non-finite stiffness")
        mag = np.maximum(np.abs(lam), 1e-9 * float(np.abs(lam).max()) + 1e-300)
        return -(Q.dot(Q.T.dot(g / d) / mag)) / d, True

    def _drop(self, state: _State) -> np.ndarray:
        """Body twist that translates the platform straight down (base −z) until one cable carries its weight."""
        bTp = state.bTp
        d = (self.cables.b @ bTp[:3, :3].T) + bTp[:3, 3] - self.cables.a  # exit→anchor, base frame
        dz = d[:, 2]
        d2 = (d * d).sum(axis=1)
        # over pulleys, the point-exit drop with the free lengths less the pulleys' extra length here
        L = self.L if self.pulley_radius is None else self.L - (state.lengths - np.sqrt(d2))
        # |d − s e_z| = L_i: the positive root (|d_i| < L_i for a slack cable)
        s = dz + np.sqrt(np.maximum(dz * dz + L * L - d2, 0.0))
        i = int(np.argmin(s))
        drop = float(s[i]) + self.weight / float(self.k[i])
        out = np.zeros(6)
        out[:3] = -drop * bTp[2, :3]
        return out


def _solve_spd(H: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    """``H⁻¹g`` by Cholesky, or None when ``H`` is not (numerically) positive definite (a non-finite result
    is the caller's to catch)."""
    # H is symmetric: its transpose is the Fortran-ordered array LAPACK takes (copied: a damped retry reuses H)
    _, x, info = lapack.dposv(H.T, g)
    return None if info != 0 else x


def _skew(v: np.ndarray) -> np.ndarray:
    """``[v]×``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def pretension(
    cables: CableGeometry,
    bTp: np.ndarray,
    mass: float,
    com_p: np.ndarray,
    tension_min: float,
    *,
    jacobian: np.ndarray | None = None,
) -> np.ndarray | None:
    """Least-norm tensions (N) holding the platform still at ``bTp``, each at least ``tension_min``; None if none.

    Equilibrium: ``Aᵀτ = −m g [Rᵀe_z; c × Rᵀe_z]`` (the wrench of the cable
    tensions, ``W τ = −Aᵀτ``, balances the weight at the centre of mass ``c``,
    in F_p). The quadratic program ``min ‖τ‖²`` under that equality and the
    bounds is solved by SLSQP from the least-squares tensions clipped to the
    bound, and its answer checked: the balance within :data:`PRETENSION_TOL` of
    the weight and every bound held. ``jacobian``: the cables' ``A`` at ``bTp``
    where it is not the point exits' (pulleys).
    """
    from scipy.optimize import minimize  # here: a run on the kinematic plant never loads it

    A = cables.jacobian(bTp) if jacobian is None else jacobian
    w = gravity_wrench(bTp, mass, com_p)
    At = A.T
    tau0 = np.maximum(np.linalg.lstsq(At, -w, rcond=None)[0], tension_min)
    scale = mass * GRAVITY
    result = minimize(
        lambda t: 0.5 * float(t @ t) / scale,
        tau0,
        jac=lambda t: t / scale,
        method="SLSQP",
        bounds=[(tension_min, None)] * len(tau0),
        constraints=[{"type": "eq", "fun": lambda t: (At @ t + w) / scale, "jac": lambda t: At / scale}],
        options={"ftol": 1e-14, "maxiter": 200},
    )
    taus = np.asarray(result.x, dtype=float)
    if not (np.all(taus >= tension_min - 1e-9) and np.abs(At @ taus + w).max() <= PRETENSION_TOL * scale):
        return None
    return np.maximum(taus, tension_min)


def gravity_wrench(bTp: np.ndarray, mass: float, com_p: np.ndarray) -> np.ndarray:
    """``m g [Rᵀe_z; c × Rᵀe_z]`` at ``bTp`` (4×4, or N×4×4 for N poses): what the cables' ``Aᵀτ`` balances
    (:func:`pretension`), in F_p."""
    gz = bTp[..., 2, :3]  # e_z in F_p: Rᵀ e_z
    return mass * GRAVITY * np.concatenate([gz, np.cross(com_p, gz)], axis=-1)
