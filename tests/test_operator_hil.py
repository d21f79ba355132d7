"""The operator's session on the hil robot (emulated CiA 402 drives, simulated camera, CAN on a virtual bus).

The hil robot is kept between commands in a state file (adapters.hil.state_file),
powers on unhomed (every drive at 0 counts), and is driven through the real
winch backend by the same commands as ACROBOT: set-lengths, goto, jog.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from cdprctl import adapter
from cdprctl.geometry import se3
from cdprctl.runlog import read_messages
from cdprctl.runner import moves, session
from cdprctl.runner.loop import StopRequest
from cdprctl.settings import config
from cdprctl.settings.profiles import load_robot, shipped_dir
from cdprctl_adapters.canopen.cia402 import State
from cdprctl_adapters.canopen.winches import can_frames

TASK = config.build().task
T_INIT = se3.pose_to_matrix(TASK.initial_platform_pose)
T_GOAL = se3.pose_to_matrix(TASK.goal_platform_pose)
LIMIT = 0.2  # the experiment's cable speed limit (cables.max_speed_m_s, drives' speed_limit_m_s)
COUNTS_PER_M = 10 * 4096 / (2 * np.pi * 0.02)


def hil_profile(tmp_path: Path, **hil) -> Path:
    """ACROBOT with a hil robot that is kept in tmp_path/state.json and powers on unhomed."""
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["adapters"]["hil"] = {"kind": "hil", "state_file": str(tmp_path / "state.json"), "homed": False, **hil}
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def state_pose(tmp_path: Path) -> np.ndarray:
    return np.array(json.loads((tmp_path / "state.json").read_text())["platform_pose"])


def motion_log(out: Path) -> dict:
    """The move's log after checking every command against the limit, in the log and in the RPDO frames."""
    msgs = read_messages(out / "log.mcap")
    for c in msgs["/cdpr/motion"]:
        assert max(abs(v) for v in c["cable_velocity_cmd"]) <= LIMIT + 1e-12
    targets = [
        struct.unpack("<Hi", bytes.fromhex(f["data"]))[1]
        for f in can_frames(msgs)
        if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x27F
    ]
    assert targets and max(map(abs, targets)) <= int(LIMIT * COUNTS_PER_M)
    return msgs


@pytest.mark.slow
def test_set_lengths_then_goto_goal_and_back_returns_to_the_start(tmp_path, cli, capsys):
    robot = hil_profile(tmp_path)
    # unhomed: the lengths read fit no pose, so a move is refused until they are set
    code, _, err = cli("hw", "goto", "--robot", robot, "-a", "hil", "--pose", "goal")
    assert code == 2 and "set-lengths" in err and len(err.strip().splitlines()) == 1

    set_robot = tmp_path / "robot-set.yaml"
    code, out, err = cli("hw", "set-lengths", "--robot", robot, "-a", "hil", "--pose", "initial", "--write", set_robot)
    assert code == 0, err
    written = load_robot(set_robot)  # a full, valid robot profile
    offsets = np.array([d.length_offset_m for d in written.adapters["hil"].drives])
    geometry = session.cable_geometry(config.build(robot=str(set_robot), adapter="hil"))
    np.testing.assert_allclose(offsets, geometry.lengths(T_INIT), atol=1e-12)  # drives at 0 counts at power-on
    assert "moved mm" in out and "1087.589" in out

    code, out, err = cli("hw", "goto", "--robot", set_robot, "-a", "hil", "--pose", "goal", "--out", tmp_path / "g1")
    assert code == 0, out + err
    d, a = moves.pose_error(state_pose(tmp_path), T_GOAL)
    assert d < 1e-3 and a < 0.1
    msgs = motion_log(tmp_path / "g1")
    summary = json.loads((tmp_path / "g1" / "move.json").read_text())
    assert summary["status"] == "done" and summary["max_command_m_s"] < 1.5 * written.motion.goto_speed_m_s
    assert "pose (camera)" in out and "pose (truth )" in out
    assert len(msgs["/cdpr/motion"]) == summary["iterations"]

    code, out, err = cli(
        "hw", "goto", "--robot", set_robot, "-a", "hil", "--pose", "initial", "--out", tmp_path / "g2", "--json"
    )
    assert code == 0, out + err
    d, a = moves.pose_error(state_pose(tmp_path), T_INIT)
    round_trip = f"round trip: {d * 1000:.3f} mm, {a:.4f} deg from the start (truth)"
    assert d < 1e-3 and a < 0.1
    summary = json.loads(out)
    assert summary["pose_error_truth"]["position_m"] == pytest.approx(d, abs=1e-9)
    motion_log(tmp_path / "g2")

    # a plan through a pose outside the SFW is refused and nothing moves (the goal itself is feasible)
    before = state_pose(tmp_path)
    code, out, err = cli("hw", "goto", "--robot", set_robot, "-a", "hil", "--pose", "0,0,0.35,0,0,120")
    assert code == 2 and "--pose" in err and "static feasible workspace" in err and "waypoint" in err
    assert len(err.strip().splitlines()) == 1 + 0 * len(out)
    np.testing.assert_array_equal(state_pose(tmp_path), before)
    with capsys.disabled():
        print(round_trip)


