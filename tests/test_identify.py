"""Tests of the calibration (cdprctl/identify, ``cdprctl identify``): Jacobian, estimate, gauge, bad logs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.optimize._numdiff import approx_derivative

from cdprctl.cli.app import run_app
from cdprctl.errors import InputError
from cdprctl.geometry import se3
from cdprctl.identify.believed import believed_robot
from cdprctl.identify.excite import candidate_poses, run_excitation
from cdprctl.identify.logdata import LogSamples, load_log
from cdprctl.identify.output import truth_errors
from cdprctl.identify.problem import Problem, Weights, exp_so3
from cdprctl.identify.solve import Projected, gauge_directions, identify, marginal_information
from cdprctl.runlog import RunLog
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl.settings.profiles import RobotProfile, load_perturbation, load_robot, load_task


def _T(rng, s=0.3):
    M = np.eye(4)
    M[:3, :3] = exp_so3(rng.normal(size=3) * s)
    M[:3, 3] = rng.normal(size=3) * 0.3
    return M


def _random_problem(seed=0, N=5):
    rng = np.random.default_rng(seed)
    m = 8
    return Problem(
        lengths=rng.uniform(1, 2, (N, m)),
        cTo=np.array([_T(rng) for _ in range(N)]),
        a_ref=rng.normal(size=(m, 3)),
        b_ref=rng.normal(size=(m, 3)) * 0.05,
        pTc_ref=_T(rng),
        bTo_ref=_T(rng),
        bTp_ref=np.array([_T(rng) for _ in range(N)]),
        start=np.array([0, 3]),
    ), rng


def test_the_jacobian_matches_finite_differences_for_every_kind_of_residual():
    P, rng = _random_problem()
    x = rng.normal(size=P.layout.n) * 0.2  # away from the references: the right Jacobians of Exp matter
    J = P.jacobian(x).toarray()
    J_fd = approx_derivative(P.residuals, x, method="3-point")
    kinds = P.row_kinds()
    for kind in range(5):
        rows = kinds == kind
        scale = max(1.0, np.abs(J_fd[rows]).max())
        assert np.abs(J[rows] - J_fd[rows]).max() < 1e-6 * scale, kind


def test_the_sparsity_pattern_holds_every_non_zero_and_drives_scipys_sparse_differences():
    P, rng = _random_problem(seed=1)
    x = rng.normal(size=P.layout.n) * 0.1
    pattern = P.sparsity().toarray() > 0
    J = P.jacobian(x).toarray()
    assert not np.any(J[~pattern])
    assert pattern.mean() < 0.5
    J_fd = approx_derivative(P.residuals, x, method="3-point", sparsity=P.sparsity()).toarray()
    assert np.abs(J - J_fd).max() < 1e-6 * np.abs(J).max()


def _synthetic_logs(robot: RobotProfile, truth: RobotProfile, n_poses=30, offsets=None, seed=0):
    """Noise-free samples of the true robot at feasible poses, as one log starting at the first pose."""
    cfg = config.build(robot=truth.name)
    task = cfg.task
    poses, _ = candidate_poses(truth, task, 256, seed)
    poses = poses[:n_poses]
    T = np.array([se3.pose_to_matrix(p) for p in poses])
    a, b = np.array(truth.geometry.exit_points_m), np.array(truth.geometry.anchor_points_m)
    L = np.linalg.norm(a[None] - T[:, None, :3, 3] - np.einsum("kij,mj->kmi", T[:, :3, :3], b), axis=-1)
    o = np.zeros(8) if offsets is None else offsets
    cTo = np.linalg.inv(T @ se3.pose_to_matrix(truth.camera.hand_eye)) @ se3.pose_to_matrix(task.tag_pose_base)
    return [LogSamples(Path("synthetic"), cfg, np.arange(len(T)) * 0.05, L + o, cTo, T[0], T)]


def _believed(truth, seed=3):
    return believed_robot(truth, "acrobot", load_perturbation("V2"), load_task("paper"), seed)


def test_noise_free_data_gives_back_the_truth_from_a_v2_believed_geometry():
    truth = load_robot("acrobot")
    bel = _believed(truth)
    offsets = np.linspace(-0.004, 0.006, 8)
    logs = _synthetic_logs(bel, truth, n_poses=60, offsets=offsets)
    # priors too weak to pull: the data alone decides every direction but the gauge (tag and start pose exact)
    res = identify(logs, bel, Weights(exit_m=1.0, anchor_m=1.0, hand_eye_m=10.0, offset_m=1.0))
    errors = truth_errors(res, bel, truth)
    assert errors["exit_rms_mm_before"] == pytest.approx(5.0) and errors["hand_eye_deg_before"] == pytest.approx(12.5)
    # within 0.02 mm (a thousandth of the 5 mm errors; what is left is the weak priors' pull and the tolerances)
    assert errors["exit_rms_mm_after"] < 0.02 and errors["anchor_rms_mm_after"] < 0.02
    assert errors["hand_eye_mm_after"] < 0.02 and errors["hand_eye_deg_after"] < 1e-3
    np.testing.assert_allclose(res.params()["offsets"], offsets, atol=2e-5)
    np.testing.assert_allclose(res.params()["tp"], logs[0].truth[:, :3, 3], atol=2e-5)


def test_the_projected_and_the_joint_solver_reach_the_same_minimum():
    truth = load_robot("acrobot")
    bel = _believed(truth, seed=4)
    logs = _synthetic_logs(bel, truth, n_poses=12)
    rng = np.random.default_rng(0)
    logs[0].cTo[:, :3, 3] += rng.normal(size=(12, 3)) * 3e-4  # noise: a minimum with a non-zero residual
    a = identify(logs, bel, solver="projected", hold_undetermined=False)  # the joint solver holds nothing
    b = identify(logs, bel, solver="joint", max_nfev=300)
    # the joint solver's LSMR steps creep towards the minimum the projected one lands on
    cost_a, cost_b = a.residual_stats(a.x)["weighted_cost"], b.residual_stats(b.x)["weighted_cost"]
    assert cost_a <= cost_b * (1 + 1e-9) and cost_b == pytest.approx(cost_a, rel=1e-5)
    np.testing.assert_allclose(a.x[: a.layout.n_global], b.x[: b.layout.n_global], atol=3e-5)


def test_the_projected_jacobian_is_the_schur_complement_of_the_joint_one():
    truth = load_robot("acrobot")
    logs = _synthetic_logs(truth, truth, n_poses=10)
    res = identify(logs, truth)
    P, L = res.problem, res.layout
    red = Projected(P, res.x[L.n_global :].reshape(-1, 6))
    Jr = red.jacobian(res.x[: L.n_global])
    S_joint = marginal_information(P.jacobian(res.x), L)
    np.testing.assert_allclose(Jr.T @ Jr, S_joint, rtol=1e-6, atol=1e-6 * np.abs(S_joint).max())


def test_the_twelve_gauge_directions_change_no_measurement():
    truth = load_robot("acrobot")
    logs = _synthetic_logs(truth, truth, n_poses=15)
    res = identify(logs, truth)
    P, L = res.problem, res.layout
    data = np.flatnonzero(P.row_kinds() < 3)
    S = marginal_information(P.jacobian(res.x)[data], L)
    names, G = gauge_directions(P, res.x)
    assert len(names) == 12 and np.linalg.matrix_rank(G) == 12
    for g in G:
        assert g @ S @ g < 1e-9 * np.abs(S).max() * (g @ g)
    # ... and nothing else is unseen: exactly twelve (near-)zero singular values of the data
    sv = res.data_singular_values
    assert np.sum(sv < 1e-6 * sv[0]) == 12 and np.all(res.gauge_in_weak[-12:] > 0.999)


# ------------------------------------------------------------ simulation: an excitation on the true robot


@pytest.fixture(scope="module")
def excitation(tmp_path_factory):
    truth, task = load_robot("acrobot"), load_task("paper")
    bel = believed_robot(
        truth,
        "acrobot",
        load_perturbation("V2"),
        task,
        1,
        sim_settings={"encoders": {"reads": "geometric", "offset_m": 0.003, "noise_m": 5e-5}},
    )
    out = tmp_path_factory.mktemp("excite")
    folders = run_excitation(bel, task, 12, out, by="servo", seed=1)
    return bel, truth, out, folders


def test_an_excitation_identifies_a_v2_believed_robot_in_simulation(excitation):
    bel, truth, out, folders = excitation
    summary = json.loads((out / "excitation.json").read_text())
    assert summary["robot_time_s"] <= 120 and len(summary["runs"]) == 12
    res = identify([load_log(f, bel) for f in folders], bel)
    e = truth_errors(res, bel, truth)
    assert e["exit_rms_mm_after"] <= 1.0 and e["anchor_rms_mm_after"] <= 1.0
    assert e["hand_eye_mm_after"] <= 1.0 and e["hand_eye_deg_after"] <= 0.2
    # the offsets trade off against the exit points along the cables: within three of their reported σ
    sigma = res.sigma()[res.layout.offset]
    assert np.all(np.abs(res.params()["offsets"] - 0.003) < 3 * sigma)


def test_identify_writes_a_valid_profile_and_its_report(excitation, tmp_path, capsys):
    bel, truth, out, folders = excitation
    believed = tmp_path / "believed.yaml"
    believed.write_text(yaml.safe_dump(bel.model_dump(mode="json")))
    target = tmp_path / "identified.yaml"
    code = run_app(
        ["identify", *map(str, folders), "--robot", str(believed), "--out", str(target), "--truth", "acrobot"]
    )
    assert code == 0, capsys.readouterr().err
    prof = load_robot(target)
    assert prof.adapters["sim"].truth == "acrobot"
    for field in ("geometry.exit_points_m", "geometry.anchor_points_m", "camera.hand_eye"):
        assert "identified by cdprctl identify" in prof.assumptions[field]
    data = json.loads((tmp_path / "identify.json").read_text())
    assert data["residuals"]["after"]["cable_rms_mm"] < data["residuals"]["before"]["cable_rms_mm"]
    assert len(data["parameters"]) == 6 * 8 + 12 + 8
    assert all(p["sigma"] > 0 for p in data["parameters"])
    assert "What the data cannot see" in (tmp_path / "identify.md").read_text()
    # the identified model on the true robot: a run of it goes through
    assert (
        run_app(["run", "--robot", str(target), "--controller", "classic", "--out", str(tmp_path / "r"), "--json"]) == 0
    )


# ------------------------------------------------------------ bad logs


def _invoke_bad(tmp_path, capsys, logs, robot="acrobot"):
    target = tmp_path / "out.yaml"
    capsys.readouterr()
    code = run_app(["identify", *map(str, logs), "--robot", robot, "--out", str(target)])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert not target.exists() and not (tmp_path / "identify.md").exists()
    errors = [line for line in err.splitlines() if not line.startswith("cdprctl: warning:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    return errors[0]


def test_a_log_without_the_tag_is_refused(tmp_path, capsys):
    cfg = config.build(controller="classic").with_adapter_settings(
        "sim", {"faults": [{"kind": "tag_loss", "start_s": 0.0, "duration_s": 5.0}]}
    )
    run = experiment.run_experiment(cfg, tmp_path / "lost")
    msg = _invoke_bad(tmp_path, capsys, [run.out_dir])
    assert "never seen" in msg and str(run.log_path) in msg


def test_a_log_of_one_pose_is_refused(tmp_path, capsys):
    cfg = config.build()
    path = tmp_path / "still.mcap"
    with RunLog(path, config_yaml=cfg.to_yaml()) as log:
        for k in range(20):
            log.winches(0.05 * k, stamp=0.05 * k, lengths=np.full(8, 1.0), velocities=np.zeros(8))
            log.tag(0.05 * k, stamp=0.05 * k, tag_id=0, cTo=np.eye(4), center_xy=[0, 0], center_px=[319.5, 239.5])
    assert "one pose" in _invoke_bad(tmp_path, capsys, [path])


def test_a_log_of_another_robot_is_refused(tmp_path, capsys):
    run = experiment.run_experiment(config.build(controller="classic"), tmp_path / "acrobot")
    other = load_robot("acrobot").model_dump(mode="json")
    other["name"] = "bigger"
    other["geometry"]["exit_points_m"] = [[2 * x, 2 * y, z + 0.5] for x, y, z in other["geometry"]["exit_points_m"]]
    path = tmp_path / "bigger.yaml"
    path.write_text(yaml.safe_dump(other))
    assert "another robot" in _invoke_bad(tmp_path, capsys, [run.out_dir], robot=str(path))


def test_a_missing_log_and_a_bad_option_are_one_line_errors(tmp_path, capsys):
    assert "no such log" in _invoke_bad(tmp_path, capsys, [tmp_path / "nothing.mcap"])
    assert run_app(["identify", "x.mcap", "--out", str(tmp_path / "o.yaml"), "--start-prior", "some"]) == 2
    assert "--start-prior" in capsys.readouterr().err


def test_logs_with_different_tag_poses_are_refused(tmp_path):
    a = experiment.run_experiment(config.build(controller="classic"), tmp_path / "a")
    cfg = config.build(controller="classic")
    data = cfg.model_dump(mode="json")
    data["task"]["tag_pose_base"][0] += 0.01
    data["task"]["goal_platform_pose"][0] += 0.01
    b = experiment.run_experiment(config.RunConfig.model_validate(data), tmp_path / "b")
    with pytest.raises(InputError, match="one fixed tag"):
        identify(
            [load_log(a.out_dir, load_robot("acrobot")), load_log(b.out_dir, load_robot("acrobot"))],
            load_robot("acrobot"),
        )
