"""Tests of the pose estimators (cdprctl.servo.estimation) and the forward geometric model (cdprctl.geometry.forward).

Truths: the inverse geometric model (cable_lengths, the direct formula), finite
differences of it through scipy's matrix exponential, scipy's least_squares,
and the simulator's true pose.
"""

from __future__ import annotations

import math
import typing
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.linalg import expm, logm
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from truth import hat

from cdprctl.errors import ProfileError
from cdprctl.geometry import forward, kinematics, se3
from cdprctl.runlog.reader import read_messages
from cdprctl.runner import experiment
from cdprctl.runner.metrics import estimate_errors
from cdprctl.servo import estimation
from cdprctl.servo.model import controller_model
from cdprctl.settings import config
from cdprctl.settings.profiles import EstimationSettings, EstimatorName, KinematicsEstimatorSettings, load_task

ROBOT = config.build().robot
A_PTS = np.array(ROBOT.geometry.exit_points_m)
B_PTS = np.array(ROBOT.geometry.anchor_points_m)
CABLES = kinematics.CableGeometry(A_PTS, B_PTS)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A pose inside the acrobot's frame: position in the central box, tilt up to 20°."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.uniform(-1, 1, 3) * math.radians(20) / math.sqrt(3)).as_matrix()
    T[:3, 3] = rng.uniform([-0.25, -0.25, 0.1], [0.25, 0.25, 0.5])
    return T


def pose_error(T1: np.ndarray, T2: np.ndarray) -> tuple[float, float]:
    """(position m, rotation deg) between two poses, computed with scipy."""
    dR = Rotation.from_matrix(T1[:3, :3].T @ T2[:3, :3])
    return float(np.linalg.norm(T1[:3, 3] - T2[:3, 3])), math.degrees(dR.magnitude())


# ---------------------------------------------------------------------------- se3.log_map
def test_log_map_inverts_exp_map_and_matches_scipy_logm():
    rng = np.random.default_rng(1)
    for _ in range(50):
        tw = rng.normal(size=6) * 0.3
        tw[3:] *= rng.uniform(0.0, 3.0) / np.linalg.norm(tw[3:])  # rotations below π: log is unique
        T = expm(hat(tw))
        np.testing.assert_allclose(se3.log_map(T), tw, atol=1e-10)
        L = np.real(logm(T))
        np.testing.assert_allclose(se3.log_map(T), np.r_[L[:3, 3], L[2, 1], L[0, 2], L[1, 0]], atol=1e-9)
    np.testing.assert_allclose(
        se3.log_map(expm(hat(np.r_[0.1, -0.2, 0.3, 1e-9, 0, 0]))), [0.1, -0.2, 0.3, 1e-9, 0, 0], atol=1e-15
    )


# ---------------------------------------------------------------- the forward geometric model
def test_the_forward_model_inverts_the_inverse_geometric_model():
    rng = np.random.default_rng(2)
    for _ in range(30):
        T = random_pose(rng)
        lengths = kinematics.cable_lengths(T, A_PTS, B_PTS)
        guess = T @ expm(hat(rng.normal(size=6) * [0.03, 0.03, 0.03, 0.05, 0.05, 0.05]))  # a few cm, a few degrees off
        sol = forward.solve(CABLES, lengths, guess, step_tolerance=1e-10)
        assert sol.converged
        dp, dr = pose_error(sol.bTp, T)
        assert dp < 1e-9 and dr < 1e-7
        assert sol.rms_residual_m < 1e-9
        assert 1.0 < sol.condition < 1e3


