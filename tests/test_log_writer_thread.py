"""The log's writer thread: same bytes as writing inline, lossless back-pressure, the disk's waits off the
caller's thread, and a failure on the writer raised on the caller's."""

from __future__ import annotations

import os
import re
import threading

import numpy as np
import pytest

from cdprctl.errors import StorageError
from cdprctl.runlog import RunLog, read_messages
from cdprctl.runlog.writer_thread import WriterThread


def _control(log: RunLog, t: float) -> None:
    s = np.full(6, t)
    log.control(
        t,
        s=s,
        s_star=s,
        error=s,
        gain=0.5,
        camera_velocity_cmd=s,
        cable_velocity_cmd=np.zeros(8),
        tag_center_px=[1.0, 2.0],
    )


def _session(log: RunLog) -> None:
    """A run's calls: messages, ticks, a channel added mid-run, explicit flushes, chunks closed on size."""
    frames = None
    for k in range(400):
        t = 0.05 * k
        _control(log, t)
        log.estimate(t, bTp=np.eye(4))
        if k == 30:
            frames = log.add_channel("/can/frames", "cdprctl.CanFrames", {"type": "object"})
        if frames is not None:
            frames.publish(t, {"t": t, "frames": [{"id": 0x80, "data": "00" * (k % 8)}] * 20})
        if k % 97 == 0:
            log.log.publish(t, {"level": 2, "message": f"step {k}"})
            log.flush()
        log.tick()


def test_the_writer_thread_writes_the_same_bytes_as_writing_inline(tmp_path):
    inline, threaded = tmp_path / "inline.mcap", tmp_path / "threaded.mcap"
    for path, thread in ((inline, False), (threaded, True)):
        with RunLog(path, config_yaml="x: 1\n", chunk_size=8192, flush_interval_s=None, writer_thread=thread) as log:
            _session(log)
    assert inline.read_bytes() == threaded.read_bytes()
    msgs = read_messages(threaded)
    assert len(msgs["/cdpr/control"]) == 400 and len(msgs["/can/frames"]) == 370


def test_a_full_queue_makes_the_caller_wait_and_loses_nothing(tmp_path, monkeypatch):
    release = threading.Event()
    real_fsync = os.fsync

    def slow_fsync(fd):  # a disk that takes its time: the writer waits here until released
        release.wait(10)
        real_fsync(fd)

    path = tmp_path / "log.mcap"
    log = RunLog(path, config_yaml="", durable=True, flush_interval_s=None, writer_thread=True)
    monkeypatch.setattr(os, "fsync", slow_fsync)
    thread = log._thread
    assert thread is not None
    thread._max_bytes = 4096  # a small queue, so that the writer's wait fills it
    threading.Timer(0.3, release.set).start()
    for k in range(200):
        _control(log, 0.05 * k)
        if k % 10 == 0:
            log.flush()
        log.tick()
    log.close()
    stats = log.queue_stats
    assert stats is not None
    assert stats.blocked_times >= 1 and stats.blocked_ms > 0
    assert 0 < stats.high_water_bytes <= 4096 + 2000  # the bound, plus at most the one batch let past it
    assert [m["t"] for m in read_messages(path)["/cdpr/control"]] == [0.05 * k for k in range(200)]


def test_a_slow_fsync_does_not_hold_the_caller(tmp_path, monkeypatch):
    entered, release = threading.Event(), threading.Event()
    real_fsync = os.fsync

    def held_fsync(fd):
        entered.set()
        release.wait(10)
        real_fsync(fd)

    path = tmp_path / "log.mcap"
    log = RunLog(path, config_yaml="", durable=True, flush_interval_s=None, writer_thread=True)
    monkeypatch.setattr(os, "fsync", held_fsync)
    try:
        _control(log, 0.0)
        log.flush()
        assert entered.wait(10)  # the writer is inside fsync…
        for k in range(1, 50):  # …and the caller goes on logging, ticking and flushing
            _control(log, 0.05 * k)
            log.tick()
        log.flush()
        assert not release.is_set()
    finally:
        release.set()
        log.close()
    assert len(read_messages(path)["/cdpr/control"]) == 50


def test_a_failure_on_the_writer_is_raised_on_the_callers_thread_naming_the_file(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(28, "No space left on device")

    path = tmp_path / "log.mcap"
    log = RunLog(path, config_yaml="", durable=True, flush_interval_s=None, writer_thread=True)
    monkeypatch.setattr(os, "fsync", full)
    _control(log, 0.0)
    log.flush()
    with pytest.raises(StorageError, match="^" + re.escape(f"{path}: cannot write: No space left on device") + "$"):
        for k in range(1, 1000):  # raised by the first call after the writer failed
            _control(log, 0.05 * k)
            log.tick()
            log._thread._thread.join(0.01)
    with pytest.raises(StorageError, match="No space left on device"):
        log.close()
    assert log.closed


def test_drain_waits_for_the_writer(tmp_path):
    from cdprctl.runlog.recover import recover

    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml="", flush_interval_s=None, writer_thread=True) as log:
        _control(log, 0.0)
        log.flush()
        log.drain()  # the flushed chunk is in the file, before the summary is
        recover(path, tmp_path / "now.mcap")
        assert len(read_messages(tmp_path / "now.mcap")["/cdpr/control"]) == 1


def test_channel_ids_given_by_the_caller_are_the_writers():
    import io

    from cdprctl.runlog.writer import McapWriter

    class Stream(io.BytesIO):
        def fileno(self) -> int:
            raise OSError("no descriptor")

    w = McapWriter(Stream())
    w.start()
    w.add_channel("/a", "a", b"{}")
    t = WriterThread(w)
    assert [t.add_channel(n, n, b"{}") for n in ("/b", "/c")] == [2, 3]
    t.close()
    assert w.channel_count == 3
