"""The goto excitation (``identify --excite``): operator moves whose logs calibrate the robot.

An operator move's log carries the sensors a calibration reads (``/cdpr/winches``,
``/camera/tag``); the excitation visits its poses with one goto move, dwelling
at each, from the home it records as its known start; identify meets the
issue's targets on such a log.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cdprctl.cli.app import run_app
from cdprctl.errors import InputError
from cdprctl.geometry import se3
from cdprctl.identify.believed import believed_robot, lengths_set_at
from cdprctl.identify.excite import excitation_move, run_excitation
from cdprctl.identify.logdata import load_log
from cdprctl.identify.output import truth_errors
from cdprctl.identify.solve import identify
from cdprctl.runlog import read_messages
from cdprctl.runner import moves, session
from cdprctl.settings import config
from cdprctl.settings.profiles import load_perturbation, load_robot, load_task

GEOMETRIC = {"encoders": {"reads": "geometric", "offset_m": 0.0, "noise_m": 0.0}}


def test_a_goto_log_has_the_winch_readings_and_tag_measurements_a_calibration_reads(tmp_path):
    cfg = config.build(adapter="sim").with_adapter_settings("sim", {"encoders": {"reads": "geometric"}})
    result = session.run_move(session.prepare_goto(cfg, "goal"), out=tmp_path / "m")
    msgs = read_messages(tmp_path / "m" / "log.mcap")
    periods = result.iterations + 1  # the last period reads the sensors, then ends the move
    winches, tags, truth = msgs["/cdpr/winches"], msgs["/camera/tag"], msgs["/sim/truth"]
    assert len(winches) == periods and len(truth) == periods
    # every period's reading: the lengths the move read (its /cdpr/motion), at the period's time
    for w, m in zip(winches, msgs["/cdpr/motion"]):
        assert w["t"] == pytest.approx(m["t"]) and w["stamp"] == pytest.approx(m["t"])
        np.testing.assert_allclose(w["lengths"], m["lengths"], atol=1e-12)
    # the simulated encoders read the true lengths (geometric, no offset or noise), at the truth's times
    for w, s in zip(winches, truth):
        assert w["t"] == s["t"]
        np.testing.assert_allclose(w["lengths"], s["cable_lengths"], atol=1e-12)
    # a measurement each period the tag is in view, the true view within the simulated noise
    assert 0 < len(tags) <= periods
    by_t = {round(s["t"], 9): s for s in truth}
    pTc = se3.pose_to_matrix(cfg.robot.camera.hand_eye)
    bTo = se3.pose_to_matrix(cfg.task.tag_pose_base)
    from cdprctl.identify.logdata import pose_matrix

    for g in tags[:: max(1, len(tags) // 10)]:
        true_bTp = pose_matrix(by_t[round(g["stamp"], 9)]["platform_pose"])
        cTo_true = se3.inverse(true_bTp @ pTc) @ bTo
        d = np.linalg.norm(pose_matrix(g["tag_pose_camera"])[:3, 3] - cTo_true[:3, 3])
        assert d < 0.01 * cTo_true[2, 3]
    # the log reads as calibration samples, each paired with its true pose
    samples = load_log(tmp_path / "m", cfg.robot)
    assert samples.n == len(tags) and samples.truth is not None and samples.bTp_start is not None


def test_a_move_without_a_log_takes_no_tag_measurement(monkeypatch):
    cfg = config.build(adapter="sim")
    prepared = session.prepare_goto(cfg, "goal")
    from cdprctl_adapters.sim.camera import SimCamera

    calls = []
    original = SimCamera.measure
    monkeypatch.setattr(SimCamera, "measure", lambda self: calls.append(1) or original(self))
    result = session.run_move(prepared)
    assert result.status == "done" and len(calls) == 1  # the pose after the stop, nothing per period


def test_the_excitation_move_is_goto_segments_with_dwells_under_its_limits():
    robot, task = load_robot("acrobot"), load_task("paper")
    dt = task.dt_s
    start = se3.pose_to_matrix(task.initial_platform_pose)
    poses = [[0.0, 0.0, 0.4, 0.0, 0.0, 10.0], [0.1, -0.05, 0.35, 5.0, -5.0, 0.0]]
    plan = excitation_move(robot, dt, start, poses, dwell_s=0.5, speed_m_s=0.1, accel_m_s2=0.2)
    hold = round(0.5 / dt)
    assert plan.kind == "excitation" and not plan.settle
    assert plan.peak_speed_m_s <= 0.1 + 1e-9 and plan.peak_accel_m_s2 <= 0.2 + 1e-9
    # the lengths are the robot's at the planned poses, continuous from the start
    cables = moves.cable_geometry(robot)
    np.testing.assert_allclose(plan.lengths, np.array([cables.lengths(T) for T in plan.poses]), atol=1e-12)
    # a dwell at the start and at each pose: the lengths held for hold periods there
    still = np.flatnonzero(np.abs(plan.velocities).max(axis=1) == 0.0)
    assert still[:hold].tolist() == list(range(hold))
    for goal in poses:
        hits = np.flatnonzero([moves.pose_error(T, se3.pose_to_matrix(goal))[0] < 1e-12 for T in plan.poses])
        assert len(hits) == hold + 1
    # the two legs take what plan_goto takes under these limits
    fast = robot.model_copy(
        update={"motion": robot.motion.model_copy(update={"goto_speed_m_s": 0.1, "goto_accel_m_s2": 0.2})}
    )
    T = [start] + [se3.pose_to_matrix(p) for p in poses]
    legs = sum(moves.plan_goto(fast, dt, a, b).duration_s for a, b in zip(T[:-1], T[1:]))
    assert plan.duration_s == pytest.approx(legs + 3 * hold * dt)


@pytest.fixture(scope="module")
def goto_excitation(tmp_path_factory):
    """Seed 1 of the targets (benchmarks/identify_targets.py): V2-believed ACROBOT, lengths set at the home,
    the default goto excitation (24 poses, 2 s dwells)."""
    truth, task = load_robot("acrobot"), load_task("paper")
    bel = believed_robot(truth, "acrobot", load_perturbation("V2"), task, 1, sim_settings=GEOMETRIC)
    bel = lengths_set_at(bel, truth, se3.pose_to_matrix(task.initial_platform_pose))
    out = tmp_path_factory.mktemp("goto-excite")
    folders = run_excitation(bel, task, 24, out, seed=1)
    return bel, truth, task, out, folders


def test_a_goto_excitation_identifies_a_v2_believed_robot_in_simulation(goto_excitation):
    bel, truth, task, out, folders = goto_excitation
    summary = json.loads((out / "excitation.json").read_text())
    assert summary["by"] == "goto" and len(summary["poses"]) == 24 and summary["runs"][0]["status"] == "done"
    assert summary["robot_time_s"] <= 120 and summary["visibility_hand_eye"] == "the camera's view from the home"
    assert folders == [out / "excite"]
    move = json.loads((out / "excite" / "move.json").read_text())
    np.testing.assert_allclose(move["known_start_pose"], task.initial_platform_pose, atol=1e-12)
    samples = load_log(folders[0], bel)
    np.testing.assert_allclose(samples.bTp_start, se3.pose_to_matrix(task.initial_platform_pose), atol=1e-12)
    res = identify([samples], bel)
    e = truth_errors(res, bel, truth)
    assert e["exit_rms_mm_before"] > 4.0 and e["hand_eye_deg_before"] > 12.0
    assert e["exit_rms_mm_after"] <= 1.0 and e["anchor_rms_mm_after"] <= 1.0
    assert e["hand_eye_mm_after"] <= 1.0 and e["hand_eye_deg_after"] <= 0.2


def test_a_move_logs_known_start_is_the_one_its_move_json_states(goto_excitation, tmp_path):
    bel, truth, task, out, folders = goto_excitation
    log = tmp_path / "log.mcap"
    log.write_bytes((folders[0] / "log.mcap").read_bytes())
    # the log alone: its start is the pose the believed lengths fitted (the home: the lengths were set there)
    fitted = load_log(log, bel).bTp_start
    assert fitted is not None and moves.pose_error(fitted, se3.pose_to_matrix(task.initial_platform_pose))[0] < 1e-9
    (tmp_path / "move.json").write_text(json.dumps({"known_start_pose": [0, 0, 0.4, 0, 0, 0]}))
    np.testing.assert_allclose(load_log(log, bel).bTp_start, se3.pose_to_matrix([0, 0, 0.4, 0, 0, 0]))
    (tmp_path / "move.json").write_text(json.dumps({"known_start_pose": [0, 0, "x"]}))
    with pytest.raises(InputError, match="known_start_pose"):
        load_log(log, bel)


def test_the_goto_excitation_refuses_a_platform_away_from_its_home(tmp_path):
    truth, task = load_robot("acrobot"), load_task("paper")
    # the simulated platform starts at its run's task's initial pose: 5 mm from the home the excitation expects,
    # more than the start prior's σ (1 mm) allows
    away = task.model_copy(
        update={"initial_platform_pose": [task.initial_platform_pose[0] + 0.005, *task.initial_platform_pose[1:]]}
    )
    with pytest.raises(InputError, match="initial pose"):
        run_excitation(
            truth,
            task,
            4,
            tmp_path / "x",
            robot_changes=lambda cfg: cfg.model_copy(update={"task": away}),
        )
    assert not (tmp_path / "x").exists()


def test_identify_excite_cli_goto_and_its_bad_options(tmp_path, capsys):
    out = tmp_path / "ex"
    code = run_app(["identify", "--excite", "--poses", "3", "--dwell", "0.2", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "excitation complete" in captured.out and f"cdprctl identify {out / 'excite'}" in captured.out
    summary = json.loads((out / "excitation.json").read_text())
    assert summary["dwell_s"] == 0.2 and summary["robot_time_s"] > 0
    assert (out / "excite" / "log.mcap").is_file() and (out / "excite" / "config.yaml").is_file()
    assert run_app(["identify", "--excite", "--excite-by", "jog", "--out", str(tmp_path / "a")]) == 2
    assert "--excite-by" in capsys.readouterr().err
    assert run_app(["identify", "--excite", "--excite-speed", "0.5", "--out", str(tmp_path / "b")]) == 2
    assert "--excite-speed" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_identify_reads_a_goto_excitation_folder(goto_excitation, tmp_path, capsys):
    bel, truth, task, out, folders = goto_excitation
    import yaml

    believed = tmp_path / "believed.yaml"
    believed.write_text(yaml.safe_dump(bel.model_dump(mode="json")))
    target = tmp_path / "identified.yaml"
    code = run_app(
        ["identify", str(folders[0]), "--robot", str(believed), "--out", str(target), "--max-samples", "300"]
    )
    assert code == 0, capsys.readouterr().err
    assert Path(target).is_file() and (tmp_path / "identify.json").is_file()


def test_identify_warns_that_the_hil_drives_count_paid_out_cable(tmp_path, capsys):
    from cdprctl.runlog import RunLog

    path = tmp_path / "hil.mcap"
    with RunLog(path, config_yaml=config.build(adapter="hil").to_yaml()) as log:
        for k in range(20):
            log.winches(0.05 * k, stamp=0.05 * k, lengths=np.full(8, 1.0), velocities=np.zeros(8))
            log.tag(0.05 * k, stamp=0.05 * k, tag_id=0, cTo=np.eye(4), center_xy=[0, 0], center_px=[319.5, 239.5])
    assert run_app(["identify", str(path), "--out", str(tmp_path / "o.yaml")]) == 2  # one pose: refused
    err = capsys.readouterr().err
    assert "hil robot's emulated drives count the cable their drums paid out" in err and "one pose" in err


def test_a_goto_excitation_runs_on_the_hil_drives_and_its_log_reads_as_samples(tmp_path, capsys):
    out = tmp_path / "hil"
    code = run_app(["identify", "--excite", "--adapter", "hil", "--poses", "3", "--dwell", "0.2", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    move = json.loads((out / "excite" / "move.json").read_text())
    assert move["status"] == "done" and move["clipped_commands"] == 0
    msgs = read_messages(out / "excite" / "log.mcap")
    assert len(msgs["/cdpr/winches"]) == move["iterations"] + 1 and msgs["/can/frames"]
    assert len(msgs["/camera/tag"]) == len(msgs["/cdpr/winches"])  # the poses show the tag, and so does the way
    task = load_task("paper")
    samples = load_log(out / "excite", load_robot("acrobot"))
    np.testing.assert_allclose(samples.bTp_start, se3.pose_to_matrix(task.initial_platform_pose), atol=1e-12)
    # the drives' tensions (0x6077) are in the move's log, as the plant's are in its truth, within 0.01 N steps
    assert samples.tensions is not None and np.isfinite(samples.tensions).all()
    truth = msgs["/sim/truth"]
    assert all("tensions" in m and "free_lengths" in m for m in truth)
    by_t = {round(m["t"], 9): m["tensions"] for m in truth}
    compared = 0
    for w in msgs["/cdpr/winches"][1:]:  # a reading is of the previous period's SYNC: compare with that truth
        before = by_t.get(round(w["stamp"], 9))
        if before is not None:
            np.testing.assert_allclose(w["tensions"], before, atol=0.0051)  # 0x6077's step: 0.01 N
            compared += 1
    assert compared > len(truth) // 2


def test_the_calibration_page_runs_in_simulation_a_believed_profile_and_lengths_set_at_the_home(tmp_path, cli):
    """docs/identify.md's first two commands: ``profiles believed`` (V2-like model errors, seeded) and
    ``hw set-lengths --adapter sim``, whose encoder offsets are those homing at the initial pose gives."""
    believed, lab = tmp_path / "BELIEVED.yaml", tmp_path / "lab.yaml"
    code, out, err = cli(
        "profiles", "believed", "--from", "acrobot", "--perturbation", "V2", "--seed", "3", "-w", believed
    )
    assert code == 0, err
    truth, task = load_robot("acrobot"), load_task("paper")
    bel = load_robot(believed)
    want = believed_robot(truth, "acrobot", load_perturbation("V2"), task, 3)
    np.testing.assert_array_equal(bel.geometry.exit_points_m, want.geometry.exit_points_m)
    np.testing.assert_array_equal(bel.camera.hand_eye, want.camera.hand_eye)
    # the model errors are V2's size: every point 5 mm off the truth, the hand-eye 0.05 m off
    moved = np.linalg.norm(np.array(bel.geometry.anchor_points_m) - truth.geometry.anchor_points_m, axis=1)
    np.testing.assert_allclose(moved, 0.005, rtol=1e-9)
    assert bel.adapters["sim"].truth == "acrobot" and bel.adapters["sim"].encoders.reads == "geometric"
    assert cli("profiles", "believed", "-w", believed)[0] == 2  # exists: --force to replace it

    code, out, err = cli(
        "hw", "set-lengths", "--pose", "initial", "--robot", believed, "--adapter", "sim", "--write", lab
    )
    assert code == 0, err
    offsets = np.array(load_robot(lab).adapters["sim"].encoders.offset_m)
    # what homing at the initial pose gives: the believed model's lengths there minus the true ones
    bTp = se3.pose_to_matrix(task.initial_platform_pose)
    a_t, b_t = np.array(truth.geometry.exit_points_m), np.array(truth.geometry.anchor_points_m)
    a_b, b_b = np.array(bel.geometry.exit_points_m), np.array(bel.geometry.anchor_points_m)

    def lengths(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.linalg.norm(a - (bTp[:3, :3] @ b.T).T - bTp[:3, 3], axis=1)

    np.testing.assert_allclose(offsets, lengths(a_b, b_b) - lengths(a_t, b_t), atol=1e-12)
    np.testing.assert_allclose(offsets, lengths_set_at(bel, truth, bTp).adapters["sim"].encoders.offset_m, atol=1e-12)
    # the lengths the simulated encoders now read fit the believed model at the home: an operator move may start
    prep = session.prepare_goto(config.build(robot=str(lab), adapter="sim"), "goal")
    assert np.abs(se3.matrix_to_pose(prep.start)[:3] - task.initial_platform_pose[:3]).max() < 1e-6
