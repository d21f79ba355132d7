"""CiA 402 stops against emulated drives that misbehave: each fault is injected into the hil robot's drives.

Every run goes through the CLI in-process (exit code, status, reason) while
the backends it creates are kept, to look at the emulated drives afterwards:
``torque_off`` records each drive's velocity whenever it lost torque, so
"at standstill before its voltage is cut" is checked on the drive's side.
"""

from __future__ import annotations

import json
import re
import struct

import pytest
from test_hil import COUNTS_PER_M, DT, capture_backends, drives_of, robot_file, rpdos

from cdprctl.errors import AdapterError
from cdprctl.runlog import read_messages
from cdprctl_adapters.canopen.cia402 import State
from cdprctl_adapters.canopen.config import HilConfig
from cdprctl_adapters.canopen.drives import interpolation_period, velocity_scale
from cdprctl_adapters.canopen.winches import can_frames

STANDSTILL_COUNTS = HilConfig.model_fields["standstill_m_s"].default * COUNTS_PER_M  # in counts/s
#: transitions by which a drive loses torque on the master's command or at the end of its own quick stop
CUTS = (5, 8, 9, 10, 12)


def run_hil(tmp_path, cli, monkeypatch, **section):
    """Run the hil robot with ``section`` merged into its adapter section → (code, metrics, msgs, drives, err)."""

    def edit(adapters):
        # heartbeats and the loop watchdog run on the wall clock: generous limits, so that a loaded
        # machine does not trip them here (they have tests of their own)
        adapters["hil"].update(
            {
                "drive_heartbeat_timeout_ms": 2000,
                "master_heartbeat_timeout_ms": 2000,
                "loop_timeout_periods": 40,
                **section,
            }
        )

    backends = capture_backends(monkeypatch)
    robot = robot_file(tmp_path, edit)
    out = tmp_path / "out"
    code, _, err = cli("run", "--robot", robot, "--adapter", "hil", "--out", out)
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else None
    msgs = read_messages(out / "log.mcap") if (out / "log.mcap").exists() else None
    drives = [d for d, _ in drives_of(backends[0])] if backends else []
    return code, metrics, msgs, drives, err


def first_stop_frame(msgs, after: float) -> float:
    """Time of the first quick stop sent after ``after``: an RPDO with controlword 0x0002 or an SDO write of it."""
    times = [f["t"] for f in rpdos(can_frames(msgs)) if f["cw"] == 0x0002 and f["t"] >= after - 1e-9]
    for f in can_frames(msgs):
        data = bytes.fromhex(f["data"])
        if (
            f["dir"] == "tx"
            and 0x601 <= f["id"] <= 0x67F
            and data[:4] == bytes([0x2B, 0x40, 0x60, 0])
            and data[4:6] == b"\x02\x00"
            and f["t"] >= after - 1e-9
        ):
            times.append(f["t"])
    return min(times)


def assert_standstill_before_every_cut(drives):
    for d in drives:
        cuts = [(n, v) for n, v in d.torque_off if n in CUTS]
        assert all(v < STANDSTILL_COUNTS for _, v in cuts), (d.id, d.torque_off)


def assert_aborted_naming(code, metrics, drive_text):
    assert code == 1
    assert metrics["status"] == "aborted" and drive_text in metrics["stop_reason"], metrics["stop_reason"]


# ------------------------------------------------------------------ the five situations


def test_a_slow_quick_stop_is_held_until_standstill_before_the_voltage_is_cut(tmp_path, cli, monkeypatch):
    code, m, msgs, drives, _ = run_hil(
        tmp_path,
        cli,
        monkeypatch,
        stop_timeout_s=3.0,
        faults=[{"kind": "slow_quick_stop", "node_id": 3, "delay_s": 2.0}, {"kind": "emcy", "node_id": 5, "at_s": 2.0}],
    )
    assert_aborted_naming(code, m, "drive 5 (cable 5): EMCY 0x2310")
    assert first_stop_frame(msgs, 2.0) - 2.0 <= 2 * DT + 1e-9
    slow = drives[2]
    assert slow.transitions[-2:] == [11, 12]  # it stopped by itself at the end of its quick stop ...
    assert_standstill_before_every_cut(drives)  # ... and no drive lost torque while turning
    assert all(d.state in (State.SWITCH_ON_DISABLED, State.FAULT) for d in drives)


