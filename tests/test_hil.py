"""Hardware in the loop: the simulated robot driven through the real CAN winch backend and eight emulated drives.

Every run here goes over its own python-can virtual channel. Each one is
checked for the limits (no commanded velocity above its limit, in the
control log and in the RPDO frames) and for a readable log with frames in
both directions.
"""

from __future__ import annotations

import json
import struct
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from conftest import interrupt_run

from cdprctl import adapter
from cdprctl.errors import AdapterError, SafetyStop
from cdprctl.runlog import read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl.settings.profiles import shipped_dir
from cdprctl_adapters.canopen.cia402 import State
from cdprctl_adapters.canopen.winches import can_frames

DT = 0.05
LIMIT = 0.2
COUNTS_PER_M = 10 * 4096 / (2 * np.pi * 0.02)


def hil_cfg(**changes) -> config.RunConfig:
    return config.build(adapter="hil").with_adapter_settings("hil", changes)


def run(cfg, tmp_path, name="r", **kw) -> experiment.RunOutcome:
    return experiment.run_experiment(cfg, tmp_path / name, **kw)


def checked_log(out: experiment.RunOutcome) -> dict[str, list[dict]]:
    """The run's log, after checking limits and that CAN frames went both ways."""
    msgs = read_messages(out.log_path)
    frames = can_frames(msgs)
    assert {"tx", "rx"} <= {f["dir"] for f in frames}
    for c in msgs["/cdpr/control"]:
        assert max(abs(v) for v in c["cable_velocity_cmd"]) <= LIMIT + 1e-12
    for f in rpdos(frames):
        assert abs(f["target"]) <= int(LIMIT * COUNTS_PER_M)
    return msgs


def rpdos(frames):
    out = []
    for f in frames:
        if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x27F:
            cw, target = struct.unpack("<Hi", bytes.fromhex(f["data"]))
            out.append({**f, "node": f["id"] - 0x200, "cw": cw, "target": target})
    return out


def capture_backends(monkeypatch) -> list:
    """Keep every backend the runs create (to look at the emulated drives afterwards)."""
    made = []
    create = adapter.create

    def keep(*a, **k):
        made.append(create(*a, **k))
        return made[-1]

    monkeypatch.setattr(adapter, "create", keep)
    return made


def drives_of(backend) -> list:
    """The hil robot's (emulated drive, drive config) pairs."""
    return backend.truth.__self__.drives


def rpdo_frames(winches) -> list[tuple[int, int, int]]:
    """(node, controlword, target) of every RPDO the master sent (frames not yet drained to a log)."""
    return [
        (f[1] - 0x200, *struct.unpack("<Hi", f[2]))
        for f in winches.network.frames
        if f[3] == "tx" and 0x201 <= f[1] <= 0x27F
    ]


def broken_send(msg, timeout=None):
    raise can.CanOperationError("transmit failed: bus-off (injected bus error)")


def fault_time(msgs) -> float:
    notes = [m for m in msgs["/log"] if m["name"] == "canopen" and m["message"].startswith("fault:")]
    assert notes, [m["message"] for m in msgs["/log"]]
    return notes[0]["timestamp"]["sec"] + notes[0]["timestamp"]["nsec"] * 1e-9


def assert_safe_stop_within_one_period(msgs, t_fault: float):
    """No control step after the fault's period; quick stop then disable voltage to every drive within it."""
    controls = [c["t"] for c in msgs["/cdpr/control"]]
    assert not controls or controls[-1] < t_fault + DT - 1e-9
    frames = rpdos(can_frames(msgs))
    quick = [f for f in frames if f["cw"] == 0x0002]
    assert {f["node"] for f in quick} == set(range(1, 9))
    assert all(f["target"] == 0 for f in quick)
    assert min(f["t"] for f in quick) <= t_fault + DT + 1e-9
    assert {f["node"] for f in frames if f["cw"] == 0x0000} == set(range(1, 9))
    moving_after = [f for f in frames if f["t"] > t_fault + DT + 1e-9 and f["target"] != 0]
    assert not moving_after


# --------------------------------------------------------------------- closed loop


@pytest.fixture(scope="module")
def sim_and_hil(tmp_path_factory):
    root = tmp_path_factory.mktemp("hil")
    # the simulated robot on hil's default plant, the elastic one, with the CAN backend's one-period latency
    # (a period's command goes out at the next period's start): the same robot without the CAN path
    sim_cfg = config.build(adapter="sim").with_adapter_settings(
        "sim", {"plant": "elastic", "command_latency_periods": 1}
    )
    sim = experiment.run_experiment(sim_cfg, root / "sim")
    hil = experiment.run_experiment(config.build(adapter="hil"), root / "hil")
    return sim, hil