def test_set_lengths_refusals(tmp_path, cli):
    robot = hil_profile(tmp_path)
    shipped = shipped_dir("robot") / "acrobot.yaml"
    cases = [
        (["--pose", "initial", "--write", shipped, "--force"], "--write", "shipped profile"),
        (["--pose", "1,2,3", "--write", tmp_path / "a.yaml"], "--pose", "not a pose"),
        (
            ["--pose", "0.107,-0.026,0.35,0,0,90", "--write", tmp_path / "a.yaml"],
            "--pose",
            "outside the static feasible workspace",
        ),
        (["--pose", "initial", "--write", robot], "--write", "exists; use --force"),
    ]
    for args, field, text in cases:
        code, out, err = cli("hw", "set-lengths", "--robot", robot, "-a", "hil", *args)
        assert code == 2 and field in err and text in err, err
        assert len(err.strip().splitlines()) == 1 and out == ""
    assert not (tmp_path / "a.yaml").exists() and not (tmp_path / "state.json").exists()
    # a camera backend has no lengths to set (sim has: its encoders, tests/test_identify_excite.py)
    code, _, err = cli("hw", "set-lengths", "-a", "v4l", "--pose", "initial", "--write", tmp_path / "b" / "a.yaml")
    assert code == 2 and "--adapter" in err and not (tmp_path / "b").exists()


def test_a_rehearsal_profile_keeps_its_state_beside_it_whatever_the_current_folder(tmp_path, cli, monkeypatch):
    """``profiles new --adapter hil``: state_file and homed set, the state file in the profile's folder
    (created), read from there when the commands run elsewhere."""
    profile = tmp_path / "lab" / "rehearsal.yaml"
    code, out, err = cli("profiles", "new", "--from", "acrobot", "--adapter", "hil", "--write", profile)
    assert code == 0, err
    hil = load_robot(profile).adapters["hil"]
    assert hil.state_file == str(tmp_path / "lab" / "rehearsal-hil-state.json") and hil.homed is False
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    code, out, err = cli("hw", "check", "-a", "hil", "-r", profile)
    assert code == 0, err
    code, out, err = cli(
        "hw", "set-lengths", "-a", "hil", "-r", profile, "--pose", "initial", "--write", "lab2/today.yaml"
    )
    assert code == 0, err
    assert (tmp_path / "lab" / "rehearsal-hil-state.json").is_file() and list(elsewhere.iterdir()) == [
        elsewhere / "lab2"
    ]
    # unhomed drives read 0 m: set-lengths moved every offset by the whole cable length
    assert "wrote lab2/today.yaml" in out
    today = load_robot(elsewhere / "lab2" / "today.yaml").adapters["hil"]
    assert today.state_file == hil.state_file and min(d.length_offset_m for d in today.drives) > 0.9


def _homed_cfg(tmp_path: Path, **hil) -> config.RunConfig:
    cfg = config.build(adapter="hil")
    return cfg.with_adapter_settings("hil", {"state_file": str(tmp_path / "state.json"), **hil})


def _drive_states(backend) -> list[State]:
    return [dr.state for dr, _ in backend.truth.__self__.drives]


def _keep_backends(monkeypatch) -> list:
    made = []
    create = adapter.create

    def keep(*a, **k):
        made.append(create(*a, **k))
        return made[-1]

    monkeypatch.setattr(adapter, "create", keep)
    return made


