"""The stability criterion Π (eq. 27): identity without perturbation, batched = direct, and the closed-loop sign."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from cdprctl.geometry import kinematics, se3
from cdprctl.servo import features, model
from cdprctl.settings import profiles
from cdprctl.settings.profiles import PoseOffset
from cdprctl.workspace import pointsets, stability


@pytest.fixture(scope="module")
def setup():
    r, t = profiles.load_robot("acrobot"), profiles.load_task("paper")
    a, b = np.array(r.geometry.exit_points_m), np.array(r.geometry.anchor_points_m)
    pTc = se3.pose_to_matrix(r.camera.hand_eye)
    cdTo = se3.pose_to_matrix(t.desired_tag_pose_camera)
    L = stability.goal_interaction_matrix(cdTo, t.desired_center)
    return a, b, pTc, L, cdTo


def random_poses(rng, n, max_deg=30.0):
    t = np.c_[rng.uniform(-0.35, 0.35, (n, 2)), rng.uniform(0.1, 0.8, n)]
    R = pointsets.axis_angle_batch(
        pointsets.fibonacci_sphere(n)[rng.permutation(n)], np.radians(rng.uniform(0, max_deg, n))
    )
    return R, t


def test_goal_interaction_matrix_is_the_features_module_at_the_goal(setup):
    a, b, pTc, L, cdTo = setup
    s, cdRc, tu = features.compute_features(cdTo, cdTo, np.zeros(2))
    assert np.allclose(cdRc, np.eye(3)) and np.allclose(tu, 0)
    assert np.allclose(L, features.interaction_matrix(np.eye(3), np.zeros(3), 0.0, 0.0, 0.09))
    assert L[3, 0] == pytest.approx(-1 / 0.09)


@pytest.mark.parametrize("criterion", stability.CRITERIA)
def test_pi_is_identity_without_perturbation(setup, criterion):
    a, b, pTc, L, _ = setup
    R, t = random_poses(np.random.default_rng(1), 300)
    d = stability.sample_perturbations(64)
    assert d.n == 1
    sm = stability.StabilityModel(a, b, pTc, L, criterion=criterion)
    Pi = sm.pi(R, t, d)
    assert np.abs(Pi - np.eye(6)).max() < 1e-12
    assert np.allclose(sm.worst(R, t, d)[0], 1.0, atol=1e-12)


def direct_pi(a, b, pTc, L, bTp, pose_off: PoseOffset, he_off: PoseOffset, da=None, db=None):
    """Π straight from the existing modules, one pose at a time, as eq. 27 prints it."""
    A = kinematics.CableGeometry(a, b).jacobian(bTp)
    bTp_hat = model.offset_pose(bTp, pose_off)
    a_hat = a if da is None else a + da
    b_hat = b if db is None else b + db
    A_hat = kinematics.CableGeometry(a_hat, b_hat).jacobian(bTp_hat)
    Ad, Ad_hat = se3.twist_transform(pTc), se3.twist_transform(model.offset_pose(pTc, he_off))
    return L @ np.linalg.inv(Ad) @ np.linalg.pinv(A) @ A_hat @ Ad_hat @ np.linalg.inv(L)


def _offset(t_vec, R):
    """The PoseOffset that reproduces a sampled (translation, rotation) pair."""
    tu = se3.theta_u(R)
    th, dn = float(np.linalg.norm(tu)), float(np.linalg.norm(t_vec))
    return PoseOffset(
        translation_m=dn,
        translation_axis=list(t_vec / dn) if dn else [1, 0, 0],
        rotation_deg=math.degrees(th),
        rotation_axis=list(tu / th) if th else [0, 0, 1],
    )


def test_batched_pi_equals_direct_computation(setup):
    a, b, pTc, L, _ = setup
    rng = np.random.default_rng(2)
    R, t = random_poses(rng, 7)
    d = stability.sample_perturbations(
        5,
        pose_translation_m=0.19,
        pose_rotation_rad=math.radians(8.5),
        hand_eye_translation_m=0.01,
        hand_eye_rotation_rad=math.radians(30),
        exit_point_m=0.005,
        anchor_point_m=0.005,
        seed=3,
    )
    sm = stability.StabilityModel(a, b, pTc, L)
    Pi = sm.pi(R, t, d)
    for p in range(len(t)):
        bTp = np.eye(4)
        bTp[:3, :3], bTp[:3, 3] = R[p], t[p]
        for k in range(d.n):
            ref = direct_pi(
                a,
                b,
                pTc,
                L,
                bTp,
                _offset(d.pose_t[k], d.pose_R[k]),
                _offset(d.hand_eye_t[k], d.hand_eye_R[k]),
                d.exit_offsets[k],
                d.anchor_offsets[k],
            )
            assert np.allclose(Pi[p, k], ref, atol=1e-9), (p, k)
            assert stability.margin(Pi[p, k]) == pytest.approx(np.linalg.eigvalsh(0.5 * (ref + ref.T))[0], abs=1e-9)
    cam = stability.StabilityModel(a, b, pTc, L, criterion="camera").pi(R, t, d)
    assert np.allclose(cam, np.linalg.inv(L) @ Pi @ L, atol=1e-9)


def test_batched_jacobians_match_kinematics(setup):
    a, b, *_ = setup
    R, t = random_poses(np.random.default_rng(4), 20)
    J = kinematics.jacobians(a, b, R, t)
    for k in range(20):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[k], t[k]
        assert np.allclose(J[k], kinematics.CableGeometry(a, b).jacobian(T), atol=1e-13)


def test_sampling_is_on_the_bounds_and_nested():
    d = stability.sample_perturbations(
        200,
        pose_translation_m=0.05,
        pose_rotation_rad=math.radians(10),
        hand_eye_translation_m=0.01,
        hand_eye_rotation_rad=math.radians(3),
    )
    assert np.allclose(np.linalg.norm(d.pose_t, axis=1), 0.05)
    assert np.allclose(np.linalg.norm(d.hand_eye_t, axis=1), 0.01)
    angles = [np.linalg.norm(se3.theta_u(R)) for R in d.pose_R]
    assert np.allclose(angles, math.radians(10))
    # directions cover the sphere: every octant hit
    octants = {tuple(v) for v in (d.pose_t > 0).astype(int)}
    assert len(octants) == 8
    small = stability.sample_perturbations(
        50,
        pose_translation_m=0.05,
        pose_rotation_rad=math.radians(10),
        hand_eye_translation_m=0.01,
        hand_eye_rotation_rad=math.radians(3),
    )
    assert np.array_equal(small.pose_t, d.pose_t[:50]) and np.array_equal(small.hand_eye_R, d.hand_eye_R[:50])


@pytest.mark.parametrize("criterion", stability.CRITERIA)
def test_positive_margin_means_decreasing_error(setup, criterion):
    """ė = −Π e: margin > 0 ⇒ the Lyapunov norm decreases monotonically (‖e‖ for pi, ‖L⁻¹e‖ for camera)."""
    a, b, pTc, L, _ = setup
    rng = np.random.default_rng(5)
    R, t = random_poses(rng, 10, max_deg=20)
    sm = stability.StabilityModel(a, b, pTc, L, criterion=criterion)
    Pi_all, margins = [], []
    for scale in (0.05, 0.2, 1.0, 3.0):  # from tiny to large perturbations, so both signs occur
        d = stability.sample_perturbations(
            20,
            pose_translation_m=0.19 * scale,
            pose_rotation_rad=math.radians(8.5 * scale),
            hand_eye_rotation_rad=math.radians(30 * scale),
        )
        Pi_all.append(stability.StabilityModel(a, b, pTc, L).pi(R, t, d).reshape(-1, 6, 6))
        margins.append(sm.margins(R, t, d).ravel())
    Pi_all, margins = np.concatenate(Pi_all), np.concatenate(margins)
    assert (margins > 0).sum() > 20 and (margins < 0).sum() > 20  # both signs occur: the test can fail
    T = np.eye(6) if criterion == "pi" else np.linalg.inv(L)
    steps = expm(-Pi_all * 0.02)  # exact discretization of ė = −Π e, 0.02 s steps
    grew_with_negative = 0
    for Pi, mg, Phi in zip(Pi_all, margins, steps):
        e0s = rng.normal(size=(20, 6))
        if mg < 0:  # the worst initial direction: eigenvector of the negative eigenvalue of the tested sym part
            M = T @ Pi @ np.linalg.inv(T)
            w, V = np.linalg.eigh(0.5 * (M + M.T))
            e0s = np.vstack([e0s, np.linalg.solve(T, V[:, 0])])
        e = e0s.T
        norms = [np.linalg.norm(T @ e, axis=0)]
        for _ in range(50):
            e = Phi @ e
            norms.append(np.linalg.norm(T @ e, axis=0))
        norms = np.array(norms)
        dec = np.all(np.diff(norms, axis=0) < 0, axis=0)
        if mg > 0:
            assert dec.all()
            # and at least at the rate the margin promises: ‖·‖(t) ≤ e^(−margin t) ‖·‖(0) (symmetric-part bound)
            assert np.all(norms[-1] <= np.exp(-mg * 1.0) * norms[0] * (1 + 1e-9))
        else:
            grew_with_negative += int(not dec[-1])
    assert grew_with_negative > 0  # a negative margin does let the norm grow in its worst direction


def test_pi_is_the_error_rate_of_one_step_of_the_servo_loop(setup):
    """ė = −λ Π e: Π against a finite difference of what the run loop does with a perturbed model.

    The camera twist from the measured features (L_s⁻¹), the cable velocities through the perturbed
    estimate and hand-eye (Â Â_d), the true platform twist A⁺ l̇ and the exponential map moving the true
    pose; the features are re-measured after 1 µs.
    """
    a, b, pTc, _, cdTo = setup
    task = profiles.load_task("paper")
    bTo = se3.pose_to_matrix(task.tag_pose_base)
    s_fin = features.final_features(np.array(task.desired_center))

    def measured(bTp):
        cTo = se3.inverse(bTp @ pTc) @ bTo
        return features.servo_features(cTo, cdTo, cTo[:2, 3] / cTo[2, 3])

    d = stability.sample_perturbations(
        8,
        pose_translation_m=0.1,
        pose_rotation_rad=math.radians(8),
        hand_eye_translation_m=0.02,
        hand_eye_rotation_rad=math.radians(15),
        exit_point_m=0.005,
        anchor_point_m=0.005,
        seed=1,
    )
    lam, dt = 1.0, 1e-6
    bTp = se3.pose_to_matrix([0.31, 0.24, 0.13, 2, -3, 4])
    s, L = measured(bTp)
    e = s - s_fin
    Pi = stability.StabilityModel(a, b, pTc, L).pi(bTp[None, :3, :3], bTp[None, :3, 3], d)[0]
    A = kinematics.jacobian(bTp, a, b)
    for k in range(d.n):
        bTp_hat, pTc_hat = bTp.copy(), pTc.copy()
        bTp_hat[:3, :3], bTp_hat[:3, 3] = d.pose_R[k] @ bTp[:3, :3], bTp[:3, 3] + d.pose_t[k]
        pTc_hat[:3, :3], pTc_hat[:3, 3] = d.hand_eye_R[k] @ pTc[:3, :3], pTc[:3, 3] + d.hand_eye_t[k]
        A_hat = kinematics.jacobian(bTp_hat, a + d.exit_offsets[k], b + d.anchor_offsets[k])
        l_dot = A_hat @ se3.twist_transform(pTc_hat) @ (-lam * np.linalg.solve(L, e))
        s_next, _ = measured(bTp @ se3.exp_map(kinematics.platform_twist(A, l_dot), dt))
        e_dot = (s_next - s) / dt
        predicted = -lam * Pi[k] @ e
        assert np.abs(e_dot - predicted).max() <= 1e-5 * np.abs(predicted).max()


def _nelder_mead_truth(sm, R, t, pb, d, starts):
    """The worst margin by scipy's Nelder–Mead in spherical coordinates from the ``starts`` worst samples of ``d``."""
    from scipy.optimize import minimize

    act = pb.active

    def dirs(x):
        out = np.zeros((1, 1, 4, 3))
        for j, c in enumerate(act):
            th, ph = x[2 * j], x[2 * j + 1]
            out[0, 0, c] = [math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)]
        return out

    f = lambda x: float(sm.margins(R, t, pb.build(dirs(x)[0]))[0, 0])  # noqa: E731
    mm = sm.margins(R, t, d)[0]
    best = math.inf
    for k in np.argsort(mm)[:starts]:
        x0 = []
        for c in act:
            u = d.dirs[k, c]
            x0 += [math.acos(float(np.clip(u[2], -1, 1))), math.atan2(u[1], u[0])]
        res = minimize(f, x0, method="Nelder-Mead", options=dict(xatol=1e-7, fatol=1e-10, maxiter=20000, maxfev=20000))
        best = min(best, res.fun)
    return best, float(mm.min())