def test_hil_converges_and_matches_the_sim_run(sim_and_hil):
    sim, hil = (o.metrics for o in sim_and_hil)
    assert hil["status"] == "converged" and hil["adapter"] == "hil"
    assert abs(hil["iterations"] - sim["iterations"]) <= 2
    for key in ("image_deviation_px", "camera_deviation_m"):
        for stat in ("max", "mean"):
            assert hil[key][stat] == pytest.approx(sim[key][stat], rel=0.03), (key, stat)


def test_hil_log_has_every_frame_and_the_sent_targets_are_the_commands(sim_and_hil):
    _, hil = sim_and_hil
    msgs = checked_log(hil)
    frames = can_frames(msgs)
    ids = {f["id"] & 0x780 for f in frames}
    assert {0x000, 0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700} <= ids  # NMT SYNC TPDO RPDO SDO heartbeat
    # every control step's command is on the wire at the next period's start: 8 RPDOs, in drive units
    sign = np.array([1 if i % 2 else -1 for i in range(1, 9)])
    by_t: dict[float, list] = {}
    for f in rpdos(frames):
        if f["cw"] == 0x000F:
            by_t.setdefault(round(f["t"], 6), []).append(f["target"])
    for c in msgs["/cdpr/control"][:50]:
        targets = np.array(by_t[round(c["t"] + DT, 6)])
        np.testing.assert_allclose(targets / COUNTS_PER_M * sign, c["cable_velocity_cmd"], atol=1 / COUNTS_PER_M)
    stops = [m["message"] for m in msgs["/log"] if "safe stop" in m["message"]]
    assert stops == ["safe stop (end of run): target velocity 0, quick stop, voltage disabled"]


def test_profile_velocity_mode_converges_too(tmp_path):
    out = run(hil_cfg(mode="pv"), tmp_path)
    assert out.metrics["status"] == "converged"
    msgs = checked_log(out)
    assert not [f for f in can_frames(msgs) if f["id"] == 0x080]  # no SYNC in profile velocity


def test_slow_but_timely_transitions_still_enable(tmp_path):
    cfg = hil_cfg(faults=[{"kind": "slow_transitions", "node_id": 4, "delay_s": 0.05}])
    cfg.task.stop.timeout_s = 1.0
    out = run(cfg, tmp_path)
    assert out.metrics["status"] == "timeout"  # it ran: enabled, moved, stopped at the timeout
    checked_log(out)


# ------------------------------------------------------------------------ faults


def test_emcy_mid_run_is_a_safe_stop_within_one_period(tmp_path):
    out = run(hil_cfg(faults=[{"kind": "emcy", "node_id": 3, "at_s": 2.0, "code": 0x2310}]), tmp_path)
    m = out.metrics
    assert m["status"] == "aborted"
    assert m["stop_reason"] == "safety stop: drive 3 (cable 3): EMCY 0x2310 (Current), error register 0x01"
    msgs = checked_log(out)
    t_fault = fault_time(msgs)
    assert 1.95 <= t_fault <= 2.05
    assert_safe_stop_within_one_period(msgs, t_fault)
    assert any(f["id"] == 0x083 and f["dir"] == "rx" for f in can_frames(msgs))  # the EMCY frame itself
    on_disk = json.loads((out.out_dir / "metrics.json").read_text())
    assert on_disk["stop_reason"] == m["stop_reason"]


def test_heartbeat_loss_is_a_safe_stop_within_one_period(tmp_path):
    cfg = hil_cfg(faults=[{"kind": "heartbeat_stop", "node_id": 6, "at_s": 1.0}])
    cfg.realtime = True  # heartbeats are timed on the wall clock: pace the run so 1 s is 1 s
    out = run(cfg, tmp_path)
    m = out.metrics
    assert m["status"] == "aborted" and "drive 6 (cable 6): heartbeat lost" in m["stop_reason"]
    msgs = checked_log(out)
    t_fault = fault_time(msgs)
    assert 1.1 <= t_fault <= 1.6  # 200 ms consumer time after the last heartbeat (50 ms period)
    assert_safe_stop_within_one_period(msgs, t_fault)