def test_a_quick_stop_longer_than_the_maximum_leaves_the_voltage_on_and_says_so(tmp_path, cli, monkeypatch):
    code, m, msgs, drives, _ = run_hil(
        tmp_path,
        cli,
        monkeypatch,
        stop_timeout_s=0.1,
        faults=[{"kind": "slow_quick_stop", "node_id": 3, "delay_s": 5.0}, {"kind": "emcy", "node_id": 5, "at_s": 2.0}],
    )
    assert_aborted_naming(code, m, "drive 5 (cable 5)")
    assert "drive 3 (cable 3) still moving" in m["stop_reason"] and "0.1 s after quick stop" in m["stop_reason"]
    assert "drive 3 (cable 3): voltage left on, quick stop held" in m["stop_reason"]
    slow = drives[2]
    assert slow.state is State.QUICK_STOP_ACTIVE and abs(slow.velocity) > STANDSTILL_COUNTS
    assert_standstill_before_every_cut(drives)
    slow.advance(5.0)  # it finishes its own ramp and disables itself at standstill (option code 2)
    assert slow.state is State.SWITCH_ON_DISABLED and slow.torque_off[-1] == (12, 0.0)


def test_a_drive_that_quick_stops_by_itself_is_not_put_back_into_operation(tmp_path, cli, monkeypatch):
    code, m, msgs, drives, _ = run_hil(
        tmp_path, cli, monkeypatch, faults=[{"kind": "self_quick_stop", "node_id": 4, "at_s": 2.0}]
    )
    # seen within a period: still braking (QUICK STOP ACTIVE) or, option code 2, already stopped and disabled
    assert_aborted_naming(code, m, "drive 4 (cable 4) left OPERATION ENABLED: ")
    assert re.search(r"OPERATION ENABLED: (QUICK STOP ACTIVE|SWITCH ON DISABLED) \(statusword", m["stop_reason"])
    assert first_stop_frame(msgs, 2.0) - 2.0 <= 2 * DT + 1e-9
    assert 16 not in drives[3].transitions, drives[3].transitions  # option code 2 written: no way back
    assert struct.unpack("<h", drives[3].get_data(0x605A, 0))[0] == 2
    assert_standstill_before_every_cut(drives)


def test_the_stop_reaches_a_drive_that_dropped_to_pre_operational_by_sdo(tmp_path, cli, monkeypatch):
    code, m, msgs, drives, _ = run_hil(
        tmp_path, cli, monkeypatch, faults=[{"kind": "nmt_drop", "node_id": 5, "at_s": 2.0}]
    )
    assert_aborted_naming(code, m, "drive 5 (cable 5)")
    assert first_stop_frame(msgs, 2.0) - 2.0 <= 4 * DT + 1e-9
    dropped = drives[4]
    assert dropped.nmt.state == "PRE-OPERATIONAL"
    assert dropped.state is State.SWITCH_ON_DISABLED and dropped.transitions[-2:] == [11, 12]
    assert abs(dropped.velocity) < STANDSTILL_COUNTS
    assert_standstill_before_every_cut(drives)


def test_a_drive_whose_tpdos_stop_is_a_safe_stop_within_the_tpdo_watchdog(tmp_path, cli, monkeypatch):
    code, m, msgs, drives, _ = run_hil(
        tmp_path, cli, monkeypatch, faults=[{"kind": "silent_tpdo", "node_id": 2, "at_s": 2.0, "code": 0x7300}]
    )
    assert_aborted_naming(code, m, "drive 2 (cable 2): no TPDO for 2 control periods")
    assert first_stop_frame(msgs, 2.0) - 2.0 <= 4 * DT + 1e-9
    notes = [x["message"] for x in msgs["/log"] if x["name"] == "canopen"]
    assert any("drive 2 (cable 2) in FAULT, error code 0x603F = 0x7300" in n for n in notes), notes
    assert_standstill_before_every_cut(drives)


def test_a_drive_in_fault_names_its_error_code(tmp_path, cli, monkeypatch):
    """A FAULT seen in the statusword (no EMCY): the reason carries 0x603F, read by SDO."""
    import cdprctl_adapters.canopen.emulator as emulator

    def silent_fault(self, code, register=0x01):  # FAULT and error code, but the EMCY frame is lost
        with self.lock:
            self.state = State.FAULT
            self.transitions += [13, 14]
            self.error_code, self.error_register = code, register

    monkeypatch.setattr(emulator.EmulatedDrive, "inject_emcy", silent_fault)
    code, m, msgs, drives, _ = run_hil(
        tmp_path, cli, monkeypatch, faults=[{"kind": "emcy", "node_id": 6, "at_s": 2.0, "code": 0x3210}]
    )
    assert_aborted_naming(
        code,
        m,
        "drive 6 (cable 6) left OPERATION ENABLED: FAULT (statusword 0x0208); "
        "drive 6 (cable 6): error code 0x603F = 0x3210 (",
    )
    assert first_stop_frame(msgs, 2.0) - 2.0 <= 2 * DT + 1e-9


