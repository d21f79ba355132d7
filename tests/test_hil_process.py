"""The hil robot's emulated drives in a process of their own (``adapters.hil.drive_process``), on a bus between processes.

The bus (:mod:`cdprctl_adapters.canopen.multicast`): frames between two buses
of one group, each bus's own frames dropped or echoed as its own, and two
groups on one port kept apart. The drives' process: a lock-stepped run and a
move with it end where the same run with the drives in this process ends; a
timed fault ends in the safe stop; a killed drive process is a safety stop
naming it; a Ctrl-C to the whole process group leaves the drives alive for
the stop; a killed run's drives' process ends by itself; nothing is left
running (tests/conftest.py no_leaks checks it too).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest
from test_hil import (
    _set,
    assert_safe_stop_within_one_period,
    capture_backends,
    checked_log,
    fault_time,
    hil_cfg,
    robot_file,
    rpdos,
)

from cdprctl import adapter
from cdprctl.runlog import read_messages
from cdprctl.runner import experiment
from cdprctl_adapters.canopen.drive_process import DriveProcess
from cdprctl_adapters.canopen.multicast import ProcessBus, fresh_group
from cdprctl_adapters.canopen.winches import can_frames

# ----------------------------------------------------------------------- the bus


def test_a_process_bus_hears_the_others_and_knows_its_own_frames():
    group, port = fresh_group()
    echoing, plain = ProcessBus(group, port, receive_own_messages=True), ProcessBus(group, port)
    try:
        echoing.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        echo, heard = echoing.recv(1.0), plain.recv(1.0)
        assert echo is not None and not echo.is_rx and echo.arbitration_id == 0x181
        assert heard is not None and heard.is_rx and bytes(heard.data) == b"\x01\x02"
        plain.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        assert plain.recv(0.1) is None  # its own frame, without receive_own_messages: dropped
        got = echoing.recv(1.0)
        assert got is not None and got.is_rx and got.arbitration_id == 0x701
    finally:
        echoing.shutdown()
        plain.shutdown()


def test_a_process_bus_echoes_only_the_ids_asked_for():
    group, port = fresh_group()
    bus, peer = ProcessBus(group, port, receive_own_messages=True), ProcessBus(group, port)
    bus.echo_ids = {0x77F}
    try:
        for can_id in (0x201, 0x77F):
            bus.send(can.Message(arbitration_id=can_id, data=b"\x05", is_extended_id=False))
        echo = bus.recv(1.0)
        assert echo is not None and echo.arbitration_id == 0x77F and not echo.is_rx
        assert bus.recv(0.1) is None
        assert [peer.recv(1.0).arbitration_id for _ in range(2)] == [0x201, 0x77F]  # the bus carried both
    finally:
        bus.shutdown()
        peer.shutdown()


def test_two_groups_on_one_port_never_hear_each_other():
    group, port = fresh_group()
    other = "239.0.0.7" if group != "239.0.0.7" else "239.0.0.8"
    a, b = ProcessBus(group, port), ProcessBus(other, port)
    try:
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert b.recv(0.2) is None
    finally:
        a.shutdown()
        b.shutdown()


# -------------------------------------------------------------- the drives' process


def test_a_drive_process_setting_neither_true_false_nor_auto_exits_2_naming_it(tmp_path, cli):
    robot = robot_file(tmp_path, _set(["hil", "drive_process"], "sometimes"))
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--out", tmp_path / "out")
    assert code == 2, err
    assert "adapters.hil.drive_process: 'sometimes' is none of true, false, auto" in err, err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_drive_process_true_is_kept_in_the_run_config_and_false_left_out():
    assert hil_cfg(drive_process=True).robot.adapters["hil"].model_dump()["drive_process"] is True
    assert hil_cfg(drive_process="auto").robot.adapters["hil"].model_dump()["drive_process"] == "auto"
    assert "drive_process" not in hil_cfg().robot.adapters["hil"].model_dump()  # false, the default


def truth_poses(out) -> np.ndarray:
    """Every true platform pose of the run: position and quaternion."""
    poses = [m["platform_pose"] for m in read_messages(out.log_path)["/sim/truth"]]
    return np.array([[*(p["position"][k] for k in "xyz"), *(p["orientation"][k] for k in "xyzw")] for p in poses])


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    """The same lock-stepped 1 s hil run with the drives in this process and in their own."""
    root = tmp_path_factory.mktemp("hil-process")
    outs = {}
    for where in (False, True):
        cfg = hil_cfg(drive_process=where)
        cfg.task.stop.timeout_s = 1.0
        outs[where] = experiment.run_experiment(cfg, root / f"drive-process-{where}")
    return outs


def test_drives_in_their_own_process_move_the_robot_as_in_this_one(short_runs):
    here, apart = short_runs[False], short_runs[True]
    assert apart.metrics["status"] == here.metrics["status"] == "timeout"
    assert apart.metrics["iterations"] == here.metrics["iterations"] == 20
    a, b = truth_poses(here), truth_poses(apart)
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-9
    assert np.abs(a[-1] - a[0]).max() > 1e-3  # it moved
    la = [w["lengths"] for w in read_messages(here.log_path)["/cdpr/winches"]]
    lb = [w["lengths"] for w in read_messages(apart.log_path)["/cdpr/winches"]]
    assert np.abs(np.array(la) - np.array(lb)).max() < 1e-9  # the encoders the backend read, over the bus


def test_the_process_bus_is_logged_both_ways_with_the_heartbeat_from_its_echo(short_runs):
    msgs = checked_log(short_runs[True])  # frames both ways, limits held
    frames = can_frames(msgs)
    heartbeats = [f for f in frames if f["id"] == 0x77F]
    assert heartbeats and {f["dir"] for f in heartbeats} == {"tx"}  # the master's, recorded from the bus's echo
    assert {f["id"] for f in frames if f["dir"] == "rx" and 0x701 <= f["id"] <= 0x708} == set(range(0x701, 0x709))
    # no frame of the master's comes back as received (the bus drops or marks its own)
    sent = {(f["id"], f["data"]) for f in frames if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x208}
    assert sent and not [f for f in frames if f["dir"] == "rx" and (f["id"], f["data"]) in sent]


@pytest.mark.slow
def test_a_drive_fault_in_the_drives_process_ends_in_the_safe_stop(tmp_path, monkeypatch):
    backends = capture_backends(monkeypatch)
    cfg = hil_cfg(drive_process=True, faults=[{"kind": "emcy", "node_id": 3, "at_s": 0.5, "code": 0x2310}])
    out = experiment.run_experiment(cfg, tmp_path / "r")
    assert out.metrics["status"] == "aborted"
    assert out.metrics["stop_reason"] == "safety stop: drive 3 (cable 3): EMCY 0x2310 (Current), error register 0x01"
    msgs = checked_log(out)
    t_fault = fault_time(msgs)
    assert 0.45 <= t_fault <= 0.55
    assert_safe_stop_within_one_period(msgs, t_fault)
    process = backends[0].truth.__self__.side.process
    assert process.poll() is not None  # closed with the backend


@pytest.mark.slow
def test_the_drives_process_reports_its_drives_and_ends_with_the_backend():
    be = adapter.create(hil_cfg(drive_process=True))
    side = be.truth.__self__.side
    try:
        assert isinstance(side, DriveProcess) and side.process.poll() is None
        states = side.states()
        assert [s["node_id"] for s in states] == list(range(1, 9))
        assert {s["state"] for s in states} == {"SWITCH_ON_DISABLED"} and {s["nmt"] for s in states} == {
            "PRE-OPERATIONAL"
        }
        with pytest.raises(RuntimeError, match="own process"):
            be.truth.__self__.drives  # noqa: B018 - the in-process view is refused, not empty
    finally:
        be.close()
    assert side.process.returncode == 0


@pytest.mark.slow
def test_a_killed_drives_process_is_a_safety_stop_naming_it(tmp_path, monkeypatch):
    backends = capture_backends(monkeypatch)
    killed = []

    def kill_at_20(p):
        if p.k == 20:
            pid = backends[0].truth.__self__.side.pid
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    out = experiment.run_experiment(hil_cfg(drive_process=True), tmp_path / "r", on_step=kill_at_20)
    m = out.metrics
    assert m["status"] == "aborted"
    reason = m["stop_reason"]
    assert reason.startswith(f"safety stop: hil: the emulated drives' process (pid {killed[0]}) was killed by SIGKILL")
    # drives that cannot answer: the stop did what it could and says what it could not
    assert "backend close failed: AdapterError: safe stop incomplete" in reason and "\n" not in reason
    msgs = read_messages(out.log_path)  # finished and readable
    assert msgs["/cdpr/control"][-1]["t"] <= 21 * 0.05 + 1e-9
    quick = {f["node"] for f in rpdos(can_frames(msgs)) if f["cw"] == 0x0002 and f["target"] == 0}
    assert quick == set(range(1, 9))  # the stop still went out on the bus
    stops = [x["message"] for x in msgs["/log"] if "safe stop" in x["message"]]
    assert stops and "does not answer" in stops[-1]


def _children(pid: int, text: str) -> list[int]:
    """The child processes of ``pid`` whose command line holds ``text``."""
    out = []
    for entry in os.listdir("/proc"):
        try:
            stat = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            cmd = open(f"/proc/{entry}/cmdline", "rb").read().replace(b"\0", b" ").decode()
        except (OSError, IndexError):
            continue
        if entry.isdigit() and int(stat[1]) == pid and text in cmd:
            out.append(int(entry))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return stat[0] != "Z"


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_leaves_the_drives_alive_for_the_safe_stop(tmp_path):
    """A terminal's Ctrl-C reaches every process of its group: the drives' process ignores it, the run stops them."""
    robot = robot_file(tmp_path, _set(["hil", "drive_process"], "auto"))  # auto: their own process, paced
    out = tmp_path / "r"
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdprctl", "run", "--robot", str(robot), "--adapter", "hil", "--realtime"]
        + ["--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,  # a group of its own, as a terminal's job
        preexec_fn=None,
    )
    try:
        deadline = time.monotonic() + 30
        while not (out / "config.yaml").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(1.0)
        drives = _children(proc.pid, "cdprctl_adapters.canopen.drive_process")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "aborted" and m["stop_reason"] == "interrupted by SIGINT", m["stop_reason"]
    assert drives and not _alive(drives[0]), drives  # the run's drives were in their own process, and it ended
    msgs = read_messages(out / "log.mcap")
    stops = [x["message"] for x in msgs["/log"] if "safe stop" in x["message"]]
    assert stops and "failed" not in stops[-1], stops  # every drive answered: stopped and disabled
    assert "drive_process: auto" in (out / "config.yaml").read_text()  # not the default: recorded


@pytest.mark.slow
def test_a_goto_with_the_drives_in_their_own_process_leaves_the_robot_where_in_process_does(tmp_path, cli):
    """``hw goto`` (lock-stepped): the state file it leaves (true pose, every drive's counts) is the same."""
    from test_operator_hil import hil_profile

    states = {}
    for where in (False, True):
        folder = tmp_path / f"drive-process-{where}"
        folder.mkdir()
        robot = hil_profile(folder, homed=True, drive_process=where)
        code, out, err = cli("hw", "goto", "--robot", robot, "-a", "hil", "--pose", "goal")
        assert code == 0, (where, out, err)
        states[where] = json.loads((folder / "state.json").read_text())
    here, apart = states[False], states[True]
    np.testing.assert_allclose(apart["platform_pose"], here["platform_pose"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(apart["position_counts"], here["position_counts"], rtol=0, atol=1e-6)
    assert abs(here["position_counts"][0] - apart["position_counts"][0]) < 1e-6
    assert max(abs(c) for c in here["position_counts"]) > 1000  # the drives are at their goal counts, not at 0


@pytest.mark.slow
def test_the_drives_process_ends_when_the_run_is_killed(tmp_path):
    """SIGKILL to the run (no stop, no close): its end of the socket closes and the drives' process ends itself."""
    robot = robot_file(tmp_path, _set(["hil", "drive_process"], True))
    out = tmp_path / "r"
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdprctl", "run", "--robot", str(robot), "--adapter", "hil", "--realtime"]
        + ["--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    try:
        deadline = time.monotonic() + 30
        while not (out / "config.yaml").exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        drives = _children(proc.pid, "cdprctl_adapters.canopen.drive_process")
        assert drives
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 10
        while _alive(drives[0]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(drives[0])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