def test_a_drive_that_will_not_enable_never_moves_anything(tmp_path):
    out = run(hil_cfg(faults=[{"kind": "refuse_enable", "node_id": 5}], state_timeout_s=0.1), tmp_path)
    m = out.metrics
    assert m["status"] == "aborted" and m["iterations"] == 0
    assert "drive 5 (cable 5): did not reach OPERATION ENABLED within 0.1 s; it is in SWITCHED ON" in m["stop_reason"]
    msgs = checked_log(out)
    assert not msgs["/cdpr/control"]
    assert all(f["target"] == 0 for f in rpdos(can_frames(msgs)))
    # the others were enabled (in parallel): they get the quick stop and the disable too
    assert {f["node"] for f in rpdos(can_frames(msgs)) if f["cw"] == 0} == set(range(1, 9))


def test_too_slow_transitions_are_a_checked_timeout(tmp_path):
    out = run(
        hil_cfg(faults=[{"kind": "slow_transitions", "node_id": 2, "delay_s": 0.3}], state_timeout_s=0.1), tmp_path
    )
    assert out.metrics["status"] == "aborted"
    assert "drive 2 (cable 2): did not reach READY TO SWITCH ON within 0.1 s" in out.metrics["stop_reason"]


def test_bus_error_mid_run_is_a_safe_stop_and_a_readable_log(tmp_path, monkeypatch):
    """A transient receive error: flagged, and the stop frames still reach every drive (S1)."""
    backends = capture_backends(monkeypatch)
    out = run(hil_cfg(faults=[{"kind": "rx_error", "at_s": 1.5}]), tmp_path)
    m = out.metrics
    assert m["status"] == "aborted"
    assert (
        m["stop_reason"]
        == "safety stop: CAN bus error: CanOperationError: receive failed (injected transient receive error)"
    )
    msgs = checked_log(out)
    t_fault = fault_time(msgs)
    assert 1.45 <= t_fault <= 1.55
    # target 0 + quick stop, then disable voltage, to all 8 drives within a period, and nothing failed
    assert_safe_stop_within_one_period(msgs, t_fault)
    stops = [x["message"] for x in msgs["/log"] if "safe stop" in x["message"]]
    assert len(stops) == 1 and "; failed:" not in stops[0], stops
    # ... and they arrived: every drive quick-stopped (11), stopped, went to SWITCH ON DISABLED (12)
    for drive, _ in drives_of(backends[0]):
        assert drive.state is State.SWITCH_ON_DISABLED and drive.transitions[-2:] == [11, 12], drive.transitions
        assert abs(drive.velocity) / COUNTS_PER_M < 1e-3
        assert drive.master_hb_timeout == 0  # a complete stop switches the consumers off


def test_bus_off_mid_run_is_a_safe_stop_and_a_readable_log(tmp_path):
    out = run(hil_cfg(faults=[{"kind": "bus_error", "at_s": 1.5}]), tmp_path)
    m = out.metrics
    assert m["status"] == "aborted" and "CAN bus error" in m["stop_reason"] and "bus-off" in m["stop_reason"]
    msgs = checked_log(out)
    t_fault = fault_time(msgs)
    assert 1.45 <= t_fault <= 1.55
    controls = [c["t"] for c in msgs["/cdpr/control"]]
    assert controls[-1] < t_fault + DT
    # nothing more could be sent: the stop says so in the log, and left the drives' consumers on
    stop = [x["message"] for x in msgs["/log"] if "safe stop" in x["message"]]
    assert len(stop) == 1 and "failed" in stop[0] and "heartbeat consumers left on" in stop[0]


@pytest.mark.parametrize(
    "reaction, code, state, transitions",
    [
        ("quick_stop", 3, State.SWITCH_ON_DISABLED, [11, 12]),
        ("disable_voltage", 2, State.SWITCH_ON_DISABLED, [9]),
        ("fault", 1, State.FAULT, [13, 14]),
    ],
)
def test_drives_stop_themselves_when_the_master_heartbeat_ends(reaction, code, state, transitions):
    """Bus-off: the master can send nothing, not even the stop; the drives' own reaction (0x6007) stops them."""
    be = adapter.create(hil_cfg(comm_loss_reaction=reaction))
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    try:
        assert all(struct.unpack("<h", d.get_data(0x6007, 0))[0] == code for d in drives)  # written, read back
        w.enable()
        for _ in range(4):
            w.command(np.full(8, 0.05))
            w.start_period()  # the latched command goes out at the period's start
            be.clock.wait_until(be.clock.now() + DT)
        assert all(abs(d.velocity) > 100 for d in drives)
        w.network.bus.send = broken_send
        w.command(np.full(8, 0.05))  # latched: sent at the next period's start
        with pytest.raises(SafetyStop, match="bus-off"):
            w.start_period()
        with pytest.raises(SafetyStop, match="bus-off"):  # the stop's first error: its quick stop was not sent
            w.stop()
        deadline = time.monotonic() + 2
        while any(d.state is State.OPERATION_ENABLED for d in drives) and time.monotonic() < deadline:
            time.sleep(0.01)
        plant = be.truth.__self__
        plant.advance_to(plant.t + 0.2)  # quick stop brakes in plant time
        for d in drives:
            assert d.state is state and d.transitions[-len(transitions) :] == transitions, d.transitions
            assert d.error_code == 0x8130 and abs(d.velocity) < 1.0
    finally:
        be.close_hooks[0]()  # the drive bus; the winches are stopped already


