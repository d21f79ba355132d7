"""The controllers, by name: classic 2½D VS (eq. 13–17), trajectory tracking (eq. 18–25), smooth.

All compute the camera twist ``v_c = L̂_s⁻¹ (−λ e + ṡ*)`` with
``e = s − s*(t)``; they differ in the reference ``s*(t)`` and the gain:

- classic: ``s* = s*_fin`` constant, ``ṡ* = 0``, adaptive gain λ(‖·‖) (eq. 34);
- tracking: ``s*(t)`` moves on a straight line from ``s_init`` to ``s*_fin``
  in ``t_full`` then stays (Algorithm 1), constant gain λ;
- smooth: the reference follows a :mod:`~cdprctl.servo.plans` shape (by default
  one that slows down as the tag comes close), with optional integral
  action ``−k_i ∫e`` (clamped: anti-windup).

Cable velocities follow as ``l̇ = Â Â_d v_c`` (eq. 17 / 20).

Controllers form a registry (:func:`register`, :func:`names`,
:func:`build`): each is a :class:`VisualServo` subclass naming itself and the
task-profile section that holds its settings, built by its
:meth:`~VisualServo.from_task`. Adding one is one class and one section.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal, TypeVar

import numpy as np
from scipy.linalg import lapack

from . import plans
from .plans import LinearFeatureTrajectory, ShapedFeatureTrajectory

if TYPE_CHECKING:
    from ..settings.profiles import TaskProfile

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


@dataclass
class ControlOutput:
    """One controller step: the camera twist and what produced it."""

    camera_velocity: np.ndarray
    error: np.ndarray
    s_star: np.ndarray
    gain: float


class VisualServo:
    """2½D VS law ``v_c = L̂_s⁻¹ (−λ e + ṡ*)`` with a reference and a gain policy.

    Subclasses are the registered controllers: ``name`` is how runs, sweeps
    and reports call it, ``section`` the task-profile field with its
    settings, :meth:`from_task` builds it from them.
    """

    name: ClassVar[str] = ""
    section: ClassVar[str] = ""
    description: ClassVar[str] = ""

    def __init__(
        self,
        s_fin: np.ndarray,
        gain: AdaptiveGain | ConstantGain,
        t_full: float | None = None,
        average_velocity: np.ndarray | None = None,
    ):
        self.s_fin = np.asarray(s_fin, dtype=float)
        self.gain = gain
        self._t_full = t_full
        self._average_velocity = average_velocity
        self.trajectory: LinearFeatureTrajectory | ShapedFeatureTrajectory | None = None

    @classmethod
    def from_task(cls, settings: Any, task: TaskProfile, s_fin: np.ndarray) -> VisualServo:
        """The controller for a task, from its section ``settings`` (``getattr(task, cls.section)``)."""
        raise NotImplementedError

    @property
    def tracks(self) -> bool:
        """True when the reference is a planned trajectory (the tracking controller)."""
        return self._t_full is not None or self._average_velocity is not None

    def _plan_time(self, s_init: np.ndarray) -> float:
        t_full = self._t_full
        if t_full is None:
            assert self._average_velocity is not None  # a plan has one or the other (is_tracking)
            t_full = trajectory_time(s_init, self.s_fin, self._average_velocity)
        return max(float(t_full), 1e-9)

    def start(self, s_init: np.ndarray) -> None:
        """Plan the reference from the first measured features (Algorithm 1, lines 4–16)."""
        if not self.tracks:
            return
        self.trajectory = LinearFeatureTrajectory(np.array(s_init, dtype=float), self.s_fin, self._plan_time(s_init))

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
            s_star, s_star_dot = trajectory.at(t)
        e = s - s_star
        gain = self.gain
        if isinstance(gain, ConstantGain):  # the norm of e is not needed
            lam = gain.value
        elif gain.norm == "velocity_inf":
            lam = gain(float(np.max(np.abs(solve6(L_hat, e)))))
        else:
            lam = gain(math.sqrt(e.dot(e)))
        r = -lam * e
        rhs = self._correct(t, e, r if s_star_dot is None else r + s_star_dot)
        return ControlOutput(solve6(L_hat, rhs), e, s_star, lam)

    def _correct(self, t: float, e: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """A law's extra term on ``−λ e + ṡ*`` at plan time ``t`` (none here; integral action in :class:`Smooth`)."""
        return rhs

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


