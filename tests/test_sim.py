"""Tests of the simulated robot (adapters/sim): plant kinematics, winch lag and limits, camera, noise, clock, truth.

Every expected value is computed here from first principles (scipy rotations
and matrix exponential, finite differences of cable lengths, the analytic
first-order step response, the pinhole model), never with cdprctl's helpers.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from cdprctl.adapter import create
from cdprctl.settings import config

NOISE_OFF = {"center_px": 0.0, "translation_rel": 0.0, "rotation_deg": 0.0}


# ------------------------------------------------------------------ helpers


def make_cfg(
    *,
    seed: int = 0,
    noise: dict | None = None,
    lag: bool = False,
    substeps: int = 1,
    realtime: bool = False,
    perturbation: str = "none",
):
    cfg = config.build(controller="classic", perturbation=perturbation, seed=seed, realtime=realtime)
    return cfg.with_adapter_settings(
        "sim", {"noise": dict(NOISE_OFF if noise is None else noise), "lag": lag, "substeps": substeps}
    )


def make(**kw):
    cfg = make_cfg(**kw)
    return cfg, create(cfg)


def pose_T(p) -> np.ndarray:
    """[x, y, z, rx, ry, rz (deg)] → 4×4 with R = Rx·Ry·Rz (intrinsic XYZ), via scipy."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", p[3:], degrees=True).as_matrix()
    T[:3, 3] = p[:3]
    return T


def hat(xi: np.ndarray) -> np.ndarray:
    """4×4 matrix of the body twist (v, ω)."""
    v, w = xi[:3], xi[3:]
    X = np.zeros((4, 4))
    X[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    X[:3, 3] = v
    return X


def geometry(cfg):
    return np.array(cfg.robot.geometry.exit_points_m, float), np.array(cfg.robot.geometry.anchor_points_m, float)


def lengths_direct(T: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """‖bRp b_i + btp − a_i‖ for every cable."""
    return np.linalg.norm(b @ T[:3, :3].T + T[:3, 3] - a, axis=1)


def jacobian_fd(T: np.ndarray, a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """dl/dξ for body twists ξ (bTp ← bTp·expm(ξ^)), by central differences of the lengths."""
    cols = []
    for j in range(6):
        e = np.zeros(6)
        e[j] = eps
        cols.append((lengths_direct(T @ expm(hat(e)), a, b) - lengths_direct(T @ expm(hat(-e)), a, b)) / (2 * eps))
    return np.array(cols).T


def tag_corners_px(cTo: np.ndarray, half: float, fx, fy, cx, cy) -> np.ndarray:
    corners = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]])
    pc = corners @ cTo[:3, :3].T + cTo[:3, 3]
    return np.column_stack([fx * pc[:, 0] / pc[:, 2] + cx, fy * pc[:, 1] / pc[:, 2] + cy])


