"""The controller's estimate of the platform pose ``bT̂p``, by name: integrate (eq. 33), kinematics, fused.

Every estimator advances its pose by the platform twist actually sent
(:meth:`PoseEstimator.update`, eq. 33: ``bT̂p ← bT̂p · exp(pv̂_p Δt)``, with
``pv̂_p = Â⁺ l̇``, equal to ``Â_d v_c`` unless the command was clipped) and,
once per control period before the control law runs, corrects it with what
the robot measured (:meth:`PoseEstimator.correct`):

- ``integrate``: nothing; the paper's dead reckoning from a coarse initial pose;
- ``kinematics``: the forward geometric model (:mod:`cdprctl.geometry.forward`)
  of the cable lengths the winches report, with the model's geometry,
  warm-started from the integrated pose; a solve that does not converge,
  leaves a large residual or is ill-conditioned is rejected and the
  integrated pose kept (and a warning logged);
- ``fused``: an error-state Kalman filter on SE(3) (:class:`Fused`) whose
  prediction is eq. 33 and whose measurements are the forward-model pose and
  the camera pose ``bTo · (cTo)⁻¹`` from the tag, with the hand-eye error as
  part of the state.

Estimators form a registry as the controllers do (:func:`register`,
:func:`names`, :func:`build`); docs/estimation.md gives the equations.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from ..geometry import forward, se3
from ..geometry.kinematics import CableGeometry

if TYPE_CHECKING:
    from ..adapter import TagMeasurement, WinchState
    from ..settings.profiles import TaskProfile
    from .model import ControllerModel

#: called with ``(t, message)`` when an estimator rejects a measurement or falls back
Warn = Callable[[float, str], None]


class PoseEstimator:
    """An estimate of ``bTp``: advanced by the sent twist, corrected by measurements.

    Subclasses are the registered estimators: ``name`` is how a task profile
    calls it (``estimator:``), ``uses_winches`` whether :meth:`correct` needs
    the winches' :class:`~cdprctl.adapter.WinchState`, :meth:`from_task`
    builds it from the task's ``estimation:`` section and the controller's model.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    uses_winches: ClassVar[bool] = False

    def __init__(self, bTp_initial: np.ndarray, warn: Warn | None = None):
        self.bTp = np.array(bTp_initial, dtype=float)
        self._warn = warn
        #: True when the controller should map camera twists with :attr:`hand_eye` instead of its model's
        self.corrects_hand_eye = False

    @property
    def hand_eye(self) -> np.ndarray | None:
        """The estimator's estimate of the hand-eye ``pTc`` (None: it has none)."""
        return None

    @classmethod
    def from_task(cls, task: TaskProfile, model: ControllerModel, warn: Warn | None = None) -> PoseEstimator:
        """The estimator for a task, starting from the model's initial pose estimate."""
        return cls(model.bTp_initial, warn)

    def update(self, platform_twist: np.ndarray, dt: float) -> np.ndarray:
        """Advance by a body twist (F_p) held for ``dt`` (eq. 33); returns the new estimate."""
        self._predict(platform_twist, dt)
        return self.bTp

    def hold(self, dt: float) -> None:
        """A period with the robot commanded to stand still."""
        self._predict(np.zeros(6), dt)

    def correct(self, t: float, winches: WinchState | None, tag: TagMeasurement | None) -> np.ndarray:
        """Correct the estimate with the measurements at run time ``t``; returns it.

        ``winches`` is None unless :attr:`uses_winches`; ``tag`` is the
        camera's newest measurement (None when the tag is not seen).
        """
        self._correct(t, winches, tag)
        return self.bTp

    def warn(self, t: float, message: str) -> None:
        """Report a rejected measurement or a fallback (to the run log when the loop gave a callback)."""
        if self._warn is not None:
            self._warn(t, message)

    def _predict(self, platform_twist: np.ndarray, dt: float) -> None:
        self.bTp = self.bTp.dot(se3.exp_map(platform_twist, dt))

    def _correct(self, t: float, winches: WinchState | None, tag: TagMeasurement | None) -> None:
        pass


# ------------------------------------------------------------------ registry

