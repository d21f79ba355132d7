"""Power-loss safety: which writes are fsynced, and in which order (os.fsync and os.replace recorded)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from cdprctl.errors import StorageError
from cdprctl.runlog import RunLog, read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config


@pytest.fixture
def events(monkeypatch):
    """Every os.fsync (with the path and size of what it synced) and os.replace, in order."""
    seen: list[tuple] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}")
        seen.append(("fsync", target, os.fstat(fd).st_size if os.path.isfile(target) else None))
        real_fsync(fd)

    def replace(src, dst):
        seen.append(("replace", os.fspath(src), os.fspath(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return seen


def test_atomic_write_syncs_the_file_then_renames_then_syncs_the_folder(tmp_path, events):
    path = tmp_path / "metrics.json"
    experiment.atomic_write(path, "{}\n")
    assert path.read_text() == "{}\n"
    assert [e[0] for e in events] == ["fsync", "replace", "fsync"]
    (_, synced, size), (_, src, dst), (_, folder, _) = events
    assert synced == src and Path(src).parent == tmp_path and size == 3  # the temporary file, whole
    assert dst == str(path)
    assert folder == str(tmp_path)


def test_atomic_write_failure_leaves_nothing_and_syncs_no_folder(tmp_path, events, monkeypatch):
    def broken(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(StorageError, match=r"x\.json: cannot write: No space left on device"):
        experiment.atomic_write(tmp_path / "x.json", "{}")
    assert list(tmp_path.iterdir()) == []
    assert [e[0] for e in events] == ["fsync"]  # only the temporary file was synced


def _control(log, t):
    s = np.zeros(6)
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


def test_a_durable_log_syncs_each_flushed_chunk_after_writing_it(tmp_path, events):
    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml="x: 1\n", durable=True, flush_interval_s=None) as log:
        # creation: header, attachment and metadata synced, then the folder holding the new name
        assert [(e[0], e[1]) for e in events] == [("fsync", str(path)), ("fsync", str(tmp_path))]
        events.clear()
        for k in range(3):
            _control(log, 0.05 * k)
            log.flush()
            assert events[-1] == ("fsync", str(path), path.stat().st_size)  # the chunk is in what was synced
        assert len(events) == 3
        log.flush()  # nothing new: no second sync of the same bytes
        assert len(events) == 3
    assert events[-1] == ("fsync", str(path), path.stat().st_size)  # summary and footer too
    assert len(events) == 4
    assert len(read_messages(path)["/cdpr/control"]) == 3


def test_a_durable_log_syncs_a_chunk_closed_on_size(tmp_path, events):
    path = tmp_path / "log.mcap"
    with RunLog(path, config_yaml="", durable=True, chunk_size=4096, flush_interval_s=None) as log:
        events.clear()
        for k in range(200):
            _control(log, 0.05 * k)
        synced = [e for e in events if e[1] == str(path)]
        assert len(synced) >= 3
        assert all(e[2] == size for e, size in zip(synced, sorted(e[2] for e in synced)))  # growing file


def test_a_plain_log_never_syncs(tmp_path, events):
    with RunLog(tmp_path / "log.mcap", config_yaml="", flush_interval_s=None) as log:
        _control(log, 0.0)
        log.flush()
    assert events == []


def test_the_experiment_syncs_hardware_logs_only(tmp_path, events, monkeypatch):
    from types import SimpleNamespace

    assert experiment.log_is_durable(config.build()) is False
    assert experiment.log_is_durable(config.build(adapter="hil")) is False  # emulated drives
    assert experiment.log_is_durable(SimpleNamespace(adapter="canopen")) is True
    cfg = config.build()
    cfg.task.stop.timeout_s = 0.2
    experiment.run_experiment(cfg, tmp_path / "run")
    log = str(tmp_path / "run" / "log.mcap")
    assert not [e for e in events if e[1] == log]  # a simulated log: no fsync
    renamed = {Path(e[2]).name for e in events if e[0] == "replace"}
    assert renamed == {"config.yaml", "metrics.json"}


def test_a_hil_run_with_its_durable_log_syncs_it_on_the_writer_thread(tmp_path, monkeypatch):
    import threading

    cfg = config.build(adapter="hil")
    assert "durable_log" not in cfg.to_yaml()  # omitted at its default: config.yaml as before
    cfg = cfg.with_adapter_settings("hil", {"durable_log": True})
    assert experiment.log_is_durable(cfg) is True
    assert "durable_log: true" in cfg.to_yaml()
    cfg.task.stop.timeout_s = 1.0
    synced: list[tuple[str, str]] = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append((os.readlink(f"/proc/self/fd/{fd}"), threading.current_thread().name))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    out = experiment.run_experiment(cfg, tmp_path / "run")
    log = str(tmp_path / "run" / "log.mcap")
    threads = [name for path, name in synced if path == log]
    assert threads[0] == threading.current_thread().name  # the header, synced before the loop starts
    assert len(threads) >= 3 and set(threads[1:]) == {"cdprctl-log-writer"}  # every chunk: the writer's
    queue = out.metrics["log_queue"]
    assert queue["high_water"] >= 1 and queue["capacity_bytes"] == 16 << 20
