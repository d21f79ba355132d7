"""The CAN winch backend at the wire level: scripted frames from a peer on python-can's virtual bus.

As canopen's own SDO tests do, each test states the frames the master must
send and scripts the drive's replies; here they travel over a real
python-can bus (``virtual``, a fresh channel per test), so the test sees
exactly what a drive would.
"""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import canopen
import numpy as np
import pytest

from cdprctl.adapter import WallClock
from cdprctl.errors import AdapterError, SafetyStop
from cdprctl_adapters.canopen import cia402, od
from cdprctl_adapters.canopen.bus import LoggedNetwork, frame_bits
from cdprctl_adapters.canopen.cia402 import Cia402Error, State
from cdprctl_adapters.canopen.config import DriveConfig, HilConfig
from cdprctl_adapters.canopen.monitor import Phase
from cdprctl_adapters.canopen.winches import CanopenWinches, DriveLink

H = bytes.fromhex


class Peer:
    """A scripted drive: every frame the master sends is recorded; ``respond(id, data)`` gives replies."""

    def __init__(self, channel: str, respond):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.respond = respond
        self.received: list[tuple[int, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            msg = self.bus.recv(0.01)
            if msg is None:
                continue
            self.received.append((msg.arbitration_id, bytes(msg.data)))
            for can_id, data in self.respond(msg.arbitration_id, bytes(msg.data)) or ():
                self.send(can_id, data)

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def close(self):
        self._stop.set()
        self._thread.join(1)
        self.bus.shutdown()


class Script:
    """Expected request → scripted reply, in order; anything else is recorded as unexpected."""

    def __init__(self, steps):
        self.steps = list(steps)
        self.unexpected: list[tuple[int, bytes]] = []

    def __call__(self, can_id, data):
        if self.steps and (can_id, data) == self.steps[0][:2]:
            _, _, reply = self.steps.pop(0)
            return [reply] if reply else []
        self.unexpected.append((can_id, data))
        return []


@pytest.fixture
def channel():
    return f"test-{uuid.uuid4().hex}"


@pytest.fixture
def master(channel):
    net = LoggedNetwork()
    net.connect(interface="virtual", channel=channel)
    yield net
    net.disconnect()


def link_for(net: LoggedNetwork, node_id: int = 3, timeout: float = 0.2) -> DriveLink:
    node = canopen.RemoteNode(node_id, od.drive_od(node_id))
    net.add_node(node)
    cfg = DriveConfig(node_id=node_id, drum_radius_m=0.02, gear_ratio=10, counts_per_rev=4096, speed_limit_m_s=0.2)
    return DriveLink(node, 1, cfg, timeout)


def sdo_write_ok(index, sub):
    return (0x583, struct.pack("<BHB4x", 0x60, index, sub))


def test_set_mode_writes_0x6060_and_reads_0x6061_back(master, channel):
    script = Script(
        [
            (0x603, H("2f60600009000000"), sdo_write_ok(0x6060, 0)),
            (0x603, H("4061600000000000"), (0x583, H("4f61600009000000"))),
        ]
    )
    peer = Peer(channel, script)
    try:
        cia402.set_mode(link_for(master), 9, timeout=0.2)
    finally:
        peer.close()
    assert not script.steps and not script.unexpected
    # both directions recorded, in order
    frames = [(d, i, data.hex()) for _, i, data, d in master.drain()]
    assert frames == [
        ("tx", 0x603, "2f60600009000000"),
        ("rx", 0x583, "6060600000000000"),
        ("tx", 0x603, "4061600000000000"),
        ("rx", 0x583, "4f61600009000000"),
    ]


def test_a_drive_that_ignores_the_mode_is_caught_by_the_read_back(master, channel):
    def respond(can_id, data):
        if data[0] == 0x2F:
            return [sdo_write_ok(0x6060, 0)]
        if data[:3] == H("406160"):
            return [(0x583, H("4f61600003000000"))]  # still profile velocity

    peer = Peer(channel, respond)
    try:
        with pytest.raises(Cia402Error, match=r"display \(0x6061\) shows 3 .* after writing 9"):
            cia402.set_mode(link_for(master), 9, timeout=0.1)
    finally:
        peer.close()


def test_enable_sends_shutdown_switch_on_enable_operation_checking_each_state(master, channel):
    def sw(w):
        return (0x583, struct.pack("<BHBH2x", 0x4B, 0x6041, 0, w))

    read_sw = H("4041600000000000")

    def cw(w):
        return struct.pack("<BHBH2x", 0x2B, 0x6040, 0, w)

    script = Script(
        [
            (0x603, read_sw, sw(0x0250)),
            (0x603, cw(0x06), sdo_write_ok(0x6040, 0)),
            (0x603, read_sw, sw(0x0231)),
            (0x603, cw(0x07), sdo_write_ok(0x6040, 0)),
            (0x603, read_sw, sw(0x0233)),
            (0x603, cw(0x0F), sdo_write_ok(0x6040, 0)),
            (0x603, read_sw, sw(0x0637)),
        ]
    )
    peer = Peer(channel, script)
    try:
        seen = cia402.drive_to(link_for(master), State.OPERATION_ENABLED)
    finally:
        peer.close()
    assert not script.steps and not script.unexpected
    assert seen == [0x0250, 0x0231, 0x0233, 0x0637]


def test_an_sdo_abort_is_an_error_naming_drive_and_object(master, channel):
    def abort(can_id, data):
        return [(0x583, struct.pack("<BHBI", 0x80, 0x6060, 0, 0x06090030))]

    peer = Peer(channel, abort)
    try:
        with pytest.raises(AdapterError, match=r"drive 3 \(cable 1\): SDO write of 9 to 0x6060:0 refused"):
            link_for(master).write(od.MODES_OF_OPERATION, 0, 9)
    finally:
        peer.close()


def test_a_drive_that_does_not_answer_is_reported_within_the_sdo_timeout(master, channel):
    t0 = time.monotonic()
    with pytest.raises(AdapterError, match=r"drive 3 \(cable 1\) does not answer .* within 0.1 s"):
        link_for(master, timeout=0.1).read(od.DEVICE_TYPE)
    assert time.monotonic() - t0 < 0.5


def winches_on(master, n=2, mode="csv", robot_max_speed=None) -> CanopenWinches:
    cfg = HilConfig(
        mode=mode,
        drives=[
            DriveConfig(
                node_id=i,
                drum_radius_m=0.02,
                gear_ratio=10,
                counts_per_rev=4096,
                direction=1 if i == 1 else -1,
                speed_limit_m_s=0.2,
            )
            for i in range(1, n + 1)
        ],
    )
    w = CanopenWinches(cfg, master, WallClock(), 0.05, robot_max_speed)
    w.add_nodes()
    w.enabled = True  # as after enable(), without a drive to enable
    w.life.phase = Phase.RUNNING
    return w


def test_command_sends_one_rpdo_per_drive_then_sync_in_drive_units(master, channel):
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master)
        sent = w.command(np.array([0.1, 0.05]))
        assert peer.received == []  # latched: nothing goes out before the next period's start
        w.start_period()
        time.sleep(0.05)
    finally:
        peer.close()
    counts_per_m = 10 * 4096 / (2 * np.pi * 0.02)
    c1, c2 = round(0.1 * counts_per_m), round(-0.05 * counts_per_m)  # cable 2 winds the other way
    assert peer.received == [(0x201, struct.pack("<Hi", 0x0F, c1)), (0x202, struct.pack("<Hi", 0x0F, c2)), (0x080, b"")]
    np.testing.assert_allclose(sent, [0.1, 0.05])


def test_a_command_above_the_limit_is_scaled_and_the_frames_carry_the_scaled_value(master, channel):
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master, mode="pv")
        sent = w.command(np.array([0.4, -0.1]))
        w.start_period()
        time.sleep(0.05)
    finally:
        peer.close()
    np.testing.assert_allclose(sent, [0.2, -0.05])
    limit = w.links[0].limit_counts
    (cw1, t1), (cw2, t2) = (struct.unpack("<Hi", d) for _, d in peer.received)
    assert len(peer.received) == 2  # profile velocity: no SYNC
    assert abs(t1) <= limit and abs(t1) >= limit - 1 and abs(t2) <= limit / 4 + 1


