"""Tests of cdprctl.servo.controllers and cdprctl.servo.estimation: gains, the planned reference,
and the closed loop on an ideal model (true L, twist applied exactly)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from truth import hat as _hat

from cdprctl.geometry import kinematics, se3
from cdprctl.servo import controllers, features, plans
from cdprctl.servo.estimation import Integrate

CD_T_O = se3.pose_to_matrix([0, 0, 0.09, -180, 0, -180])
S_FIN = features.final_features(np.array([0.0, 0.0]))


# --------------------------------------------------------------------------- gains
def test_adaptive_gain_paper_values():
    g = controllers.AdaptiveGain(2.0, 0.4, 30.0)
    assert g(0.0) == pytest.approx(2.0, abs=1e-15)
    assert g(1e3) == pytest.approx(0.4, abs=1e-12)
    assert g(10.0) == pytest.approx(0.4, abs=1e-12)
    h = 1e-6
    slope = (g(h) - g(-h)) / (2 * h)
    assert slope == pytest.approx(-30.0, rel=1e-6)
    xs = np.linspace(0, 1, 50)
    vals = [g(x) for x in xs]
    assert all(v1 > v2 for v1, v2 in zip(vals, vals[1:]))
    assert all(0.4 < v <= 2.0 for v in vals)


def test_adaptive_gain_is_exponential():
    # λ − λ∞ is an exponential: its log is affine in x
    g = controllers.AdaptiveGain(2.0, 0.4, 30.0)
    xs = np.linspace(0, 0.5, 11)
    logs = np.log([g(x) - 0.4 for x in xs])
    np.testing.assert_allclose(np.diff(logs), np.diff(logs)[0], rtol=1e-9)
    assert logs[0] == pytest.approx(math.log(1.6))


def test_adaptive_gain_degenerate_constant():
    g = controllers.AdaptiveGain(1.0, 1.0, 30.0)
    assert g(0.0) == 1.0 and g(5.0) == 1.0


def test_constant_gain():
    g = controllers.ConstantGain(2.0)
    assert g(0.0) == 2.0 and g(123.0) == 2.0


# --------------------------------------------------------------------------- planned reference
def _traj(seed=0, t_full=4.0):
    rng = np.random.default_rng(seed)
    s_init = rng.normal(size=6)
    s_fin = rng.normal(size=6)
    return controllers.LinearFeatureTrajectory(s_init, s_fin, t_full), s_init, s_fin


def test_trajectory_endpoints_and_direction():
    tr, s_init, s_fin = _traj()
    s0, _ = tr.at(0.0)
    np.testing.assert_allclose(s0, s_init, atol=1e-15)
    s1, v1 = tr.at(4.0)
    np.testing.assert_allclose(s1, s_fin, atol=1e-14)
    np.testing.assert_array_equal(v1, np.zeros(6))
    s_after, v_after = tr.at(10.0)
    np.testing.assert_allclose(s_after, s_fin, atol=1e-14)
    np.testing.assert_array_equal(v_after, np.zeros(6))
    # the sign trap: distance to s_fin decreases monotonically
    d = [np.linalg.norm(tr.at(t)[0] - s_fin) for t in np.linspace(0, 4, 41)]
    assert all(a > b for a, b in zip(d, d[1:]))
    s_half, _ = tr.at(2.0)
    np.testing.assert_allclose(s_half, 0.5 * (s_init + s_fin), atol=1e-14)


def test_trajectory_velocity_and_straight_line():
    tr, s_init, s_fin = _traj(1, t_full=2.5)
    c = (s_fin - s_init) / 2.5
    for t in np.linspace(0, 2.49, 30):
        s, sd = tr.at(t)
        np.testing.assert_allclose(sd, c, atol=1e-14)
        # on the segment: s = s_init + α (s_fin − s_init), α = t / t_full ∈ [0, 1]
        alpha = np.dot(s - s_init, s_fin - s_init) / np.dot(s_fin - s_init, s_fin - s_init)
        assert -1e-12 <= alpha <= 1 + 1e-12
        np.testing.assert_allclose(s, s_init + alpha * (s_fin - s_init), atol=1e-13)
        assert alpha == pytest.approx(t / 2.5, abs=1e-12)
        # and ṡ* is the derivative of s*
        h = 1e-4
        if t > h:
            np.testing.assert_allclose((tr.at(t + h)[0] - tr.at(t - h)[0]) / (2 * h), sd, atol=1e-8)


def test_trajectory_time_eq22():
    s_init = np.array([0.1, -0.2, 0.3, 0.05, -0.04, 0.5])
    s_fin = np.array([0.0, 0.0, 0.0, 0.01, 0.0, 0.0])
    v = np.array([0.05, 0.05, 0.05, 0.01, 0.01, 0.1])
    # component times: 2, 4, 6, 4, 4, 5  → 6
    assert controllers.trajectory_time(s_init, s_fin, v) == pytest.approx(6.0)


def test_tracking_from_average_velocity_uses_eq22():
    s_init = np.array([0.1, -0.2, 0.3, 0.05, -0.04, 0.5])
    v = np.array([0.05, 0.05, 0.05, 0.01, 0.01, 0.1])
    ctrl = controllers.tracking(S_FIN, 2.0, average_velocity=v)
    ctrl.start(s_init)
    assert ctrl.t_full == pytest.approx(6.0)


def test_tracking_requires_duration():
    with pytest.raises(ValueError):
        controllers.tracking(S_FIN, 2.0)


# --------------------------------------------------------------------------- closed loop (ideal model)
def _state_features(cTo: np.ndarray):
    cto = cTo[:3, 3]
    x, y, Z = cto[0] / cto[2], cto[1] / cto[2], cto[2]
    s, cdRc, tu = features.compute_features(cTo, CD_T_O, np.array([x, y]))
    return s, features.interaction_matrix(cdRc, tu, x, y, Z)


def _initial_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    while True:
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        cdTc = np.eye(4)
        cdTc[:3, :3] = Rotation.from_rotvec(u * math.radians(rng.uniform(10, 30))).as_matrix()
        d = rng.normal(size=3)
        cdTc[:3, 3] = d / np.linalg.norm(d) * rng.uniform(0.05, 0.15)
        cTo = np.linalg.inv(cdTc) @ CD_T_O
        s, _ = _state_features(cTo)
        e = s - S_FIN
        # every component clearly non-zero so the ratio test is meaningful, tag well in front
        if cTo[2, 3] > 0.08 and np.min(np.abs(e)) > 0.02 * np.max(np.abs(e)):
            return cTo


def _simulate(ctrl, cTo, t_end, dt=0.01, substeps=2, threshold=None):
    """Controller evaluated every dt/substeps on the true features with the true L;
    the camera moves exactly with the commanded twist (exp map): cTo ← exp(−ξ h) cTo."""
    h = dt / substeps
    s, _ = _state_features(cTo)
    ctrl.start(s)
    t = 0.0
    hist = []
    conv_t = None
    n = int(round(t_end / h))
    for _ in range(n):
        s, L = _state_features(cTo)
        out = ctrl.step(t, s, L)
        hist.append((t, s.copy(), out.error.copy(), out.gain))
        if threshold is not None and conv_t is None and ctrl.converged(t, s, threshold):
            conv_t = t
        cTo = se3.inverse(se3.exp_map(out.camera_velocity, h)) @ cTo
        t += h
    s, _ = _state_features(cTo)
    return hist, s, cTo, conv_t


@pytest.mark.parametrize("seed", [1, 2])
def test_classic_closed_loop_decoupled_exponential_decay(seed):
    cTo = _initial_pose(seed)
    gain = controllers.AdaptiveGain(2.0, 0.4, 30.0)
    ctrl = controllers.classic(S_FIN, gain)
    hist, s_end, _, conv_t = _simulate(ctrl, cTo, t_end=12.0, dt=0.01, substeps=1, threshold=1e-3)
    e0 = hist[0][2]
    norms = [np.linalg.norm(e) for _, _, e, _ in hist]
    assert all(b < a for a, b in zip(norms, norms[1:])), "error norm must decrease monotonically"
    # ė = −λ e  ⇒  e(t) = r(t) e0: the same ratio on every component
    for _t, _, e, _ in hist[::50]:
        r = np.linalg.norm(e) / np.linalg.norm(e0)
        np.testing.assert_allclose(e, r * e0, atol=2e-3 * np.linalg.norm(e0) + 1e-9)
        ratios = e / e0
        assert np.ptp(ratios) < 0.01 * max(r, 1e-3) + 1e-3
    # the ratio follows the scalar ODE ṙ = −λ(r‖e0‖) r (integrated independently, RK4)
    r, t_prev, n0 = 1.0, 0.0, np.linalg.norm(e0)
    f = lambda rr: -gain(rr * n0) * rr  # noqa: E731
    for t, _, _e, _ in hist[1:301]:
        hh = t - t_prev
        k1 = f(r)
        k2 = f(r + hh / 2 * k1)
        k3 = f(r + hh / 2 * k2)
        k4 = f(r + hh * k3)  # noqa: E702
        r += hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t_prev = t
    assert np.linalg.norm(hist[300][2]) / n0 == pytest.approx(r, rel=0.02)
    assert conv_t is not None, f"did not converge, final error {np.linalg.norm(s_end - S_FIN)}"
    assert np.linalg.norm(s_end - S_FIN) < 1e-3


def test_tracking_closed_loop_follows_the_plan():
    cTo = _initial_pose(3)
    ctrl = controllers.tracking(S_FIN, 2.0, t_full=3.0)
    hist, s_end, _, conv_t = _simulate(ctrl, cTo, t_end=6.0, dt=0.01, substeps=1, threshold=1e-3)
    e_full = np.linalg.norm(hist[0][1] - S_FIN)
    max_err = max(np.linalg.norm(e) for _, _, e, _ in hist)
    assert max_err < 0.01 * e_full, (max_err, e_full)
    assert all(g == 2.0 for *_, g in hist)
    np.testing.assert_allclose(s_end, S_FIN, atol=1e-4)
    # converged() only after t_full, even when s is (numerically) at the goal
    assert conv_t is not None and conv_t >= 3.0
    assert not ctrl.converged(2.999, S_FIN.copy(), 1e-3)
    assert not ctrl.converged(0.0, S_FIN.copy(), 1e-3)
    assert ctrl.converged(3.0, S_FIN.copy(), 1e-3)
    # the features follow the straight segment from s_init to s_fin
    for t, s, _, _ in hist[::20]:
        s_plan, _ = ctrl.reference(t)
        np.testing.assert_allclose(s, s_plan, atol=0.01 * e_full)


def test_classic_converged_ignores_time():
    ctrl = controllers.classic(S_FIN, controllers.AdaptiveGain(2.0, 0.4, 30.0))
    ctrl.start(S_FIN + 0.1)
    assert ctrl.t_full == 0.0
    assert ctrl.converged(0.0, S_FIN + 1e-5, 1e-3)
    assert not ctrl.converged(100.0, S_FIN + 0.01, 1e-3)


def test_step_law_classic_and_tracking():
    rng = np.random.default_rng(5)
    L = rng.normal(size=(6, 6)) + 3 * np.eye(6)
    s = rng.normal(size=6)
    ctrl = controllers.classic(S_FIN, controllers.AdaptiveGain(2.0, 0.4, 30.0))
    out = ctrl.step(0.0, s, L)
    e = s - S_FIN
    np.testing.assert_allclose(out.error, e)
    np.testing.assert_allclose(L @ out.camera_velocity, -out.gain * e, atol=1e-12)
    assert out.gain == pytest.approx(controllers.AdaptiveGain(2.0, 0.4, 30.0)(np.linalg.norm(e)))
    tr = controllers.tracking(S_FIN, 2.0, t_full=4.0)
    s0 = s + 0.1
    tr.start(s0)
    for t in (0.0, 1.0, 3.999, 4.0, 5.0):  # on the plan, and after it (s* = s*_fin, ṡ* = 0)
        f = min(t, 4.0) / 4.0
        s_star = s0 + f * (S_FIN - s0)  # the straight line of Algorithm 1, written here
        sd = (S_FIN - s0) / 4.0 if t < 4.0 else np.zeros(6)
        out = tr.step(t, s, L)
        np.testing.assert_allclose(out.s_star, s_star, atol=1e-14)
        np.testing.assert_allclose(out.error, s - s_star, atol=1e-14)
        assert out.gain == 2.0
        np.testing.assert_allclose(L @ out.camera_velocity, -2.0 * (s - s_star) + sd, atol=1e-12)


def test_velocity_inf_gain_norm():
    rng = np.random.default_rng(6)
    L = rng.normal(size=(6, 6)) + 3 * np.eye(6)
    s = S_FIN + rng.normal(size=6) * 0.02
    g = controllers.AdaptiveGain(2.0, 0.4, 30.0, norm="velocity_inf")
    ctrl = controllers.classic(S_FIN, g)
    out = ctrl.step(0.0, s, L)
    x = np.max(np.abs(np.linalg.solve(L, s - S_FIN)))
    assert x != pytest.approx(np.linalg.norm(s - S_FIN))
    assert out.gain == pytest.approx(controllers.AdaptiveGain(2.0, 0.4, 30.0)(x), rel=1e-12)
    np.testing.assert_allclose(L @ out.camera_velocity, -out.gain * (s - S_FIN), atol=1e-12)


# --------------------------------------------------------------------------- cable velocities
def test_cable_velocities_match_finite_differences_of_lengths():
    """l̇ = Â Â_d v_c: the cable length rate when the camera moves with body twist v_c."""
    rng = np.random.default_rng(8)
    a = np.array([[sx * 0.5, sy * 0.5, 1.165] for sx in (-1, 1) for sy in (-1, 1) for _ in range(2)])
    a[::2, 0] *= 0.9
    a[1::2, 1] *= 0.9
    b = rng.uniform([-0.05, -0.05, -0.035], [0.05, 0.05, 0.035], (8, 3))
    bTp = np.eye(4)
    bTp[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.15]).as_matrix()
    bTp[:3, 3] = [0.1, -0.05, 0.4]
    pTc = np.eye(4)
    pTc[:3, :3] = Rotation.from_euler("XYZ", [180, 5, -10], degrees=True).as_matrix()
    pTc[:3, 3] = [0.01, -0.02, -0.03]
    cTp = np.linalg.inv(pTc)
    v = rng.normal(size=6)
    A = kinematics.jacobian(bTp, a, b)
    Ad = se3.twist_transform(pTc)
    ld = controllers.cable_velocities(A, Ad, v)
    np.testing.assert_allclose(ld, A @ Ad @ v, atol=1e-14)
    h = 1e-6
    lp = kinematics.cable_lengths(bTp @ pTc @ expm(_hat(v) * h) @ cTp, a, b)
    lm = kinematics.cable_lengths(bTp @ pTc @ expm(-_hat(v) * h) @ cTp, a, b)
    np.testing.assert_allclose(ld, (lp - lm) / (2 * h), atol=1e-7)


# --------------------------------------------------------------------------- estimation
def test_pose_estimator_right_composition():
    rng = np.random.default_rng(9)
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T0[:3, 3] = rng.normal(size=3)
    est = Integrate(T0)
    T = T0.copy()
    for _ in range(5):
        tw = rng.normal(size=6)
        out = est.update(tw, 0.05)
        T = T @ expm(_hat(tw) * 0.05)
        np.testing.assert_allclose(out, T, atol=1e-12)
        np.testing.assert_allclose(est.bTp, T, atol=1e-12)
    # the initial pose passed in is not mutated
    assert not np.allclose(T0, est.bTp)


# --------------------------------------------------------------- smooth and the registry


def _smooth(**kw):
    kw.setdefault("t_full", 4.0)
    kw.setdefault("depth_k", 1.6)
    return controllers.Smooth(S_FIN, kw.pop("gain", 2.0), **kw)


def test_registry_names_sections_and_build():
    from cdprctl.settings import config

    assert controllers.names()[:3] == ("classic", "tracking", "smooth")
    task = config.build().task
    for name in controllers.names():
        cls = controllers.controller_class(name)
        assert cls.name == name and hasattr(task, cls.section)
        ctrl = controllers.build(name, task, S_FIN)
        assert isinstance(ctrl, cls)
    assert controllers.build("smooth", task, S_FIN).gain.value == task.smooth.gain
    with pytest.raises(KeyError, match="one of classic, tracking, smooth"):
        controllers.controller_class("pid")
    with pytest.raises(ValueError, match="already registered"):
        controllers.register(type("Again", (controllers.VisualServo,), {"name": "classic", "section": "classic"}))


def test_smooth_with_the_linear_shape_is_tracking_bit_for_bit():
    rng = np.random.default_rng(8)
    L = rng.normal(size=(6, 6)) + 3 * np.eye(6)
    s0 = S_FIN + rng.normal(size=6) * 0.1
    tr, sm = controllers.tracking(S_FIN, 2.0, t_full=4.0), _smooth(shape="linear")
    tr.start(s0)
    sm.start(s0)
    for t in (0.0, 0.05, 2.0, 3.95, 4.0, 6.0):
        s = s0 + rng.normal(size=6) * 0.01
        a, b = tr.step(t, s, L), sm.step(t, s, L)
        assert a.camera_velocity.tobytes() == b.camera_velocity.tobytes()
        assert a.s_star.tobytes() == b.s_star.tobytes()


@pytest.mark.parametrize("shape", ["quintic", "trapezoid", "depth"])
def test_smooth_step_law_follows_its_shape(shape):
    rng = np.random.default_rng(9)
    L = rng.normal(size=(6, 6)) + 3 * np.eye(6)
    s0 = S_FIN + rng.normal(size=6) * 0.1
    sm = _smooth(shape=shape, gain=3.0)
    sm.start(s0)
    h = 1e-6
    for t in (0.5, 2.0, 3.5):
        s = s0 + rng.normal(size=6) * 0.01
        out = sm.step(t, s, L)
        s_star = sm.reference(t)[0]
        sd = (sm.reference(t + h)[0] - sm.reference(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(L @ out.camera_velocity, -3.0 * (s - s_star) + sd, atol=1e-6)


def test_depth_shape_k_from_the_measured_distance():
    s0 = S_FIN.copy()
    s0[:3] = [0.1, -0.2, -0.3]  # camera 0.3 m further up (and aside) in the goal camera frame
    tag = np.array([0.0, 0.0, 0.09])
    sm = controllers.Smooth(S_FIN, 2.0, shape="depth", t_full=5.0, tag_in_goal=tag)
    sm.start(s0)
    expected = math.log(np.linalg.norm(tag - s0[:3]) / 0.09)
    assert sm.trajectory.shape.k == pytest.approx(expected)
    with pytest.raises(ValueError, match="depth shape needs"):
        controllers.Smooth(S_FIN, 2.0, shape="depth", t_full=5.0)


def _ramp_loop(ctrl, scale=0.7, t_end=6.0, dt=0.01):
    """Features driven by ṡ = scale·v (a constant model error: L̂ = I, L = scale·I)."""
    s = ctrl.s_fin + 0.2
    ctrl.start(s)
    errs, t = [], 0.0
    while t < t_end:
        out = ctrl.step(t, s, np.eye(6))
        errs.append(out.error.copy())
        s = s + scale * out.camera_velocity * dt
        t += dt
    return np.array(errs), ctrl


def test_integral_action_removes_the_ramp_lag_and_is_clamped():
    # without integral action the tracking error on the constant-speed part is −(1 − k)·c/(k·λ)
    c = -0.2 / 8.0
    e_p, _ = _ramp_loop(_smooth(shape="linear", t_full=8.0, gain=2.0))
    lag = -(1 - 0.7) * c / (0.7 * 2.0)
    np.testing.assert_allclose(e_p[500], lag, rtol=0.02)
    e_i, _ = _ramp_loop(_smooth(shape="linear", t_full=8.0, gain=2.0, integral_gain=2.0, integral_limit=1.0))
    assert np.max(np.abs(e_i[500])) < 0.05 * abs(lag)
    # anti-windup: a tight limit caps k_i·I, and the lag returns in part
    e_c, ctrl_c = _ramp_loop(_smooth(shape="linear", t_full=8.0, gain=2.0, integral_gain=2.0, integral_limit=0.002))
    assert np.max(np.abs(2.0 * ctrl_c.integral)) <= 0.002 + 1e-15
    # saturated (k_i·I = +limit): ṡ = k(−λe − limit + c) must equal c, so e = lag − limit/λ
    np.testing.assert_allclose(e_c[500], lag - 0.002 / 2.0, rtol=0.01)
    assert np.max(np.abs(e_i[500])) < np.max(np.abs(e_c[500])) < np.max(np.abs(e_p[500]))


@pytest.mark.parametrize("start, bound", [([0.0, 0.0, -0.359], 1e-9), ([0.1, -0.2, -0.3], 0.05)])
def test_the_depth_plan_moves_the_camera_at_a_speed_proportional_to_its_distance_from_the_tag(start, bound):
    """The geometry the depth shape is for: ‖d(c*t_c)/dt‖ ∝ the camera-to-tag distance, per unit of quintic progress.

    The distance is computed here from the planned s*(t) and the tag's position in the goal camera frame; on
    the optical axis the ratio is constant, off the axis (the plan is straight in c*t_c) within ``bound``.
    """
    tag_in_goal = np.array([0.0, 0.0, 0.09])
    s_fin = np.array([0.0, 0.0, 0.0, 0.02, -0.01, 0.0])
    ctrl = controllers.Smooth(s_fin, 2.0, shape="depth", t_full=5.0, tag_in_goal=tag_in_goal)
    ctrl.start(np.array([*start, 0.1, 0.1, 0.2]))
    quintic = plans.Quintic()
    ratios = []
    for t in np.linspace(0.2, 4.8, 24):
        s_star, s_dot = ctrl.reference(t)
        distance = np.linalg.norm(tag_in_goal - s_star[:3])
        ratios.append(np.linalg.norm(s_dot[:3]) / (quintic.rate(t / 5.0) / 5.0 * distance))
    assert np.ptp(ratios) / np.mean(ratios) < bound
