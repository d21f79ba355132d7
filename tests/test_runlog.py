"""Tests for cdprctl.runlog: real MCAP files read back with the mcap reader."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

import cdprctl
from cdprctl.errors import StorageError
from cdprctl.runlog import LOG_LEVELS, RunLog, read_config, read_messages

CONFIG = "robot:\n  name: cdpr-8\ntask:\n  gain: 0.5\n"
META = {"controller": "pbvs", "seed": "7"}


def _T(rotvec, p):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = p
    return T


# a generic rotation, one with trace < 0 (angle near pi) and the identity
T_A = _T([0.3, -0.2, 0.9], [0.1, -0.25, 1.5])
T_B = _T(np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5]) * 3.0, [1.0, 2.0, 3.0])
T_I = np.eye(4)

CTRL = dict(
    s=np.arange(6, dtype=float) * 0.1,
    s_star=np.zeros(6),
    error=np.arange(6, dtype=float) * 0.1,
    gain=0.75,
    camera_velocity_cmd=np.array([0.01, -0.02, 0.03, 0.001, -0.002, 0.003]),
    cable_velocity_cmd=np.linspace(-0.05, 0.05, 8),
    tag_center_px=np.array([321.5, 239.25]),
)
TRUTH = dict(
    camera_position_base=np.array([0.5, 0.6, 2.0]),
    tag_center_px=[320.0, 240.0],
    cable_lengths=np.linspace(1.0, 2.4, 8),
)


def _write_run(path, *, epoch_ns=0, steps=3):
    """A small run: `steps` iterations of every topic plus two log lines."""
    with RunLog(path, config_yaml=CONFIG, metadata=META, epoch_ns=epoch_ns) as log:
        log.log(0.0, "INFO", "start")
        for k in range(steps):
            t = 0.05 * k
            log.control(t, **CTRL)
            log.truth(t, bTp=T_A, **TRUTH)
            log.estimate(t, bTp=T_B)
            log.transforms(t, [("world", "base", T_I), ("base", "platform", T_A)])
        log.log(0.05 * steps, "WARNING", "timeout", name="runner")
    return path


def _quat_close_up_to_sign(q, R):
    ref = Rotation.from_matrix(R).as_quat()  # xyzw
    q = np.asarray(q)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(q, ref, atol=1e-12) or np.allclose(q, -ref, atol=1e-12)


def _pose_q(pose):
    o = pose["orientation"]
    return [o["x"], o["y"], o["z"], o["w"]]


@pytest.fixture
def run_file(tmp_path):
    return _write_run(tmp_path / "log.mcap")


def test_header_channels_schemas_and_encodings(run_file):
    expected = {
        "/cdpr/control": "cdprctl.Control",
        "/sim/truth": "cdprctl.Truth",
        "/cdpr/estimate": "cdprctl.Estimate",
        "/cdpr/winches": "cdprctl.Winches",
        "/camera/tag": "cdprctl.TagMeasurement",
        "/tf": "foxglove.FrameTransforms",
        "/log": "foxglove.Log",
    }
    with open(run_file, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
    assert header.profile == ""
    assert header.library == f"cdprctl {cdprctl.__version__}"
    assert summary is not None
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert set(by_topic) == set(expected)
    for topic, schema_name in expected.items():
        ch = by_topic[topic]
        assert ch.message_encoding == "json"
        schema = summary.schemas[ch.schema_id]
        assert schema.name == schema_name
        assert schema.encoding == "jsonschema"
        js = json.loads(schema.data)
        assert js["type"] == "object"
        assert js["title"] == schema_name


def test_custom_schemas_describe_contract_fields(run_file):
    with open(run_file, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    ctrl = schemas["cdprctl.Control"]["properties"]
    assert set(ctrl) == {
        "t", "s", "s_star", "error", "gain",
        "camera_velocity_cmd", "cable_velocity_cmd", "tag_center_px", "clipped", "holding",
    }  # fmt: skip
    assert ctrl["s"]["minItems"] == ctrl["s"]["maxItems"] == 6
    assert ctrl["tag_center_px"]["maxItems"] == 2
    assert "maxItems" not in ctrl["cable_velocity_cmd"]  # one per cable, m varies
    truth = schemas["cdprctl.Truth"]["properties"]
    assert set(truth) == {
        "t", "platform_pose", "camera_position_base", "tag_center_px", "cable_lengths"
    }  # fmt: skip
    assert set(truth["platform_pose"]["properties"]["orientation"]["required"]) == set("xyzw")
    assert set(schemas["cdprctl.Estimate"]["properties"]) == {"t", "platform_pose"}
    tf_item = schemas["foxglove.FrameTransforms"]["properties"]["transforms"]["items"]
    assert set(tf_item["required"]) == {
        "timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"
    }  # fmt: skip
    levels = schemas["foxglove.Log"]["properties"]["level"]["oneOf"]
    assert {lv["title"]: lv["const"] for lv in levels} == {"UNKNOWN": 0, **LOG_LEVELS}


def test_control_round_trip(run_file):
    msgs = read_messages(run_file)["/cdpr/control"]
    assert [m["t"] for m in msgs] == [0.0, 0.05, 0.1]
    m = msgs[1]
    assert set(m) == {"t", "clipped", "holding", *CTRL} and m["clipped"] is False and m["holding"] is False
    for key, value in CTRL.items():
        if isinstance(value, np.ndarray):
            assert isinstance(m[key], list)
            assert m[key] == value.tolist()  # exact: JSON round-trips float64
        else:
            assert m[key] == value
    assert len(m["cable_velocity_cmd"]) == 8


def test_truth_and_estimate_pose(run_file):
    msgs = read_messages(run_file)
    truth = msgs["/sim/truth"][2]
    assert truth["t"] == pytest.approx(0.1)
    assert truth["camera_position_base"] == [0.5, 0.6, 2.0]
    assert truth["tag_center_px"] == [320.0, 240.0]
    assert truth["cable_lengths"] == TRUTH["cable_lengths"].tolist()
    pos = truth["platform_pose"]["position"]
    assert [pos["x"], pos["y"], pos["z"]] == T_A[:3, 3].tolist()
    _quat_close_up_to_sign(_pose_q(truth["platform_pose"]), T_A[:3, :3])

    est = msgs["/cdpr/estimate"][0]
    assert set(est) == {"t", "platform_pose"}
    assert est["t"] == 0.0
    _quat_close_up_to_sign(_pose_q(est["platform_pose"]), T_B[:3, :3])
    p = est["platform_pose"]["position"]
    assert [p["x"], p["y"], p["z"]] == [1.0, 2.0, 3.0]


def test_transforms_foxglove_shape(run_file):
    msgs = read_messages(run_file)["/tf"]
    assert len(msgs) == 3
    tfs = msgs[1]["transforms"]
    assert [(x["parent_frame_id"], x["child_frame_id"]) for x in tfs] == [
        ("world", "base"),
        ("base", "platform"),
    ]
    assert tfs[0]["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    assert tfs[0]["translation"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    tr = tfs[1]["translation"]
    assert [tr["x"], tr["y"], tr["z"]] == T_A[:3, 3].tolist()
    r = tfs[1]["rotation"]
    _quat_close_up_to_sign([r["x"], r["y"], r["z"], r["w"]], T_A[:3, :3])
    for x in tfs:
        assert x["timestamp"] == {"sec": 0, "nsec": 50_000_000}


def test_log_levels_and_names(tmp_path):
    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml=CONFIG) as log:
        for i, level in enumerate(["DEBUG", "INFO", "WARNING", "ERROR", "FATAL", "info"]):
            log.log(float(i), level, f"m{i}")
        with pytest.raises(ValueError, match="log level"):
            log.log(9.0, "VERBOSE", "nope")
    msgs = read_messages(path)["/log"]
    assert [m["level"] for m in msgs] == [1, 2, 3, 4, 5, 2]
    assert [m["message"] for m in msgs] == [f"m{i}" for i in range(6)]
    m = msgs[3]
    assert m == {
        "timestamp": {"sec": 3, "nsec": 0},
        "level": 4,
        "message": "m3",
        "name": "cdprctl",
        "file": "",
        "line": 0,
    }


def test_timestamps_are_epoch_plus_t(tmp_path):
    epoch = 1_700_000_000_123_456_789
    path = _write_run(tmp_path / "log.mcap", epoch_ns=epoch)
    with open(path, "rb") as f:
        reader = make_reader(f)
        seen = {}
        for _s, ch, msg in reader.iter_messages():
            assert msg.publish_time == msg.log_time
            seen.setdefault(ch.topic, []).append((msg.log_time, orjson.loads(msg.data)))
    for topic in ("/cdpr/control", "/sim/truth", "/cdpr/estimate"):
        for log_time, body in seen[topic]:
            assert log_time == epoch + round(body["t"] * 1e9)
    assert [lt for lt, _ in seen["/cdpr/control"]] == [epoch, epoch + 50_000_000, epoch + 100_000_000]
    # Foxglove stamps carry the same absolute time as sec/nsec
    for log_time, body in seen["/tf"]:
        for x in body["transforms"]:
            assert x["timestamp"]["sec"] * 1_000_000_000 + x["timestamp"]["nsec"] == log_time
    last_log_time, last_log = seen["/log"][-1]
    assert last_log_time == epoch + 150_000_000
    assert last_log["timestamp"] == {"sec": 1_700_000_000, "nsec": 273_456_789}


def test_config_attachment_and_metadata(run_file):
    assert read_config(run_file) == CONFIG
    with open(run_file, "rb") as f:
        reader = make_reader(f)
        attachments = list(reader.iter_attachments())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(attachments) == 1
    a = attachments[0]
    assert a.name == "config.yaml"
    assert a.media_type == "application/yaml"
    assert bytes(a.data).decode() == CONFIG
    assert metadata == {"cdprctl.config": {"config.yaml": CONFIG}, "cdprctl.run": META}


def test_no_run_metadata_when_not_given(tmp_path):
    path = tmp_path / "log.mcap"
    RunLog(path, config_yaml=CONFIG).close()
    with open(path, "rb") as f:
        names = [m.name for m in make_reader(f).iter_metadata()]
    assert names == ["cdprctl.config"]
    assert read_messages(path) == {
        t: [] for t in ["/cdpr/control", "/sim/truth", "/cdpr/estimate", "/cdpr/winches", "/camera/tag", "/tf", "/log"]
    }


def test_summary_message_counts(run_file):
    with open(run_file, "rb") as f:
        summary = make_reader(f).get_summary()
    stats = summary.statistics
    counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    assert counts == {
        "/cdpr/control": 3,
        "/sim/truth": 3,
        "/cdpr/estimate": 3,
        "/tf": 3,
        "/log": 2,
        "/cdpr/winches": 0,
        "/camera/tag": 0,
    }
    assert stats.message_count == 14
    assert stats.attachment_count == 1
    assert stats.metadata_count == 2
    assert stats.message_start_time == 0
    assert stats.message_end_time == 150_000_000


def test_read_messages_in_log_time_order(tmp_path):
    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml=CONFIG) as log:
        log.log(0.2, "INFO", "late")
        log.log(0.1, "INFO", "early")
    assert [m["message"] for m in read_messages(path)["/log"]] == ["early", "late"]


def test_close_is_idempotent_and_blocks_writes(tmp_path):
    path = tmp_path / "log.mcap"
    log = RunLog(path, config_yaml=CONFIG)
    log.estimate(0.0, bTp=T_A)
    assert not log.closed
    log.close()
    size = path.stat().st_size
    log.close()
    assert log.closed
    assert path.stat().st_size == size
    with pytest.raises(ValueError, match="closed"):
        log.estimate(0.05, bTp=T_A)
    assert len(read_messages(path)["/cdpr/estimate"]) == 1


def test_context_manager_finishes_file_on_exception(tmp_path):
    path = tmp_path / "log.mcap"
    with pytest.raises(RuntimeError):
        with RunLog(path, config_yaml=CONFIG) as log:
            log.log(0.0, "INFO", "start")
            raise RuntimeError("boom")
    assert log.closed
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 1


def test_add_channel_and_write(tmp_path):
    path = tmp_path / "log.mcap"
    schema = {
        "title": "cdprctl.CanFrame",
        "type": "object",
        "properties": {"t": {"type": "number"}, "id": {"type": "integer"},
                       "data": {"type": "string"}, "dir": {"enum": ["tx", "rx"]}},
    }  # fmt: skip
    with RunLog(path, config_yaml=CONFIG) as log:
        log.add_channel("/can/frames", "cdprctl.CanFrame", schema)
        assert "/can/frames" in log.topics
        with pytest.raises(ValueError, match="already registered"):
            log.add_channel("/can/frames", "cdprctl.CanFrame", schema)
        log.write("/can/frames", 0.25, {"t": 0.25, "id": 0x141, "data": "a1b2", "dir": "tx"})
        # numpy, including a non-contiguous view, and numpy scalars
        col = np.arange(9.0).reshape(3, 3)[:, 1]
        log.write("/can/frames", 0.3, {"t": 0.3, "v": col, "n": np.int64(3)})
        with pytest.raises(KeyError, match="not registered"):
            log.write("/nope", 0.0, {})
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, schema.name, msg.log_time) for schema, ch, msg in reader.iter_messages()]
    assert msgs == [("/can/frames", "cdprctl.CanFrame", 250_000_000),
                    ("/can/frames", "cdprctl.CanFrame", 300_000_000)]  # fmt: skip
    can = [s for s in summary.schemas.values() if s.name == "cdprctl.CanFrame"][0]
    assert json.loads(can.data) == schema
    frames = read_messages(path)["/can/frames"]
    assert frames[0] == {"t": 0.25, "id": 321, "data": "a1b2", "dir": "tx"}
    assert frames[1] == {"t": 0.3, "v": [1.0, 4.0, 7.0], "n": 3}


def test_identical_runs_give_identical_files(tmp_path):
    a = _write_run(tmp_path / "a.mcap")
    b = _write_run(tmp_path / "b.mcap")
    assert a.read_bytes() == b.read_bytes()


def test_missing_directory_is_a_storage_error_naming_the_log(tmp_path):
    path = tmp_path / "no" / "such" / "dir" / "log.mcap"
    with pytest.raises(StorageError, match="cannot write: No such file or directory") as info:
        RunLog(path, config_yaml=CONFIG)
    assert str(info.value).startswith(f"{path}: ")
    assert not path.parent.exists()


def test_read_config_without_attachment(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(ValueError, match="config.yaml"):
        read_config(path)


def test_message_indexes_point_at_their_messages(tmp_path):
    """Every MessageIndex entry, read with mcap's stream reader, points at a message of its channel
    and log time inside the chunk before it; each chunk's indexes list all of its messages."""
    import struct

    import zstandard
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml=CONFIG, chunk_size=4096, flush_interval_s=None) as log:
        for k in range(200):
            log.control(0.05 * k, **CTRL)
            log.estimate(0.05 * k, bTp=T_B)
    chunks, checked = 0, 0
    with open(path, "rb") as f:
        chunk_data, chunk_messages, indexed = None, 0, 0
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                if chunk_data is not None:
                    assert indexed == chunk_messages
                chunks += 1
                chunk_data = zstandard.ZstdDecompressor().decompress(
                    record.data, max_output_size=record.uncompressed_size
                )
                chunk_messages, indexed, pos = 0, 0, 0
                while pos < len(chunk_data):
                    opcode, length = struct.unpack_from("<BQ", chunk_data, pos)
                    chunk_messages += opcode == 0x05
                    pos += 9 + length
            elif isinstance(record, MessageIndex):
                times = [t for t, _ in record.records]
                assert times == sorted(times)
                for log_time, offset in record.records:
                    opcode, _, channel_id, _, t = struct.unpack_from("<BQHIQ", chunk_data, offset)
                    assert (opcode, channel_id, t) == (0x05, record.channel_id, log_time)
                    checked += 1
                indexed += len(record.records)
        assert indexed == chunk_messages
    assert chunks > 5 and checked == 400