def test_emcy_mid_run_makes_the_next_command_a_safety_stop(master, channel):
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master)
        w.command(np.zeros(2))
        w.start_period()
        deadline = time.monotonic() + 1
        while len(peer.received) < 3 and time.monotonic() < deadline:  # the period's RPDOs and SYNC arrived
            time.sleep(0.001)
        peer.send(0x082, struct.pack("<HB5s", 0x2310, 0x03, b""))  # drive 2: over-current
        deadline = time.monotonic() + 1
        while w.fault is None and time.monotonic() < deadline:
            time.sleep(0.001)
        n = len(peer.received)
        with pytest.raises(SafetyStop, match=r"drive 2 \(cable 2\): EMCY 0x2310 \(Current\)"):
            w.command(np.full(2, 0.01))
        with pytest.raises(SafetyStop, match=r"EMCY 0x2310"):  # nor does the period's start send anything
            w.start_period()
        time.sleep(0.02)
    finally:
        peer.close()
    assert len(peer.received) == n  # the faulted command never reached the bus


def test_a_statusword_leaving_operation_enabled_is_a_fault(master, channel):
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master)
        peer.send(0x181, struct.pack("<Hi", 0x0637, 0))
        peer.send(0x181, struct.pack("<Hi", 0x0218, 0))  # FAULT
        deadline = time.monotonic() + 1
        while w.fault is None and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        peer.close()
    assert "drive 1 (cable 1) left OPERATION ENABLED: FAULT (statusword 0x0218)" == w.fault