def test_a_stop_request_ends_a_goto_with_a_safe_stop(tmp_path, monkeypatch):
    made = _keep_backends(monkeypatch)
    cfg = _homed_cfg(tmp_path)
    stop = StopRequest()

    def on_step(p):
        if p.k == 40:
            stop.reason = "SIGINT"

    result = session.run_move(session.prepare_goto(cfg, "goal"), out=tmp_path / "m", stop=stop, on_step=on_step)
    assert result.status == "aborted" and result.interrupted and "SIGINT" in result.stop_reason
    assert result.iterations == 41
    assert len(made) == 2  # one to read the lengths for the plan, one for the move
    assert all(s is not State.OPERATION_ENABLED for s in _drive_states(made[-1]))
    msgs = read_messages(tmp_path / "m" / "log.mcap")  # finalized and readable
    assert any("stop: aborted" in m["message"] for m in msgs["/log"])
    # the state file holds where the stop left the robot: part of the way
    d, _ = moves.pose_error(state_pose(tmp_path), T_INIT)
    assert 1e-3 < d < 0.2


def test_a_drive_fault_ends_a_goto_with_a_safe_stop(tmp_path, monkeypatch, cli):
    robot = hil_profile(tmp_path, homed=True, faults=[{"kind": "emcy", "node_id": 3, "at_s": 1.0}])
    made = _keep_backends(monkeypatch)
    code, out, err = cli("hw", "goto", "--robot", robot, "-a", "hil", "--pose", "goal", "--out", tmp_path / "f")
    assert code == 1, err
    assert "aborted" in out and "safety stop" in out and "EMCY" in out
    assert all(s is not State.OPERATION_ENABLED for s in _drive_states(made[-1]))
    summary = json.loads((tmp_path / "f" / "move.json").read_text())
    assert summary["status"] == "aborted" and summary["duration_s"] <= 1.2


@pytest.mark.slow
def test_sigint_stops_a_goto_process(tmp_path):
    robot = hil_profile(tmp_path, homed=True)
    out = tmp_path / "g"
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cdprctl",
            "hw",
            "goto",
            "--robot",
            str(robot),
            "-a",
            "hil",
            "--pose",
            "goal",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / "log.mcap").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    summary = json.loads((out / "move.json").read_text())
    assert summary["status"] == "aborted" and "SIGINT" in summary["stop_reason"]
    read_messages(out / "log.mcap")


@pytest.mark.slow
def test_jog_an_axis_and_a_cable(tmp_path, cli):
    robot = hil_profile(tmp_path, homed=True)
    code, out, err = cli(
        "hw",
        "jog",
        "--robot",
        robot,
        "-a",
        "hil",
        "--axis",
        "x",
        "--frame",
        "base",
        "--velocity",
        "0.01",
        "--duration",
        "1",
        "--out",
        tmp_path / "j",
    )
    assert code == 0, err
    moved = state_pose(tmp_path)[:3, 3] - T_INIT[:3, 3]
    assert 0.005 < moved[0] < 0.011 and abs(moved[1]) < 1e-3 and abs(moved[2]) < 1e-3
    motion_log(tmp_path / "j")
    code, _, err = cli(
        "hw", "jog", "--robot", robot, "-a", "hil", "--cable", "2", "--velocity", "-0.005", "--duration", "0.5"
    )
    assert code == 0, err
    for args, field in (
        (["--cable", "2", "--velocity", "0.5"], "--velocity"),
        (["--axis", "x", "--velocity", "0.01", "--duration", "2.5"], "--duration"),
        (["--axis", "q", "--velocity", "0.01"], "--axis"),
        (["--velocity", "0.01"], "--cable/--axis"),
        (["--cable", "9", "--velocity", "0.01"], "--cable"),
        (["--axis", "z", "--velocity", "0.5", "--frame", "base"], "--velocity"),
        (["--axis", "z", "--velocity", "0.01", "--out", tmp_path / "j"], "--out"),
    ):
        code, _, err = cli("hw", "jog", "--robot", robot, "-a", "hil", *args)
        assert code == 2 and field in err and len(err.strip().splitlines()) == 1, (args, err)