def test_a_chunk_closed_on_size_is_on_disk(tmp_path):
    """When a chunk fills up it is written and the file flushed: a process killed then loses nothing before it."""
    import os

    from cdprctl.runlog.writer import McapWriter

    path = tmp_path / "x.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f, chunk_size=2048)
        w.start(profile="", library="test")
        ch = w.register_channel("/a", "json", w.register_schema("a", "jsonschema", b"{}"))
        closed = 0
        for i in range(400):
            before = len(w._chunk_indexes)
            w.add_message(ch, i, orjson.dumps({"i": i, "pad": "x" * 40}), i)
            if len(w._chunk_indexes) != before:
                closed += 1
                assert os.path.getsize(path) == f.tell()
        w.finish()
    assert closed > 5


class _FakeSink:
    """A second sink that records what the topics hand it (a live view would send it on)."""

    def __init__(self):
        self.channels: dict[int, tuple[str, str, bytes]] = {}
        self.messages: list[tuple[str, int, int, dict]] = []

    def add_channel(self, topic, schema_name, schema):
        cid = 100 + len(self.channels)
        self.channels[cid] = (topic, schema_name, schema)
        return cid

    def add_message(self, channel_id, log_time, data, publish_time, sequence):
        assert publish_time == log_time
        self.messages.append((self.channels[channel_id][0], sequence, log_time, orjson.loads(data)))