def test_heartbeat_loss_is_flagged_after_the_consumer_time(master, channel):
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master, n=1)
        w.start_watchdog()
        for _ in range(5):
            time.sleep(0.02)
            peer.send(0x701, b"\x05")
            t_last = time.monotonic()
        time.sleep(0.05)
        assert w.fault is None
        while w.fault is None and time.monotonic() - t_last < 1:
            time.sleep(0.002)
        waited = time.monotonic() - t_last
    finally:
        w.monitor.stop()
        peer.close()
    assert w.fault is not None and "drive 1 (cable 1): heartbeat lost" in w.fault
    assert 0.2 <= waited < 0.35  # drive_heartbeat_timeout_ms = 200, checked every 10 ms


def test_frame_bits_at_1_mbit():
    # 8-byte standard data frame: 108 bits unstuffed + up to 24 stuff bits + 3 interframe bits
    assert frame_bits(8) == 44 + 64 + (34 + 64 - 1) // 4 + 3
    assert frame_bits(0) == 44 + 8 + 3
    # the published worst cases (Davis et al., "CAN schedulability analysis: refuted, revisited and
    # revised", 2007: g + 8s + 13 + ⌊(g + 8s − 1)/4⌋ with g = 34 / 54), which include the 3-bit interframe space
    assert (frame_bits(8), frame_bits(0), frame_bits(8, extended=True), frame_bits(0, extended=True)) == (
        135,
        55,
        160,
        80,
    )


def test_encoder_counts_to_cable_length_and_speed_with_an_offset_and_a_reversed_drum():
    """l = offset + direction · counts · 2π r / (gear · counts/rev), worked by hand."""
    cfg = DriveConfig(
        node_id=1,
        drum_radius_m=0.02,
        gear_ratio=10,
        counts_per_rev=4096,
        direction=-1,
        length_offset_m=1.5,
        speed_limit_m_s=0.2,
    )
    link = DriveLink(canopen.RemoteNode(1, od.drive_od(1)), 1, cfg, 0.1)
    per_count = 2 * np.pi * 0.02 / (10 * 4096)  # 3.06796e-6 m
    assert link.length(1000) == pytest.approx(1.5 - 1000 * per_count, abs=1e-15)  # 1.49693204 m
    assert link.length(-40960) == pytest.approx(1.5 + 2 * np.pi * 0.02, abs=1e-12)  # one drum turn paid out
    assert link.speed(4096) == pytest.approx(-4096 * per_count, abs=1e-15)


# ------------------------------------------------------- units, read-backs, errors


def test_rpdo_targets_are_clipped_to_the_lower_of_drive_and_robot_limit(master, channel):
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master, mode="pv", robot_max_speed=0.1)  # drives allow 0.2 m/s, the robot 0.1
        w.command(np.array([0.4, -0.1]))
        w.start_period()
        w._send_rpdos(0x0F, np.array([0.3, 0.1000001]))  # past the base class's clipping: the counts still clip
        time.sleep(0.05)
    finally:
        peer.close()
    m_per_count = w.links[0].m_per_count
    targets = [struct.unpack("<Hi", d)[1] for _, d in peer.received]
    assert len(targets) == 4
    assert max(abs(t) for t in targets) == w.links[0].limit_counts == int(0.1 / m_per_count)
    assert all(abs(t) * m_per_count <= 0.1 for t in targets)  # the rounding never exceeds the robot's limit


