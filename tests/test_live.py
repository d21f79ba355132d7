"""The live view: `cdprctl run --live` against a WebSocket client speaking the Foxglove protocol, and its queue."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from cdprctl.cli.options import LIVE_DEFAULT_ADDRESS, fill_optional_values
from cdprctl.errors import InputError
from cdprctl.live import DEFAULT_ADDRESS, STOP_REASON, STOP_SERVICE, LiveServer, LiveSink, parse_address
from cdprctl.runlog import read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl.settings.profiles import shipped_dir

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from foxglove_client import FoxgloveClient  # noqa: E402 - needs websockets


def _long_task(tmp_path: Path) -> Path:
    data = yaml.safe_load((shipped_dir("task") / "paper.yaml").read_text())
    data["stop"]["timeout_s"] = 120.0
    data["tracking"]["t_full_s"] = 100.0
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _log_messages(path: Path, topic: str) -> dict[int, bytes]:
    """log time -> message bytes of ``topic``, read with the mcap package (which also checks the file is finished)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # summary and footer written: the log was finalised
        return {m.log_time: m.data for _, _, m in reader.iter_messages(topics=[topic])}


# ---------------------------------------------------------------- the command, end to end


@pytest.mark.parametrize("adapter", ["sim", pytest.param("hil", marks=pytest.mark.slow)])
def test_run_live_serves_the_log_topics_and_the_stop_service_ends_it_as_ctrl_c(tmp_path, adapter):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cdprctl",
            "run",
            "--realtime",
            "--task",
            str(_long_task(tmp_path)),
            "--out",
            str(out),
            "--live",
            "127.0.0.1:0",
            "--adapter",
            adapter,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stderr.readline()
        assert "live view on ws://" in line, line
        url = line.split(" on ", 1)[1].split()[0]
        client = FoxgloveClient(url)
        client.wait_for(lambda: client.server_info is not None, 10, "serverInfo")
        assert "services" in client.server_info["capabilities"]
        # every topic of the log is advertised, with the log's schema name and encoding
        topics = {
            "/cdpr/control": "cdprctl.Control",
            "/cdpr/estimate": "cdprctl.Estimate",
            "/tf": "foxglove.FrameTransforms",
            "/log": "foxglove.Log",
            "/sim/truth": "cdprctl.Truth",
        }
        if adapter == "hil":
            topics["/can/frames"] = "cdprctl.CanFrames"
        client.wait_for(lambda: set(topics) <= set(client.channels), 30, "the log's channels")
        for topic, schema in topics.items():
            ch = client.channels[topic]
            assert (ch["schemaName"], ch["encoding"], ch["schemaEncoding"]) == (schema, "json", "jsonschema")
        sub = client.subscribe("/cdpr/control")
        client.wait_for(lambda: len(client.messages[sub]) >= 20, 30, "20 /cdpr/control messages")
        assert not client.statuses, client.statuses
        answer = client.call(STOP_SERVICE, {})
        assert answer == {"stopping": True, "reason": f"interrupted by {STOP_REASON}"}
        stdout, stderr = proc.communicate(timeout=30)
        received = list(client.messages[sub])
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "aborted"
    assert m["stop_reason"] == f"interrupted by {STOP_REASON}"
    logged = _log_messages(out / "log.mcap", "/cdpr/control")
    # what the viewer got is what the log holds: same log times, same bytes, in order
    assert len(received) >= 20
    assert [t for t, _ in received] == sorted(t for t, _ in received)
    for t, data in received:
        assert t in logged, t
        assert json.loads(data) == json.loads(logged[t])
    # the channel schema is the log's JSON Schema
    with open(out / "log.mcap", "rb") as f:
        schemas = {c.topic: s.data for s, c, _ in make_reader(f).iter_messages(topics=["/cdpr/control"])}
    assert json.loads(client.channels["/cdpr/control"]["schema"]) == json.loads(schemas["/cdpr/control"])
    logs = read_messages(out / "log.mcap")["/log"]
    assert f"stop: aborted: interrupted by {STOP_REASON}" in [m["message"] for m in logs[-2:]]
    if adapter == "hil":  # the drives' safe stop, as after Ctrl-C
        assert any(m["name"] == "canopen" and m["message"].startswith("safe stop") for m in logs)