def test_the_gauss_newton_jacobian_is_the_derivative_of_the_residual():
    rng = np.random.default_rng(3)
    h = 1e-6
    for _ in range(10):
        T = random_pose(rng)
        lengths = kinematics.cable_lengths(random_pose(rng), A_PTS, B_PTS)
        r, J = forward.residual_and_jacobian(CABLES, T, lengths)
        np.testing.assert_allclose(r, kinematics.cable_lengths(T, A_PTS, B_PTS) - lengths, atol=1e-12)
        fd = np.empty((8, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            fd[:, j] = (
                kinematics.cable_lengths(T @ expm(hat(e)), A_PTS, B_PTS)
                - kinematics.cable_lengths(T @ expm(hat(-e)), A_PTS, B_PTS)
            ) / (2 * h)
        np.testing.assert_allclose(J, fd, atol=1e-8)


def test_with_inconsistent_lengths_the_forward_model_finds_scipys_least_squares_optimum():
    rng = np.random.default_rng(4)
    for _ in range(5):
        T = random_pose(rng)
        lengths = kinematics.cable_lengths(T, A_PTS, B_PTS) + rng.normal(size=8) * 0.002
        sol = forward.solve(CABLES, lengths, T, step_tolerance=1e-10)
        assert sol.converged

        def residual(x, T=T, lengths=lengths):
            return kinematics.cable_lengths(T @ expm(hat(x)), A_PTS, B_PTS) - lengths

        ref = least_squares(residual, np.zeros(6), xtol=1e-15, ftol=1e-15, gtol=1e-15)
        dp, dr = pose_error(sol.bTp, T @ expm(hat(ref.x)))
        assert dp < 1e-8 and dr < 1e-6
        assert sol.rms_residual_m == pytest.approx(math.sqrt(2 * ref.cost / 8), rel=1e-6)


def test_the_batched_forward_model_finds_the_true_poses_and_the_per_pose_solves_optimum():
    rng = np.random.default_rng(5)
    true = np.array([random_pose(rng) for _ in range(40)])
    guess = np.array([T @ expm(hat(rng.normal(size=6) * [0.02, 0.02, 0.02, 0.03, 0.03, 0.03])) for T in true])
    exact = np.array([kinematics.cable_lengths(T, A_PTS, B_PTS) for T in true])
    poses, rms = forward.solve_batch(A_PTS, B_PTS, exact, guess)
    for T, P in zip(true, poses):  # consistent lengths: the true pose
        dp, dr = pose_error(P, T)
        assert dp < 1e-9 and dr < 1e-7
    assert np.all(rms < 1e-9)
    np.testing.assert_allclose(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (40, 1)), atol=0)
    # inconsistent lengths: the least-squares optimum the per-pose solve finds, with its residual
    noisy = exact + rng.normal(size=exact.shape) * 0.002
    poses, rms = forward.solve_batch(A_PTS, B_PTS, noisy, guess)
    for k in range(len(true)):
        sol = forward.solve(CABLES, noisy[k], guess[k], step_tolerance=1e-12)
        dp, dr = pose_error(poses[k], sol.bTp)
        assert dp < 1e-9 and dr < 1e-7
        assert rms[k] == pytest.approx(sol.rms_residual_m, rel=1e-9)
        np.testing.assert_allclose(poses[k, :3, :3] @ poses[k, :3, :3].T, np.eye(3), atol=1e-12)


def test_a_solve_that_runs_out_of_iterations_says_so():
    T = se3.pose_to_matrix([0.1, 0.0, 0.3, 5.0, -5.0, 0.0])
    far = se3.pose_to_matrix([-0.1, 0.2, 0.5, -15.0, 10.0, 20.0])
    sol = forward.solve(CABLES, kinematics.cable_lengths(T, A_PTS, B_PTS), far, max_iterations=1)
    assert not sol.converged and sol.iterations == 1


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"max_iterations": 1, "max_rms_residual_m": 1.0}, "no convergence"),
        ({"max_condition": 1.5}, "cond(A)"),
        ({"max_rms_residual_m": 1e-6}, "RMS length residual"),
    ],
)
def test_the_cable_pose_checks_reject_what_they_should(change, reason):
    T = se3.pose_to_matrix([0.1, 0.0, 0.3, 5.0, -5.0, 0.0])
    lengths = kinematics.cable_lengths(T, A_PTS, B_PTS)
    lengths[2] += 0.003
    guess = T @ expm(hat(np.r_[0.05, 0, 0, 0, 0.1, 0]))
    check = estimation.CablePose(CABLES, KinematicsEstimatorSettings())
    assert check.solve(lengths, guess)[1] == ""
    _, why = estimation.CablePose(CABLES, KinematicsEstimatorSettings(**change)).solve(lengths, guess)
    assert why.startswith(reason)


# ------------------------------------------------------------------------------ the registry
def test_the_profiles_estimator_names_are_the_registered_estimators():
    assert typing.get_args(EstimatorName) == estimation.names() == ("integrate", "kinematics", "fused")
    with pytest.raises(KeyError, match="unknown estimator 'nope'"):
        estimation.estimator_class("nope")