_REGISTRY: dict[str, type[PoseEstimator]] = {}
E = TypeVar("E", bound=type[PoseEstimator])


def register(cls: E) -> E:
    """Class decorator: make an estimator available by its ``name`` (unique)."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} needs a name")
    if cls.name in _REGISTRY:
        raise ValueError(f"estimator '{cls.name}' is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def names() -> tuple[str, ...]:
    """The registered estimators' names, in registration order."""
    return tuple(_REGISTRY)


def estimator_class(name: str) -> type[PoseEstimator]:
    """The class registered as ``name``; KeyError names the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown estimator '{name}' (one of {', '.join(_REGISTRY)})") from None


def build(task: TaskProfile, model: ControllerModel, warn: Warn | None = None) -> PoseEstimator:
    """The estimator the task names (``task.estimator``), for the controller's model."""
    return estimator_class(task.estimator).from_task(task, model, warn)


# ---------------------------------------------------------------- estimators


@register
class Integrate(PoseEstimator):
    """Dead reckoning (eq. 33): the initial estimate advanced by the sent twists, never corrected."""

    name = "integrate"
    description = "integrated twist from the initial estimate (eq. 33, the paper)"

    def hold(self, dt: float) -> None:
        """Nothing: the exponential of a zero twist is the identity."""


class SentTwists:
    """The twists sent over the last ``span_s`` seconds, with their times: what carries a pose measured earlier to now.

    A CAN drive's reading answers the previous period's SYNC (its stamp is a
    period before the run time that reads it); the pose its lengths give is
    the platform's at that stamp, and the twists sent since move it on.
    """

    def __init__(self, span_s: float = 0.5) -> None:
        self.span_s = span_s
        self.t = 0.0  #: the run time the next sent twist starts at
        self._sent: collections.deque[tuple[float, np.ndarray, float]] = collections.deque()

    def at(self, t: float) -> None:
        """The estimate is at run time ``t`` (a period's correction)."""
        self.t = t

    def record(self, platform_twist: np.ndarray, dt: float) -> None:
        """A body twist held for ``dt`` from the current time."""
        self._sent.append((self.t, np.array(platform_twist, dtype=float), dt))
        self.t += dt
        while self._sent and self._sent[0][0] + self._sent[0][2] < self.t - self.span_s:
            self._sent.popleft()

    def motion(self, stamp: float, t: float) -> np.ndarray | None:
        """The platform's motion ``exp(v₁ h₁)·exp(v₂ h₂)…`` over ``[stamp, t]`` (None: no time between them)."""
        if not stamp < t - 1e-9:
            return None
        D = np.eye(4)
        for start, twist, dt in self._sent:
            overlap = min(start + dt, t) - max(start, stamp)
            if overlap > 0.0:
                D = D.dot(se3.exp_map(twist, overlap))
        return D


class CablePose:
    """The forward-model pose from measured lengths, with the checks that accept or reject it."""

    def __init__(self, cables: CableGeometry, settings: Any):
        self.cables = cables
        self.settings = settings

    def solve(self, lengths: np.ndarray, guess: np.ndarray) -> tuple[forward.ForwardSolution, str]:
        """The solution from ``guess`` and why it is rejected ('' when accepted)."""
        s = self.settings
        sol = forward.solve(
            self.cables, lengths, guess, max_iterations=s.max_iterations, step_tolerance=s.step_tolerance
        )
        if sol.rms_residual_m > s.max_rms_residual_m:
            why = f"RMS length residual {sol.rms_residual_m:.3g} m > {s.max_rms_residual_m:g} m"
        elif not sol.converged:
            why = f"no convergence in {sol.iterations} iterations"
        elif sol.condition > s.max_condition:
            why = f"cond(A) = {sol.condition:.3g} > {s.max_condition:g}"
        else:
            why = ""
        return sol, why


