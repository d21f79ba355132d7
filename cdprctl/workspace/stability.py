"""The stability criterion Π of the 2½D VS closed loop (paper §IV, eq. 26–27), batched over poses and perturbations.

The classic loop is ``ė = −λ Π e`` with

    Π = L_s A_d⁻¹ A⁺ Â Â_d L̂_s⁻¹                                    (eq. 27)

where ``A`` is the forward Jacobian at the true pose with the true geometry,
``Â`` the one the controller computes at its pose estimate ``bT̂p`` with its
geometry estimate, ``A_d`` / ``Â_d`` the camera→platform twist transforms of
the true and estimated hand-eye ``pTc`` / ``pT̂c``. Π positive definite
(``xᵀΠx > 0`` for every x ≠ 0, i.e. its symmetric part ``(Π + Πᵀ)/2`` has only
positive eigenvalues) is a sufficient condition for ``‖e‖`` to decrease. The
continuous *margin* used throughout is the smallest eigenvalue of that
symmetric part: ``d‖e‖²/dt = −2λ eᵀΠe ≤ −2λ·margin·‖e‖²``.

Which features ``L_s`` is evaluated at
--------------------------------------
``L_s`` depends on the features only, not on the platform pose. The workspace
question is "if the camera's goal is reached at this platform pose, does the
loop converge to it", so ``L_s`` is evaluated at the goal relation: the tag
seen at ``cTo = c*To`` (``c*Rc = I``, ``θu = 0``, ``(x_o, y_o) = o*``,
``Z = Z*`` the depth of the tag in ``c*To``), i.e. the local stability of the
equilibrium ``e = 0``. The tag is imagined wherever it must lie for that
(under the camera at the pose), so the pose enters Π only through ``A`` and
``Â`` — as the paper says in §V. ``L̂_s = L_s``: the controller computes its
interaction matrix from the measured features, which the bounds considered
here (pose estimate, hand-eye, geometry) do not perturb; measurement noise
is not part of the bounds. Under these choices ``Π = L_s M L_s⁻¹`` with
``M = A_d⁻¹ A⁺ Â Â_d``, and ``Π = I`` exactly (to rounding) without
perturbation because ``A⁺A = I`` for a full-column-rank ``A``.

Perturbation conventions (docs/conventions.md, as :func:`cdprctl.servo.model.offset_pose`):
pose estimate ``bR̂p = R(u_r, θ)·bRp``, ``bt̂p = btp + δ·u_t`` (F_b); hand-eye
``pR̂c = R(u_r, θ)·pRc``, ``pt̂c = ptc + δ·u_t`` (F_p); geometry: each exit
and anchor point moved ``δ`` in a direction of its own.

Two criteria (``criterion``)
----------------------------
``"pi"`` — the literal test of eq. 27: ``sym(Π) > 0``. It is the condition
for ``V = ½‖e‖²`` to decrease (``V̇ = −λ eᵀΠe``), so it depends on how the
features are scaled: at the goal ``L_s`` couples ``(x_o, y_o)`` to ``v`` with
``1/Z* ≈ 11 m⁻¹`` (Z* = 0.09 m), which makes ``sym(Π)`` indefinite for pose
estimate rotations of a few degrees even when every eigenvalue of Π is close
to 1. ``"camera"`` — the same test in camera-velocity coordinates
``w = L_s⁻¹ e``: ``sym(L_s⁻¹ Π L_s) > 0`` (= ``sym(A_d⁻¹ A⁺ Â Â_d)`` when
``L̂_s = L_s``), the condition for ``V = ½‖L_s⁻¹ e‖²`` to decrease. Both are
sufficient conditions for convergence of the frozen-Π loop; the second does
not depend on the feature scaling.

Sampling the bounds
-------------------
A bound is a magnitude per component (translation / rotation of the pose
estimate and of the hand-eye); the unknown is the direction of each active
component, a point of ``(S²)^c``. :func:`sample_perturbations` takes the
first ``n`` points of the unscrambled Halton sequence in ``2c`` dimensions
(point 0, all zeros, skipped), each pair ``(u, v)`` mapped to the sphere by
the area-preserving map ``z = 1 − 2u``, ``φ = 2πv``: deterministic, evenly
spread, and *nested* — a denser sample contains the sparser one, so the CSW
can only shrink as ``n`` grows and its convergence is monotone. Magnitudes
are the bound values (the sphere's surface, as the paper's "0.05 m along any
arbitrary axis"). Geometry directions (one per point, too many dimensions for
a low-discrepancy design) are seeded normal draws.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import seeds
from ..geometry import kinematics, se3
from ..servo import features
from .pointsets import axis_angle_batch, halton, sphere_points

CRITERIA = ("pi", "camera")
#: Refinement of the worst sample (:meth:`StabilityModel.refine`): first step, final step, iterations (rad).
REFINE_STEP_RAD = 0.2
REFINE_TOL_RAD = 1e-4
REFINE_MAX_ITER = 30
#: Forward-difference step of the refinement's gradient (rad on the direction spheres).
FD_STEP_RAD = 1e-6
#: Charts the refinement runs in one after the other (:meth:`StabilityModel._refine_block`).
REFINE_STAGES = 3

# ------------------------------------------------------------ single pose


def goal_interaction_matrix(cdTo: np.ndarray, center_xy: tuple[float, float] | np.ndarray) -> np.ndarray:
    """``L_s`` at the goal relation: the tag seen at ``cTo = c*To`` with centre ``o*`` (see module doc)."""
    return features.servo_features(cdTo, cdTo, np.asarray(center_xy, dtype=float))[1]


def margin(Pi: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of the symmetric part ``(Π + Πᵀ)/2`` (any leading batch shape); > 0 ⇔ Π > 0."""
    S = 0.5 * (Pi + np.swapaxes(Pi, -1, -2))
    return np.linalg.eigvalsh(S)[..., 0]


