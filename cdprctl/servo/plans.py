"""Planned feature references: ``s*(t) = s_init + (s*_fin − s_init)·σ(t/t_full)``, ``ṡ*`` to match.

A :class:`Shape` is the normalized progress σ(τ) on τ ∈ [0, 1] with
σ(0) = 0 and σ(1) = 1, and its rate dσ/dτ; the trajectory holds s*_fin and
ṡ* = 0 from ``t_full`` on (eq. 25). Shapes, by name:

- ``linear``: σ = τ, the paper's Algorithm 1 (constant ṡ*, a velocity step
  at both ends);
- ``quintic``: σ = 10τ³ − 15τ⁴ + 6τ⁵, zero velocity and acceleration at
  both ends;
- ``trapezoid``: constant acceleration over the first and last
  ``accel_fraction`` of the plan, constant speed between;
- ``depth``: σ = (1 − e^{−k·q(τ)})/(1 − e^{−k}), q the quintic, so that
  progress slows by e^{k} from start to end; with k = ln(Z_init/Z*) the
  feature speed is proportional to the tag's depth, i.e. the tracking lag
  measured in pixels (∝ lag/Z) stays even along the way.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np


class Shape(ABC):
    """Normalized progress σ(τ), τ clamped to [0, 1]; subclasses implement :meth:`_sigma` and :meth:`_rate`."""

    name: ClassVar[str]

    def sigma(self, tau: float) -> float:
        """σ(τ): 0 at τ ≤ 0, 1 at τ ≥ 1."""
        if tau <= 0.0:
            return 0.0
        if tau >= 1.0:
            return 1.0
        return self._sigma(tau)

    def rate(self, tau: float) -> float:
        """dσ/dτ (0 outside [0, 1))."""
        if tau < 0.0 or tau >= 1.0:
            return 0.0
        return self._rate(tau)

    @abstractmethod
    def _sigma(self, tau: float) -> float: ...

    @abstractmethod
    def _rate(self, tau: float) -> float: ...


class Linear(Shape):
    """σ = τ: the paper's constant-velocity plan (Algorithm 1)."""

    name = "linear"

    def _sigma(self, tau: float) -> float:
        return tau

    def _rate(self, tau: float) -> float:
        return 1.0


class Quintic(Shape):
    """σ = 10τ³ − 15τ⁴ + 6τ⁵: rest to rest, zero acceleration at both ends."""

    name = "quintic"

    def _sigma(self, tau: float) -> float:
        return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))

    def _rate(self, tau: float) -> float:
        return 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau)


class Trapezoid(Shape):
    """Trapezoidal speed: accelerate over ``accel_fraction`` of the plan, cruise, decelerate as long."""

    name = "trapezoid"

    def __init__(self, accel_fraction: float = 0.25):
        if not 0.0 < accel_fraction <= 0.5:
            raise ValueError("accel_fraction must be in (0, 0.5]")
        self.a = float(accel_fraction)
        self.v = 1.0 / (1.0 - self.a)  # cruise rate: the area under the trapezoid is 1

    def _sigma(self, tau: float) -> float:
        a, v = self.a, self.v
        if tau < a:
            return 0.5 * v * tau * tau / a
        if tau > 1.0 - a:
            r = 1.0 - tau
            return 1.0 - 0.5 * v * r * r / a
        return v * (tau - 0.5 * a)

    def _rate(self, tau: float) -> float:
        a, v = self.a, self.v
        if tau < a:
            return v * tau / a
        if tau > 1.0 - a:
            return v * (1.0 - tau) / a
        return v


class DepthAware(Shape):
    """σ = (1 − e^{−k·q(τ)})/(1 − e^{−k}) with q the quintic: e^{k} times slower at the end than at the start."""

    name = "depth"

    def __init__(self, k: float):
        if not math.isfinite(k):
            raise ValueError("k must be finite")
        self.k = float(k)
        self._q = Quintic()
        self._norm = -math.expm1(-self.k) if abs(self.k) > 1e-9 else 0.0

    @classmethod
    def for_depths(cls, z_init: float, z_goal: float) -> DepthAware:
        """k = ln(Z_init/Z*): the feature speed follows the tag's depth from ``z_init`` to ``z_goal``."""
        if z_init <= 0.0 or z_goal <= 0.0:
            raise ValueError("depths must be positive")
        return cls(math.log(z_init / z_goal))

    def _sigma(self, tau: float) -> float:
        q = self._q._sigma(tau)
        if self._norm == 0.0:
            return q
        return -math.expm1(-self.k * q) / self._norm

    def _rate(self, tau: float) -> float:
        dq = self._q._rate(tau)
        if self._norm == 0.0:
            return dq
        return self.k * math.exp(-self.k * self._q._sigma(tau)) * dq / self._norm


#: The shapes by name (the task profile's ``smooth.shape``).
SHAPES: dict[str, type[Shape]] = {cls.name: cls for cls in (Linear, Quintic, Trapezoid, DepthAware)}


class LinearFeatureTrajectory:
    """The planned reference of Algorithm 1: ``s*(t) = s_init + min(t, t_full)·c``.

    ``c = (s*_fin − s_init) / t_full`` (eq. 23 with the sign that moves toward
    the goal; eq. 21 prints ``e_full = s_init − s*_fin``), ``ṡ* = c`` before
    ``t_full`` and 0 after (eq. 25). The :class:`Linear` shape, written out
    as the paper computes it.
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


class ShapedFeatureTrajectory:
    """``s*(t) = s_init + Δ·σ(t/t_full)``, ``ṡ* = Δ·σ̇(t/t_full)/t_full``, Δ = s*_fin − s_init."""

    def __init__(self, s_init: np.ndarray, s_fin: np.ndarray, t_full: float, shape: Shape):
        self.s_init = np.array(s_init, dtype=float)
        self.s_fin = np.array(s_fin, dtype=float)
        self.t_full = float(t_full)
        self.shape = shape
        self.delta = self.s_fin - self.s_init
        self._zero = np.zeros_like(self.s_fin)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(s*(t), ṡ*(t))``."""
        if t >= self.t_full:
            return self.s_fin, self._zero
        tau = t / self.t_full
        return (self.s_init + self.shape.sigma(tau) * self.delta, (self.shape.rate(tau) / self.t_full) * self.delta)


def trajectory(
    s_init: np.ndarray, s_fin: np.ndarray, t_full: float, shape: Shape | None = None
) -> LinearFeatureTrajectory | ShapedFeatureTrajectory:
    """The reference for a shape; ``None`` or :class:`Linear` give the paper's own arithmetic, bit for bit."""
    if shape is None or isinstance(shape, Linear):
        return LinearFeatureTrajectory(s_init, s_fin, t_full)
    return ShapedFeatureTrajectory(s_init, s_fin, t_full, shape)