# ----------------------------------------------------------- the safe stop itself


def test_a_stop_after_a_partial_enable_enables_no_drive():
    """Drive 3 refuses OPERATION ENABLED, then would accept it: the stop's first frame must not enable it (S2)."""
    be = adapter.create(hil_cfg(faults=[{"kind": "refuse_enable", "node_id": 3}], state_timeout_s=0.1))
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    with pytest.raises(SafetyStop, match=r"drive 3 \(cable 3\): did not reach OPERATION ENABLED"):
        w.enable()
    assert drives[2].state is State.SWITCHED_ON
    drives[2].refuse_enable = False  # it was only slow: an ENABLE OPERATION now would enable it
    be.close()
    # enabled in parallel: the seven others reached OPERATION ENABLED and were quick-stopped
    assert [d.transitions for d in drives] == [[1, 2, 3, 4, 11, 12]] * 2 + [[1, 2, 3, 10]] + [[1, 2, 3, 4, 11, 12]] * 5
    quick = [f for f in rpdo_frames(w) if f[1] == 0x0002]
    assert {n for n, _, _ in quick} == set(range(1, 9)) and all(t == 0 for _, _, t in quick)
    assert not [f for f in rpdo_frames(w) if f[1] == 0x000F]  # no ENABLE OPERATION frame ever went out
    assert all(d.master_hb_timeout == 0 for d in drives)


def test_a_fault_before_enable_enables_no_drive():
    """An EMCY before the run starts: enable refuses, no drive leaves SWITCH ON DISABLED (S3)."""
    channel = f"test-{uuid.uuid4().hex}"
    be = adapter.create(hil_cfg(channel=channel))
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        peer.send(can.Message(arbitration_id=0x088, data=struct.pack("<HB5s", 0x4210, 0x08, b""), is_extended_id=False))
        deadline = time.monotonic() + 1
        while w.fault is None and time.monotonic() < deadline:
            time.sleep(0.002)
        with pytest.raises(SafetyStop, match=r"drive 8 \(cable 8\): EMCY 0x4210"):
            w.enable()
        be.close()
    finally:
        peer.shutdown()
    assert [d.transitions for d in drives] == [[1]] * 8
    assert not rpdo_frames(w) and not [f for f in w.network.frames if f[1] == 0 and f[2][:1] == b"\x01"]


def test_a_fault_during_enable_gives_no_drive_the_next_step(monkeypatch):
    be = adapter.create(hil_cfg())
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    link2 = w.links[1]
    write = link2.write_controlword

    def switch_on_then_fault(value):
        write(value)
        if value == 0x0007:
            w.flag_fault("drive 5 (cable 5): EMCY 0x2310 (Current)")  # seen while switching on

    monkeypatch.setattr(link2, "write_controlword", switch_on_then_fault)
    with pytest.raises(SafetyStop, match="drive 5 .*EMCY 0x2310"):
        w.enable()
    be.close()
    # every drive was switched on in the same step; none got ENABLE OPERATION (4), the stop disabled them (10)
    assert [d.transitions for d in drives] == [[1, 2, 3, 10]] * 8


def test_the_drives_are_enabled_in_parallel_one_sdo_round_per_step():
    be = adapter.create(hil_cfg())
    w = be.winches
    try:
        n0 = len(w.network.frames)
        w.enable()
        frames = list(w.network.frames)[n0:]
    finally:
        be.close()
    # controlword writes by SDO (0x2B 0x40 0x60 00): 8 shutdowns, then 8 switch-ons, then 8 enable operations
    writes = [
        (f[1] - 0x600, f[2][4])
        for f in frames
        if f[3] == "tx" and 0x601 <= f[1] <= 0x608 and f[2][:4] == bytes([0x2B, 0x40, 0x60, 0])
    ]
    assert [cw for _, cw in writes] == [0x06] * 8 + [0x07] * 8 + [0x0F] * 8
    assert all(sorted(n for n, _ in writes[k : k + 8]) == list(range(1, 9)) for k in (0, 8, 16))


