"""The control laws for N runs: classic, tracking and smooth (:mod:`cdprctl.servo.controllers`), batched.

A :class:`BatchController` is built from the per-run controller the task
defines (:func:`cdprctl.servo.controllers.build`), so the settings are read
in one place; it holds each run's plan (``s_init``, ``t_full``, the depth
shape's ``k``) and integral, and computes ``v_c = L̂_s⁻¹ (−λ e + ṡ* − k_i·I)``
with the same references and gains as :meth:`VisualServo.step`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..servo import controllers, plans
from . import kernels


class BatchController:
    """One registered controller (``classic``, ``tracking`` or ``smooth``) for N runs.

    Runs are addressed by row indices into the N runs (the engine's
    current set); :meth:`keep` drops finished ones.
    """

    def __init__(self, ctrl: controllers.VisualServo, n: int):
        if not isinstance(ctrl, controllers.Classic | controllers.Tracking):
            raise ValueError(f"the batched engine has no form of the '{ctrl.name}' controller")
        self.ctrl = ctrl
        self.s_fin = ctrl.s_fin
        self.tracks = ctrl.tracks
        self.shape = ctrl.shape_name if isinstance(ctrl, controllers.Smooth) else "linear"
        if self.shape not in ("linear", "quintic", "trapezoid", "depth"):
            raise ValueError(f"the batched engine has no form of the plan shape '{self.shape}'")
        smooth = ctrl if isinstance(ctrl, controllers.Smooth) else None
        self.integral_gain = smooth.integral_gain if smooth is not None else 0.0
        self._bound = smooth._integral_bound if smooth is not None else 0.0
        self.s_init = np.zeros((n, 6))
        self.t_full = np.zeros(n)  # 0: no plan (classic), as VisualServo.t_full
        self.k = np.zeros(n)  # the depth shape's exponent, per run
        self.integral = np.zeros((n, 6))
        self.t_last = np.full(n, math.nan)

    def start(self, rows: np.ndarray, s_init: np.ndarray) -> None:
        """Plan the runs ``rows`` from their first measured features (:meth:`VisualServo.start`)."""
        if not self.tracks:
            return
        ctrl = self.ctrl
        self.s_init[rows] = s_init
        if ctrl._t_full is not None:
            t_full = np.full(len(rows), float(ctrl._t_full))
        else:  # eq. 22: the largest component time
            assert ctrl._average_velocity is not None
            t_full = np.max(np.abs(s_init - self.s_fin) / np.asarray(ctrl._average_velocity, dtype=float), axis=1)
        self.t_full[rows] = np.maximum(t_full, 1e-9)
        if isinstance(ctrl, controllers.Smooth):
            if self.shape == "depth":
                if ctrl.depth_k is not None:
                    self.k[rows] = ctrl.depth_k
                else:  # DepthAware.for_depths(tag distance at the start, at the goal)
                    assert ctrl.tag_in_goal is not None
                    z0 = np.linalg.norm(ctrl.tag_in_goal - s_init[:, :3], axis=1)
                    if np.any(z0 <= 0.0):
                        raise ValueError("depths must be positive")
                    self.k[rows] = np.log(z0 / float(np.linalg.norm(ctrl.tag_in_goal)))
            self.integral[rows] = 0.0
            self.t_last[rows] = math.nan

    def finished(
        self, rows: np.ndarray | slice, t_plan: np.ndarray, err_norm: np.ndarray, threshold: float
    ) -> np.ndarray:
        """:meth:`VisualServo.finished`: below the threshold with the plan done."""
        return (err_norm < threshold) & (t_plan >= self.t_full[rows])

    def _reference(self, rows: np.ndarray | slice, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(s*, ṡ*, planned)`` at plan times ``t``; ``planned`` marks the runs whose plan is not over."""
        n = len(t)
        if not self.tracks:
            return np.broadcast_to(self.s_fin, (n, 6)), np.zeros((n, 6)), np.zeros(n, dtype=bool)
        t_full, s_init = self.t_full[rows], self.s_init[rows]
        planned = t < t_full
        delta = self.s_fin - s_init
        if self.shape == "linear":  # LinearFeatureTrajectory: s_init + t·c, ṡ* = c
            c = delta / t_full[:, None]
            s_star, s_dot = s_init + t[:, None] * c, c
        else:
            tau = t / t_full
            sigma, rate = shape_progress(self.shape, tau, self.k[rows], self.ctrl)
            s_star, s_dot = s_init + sigma[:, None] * delta, (rate / t_full)[:, None] * delta
        s_star = np.where(planned[:, None], s_star, self.s_fin)
        return s_star, np.where(planned[:, None], s_dot, 0.0), planned

    def step(
        self, rows: np.ndarray | slice, t: np.ndarray, s: np.ndarray, L_hat: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera twists ``v_c`` (n×6) of the runs ``rows`` at plan times ``t``, the gains, and which runs'
        ``L̂_s`` is singular (their twist NaN: the per-run law raises there)."""
        s_star, s_dot, _ = self._reference(rows, t)
        e = s - s_star
        solve = _solver(L_hat)
        gain = self.ctrl.gain
        if isinstance(gain, controllers.ConstantGain):
            lam = np.full(len(t), gain.value)
        else:
            x = np.max(np.abs(solve(e)[0]), axis=1) if gain.norm == "velocity_inf" else _norms(e)
            a = gain.lambda_0 - gain.lambda_inf
            lam = np.full(len(t), gain.lambda_0) if a == 0.0 else a * np.exp(-(gain.slope_0 / a) * x) + gain.lambda_inf
        rhs = -lam[:, None] * e
        if self.tracks:
            rhs += s_dot
        if self.integral_gain > 0.0:
            last = self.t_last[rows]
            dt = np.where(np.isnan(last), 0.0, t - last)
            integral = np.clip(self.integral[rows] + e * dt[:, None], -self._bound, self._bound)
            self.integral[rows] = integral
            rhs = rhs - self.integral_gain * integral
        self.t_last[rows] = t
        v, bad = solve(rhs)
        return v, lam, bad

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the runs ``rows``."""
        self.s_init, self.t_full, self.k = self.s_init[rows], self.t_full[rows], self.k[rows]
        self.integral, self.t_last = self.integral[rows], self.t_last[rows]


def _norms(e: np.ndarray) -> np.ndarray:
    """‖e‖₂ of each row."""
    return np.sqrt((e * e).sum(axis=1))


def _solver(L: np.ndarray) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``r ↦ (L⁻¹ r, singular)`` for N matrices: by the closed-form inverse of the 2½D ``L_s``
    (:class:`~.kernels.InteractionSolver`) when they all have its block structure, by LU otherwise."""
    if not kernels.block_triangular(L):
        return lambda r: kernels.solve6_checked(L, r)
    return kernels.InteractionSolver(L).solve


def shape_progress(
    shape: str, tau: np.ndarray, k: np.ndarray, ctrl: controllers.VisualServo
) -> tuple[np.ndarray, np.ndarray]:
    """σ(τ) and dσ/dτ of a :mod:`cdprctl.servo.plans` shape for N plan fractions (τ clamped as ``Shape`` does)."""
    tc = np.clip(tau, 0.0, 1.0)
    if shape == "trapezoid":
        a = float(getattr(ctrl, "accel_fraction", 0.25))
        ref = plans.Trapezoid(a)
        v = ref.v
        r = 1.0 - tc
        sigma = np.where(
            tc < a, 0.5 * v * tc * tc / a, np.where(tc > 1.0 - a, 1.0 - 0.5 * v * r * r / a, v * (tc - 0.5 * a))
        )
        rate = np.where(tc < a, v * tc / a, np.where(tc > 1.0 - a, v * r / a, v))
    else:
        q = tc * tc * tc * (10.0 + tc * (-15.0 + 6.0 * tc))
        dq = 30.0 * tc * tc * (1.0 - tc) * (1.0 - tc)
        if shape == "depth":
            big = np.abs(k) > 1e-9
            norm = np.where(big, -np.expm1(-k), 1.0)
            sigma = np.where(big, -np.expm1(-k * q) / norm, q)
            rate = np.where(big, k * np.exp(-k * q) * dq / norm, dq)
        else:
            sigma, rate = q, dq
    sigma = np.where(tau <= 0.0, 0.0, np.where(tau >= 1.0, 1.0, sigma))
    rate = np.where((tau < 0.0) | (tau >= 1.0), 0.0, rate)
    return sigma, rate
