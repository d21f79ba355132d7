"""The classic 2½D VS controller (eq. 13–17) and the trajectory-tracking one (eq. 18–25).

Both compute the camera twist ``v_c = L̂_s⁻¹ (−λ e + ṡ*)`` with
``e = s − s*(t)``; they differ in the reference ``s*(t)`` and the gain:

- classic: ``s* = s*_fin`` constant, ``ṡ* = 0``, adaptive gain λ(‖·‖) (eq. 34);
- tracking: ``s*(t)`` moves on a straight line from ``s_init`` to ``s*_fin``
  in ``t_full`` then stays (Algorithm 1), constant gain λ.

Cable velocities follow as ``l̇ = Â Â_d v_c`` (eq. 17 / 20).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.linalg import lapack

GainNorm = Literal["error_l2", "velocity_inf"]


@dataclass(frozen=True)
class AdaptiveGain:
    """ViSP's ``vpAdaptiveGain``: ``λ(x) = (λ₀ − λ∞)·exp(−λ̇₀/(λ₀ − λ∞)·x) + λ∞``.

    The paper's eq. 34 prints λ₀ in the exponent where the slope λ̇₀ belongs;
    with λ̇₀ the derivative at x = 0 is −λ̇₀, as its text defines it.
    ``norm`` says what x is: ``error_l2`` = ‖e‖₂ (the paper), ``velocity_inf``
    = ‖L̂_s⁻¹ e‖∞ (what ViSP's ``vpServo`` feeds it).
    """

    lambda_0: float
    lambda_inf: float
    slope_0: float
    norm: GainNorm = "error_l2"

    def __call__(self, x: float) -> float:
        a = self.lambda_0 - self.lambda_inf
        if a == 0.0:
            return self.lambda_0
        return a * math.exp(-(self.slope_0 / a) * x) + self.lambda_inf


@dataclass(frozen=True)
class ConstantGain:
    """A fixed gain λ."""

    value: float

    def __call__(self, x: float) -> float:
        return self.value


class LinearFeatureTrajectory:
    """The planned reference of Algorithm 1: ``s*(t) = s_init + min(t, t_full)·c``.

    ``c = (s*_fin − s_init) / t_full`` (eq. 23 with the sign that moves toward
    the goal; eq. 21 prints ``e_full = s_init − s*_fin``), ``ṡ* = c`` before
    ``t_full`` and 0 after (eq. 25).
    """

    def __init__(self, s_init: np.ndarray, s_fin: np.ndarray, t_full: float):
        self.s_init = np.array(s_init, dtype=float)
        self.s_fin = np.array(s_fin, dtype=float)
        self.t_full = float(t_full)
        self.velocity = (self.s_fin - self.s_init) / self.t_full
        self._zero = np.zeros_like(self.s_fin)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(s*(t), ṡ*(t))``."""
        if t >= self.t_full:
            return self.s_fin, self._zero
        return self.s_init + t * self.velocity, self.velocity


def trajectory_time(s_init: np.ndarray, s_fin: np.ndarray, average_velocity: np.ndarray) -> float:
    """Eq. 22: the largest component time ``|e_n| / v_n`` for desired average velocities."""
    return float(np.max(np.abs(s_init - s_fin) / np.asarray(average_velocity, dtype=float)))


@dataclass
class ControlOutput:
    """One controller step: the camera twist and what produced it."""

    camera_velocity: np.ndarray
    error: np.ndarray
    s_star: np.ndarray
    gain: float


class VisualServo:
    """2½D VS law ``v_c = L̂_s⁻¹ (−λ e + ṡ*)`` with a reference and a gain policy.

    Use :func:`classic` or :func:`tracking` to build the paper's two controllers.
    """

    def __init__(self, name: str, s_fin: np.ndarray, gain: AdaptiveGain | ConstantGain,
                 t_full: float | None = None, average_velocity: np.ndarray | None = None):
        self.name = name
        self.s_fin = np.asarray(s_fin, dtype=float)
        self.gain = gain
        self._t_full = t_full
        self._average_velocity = average_velocity
        self.trajectory: LinearFeatureTrajectory | None = None

    @property
    def tracks(self) -> bool:
        """True when the reference is a planned trajectory (the tracking controller)."""
        return self._t_full is not None or self._average_velocity is not None

    def start(self, s_init: np.ndarray) -> None:
        """Plan the reference from the first measured features (Algorithm 1, lines 4–16)."""
        if not self.tracks:
            return
        t_full = self._t_full
        if t_full is None:
            t_full = trajectory_time(s_init, self.s_fin, self._average_velocity)
        t_full = max(float(t_full), 1e-9)
        self.trajectory = LinearFeatureTrajectory(np.array(s_init, dtype=float), self.s_fin, t_full)

    @property
    def t_full(self) -> float:
        """Duration of the planned reference (0 for the classic controller)."""
        return self.trajectory.t_full if self.trajectory is not None else 0.0

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(s*(t), ṡ*(t))``."""
        if self.trajectory is None:
            return self.s_fin, np.zeros(6)
        return self.trajectory.at(t)

    def step(self, t: float, s: np.ndarray, L_hat: np.ndarray) -> ControlOutput:
        """The camera twist for features ``s`` at time ``t`` given the estimated ``L̂_s``."""
        # the reference (:meth:`reference`) written out, with ṡ* = 0 as None: this runs every step
        trajectory = self.trajectory
        if trajectory is None or t >= trajectory.t_full:  # s* = s*_fin, ṡ* = 0
            s_star, s_star_dot = (self.s_fin if trajectory is None else trajectory.s_fin), None
        else:
            s_star, s_star_dot = trajectory.s_init + t * trajectory.velocity, trajectory.velocity
        e = s - s_star
        gain = self.gain
        if isinstance(gain, ConstantGain):  # the norm of e is not needed
            lam = gain.value
        elif gain.norm == "velocity_inf":
            lam = gain(float(np.max(np.abs(solve6(L_hat, e)))))
        else:
            lam = gain(math.sqrt(e.dot(e)))
        r = -lam * e
        v = solve6(L_hat, r if s_star_dot is None else r + s_star_dot)
        return ControlOutput(v, e, s_star, lam)

    def converged(self, t: float, s: np.ndarray, threshold: float) -> bool:
        """Stop test: ``‖s − s*_fin‖₂ < threshold``, and the plan finished for tracking."""
        d = s - self.s_fin
        return self.finished(t, math.sqrt(float(d @ d)), threshold)

    def finished(self, t: float, final_error_norm: float, threshold: float) -> bool:
        """:meth:`converged` for an already computed ``‖s − s*_fin‖₂``."""
        return final_error_norm < threshold and t >= self.t_full


def solve6(L: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``L⁻¹ r`` by LU (LAPACK ``dgesv``, without numpy's per-call checks); singular L raises."""
    _, _, x, info = lapack.dgesv(L, r)
    if info != 0:
        raise np.linalg.LinAlgError("interaction matrix L_s is singular")
    return x


def classic(s_fin: np.ndarray, gain: AdaptiveGain) -> VisualServo:
    """The classic 2½D VS controller (eq. 13, 17) with the adaptive gain."""
    return VisualServo("classic", s_fin, gain)


def tracking(s_fin: np.ndarray, gain: float, t_full: float | None = None,
             average_velocity: np.ndarray | None = None) -> VisualServo:
    """The trajectory-tracking controller (eq. 20, Algorithm 1).

    Give ``t_full`` (s) or ``average_velocity`` (eq. 22, one value per feature).
    """
    if t_full is None and average_velocity is None:
        raise ValueError("tracking needs t_full or average_velocity")
    return VisualServo("tracking", s_fin, ConstantGain(gain), t_full=t_full, average_velocity=average_velocity)


def cable_velocities(A_hat: np.ndarray, Ad_hat: np.ndarray, camera_velocity: np.ndarray) -> np.ndarray:
    """``l̇ = Â Â_d v_c`` (eq. 17 / 20)."""
    return A_hat @ (Ad_hat @ camera_velocity)