def test_live_without_the_sdk_is_a_one_line_error_naming_the_extra(tmp_path, monkeypatch, capsys):
    from cdprctl.cli.app import run_app

    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove raises ImportError
    out = tmp_path / "run"
    assert run_app(["run", "--live", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--live" in err and "[live]" in err and "foxglove-sdk" in err, err
    assert not out.exists()


@pytest.mark.parametrize("bad", ["host:port", "127.0.0.1:70000", "bad host:80", "-1"])
def test_bad_live_address_is_an_input_error(bad):
    with pytest.raises(InputError, match="--live"):
        parse_address(bad)


def test_live_addresses():
    assert parse_address(DEFAULT_ADDRESS) == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    assert parse_address(":0") == ("127.0.0.1", 0)
    assert parse_address("lab-pc.local:8765") == ("lab-pc.local", 8765)
    assert LIVE_DEFAULT_ADDRESS == DEFAULT_ADDRESS


def test_live_without_a_value_takes_the_default_address():
    assert fill_optional_values(["run", "--live"]) == ["run", "--live", DEFAULT_ADDRESS]
    assert fill_optional_values(["run", "--live", "--yes"]) == ["run", "--live", DEFAULT_ADDRESS, "--yes"]
    assert fill_optional_values(["run", "--live", ":9000", "-y"]) == ["run", "--live", ":9000", "-y"]
    assert fill_optional_values(["run", "--live=:9000"]) == ["run", "--live=:9000"]
    assert fill_optional_values(["x", "--", "--live"]) == ["x", "--", "--live"]


def test_port_in_use_is_an_input_error():
    first = LiveServer("127.0.0.1:0", None)
    first.start()
    try:
        with pytest.raises(InputError, match="cannot serve the live view"):
            LiveServer(f"127.0.0.1:{first.port}", None)
    finally:
        first.close()


# ---------------------------------------------------------------- the queue


class _Recorder:
    """A publish callable that can be held (a stalled viewer) and records what it got."""

    def __init__(self) -> None:
        self.got: list[tuple[int, int, bytes]] = []
        self.release = threading.Event()
        self.release.set()

    def __call__(self, index: int, log_time: int, data: bytes) -> None:
        self.release.wait()
        self.got.append((index, log_time, data))


def _wait(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.005)
    return cond()


def test_a_full_queue_drops_its_oldest_messages_and_counts_them():
    rec = _Recorder()
    rec.release.clear()
    sink = LiveSink(rec, queue_size=4, interval_s=0.001, subscribed_only=False)
    ch = sink.add_channel("/x", "x", b"{}")
    sink.add_message(ch, 0, b"0", 0, 1)
    assert _wait(lambda: sink.queued == 0)  # the publisher took it and now hangs in publish
    for i in range(1, 11):
        sink.add_message(ch, i, str(i).encode(), i, i + 1)
    assert sink.stats().dropped == 6
    rec.release.set()
    stats = sink.close()
    assert [t for _, t, _ in rec.got] == [0, 7, 8, 9, 10]  # the newest four after the one in flight
    assert (stats.published, stats.dropped) == (5, 6)


def test_only_subscribed_channels_are_queued_and_tf_is_resent_to_a_new_subscriber():
    rec = _Recorder()
    sink = LiveSink(rec, interval_s=0.001)
    tf = sink.add_channel("/tf", "foxglove.FrameTransforms", b"{}")
    ctl = sink.add_channel("/cdpr/control", "cdprctl.Control", b"{}")
    sink.add_message(tf, 10, b"static", 10, 1)
    sink.add_message(ctl, 10, b"c1", 10, 1)
    sink.add_message(tf, 20, b"moving", 20, 2)
    sink.subscribe(tf)
    sink.subscribe(ctl)
    sink.add_message(ctl, 30, b"c2", 30, 2)
    stats = sink.close()
    assert rec.got == [(tf, 20, b"static"), (ctl, 30, b"c2")]  # the rigid frames again, at the newest time
    assert stats.unsubscribed == 3
    sink2 = LiveSink(rec, interval_s=0.001)
    c = sink2.add_channel("/c", "c", b"{}")
    sink2.subscribe(c)
    sink2.unsubscribe(c)
    sink2.add_message(c, 1, b"x", 1, 1)
    assert sink2.close().unsubscribed == 1


def test_can_frames_are_thinned_to_their_rate_by_log_time():
    """hil's traffic: a burst of 34 frames within 2 ms every 50 ms; 100 frames/s of it get through, in every burst."""
    rec = _Recorder()
    sink = LiveSink(rec, queue_size=4096, interval_s=0.001, subscribed_only=False, throttle_hz={"/can/frames": 100.0})
    can = sink.add_channel("/can/frames", "cdprctl.CanFrame", b"{}")
    other = sink.add_channel("/log", "foxglove.Log", b"{}")
    ms = 1_000_000
    times = [k * 50 * ms + j * ms // 17 for k in range(40) for j in range(34)]  # 2 s
    for i, t in enumerate(times):
        sink.add_message(can, t, b"f", t, i + 1)
        sink.add_message(other, t, b"l", t, i + 1)
    stats = sink.close()
    got = [t for i, t, _ in rec.got if i == can]
    per_burst = np.bincount(np.array(got) // (50 * ms), minlength=40)
    # the bucket starts full (10 frames), then refills 5 frames per 50 ms: 10 + 39 * 5
    assert len(got) == 205 and per_burst[0] == 10 and set(per_burst[1:]) == {5}
    assert sum(1 for i, _, _ in rec.got if i == other) == len(times)  # other topics are not thinned
    assert stats.throttled == len(times) - 205


@pytest.mark.slow
def test_a_viewer_that_never_returns_does_not_slow_the_run_loop(tmp_path):
    """The publisher hangs in its first call for the whole run: the loop keeps its periods, the queue drops."""
    cfg = config.build(realtime=True)
    dt = cfg.task.dt_s
    cfg.task.stop.threshold = 1e-12
    cfg.task.stop.timeout_s = 39.5 * dt  # 40 periods, 2 s
    rec = _Recorder()
    rec.release.clear()
    sink = LiveSink(rec, queue_size=16, interval_s=0.001, subscribed_only=False)
    stamps: list[float] = []
    try:
        out = experiment.run_experiment(
            cfg, tmp_path / "run", log_sinks=[sink], on_step=lambda p: stamps.append(time.perf_counter())
        )
    finally:
        rec.release.set()
        stats = sink.close()
    assert out.metrics["status"] == "timeout"
    # a loop held by the publisher would stop for good; a loaded machine only shifts periods by a few tens of ms
    # (benchmarks/bench_live.py measures the jitter itself)
    # (a late period makes the loop skip to the next period boundary: those are counted, not run)
    gaps = np.diff(stamps)
    assert len(stamps) + out.metrics["skipped_periods"] == 40
    assert gaps.max() < 0.5 and stamps[-1] - stamps[0] < 39 * dt + 0.5, gaps.max()
    assert stats.dropped > 100  # the run logged several hundred messages into a queue of 16


def test_a_websocket_viewer_that_stops_reading_never_blocks_publishing():
    """A real client with a 4 KiB receive buffer that reads nothing: 30 MB queued, no call on the loop's side waits."""
    server = LiveServer("127.0.0.1:0", None, backlog=64)
    try:
        ch = server.sink.add_channel("/camera/image", "foxglove.CompressedImage", b'{"type": "object"}')
        server.start()
        client = FoxgloveClient(server.url, recv_buffer=4096)
        sub = client.subscribe("/camera/image")
        assert _wait(lambda: server.sink.subscribers(ch) == 1)
        data = b'{"data": "' + b"x" * 20_000 + b'"}'
        n = 1500
        took = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            server.sink.add_message(ch, i, data, i, i + 1)
            took[i] = time.perf_counter() - t0
            if i % 50 == 0:
                time.sleep(0.005)  # let the publisher thread run, as the loop's waits do
        assert _wait(lambda: server.sink.queued == 0)
        # the client now reads what reached it: far less than was published (the rest was dropped for it)
        while client.pump(1.0):
            pass
        client.close()
    finally:
        stats = server.close()
    assert took.max() < 0.02, took.max()
    assert stats.published + stats.dropped == n
    assert len(client.messages[sub]) < n / 2, len(client.messages[sub])


def test_the_shipped_foxglove_layout_is_current_and_uses_the_log_fields():
    from cdprctl.live.layout import layout_json
    from cdprctl.runlog.schemas import CONTROL_SCHEMA

    path = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
    assert path.read_text(encoding="utf-8") == layout_json(), "regenerate: python -m cdprctl.live.layout"
    doc = json.loads(path.read_text(encoding="utf-8"))
    panels = []

    def walk(node):
        if node.get("type") == "panel":
            panels.append(node)
        for item in node.get("items", []):
            walk(item["content"])

    walk(doc["content"])
    by_type = {p["panelType"]: p for p in panels}
    assert by_type["Image"]["config"]["imageMode"]["imageTopic"] == "/camera/image"
    assert "/camera/annotations" in by_type["Image"]["config"]["imageMode"]["annotations"]
    assert {"frame:platform", "frame:platform_estimate"} <= set(by_type["ThreeDee"]["config"]["transforms"])
    assert by_type["ServiceCall"]["config"]["serviceName"] == STOP_SERVICE
    fields = set()
    for p in panels:
        for series in p["config"].get("paths", []):
            topic, field = series["value"].split(".", 1)
            assert topic == "/cdpr/control"
            fields.add(field.split("[")[0])
    assert fields == {"error", "cable_velocity_cmd"} and fields <= set(CONTROL_SCHEMA["properties"])


@pytest.mark.slow
def test_hw_goto_live_without_out_serves_the_move_and_its_stop_service_stops_it(tmp_path):
    """``hw goto --live`` on the hil robot with no ``--out``: the move's log topics reach the viewer (through a
    temporary log that is gone afterwards) and the stop service ends the move as Ctrl-C does (exit 130)."""
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["adapters"]["hil"] = {"kind": "hil", "state_file": str(tmp_path / "state.json")}
    data.setdefault("motion", {})["goto_speed_m_s"] = 0.004  # a move of several seconds
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(data, sort_keys=False))
    cmd = [sys.executable, "-m", "cdprctl", "hw", "goto", "--robot", str(robot), "-a", "hil", "--pose", "goal"]
    proc = subprocess.Popen(
        [*cmd, "--json", "--live", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        line = ""
        while "live view on ws://" not in line:
            line = proc.stderr.readline()
            assert line, proc.communicate()
        client = FoxgloveClient(line.split(" on ", 1)[1].split()[0])
        client.wait_for(lambda: "/cdpr/motion" in client.channels, 30, "the move's channel")
        sub = client.subscribe("/cdpr/motion")
        client.wait_for(lambda: len(client.messages[sub]) >= 5, 30, "5 /cdpr/motion messages")
        assert client.call(STOP_SERVICE, {})["stopping"] is True
        stdout, stderr = proc.communicate(timeout=60)
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    summary = json.loads(stdout)
    assert summary["status"] == "aborted" and STOP_REASON in summary["stop_reason"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.yaml", "state.json"]  # no log left behind


def test_the_publisher_empties_the_queue_when_a_period_ends_not_only_on_its_interval():
    rec = _Recorder()
    sink = LiveSink(rec, interval_s=30.0, subscribed_only=False)  # the interval alone would wait 30 s
    ch = sink.add_channel("/x", "x", b"{}")
    time.sleep(0.05)  # the publisher is in its wait
    sink.add_message(ch, 1, b"a", 1, 1)
    time.sleep(0.05)
    assert rec.got == []  # queued, waiting for the period's end
    sink.period_end()
    assert _wait(lambda: rec.got == [(ch, 1, b"a")], timeout=2.0)
    sink.close()


def test_a_run_log_tells_a_periodic_sink_of_every_tick(tmp_path):
    from cdprctl.runlog import RunLog
    from cdprctl.runlog.topics import PeriodicSink

    class Counting:
        def __init__(self) -> None:
            self.ends = 0

        def add_channel(self, topic, schema_name, schema):
            return 0

        def add_message(self, channel_id, log_time, data, publish_time, sequence):
            pass

        def period_end(self):
            self.ends += 1

    sink, live = Counting(), LiveSink(lambda *_: None)
    assert isinstance(sink, PeriodicSink) and isinstance(live, PeriodicSink)
    live.close()
    with RunLog(tmp_path / "log.mcap", config_yaml="x: 1\n") as log:
        log.attach_sink(sink)
        for _ in range(3):
            log.tick()
    assert sink.ends == 3


# ---------------------------------------------------------------- the relay: both protocol names, a bounded end


def _stalled_viewer(server: LiveServer, ch: int, n: int = 400) -> FoxgloveClient:
    """A real client with a 4 KiB receive buffer, subscribed, that never reads while ``n`` large messages go out."""
    client = FoxgloveClient(server.url, recv_buffer=4096)
    client.subscribe("/camera/image")
    assert _wait(lambda: server.sink.subscribers(ch) == 1)
    data = b'{"data": "' + b"x" * 20_000 + b'"}'
    for i in range(n):
        server.sink.add_message(ch, i, data, i, i + 1)
        if i % 20 == 0:
            time.sleep(0.02)  # the publisher hands them to the SDK, which fills the viewer's buffers
    assert _wait(lambda: server.sink.queued == 0)
    time.sleep(0.5)
    return client


@pytest.mark.slow
def test_close_ends_within_two_seconds_with_a_viewer_that_stopped_reading():
    server = LiveServer("127.0.0.1:0", None, backlog=256)
    ch = server.sink.add_channel("/camera/image", "foxglove.CompressedImage", b'{"type": "object"}')
    server.start()
    client = _stalled_viewer(server, ch)
    try:
        t0 = time.monotonic()
        server.close()
        took = time.monotonic() - t0
    finally:
        client.close()
    assert took <= 2.0, took
    assert not server.serving


@pytest.mark.slow
def test_a_run_with_a_stalled_viewer_ends_and_its_process_exits(tmp_path):
    """`cdprctl run --live` in real time with a viewer that never reads: the run ends, the process exits."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "run"
    args = [sys.executable, "-m", "cdprctl", "run", "--realtime", "--live", f"127.0.0.1:{port}", "--out", str(out)]
    task = _long_task(tmp_path)
    data = yaml.safe_load(task.read_text())
    data["stop"]["timeout_s"] = 3.0
    task.write_text(yaml.safe_dump(data))
    proc = subprocess.Popen([*args, "--task", str(task)], stderr=subprocess.PIPE, text=True)
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", recv_buffer=4096, timeout=30)
        for topic in ("/cdpr/control", "/sim/truth", "/tf", "/cdpr/estimate"):
            client.subscribe(topic)  # and never read again
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
        client.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err  # a timeout's exit code: the run ended as runs do
    assert took < 3.0 + 10.0, took  # the 3 s run and its end, not a wait for the viewer
    assert json.loads((out / "metrics.json").read_text())["status"] == "timeout"
    assert "Traceback" not in err and "Error" not in err


def test_a_viewer_offering_only_the_protocols_first_name_is_served():
    server = LiveServer("127.0.0.1:0", None)
    try:
        ch = server.sink.add_channel("/cdpr/control", "cdprctl.Control", b'{"type": "object"}')
        server.start()
        client = FoxgloveClient(server.url, subprotocols=["foxglove.websocket.v1"])
        assert client.ws.subprotocol == "foxglove.websocket.v1"
        sub = client.subscribe("/cdpr/control")
        assert _wait(lambda: server.sink.subscribers(ch) == 1)
        server.sink.add_message(ch, 5, b'{"t": 1.5}', 5, 1)
        server.sink.period_end()
        client.wait_for(lambda: client.messages.get(sub), 10.0, "a message")
        assert client.messages[sub] == [(5, b'{"t": 1.5}')]
        client.close()
    finally:
        server.close()


def test_a_viewer_offering_neither_name_is_refused_and_reported_once(capsys):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    server = LiveServer("127.0.0.1:0", None)
    try:
        server.sink.add_channel("/cdpr/control", "cdprctl.Control", b'{"type": "object"}')
        server.start()
        for _ in range(10):  # a client retrying, as the Foxglove app does
            with pytest.raises(InvalidStatus) as exc:
                connect(server.url, subprotocols=["foxglove.other.v2"], open_timeout=5)
            assert exc.value.response.status_code == 400
            assert b"foxglove.sdk.v1 or foxglove.websocket.v1" in exc.value.response.body
        good = FoxgloveClient(server.url)  # the others are still served
        assert good.ws.subprotocol == "foxglove.sdk.v1"
        good.close()
    finally:
        server.close()
    err = capsys.readouterr().err.splitlines()
    refused = [line for line in err if "refused a viewer" in line]
    assert refused == [
        "cdprctl: live view: refused a viewer at 127.0.0.1: it offers the WebSocket subprotocols "
        "foxglove.other.v2, not foxglove.sdk.v1 or foxglove.websocket.v1 (reported once)"
    ]


@pytest.mark.slow
def test_close_is_bounded_even_when_the_sdks_stop_never_returns():
    server = LiveServer("127.0.0.1:0", None)
    server.sink.add_channel("/cdpr/control", "cdprctl.Control", b'{"type": "object"}')
    server.start()
    real, release = server._server, threading.Event()

    class Stuck:
        def stop(self) -> None:
            release.wait(30)  # the SDK waiting for a viewer that never answers

    server._server = Stuck()
    try:
        t0 = time.monotonic()
        server.close()
        took = time.monotonic() - t0
    finally:
        release.set()
        real.stop()
    assert 1.0 < took <= 2.2, took  # it waited for the stop, up to its bound, and no longer