def test_a_second_sink_gets_every_channel_and_the_same_messages(tmp_path):
    path = tmp_path / "log.mcap"
    sink = _FakeSink()
    with RunLog(path, config_yaml=CONFIG, epoch_ns=7) as log:
        log.log(0.0, "INFO", "before the sink")
        log.attach_sink(sink)
        can = log.add_channel("/can/frames", "cdprctl.CanFrame", {"type": "object"})
        log.control(0.05, **CTRL)
        log.estimate(0.05, bTp=T_B)
        can.publish(0.06, {"t": 0.06, "id": 1})
        log.log(0.1, "INFO", "after")
    topics = [c[0] for c in sink.channels.values()]
    assert topics == [
        "/cdpr/control",
        "/sim/truth",
        "/cdpr/estimate",
        "/cdpr/winches",
        "/camera/tag",
        "/tf",
        "/log",
        "/can/frames",
    ]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id] for c in summary.channels}
    for topic, name, schema in sink.channels.values():
        assert schemas[topic].name == name and schemas[topic].data == schema
    from_file = read_messages(path)
    assert [m[0] for m in sink.messages] == ["/cdpr/control", "/cdpr/estimate", "/can/frames", "/log"]
    assert sink.messages[0][3] == from_file["/cdpr/control"][0]
    assert sink.messages[2][3] == from_file["/can/frames"][0]
    assert sink.messages[3][3]["message"] == "after" and len(from_file["/log"]) == 2
    assert sink.messages[1][2] == 7 + 50_000_000


