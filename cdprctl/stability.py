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

Perturbation conventions (DESIGN §4, as :func:`cdprctl.model.offset_pose`):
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

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import features, se3, seeds


CRITERIA = ("pi", "camera")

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
    ``exit_offsets``/``anchor_offsets`` (n×m×3) add to the points, or None.
    """

    pose_R: np.ndarray
    pose_t: np.ndarray
    hand_eye_R: np.ndarray
    hand_eye_t: np.ndarray
    exit_offsets: np.ndarray | None = None
    anchor_offsets: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of samples."""
        return len(self.pose_t)


def sphere_points(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Area-preserving map of the unit square to the unit sphere: ``z = 1 − 2u``, ``φ = 2πv``."""
    z = 1.0 - 2.0 * u
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = 2.0 * math.pi * v
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def halton(n: int, dims: int) -> np.ndarray:
    """Points 1…n of the unscrambled Halton sequence in ``dims`` dimensions (n×dims, in [0, 1))."""
    from scipy.stats import qmc

    eng = qmc.Halton(d=dims, scramble=False)
    eng.fast_forward(1)
    return eng.random(n)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors (the Fibonacci lattice), deterministic."""
    i = np.arange(n) + 0.5
    return sphere_points(i / n, (i * (1.0 + math.sqrt(5.0)) / 2.0) % 1.0)


def axis_angle_batch(axes: np.ndarray, angles: np.ndarray | float) -> np.ndarray:
    """Rotations (n×3×3) of ``angles`` rad about unit ``axes`` (n×3), Rodrigues' formula."""
    axes = np.asarray(axes, dtype=float)
    ang = np.broadcast_to(np.asarray(angles, dtype=float), axes.shape[:-1])
    K = np.zeros(axes.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axes[..., 2], axes[..., 1], -axes[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(ang)[..., None, None], (1.0 - np.cos(ang))[..., None, None]
    return np.eye(3) + s * K + c * (K @ K)


def sample_perturbations(n: int, *, pose_translation_m: float = 0.0, pose_rotation_rad: float = 0.0,
                         hand_eye_translation_m: float = 0.0, hand_eye_rotation_rad: float = 0.0,
                         exit_point_m: float = 0.0, anchor_point_m: float = 0.0, m: int = 8,
                         seed: int = 0) -> Perturbations:
    """``n`` perturbation vectors at the bound magnitudes, directions from a Halton design (module doc).

    Components with a zero bound are not sampled; with every bound zero the
    result is the single unperturbed sample.
    """
    mags = [pose_translation_m, pose_rotation_rad, hand_eye_translation_m, hand_eye_rotation_rad]
    active = [i for i, v in enumerate(mags) if v != 0.0]
    geometric = exit_point_m != 0.0 or anchor_point_m != 0.0
    if not active and not geometric:
        n = 1
    dirs = np.zeros((4, n, 3))
    if active:
        h = halton(n, 2 * len(active))
        for j, comp in enumerate(active):
            dirs[comp] = sphere_points(h[:, 2 * j], h[:, 2 * j + 1])
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    pose_R = axis_angle_batch(dirs[1], pose_rotation_rad) if pose_rotation_rad else eye.copy()
    he_R = axis_angle_batch(dirs[3], hand_eye_rotation_rad) if hand_eye_rotation_rad else eye.copy()
    exit_off = anchor_off = None
    if geometric:
        # one stream per point set, sample-major: n samples are the first n of 2n (nested sets)
        streams = [seeds.generator(seed, s) for s in (seeds.SampleStream.EXIT_POINTS, seeds.SampleStream.ANCHOR_POINTS)]
        g = np.stack([r.normal(size=(n, m, 3)) for r in streams])
        g /= np.linalg.norm(g, axis=-1, keepdims=True)
        exit_off, anchor_off = exit_point_m * g[0], anchor_point_m * g[1]
    return Perturbations(pose_R, pose_translation_m * dirs[0], he_R, hand_eye_translation_m * dirs[2],
                         exit_off, anchor_off)


# ------------------------------------------------------------------ batched


def jacobians(exit_points: np.ndarray, anchor_points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Forward Jacobians (…×m×6) at poses ``(R, t)`` (…×3×3, …×3); points m×3 or …×m×3.

    The batched form of :meth:`cdprctl.kinematics.CableGeometry.jacobian`.
    """
    # rows of p b_i − pRb (b a_i − b t_p): (a − t) R row-wise gives Rᵀ (a − t)
    d = anchor_points - np.einsum("...mi,...ij->...mj", exit_points - t[..., None, :], R)
    u = d / np.sqrt(np.einsum("...i,...i->...", d, d))[..., None]
    b = np.broadcast_to(anchor_points, u.shape)
    J = np.empty(u.shape[:-1] + (6,))
    J[..., :3] = u
    J[..., 3] = b[..., 1] * u[..., 2] - b[..., 2] * u[..., 1]
    J[..., 4] = b[..., 2] * u[..., 0] - b[..., 0] * u[..., 2]
    J[..., 5] = b[..., 0] * u[..., 1] - b[..., 1] * u[..., 0]
    return J


def twist_transforms(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Batched :func:`cdprctl.se3.twist_transform`: ``[[R, [t]× R], [0, R]]`` (…×6×6)."""
    M = np.zeros(R.shape[:-2] + (6, 6))
    M[..., :3, :3] = R
    M[..., 3:, 3:] = R
    tx = np.zeros(R.shape[:-2] + (3, 3))
    tx[..., 0, 1], tx[..., 0, 2], tx[..., 1, 2] = -t[..., 2], t[..., 1], -t[..., 0]
    tx = tx - np.swapaxes(tx, -1, -2)
    M[..., :3, 3:] = tx @ R
    return M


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

    def __init__(self, exit_points: np.ndarray, anchor_points: np.ndarray, pTc: np.ndarray,
                 L: np.ndarray, L_hat: np.ndarray | None = None, criterion: str = "pi"):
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
            self._left, self._right = self.L @ Ad_inv, L_hat_inv      # L_s A_d⁻¹ … L̂_s⁻¹
        else:  # L_s⁻¹ Π L_s: the leading L_s cancels
            self._left, self._right = Ad_inv, L_hat_inv @ self.L

    def pi(self, R: np.ndarray, t: np.ndarray, d: Perturbations) -> np.ndarray:
        """The tested matrix for every pose × perturbation: poses ``R`` (P×3×3), ``t`` (P×3) → P×K×6×6.

        Π itself for criterion ``"pi"``, ``L_s⁻¹ Π L_s`` for ``"camera"``.
        """
        A = jacobians(self.a, self.b, R, t)                           # P×m×6
        left = self._left @ pseudo_inverses(A)                        # P×6×m: L_s A_d⁻¹ A⁺
        R_hat = np.einsum("kij,pjl->pkil", d.pose_R, R)               # bR̂p = R(u, θ)·bRp
        t_hat = t[:, None, :] + d.pose_t[None]                        # bt̂p = btp + δu
        a_hat = self.a if d.exit_offsets is None else self.a + d.exit_offsets      # (K×)m×3
        b_hat = self.b if d.anchor_offsets is None else self.b + d.anchor_offsets
        A_hat = jacobians(a_hat, b_hat, R_hat, t_hat)                 # P×K×m×6
        pR, pt = self.pTc[:3, :3], self.pTc[:3, 3]
        Ad_hat = twist_transforms(d.hand_eye_R @ pR, pt + d.hand_eye_t)  # K×6×6
        right = Ad_hat @ self._right                                  # Â_d L̂_s⁻¹
        return left[:, None] @ A_hat @ right[None]

    def margins(self, R: np.ndarray, t: np.ndarray, d: Perturbations) -> np.ndarray:
        """Margin (smallest eigenvalue of sym Π) for every pose × perturbation (P×K)."""
        return margin(self.pi(R, t, d))

    def worst(self, R: np.ndarray, t: np.ndarray, d: Perturbations, *, chunk: int = 40_000,
              workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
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

        workers = workers or os.cpu_count() or 1
        if workers == 1 or len(bounds) == 1:
            for b in bounds:
                job(b)
        else:
            with ThreadPoolExecutor(max_workers=workers) as ex:
                list(ex.map(job, bounds))
        return out_m, out_i