@pytest.mark.parametrize("name", ["fig5b", "fig5c"])
def test_refined_worst_case_matches_an_optimisation_truth(setup, name):
    """At the paper's initial pose the refined worst case of 256 samples is within 1e-3 of Nelder–Mead's optimum.

    The sampled minimum (256 or even 4096 samples) is not: it over-estimates the margin.
    """
    from cdprctl import workspace as ws

    a, b, pTc, L, _ = setup
    bounds = ws.load_bounds(name)
    pb = ws.perturbation_bounds(bounds, 8)
    sm = stability.StabilityModel(a, b, pTc, L, criterion=bounds.criterion)
    T = se3.pose_to_matrix(profiles.load_task("paper").initial_platform_pose)
    R, t = T[None, :3, :3], T[None, :3, 3]
    truth, dense = _nelder_mead_truth(sm, R, t, pb, pb.sample(4096), starts=3)
    d = pb.sample(256)
    sampled, idx = sm.worst(R, t, d)
    refined, worst = sm.refine(R, t, pb, d, idx, sampled)
    assert refined[0] <= sampled[0] and refined[0] <= dense + 1e-9
    assert abs(refined[0] - truth) < 1e-3 < sampled[0] - truth
    # the returned perturbation is on the bounds and reaches the refined margin
    assert np.allclose(np.linalg.norm(worst.pose_t, axis=-1), bounds.pose_estimate.translation_m)
    assert sm.margins(R, t, worst.take(np.array([[0]])))[0, 0] == pytest.approx(refined[0], abs=1e-12)