def test_a_second_ctrl_c_during_the_stop_does_not_cut_it_short():
    """KeyboardInterrupt while the stop waits for the drives: every later step still runs, then it is re-raised (S4)."""
    be = adapter.create(hil_cfg())
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    w.enable()
    for _ in range(3):
        w.command(np.full(8, 0.05))
        w.start_period()  # the latched command goes out at the period's start
        be.clock.wait_until(be.clock.now() + DT)

    def second_ctrl_c():
        raise KeyboardInterrupt

    w._wait_stopped = second_ctrl_c
    with pytest.raises(KeyboardInterrupt):
        be.close()
    assert all(d.state is State.SWITCH_ON_DISABLED and d.transitions[-2:] == [11, 12] for d in drives)
    assert {n for n, cw, _ in rpdo_frames(w) if cw == 0x0000} == set(range(1, 9))  # disable voltage went out
    assert w._hb_task.stopped and not w.monitor.thread.is_alive() and w.network.bus is None
    assert all(d.master_hb_timeout > 0 for d in drives)  # an incomplete stop leaves the consumers on
    assert any("waiting for the drives to stop: interrupted (KeyboardInterrupt)" in text for _, _, text in w._notes)


def test_a_drive_that_cannot_be_read_during_the_stop_does_not_end_the_wait_for_the_others(monkeypatch):
    be = adapter.create(hil_cfg())
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    w.enable()
    for _ in range(3):
        w.command(np.full(8, 0.1))
        w.start_period()  # the latched command goes out at the period's start
        be.clock.wait_until(be.clock.now() + DT)
    link3 = w.links[2]
    read = link3.read

    def failing_read(index, subindex=0):
        if index == 0x6041:
            raise AdapterError("drive 3 (cable 3) does not answer (SDO read 0x6041:0 got no reply within 0.3 s)")
        return read(index, subindex)

    monkeypatch.setattr(link3, "read", failing_read)
    n0 = len(w.network.frames)
    with pytest.raises(
        AdapterError,
        match=r"safe stop incomplete: waiting for the drives to stop: SafetyStop: "
        r"drive 3 \(cable 3\) does not answer[^;]*$",
    ):
        be.close()
    # the others were still polled (statusword by SDO) after drive 3 failed, until they had stopped
    polled = {
        f[1] - 0x600
        for f in list(w.network.frames)[n0:]
        if 0x601 <= f[1] <= 0x608 and f[3] == "tx" and f[2][:4] == bytes([0x40, 0x41, 0x60, 0])
    }
    assert polled == set(range(1, 9)) - {3}
    assert all(d.state is State.SWITCH_ON_DISABLED and abs(d.velocity) / COUNTS_PER_M < 1e-3 for d in drives)
    assert all(d.master_hb_timeout > 0 for d in drives)  # consumers left on: the stop had an error


def test_a_stalled_loop_is_stopped_by_the_loop_watchdog():
    """No command for loop_timeout_periods periods: quick stop from the backend, heartbeat ended, fault (S5)."""
    be = adapter.create(hil_cfg(loop_timeout_periods=3))
    w = be.winches
    drives = [d for d, _ in drives_of(be)]
    w.enable()
    for _ in range(5):
        w.command(np.full(8, 0.05))
        w.start_period()  # the latched command goes out at the period's start
        be.clock.wait_until(be.clock.now() + DT)
    assert w.fault is None
    t_last = time.monotonic()
    while w.fault is None and time.monotonic() - t_last < 1:  # the loop stalls here
        time.sleep(0.002)
    stalled_after = time.monotonic() - t_last
    assert w.fault is not None and w.fault.startswith("control loop stalled: no command for")
    assert 2 * DT <= stalled_after < 3 * DT + 0.15  # 3 periods after the last command, checked every 10 ms
    assert w._hb_task.stopped  # the drives' heartbeat consumers trip next
    deadline = time.monotonic() + 1
    while any(d.state is State.OPERATION_ENABLED for d in drives) and time.monotonic() < deadline:
        time.sleep(0.005)
    assert all(d.transitions[-1] == 11 for d in drives)  # the backend's quick stop reached them
    time.sleep(0.4)  # > master_heartbeat_timeout_ms: each drive's own reaction fires too (EMCY 0x8130)
    assert all(d.error_code == 0x8130 for d in drives)
    with pytest.raises(SafetyStop, match="control loop stalled"):
        w.command(np.full(8, 0.05))  # the loop wakes up: it may not command again
    try:
        be.close()
    except AdapterError:
        pass  # the drives' EMCY may be reported; what matters is below
    assert all(d.state is State.SWITCH_ON_DISABLED and 16 not in d.transitions for d in drives)


