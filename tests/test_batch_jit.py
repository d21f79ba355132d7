"""The compiled kernels of the batched engine (cdprctl.batch.jit, numba) against the numpy ones they stand for."""

from __future__ import annotations

import numpy as np
import pytest

from cdprctl import workspace
from cdprctl.batch import jit, kernels, simulate
from cdprctl.geometry import kinematics, se3
from cdprctl.settings import profiles
from cdprctl.settings.config import build
from cdprctl.workspace import convergence

pytest.importorskip("numba")

TOL = 1e-12
rng = np.random.default_rng(11)


def _poses(n: int, angle: float = 0.4) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = np.array([se3.rotation_from_theta_u(v) for v in rng.uniform(-angle, angle, (n, 3))])
    T[:, :3, 3] = rng.uniform(-0.3, 0.3, (n, 3))
    T[:, 2, 3] += 0.5
    return T


def test_move_is_the_exponential_map_product():
    T = _poses(30)
    tw = np.vstack([rng.normal(size=(28, 6)), np.zeros((1, 6)), [[0.1, 0.2, 0.3, 1e-10, 0, 0]]])
    assert np.allclose(jit.move(T, tw, 0.05), T @ kernels.exp_maps(tw, 0.05), rtol=0, atol=TOL)


def test_cable_rates_are_the_estimated_jacobian_times_the_twist():
    robot = profiles.load_robot("acrobot")
    a, b = np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m)
    n = 25
    a_hat, b_hat = a + rng.normal(size=(n, 8, 3)) * 0.01, b + rng.normal(size=(n, 8, 3)) * 0.01
    T, pTc = _poses(n), _poses(n, 0.2)
    Ad = se3.twist_transforms(pTc[:, :3, :3], pTc[:, :3, 3])
    v_c = rng.normal(size=(n, 6)) * 0.1
    v, twist = jit.cable_rates(a_hat, b_hat, T, Ad, v_c)
    ref_twist = (Ad @ v_c[:, :, None])[:, :, 0]
    A = kinematics.jacobians(a_hat, b_hat, T[:, :3, :3], T[:, :3, 3])
    assert np.allclose(twist, ref_twist, rtol=0, atol=TOL)
    assert np.allclose(v, (A @ ref_twist[:, :, None])[:, :, 0], rtol=0, atol=TOL)


def test_platform_twists_match_the_per_run_solve_and_fail_where_it_does():
    robot = profiles.load_robot("acrobot")
    a, b = np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m)
    T = _poses(20)
    v = rng.normal(size=(20, 8)) * 0.1
    tw, failed = jit.platform_twists(a, b, T, v)
    assert not failed.any()
    A = kinematics.jacobians(a, b, T[:, :3, :3], T[:, :3, 3])
    for i in range(20):
        assert np.allclose(tw[i], kinematics.platform_twist(A[i], v[i]), rtol=0, atol=1e-10)
    # every anchor at one point: A has rank 3, Cholesky fails (as dposv) and the twist is zero
    tw, failed = jit.platform_twists(a, np.zeros_like(b), T[:3], v[:3])
    assert failed.all() and not tw.any()


@pytest.mark.parametrize("name", ["classic", "tracking", "smooth"])
def test_the_engine_gives_the_same_runs_with_and_without_the_compiled_kernels(name, monkeypatch):
    base = build(controller=name)
    b = workspace.load_bounds("fig5c")
    p0 = np.array(base.task.initial_platform_pose)
    specs = [
        convergence.run_spec(b, p0 + np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-20, 20, 3)], 300 + j)
        for j in range(24)
    ]
    monkeypatch.setattr(jit, "ENABLED", True)  # the suite runs with CDPRCTL_NUMBA=0 (tests/conftest.py)
    fast = simulate(base, specs)
    monkeypatch.setattr(jit, "ENABLED", False)
    ref = simulate(base, specs)
    assert fast.status.tolist() == ref.status.tolist() and fast.iterations.tolist() == ref.iterations.tolist()
    assert fast.abort.tolist() == ref.abort.tolist()
    for key in ("final_error_norm", "image_deviation_px", "camera_deviation_m"):
        assert np.allclose(getattr(fast, key), getattr(ref, key), rtol=1e-9, atol=1e-12, equal_nan=True), key


def test_views_noise_and_features_match_the_numpy_kernels():
    from cdprctl.batch import sensor

    rng = np.random.default_rng(5)  # its own draws: some poses in view and some not, whatever ran before

    cfg = build(controller="classic")
    robot, task = cfg.robot, cfg.task
    k = robot.camera.intrinsics
    ts = sensor.TagSensor(
        se3.pose_to_matrix(robot.camera.hand_eye), se3.pose_to_matrix(task.tag_pose_base),
        (k.fx, k.fy, k.cx, k.cy, k.width_px, k.height_px), 0.5 * robot.tag.size_m, np.ones(8), [0],
    )  # fmt: skip
    start = se3.pose_to_matrix(task.initial_platform_pose)
    bTp = start @ np.array([se3.exp_map(w, 1.0) for w in rng.normal(size=(60, 6)) * 0.15])
    cTo, center, cam, seen = jit.views(bTp, ts.pTc, ts.bTo, ts._camera, ts.half_size)
    cTo1, center1, cam1 = ts.views(bTp)
    assert 0 < seen.sum() < 60 and seen.tolist() == ts.sees(cTo1).tolist()  # some in view, some not
    for got, ref in ((cTo, cTo1), (center, center1), (cam, cam1)):
        assert np.allclose(got, ref, rtol=0, atol=1e-9)  # centre in px: 1e-12 relative
    noise = rng.normal(size=(60, 8)) * np.array([0.01] * 3 + [0.01] * 3 + [0.5] * 2)
    assert np.allclose(jit.noisy(cTo, noise), sensor._noisy(cTo, noise), rtol=0, atol=TOL)
    cdTo = se3.pose_to_matrix(task.desired_tag_pose_camera)
    meas = np.vstack([cTo, cdTo[None], (cdTo @ se3.exp_map(np.array([0, 0, 0, 0, np.pi - 1e-5, 0]), 1.0))[None]])
    xy = rng.uniform(-0.3, 0.3, (len(meas), 2))
    s, L, near_pi = jit.servo_features(meas, cdTo, xy)
    s1, L1 = kernels.servo_features(meas, cdTo, xy)
    assert near_pi.tolist() == [False] * 61 + [True]  # θu near π: left to the numpy kernel
    assert np.allclose(s[:61], s1[:61], rtol=0, atol=TOL) and np.allclose(L[:61], L1[:61], rtol=0, atol=TOL)