# ------------------------------------------------------------- drives that configure differently


@pytest.mark.parametrize("kind", ["strict_cob_id", "fixed_mapping"])
def test_stricter_drives_configure_and_converge(tmp_path, cli, monkeypatch, kind):
    code, m, msgs, drives, err = run_hil(
        tmp_path, cli, monkeypatch, faults=[{"kind": kind, "node_id": n} for n in range(1, 9)]
    )
    assert code == 0 and m["status"] == "converged", err


def test_a_fixed_mapping_that_lacks_an_object_is_one_line_naming_drive_and_object(tmp_path, cli, monkeypatch):
    import cdprctl_adapters.canopen.emulator as emulator

    boot = emulator.EmulatedDrive.boot

    def boot_with_short_tpdo1(self):
        if self.fixed_mapping:
            self.data_store.setdefault(0x1A00, {})[0] = bytes([1])  # statusword only
        boot(self)

    monkeypatch.setattr(emulator.EmulatedDrive, "boot", boot_with_short_tpdo1)
    code, m, _, _, err = run_hil(tmp_path, cli, monkeypatch, faults=[{"kind": "fixed_mapping", "node_id": 7}])
    assert code == 2 and m is None
    assert len(err.strip().splitlines()) == 1
    assert (
        "drive 7 (cable 7): TPDO1 mapping 0x1A00 is read-only and maps [0x60410010], not [0x60410010, 0x60640020]"
    ) in err


def test_csv_writes_the_interpolation_and_cycle_periods_and_the_quick_stop_settings(monkeypatch):
    from test_hil import hil_cfg

    from cdprctl import adapter

    cfg = hil_cfg(
        drives=[
            {
                "node_id": i,
                "drum_radius_m": 0.02,
                "gear_ratio": 10.0,
                "counts_per_rev": 4096,
                "direction": 1,
                "speed_limit_m_s": 0.2,
                "quick_stop_option_code": 6,
                "quick_stop_decel_m_s2": 0.5,
            }
            for i in range(1, 9)
        ]
    )
    be = adapter.create(cfg)
    try:
        for d, _ in drives_of(be):
            assert (d._stored(0x60C2, 1), struct.unpack("<b", d.get_data(0x60C2, 2))[0]) == (50, -3)
            assert d._stored(0x1006, 0) == 50_000  # µs
            assert struct.unpack("<h", d.get_data(0x605A, 0))[0] == 6
            assert d._stored(0x6085, 0) == round(0.5 * COUNTS_PER_M)  # counts/s²
    finally:
        be.close()


# ------------------------------------------------------------------------ units


def test_si_unit_velocity_conversions():
    # increments per second, with a prefix: 10^-1 inc/s per unit, so 10 units per count/s
    assert velocity_scale(0x00B50300, 4096, "d") == 1.0
    assert velocity_scale(0xFFB50300, 4096, "d") == pytest.approx(10.0)
    # 1 rpm = 4096 counts / 60 s: 60/4096 rpm per count/s; 0.001 rpm units: 1000 times more
    assert velocity_scale(0x00B44700, 4096, "d") == pytest.approx(60 / 4096)
    assert velocity_scale(0xFDB44700, 4096, "d") == pytest.approx(60 / 4096 * 1000)
    with pytest.raises(AdapterError, match=r"drive 2 \(cable 2\): SI unit velocity 0x60A9 = 0x00010300"):
        velocity_scale(0x00010300, 4096, "drive 2 (cable 2)")  # m/s


def test_a_drive_in_an_unknown_velocity_unit_is_refused_before_anything_moves(tmp_path, monkeypatch):
    from test_hil import hil_cfg

    import cdprctl_adapters.canopen.emulator as emulator
    from cdprctl import adapter

    init = emulator.EmulatedDrive.__init__

    def in_m_per_s(self, node_id, **kw):
        init(self, node_id, **{**kw, "si_unit_velocity": 0x00010300 if node_id == 2 else None})

    monkeypatch.setattr(emulator.EmulatedDrive, "__init__", in_m_per_s)
    with pytest.raises(AdapterError, match=r"drive 2 \(cable 2\): SI unit velocity 0x60A9 = 0x00010300"):
        adapter.create(hil_cfg())


#: 0x60A9 values: rpm, 0.001 rpm, 0.1 increments/s (CiA 303-2: power of ten, numerator, denominator)
UNITS = {1: 0x00B44700, 2: 0xFDB44700, 3: 0xFFB50300, 5: 0xFDB44700}