def test_max_motor_speed_is_written_in_motor_rpm():
    cfg = DriveConfig(node_id=1, drum_radius_m=0.02, gear_ratio=10, counts_per_rev=4096, speed_limit_m_s=0.2)
    link = DriveLink(canopen.RemoteNode(1, od.drive_od(1)), 1, cfg, 0.1)
    # 0.2 m/s / (2π · 0.02 m) = 1.5915 drum rev/s, · 10 = 15.915 motor rev/s = 954.93 rpm: rounded down
    assert link.max_rpm == 954
    assert link.max_rpm * 2 * np.pi * 0.02 / 10 / 60 <= 0.2
    assert DriveLink(canopen.RemoteNode(1, od.drive_od(1)), 1, cfg, 0.1, limit_m_s=0.1).max_rpm == 477


def sdo_upload_reply(index, sub, value):
    return (0x583, struct.pack("<BHBI", 0x43, index, sub, value))


@pytest.mark.parametrize("reads, ok", [(0x4000_0183, True), (0x0000_0183, True), (0x4000_0184, False)])
def test_cob_id_read_back_ignores_the_no_rtr_bit_drives_set(master, channel, reads, ok):
    def respond(can_id, data):
        if data[0] == 0x23:
            return [sdo_write_ok(0x1800, 1)]
        if data[0] == 0x40:
            return [sdo_upload_reply(0x1800, 1, reads)]

    peer = Peer(channel, respond)
    try:
        link = link_for(master)
        if ok:
            link.write_raw(0x1800, 1, 0x183, 4, ignore=od.COB_ID_NO_RTR)
        else:
            with pytest.raises(AdapterError, match=r"0x1800:1 reads 0x40000184 after writing 0x183"):
                link.write_raw(0x1800, 1, 0x183, 4, ignore=od.COB_ID_NO_RTR)
        with pytest.raises(AdapterError, match=r"reads 0x"):  # other bits and other entries: exact
            link.write_raw(0x1800, 1, 0x185, 4, ignore=od.COB_ID_NO_RTR)
    finally:
        peer.close()


def test_a_can_error_in_raw_sdo_access_is_an_adapter_error(master, monkeypatch):
    link = link_for(master)

    def fail(*a, **k):
        raise can.CanOperationError("bus-off")

    monkeypatch.setattr(link.node.sdo, "upload", fail)
    monkeypatch.setattr(link.node.sdo, "download", fail)
    with pytest.raises(AdapterError, match=r"CAN bus error reading drive 3 \(cable 1\): bus-off"):
        link.read_raw(0x1800, 1)
    with pytest.raises(AdapterError, match=r"CAN bus error writing drive 3 \(cable 1\): bus-off"):
        link.write_raw(0x1800, 1, 0x183, 4)


def test_one_receive_error_does_not_make_later_sends_fail(master, channel):
    """python-can keeps the error in notifier.exception; canopen's check() would re-raise it on every send."""
    peer = Peer(channel, lambda i, d: [])
    try:
        w = winches_on(master)
        receive = master.bus._recv_internal
        fired = []

        def flaky(timeout):
            if not fired:
                fired.append(1)
                raise can.CanOperationError("transient receive error")
            return receive(timeout)

        master.bus._recv_internal = flaky
        deadline = time.monotonic() + 1
        while w.fault is None and time.monotonic() < deadline:
            time.sleep(0.002)
        assert w.fault == "CAN bus error: CanOperationError: transient receive error"
        assert master.notifier.exception is None
        n = len(peer.received)
        w._send_rpdos(int(cia402.Command.QUICK_STOP), np.zeros(2))  # what the stop sends
        time.sleep(0.05)
    finally:
        peer.close()
    assert peer.received[n:] == [(0x201, struct.pack("<Hi", 2, 0)), (0x202, struct.pack("<Hi", 2, 0)), (0x080, b"")]
    master.notifier.exception = can.CanOperationError("stored by hand")  # and check() reports, never raises
    master.check()
    assert master.notifier.exception is None


class _SlowClock(WallClock):
    """A clock whose reading takes 2 ms: it widens any window between a fault check and its recording."""

    def now(self) -> float:
        time.sleep(0.002)
        return super().now()


