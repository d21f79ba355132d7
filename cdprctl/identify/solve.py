"""Solving the calibration: a starting point, scipy's ``least_squares``, and what the data can and cannot see.

Start (docs/identify.md): the believed geometry; each sample's pose from its
cable lengths (the batched forward model of :mod:`cdprctl.geometry.forward`,
from the pose the camera gives through the believed hand-eye); the offsets from the start pose; the
hand-eye as the mean of ``bTp_k⁻¹·bTo·cTo_k⁻¹`` over the samples. Then
``least_squares`` (trust region, sparse Jacobian, LSMR) over everything.

Analysis at the solution: the platform poses are eliminated (Schur
complement of their 6×6 blocks) to leave the information on the global
parameters, with and without the priors; its inverse is their covariance.
In prior-scaled coordinates (each parameter divided by its prior σ) the
singular values of the data's weighted Jacobian say how many prior σ each
direction is pinned to: below 1 the data sees it less than the prior does,
near 0 not at all (the twelve gauge directions among them: moving the base
or the platform frame moves nothing the sensors see).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares

from ..errors import InputError
from ..geometry import forward, se3
from ..settings.profiles import RobotProfile
from .logdata import MIN_LENGTH_SPAN_M, LogSamples
from .problem import Layout, Problem, Weights, log_so3, right_jacobian

__all__ = ["Identification", "forward_kinematics", "gauge_directions", "identify", "marginal_information"]

#: the cable-length RMS (m) of the believed robot on a log above which the log is another robot's
FOREIGN_LOG_RMS_M = 0.02
#: ... or the hand-eye each sample implies (its pose from the cables, its view of the tag) scatters by more than this
FOREIGN_HAND_EYE_SPREAD_M = 0.03
#: a direction of the global parameters (prior-scaled) whose data singular value is below this is not determined
#: by the data (it pins it less than the prior does): ``identify`` keeps the believed values along it
DETERMINED_SINGULAR_VALUE = 1.0
#: a log recorded with a model whose exit points are this far from the believed ones is another robot's
FOREIGN_MODEL_M = 0.05


def forward_kinematics(
    lengths: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    offsets: np.ndarray,
    T0: np.ndarray,
    iterations: int = 12,
    stretch: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Platform poses from cable lengths: ``‖a_i − t − R b_i‖ = l_i − o_i`` solved for every sample at once.

    The batched forward model :func:`cdprctl.geometry.forward.solve_batch`
    (Gauss–Newton with the cable Jacobians of
    :func:`cdprctl.geometry.kinematics.jacobians`) on the lengths less the
    offsets (``lengths`` samples × cables, ``T0`` samples × 4 × 4 starting
    poses), times the cables' ``stretch`` (``1 + τ/EA``, samples × cables)
    where given, counting the readings ``weights`` says (0: slack); returns
    the poses and each sample's RMS length residual (m).
    """
    geometric = lengths - offsets[None]
    if stretch is not None:
        geometric = geometric * stretch
    return forward.solve_batch(a, b, geometric, T0, iterations=iterations, weights=weights)