# -------------------------------------------------------- plant kinematics


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_cable_velocities_of_a_twist_move_the_pose_by_its_exponential(seed):
    cfg, be = make(lag=False, substeps=1)
    plant = be.camera.sensor.plant
    a, b = geometry(cfg)
    T0 = plant.bTp.copy()
    np.testing.assert_allclose(T0, pose_T(cfg.task.initial_platform_pose), atol=1e-12)

    rng = np.random.default_rng(seed)
    xi = np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.3, 0.3, 3)])  # m/s, rad/s
    ldot = jacobian_fd(T0, a, b) @ xi
    assert np.abs(ldot).max() < cfg.robot.cables.max_speed_m_s  # no clipping involved

    be.winches.enable()
    sent = be.winches.command(ldot)
    np.testing.assert_array_equal(sent, ldot)
    dt = cfg.task.dt_s
    be.clock.wait_until(dt)

    assert plant.t == pytest.approx(dt, abs=1e-15)
    expected = T0 @ expm(hat(xi) * dt)
    assert np.abs(plant.bTp - expected).max() < 1e-9
    assert np.abs(be.truth().bTp - expected).max() < 1e-9
    # the pose stays a rigid transform
    R = plant.bTp[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(plant.bTp[3], [0, 0, 0, 1])


def test_zero_command_keeps_the_pose():
    cfg, be = make(lag=False)
    T0 = be.camera.sensor.plant.bTp.copy()
    be.winches.enable()
    be.winches.command(np.zeros(8))
    be.clock.wait_until(1.0)
    np.testing.assert_allclose(be.camera.sensor.plant.bTp, T0, atol=1e-15)


# --------------------------------------------------------------- winch lag


@pytest.mark.parametrize("substeps", [1, 10])
def test_winch_lag_follows_the_first_order_step_response(substeps):
    cfg, be = make(lag=True, substeps=substeps)
    tau = cfg.robot.cables.winch_lag_s
    assert tau > 0
    s0 = be.winches.read()
    np.testing.assert_array_equal(s0.velocities, np.zeros(8))  # from rest
    l0 = s0.lengths.copy()
    a, b = geometry(cfg)
    np.testing.assert_allclose(l0, lengths_direct(pose_T(cfg.task.initial_platform_pose), a, b), atol=1e-12)

    c = np.array([0.02, -0.015, 0.01, -0.005, 0.012, -0.02, 0.004, 0.0])
    be.winches.enable()
    be.winches.command(c)
    for t in (0.01, 0.05, 0.073, 0.2, 0.35):  # not all multiples of dt or of dt/substeps
        be.clock.wait_until(t)
        st = be.winches.read()
        assert st.t == pytest.approx(t, abs=1e-12)
        e = math.exp(-t / tau)
        np.testing.assert_allclose(st.velocities, c * (1.0 - e), rtol=0, atol=1e-12)
        np.testing.assert_allclose(st.lengths, l0 + c * (t - tau * (1.0 - e)), rtol=0, atol=1e-12)


def test_winch_lag_off_follows_the_command_at_once():
    cfg, be = make(lag=False)
    l0 = be.winches.read().lengths.copy()
    c = np.linspace(-0.02, 0.02, 8)
    be.winches.enable()
    be.winches.command(c)
    be.clock.wait_until(0.01)
    st = be.winches.read()
    np.testing.assert_allclose(st.velocities, c, atol=1e-15)
    np.testing.assert_allclose(st.lengths, l0 + c * 0.01, atol=1e-14)


def test_plant_clips_each_drive_at_its_speed_limit():
    cfg, be = make(lag=False)
    plant = be.camera.sensor.plant
    vmax = cfg.robot.cables.max_speed_m_s
    l0 = be.winches.read().lengths.copy()
    cmd = np.array([0.5, -0.5, 0.1, -0.05, 0.0, 3 * vmax, 0.02, -0.01])
    plant.cmd = cmd.copy()  # bypass the Winches base class and its uniform scaling
    dt = cfg.task.dt_s
    be.clock.wait_until(dt)
    st = be.winches.read()
    assert np.abs(st.velocities).max() <= vmax + 1e-15
    expected = np.array([vmax, -vmax, 0.1, -0.05, 0.0, vmax, 0.02, -0.01])  # a drive saturates by itself
    np.testing.assert_allclose(st.velocities, expected, atol=1e-15)
    np.testing.assert_allclose(st.lengths, l0 + expected * dt, atol=1e-14)


def test_plant_speed_limit_also_bounds_the_lagged_velocity():
    cfg, be = make(lag=True, substeps=5)
    plant = be.camera.sensor.plant
    vmax = cfg.robot.cables.max_speed_m_s
    tau = cfg.robot.cables.winch_lag_s
    cmd = np.zeros(8)
    cmd[0] = 10 * vmax
    plant.cmd = cmd
    t = 0.1
    be.clock.wait_until(t)
    v = be.winches.read().velocities
    assert v[0] == pytest.approx(vmax * (1 - math.exp(-t / tau)), abs=1e-12)
    np.testing.assert_allclose(v[1:], 0.0, atol=1e-15)


# ------------------------------------------------------------------ camera


def expected_cTo(cfg, bTp=None) -> np.ndarray:
    bTp = pose_T(cfg.task.initial_platform_pose) if bTp is None else bTp
    pTc = pose_T(cfg.robot.camera.hand_eye)
    bTo = pose_T(cfg.task.tag_pose_base)
    return np.linalg.inv(bTp @ pTc) @ bTo


def test_tag_behind_the_camera_is_not_measured_and_its_true_centre_is_the_pinhole_projection():
    """No detection, and the truth keeps a finite (mirrored) centre, so the run's metrics stay numbers."""
    cfg = make_cfg()
    cfg.task.tag_pose_base = [0.30, 0.25, 1.0, 0.0, 0.0, 0.0]  # above the platform: behind the camera
    be = create(cfg)
    cTo = expected_cTo(cfg)
    assert cTo[2, 3] < 0
    assert be.camera.measure() is None
    k = cfg.robot.camera.intrinsics
    X, Y, Z = cTo[:3, 3]
    c = be.truth().tag_center_px
    assert np.all(np.isfinite(c))
    np.testing.assert_allclose(c, [k.fx * X / Z + k.cx, k.fy * Y / Z + k.cy], rtol=1e-12)


def test_noise_free_measurement_is_the_true_tag_pose_and_its_projection():
    cfg, be = make()
    k = cfg.robot.camera.intrinsics
    m = be.camera.measure()
    assert m is not None
    cTo = expected_cTo(cfg)
    np.testing.assert_allclose(m.cTo, cTo, atol=1e-12)
    X, Y, Z = cTo[:3, 3]
    assert Z > 0
    np.testing.assert_allclose(m.center_xy, [X / Z, Y / Z], atol=1e-12)
    np.testing.assert_allclose(m.center_px, [k.fx * X / Z + k.cx, k.fy * Y / Z + k.cy], atol=1e-9)
    np.testing.assert_allclose(be.truth().tag_center_px, m.center_px, atol=1e-9)
    assert m.tag_id == cfg.robot.tag.id
    assert m.t == 0.0


def test_at_the_paper_goal_the_camera_sees_the_desired_tag_pose():
    # docs/acrobot.md: with the acrobot hand-eye the goal bpp* puts the camera at c*po* = [0, 0, 0.09, -180, 0, -180]
    cfg = make_cfg()
    be = create(cfg)
    plant = be.camera.sensor.plant
    plant.bTp = pose_T(cfg.task.goal_platform_pose)  # before any measurement of this plant
    m = be.camera.measure()
    assert m is not None
    np.testing.assert_allclose(m.cTo, pose_T([0, 0, 0.09, -180, 0, -180]), atol=1e-12)
    k = cfg.robot.camera.intrinsics
    np.testing.assert_allclose(m.center_px, [k.cx, k.cy], atol=1e-9)


def test_noise_free_measurement_after_motion_tracks_the_true_pose():
    cfg, be = make()
    be.winches.enable()
    be.winches.command(np.linspace(-0.01, 0.01, 8))
    be.clock.wait_until(0.3)
    m = be.camera.measure()
    assert m is not None and m.t == pytest.approx(0.3)
    np.testing.assert_allclose(m.cTo, expected_cTo(cfg, be.camera.sensor.plant.bTp), atol=1e-12)


@pytest.mark.parametrize("shift", [[5.0, 0.0, 0.0], [0.0, -5.0, 0.0], [0.0, 0.0, -1.0]])
def test_tag_out_of_the_image_gives_no_measurement(shift):
    cfg, be = make()
    plant = be.camera.sensor.plant
    T = plant.bTp.copy()
    T[:3, 3] += shift
    plant.bTp = T  # fresh plant: nothing cached yet
    assert be.camera.measure() is None


def test_tag_behind_the_camera_gives_no_measurement():
    cfg, be = make()
    plant = be.camera.sensor.plant
    # platform upside down at the same place: the camera looks up, the tag is behind it
    plant.bTp = plant.bTp @ pose_T([0, 0, 0, 180, 0, 0])
    cTo = expected_cTo(cfg, plant.bTp)
    assert cTo[2, 3] < 0
    assert be.camera.measure() is None


def _platform_pose_for(cfg, cTo: np.ndarray) -> np.ndarray:
    """The bTp at which the camera sees the tag at cTo: bTo·oTc·cTp."""
    return pose_T(cfg.task.tag_pose_base) @ np.linalg.inv(cTo) @ np.linalg.inv(pose_T(cfg.robot.camera.hand_eye))


@pytest.mark.parametrize("psi_deg", [0.0, 30.0])
@pytest.mark.parametrize("side", ["right", "left", "bottom", "top"])
@pytest.mark.parametrize("margin_px, visible", [(1.0, False), (-3.0, True)])
def test_a_corner_just_outside_the_image_gives_no_measurement(side, margin_px, visible, psi_deg):
    """The tag facing the camera at 9 cm (turned psi about its normal), shifted parallel to the image
    so that its outermost corner sits ``margin_px`` beyond (positive) or inside (negative) one image
    border while its centre stays well inside. With psi = 30° exactly one corner leaves the image."""
    cfg = make_cfg()
    k = cfg.robot.camera.intrinsics
    half = 0.5 * cfg.robot.tag.size_m
    Z = 0.09
    c0 = tag_corners_px(pose_T([0, 0, Z, 180.0, 0.0, psi_deg]), half, k.fx, k.fy, k.cx, k.cy)
    du = dv = 0.0  # pixel shift of the whole tag (exact: every corner is at depth Z)
    if side == "right":
        du = k.width_px - 1 + margin_px - c0[:, 0].max()
    elif side == "left":
        du = -margin_px - c0[:, 0].min()
    elif side == "bottom":
        dv = k.height_px - 1 + margin_px - c0[:, 1].max()
    else:
        dv = -margin_px - c0[:, 1].min()
    cTo = pose_T([du * Z / k.fx, dv * Z / k.fy, Z, 180.0, 0.0, psi_deg])
    corners = tag_corners_px(cTo, half, k.fx, k.fy, k.cx, k.cy)
    centre = [k.fx * cTo[0, 3] / Z + k.cx, k.fy * cTo[1, 3] / Z + k.cy]
    assert 50 < centre[0] < k.width_px - 50 and 50 < centre[1] < k.height_px - 50
    inside = (
        (corners[:, 0] >= 0)
        & (corners[:, 0] <= k.width_px - 1)
        & (corners[:, 1] >= 0)
        & (corners[:, 1] <= k.height_px - 1)
    )
    assert inside.sum() == (4 if visible else 3 if psi_deg else 2)

    be = create(cfg)
    be.camera.sensor.plant.bTp = _platform_pose_for(cfg, cTo)  # fresh plant: nothing cached yet
    m = be.camera.measure()
    if visible:
        assert m is not None
        np.testing.assert_allclose(m.cTo, cTo, atol=1e-12)
        np.testing.assert_allclose(m.center_px, centre, atol=1e-9)
    else:
        assert m is None


# ------------------------------------------------------------------- noise

SIGMAS = {"center_px": 0.5, "translation_rel": 0.01, "rotation_deg": 0.5}
N_NOISE = 2000


def _noisy_samples(seed: int, n: int = N_NOISE, sigmas=SIGMAS):
    cfg, be = make(noise=sigmas, seed=seed)
    ms = [be.camera.measure() for _ in range(n)]
    assert all(m is not None for m in ms)
    return cfg, be, ms


def test_measurement_noise_has_the_configured_sigmas_and_no_bias():
    cfg, be, ms = _noisy_samples(seed=11)
    k = cfg.robot.camera.intrinsics
    cTo = expected_cTo(cfg)
    X, Y, Z = cTo[:3, 3]
    px_true = np.array([k.fx * X / Z + k.cx, k.fy * Y / Z + k.cy])

    px = np.array([m.center_px for m in ms]) - px_true
    t = (np.array([m.cTo[:3, 3] for m in ms]) - cTo[:3, 3]) / Z  # relative to the depth
    rot = np.array(
        [(Rotation.from_matrix(m.cTo[:3, :3]) * Rotation.from_matrix(cTo[:3, :3]).inv()).as_rotvec() for m in ms]
    )
    sig_rot = math.radians(SIGMAS["rotation_deg"])

    for err, sigma in ((px, SIGMAS["center_px"]), (t, SIGMAS["translation_rel"]), (rot, sig_rot)):
        std = err.std(axis=0, ddof=1)
        np.testing.assert_allclose(std, sigma, rtol=0.10)
        # unbiased: the mean is within 4 standard errors of zero
        assert np.all(np.abs(err.mean(axis=0)) < 4 * sigma / math.sqrt(N_NOISE))

    # normalized centre consistent with the pixel centre; rotations stay rotations
    xy = np.array([m.center_xy for m in ms])
    np.testing.assert_allclose(xy, (np.array([m.center_px for m in ms]) - [k.cx, k.cy]) / [k.fx, k.fy], atol=1e-12)
    R = ms[0].cTo[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the truth is not noisy
    np.testing.assert_allclose(be.truth().tag_center_px, px_true, atol=1e-9)


def test_noise_is_reproducible_from_the_seed():
    def seq(seed):
        _, _, ms = _noisy_samples(seed, n=20)
        return np.array([np.concatenate([m.cTo.ravel(), m.center_px]) for m in ms])

    a, b, c = seq(5), seq(5), seq(6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert len({tuple(r) for r in a}) == len(a)  # a new draw every frame


def test_noise_off_measurements_are_identical():
    cfg, be = make()
    m1, m2 = be.camera.measure(), be.camera.measure()
    np.testing.assert_array_equal(m1.cTo, m2.cTo)
    np.testing.assert_array_equal(m1.center_px, m2.center_px)


# ------------------------------------------------------------------- clock


def test_sim_clock_advances_the_plant():
    cfg, be = make()
    assert be.clock.now() == 0.0
    w0 = time.perf_counter()
    be.clock.wait_until(0.35)
    assert be.camera.sensor.plant.t == pytest.approx(0.35, abs=1e-12)
    assert be.clock.now() == pytest.approx(0.35, abs=1e-12)
    be.clock.wait_until(2.0)
    assert be.clock.now() == pytest.approx(2.0, abs=1e-12)
    assert time.perf_counter() - w0 < 0.5  # not paced
    be.clock.wait_until(1.0)  # the past: nothing happens
    assert be.clock.now() == pytest.approx(2.0, abs=1e-12)


def test_sim_clock_realtime_paces_at_wall_time():
    w0 = time.perf_counter()
    cfg, be = make(realtime=True)
    be.clock.wait_until(0.1)
    elapsed = time.perf_counter() - w0
    assert be.camera.sensor.plant.t == pytest.approx(0.1, abs=1e-12)
    assert elapsed >= 0.1 - 1e-3
    assert elapsed < 1.0


# ------------------------------------------------------------------- truth


def test_truth_is_consistent_with_the_profile_geometry():
    cfg, be = make()
    a, b = geometry(cfg)
    pTc = pose_T(cfg.robot.camera.hand_eye)
    be.winches.enable()
    be.winches.command(np.array([0.01, -0.01, 0.005, 0.0, -0.004, 0.008, -0.002, 0.003]))
    for t in (0.0, 0.25):
        be.clock.wait_until(t)
        tr = be.truth()
        bTp = be.camera.sensor.plant.bTp
        np.testing.assert_array_equal(tr.bTp, bTp)
        np.testing.assert_allclose(tr.bTc, tr.bTp @ pTc, atol=1e-14)
        np.testing.assert_allclose(tr.bTo, pose_T(cfg.task.tag_pose_base), atol=1e-14)
        R, p = bTp[:3, :3], bTp[:3, 3]
        direct = np.array([np.linalg.norm(R @ b[i] + p - a[i]) for i in range(len(a))])
        np.testing.assert_allclose(tr.cable_lengths, direct, atol=1e-13)
    np.testing.assert_allclose(be.truth().bTp[:3, :3] @ be.truth().bTp[:3, :3].T, np.eye(3), atol=1e-12)