def test_topic_objects_are_the_publishing_path(tmp_path):
    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml=CONFIG) as log:
        assert log.topic("/cdpr/control") is log.control
        with pytest.raises(KeyError, match="not registered"):
            log.topic("/nope")
        log.topic("/log").publish(
            0.5, {"timestamp": {"sec": 0, "nsec": 0}, "level": 2, "message": "raw", "name": "x", "file": "", "line": 0}
        )
    assert read_messages(path)["/log"][0]["message"] == "raw"
    with pytest.raises(ValueError, match="closed"):
        log.add_channel("/late", "x", {})
    with pytest.raises(ValueError, match="closed"):
        log.attach_sink(_FakeSink())


def test_sequences_count_up_per_channel(run_file):
    """Each channel numbers its messages 1, 2, 3… (0 means "not set" in MCAP), read back by mcap's reader."""
    seqs: dict[str, list[int]] = {}
    with open(run_file, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            seqs.setdefault(ch.topic, []).append(msg.sequence)
    assert seqs == {
        "/log": [1, 2],
        "/cdpr/control": [1, 2, 3],
        "/sim/truth": [1, 2, 3],
        "/cdpr/estimate": [1, 2, 3],
        "/tf": [1, 2, 3],
    }


def test_a_second_sink_sees_the_same_sequence_numbers(tmp_path):
    sink = _FakeSink()
    with RunLog(tmp_path / "log.mcap", config_yaml=CONFIG) as log:
        log.attach_sink(sink)
        for k in range(3):
            log.estimate(0.05 * k, bTp=T_A)
        log.log(0.2, "INFO", "x")
    assert [(m[0], m[1]) for m in sink.messages] == [
        ("/cdpr/estimate", 1),
        ("/cdpr/estimate", 2),
        ("/cdpr/estimate", 3),
        ("/log", 1),
    ]


def test_recover_keeps_the_sequence_numbers(tmp_path):
    from cdprctl.runlog.recover import recover

    src = _write_run(tmp_path / "log.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:-200])  # summary and footer lost
    recover(cut, tmp_path / "r.mcap")
    with open(tmp_path / "r.mcap", "rb") as f:
        got = [(ch.topic, m.sequence) for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    with open(src, "rb") as f:
        want = [(ch.topic, m.sequence) for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == want and {s for _t, s in got} == {1, 2, 3}


def test_every_tick_hooks_run_at_each_tick_before_the_flush(tmp_path):
    path = tmp_path / "log.mcap"
    calls: list[int] = []
    with RunLog(path, config_yaml=CONFIG, flush_interval_s=None) as log:
        log.every_tick(lambda: calls.append(1))
        log.every_tick(lambda: log.log(0.1, "INFO", "written by the hook"))
        log.tick()
        log.tick()
    assert calls == [1, 1]
    assert [m["message"] for m in read_messages(path)["/log"]] == ["written by the hook"] * 2
