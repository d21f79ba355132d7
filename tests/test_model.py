"""Tests of cdprctl.servo.model (the perturbed controller model) and cdprctl.runner.metrics (deviation from a segment).

Expected values come from scipy rotations and the paper's numbers (§VI-D,
docs/conventions.md), or are computed by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cdprctl.runner import metrics
from cdprctl.servo import model
from cdprctl.settings import config
from cdprctl.settings.profiles import PoseOffset


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def pose_T(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", p[3:], degrees=True).as_matrix()
    T[:3, 3] = p[:3]
    return T


def rotation_between(R_hat: np.ndarray, R: np.ndarray) -> tuple[float, np.ndarray]:
    """Angle (deg) and unit axis of the left offset R̂·Rᵀ."""
    rv = Rotation.from_matrix(R_hat @ R.T).as_rotvec()
    angle = np.linalg.norm(rv)
    return math.degrees(angle), rv / angle if angle > 0 else rv


# ------------------------------------------------------------ offset_pose


@pytest.mark.parametrize("seed", range(4))
def test_offset_pose_rotates_on_the_left_and_translates_along_the_unit_axis(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    T_before = T.copy()
    t_axis, r_axis = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)  # not normalized
    delta, theta = 0.13, 17.0
    off = PoseOffset(
        translation_m=delta, translation_axis=t_axis.tolist(), rotation_deg=theta, rotation_axis=r_axis.tolist()
    )
    out = model.offset_pose(T, off)

    R_left = Rotation.from_rotvec(unit(r_axis) * math.radians(theta)).as_matrix()
    np.testing.assert_allclose(out[:3, :3], R_left @ T[:3, :3], atol=1e-13)
    assert not np.allclose(out[:3, :3], T[:3, :3] @ R_left, atol=1e-3)  # the right-multiplied version differs
    np.testing.assert_allclose(out[:3, 3], T[:3, 3] + delta * unit(t_axis), atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(out[:3, 3] - T[:3, 3]), delta, rtol=1e-13)
    np.testing.assert_array_equal(out[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(T, T_before)  # the input is not modified


def test_offset_pose_normalizes_its_axes():
    T = pose_T([0.1, 0.2, 0.3, 10, -20, 30])
    a = model.offset_pose(
        T, PoseOffset(translation_m=0.2, translation_axis=[0, 5, 0], rotation_deg=30, rotation_axis=[0, 0, 0.1])
    )
    b = model.offset_pose(
        T, PoseOffset(translation_m=0.2, translation_axis=[0, 1, 0], rotation_deg=30, rotation_axis=[0, 0, 1])
    )
    np.testing.assert_allclose(a, b, atol=1e-15)
    np.testing.assert_allclose(a[:3, 3], [0.1, 0.4, 0.3], atol=1e-15)
    np.testing.assert_allclose(
        a[:3, :3], Rotation.from_euler("z", 30, degrees=True).as_matrix() @ T[:3, :3], atol=1e-14
    )


def test_zero_offset_is_the_identity():
    T = pose_T([0.1, 0.2, 0.3, 10, -20, 30])
    np.testing.assert_allclose(model.offset_pose(T, PoseOffset()), T, atol=1e-15)


# ------------------------------------------------------- controller model


def build(perturbation: str, seed: int = 0):
    cfg = config.build(controller="classic", perturbation=perturbation, seed=seed)
    return cfg, model.controller_model(cfg.robot, cfg.task, cfg.perturbation, seed)


def truths(cfg):
    a = np.array(cfg.robot.geometry.exit_points_m, float)
    b = np.array(cfg.robot.geometry.anchor_points_m, float)
    return a, b, pose_T(cfg.robot.camera.hand_eye), pose_T(cfg.task.initial_platform_pose)


def test_perturbation_none_gives_the_nominal_model():
    cfg, m = build("none", seed=4)
    a, b, pTc, bTp0 = truths(cfg)
    np.testing.assert_array_equal(m.exit_points, a)
    np.testing.assert_array_equal(m.anchor_points, b)
    np.testing.assert_allclose(m.pTc, pTc, atol=1e-15)
    np.testing.assert_allclose(m.bTp_initial, bTp0, atol=1e-15)


def test_v1_offsets_are_the_papers():
    cfg, m = build("V1", seed=3)
    a, b, pTc, bTp0 = truths(cfg)
    # initial pose: 0.19 m along [0.56, 0.64, 0.52] in F_b, 8.4° about [0.73, 0.67, -0.14]
    dt = m.bTp_initial[:3, 3] - bTp0[:3, 3]
    np.testing.assert_allclose(dt, 0.19 * unit([0.56, 0.64, 0.52]), atol=1e-14)
    angle, axis = rotation_between(m.bTp_initial[:3, :3], bTp0[:3, :3])
    assert angle == pytest.approx(8.4, abs=1e-9)
    np.testing.assert_allclose(axis, unit([0.73, 0.67, -0.14]), atol=1e-9)
    # hand-eye: 18° about [0.61, -0.51, -0.61] in F_p, no translation
    angle, axis = rotation_between(m.pTc[:3, :3], pTc[:3, :3])
    assert angle == pytest.approx(18.0, abs=1e-9)
    np.testing.assert_allclose(axis, unit([0.61, -0.51, -0.61]), atol=1e-9)
    np.testing.assert_allclose(m.pTc[:3, 3], pTc[:3, 3], atol=1e-15)
    # geometry untouched
    np.testing.assert_array_equal(m.exit_points, a)
    np.testing.assert_array_equal(m.anchor_points, b)


def test_v2_offsets_are_the_papers():
    cfg, m = build("V2", seed=3)
    a, b, pTc, bTp0 = truths(cfg)
    np.testing.assert_allclose(m.bTp_initial[:3, 3] - bTp0[:3, 3], 0.13 * unit([-0.57, -0.52, 0.63]), atol=1e-14)
    angle, axis = rotation_between(m.bTp_initial[:3, :3], bTp0[:3, :3])
    assert angle == pytest.approx(9.5, abs=1e-9)
    np.testing.assert_allclose(axis, unit([-0.52, 0.85, -0.04]), atol=1e-9)
    np.testing.assert_allclose(m.pTc[:3, 3] - pTc[:3, 3], [0.0, 0.05, 0.0], atol=1e-15)
    angle, axis = rotation_between(m.pTc[:3, :3], pTc[:3, :3])
    assert angle == pytest.approx(12.5, abs=1e-9)
    np.testing.assert_allclose(axis, unit([0.78, -0.51, -0.35]), atol=1e-9)

    da, db = m.exit_points - a, m.anchor_points - b
    np.testing.assert_allclose(np.linalg.norm(da, axis=1), 0.005, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(db, axis=1), 0.005, rtol=1e-12)
    dirs = np.vstack([da, db]) / 0.005
    cos = dirs @ dirs.T
    off_diag = cos[~np.eye(len(dirs), dtype=bool)]
    assert off_diag.max() < 0.999  # every point has its own direction


def test_v2_geometry_directions_follow_the_seed():
    _, m1 = build("V2", seed=7)
    _, m2 = build("V2", seed=7)
    _, m3 = build("V2", seed=8)
    np.testing.assert_array_equal(m1.exit_points, m2.exit_points)
    np.testing.assert_array_equal(m1.anchor_points, m2.anchor_points)
    assert not np.allclose(m1.exit_points, m3.exit_points, atol=1e-4)
    assert not np.allclose(m1.anchor_points, m3.anchor_points, atol=1e-4)
    # the pose offsets are deterministic: independent of the seed
    np.testing.assert_allclose(m1.pTc, m3.pTc, atol=1e-15)
    np.testing.assert_allclose(m1.bTp_initial, m3.bTp_initial, atol=1e-15)


def test_v2_geometry_directions_are_uniform_over_seeds():
    cfg = config.build(controller="classic", perturbation="V2", seed=0)
    a, b, _, _ = truths(cfg)
    dirs = []
    for seed in range(400):
        m = model.controller_model(cfg.robot, cfg.task, cfg.perturbation, seed)
        dirs.append((m.exit_points - a) / 0.005)
        dirs.append((m.anchor_points - b) / 0.005)
    d = np.vstack(dirs)  # 6400 unit vectors
    n = len(d)
    # uniform on the sphere: mean 0 (each component has variance 1/3), second moment I/3
    assert np.linalg.norm(d.mean(axis=0)) < 5 * math.sqrt(1 / 3 / n) * math.sqrt(3)
    np.testing.assert_allclose(d.T @ d / n, np.eye(3) / 3, atol=0.03)
    # the z component of a uniform direction is uniform on [-1, 1]
    hist, _ = np.histogram(d[:, 2], bins=4, range=(-1, 1))
    np.testing.assert_allclose(hist / n, 0.25, atol=0.03)


# ----------------------------------------------------------------- metrics


@pytest.mark.parametrize(
    "point, expected",
    [
        ((6.0, 3.0), math.sqrt(13.0)),  # beyond p1: distance to p1
        ((-3.0, -4.0), 5.0),  # beyond p0: distance to p0
        ((2.0, 0.0), 0.0),  # on the segment
        ((0.0, 0.0), 0.0),  # an end point
        ((1.0, 2.0), 2.0),  # perpendicular to the interior
        ((3.0, -0.5), 0.5),
    ],
)
def test_distance_to_segment_2d(point, expected):
    d = metrics.distance_to_segment(np.array([point]), np.array([0.0, 0.0]), np.array([4.0, 0.0]))
    assert d.shape == (1,)
    assert d[0] == pytest.approx(expected, abs=1e-15)


def test_distance_to_segment_3d_and_many_points():
    pts = np.array([[1.0, 0.0, 0.0], [2.0, 2.0, 2.0], [-1.0, -1.0, -1.0], [0.5, 0.5, 0.5]])
    d = metrics.distance_to_segment(pts, np.zeros(3), np.ones(3))
    # (1,0,0) projects to (1/3,1/3,1/3); (2,2,2) beyond p1 → √3; (−1,−1,−1) beyond p0 → √3; on the segment → 0
    np.testing.assert_allclose(d, [math.sqrt(2 / 3), math.sqrt(3), math.sqrt(3), 0.0], atol=1e-15)


def test_distance_to_segment_does_not_depend_on_the_direction():
    pts = np.random.default_rng(0).normal(size=(50, 3))
    p0, p1 = np.array([0.1, -0.2, 0.3]), np.array([1.0, 0.5, -0.7])
    np.testing.assert_allclose(
        metrics.distance_to_segment(pts, p0, p1), metrics.distance_to_segment(pts, p1, p0), atol=1e-15
    )


def test_distance_to_a_degenerate_segment_is_the_distance_to_the_point():
    d = metrics.distance_to_segment(np.array([[4.0, 5.0], [1.0, 1.0]]), np.array([1.0, 1.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(d, [5.0, 0.0], atol=1e-15)


def test_distance_to_segment_of_a_single_point_vector():
    d = metrics.distance_to_segment(np.array([1.0, 2.0]), np.array([0.0, 0.0]), np.array([4.0, 0.0]))
    np.testing.assert_allclose(d, [2.0])


def test_deviation_max_and_mean():
    pts = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, -3.0], [4.0, 0.0], [5.0, 0.0]])
    # distances to [(0,0), (4,0)]: 0, 1, 3, 0, 1 (beyond the goal)
    dev = metrics.deviation(pts, np.array([0.0, 0.0]), np.array([4.0, 0.0]))
    assert dev == {"max": pytest.approx(3.0), "mean": pytest.approx(1.0)}
    assert isinstance(dev["max"], float) and isinstance(dev["mean"], float)


def test_run_metrics_measures_from_the_first_point_to_the_goal():
    px = np.array([[100.0, 100.0], [150.0, 110.0], [200.0, 100.0]])  # start (100,100), goal (200,100)
    cam = np.array([[0.0, 0.0, 1.0], [0.1, 0.02, 0.9], [0.2, 0.0, 0.8]])
    doc = metrics.run_metrics(
        status="converged",
        stop_reason="threshold",
        controller="classic",
        perturbation="V1",
        seed=3,
        adapter="sim",
        iterations=3,
        duration_s=0.15,
        final_error_norm=1e-3,
        tag_center_px=px,
        desired_center_px=np.array([200.0, 100.0]),
        camera_position=cam,
        goal_camera_position=np.array([0.2, 0.0, 0.8]),
        metric_source="truth",
    )
    for key in (
        "status",
        "stop_reason",
        "controller",
        "perturbation",
        "seed",
        "adapter",
        "iterations",
        "duration_s",
        "final_error_norm",
        "image_deviation_px",
        "camera_deviation_m",
        "metric_source",
    ):
        assert key in doc
    assert doc["image_deviation_px"]["max"] == pytest.approx(10.0)
    assert doc["image_deviation_px"]["mean"] == pytest.approx(10.0 / 3)
    # (0.1, 0.02, 0.9) vs the segment (0,0,1)→(0.2,0,0.8): the line's closest point is (0.1,0,0.9), distance 0.02
    assert doc["camera_deviation_m"]["max"] == pytest.approx(0.02)
    assert doc["camera_deviation_m"]["mean"] == pytest.approx(0.02 / 3)