class _Fallback:
    """Warn once when a measurement starts being rejected, and again when it is accepted after that."""

    def __init__(self, estimator: PoseEstimator, what: str, then: str = "keeping the integrated pose"):
        self.estimator, self.what, self.then = estimator, what, then
        self.rejected = 0
        self._active = False

    def note(self, t: float, why: str) -> None:
        if why:
            self.rejected += 1
            if not self._active:
                self.estimator.warn(t, f"estimator {self.estimator.name}: {self.what} rejected ({why}); {self.then}")
            self._active = True
        elif self._active:
            self.estimator.warn(
                t, f"estimator {self.estimator.name}: {self.what} accepted again ({self.rejected} rejected so far)"
            )
            self._active = False


@register
class Kinematics(PoseEstimator):
    """The forward geometric model of the measured cable lengths, warm-started from the integrated pose."""

    name = "kinematics"
    description = "forward geometric model from the cable lengths (Levenberg-Marquardt)"
    uses_winches = True

    def __init__(self, bTp_initial: np.ndarray, cables: CableGeometry, settings: Any, warn: Warn | None = None):
        super().__init__(bTp_initial, warn)
        self.cable_pose = CablePose(cables, settings)
        self.fallback = _Fallback(self, "cable-length pose")
        self.sent = SentTwists()

    @classmethod
    def from_task(cls, task: TaskProfile, model: ControllerModel, warn: Warn | None = None) -> Kinematics:
        """From the task's ``estimation.kinematics`` section and the model's geometry."""
        return cls(
            model.bTp_initial, CableGeometry(model.exit_points, model.anchor_points), task.estimation.kinematics, warn
        )

    def _predict(self, platform_twist: np.ndarray, dt: float) -> None:
        super()._predict(platform_twist, dt)
        self.sent.record(platform_twist, dt)

    def _correct(self, t: float, winches: WinchState | None, tag: TagMeasurement | None) -> None:
        self.sent.at(t)
        if winches is None:
            return
        # lengths stamped before t: the pose at their stamp, carried to t by the twists sent since
        D = self.sent.motion(winches.t, t)
        guess = self.bTp if D is None else self.bTp.dot(se3.inverse(D))
        sol, why = self.cable_pose.solve(winches.lengths, guess)
        self.fallback.note(t, why)
        if not why:
            self.bTp = sol.bTp if D is None else sol.bTp.dot(D)