def test_emulated_drives_take_0x6080_in_rpm():
    be = adapter.create(hil_cfg())
    try:
        for d, _ in drives_of(be):
            assert d._stored(0x6080, 0) == 954  # floor(0.2 / (2π · 0.02) · 10 · 60)
            assert d.max_speed_counts() == pytest.approx(954 * 4096 / 60)
            assert d.max_speed_counts() <= LIMIT * COUNTS_PER_M
    finally:
        be.close()


def test_ctrl_c_is_a_safe_stop(tmp_path):
    def interrupt(p):
        if p.k == 30:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(config.build(adapter="hil"), tmp_path, on_step=interrupt)
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["status"] == "aborted" and m["stop_reason"].startswith("interrupted by the operator")
    msgs = read_messages(tmp_path / "r" / "log.mcap")
    frames = rpdos(can_frames(msgs))
    t_stop = msgs["/cdpr/control"][-1]["t"]
    assert t_stop == pytest.approx(30 * DT)
    assert {f["node"] for f in frames if f["cw"] == 0x0002 and f["t"] <= t_stop + DT} == set(range(1, 9))


@pytest.mark.slow
def test_sigint_during_a_realtime_hil_run_exits_130_after_a_safe_stop(tmp_path):
    out_dir = tmp_path / "r"
    code, err = interrupt_run(["--adapter", "hil", "--realtime"], out_dir, 0.5)
    assert code == 130, err
    m = json.loads((out_dir / "metrics.json").read_text())
    assert m["status"] == "aborted" and "interrupted" in m["stop_reason"]
    msgs = read_messages(out_dir / "log.mcap")
    assert any("safe stop (end of run)" in x["message"] for x in msgs["/log"])
    assert {f["node"] for f in rpdos(can_frames(msgs)) if f["cw"] == 0x0002} == set(range(1, 9))


# ------------------------------------------------------------------- bad input


def robot_file(tmp_path, edit) -> Path:
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    edit(data["adapters"])
    data["assumptions"] = {k: v for k, v in data["assumptions"].items() if not k.startswith("adapters.")}
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _set(path, value):
    def edit(adapters):
        node = adapters
        for key in path[:-1]:
            node = node[key]
        if value is None:
            del node[path[-1]]
        else:
            node[path[-1]] = value

    return edit


@pytest.mark.parametrize(
    "adapter, edit, message",
    [
        (
            "acrobot",
            _set(["acrobot", "drives", 2, "node_id"], 0),
            "adapters.acrobot.drives[2].node_id: Input should be greater than or equal to 1",
        ),
        ("acrobot", _set(["acrobot", "drives", 2, "node_id"], 128), "less than or equal to 127"),
        ("acrobot", _set(["acrobot", "drives", 5, "node_id"], 2), "node id 2 is used by cables 2 and 6"),
        ("acrobot", _set(["acrobot", "interface"], None), "adapters.acrobot.interface: required field is missing"),
        ("acrobot", _set(["acrobot", "bitrate"], 1_000), "not a CiA 301 bit rate"),
        (
            "hil",
            _set(
                ["hil", "drives"],
                [
                    {
                        "node_id": 1,
                        "drum_radius_m": 0.02,
                        "gear_ratio": 10,
                        "counts_per_rev": 4096,
                        "speed_limit_m_s": 0.2,
                    }
                ],
            ),
            "1 drives for 8 cables",
        ),
    ],
)
def test_bad_hardware_sections_exit_2_and_write_nothing(tmp_path, cli, adapter, edit, message):
    robot = robot_file(tmp_path, edit)
    code, _, err = cli("run", "--robot", robot, "--adapter", adapter, "--yes", "--out", tmp_path / "out")
    assert code == 2, err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("adapter", ["hil", "acrobot"])
def test_a_period_the_bus_cannot_hold_is_refused_before_connecting(tmp_path, cli, adapter, monkeypatch):
    """Δt = 1 ms: 8 drives' RPDOs, TPDOs and SYNC take 2.65 ms at 1 Mbit/s; exit 2, nothing opened or written."""
    from cdprctl_adapters.canopen import backend as can_backend

    opened = []
    monkeypatch.setattr(can_backend, "open_network", lambda *a: opened.append(a))
    task = yaml.safe_load((shipped_dir("task") / "paper.yaml").read_text())
    task["dt_s"] = 0.001
    (tmp_path / "task.yaml").write_text(yaml.safe_dump(task))
    robot = robot_file(tmp_path, _set(["acrobot", "camera"], "sim"))
    code, _, err = cli(
        "run",
        "--robot",
        robot,
        "--task",
        tmp_path / "task.yaml",
        "--adapter",
        adapter,
        "--yes",
        "--out",
        tmp_path / "o",
    )
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1
    assert "task.dt_s: 1 ms is too short for 8 drives on the CAN bus" in err and "2655 bits" in err
    assert "at least 5.31 ms" in err
    assert not (tmp_path / "o").exists() and not opened