def test_an_unknown_estimator_in_a_task_profile_is_a_one_line_error_naming_the_field(tmp_path):
    data = yaml.safe_load(Path(config.__file__).parents[2].joinpath("profiles/task/paper.yaml").read_text())
    data["estimator"] = "kalman"
    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ProfileError) as err:
        load_task(path)
    assert err.value.field == "estimator" and "\n" not in str(err.value)


def test_the_default_estimator_leaves_the_run_config_as_it_was_and_another_is_recorded_in_full():
    cfg = config.build(controller="classic")
    assert cfg.task.estimator == "integrate"
    text = cfg.to_yaml()
    assert "estimator" not in text and "estimation" not in text
    fused = cfg.model_copy(update={"task": cfg.task.model_copy(update={"estimator": "fused"})})
    data = yaml.safe_load(fused.to_yaml())
    assert data["task"]["estimator"] == "fused"
    assert data["task"]["estimation"] == EstimationSettings().model_dump(mode="json")
    assert config.RunConfig.model_validate(data) == fused.as_recorded()  # the plants' own fields only where used


# ----------------------------------------------------------------- estimators against the truth
def _run(
    tmp: Path,
    perturbation: str,
    estimator: str,
    controller: str = "classic",
    seed: int = 3,
    sim: dict | None = None,
    fused: dict | None = None,
) -> tuple[dict, np.ndarray, list[str]]:
    cfg = config.build(controller=controller, perturbation=perturbation, seed=seed)
    estimation_settings = EstimationSettings.model_validate({"fused": fused or {}})
    cfg = cfg.model_copy(
        update={"task": cfg.task.model_copy(update={"estimator": estimator, "estimation": estimation_settings})}
    )
    if sim:
        cfg = cfg.with_adapter_settings("sim", sim)
    name = f"{controller}-{perturbation}-{estimator}-{seed}-{len(list(tmp.iterdir()))}"
    out = experiment.run_experiment(cfg, tmp / name)
    msgs = read_messages(out.out_dir / "log.mcap")
    errors = estimate_errors(msgs["/cdpr/estimate"], msgs["/sim/truth"])
    warnings = [m["message"] for m in msgs["/log"] if m["message"].startswith("estimator")]
    return out.metrics, errors, warnings


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache: dict[tuple, tuple] = {}
    root = tmp_path_factory.mktemp("estimator-runs")

    def get(perturbation: str, estimator: str, **kw):
        key = (perturbation, estimator, tuple(sorted((k, repr(v)) for k, v in kw.items())))
        if key not in cache:
            cache[key] = _run(root, perturbation, estimator, **kw)
        return cache[key]

    return get


def _after(errors: np.ndarray, t: float = 1.0) -> tuple[float, float]:
    """Largest (position mm, rotation deg) error from run time ``t`` on."""
    late = errors[errors[:, 0] >= t]
    return float(late[:, 1].max() * 1000), float(math.degrees(late[:, 2].max()))


@pytest.mark.parametrize("perturbation", ["none", "V1", "V2"])
def test_integrate_starts_from_the_models_initial_pose_estimate(runs, perturbation):
    _, errors, warnings = runs(perturbation, "integrate")
    cfg = config.build(perturbation=perturbation, seed=3)
    model = controller_model(cfg.robot, cfg.task, cfg.perturbation, 3)
    dp, dr = pose_error(model.bTp_initial, se3.pose_to_matrix(cfg.task.initial_platform_pose))
    assert errors[0, 1] == pytest.approx(dp, abs=1e-12) and math.degrees(errors[0, 2]) == pytest.approx(dr, abs=1e-6)
    assert warnings == []


@pytest.mark.parametrize("estimator", ["kinematics", "fused"])
@pytest.mark.parametrize("perturbation", ["none", "V1"])
def test_with_the_true_geometry_the_cable_estimators_find_the_true_pose(runs, estimator, perturbation):
    # exact geometry: what is left is the drift of the simulated drums' paid-out length from the
    # geometric length (the plant's first-order integration, about 1.3 mm in these runs)
    metrics, errors, warnings = runs(perturbation, estimator)
    assert metrics["status"] == "converged"
    assert errors[0, 1] < 0.002 and math.degrees(errors[0, 2]) < 0.3  # the initial pose error is gone at once
    dp, dr = _after(errors)
    assert dp < 2.0 and dr < 0.3
    _, int_errors, _ = runs(perturbation, "integrate")
    assert dp < _after(int_errors)[0]
    assert warnings == []


