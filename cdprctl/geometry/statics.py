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

import numpy as np
from scipy.linalg import lapack

from . import se3
from .kinematics import CableGeometry

#: standard gravity (m/s²), along −z of the base frame
GRAVITY = 9.81

_EPS = float(np.finfo(float).eps)


@dataclass(frozen=True)
class Equilibrium:
    """A static equilibrium found by :func:`solve`."""

    bTp: np.ndarray  # 4×4 pose at equilibrium
    tensions: np.ndarray  # (m,) N
    lengths: np.ndarray  # (m,) geometric lengths at bTp, m
    taut: np.ndarray  # (m,) bool, tension > 0
    iterations: int  # Newton steps taken (0: the start pose already balanced)
    residual: float  # relative net wrench at bTp (see the module docstring)


class EquilibriumError(ValueError):
    """No static equilibrium: the solve did not converge, or the cables cannot hold the platform."""


def tensions(cables: CableGeometry, bTp: np.ndarray, free_lengths: np.ndarray, ea: float | np.ndarray) -> np.ndarray:
    """Cable tensions (N) at pose ``bTp``: ``k_i·max(0, l_i − L_i)``, ``k_i = EA_i / L_i``."""
    L = np.asarray(free_lengths, dtype=float)
    return (np.asarray(ea, dtype=float) / L) * np.maximum(cables.lengths(bTp) - L, 0.0)


def potential(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
) -> float:
    """Potential energy (J) at ``bTp``: the cables' elastic energy plus ``m g z_G`` (z_G in the base frame)."""
    L = np.asarray(free_lengths, dtype=float)
    stretch = np.maximum(cables.lengths(bTp) - L, 0.0)
    k = np.asarray(ea, dtype=float) / L
    z_g = float(bTp[2, :3] @ np.asarray(com_p, dtype=float)) + float(bTp[2, 3])
    return 0.5 * float(np.sum(k * stretch * stretch)) + mass * GRAVITY * z_g


def wrench(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
) -> np.ndarray:
    """Net wrench (6,) on the platform at ``bTp``, cables plus gravity, in the platform frame.

    ``(force (N), moment about the platform origin (N·m))``, both expressed in the platform frame; it is
    ``−∇U`` with respect to a body twist displacement ``bTp·exp(ξ)``.
    """
    return -_Model(cables, free_lengths, ea, mass, com_p).evaluate(bTp).gradient


def stiffness(
    cables: CableGeometry,
    bTp: np.ndarray,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
) -> np.ndarray:
    """Stiffness (6×6): ``d wrench(bTp·exp(ξ)) / dξ`` at ξ = 0, ξ a body twist displacement.

    The wrench is :func:`wrench`'s (platform frame at the displaced pose). At an equilibrium this is
    minus the (symmetric) Hessian of ``ξ ↦ U(bTp·exp(ξ))``; away from one it differs from it by the
    term that the frame's own rotation gives the (non-zero) wrench, so it is not symmetric there.
    """
    state = _Model(cables, free_lengths, ea, mass, com_p).evaluate(bTp)
    return -state.wrench_derivative()


def solve(
    cables: CableGeometry,
    free_lengths: np.ndarray,
    ea: float | np.ndarray,
    mass: float,
    com_p: np.ndarray,
    bTp0: np.ndarray,
    *,
    tol: float = 1e-10,
    max_iter: int = 50,
    max_travel: float = 0.25,
) -> Equilibrium:
    """The static equilibrium nearest ``bTp0`` (a warm start), by a damped Newton method on SE(3).

    Each iteration re-evaluates which cables are taut, steps by ``ξ = −H⁻¹∇U`` (body exp
    coordinates; ``H`` regularised Levenberg–Marquardt style where it is not positive definite, as
    with fewer than six taut cables away from the hanging pose), limited to 0.1 m / 0.5 rad, and
    backtracks until ``U`` decreases. With no cable taut the platform drops straight down to where the
    first cable takes its weight. Converged when the relative wrench residual (module docstring) is
    at most ``tol``.

    Raises :class:`EquilibriumError` (one-line reason) when not converged in ``max_iter`` steps or
    when the pose moves more than ``max_travel`` m from ``bTp0`` (the cables cannot hold it there).
    """
    model = _Model(cables, free_lengths, ea, mass, com_p)
    return model.solve(np.asarray(bTp0, dtype=float), tol, max_iter, max_travel)