# ------------------------------------------------------------------ registry

_REGISTRY: dict[str, type[VisualServo]] = {}
C = TypeVar("C", bound=type[VisualServo])


def register(cls: C) -> C:
    """Class decorator: make a controller available by its ``name`` (unique)."""
    if not cls.name or not cls.section:
        raise ValueError(f"{cls.__name__} needs a name and a task-profile section")
    if cls.name in _REGISTRY:
        raise ValueError(f"controller '{cls.name}' is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def names() -> tuple[str, ...]:
    """The registered controllers' names, in registration order."""
    return tuple(_REGISTRY)


def controller_class(name: str) -> type[VisualServo]:
    """The class registered as ``name``; KeyError names the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown controller '{name}' (one of {', '.join(_REGISTRY)})") from None


def build(name: str, task: TaskProfile, s_fin: np.ndarray) -> VisualServo:
    """The controller ``name`` with the settings of its section of ``task``."""
    cls = controller_class(name)
    return cls.from_task(getattr(task, cls.section), task, s_fin)


# --------------------------------------------------------------- controllers


@register
class Classic(VisualServo):
    """The classic 2½D VS controller (eq. 13, 17): ``s* = s*_fin``, adaptive gain (eq. 34)."""

    name = "classic"
    section = "classic"
    description = "classic 2.5D VS (adaptive gain)"

    def __init__(self, s_fin: np.ndarray, gain: AdaptiveGain):
        super().__init__(s_fin, gain)

    @classmethod
    def from_task(cls, settings: Any, task: TaskProfile, s_fin: np.ndarray) -> Classic:
        """From the task's ``classic:`` section."""
        g = settings
        return cls(s_fin, AdaptiveGain(g.lambda_0, g.lambda_inf, g.slope_0, g.norm))


@register
class Tracking(VisualServo):
    """The trajectory-tracking controller (eq. 20, Algorithm 1): straight-line plan, constant gain."""

    name = "tracking"
    section = "tracking"
    description = "2.5D VS with trajectory tracking (Algorithm 1)"

    def __init__(
        self, s_fin: np.ndarray, gain: float, t_full: float | None = None, average_velocity: np.ndarray | None = None
    ):
        if t_full is None and average_velocity is None:
            raise ValueError(f"{self.name} needs t_full or average_velocity")
        super().__init__(s_fin, ConstantGain(gain), t_full=t_full, average_velocity=average_velocity)

    @classmethod
    def from_task(cls, settings: Any, task: TaskProfile, s_fin: np.ndarray) -> Tracking:
        """From the task's ``tracking:`` section."""
        return cls(s_fin, settings.gain, t_full=settings.t_full_s, average_velocity=_feature_speeds(settings))


def _feature_speeds(settings: Any) -> np.ndarray | None:
    """A planned section's eq. 22 average feature speeds as an array, or None when it gives t_full_s."""
    return None if settings.average_velocity is None else np.array(settings.average_velocity)


def tag_distance(s: np.ndarray, tag_in_goal: np.ndarray) -> float:
    """Camera-to-tag distance for features ``s``: ``‖c*t_o − c*t_c‖`` (rotation-free, from ``s`` alone).

    ``tag_in_goal`` is the tag's position in the desired camera frame (the
    translation of c*To); near the optical axis the distance is the tag's depth.
    """
    return float(np.linalg.norm(np.asarray(tag_in_goal, dtype=float) - np.asarray(s[:3], dtype=float)))


@register
class Smooth(Tracking):
    """Tracking with a shaped plan (:mod:`~cdprctl.servo.plans`) and optional clamped integral action.

    ``v_c = L̂_s⁻¹ (−λ e − k_i·I + ṡ*)`` with ``I = ∫ e dt`` over plan time
    (frozen while the robot holds still, as the plan is), each component of
    ``k_i·I`` clamped to ``±integral_limit`` (anti-windup).
    """

    name = "smooth"
    section = "smooth"
    description = "2.5D VS tracking a shaped plan (default: depth-aware)"

    def __init__(
        self,
        s_fin: np.ndarray,
        gain: float,
        shape: str = "depth",
        t_full: float | None = None,
        average_velocity: np.ndarray | None = None,
        accel_fraction: float = 0.25,
        depth_k: float | None = None,
        tag_in_goal: np.ndarray | None = None,
        integral_gain: float = 0.0,
        integral_limit: float = 0.05,
    ):
        super().__init__(s_fin, gain, t_full=t_full, average_velocity=average_velocity)
        if shape not in plans.SHAPES:
            raise ValueError(f"unknown plan shape '{shape}' (one of {', '.join(plans.SHAPES)})")
        if shape == "depth" and depth_k is None and tag_in_goal is None:
            raise ValueError("the depth shape needs depth_k or the tag's position in the goal camera frame")
        self.shape_name = shape
        self.accel_fraction = accel_fraction
        self.depth_k = depth_k
        self.tag_in_goal = None if tag_in_goal is None else np.asarray(tag_in_goal, dtype=float)
        self.integral_gain = float(integral_gain)
        self.integral_limit = float(integral_limit)
        # anti-windup bound of the integral itself: |k_i·I| ≤ integral_limit per component
        self._integral_bound = self.integral_limit / self.integral_gain if self.integral_gain > 0.0 else 0.0
        self.integral = np.zeros(6)
        self._t_last: float | None = None

    @classmethod
    def from_task(cls, settings: Any, task: TaskProfile, s_fin: np.ndarray) -> Smooth:
        """From the task's ``smooth:`` section; the depth shape's goal distance is ``desired_tag_pose_camera``'s."""
        return cls(
            s_fin,
            settings.gain,
            shape=settings.shape,
            t_full=settings.t_full_s,
            average_velocity=_feature_speeds(settings),
            accel_fraction=settings.accel_fraction,
            depth_k=settings.depth_k,
            tag_in_goal=np.array(task.desired_tag_pose_camera[:3], dtype=float),
            integral_gain=settings.integral_gain,
            integral_limit=settings.integral_limit,
        )

    def make_shape(self, s_init: np.ndarray) -> plans.Shape:
        """The plan shape for a start at ``s_init``."""
        shape = plans.SHAPES[self.shape_name]
        if shape is plans.Trapezoid:
            return plans.Trapezoid(self.accel_fraction)
        if shape is plans.DepthAware:
            if self.depth_k is not None:
                return plans.DepthAware(self.depth_k)
            assert self.tag_in_goal is not None
            return plans.DepthAware.for_depths(
                tag_distance(s_init, self.tag_in_goal), float(np.linalg.norm(self.tag_in_goal))
            )
        return shape()

    def start(self, s_init: np.ndarray) -> None:
        """Plan the shaped reference from the first measured features; reset the integral."""
        s_init = np.array(s_init, dtype=float)
        self.trajectory = plans.trajectory(s_init, self.s_fin, self._plan_time(s_init), self.make_shape(s_init))
        self.integral = np.zeros(6)
        self._t_last = None

    def _correct(self, t: float, e: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """``− k_i·I`` with ``I = ∫ e dt`` over plan time, clamped (anti-windup)."""
        if self.integral_gain > 0.0:
            dt = 0.0 if self._t_last is None else t - self._t_last
            integral = self.integral
            integral += e * dt
            integral.clip(-self._integral_bound, self._integral_bound, out=integral)
            rhs = rhs - self.integral_gain * integral
        self._t_last = t
        return rhs


def trajectory_time(s_init: np.ndarray, s_fin: np.ndarray, average_velocity: np.ndarray) -> float:
    """Eq. 22: the largest component time ``|e_n| / v_n`` for desired average velocities."""
    return float(np.max(np.abs(s_init - s_fin) / np.asarray(average_velocity, dtype=float)))


def classic(s_fin: np.ndarray, gain: AdaptiveGain) -> Classic:
    """The classic 2½D VS controller (eq. 13, 17) with the adaptive gain."""
    return Classic(s_fin, gain)


def tracking(
    s_fin: np.ndarray, gain: float, t_full: float | None = None, average_velocity: np.ndarray | None = None
) -> Tracking:
    """The trajectory-tracking controller (eq. 20, Algorithm 1).

    Give ``t_full`` (s) or ``average_velocity`` (eq. 22, one value per feature).
    """
    return Tracking(s_fin, gain, t_full=t_full, average_velocity=average_velocity)


def cable_velocities(A_hat: np.ndarray, Ad_hat: np.ndarray, camera_velocity: np.ndarray) -> np.ndarray:
    """``l̇ = Â Â_d v_c`` (eq. 17 / 20)."""
    return A_hat @ (Ad_hat @ camera_velocity)