@pytest.mark.parametrize("estimator", ["kinematics", "fused"])
def test_with_v2s_geometry_errors_the_cable_estimators_are_off_by_what_the_geometry_allows(runs, estimator):
    # 5 mm on every exit and anchor point: the lengths of the true pose, fitted with the believed
    # geometry, give a pose a few mm and a few degrees off (the anchors are 0.1 m apart); no estimator
    # that trusts those points can do better than that fit
    metrics, errors, _ = runs("V2", estimator)
    cfg = config.build(perturbation="V2", seed=3)
    model = controller_model(cfg.robot, cfg.task, cfg.perturbation, 3)
    T = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    fit = forward.solve(
        kinematics.CableGeometry(model.exit_points, model.anchor_points), kinematics.cable_lengths(T, A_PTS, B_PTS), T
    )
    fit_dp, fit_dr = pose_error(fit.bTp, T)
    assert errors[0, 1] == pytest.approx(fit_dp, abs=2e-3)
    dp, dr = _after(errors)
    assert dp < 10.0 and dr < 5.0
    _, int_errors, _ = runs("V2", "integrate")
    int_dp, int_dr = _after(int_errors)
    assert dp < int_dp / 10 and dr < int_dr / 2
    assert metrics["status"] == "converged"


def test_the_fused_filter_finds_v1s_hand_eye_and_the_controller_then_runs_as_without_errors(runs):
    m_v1, errors, _ = runs("V1", "fused")
    m_none, _, _ = runs("none", "fused")
    dp, dr = _after(errors)
    assert dp < 5.0 and dr < 0.5  # the target
    # the camera trajectory is the unperturbed run's once the hand-eye is known
    assert m_v1["image_deviation_px"]["max"] < 1.5 * m_none["image_deviation_px"]["max"]
    m_int, _, _ = runs("V1", "integrate")
    assert m_v1["image_deviation_px"]["max"] < m_int["image_deviation_px"]["max"] / 5


def test_without_correct_hand_eye_the_control_law_keeps_the_models_hand_eye(runs):
    # the pose is as good, but the camera twist is mapped with V1's 18° wrong hand-eye: the trajectory is
    # the one an exact pose gives (kinematics), far from the one with the filter's hand-eye
    m_pose, errors, _ = runs("V1", "fused", fused={"correct_hand_eye": False})
    m_kin, _, _ = runs("V1", "kinematics")
    m_fused, _, _ = runs("V1", "fused")
    assert _after(errors)[0] < 5.0
    assert m_pose["image_deviation_px"]["max"] == pytest.approx(m_kin["image_deviation_px"]["max"], rel=0.05)
    assert m_pose["image_deviation_px"]["max"] > 10 * m_fused["image_deviation_px"]["max"]


def test_the_fused_filter_estimates_the_hand_eye_error(tmp_path):
    cfg = config.build(controller="classic", perturbation="V1", seed=3)
    model = controller_model(cfg.robot, cfg.task, cfg.perturbation, 3)
    true_pTc = se3.pose_to_matrix(cfg.robot.camera.hand_eye)
    est = estimation.Fused.from_task(cfg.task.model_copy(update={"estimator": "fused"}), model)
    bTp = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    bTo = se3.pose_to_matrix(cfg.task.tag_pose_base)
    rng = np.random.default_rng(5)

    class Winch:
        t = 0.0
        lengths = kinematics.cable_lengths(bTp, A_PTS, B_PTS)

    class Tag:
        t = 0.0
        cTo = se3.inverse(bTp @ true_pTc) @ bTo

    dp0, dr0 = pose_error(est.hand_eye, true_pTc)
    assert dr0 > 17.0
    for k in range(20):  # a moving platform, exact lengths and tag
        tw = rng.normal(size=6) * 0.05
        est.update(tw, 0.05)
        bTp = bTp @ se3.exp_map(tw, 0.05)
        Winch.lengths = kinematics.cable_lengths(bTp, A_PTS, B_PTS)
        Winch.t = Tag.t = 0.05 * (k + 1)
        Tag.cTo = se3.inverse(bTp @ true_pTc) @ bTo
        est.correct(Tag.t, Winch, Tag)
    dp, dr = pose_error(est.hand_eye, true_pTc)
    assert dp < 1e-3 and dr < 0.1
    dp, dr = pose_error(est.bTp, bTp)
    assert dp < 1e-3 and dr < 0.1