def test_wall_clock_stamps_the_log_with_unix_time(tmp_path, cli):
    robot = hil_profile(tmp_path, homed=True)
    before = time.time_ns()
    code, _, err = cli(
        "hw",
        "jog",
        "--robot",
        robot,
        "-a",
        "hil",
        "--axis",
        "z",
        "--velocity",
        "0.005",
        "--duration",
        "0.2",
        "--wall-clock",
        "--out",
        tmp_path / "w",
    )
    after = time.time_ns()
    assert code == 0, err
    from mcap.reader import make_reader

    with open(tmp_path / "w" / "log.mcap", "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    assert times and before <= min(times) and max(times) <= after + 10**9
    summary = json.loads((tmp_path / "w" / "move.json").read_text())
    assert before <= summary["start_time_unix_ns"] <= after
    assert str(summary["start_time_unix_ns"]) in (tmp_path / "w" / "config.yaml").read_text()
    code, _, err = cli("hw", "jog", "-a", "sim", "--axis", "z", "--velocity", "0.005", "--wall-clock")
    assert code == 2 and "--wall-clock" in err


def test_run_records_its_start_time_only_on_a_wall_clock(tmp_path):
    from cdprctl.runner import experiment

    cfg = config.build(adapter="hil").with_adapter_settings("hil", {"wall_clock": True})
    cfg = cfg.model_copy(
        update={"task": cfg.task.model_copy(update={"stop": cfg.task.stop.model_copy(update={"timeout_s": 0.3})})}
    )
    before = time.time_ns()
    out = experiment.run_experiment(cfg, tmp_path / "r")
    assert before <= out.metrics["start_time_unix_ns"] <= time.time_ns()
    assert f"start_time_unix_ns: {out.metrics['start_time_unix_ns']}" in (tmp_path / "r" / "config.yaml").read_text()
    sim = experiment.run_experiment(cfg.model_copy(update={"adapter": "sim"}), tmp_path / "s")
    assert "start_time_unix_ns" not in sim.metrics
    assert "start_time" not in (tmp_path / "s" / "config.yaml").read_text()


@pytest.mark.slow
def test_run_goto_start_brings_the_platform_to_the_initial_pose_first(tmp_path, cli):
    robot = hil_profile(tmp_path, homed=True)
    code, _, err = cli("hw", "goto", "--robot", robot, "-a", "hil", "--pose", "goal")
    assert code == 0, err
    code, out, err = cli("run", "--robot", robot, "-a", "hil", "--goto-start", "--out", tmp_path / "r")
    assert "at the initial pose" in err
    assert code == 0 and "converged" in out, out + err


@pytest.mark.slow
def test_a_session_survives_a_run_that_left_cables_slack(tmp_path, capsys):
    """run (classic, V1: two cables slack by centimetres) → hw check → hw goto --pose initial → run --goto-start."""
    from cdprctl.cli.app import run_app

    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["adapters"]["hil"]["state_file"] = str(tmp_path / "state.json")  # homed, elastic: the defaults
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(data, sort_keys=False))
    common = ["--robot", str(robot), "--adapter", "hil"]
    assert run_app(["run", *common, "--controller", "classic", "-p", "V1", "--yes", "--out", str(tmp_path / "r1")]) == 0
    free = np.array(json.loads((tmp_path / "state.json").read_text())["free_lengths"])
    cables = moves.cable_geometry(load_robot(str(robot)))
    slack = free - cables.lengths(state_pose(tmp_path))  # the truth: paid out beyond the geometric length
    slack_cables = [int(i) + 1 for i in np.flatnonzero(slack > 1e-3)]
    assert slack_cables  # the run did leave cables slack
    capsys.readouterr()
    assert run_app(["hw", "check", *common]) == 0
    out = capsys.readouterr().out
    assert "the lengths fit no rigid pose" in out and "hw goto --pose initial" in out
    import re

    named = {int(c): float(mm) for c, mm in re.findall(r" (\d) \(0\.00 N, ([\d.]+) mm slack\)", out)}
    assert sorted(named) == slack_cables  # the slack cables, by the drives' tensions
    for i in slack_cables:  # their slack as the truth has it (within the taut cables' stretch and the rounding)
        assert named[i] == pytest.approx(slack[i - 1] * 1000, abs=0.3)
    assert run_app(["hw", "goto", *common, "--pose", "initial", "--yes"]) == 0
    assert "reeled in first" in capsys.readouterr().err
    d, a = moves.pose_error(state_pose(tmp_path), T_INIT)
    assert d < 1e-3 and a < 0.05
    assert run_app(["hw", "check", *common]) == 0
    assert "platform: the lengths fit [" in capsys.readouterr().out
    # the same state again: a run straight after it starts with --goto-start
    assert run_app(["run", *common, "-p", "V1", "--yes", "--out", str(tmp_path / "r2")]) == 0
    assert run_app(["run", *common, "--goto-start", "--yes", "--out", str(tmp_path / "r3")]) == 0
