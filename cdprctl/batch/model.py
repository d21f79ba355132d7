"""The controller's model of the robot for N runs: :func:`cdprctl.servo.model.controller_model_at`, batched.

Each run draws its geometry errors' directions from its own seed's
:attr:`~cdprctl.seeds.RunStream.MODEL_ERRORS` stream (the same draws as the
per-run model, by one generator set to each run's stream in turn); the rest — the perturbed hand-eye and
initial pose estimate, the true initial poses — is computed for all runs at
once with the per-run formulas.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import seeds
from ..geometry import se3
from ..settings.profiles import PerturbationProfile, PoseOffset, RobotProfile
from . import kernels


def poses_to_matrices(poses: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.pose_to_matrix` of N poses ``[x, y, z, rx, ry, rz]`` (m, deg; N×6): N×4×4."""
    poses = np.asarray(poses, dtype=float)
    n = len(poses)
    rx, ry, rz = (np.radians(poses[:, 3 + i]) for i in range(3))
    Rs = []
    for axis, ang in enumerate((rx, ry, rz)):  # Rx, Ry, Rz as in se3.rotation_xyz
        c, s = np.cos(ang), np.sin(ang)
        R = np.zeros((n, 3, 3))
        i, j = [k for k in range(3) if k != axis]
        R[:, axis, axis] = 1.0
        R[:, i, i], R[:, j, j] = c, c
        sign = -1.0 if axis != 1 else 1.0  # Ry has +sin above the diagonal
        R[:, i, j], R[:, j, i] = sign * s, -sign * s
        Rs.append(R)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rs[0] @ Rs[1] @ Rs[2]
    T[:, :3, 3] = poses[:, :3]
    T[:, 3, 3] = 1.0
    return T


def _units(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (N×3) scaled to unit length (``cdprctl.servo.model._unit``)."""
    return v / np.sqrt((v * v).sum(axis=1))[:, None]


def offset_poses(T: np.ndarray, offsets: Sequence[PoseOffset]) -> np.ndarray:
    """:func:`cdprctl.servo.model.offset_pose` of N transforms (N×4×4, or one 4×4 for all) and N offsets."""
    n = len(offsets)
    t_axes = _units(np.array([o.translation_axis for o in offsets], dtype=float))
    r_axes = _units(np.array([o.rotation_axis for o in offsets], dtype=float))
    angles = np.radians(np.array([o.rotation_deg for o in offsets], dtype=float))
    shift = np.array([o.translation_m for o in offsets], dtype=float)
    # se3.rotation_from_axis_angle normalises its (already unit) axis once more
    tu = r_axes * (angles / np.sqrt((r_axes * r_axes).sum(axis=1)))[:, None]
    R = kernels.rotations_from_theta_u(tu)
    out = np.array(np.broadcast_to(T, (n, 4, 4)))
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] + shift[:, None] * t_axes
    return out


def controller_models(
    robot: RobotProfile, poses: np.ndarray, perturbations: Sequence[PerturbationProfile], run_seeds: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The controller models of N runs starting at ``poses`` (N×6): ``(â N×m×3, b̂ N×m×3, pT̂c N×4×4, bT̂p(0) N×4×4)``.

    Run ``i`` is :func:`cdprctl.servo.model.controller_model_at` ``(robot, poses[i], perturbations[i],
    run_seeds[i])`` to rounding.
    """
    a = np.array(robot.geometry.exit_points_m, dtype=float)
    b = np.array(robot.geometry.anchor_points_m, dtype=float)
    m = len(a)
    # random_offsets twice from one generator: the same draws as one call for both (a stream drawn in pieces);
    # one generator takes each run's stream state in turn (seeds.pcg64_states: the runs' own generators' draws)
    gen = np.random.Generator(np.random.PCG64())
    d = np.empty((len(run_seeds), 2 * m, 3))
    for i, state in enumerate(seeds.pcg64_states(run_seeds, seeds.RunStream.MODEL_ERRORS)):
        gen.bit_generator.state = state
        d[i] = gen.normal(size=(2 * m, 3))
    dist = np.array([[p.geometry.exit_point_m, p.geometry.anchor_point_m] for p in perturbations], dtype=float)
    dist = np.repeat(dist, m, axis=1)[:, :, None]
    offsets = dist * d / np.sqrt((d * d).sum(axis=2))[:, :, None]
    pTc = offset_poses(se3.pose_to_matrix(robot.camera.hand_eye), [p.hand_eye for p in perturbations])
    bTp0 = offset_poses(poses_to_matrices(poses), [p.initial_pose for p in perturbations])
    return a + offsets[:, :m], b + offsets[:, m:], pTc, bTp0