class _State:
    """Everything at one pose: lengths, Jacobian, tensions, energy, gradient."""

    __slots__ = ("model", "bTp", "A", "lengths", "stretch", "taut", "tensions", "energy", "gradient", "up")

    def __init__(self, model: _Model, bTp: np.ndarray):
        self.model = model
        self.bTp = bTp
        A, lengths = model.cables.jacobian_and_lengths(bTp)
        self.A, self.lengths = A, lengths
        stretch = lengths - model.L
        taut = stretch > 0.0
        stretch[~taut] = 0.0
        self.stretch, self.taut = stretch, taut
        t = model.k * stretch
        self.tensions = t
        up = bTp[2, :3]  # pRb e_z: the base's z axis in the platform frame
        self.up = up
        c = model.com
        self.energy = 0.5 * float(t.dot(stretch)) + model.weight * (float(up.dot(c)) + float(bTp[2, 3]))
        g = A.T.dot(t)
        g[:3] += model.weight * up
        g[3:] += model.weight * np.cross(c, up)
        self.gradient = g

    def residual(self) -> float:
        """The relative net wrench (module docstring)."""
        g = self.gradient
        f = float(g[:3].dot(g[:3]))
        n = float(g[3:].dot(g[3:])) / self.model.scale**2
        return math.sqrt(f + n) / self.model.weight

    def _parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(H₀, g_f, M)``: the Hessian without its force/moment coupling blocks, the force part of the
        gradient and ``M = Σ τ_i u_i b_iᵀ + m g e cᵀ`` (their sources)."""
        model = self.model
        t = self.tensions
        s = t / self.lengths  # tension per length: the geometric stiffness of a taut cable
        w = np.where(self.taut, model.k, 0.0) - s
        A = self.A
        # Σ (k_i − s_i) A_iᵀA_i + Σ s_i J_iᵀJ_i, J_i = [I, −[b_i]×] (δ = J_i ξ to first order)
        H = (A.T * w).dot(A) + s.dot(model.jtj).reshape(6, 6)
        tu = A[:, :3] * t[:, None]
        M = tu.T.dot(model.cables.b) + model.weight * np.outer(self.up, model.com)
        return H, self.gradient[:3], M

    def hessian(self) -> np.ndarray:
        """Symmetric Hessian of ``ξ ↦ U(bTp·exp(ξ))`` at 0."""
        H, gf, M = self._parts()
        X = _skew(0.5 * gf)
        H[:3, 3:] += X
        H[3:, :3] -= X
        H[3:, 3:] += 0.5 * (M + M.T) - np.trace(M) * np.eye(3)
        return H

    def wrench_derivative(self) -> np.ndarray:
        """``d gradient(bTp·exp(ξ)) / dξ`` at 0: the Hessian plus the frame-rotation term of the gradient."""
        H, gf, M = self._parts()
        H[:3, 3:] += _skew(gf)
        H[3:, 3:] += M - np.trace(M) * np.eye(3)
        return H


class _Model:
    """The fixed data of one equilibrium problem, with the constants of the per-pose evaluations."""

    def __init__(
        self,
        cables: CableGeometry,
        free_lengths: np.ndarray,
        ea: float | np.ndarray,
        mass: float,
        com_p: np.ndarray,
    ):
        self.cables = cables
        self.L = L = np.asarray(free_lengths, dtype=float)
        self.k = np.broadcast_to(np.asarray(ea, dtype=float) / L, L.shape)
        self.weight = float(mass) * GRAVITY
        self.com = np.asarray(com_p, dtype=float)
        if not self.weight > 0.0:
            raise ValueError(f"platform mass must be positive, got {mass}")
        b = cables.b
        radius = max(float(np.sqrt((b * b).sum(axis=1)).max(initial=0.0)), float(np.linalg.norm(self.com)))
        self.scale = radius if radius > 0.0 else 1.0
        # J_iᵀJ_i = [[I, −[b]×], [[b]×, |b|²I − bbᵀ]] per cable, flattened (m×36)
        jtj = np.zeros((len(b), 6, 6))
        for i, bi in enumerate(b):
            Bx = _skew(bi)
            jtj[i, :3, :3] = np.eye(3)
            jtj[i, :3, 3:] = -Bx
            jtj[i, 3:, :3] = Bx
            jtj[i, 3:, 3:] = -Bx @ Bx
        self.jtj = jtj.reshape(len(b), 36)
        # damping metric of the regularised step: rotations weighted by the platform's size
        self.metric = np.array([1.0, 1.0, 1.0, self.scale**2, self.scale**2, self.scale**2])

    def evaluate(self, bTp: np.ndarray) -> _State:
        """The state at pose ``bTp``."""
        return _State(self, bTp)

    def energy_noise(self, state: _State) -> float:
        """Rounding level of ``U`` at ``state``: energy changes below it are not resolvable."""
        return 64.0 * _EPS * (float(state.tensions.dot(state.lengths)) + self.weight * (abs(state.bTp[2, 3]) + 1.0))

    def solve(self, bTp0: np.ndarray, tol: float, max_iter: int, max_travel: float) -> Equilibrium:
        """:func:`solve` on this model."""
        state = self.evaluate(bTp0)
        t0 = bTp0[:3, 3]
        for it in range(max_iter + 1):
            residual = state.residual()
            if residual <= tol:
                return Equilibrium(state.bTp, state.tensions, state.lengths, state.taut, it, residual)
            if it == max_iter:
                break
            state = self._step(state)
            travel = float(np.linalg.norm(state.bTp[:3, 3] - t0))
            if travel > max_travel:
                raise EquilibriumError(
                    f"the cables cannot hold the platform: it ran {travel:.3f} m from the start pose "
                    f"(limit {max_travel} m) with {int(state.taut.sum())} of {len(self.L)} cables taut"
                )
        raise EquilibriumError(
            f"static equilibrium did not converge in {max_iter} Newton steps "
            f"(relative wrench residual {residual:.1e} > {tol:.0e}, {int(state.taut.sum())} cables taut)"
        )

    def _step(self, state: _State) -> _State:
        """One damped Newton step from ``state``, or the drop to the first taut cable when none is."""
        if not state.taut.any():
            return self.evaluate(state.bTp.dot(se3.exp_map(self._drop(state), 1.0)))
        g = state.gradient
        H = state.hessian()
        xi = _solve_spd(H, g)
        lam = 0.0
        base = 1e-9 * float(np.trace(H[:3, :3])) + 1e-12 * self.weight
        while xi is None:  # not positive definite: Levenberg–Marquardt damping
            lam = base if lam == 0.0 else lam * 100.0
            xi = _solve_spd(H + np.diag(lam * self.metric), g)
            if lam > 1e30:
                raise EquilibriumError("static equilibrium: no descent step (non-finite stiffness)")
        xi = -xi
        # trust region: 0.1 m, 0.5 rad per step
        v, w = float(np.linalg.norm(xi[:3])), float(np.linalg.norm(xi[3:]))
        shrink = min(1.0, 0.1 / v if v > 0 else 1.0, 0.5 / w if w > 0 else 1.0)
        xi *= shrink
        slope = float(g.dot(xi))  # < 0: a descent direction (H + λD positive definite)
        noise = self.energy_noise(state)
        alpha = 1.0
        for _ in range(40):
            trial = self.evaluate(state.bTp.dot(se3.exp_map(xi, alpha)))
            if trial.energy - state.energy <= 1e-4 * alpha * slope + noise:
                return trial
            alpha *= 0.5
        raise EquilibriumError("static equilibrium: the line search found no decrease of the potential energy")

    def _drop(self, state: _State) -> np.ndarray:
        """Body twist that translates the platform straight down (base −z) until one cable carries its weight."""
        bTp = state.bTp
        d = (self.cables.b @ bTp[:3, :3].T) + bTp[:3, 3] - self.cables.a  # exit→anchor, base frame
        dz = d[:, 2]
        # |d − s e_z| = L_i: the positive root (|d_i| < L_i for a slack cable)
        s = dz + np.sqrt(dz * dz + self.L * self.L - (d * d).sum(axis=1))
        i = int(np.argmin(s))
        drop = float(s[i]) + self.weight / float(self.k[i])
        out = np.zeros(6)
        out[:3] = -drop * bTp[2, :3]
        return out


def _solve_spd(H: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    """``H⁻¹g`` by Cholesky, or None when ``H`` is not (numerically) positive definite."""
    # H is symmetric: its transpose is the Fortran-ordered array LAPACK takes (copied: H is reused)
    _, x, info = lapack.dposv(H.T, g)
    if info != 0 or not np.isfinite(x).all():
        return None
    return x


def _skew(v: np.ndarray) -> np.ndarray:
    """``[v]×``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