def test_a_fault_flagged_by_many_threads_at_once_is_recorded_once(master):
    """The notifier, the watchdog and the loop may flag together: one fault, one ``fault:`` line, its time."""
    cfg = HilConfig()
    w = CanopenWinches(cfg, master, _SlowClock(), 0.05)
    barrier = threading.Barrier(8)

    def flag(i):
        barrier.wait()
        w.flag_fault(f"fault {i}")

    threads = [threading.Thread(target=flag, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lines = [text for _, _, text in w._notes if text.startswith("fault:")]
    assert lines == [f"fault: {w.fault}"]
    assert w.fault_t is not None and w.fault_t <= w._notes[0][0]


def test_a_periods_frames_reach_the_log_at_its_tick_not_when_sent(master, channel, tmp_path):
    from cdprctl.runlog import RunLog, read_messages

    peer = Peer(channel, lambda i, d: [])
    path = tmp_path / "log.mcap"
    try:
        with RunLog(path, config_yaml="x: 1\n") as log:
            w = winches_on(master)
            w.attach_log(log)
            frames = log.topic("/can/frames")
            before = frames.sequence
            w.command(np.array([0.1, 0.05]))
            w.start_period()
            assert frames.sequence == before  # the period's start only sends: nothing serialised on its way out
            log.tick()
            assert frames.sequence == before + 1  # one message: two RPDOs and the SYNC, at the period's end
            log.tick()
            assert frames.sequence == before + 1  # a period without frames writes no message
    finally:
        peer.close()
    (*_, last) = read_messages(path)["/can/frames"]
    assert [(f["id"], f["dir"]) for f in last["frames"]] == [(0x201, "tx"), (0x202, "tx"), (0x080, "tx")]
    assert last["t"] == last["frames"][0]["t"]


def test_a_reading_from_the_tpdos_is_stamped_when_they_arrived_not_when_it_is_read(master, channel):
    """A TPDO answers a SYNC: the position it carries is of that instant, however late the loop reads it."""

    def answer_sync(can_id, data):
        if can_id == 0x80:
            tpdo1 = [(0x181, struct.pack("<Hi", 0x0637, 1000)), (0x182, struct.pack("<Hi", 0x0637, -2000))]
            return [*tpdo1, (0x281, struct.pack("<i", 0)), (0x282, struct.pack("<i", 0))]
        return []

    peer = Peer(channel, answer_sync)
    try:
        w = winches_on(master)
        t_sync = w.clock.now()
        w.command(np.zeros(2))
        w.start_period()
        deadline = time.monotonic() + 1
        while any(link.position_sample is None or link.velocity is None for link in w.links) and (
            time.monotonic() < deadline
        ):
            time.sleep(0.001)
        arrived = w.clock.now()
        time.sleep(0.1)  # the loop reads a period later
        reading = w.read()
    finally:
        peer.close()
    assert t_sync <= reading.t <= arrived < reading.t + 0.05
    np.testing.assert_allclose(reading.lengths, [w.links[0].length(1000), w.links[1].length(-2000)])


def test_a_periods_start_waits_for_the_answers_to_its_sync_and_no_longer_than_its_bound(master, channel, monkeypatch):
    """csv: the period senses the positions of its own SYNC; a drive that does not answer costs at most the bound."""
    sent = []

    def answer_sync(can_id, data):
        if can_id == 0x80:
            sent.append(1)
            time.sleep(0.001)  # the drives' reaction time
            n = 1000 * len(sent)
            return [
                (0x181, struct.pack("<Hi", 0x0637, n)),
                (0x182, struct.pack("<Hi", 0x0637, -n)),
                (0x281, struct.pack("<i", 7)),
                (0x282, struct.pack("<i", 7)),
            ]
        return []

    import cdprctl_adapters.canopen.winches as can_winches

    peer = Peer(channel, answer_sync)
    try:
        w = winches_on(master)
        # a bound a loaded machine keeps (0.1 s); the drives answer in about a millisecond
        monkeypatch.setattr(can_winches, "TPDO_WAIT_S", 0.1)
        w.dt = 1.0
        for k in (1, 2, 3):
            w.start_period()
            reading = w.read()  # at once: the answers to this period's SYNC are in
            np.testing.assert_allclose(reading.lengths, [w.links[0].length(1000 * k), w.links[1].length(-1000 * k)])
    finally:
        peer.close()
    monkeypatch.setattr(can_winches, "TPDO_WAIT_S", 0.005)
    w.dt = 0.05
    silent = Peer(channel, lambda i, d: [])
    try:
        t0 = time.perf_counter()
        w.start_period()
        waited = time.perf_counter() - t0
    finally:
        silent.close()
    assert 0.005 - 1e-3 <= waited < 0.5  # the bound (a tenth of Δt = 50 ms, at most 5 ms), not more