def test_the_fused_filter_rejects_an_outlying_detection_and_says_so(runs):
    metrics, errors, warnings = runs("V1", "fused", sim={"faults": [{"kind": "outlier", "at_s": 3.0}]})
    assert any("camera pose rejected" in w for w in warnings)
    assert _after(errors)[0] < 5.0


def test_the_kinematics_estimator_falls_back_to_the_integrated_twist_when_a_cable_reads_wrong(runs):
    # one encoder off by 10 cm: no pose has those lengths, the residual check rejects every solve
    _, errors, warnings = runs("none", "kinematics", sim={"encoders": {"offset_m": [0.1] + [0.0] * 7}})
    assert len(warnings) == 1
    assert warnings and "RMS length residual" in warnings[0] and "keeping the integrated pose" in warnings[0]
    _, int_errors, _ = runs("none", "integrate")
    np.testing.assert_allclose(errors, int_errors, atol=1e-12)  # it is the integrate run


def test_with_encoder_noise_the_filter_is_closer_to_the_truth_than_the_cable_pose_alone(runs):
    # 1 mm of encoder noise turns into about 1° of orientation noise through the 0.1 m platform; the
    # camera sees the orientation far better once the filter knows the hand-eye
    sim = {"encoders": {"noise_m": 0.001}}
    _, kin, _ = runs("V1", "kinematics", sim=sim)
    _, fus, _ = runs("V1", "fused", sim=sim, fused={"cable_length_sigma_m": 0.001})
    pos, rot = ([float(np.sqrt(np.mean(e[e[:, 0] >= 1.0, i] ** 2))) for e in (kin, fus)] for i in (1, 2))
    assert pos[1] < 0.9 * pos[0]
    assert rot[1] < 0.3 * rot[0]
    assert math.degrees(rot[1]) < 0.5


def test_sent_twists_compose_the_motion_over_any_interval_of_the_periods():
    rng = np.random.default_rng(11)
    sent = estimation.SentTwists()
    sent.at(1.0)
    twists = [rng.normal(size=6) * 0.2 for _ in range(4)]
    for tw in twists:
        sent.record(tw, 0.05)
    assert sent.motion(1.2, 1.2) is None  # no time between them
    whole = expm(hat(twists[1]) * 0.05) @ expm(hat(twists[2]) * 0.05)
    np.testing.assert_allclose(sent.motion(1.05, 1.15), whole, atol=1e-12)
    part = expm(hat(twists[0]) * 0.02) @ expm(hat(twists[1]) * 0.05) @ expm(hat(twists[2]) * 0.01)
    np.testing.assert_allclose(sent.motion(1.03, 1.11), part, atol=1e-12)


@pytest.mark.parametrize("name", ["kinematics", "fused"])
def test_lengths_stamped_a_period_early_give_the_pose_now(name):
    """A CAN reading answers the previous SYNC: its pose is carried to now by the twist sent since."""
    from cdprctl.adapter import WinchState

    cfg = config.build(perturbation="none", seed=1)
    model = controller_model(cfg.robot, cfg.task, cfg.perturbation, 1)
    est = estimation.build(cfg.task.model_copy(update={"estimator": name}), model)
    rng = np.random.default_rng(4)
    bTp = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    est.bTp = bTp.copy()
    if name == "fused":
        est.cable_bTp = bTp.copy()
    dt, errors = 0.05, []
    sent: np.ndarray | None = None  # the twist sent in the previous period
    for k in range(10):
        t = k * dt
        if sent is None:
            reading = WinchState(t, kinematics.cable_lengths(bTp, A_PTS, B_PTS), np.zeros(8))
        else:  # the drives sampled their lengths at the previous period's SYNC; the platform moved on since
            sampled, bTp = bTp, bTp @ se3.exp_map(sent, dt)
            reading = WinchState(t - dt, kinematics.cable_lengths(sampled, A_PTS, B_PTS), np.zeros(8))
        errors.append(pose_error(est.correct(t, reading, None), bTp))
        sent = rng.normal(size=6) * np.array([0.05, 0.05, 0.05, 0.3, 0.3, 0.3])
        est.update(sent, dt)
    worst = max(e[0] for e in errors)
    # the platform moves about 4 mm per period: stamped as now, the pose would lag by that much
    assert worst < 1e-4, errors