def test_drives_in_other_velocity_units_converge_as_drives_in_counts_do(tmp_path, cli, monkeypatch):
    """Drives whose velocity objects are in rpm, 0.001 rpm or 0.1 inc/s (0x60A9) move the robot as counts/s
    drives do: the same run within the velocity quantisation of the coarsest unit (1 rpm ≈ 0.2 mm/s)."""
    (tmp_path / "counts").mkdir()
    (tmp_path / "units").mkdir()
    base_code, base, *_ = run_hil(tmp_path / "counts", cli, monkeypatch)
    code, m, msgs, drives, err = run_hil(
        tmp_path / "units",
        cli,
        monkeypatch,
        faults=[{"kind": "velocity_unit", "node_id": n, "si_unit": u} for n, u in UNITS.items()],
    )
    assert base_code == 0 and code == 0 and m["status"] == base["status"] == "converged", err
    assert m["duration_s"] == pytest.approx(base["duration_s"], abs=0.11)  # within two periods
    for key in ("image_deviation_px", "camera_deviation_m"):
        assert m[key]["max"] == pytest.approx(base[key]["max"], rel=0.05), key
    # the drives' own view: 0x606C in their unit, the commanded target converted back to counts/s
    by_node = {d.id: d for d in drives}
    assert by_node[1].velocity_unit_counts() == pytest.approx(4096 / 60)
    assert by_node[3].velocity_unit_counts() == pytest.approx(0.1)
    assert by_node[4].velocity_unit_counts() == 1.0


def test_the_interpolation_period_is_exact():
    assert interpolation_period(0.05) == (50, -3)
    assert interpolation_period(0.002) == (2, -3)
    assert interpolation_period(0.5) == (50, -2)
    v, e = interpolation_period(0.0125)
    assert v * 10.0**e == pytest.approx(0.0125, rel=1e-12) and v <= 255
    with pytest.raises(ValueError):
        interpolation_period(1 / 3)


def test_can_frames_share_the_control_messages_clock(tmp_path, cli, monkeypatch):
    """Each period's RPDOs, SYNC and the drives' TPDO replies carry the control message's own time stamp."""
    code, m, msgs, _, err = run_hil(tmp_path, cli, monkeypatch)
    assert code == 0, err
    frames = can_frames(msgs)
    for c in msgs["/cdpr/control"][:40]:
        at = [f for f in frames if abs(f["t"] - c["t"]) < 1e-9]
        tx_rpdo = {f["id"] for f in at if f["dir"] == "tx" and 0x201 <= f["id"] <= 0x208}
        rx_tpdo = {f["id"] for f in at if f["dir"] == "rx" and 0x181 <= f["id"] <= 0x188}
        assert tx_rpdo == set(range(0x201, 0x209)) and rx_tpdo == set(range(0x181, 0x189)), c["t"]


def test_cut_voltage_while_moving_disables_a_drive_still_turning(tmp_path, cli, monkeypatch):
    code, m, _, drives, _ = run_hil(
        tmp_path,
        cli,
        monkeypatch,
        stop_timeout_s=0.1,
        cut_voltage_while_moving=True,
        faults=[{"kind": "slow_quick_stop", "node_id": 3, "delay_s": 5.0}, {"kind": "emcy", "node_id": 5, "at_s": 2.0}],
    )
    assert_aborted_naming(code, m, "drive 3 (cable 3) still moving")
    assert "voltage left on" not in m["stop_reason"]
    n, v = drives[2].torque_off[-1]
    assert n == 12 and v > STANDSTILL_COUNTS  # asked for: cut while turning
    assert drives[2].state is State.SWITCH_ON_DISABLED


def test_the_emulated_quick_stop_ramp_integrates_exactly():
    """Linear ramp on 0x6085: the step's mean velocity against a fine Euler integration of the same ramp."""
    from cdprctl_adapters.canopen.emulator import EmulatedDrive

    d = EmulatedDrive(9)
    d.data_store.setdefault(0x6085, {})[0] = struct.pack("<I", 4000)  # counts/s²
    d.state, d.velocity = State.QUICK_STOP_ACTIVE, 1000.0

    def fine(v0, h, n=200_000):
        x, v, dt = 0.0, v0, h / n
        for _ in range(n):
            v_next = max(v - 4000 * dt, 0.0)
            x += 0.5 * (v + v_next) * dt
            v = v_next
        return x, v

    for h in (0.2, 0.2):  # the second step ends the ramp inside the step
        x_ref, v_ref = fine(d.velocity, h)
        p0 = d.position
        v_mean, v_end = d.advance(h)
        assert d.position - p0 == pytest.approx(x_ref, abs=1e-6) and v_end == pytest.approx(v_ref, abs=1e-6)
    assert d.state is State.SWITCH_ON_DISABLED and d.torque_off == [(12, 0.0)]  # option code 2, at standstill