@register
class Fused(PoseEstimator):
    """Error-state Kalman filter on SE(3): eq. 33 predicts, the cable-length pose and the camera correct.

    State: the platform pose ``T = bT̂p`` and a hand-eye correction ``E``
    (the camera is at ``T · pT̂c · E``), errors ``T_true = T·exp(ξ)``,
    ``E_true = E·exp(η)``, covariance ``P`` of ``(ξ, η)`` (12×12). See
    docs/estimation.md for the equations and the choice of this filter.
    """

    name = "fused"
    description = "Kalman filter on SE(3): cable lengths and camera view of the tag"
    uses_winches = True

    def __init__(
        self,
        bTp_initial: np.ndarray,
        cables: CableGeometry,
        pTc: np.ndarray,
        bTo: np.ndarray,
        kinematics_settings: Any,
        settings: Any,
        warn: Warn | None = None,
    ):
        super().__init__(bTp_initial, warn)
        s = settings
        self.cable_pose = CablePose(cables, kinematics_settings)
        self.pTc = np.array(pTc, dtype=float)
        self.bTo = np.array(bTo, dtype=float)
        self.E = np.eye(4)
        # the last cable-length pose, advanced by the sent twists: the warm start of the next solve (the
        # filter's pose is pulled off the lengths' optimum by the camera, and a solve from there takes longer)
        self.cable_bTp = self.bTp.copy()
        deg = math.radians
        self.P = np.diag(
            np.array(
                [s.initial_translation_sigma_m] * 3
                + [deg(s.initial_rotation_sigma_deg)] * 3
                + [s.hand_eye_translation_sigma_m] * 3
                + [deg(s.hand_eye_rotation_sigma_deg)] * 3
            )
            ** 2
        )
        self.q = np.array([s.process_translation_m_s] * 3 + [deg(s.process_rotation_deg_s)] * 3) ** 2
        self.sigma_l2 = s.cable_length_sigma_m**2
        self.R_camera = np.diag(
            np.array([s.camera_translation_sigma_m] * 3 + [deg(s.camera_rotation_sigma_deg)] * 3) ** 2
        )
        self.gate = s.gate_chi2
        self.last_tag_t = -math.inf
        self.corrects_hand_eye = s.correct_hand_eye
        self.cable_fallback = _Fallback(self, "cable-length pose", "not used")
        self.sent = SentTwists()
        self.camera_fallback = _Fallback(self, "camera pose", "not used")

    @classmethod
    def from_task(cls, task: TaskProfile, model: ControllerModel, warn: Warn | None = None) -> Fused:
        """From the task's ``estimation`` sections and ``tag_pose_base``, and the model's geometry and hand-eye."""
        return cls(
            model.bTp_initial,
            CableGeometry(model.exit_points, model.anchor_points),
            model.pTc,
            se3.pose_to_matrix(task.tag_pose_base),
            task.estimation.kinematics,
            task.estimation.fused,
            warn,
        )

    @property
    def hand_eye(self) -> np.ndarray:
        """The filter's estimate of the hand-eye ``pTc = pT̂c·E``."""
        return self.pTc @ self.E

    def _predict(self, platform_twist: np.ndarray, dt: float) -> None:
        D = se3.exp_map(platform_twist, dt)
        self.bTp = self.bTp.dot(D)
        self.cable_bTp = self.cable_bTp.dot(D)
        self.sent.record(platform_twist, dt)
        F = se3.twist_transform(se3.inverse(D))  # ξ' = Ad(D⁻¹) ξ: the error carried into the new body frame
        P = self.P
        P[:6, :] = F @ P[:6, :]
        P[:, :6] = P[:, :6] @ F.T
        P[np.arange(6), np.arange(6)] += self.q * dt

    def _update(self, r: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float | None) -> float:
        """The Kalman update for residual ``r = Hδ + n``; returns r's normalized square (not applied above ``gate``)."""
        P = self.P
        PHt = P @ H.T
        S_inv = np.linalg.inv(H @ PHt + R)
        d2 = float(r @ S_inv @ r)
        if gate is not None and d2 > gate:
            return d2
        K = PHt @ S_inv
        delta = K @ r
        self.bTp = self.bTp.dot(se3.exp_map(delta[:6], 1.0))
        self.E = self.E.dot(se3.exp_map(delta[6:], 1.0))
        IKH = np.eye(12) - K @ H
        self.P = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric positive semi-definite
        return d2

    def _correct(self, t: float, winches: WinchState | None, tag: TagMeasurement | None) -> None:
        self.sent.at(t)
        if winches is not None:
            # lengths stamped before t: the pose at their stamp, carried to t by the twists sent since
            D = self.sent.motion(winches.t, t)
            guess = self.cable_bTp if D is None else self.cable_bTp.dot(se3.inverse(D))
            sol, why = self.cable_pose.solve(winches.lengths, guess)
            self.cable_fallback.note(t, why)
            if why:
                self.cable_bTp = self.bTp.copy()  # start the next solve afresh, from the filter's pose
            else:
                self.cable_bTp = sol.bTp if D is None else sol.bTp.dot(D)
                # the pose of the lengths, with covariance σ_l² (AᵀA)⁻¹ (the fit linearized at its optimum)
                A = sol.jacobian
                r = se3.log_map(se3.inverse(self.bTp) @ self.cable_bTp)
                H = np.hstack([np.eye(6), np.zeros((6, 6))])
                self._update(r, H, self.sigma_l2 * np.linalg.inv(A.T @ A), None)
        if tag is not None and tag.t > self.last_tag_t:
            self.last_tag_t = tag.t
            XE = self.pTc @ self.E
            bTc = self.bTo @ se3.inverse(tag.cTo)  # the camera pose the tag says
            r = se3.log_map(se3.inverse(self.bTp @ XE) @ bTc)
            H = np.hstack([se3.twist_transform(se3.inverse(XE)), np.eye(6)])
            d2 = self._update(r, H, self.R_camera, self.gate)
            self.camera_fallback.note(t, "" if d2 <= self.gate else f"innovation {d2:.3g} > gate {self.gate:g}")
