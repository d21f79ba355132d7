"""The controller's model of the robot: the profile's nominal values with the perturbation applied.

The controller only ever sees estimates (docs/conventions.md, perturbations): geometry ``â_i``,
``b̂_i``, hand-eye ``pT̂c`` and the initial platform pose ``bT̂p(0)``. A
perturbation profile says how they differ from the nominal values, which a
simulated robot uses as the truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .. import seeds
from ..geometry import se3
from ..settings.profiles import PerturbationProfile, PoseOffset, RobotProfile, TaskProfile


@dataclass(frozen=True)
class ControllerModel:
    """Estimated geometry, hand-eye and initial pose."""

    exit_points: np.ndarray
    anchor_points: np.ndarray
    pTc: np.ndarray
    bTp_initial: np.ndarray


def _unit(v: list[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / math.sqrt(float(a @ a))


def offset_pose(T: np.ndarray, offset: PoseOffset) -> np.ndarray:
    """Apply a pose offset in the frame T is expressed in: ``R̂ = R(u, θ)·R``, ``t̂ = t + δ·u``."""
    out = T.copy()
    out[:3, :3] = (
        se3.rotation_from_axis_angle(_unit(offset.rotation_axis), math.radians(offset.rotation_deg)) @ T[:3, :3]
    )
    out[:3, 3] = T[:3, 3] + offset.translation_m * _unit(offset.translation_axis)
    return out


def random_offsets(rng: np.random.Generator, n: int, distance: float) -> np.ndarray:
    """``n`` displacements of length ``distance`` in uniformly random directions."""
    d = rng.normal(size=(n, 3))
    return distance * d / np.linalg.norm(d, axis=1, keepdims=True)


def controller_model(
    robot: RobotProfile, task: TaskProfile, perturbation: PerturbationProfile, seed: int
) -> ControllerModel:
    """The estimates a controller starts from; geometry directions are drawn from ``seed``."""
    return controller_model_at(robot, task.initial_platform_pose, perturbation, seed)


def controller_model_at(
    robot: RobotProfile, initial_pose: Sequence[float], perturbation: PerturbationProfile, seed: int
) -> ControllerModel:
    """:func:`controller_model` of a task that starts at ``initial_pose`` ``[x, y, z, rx, ry, rz]`` (m, deg)."""
    rng = seeds.generator(seed, seeds.RunStream.MODEL_ERRORS)
    a = np.array(robot.geometry.exit_points_m, dtype=float)
    b = np.array(robot.geometry.anchor_points_m, dtype=float)
    g = perturbation.geometry
    a_hat = a + random_offsets(rng, len(a), g.exit_point_m)
    b_hat = b + random_offsets(rng, len(b), g.anchor_point_m)
    pTc_hat = offset_pose(se3.pose_to_matrix(robot.camera.hand_eye), perturbation.hand_eye)
    bTp0_hat = offset_pose(se3.pose_to_matrix(list(initial_pose)), perturbation.initial_pose)
    return ControllerModel(a_hat, b_hat, pTc_hat, bTp0_hat)