def _mean_pose(T: np.ndarray) -> np.ndarray:
    """Chordal mean of rigid transforms (rotation: the nearest rotation to the mean matrix)."""
    U, _, Vt = np.linalg.svd(T[:, :3, :3].mean(axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return Problem.matrix(R, T[:, :3, 3].mean(axis=0))


def marginal_information(J: sparse.spmatrix, layout: Layout) -> np.ndarray:
    """``JᵀJ`` of the global parameters with the per-sample poses eliminated (their 6×6 blocks)."""
    J = sparse.csc_matrix(J)
    ng, N = layout.n_global, layout.n_samples
    Jg, Jp = J[:, :ng], J[:, ng:]
    Hgg = (Jg.T @ Jg).toarray()
    Hgp = (Jg.T @ Jp).toarray().reshape(ng, N, 6)
    Hpp = (Jp.T @ Jp).tocoo()
    same = (Hpp.row // 6) == (Hpp.col // 6)
    blocks = np.zeros((N, 6, 6))
    blocks[Hpp.row[same] // 6, Hpp.row[same] % 6, Hpp.col[same] % 6] = Hpp.data[same]
    inv = np.linalg.inv(blocks + 1e-300 * np.eye(6))
    B = np.transpose(Hgp, (1, 0, 2))  # N × ng × 6
    C = B @ inv
    return Hgg - np.transpose(C, (1, 0, 2)).reshape(ng, -1) @ np.transpose(B, (1, 0, 2)).reshape(ng, -1).T


def gauge_directions(problem: Problem, x: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The twelve motions of the base and platform frames that no measurement sees, in global parameters.

    Base: the exit points and the tag move with the base frame; platform: the
    anchor points and the camera move with the platform frame (the poses
    follow, and are eliminated). Returns their names and a 12 × n_global array.
    """
    L, p = problem.layout, problem.unpack(x)
    out, names = [], []
    # each frame moves its points and one pose (the tag with the base, the camera with the platform)
    frames = (
        ("base frame", L.exit, p["a"], L.tag, p["to"], p["Ro"], p["phi_o"]),
        ("platform frame", L.anchor, p["b"], L.hand_eye, p["tc"], p["Rc"], p["phi_c"]),
    )
    for frame, points, pts, pose, t, R, phi in frames:
        Jr_inv = np.linalg.inv(right_jacobian(phi))
        for rotation in (False, True):
            for j, axis in enumerate("xyz"):
                e = np.eye(3)[j]
                g = np.zeros(L.n_global)
                if rotation:
                    g[points] = np.cross(e, pts).ravel()
                    g[pose.start : pose.start + 3] = np.cross(e, t)
                    g[pose.start + 3 : pose.stop] = Jr_inv @ R.T @ e
                else:
                    g[points] = np.tile(e, problem.m)
                    g[pose.start : pose.start + 3] = e
                out.append(g)
                names.append(f"{frame} {'rotation' if rotation else 'translation'} {axis}")
    return names, np.array(out)


class Projected:
    """The calibration with the platform poses eliminated (variable projection).

    For given global parameters every sample's pose is solved by Gauss–Newton
    on its own rows (its cables, its camera, its start prior); the residual
    is the data's at those poses, and its Jacobian the globals' projected
    off the pose directions, ``(I − J_p (J_pᵀ J_p)⁻¹ J_pᵀ) J_g`` per sample,
    whose normal matrix is the Schur complement of the joint problem. So
    ``least_squares`` runs over the few dozen global parameters with a dense
    Jacobian and converges as Gauss–Newton on the joint problem does.
    """

    def __init__(self, problem: Problem, poses: np.ndarray, start_prior: bool = True):
        self.P = problem
        self.poses = poses.copy()
        self._key: bytes | None = None
        self._r: np.ndarray | None = None
        self._J: np.ndarray | None = None
        n = problem.N
        self._start_w = np.zeros((n, 6))
        if start_prior:
            self._start_w[problem.start] = 1.0 / problem._start_sigma

    def information(self, g: np.ndarray, priors: bool = True) -> np.ndarray:
        """``JᵀJ`` of the globals with the poses eliminated (the Schur complement), with or without the priors."""
        J = self.jacobian(g)
        if not priors:
            J = J[: self.P.N * (self.P.m + 6)]
        return J.T @ J

    def full(self, g: np.ndarray) -> np.ndarray:
        """The full parameter vector at globals ``g`` (poses solved)."""
        self._solve(g)
        return np.concatenate([g, self.poses.ravel()])

    def _solve(self, g: np.ndarray) -> None:
        key = g.tobytes()
        if key == self._key:
            return
        P, w = self.P, self._start_w
        for _ in range(8):
            x = np.concatenate([g, self.poses.ravel()])
            bl = P.blocks(x, pose_only=True)
            Jp, r = bl["Jp"], bl["r"]
            JpT = np.transpose(Jp, (0, 2, 1))
            H = JpT @ Jp + w[:, :, None] ** 2 * np.eye(6)
            grad = (JpT @ r[..., None])[..., 0] + w**2 * self.poses
            step = -np.linalg.solve(H, grad[..., None])[..., 0]
            self.poses = self.poses + step
            if float(np.max(np.abs(step))) < 1e-11:
                break
        x = np.concatenate([g, self.poses.ravel()])
        bl = P.blocks(x)
        Jp, Jg, r = bl["Jp"], bl["Jg"], bl["r"]
        JpT = np.transpose(Jp, (0, 2, 1))
        H = JpT @ Jp + w[:, :, None] ** 2 * np.eye(6)
        C = np.linalg.solve(H, JpT @ Jg)  # (J_pᵀ J_p)⁻¹ J_pᵀ J_g per sample
        Jg_red = Jg - Jp @ C
        start = P.start
        r_start = (self.poses[start] * w[start]).ravel()
        J_start = (-w[start][:, :, None] * C[start]).reshape(-1, len(g))
        self._r = np.concatenate([r.ravel(), r_start, g / P.prior_sigmas])
        self._J = np.vstack([Jg_red.reshape(-1, len(g)), J_start, np.diag(1.0 / P.prior_sigmas)])
        self._key = key

    def residuals(self, g: np.ndarray) -> np.ndarray:
        """Weighted residuals at globals ``g``, the poses solved."""
        self._solve(g)
        return self._r  # type: ignore[return-value]

    def jacobian(self, g: np.ndarray) -> np.ndarray:
        """The projected Jacobian at ``g`` (dense, rows of :meth:`residuals` × globals)."""
        self._solve(g)
        return self._J  # type: ignore[return-value]


@dataclass
class Identification:
    """The result of a calibration: the estimate, its uncertainty, the residuals and the weak directions."""

    problem: Problem
    logs: list[LogSamples]
    x_before: np.ndarray
    x: np.ndarray
    covariance: np.ndarray  #: of the global parameters
    data_singular_values: np.ndarray  #: prior-scaled, data only, descending
    data_directions: np.ndarray  #: columns: the matching directions (prior-scaled global parameters)
    condition: float  #: of the prior-scaled information with the priors
    gauge_names: list[str]
    gauge_in_weak: np.ndarray  #: per data direction, the part of it (0..1) in the gauge span
    solver: dict[str, Any] = field(default_factory=dict)
    #: the directions held at the believed values (not determined by the data), each with what the free fit did
    held: list[dict[str, Any]] = field(default_factory=list)

    @property
    def layout(self) -> Layout:
        return self.problem.layout

    def params(self, x: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Physical quantities at ``x`` (default the solution)."""
        return self.problem.unpack(self.x if x is None else x)

    def pTc(self, x: np.ndarray | None = None) -> np.ndarray:
        p = self.params(x)
        return Problem.matrix(p["Rc"], p["tc"])

    def bTo(self, x: np.ndarray | None = None) -> np.ndarray:
        p = self.params(x)
        return Problem.matrix(p["Ro"], p["to"])

    def sigma(self) -> np.ndarray:
        """Standard deviation of each global parameter (m, rad for rotations)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def residual_stats(self, x: np.ndarray) -> dict[str, float]:
        """RMS of the cable (mm), camera translation (mm) and rotation (deg) residuals at ``x``, unweighted."""
        P = self.problem
        r, kinds = P.residuals(x), P.row_kinds()
        cable = (r[kinds == 0] * P._l_sigma.ravel())[P._w.ravel() > 0]  # the readings that count (not slack)
        cam_t = (r[kinds == 1].reshape(-1, 3) * P._t_sigma[:, None]).ravel()
        cam_r = r[kinds == 2] * P._r_sigma
        return {
            "cable_rms_mm": float(np.sqrt(np.mean(cable**2)) * 1e3),
            "camera_translation_rms_mm": float(np.sqrt(np.mean(cam_t**2)) * 1e3),
            "camera_rotation_rms_deg": float(np.degrees(np.sqrt(np.mean(cam_r**2)))),
            "weighted_cost": float(0.5 * r @ r),
        }


def identify(
    logs: list[LogSamples],
    robot: RobotProfile,
    weights: Weights | None = None,
    *,
    offsets: bool = True,
    start_prior: str = "first",
    solver: str = "projected",
    max_nfev: int = 100,
    taut_above_n: float | None = None,
    hold_undetermined: bool = True,
) -> Identification:
    """Calibrate ``robot`` (the believed profile) from ``logs``; see the module docstring and docs/identify.md.

    ``start_prior``: which logs' start pose is known (``first``: the first log's,
    the robot's home; ``all``; ``none``). ``solver``: ``projected`` (the poses
    solved inside every evaluation, :class:`Projected`) or ``joint``
    (``least_squares`` over every unknown with the sparse Jacobian); both
    minimise the same cost.

    Where the logs report tensions, a cable reading whose tension is at or
    below ``taut_above_n`` (default: the robot's ``cables.tension_min_n``) in
    either winch reading around the sample is dropped (a slack cable's length
    says nothing about the geometry), and a taut cable's paid-out length is
    stretched by ``1 + τ/EA`` (``cables.axial_stiffness_n``) into the
    geometric one.

    ``hold_undetermined`` (projected solver): the directions of the global
    parameters that the data does not determine (prior-scaled singular value
    below :data:`DETERMINED_SINGULAR_VALUE`, the gauge aside) keep their
    believed values: the solve is repeated over the determined directions
    only, and :attr:`Identification.held` says what the free fit had changed
    along each of them.
    """
    weights = weights or Weights()
    believed_exits = np.array(robot.geometry.exit_points_m, dtype=float)
    for g in logs:
        shift = float(np.max(np.linalg.norm(np.array(g.config.robot.geometry.exit_points_m) - believed_exits, axis=1)))
        if shift > FOREIGN_MODEL_M:
            raise InputError(
                f"recorded with robot '{g.config.robot.name}', whose exit points lie up to "
                f"{shift * 1e3:.0f} mm from those of '{robot.name}': a log of another robot",
                file=g.path,
            )
    t_start = time.perf_counter()
    bTo = _common_tag_pose(logs)
    a = np.array(robot.geometry.exit_points_m, dtype=float)
    b = np.array(robot.geometry.anchor_points_m, dtype=float)
    pTc = se3.pose_to_matrix(robot.camera.hand_eye)
    lengths = np.concatenate([g.lengths for g in logs])
    if float(np.max(lengths.max(axis=0) - lengths.min(axis=0))) < MIN_LENGTH_SPAN_M:
        raise InputError(
            f"the platform stays at one pose (no cable length changes by {MIN_LENGTH_SPAN_M * 1e3:g} mm "
            "or more): one pose cannot calibrate the robot",
            file=logs[0].path if len(logs) == 1 else None,
            field=None if len(logs) == 1 else "LOG",
        )
    cTo = np.concatenate([g.cTo for g in logs])
    threshold = float(robot.cables.tension_min_n if taut_above_n is None else taut_above_n)
    stretch, taut = cable_states(logs, robot, threshold)
    tension_known = np.concatenate(
        [np.zeros(g.lengths.shape, bool) if g.tensions is None else ~np.isnan(g.tensions) for g in logs]
    )
    # a taut reading whose stretch its measured tension gives is the geometric length to tens of µm
    stretched = tension_known & (robot.cables.axial_stiffness_n is not None)
    length_sigma = np.where(stretched, weights.taut_length_m, weights.length_m)
    first = np.cumsum([0] + [g.n for g in logs[:-1]])
    known = [
        i
        for i, g in enumerate(logs)
        if g.bTp_start is not None and (start_prior == "all" or (start_prior == "first" and i == 0))
    ]
    # offsets from the known start (every cable's reading minus its believed length there)
    o = np.zeros(len(a))
    home = logs[known[0]].bTp_start if known else None
    if offsets and home is not None:
        d = a - home[:3, 3] - b @ home[:3, :3].T
        k0 = int(first[known[0]])
        o = logs[known[0]].lengths[0] - np.linalg.norm(d, axis=1) / stretch[k0]
    cam_pose = np.einsum("ij,kjl->kil", bTo, np.linalg.inv(cTo)) @ se3.inverse(pTc)
    poses, rms = forward_kinematics(lengths, a, b, o, cam_pose, stretch=stretch, weights=taut)
    for g, k0 in zip(logs, first):
        fit = float(np.sqrt(np.mean(rms[k0 : k0 + g.n] ** 2)))
        if not math.isfinite(fit) or fit > FOREIGN_LOG_RMS_M:
            raise InputError(
                f"the cable lengths do not fit the robot profile '{robot.name}' (RMS "
                f"{fit * 1e3:.0f} mm after fitting each pose): a log of another robot?",
                file=g.path,
            )
    hand_eyes = np.linalg.inv(poses) @ bTo[None] @ np.linalg.inv(cTo)  # one hand-eye per sample
    pTc_init = _mean_pose(hand_eyes)
    for g, k0 in zip(logs, first):
        spread = float(np.sqrt(np.mean(np.sum((hand_eyes[k0 : k0 + g.n, :3, 3] - pTc_init[:3, 3]) ** 2, axis=1))))
        if spread > FOREIGN_HAND_EYE_SPREAD_M:
            raise InputError(
                f"the camera's views do not fit the poses the cable lengths give (the hand-eye they "
                f"imply scatters by {spread * 1e3:.0f} mm RMS): a log of another robot?",
                file=g.path,
            )
    ref = poses.copy()
    start = np.array([first[i] for i in known], dtype=int)
    for i, k in zip(known, start):
        ref[k] = logs[i].bTp_start
    P = Problem(
        lengths=lengths,
        cTo=cTo,
        a_ref=a,
        b_ref=b,
        pTc_ref=pTc,
        bTo_ref=bTo,
        bTp_ref=ref,
        weights=weights,
        start=start,
        offsets=offsets,
        stretch=stretch,
        cable_weight=taut,
        length_sigma=length_sigma,
    )
    L = P.layout
    x0 = np.zeros(L.n)
    if offsets:
        x0[L.offset] = o
    x_before = x0.copy()
    for k in start:  # the fitted pose relative to the known start
        x0[L.pose(k)[:3]] = poses[k, :3, 3] - ref[k, :3, 3]
        x0[L.pose(k)[3:]] = log_so3(ref[k, :3, :3].T @ poses[k, :3, :3])
    x_before[L.n_global :] = x0[L.n_global :]
    x0[L.hand_eye.start : L.hand_eye.start + 3] = pTc_init[:3, 3] - pTc[:3, 3]
    x0[L.hand_eye.start + 3 : L.hand_eye.stop] = log_so3(pTc[:3, :3].T @ pTc_init[:3, :3])
    t_setup = time.perf_counter() - t_start
    if solver == "joint":  # every unknown at once: the sparse Jacobian, LSMR steps (slow on long logs)
        sol = _least_squares(P.residuals, x0, P.jacobian, "trf", max_nfev, tr_solver="lsmr")
        x = sol.x
    elif solver == "projected":
        red = Projected(P, x0[L.n_global :].reshape(-1, 6))
        # MINPACK's Levenberg–Marquardt (a QR of the dense projected Jacobian per iteration, single-threaded)
        sol = _least_squares(red.residuals, x0[: L.n_global], red.jacobian, "lm", max_nfev)
        x = red.full(sol.x)
    else:
        raise ValueError(f"unknown solver {solver!r}")
    D = P.prior_sigmas
    held: list[dict[str, Any]] = []
    free_move_mm = _point_moves(P, x, x_before)
    if solver == "projected" and hold_undetermined:
        x, held = _hold_undetermined(P, x, x_before, max_nfev)
    g = x[: L.n_global]
    S_all = Projected(P, x[L.n_global :].reshape(-1, 6)).information(g) * np.outer(D, D)
    cov = np.linalg.inv(S_all) * np.outer(D, D)
    sv, V, names, in_gauge = _data_directions(P, x)
    ev_all = np.linalg.eigvalsh(0.5 * (S_all + S_all.T))
    report: dict[str, Any] = {
        "nfev": int(sol.nfev),
        "njev": int(sol.njev or 0),
        "status": int(sol.status),
        "message": sol.message,
        "samples": int(P.N),
        "parameters": int(L.n),
        "residuals": int(P.n_rows),
        "setup_s": t_setup,
        "solve_s": time.perf_counter() - t_start - t_setup,
        "taut_above_n": threshold,
        "axial_stiffness_n": robot.cables.axial_stiffness_n,
        "tensions_known": bool(any(g.tensions is not None for g in logs)),
        "slack_samples": [int(v) for v in (taut == 0).sum(axis=0)],
        "largest_point_move_mm": _point_moves(P, x, x_before),
        "largest_point_move_free_mm": free_move_mm,
        "largest_stretch_mm": float(np.max((stretch - 1.0) * lengths * (taut > 0)) * 1e3),
    }
    return Identification(
        P, logs, x_before, x, cov, sv, V, float(math.sqrt(ev_all.max() / ev_all.min())), names, in_gauge, report, held
    )


def _least_squares(
    fun: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    jac: Callable[[np.ndarray], Any],
    method: str,
    max_nfev: int,
    **options: Any,
) -> Any:
    """scipy's ``least_squares`` with the scaling and tolerances every identification solve uses."""
    return least_squares(
        fun, x0, jac=jac, method=method, x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-10, max_nfev=max_nfev, **options
    )


def _data_directions(P: Problem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray]:
    """At ``x``: the singular values (descending) and directions of the data's information on the globals in
    prior-scaled coordinates, the gauge's names, and each direction's part in the gauge span."""
    L, D = P.layout, P.prior_sigmas
    g = x[: L.n_global]
    S_data = Projected(P, x[L.n_global :].reshape(-1, 6), start_prior=False).information(g, priors=False)
    S_data = S_data * np.outer(D, D)
    lam, V = np.linalg.eigh(0.5 * (S_data + S_data.T))
    order = np.argsort(lam)[::-1]
    sv, V = np.sqrt(np.clip(lam[order], 0.0, None)), V[:, order]
    names, G = gauge_directions(P, x)
    Q, _ = np.linalg.qr((G / D[None]).T)  # the gauge span, prior-scaled
    return sv, V, names, np.linalg.norm(Q.T @ V, axis=0)


def _hold_undetermined(
    P: Problem, x: np.ndarray, x_before: np.ndarray, max_nfev: int
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """The solution with the globals kept at their believed values along every direction the data does not
    determine (prior-scaled singular value below :data:`DETERMINED_SINGULAR_VALUE`, outside the gauge), and what
    the free solution ``x`` had changed along each of them; ``x`` itself when there is none."""
    L, D = P.layout, P.prior_sigmas
    sv, V, _, in_gauge = _data_directions(P, x)
    hold = (sv < DETERMINED_SINGULAR_VALUE) & (in_gauge < 0.5)
    if not hold.any():
        return x, []
    gb = x_before[: L.n_global]
    change = (x[: L.n_global] - gb) / D  # prior-scaled
    names = L.global_names()
    metres = np.array([not n.endswith((".rx", ".ry", ".rz")) for n in names])
    held = []
    for j in np.flatnonzero(hold):
        v = V[:, j]
        moved = D * v * float(v @ change)  # the free fit's change along this direction, per parameter
        order = np.argsort(-np.abs(v))[:4]
        top = int(np.argmax(np.abs(moved) * metres))  # the largest change in metres
        held.append(
            {
                "singular_value": float(sv[j]),
                "free_change_prior_sigma": float(v @ change),
                "largest_free_change": {"parameter": names[top], "value": float(moved[top])},
                "components": [{"parameter": names[i], "weight": float(v[i])} for i in order],
            }
        )
    Q = V[:, ~hold]  # the determined directions: the only ones the held solution changes
    red = Projected(P, x[L.n_global :].reshape(-1, 6))

    def globals_of(z: np.ndarray) -> np.ndarray:
        return gb + D * (Q @ z)

    sol = _least_squares(
        lambda z: red.residuals(globals_of(z)),
        Q.T @ change,
        lambda z: red.jacobian(globals_of(z)) @ (D[:, None] * Q),
        "lm",
        max_nfev,
    )
    return red.full(globals_of(sol.x)), held


def _point_moves(P: Problem, x: np.ndarray, x_before: np.ndarray) -> float:
    """The largest move (mm) of an exit or anchor point from ``x_before`` to ``x``."""
    L, m = P.layout, P.m
    d = (x - x_before)[: L.anchor.stop].reshape(2 * m, 3)
    return float(np.linalg.norm(d, axis=1).max() * 1e3)


def cable_states(logs: list[LogSamples], robot: RobotProfile, taut_above_n: float) -> tuple[np.ndarray, np.ndarray]:
    """Per sample and cable of ``logs`` (concatenated): the stretch ``1 + τ/EA`` of its reading (1 where the tension
    or the stiffness is unknown) and 1 where the reading counts, 0 where its cable was slack (its tension at or
    below ``taut_above_n`` in either winch reading around the sample)."""
    ea = robot.cables.axial_stiffness_n
    stretch, taut = [], []
    for g in logs:
        if g.tensions is None or g.tensions_low is None:
            stretch.append(np.ones(g.lengths.shape))
            taut.append(np.ones(g.lengths.shape))
            continue
        tau = np.where(np.isnan(g.tensions), 0.0, np.maximum(g.tensions, 0.0))
        stretch.append(1.0 + tau / ea if ea is not None else np.ones(g.lengths.shape))
        taut.append(np.where(g.tensions_low <= taut_above_n, 0.0, 1.0))  # NaN (unknown): counts
    return np.concatenate(stretch), np.concatenate(taut)


def _common_tag_pose(logs: list[LogSamples]) -> np.ndarray:
    """The tag's base pose the logs' tasks give (one tag, fixed: every log must agree)."""
    first = logs[0].config.task.tag_pose_base
    for g in logs[1:]:
        if max(abs(u - v) for u, v in zip(g.config.task.tag_pose_base, first)) > 1e-9:
            raise InputError(
                f"the tag pose {g.config.task.tag_pose_base} differs from the first log's {first}: "
                "the calibration needs one fixed tag",
                file=g.path,
            )
    return se3.pose_to_matrix(first)