def test_a_drive_that_does_not_answer_exits_2_before_anything_moves(tmp_path, cli):
    robot = robot_file(tmp_path, _set(["hil", "faults"], [{"kind": "absent", "node_id": 7}]))
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--out", tmp_path / "out")
    assert code == 2 and "drive 7 (cable 7) does not answer" in err
    assert not (tmp_path / "out").exists()
    code, _, err = cli("hw", "check", "--robot", robot, "--adapter", "hil")
    assert code == 2 and "drive 7 (cable 7) does not answer" in err


def test_a_drive_that_ignores_the_mode_exits_2(tmp_path):
    cfg = hil_cfg(faults=[{"kind": "mode_ignored", "node_id": 1}])
    with pytest.raises(AdapterError, match=r"drive 1 \(cable 1\): modes of operation display \(0x6061\) shows 0"):
        run(cfg, tmp_path)
    assert not (tmp_path / "r").exists()


def test_the_real_robot_without_its_bus_exits_2(cli):
    code, _, err = cli("hw", "check", "--adapter", "acrobot")
    assert code == 2 and ("cannot open CAN interface 'socketcan' channel 'can0'" in err or "does not answer" in err)


def test_the_real_robot_needs_a_camera_adapter(tmp_path, cli):
    import yaml

    from cdprctl.settings.profiles import shipped_dir

    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["adapters"]["acrobot"]["camera"] = None
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(data))
    code, _, err = cli("run", "--robot", robot, "--adapter", "acrobot", "--yes", "--out", tmp_path / "out")
    assert code == 2 and "adapters.acrobot.camera" in err and not (tmp_path / "out").exists()


@pytest.mark.skipif(Path("/dev/video0").exists(), reason="a camera is plugged in")
def test_the_real_robot_without_its_camera_exits_2_before_touching_the_bus(tmp_path, cli):
    code, _, err = cli("run", "--adapter", "acrobot", "--yes", "--out", tmp_path / "out")
    assert code == 2 and "/dev/video0 does not exist" in err and not (tmp_path / "out").exists()


# ----------------------------------------------------------------- operator flow


def test_hw_check_reports_every_drive_and_moves_nothing(cli):
    code, out, err = cli("hw", "check", "--adapter", "hil", "--json")
    assert code == 0, err
    reports = json.loads(out)
    assert [r["node_id"] for r in reports] == list(range(1, 9))
    assert all(
        r["state"] == "SWITCH ON DISABLED"
        and r["nmt_state"] == "PRE-OPERATIONAL"
        and r["ok"]
        and r["mode_display"] == 9
        and r["velocity_m_s"] == 0.0
        for r in reports
    )
    cfg = config.build(adapter="hil")
    from cdprctl_adapters.sim.backend import SimPlant
    from cdprctl_adapters.sim.config import SimConfig

    lengths = SimPlant(cfg, SimConfig(plant="elastic")).lengths  # hil's plant: the drives count paid-out cable
    np.testing.assert_allclose([r["length_m"] for r in reports], lengths, atol=1e-5)


def test_confirmation_without_a_terminal_or_yes_refuses_with_exit_2(tmp_path, cli):
    robot = robot_file(tmp_path, _set(["hil", "confirm"], True))
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--out", tmp_path / "out")
    assert code == 2 and "--yes" in err and "needs confirmation" in err
    assert not (tmp_path / "out").exists()


def test_confirmation_prompt_shows_the_plan_and_a_no_moves_nothing(tmp_path, cli, monkeypatch):
    import typer

    import cdprctl.cli.run as run_cli

    robot = robot_file(tmp_path, _set(["hil", "confirm"], True))
    monkeypatch.setattr(run_cli.sys.stdin, "isatty", lambda: True, raising=False)
    monkeypatch.setattr(run_cli.sys.stderr, "isatty", lambda: True, raising=False)
    answers = []
    monkeypatch.setattr(typer, "confirm", lambda *a, **k: answers.pop(0))
    answers.append(False)
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--out", tmp_path / "no")
    assert code == 1 and "initial platform pose  [0.107, -0.026, 0.350 m, 20.0, -20.0, 0.0 deg]" in err, err
    assert "goal platform pose     [0.300, 0.250, 0.120 m" in err and "0.2 m/s" in err, err
    assert not (tmp_path / "no").exists()
    answers.append(True)
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--out", tmp_path / "yes")
    assert code == 0, err
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--yes", "--out", tmp_path / "y2")
    assert code == 0 and not answers, err


