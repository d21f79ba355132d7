"""Tests of the simulated camera's parts: the pinhole, the plant's pose history, the exposure of delayed frames.

Expected values come from the pinhole formula written out, scipy's matrix
exponential and independent runs of the plant, never from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm, logm
from test_sim import NOISE_OFF, hat, pose_T

from cdprctl.adapter import create
from cdprctl.settings import config
from cdprctl_adapters.sim.pinhole import Pinhole
from cdprctl_adapters.sim.plant import PoseHistory


def test_pinhole_projects_as_the_formula_and_mirrors_behind_the_camera():
    p = Pinhole(600.0, 610.0, 320.0, 240.0, 640, 480)
    assert p.project(0.01, -0.02, 0.5) == pytest.approx((600 * 0.02 + 320, 610 * -0.04 + 240))
    assert p.project(0.01, 0.0, -0.5) == pytest.approx((600 * -0.02 + 320, 240.0))
    u, v = p.project(0.01, -0.01, 0.0)
    assert u == math.inf and v == -math.inf


@pytest.mark.parametrize("u_corner, seen", [(639.0, True), (639.01, False)])
def test_pinhole_sees_the_square_only_with_every_corner_inside(u_corner, seen):
    p = Pinhole(600.0, 600.0, 320.0, 240.0, 640, 480)
    h, z = 0.02, 0.3
    x = (u_corner - 320.0) * z / 600.0 - h  # the right corners at u_corner
    rows = pose_T([x, 0.0, z, 0, 0, 0]).tolist()
    assert p.sees_square(rows, h) is seen
    assert p.sees_square(pose_T([0.0, 0.0, -z, 0, 0, 0]).tolist(), h) is False


def _twist(seed):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.3, 0.3, 3)])


def test_pose_history_before_the_first_step_is_the_pose_at_rest():
    T0 = pose_T([0.1, 0.2, 0.3, 10, 20, 30])
    hist = PoseHistory(T0, 0.5)
    assert hist.pose_at(-0.2) is T0 and hist.pose_at(0.0) is T0
    hist.record(0.0, T0, _twist(0), 0.05)
    assert hist.pose_at(-1.0) is T0


def test_pose_history_gives_step_starts_exactly_and_moves_along_a_step_by_its_twist():
    T, h = pose_T([0.1, 0.2, 0.3, 10, 20, 30]), 0.05
    hist = PoseHistory(T, 1.0)
    poses = []
    for k in range(6):
        xi = _twist(k)
        poses.append((k * h, T, xi))
        hist.record(k * h, T, xi, h)
        T = T @ expm(hat(xi) * h)
    for t0, T0, xi in poses:
        assert hist.pose_at(t0) is T0
        assert hist.pose_at(t0 + 1e-12) is T0  # within the time tolerance
        for frac in (0.25, 0.5, 0.999):
            np.testing.assert_allclose(hist.pose_at(t0 + frac * h), T0 @ expm(hat(xi) * frac * h), atol=1e-12)


def test_pose_history_forgets_what_can_no_longer_be_asked_for():
    h, span = 0.01, 0.1
    poses = [pose_T([0.001 * k, 0, 0.3, 0, 0, 0]) for k in range(1000)]  # a different pose per step
    hist = PoseHistory(poses[0], span)
    for k in range(1000):
        hist.record(k * h, poses[k], np.zeros(6), h)
    assert len(hist.steps) <= span / h + 2
    assert hist.pose_at(1000 * h - span) is poses[990]  # the oldest time still asked for: step 990's start
    with pytest.raises(ValueError, match="no longer holds"):
        hist.pose_at(1000 * h - span - 2 * h)


# ------------------------------------------------------------ camera latency


def sim_cfg(latency_s=0.0, noise=None, lag=True, substeps=1, render=False, seed=0):
    cfg = config.build(controller="classic", seed=seed)
    changes = {
        "noise": dict(NOISE_OFF if noise is None else noise),
        "lag": lag,
        "substeps": substeps,
        "latency_s": latency_s,
    }
    if render:
        changes["render"] = {"enabled": True, "noise": 0.0}
    return cfg.with_adapter_settings("sim", changes)


def drive(be, n, dt, times=None):
    """Measure, command a fixed pattern, advance; returns the measurements of each period."""
    out = []
    be.winches.enable()
    for k in range(n):
        out.append(be.camera.measure())
        be.winches.command(0.01 * np.sin(np.arange(8) + 0.3 * k))
        be.clock.wait_until((k + 1) * dt)
    return out


@pytest.mark.parametrize("substeps", [1, 4])
def test_a_latency_of_two_periods_delivers_the_frame_of_two_periods_before(substeps):
    cfg0, cfg1 = sim_cfg(substeps=substeps), sim_cfg(latency_s=0.1, substeps=substeps)
    dt = cfg0.task.dt_s
    assert dt == 0.05
    m0, m1 = drive(create(cfg0), 12, dt), drive(create(cfg1), 12, dt)
    for k in range(2, 12):
        np.testing.assert_array_equal(m1[k].cTo, m0[k - 2].cTo)
        np.testing.assert_array_equal(m1[k].center_px, m0[k - 2].center_px)
        assert m1[k].t == pytest.approx(k * dt - 0.1, abs=1e-12)
        assert m0[k - 2].t == pytest.approx((k - 2) * dt, abs=1e-12)
    # before the run the platform stood at its initial pose: the first frames show it, exposed before t = 0
    for k in (0, 1):
        np.testing.assert_array_equal(m1[k].cTo, m0[0].cTo)
        assert m1[k].t == pytest.approx(k * dt - 0.1, abs=1e-12)


def test_a_latency_between_plant_steps_shows_the_pose_moved_along_the_step():
    """0.07 s at Δt 0.05: the frame at t shows the pose at t − 0.07, from the step containing it."""
    cfg0, cfg1 = sim_cfg(lag=False), sim_cfg(latency_s=0.07, lag=False)
    dt = cfg0.task.dt_s
    be0 = create(cfg0)
    m1 = drive(create(cfg1), 10, dt)
    # the truth of the latency-0 plant, and its twist over each step from the difference of poses
    plant0 = be0.truth.__self__
    truth = [plant0.bTp]
    be0.winches.enable()
    for k in range(10):
        be0.winches.command(0.01 * np.sin(np.arange(8) + 0.3 * k))
        be0.clock.wait_until((k + 1) * dt)
        truth.append(plant0.bTp)
    pTc = pose_T(cfg0.robot.camera.hand_eye)
    bTo = pose_T(cfg0.task.tag_pose_base)
    for k in range(2, 10):
        te = k * dt - 0.07
        j = int(te // dt)
        step = np.real(logm(np.linalg.inv(truth[j]) @ truth[j + 1]))
        bTp = truth[j] @ expm(step * (te - j * dt) / dt)
        np.testing.assert_allclose(m1[k].cTo, np.linalg.inv(bTp @ pTc) @ bTo, atol=1e-9)
        assert m1[k].t == pytest.approx(te, abs=1e-12)


def test_latency_leaves_the_truth_and_the_noise_stream_alone():
    noise = {"center_px": 0.3, "translation_rel": 0.002, "rotation_deg": 0.1}
    be0, be1 = create(sim_cfg(noise=noise, seed=4)), create(sim_cfg(latency_s=0.1, noise=noise, seed=4))
    dt = 0.05
    m0, m1 = drive(be0, 6, dt), drive(be1, 6, dt)
    np.testing.assert_array_equal(be0.truth().bTp, be1.truth().bTp)

    # the same noise draws frame by frame: the pixel offsets from the noise-free frames are the same
    def centres(ms):
        return np.array([m.center_px for m in ms])

    c0 = centres(m0) - centres(drive(create(sim_cfg(seed=4)), 6, dt))
    c1 = centres(m1) - centres(drive(create(sim_cfg(latency_s=0.1, seed=4)), 6, dt))
    assert np.abs(c0).max() > 0.05  # the noise is there
    np.testing.assert_allclose(c1, c0, atol=1e-9)


def test_the_rendered_camera_delays_its_frames_too():
    cfg0, cfg1 = sim_cfg(render=True), sim_cfg(latency_s=0.1, render=True)
    m0, m1 = drive(create(cfg0), 5, 0.05), drive(create(cfg1), 5, 0.05)
    assert all(m is not None for m in m0 + m1)
    for k in range(2, 5):
        # the same pose rendered (without image noise): the same image, the same detection
        np.testing.assert_array_equal(m1[k].cTo, m0[k - 2].cTo)
        assert m1[k].t == pytest.approx(k * 0.05 - 0.1, abs=1e-12)
    assert not np.array_equal(m1[4].cTo, m0[4].cTo)


def test_latency_is_in_the_resolved_config_only_when_set(tmp_path):
    from cdprctl_adapters.sim.config import SimConfig

    assert "latency_s" not in config.build().to_yaml()  # the config.yaml of runs without latency is unchanged
    assert SimConfig().model_dump()["lag"] is True  # the other fields stay
    cfg = config.build()
    cfg = cfg.with_adapter_settings("sim", {"latency_s": 0.15})
    text = cfg.to_yaml()
    assert "latency_s: 0.15" in text
    (tmp_path / "config.yaml").write_text(text)
    again = config.load_run_config(tmp_path / "config.yaml")
    assert SimConfig.model_validate(again.robot.adapters["sim"]).latency_s == 0.15
    without = {k: v for k, v in cfg.robot.adapters["sim"].model_dump(mode="json").items() if k != "latency_s"}
    assert SimConfig.model_validate(without).latency_s == 0.0


def test_a_negative_latency_is_a_profile_error():
    from cdprctl.errors import ProfileError

    with pytest.raises(ProfileError) as ei:
        create(sim_cfg(latency_s=-0.05))
    assert ei.value.field == "adapters.sim.latency_s"


def test_a_second_sensor_with_a_longer_latency_shares_the_first_ones_history():
    be = create(sim_cfg())
    plant = be.winches.plant
    first = plant.keep_history(0.05)
    second = plant.keep_history(0.2)
    assert second is first and first.span == 0.2  # the first sensor still queries what is being recorded
    assert plant.keep_history(0.1) is first and first.span == 0.2