# ----------------------------------------------------------- perturbations


@dataclass(frozen=True)
class Perturbations:
    """``n`` perturbation vectors ``d``: per sample, the offsets of the pose estimate, hand-eye and geometry.

    ``pose_R``/``hand_eye_R`` (n×3×3) premultiply the true rotation,
    ``pose_t``/``hand_eye_t`` (n×3) add to the true translation;
    ``exit_offsets``/``anchor_offsets`` (n×m×3) add to the points, or None;
    ``dirs`` (n×4×3) the unit directions they were built from
    (:meth:`PerturbationBounds.build`). The sample axis may carry a leading
    pose axis (P×n×…): one set of samples per pose, as the refinement uses.
    """

    pose_R: np.ndarray
    pose_t: np.ndarray
    hand_eye_R: np.ndarray
    hand_eye_t: np.ndarray
    exit_offsets: np.ndarray | None = None
    anchor_offsets: np.ndarray | None = None
    dirs: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of samples (the length of the last batch axis)."""
        return self.pose_t.shape[-2]

    def take(self, idx: np.ndarray) -> Perturbations:
        """The samples ``idx`` (any integer array shape S) as a batch of shape S."""

        def pick(v: np.ndarray | None) -> np.ndarray | None:
            return None if v is None else v[idx]

        return Perturbations(
            self.pose_R[idx],
            self.pose_t[idx],
            self.hand_eye_R[idx],
            self.hand_eye_t[idx],
            pick(self.exit_offsets),
            pick(self.anchor_offsets),
            pick(self.dirs),
        )


#: Order of the four direction components of a perturbation (rows of ``PerturbationBounds.magnitudes``).
COMPONENTS = ("pose_translation", "pose_rotation", "hand_eye_translation", "hand_eye_rotation")


@dataclass(frozen=True)
class PerturbationBounds:
    """The bounds D of eq. 31: a magnitude per component; the unknowns are the directions (module doc).

    ``magnitudes`` holds the four components of :data:`COMPONENTS` (m, rad);
    ``exit_point_m`` / ``anchor_point_m`` move each of the ``m`` points in a
    seeded direction of its own.
    """

    magnitudes: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    exit_point_m: float = 0.0
    anchor_point_m: float = 0.0
    m: int = 8
    seed: int = 0

    @property
    def active(self) -> list[int]:
        """Indices of the components with a non-zero bound (the sampled and refined ones)."""
        return [i for i, v in enumerate(self.magnitudes) if v != 0.0]

    @property
    def geometric(self) -> bool:
        """True when exit or anchor points are perturbed."""
        return self.exit_point_m != 0.0 or self.anchor_point_m != 0.0

    def build(
        self, dirs: np.ndarray, exit_offsets: np.ndarray | None = None, anchor_offsets: np.ndarray | None = None
    ) -> Perturbations:
        """The perturbations of unit directions ``dirs`` (…×4×3, one per component) at the bound magnitudes."""
        tm, rm, he_tm, he_rm = self.magnitudes
        eye = np.broadcast_to(np.eye(3), dirs.shape[:-2] + (3, 3))
        pose_R = axis_angle_batch(dirs[..., 1, :], rm) if rm else eye.copy()
        he_R = axis_angle_batch(dirs[..., 3, :], he_rm) if he_rm else eye.copy()
        return Perturbations(
            pose_R, tm * dirs[..., 0, :], he_R, he_tm * dirs[..., 2, :], exit_offsets, anchor_offsets, dirs
        )

    def sample(self, n: int) -> Perturbations:
        """``n`` perturbations, directions from the Halton design (module doc); 1 when nothing is perturbed."""
        active = self.active
        if not active and not self.geometric:
            n = 1
        dirs = np.zeros((n, 4, 3))
        if active:
            h = halton(n, 2 * len(active))
            for j, comp in enumerate(active):
                dirs[:, comp] = sphere_points(h[:, 2 * j], h[:, 2 * j + 1])
        exit_off = anchor_off = None
        if self.geometric:
            # one stream per point set, sample-major: n samples are the first n of 2n (nested sets)
            streams = [
                seeds.generator(self.seed, s)
                for s in (seeds.SampleStream.EXIT_POINTS, seeds.SampleStream.ANCHOR_POINTS)
            ]
            g = np.stack([r.normal(size=(n, self.m, 3)) for r in streams])
            g /= np.linalg.norm(g, axis=-1, keepdims=True)
            exit_off, anchor_off = self.exit_point_m * g[0], self.anchor_point_m * g[1]
        return self.build(dirs, exit_off, anchor_off)


def sample_perturbations(
    n: int,
    *,
    pose_translation_m: float = 0.0,
    pose_rotation_rad: float = 0.0,
    hand_eye_translation_m: float = 0.0,
    hand_eye_rotation_rad: float = 0.0,
    exit_point_m: float = 0.0,
    anchor_point_m: float = 0.0,
    m: int = 8,
    seed: int = 0,
) -> Perturbations:
    """``n`` perturbation vectors at the bound magnitudes, directions from a Halton design (module doc).

    Components with a zero bound are not sampled; with every bound zero the
    result is the single unperturbed sample.
    """
    bounds = PerturbationBounds(
        (pose_translation_m, pose_rotation_rad, hand_eye_translation_m, hand_eye_rotation_rad),
        exit_point_m,
        anchor_point_m,
        m,
        seed,
    )
    return bounds.sample(n)


# ------------------------------------------------------------------ batched


def pseudo_inverses(A: np.ndarray) -> np.ndarray:
    """``A⁺ = (AᵀA)⁻¹Aᵀ`` for a batch of full-column-rank Jacobians (…×m×6 → …×6×m)."""
    At = np.swapaxes(A, -1, -2)
    return np.linalg.solve(At @ A, At)


class StabilityModel:
    """Everything of Π that does not depend on the pose or the perturbation, and the batched evaluation.

    ``exit_points``/``anchor_points`` are the true geometry (the nominal
    profile values), ``pTc`` the true hand-eye, ``L`` the interaction matrix
    (:func:`goal_interaction_matrix`), ``L_hat`` the controller's (default L).
    ``criterion`` picks the matrix whose symmetric part is tested (module
    doc): ``"pi"`` Π itself, ``"camera"`` ``L_s⁻¹ Π L_s``.
    """

    def __init__(
        self,
        exit_points: np.ndarray,
        anchor_points: np.ndarray,
        pTc: np.ndarray,
        L: np.ndarray,
        L_hat: np.ndarray | None = None,
        criterion: str = "pi",
    ):
        if criterion not in CRITERIA:
            raise ValueError(f"unknown stability criterion {criterion!r} (one of {', '.join(CRITERIA)})")
        self.criterion = criterion
        self.a = np.asarray(exit_points, dtype=float)
        self.b = np.asarray(anchor_points, dtype=float)
        self.pTc = np.asarray(pTc, dtype=float)
        self.L = np.asarray(L, dtype=float)
        self.L_hat = self.L if L_hat is None else np.asarray(L_hat, dtype=float)
        Ad_inv = se3.twist_transform(se3.inverse(self.pTc))
        L_hat_inv = np.linalg.inv(self.L_hat)
        if criterion == "pi":
            self._left, self._right = self.L @ Ad_inv, L_hat_inv  # L_s A_d⁻¹ … L̂_s⁻¹
        else:  # L_s⁻¹ Π L_s: the leading L_s cancels
            self._left, self._right = Ad_inv, L_hat_inv @ self.L

    def pi(self, R: np.ndarray, t: np.ndarray, d: Perturbations) -> np.ndarray:
        """The tested matrix for every pose × perturbation: poses ``R`` (P×3×3), ``t`` (P×3) → P×K×6×6.

        ``d`` is one sample set for all poses (K×…) or one per pose (P×K×…).

        Π itself for criterion ``"pi"``, ``L_s⁻¹ Π L_s`` for ``"camera"``.
        """
        A = kinematics.jacobians(self.a, self.b, R, t)  # P×m×6
        left = self._left @ pseudo_inverses(A)  # P×6×m: L_s A_d⁻¹ A⁺
        if d.pose_R.ndim == 3:  # one sample set for every pose
            R_hat = np.einsum("kij,pjl->pkil", d.pose_R, R)  # bR̂p = R(u, θ)·bRp
        else:  # a set per pose (P×K×3×3)
            R_hat = np.einsum("pkij,pjl->pkil", d.pose_R, R)
        t_hat = t[:, None, :] + d.pose_t  # bt̂p = btp + δu
        a_hat = self.a if d.exit_offsets is None else self.a + d.exit_offsets  # (K×)m×3
        b_hat = self.b if d.anchor_offsets is None else self.b + d.anchor_offsets
        A_hat = kinematics.jacobians(a_hat, b_hat, R_hat, t_hat)  # P×K×m×6
        pR, pt = self.pTc[:3, :3], self.pTc[:3, 3]
        Ad_hat = se3.twist_transforms(d.hand_eye_R @ pR, pt + d.hand_eye_t)  # (P×)K×6×6
        right = Ad_hat @ self._right  # Â_d L̂_s⁻¹
        return left[:, None] @ A_hat @ right

    def margins(self, R: np.ndarray, t: np.ndarray, d: Perturbations) -> np.ndarray:
        """Margin (smallest eigenvalue of sym Π) for every pose × perturbation (P×K)."""
        return margin(self.pi(R, t, d))

    def worst(
        self, R: np.ndarray, t: np.ndarray, d: Perturbations, *, chunk: int = 40_000, workers: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per pose, the smallest margin over the perturbations and the index of the sample reaching it.

        Poses are processed in chunks of about ``chunk`` pose × perturbation
        pairs, on ``workers`` threads (default: the CPU count; numpy releases
        the GIL inside its batched kernels, so threads use both cores).
        """
        P = len(t)
        step = max(1, chunk // max(d.n, 1))
        bounds = [(i, min(i + step, P)) for i in range(0, P, step)]
        out_m = np.empty(P)
        out_i = np.empty(P, dtype=np.int64)

        def job(lo_hi: tuple[int, int]) -> None:
            lo, hi = lo_hi
            mm = self.margins(R[lo:hi], t[lo:hi], d)
            out_i[lo:hi] = np.argmin(mm, axis=1)
            out_m[lo:hi] = mm[np.arange(hi - lo), out_i[lo:hi]]

        _run(job, bounds, workers)
        return out_m, out_i

    def refine(
        self,
        R: np.ndarray,
        t: np.ndarray,
        bounds: PerturbationBounds,
        d: Perturbations,
        idx: np.ndarray,
        start: np.ndarray,
        *,
        step: float = REFINE_STEP_RAD,
        tol: float = REFINE_TOL_RAD,
        max_iter: int = REFINE_MAX_ITER,
        chunk: int = 40_000,
        workers: int | None = None,
    ) -> tuple[np.ndarray, Perturbations]:
        """Per pose, a local minimum of the margin over the directions, from sample ``idx`` of ``d``.

        ``start`` (P,) is the margin of that sample. The active directions
        move on their spheres (geometry offsets stay those of the sample) by
        a batched BFGS (:meth:`_refine_block`), steps at most ``step`` rad; a
        pose stops when its step is below ``tol`` rad, when no step lowers
        its margin, or after ``max_iter`` iterations. Returns the refined
        margins (P,, never above ``start``) and the perturbations reaching
        them (a batch of P).
        """
        P = len(t)
        best = d.take(idx)
        out_m = np.array(start, dtype=float)
        active = bounds.active
        if not active or P == 0 or best.dirs is None:
            return out_m, best
        dirs = best.dirs.copy()
        per_pose = 2 * len(active) + 1
        size = max(1, chunk // per_pose)
        spans = [(i, min(i + size, P)) for i in range(0, P, size)]

        def job(lo_hi: tuple[int, int]) -> None:
            lo, hi = lo_hi
            ex = None if best.exit_offsets is None else best.exit_offsets[lo:hi]
            an = None if best.anchor_offsets is None else best.anchor_offsets[lo:hi]
            out_m[lo:hi], dirs[lo:hi] = self._refine_block(
                R[lo:hi], t[lo:hi], bounds, active, dirs[lo:hi], ex, an, out_m[lo:hi], step, tol, max_iter
            )

        _run(job, spans, workers)
        return out_m, bounds.build(dirs, best.exit_offsets, best.anchor_offsets)

    def _paired(
        self,
        R: np.ndarray,
        t: np.ndarray,
        bounds: PerturbationBounds,
        dirs: np.ndarray,
        ex: np.ndarray | None,
        an: np.ndarray | None,
    ) -> np.ndarray:
        """Margins of per-pose direction sets ``dirs`` (P×K×4×3) with per-pose geometry offsets (P×m×3)."""
        K = dirs.shape[1]

        def rep(v: np.ndarray | None) -> np.ndarray | None:
            return None if v is None else np.broadcast_to(v[:, None], (len(v), K) + v.shape[1:])

        return self.margins(R, t, bounds.build(dirs, rep(ex), rep(an)))

    def _refine_block(
        self,
        R: np.ndarray,
        t: np.ndarray,
        bounds: PerturbationBounds,
        active: list[int],
        dirs: np.ndarray,
        ex: np.ndarray | None,
        an: np.ndarray | None,
        start: np.ndarray,
        step0: float,
        tol: float,
        max_iter: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`refine` on one block of poses: ``dirs`` (P×4×3) and margins ``start`` (P,) → refined.

        BFGS in a chart of each pose's directions: ``ξ`` (2c coordinates) ↦
        ``normalize(u₀ + ξ₁e₁ + ξ₂e₂)`` per component, ``e₁, e₂`` a basis of the
        tangent plane at the chart's centre ``u₀``; forward-difference
        gradients; a backtracking line search tried at four step lengths at
        once. A chart covers a hemisphere and distorts far from its centre,
        so the search runs in :data:`REFINE_STAGES` stages of ``max_iter``
        iterations, each in a chart centred where the last one ended.
        """
        P, c = len(start), len(active)
        n = 2 * c
        f = np.array(start, dtype=float)
        cur = dirs.copy()
        fracs = np.array([1.0, 0.25, 1.0 / 16, 1.0 / 64])
        for _stage in range(REFINE_STAGES):
            u0 = cur[:, active]  # P×c×3
            e1, e2 = tangent_basis(u0)
            basis = np.stack([e1, e2], axis=2)  # P×c×2×3
            x = np.zeros((P, n))
            H = np.broadcast_to(np.eye(n) * step0**2, (P, n, n)).copy()  # inverse Hessian, first step ≈ step0

            # the closures below are called within this iteration only: binding late is what is meant
            def chart(live: np.ndarray, xs: np.ndarray) -> np.ndarray:
                """Directions (L×K×4×3) at chart points ``xs`` (L×K×n) of poses ``live``."""
                v = u0[live, None] + np.einsum("lkcj,lcjd->lkcd", xs.reshape(xs.shape[:2] + (c, 2)), basis[live])  # noqa: B023
                out = np.repeat(cur[live, None], xs.shape[1], axis=1)  # noqa: B023
                out[:, :, active] = v / np.linalg.norm(v, axis=-1, keepdims=True)
                return out

            def at(live: np.ndarray, xs: np.ndarray) -> np.ndarray:
                def sub(v: np.ndarray | None) -> np.ndarray | None:
                    return None if v is None else v[live]

                return self._paired(R[live], t[live], bounds, chart(live, xs), sub(ex), sub(an))

            def gradient(live: np.ndarray) -> np.ndarray:
                return (at(live, x[live, None] + FD_STEP_RAD * np.eye(n)[None]) - f[live, None]) / FD_STEP_RAD  # noqa: B023

            live = np.arange(P)
            g = np.zeros((P, n))
            g[live] = gradient(live)
            for _ in range(max_iter):
                if len(live) == 0:
                    break
                d = -np.einsum("lij,lj->li", H[live], g[live])  # quasi-Newton direction
                norm = np.linalg.norm(d, axis=1, keepdims=True)
                d *= np.minimum(1.0, step0 / np.where(norm > 0, norm, 1.0))  # no step longer than step0
                ft = at(live, x[live, None] + fracs[None, :, None] * d[:, None])  # L×4
                slope = np.einsum("li,li->l", g[live], d)
                armijo = (ft <= f[live, None] + 1e-4 * fracs[None] * slope[:, None]) & (ft < f[live, None])
                k = np.argmax(armijo, axis=1)  # the longest step that decreases
                moved = armijo[np.arange(len(live)), k]
                s = fracs[k][:, None] * d
                small = np.linalg.norm(d, axis=1) < tol
                go = live[moved]
                x[go] += s[moved]
                f[go] = ft[moved, k[moved]]
                g_old = g[go].copy()
                if len(go):
                    g[go] = gradient(go)
                sk, yk = s[moved], g[go] - g_old
                sy = np.einsum("li,li->l", sk, yk)
                upd = sy > 1e-12
                if upd.any():  # BFGS update of the inverse Hessian where the curvature condition holds
                    gi, sk, yk, rho = go[upd], sk[upd], yk[upd], 1.0 / sy[upd]
                    V = np.eye(n)[None] - rho[:, None, None] * sk[:, :, None] * yk[:, None, :]
                    H[gi] = V @ H[gi] @ np.swapaxes(V, 1, 2) + rho[:, None, None] * sk[:, :, None] * sk[:, None, :]
                live = live[moved & ~small]
            cur = chart(np.arange(P), x[:, None])[:, 0]
        return f, cur


def tangent_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (…×3 each) completing unit vectors ``u`` (…×3) to an orthonormal basis."""
    helper = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = helper - np.sum(helper * u, axis=-1, keepdims=True) * u
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, np.cross(u, e1)


def _run(job: Any, spans: list[tuple[int, int]], workers: int | None) -> None:
    """``job`` on every span, on ``workers`` threads (default: the CPU count)."""
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(spans) == 1:
        for s in spans:
            job(s)
    else:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            list(ex.map(job, spans))