# ------------------------------------------------------------ no SDO once running


class SdoCounter:
    """Counts the SDO requests (COB-ID 0x600 + node) the master sends between the loop watchdog's arming and the stop."""

    def __init__(self, backend, monkeypatch):
        w = backend.winches
        self.armed = False
        self.during: list[int] = []
        self.before = 0
        send, arm, stop = w.network.send_message, w.monitor.arm, w.stop

        def counting_send(can_id, data, remote=False):
            if 0x601 <= can_id <= 0x67F:
                if self.armed:
                    self.during.append(can_id)
                else:
                    self.before += 1
            send(can_id, data, remote)

        def arming():
            arm()
            self.armed = True

        def stopping():
            self.armed = False
            stop()

        monkeypatch.setattr(w.network, "send_message", counting_send)
        monkeypatch.setattr(w.monitor, "arm", arming)
        monkeypatch.setattr(w, "stop", stopping)


@pytest.mark.parametrize("mode", ["csv", "pv"])
def test_a_run_sends_no_sdo_between_arming_the_watchdog_and_the_stop(tmp_path, monkeypatch, mode):
    cfg = hil_cfg(mode=mode)
    cfg.task.stop.timeout_s = 1.0
    counters = []
    create = adapter.create

    def counted(run, name=None):
        be = create(run, name)
        counters.append(SdoCounter(be, monkeypatch))
        return be

    monkeypatch.setattr(adapter, "create", counted)
    out = run(cfg, tmp_path)
    assert out.metrics["status"] == "timeout" and out.metrics["iterations"] == 20
    (c,) = counters
    assert c.before > 0  # configured and primed by SDO (the counter sees SDO) ...
    assert c.during == []  # ... and not one SDO request once the loop ran


def test_a_move_sends_no_sdo_once_running_even_in_its_first_period(monkeypatch):
    """The move's first period reads the lengths: primed before the watchdog, they come from PDOs, not 16 SDOs."""
    from cdprctl.runner import moves
    from cdprctl.runner.motion import execute_move

    cfg = hil_cfg()
    be = adapter.create(cfg)
    c = SdoCounter(be, monkeypatch)
    l0 = be.winches.read().lengths  # before enabling: by SDO, as the operator's commands read them
    plan = moves.plan_jog_cable(cfg.robot, DT, np.eye(4), l0, 3, 0.005, 0.5)
    result = execute_move(be, plan, cfg.robot.motion)
    assert result.status == "done", result.stop_reason
    assert c.during == []
    assert result.overruns["late_periods"] == 0


@pytest.mark.slow
def test_a_period_the_computer_cannot_hold_stops_safely_with_the_overrun_figures(tmp_path, monkeypatch):
    """Each period's sensing takes 60 ms of a 50 ms period: late every period, each skipping one; ten in a row stop."""
    from cdprctl_adapters.sim.camera import SimCamera

    measure = SimCamera._measure

    def slow(self):
        time.sleep(0.06)
        return measure(self)

    monkeypatch.setattr(SimCamera, "_measure", slow)
    cfg = hil_cfg(loop_timeout_periods=8)  # the loop watchdog (3 periods by default) is the other guard: not here
    cfg.realtime = True
    out = run(cfg, tmp_path)
    m = out.metrics
    assert m["status"] == "aborted"
    assert m["stop_reason"].startswith(
        "safety stop: the control loop cannot hold its period of 50 ms: 10 late periods in a row"
    )
    assert m["late_periods"] == 10 and m["skipped_periods"] >= 10 and m["max_lateness_ms"] >= 10.0
    msgs = checked_log(out)
    assert_safe_stop_within_one_period(msgs, msgs["/cdpr/control"][-1]["t"])
    sends = sorted({round(f["t"], 4) for f in rpdos(can_frames(msgs)) if f["cw"] == 0x000F})
    # a late period is a SYNC missing, never two bunched (the first period is not timed: the realtime hil
    # clock's pacing starts at its first wait)
    assert min(np.diff(sends[1:])) > 1.5 * DT
    warnings = [x["message"] for x in msgs["/log"] if x["message"].startswith("period ")]
    assert 1 <= len(warnings) <= 2 and "late: ended" in warnings[0]  # at most one a second
