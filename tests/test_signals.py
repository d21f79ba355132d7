"""A real `cdprctl run --realtime` process, ended by SIGINT, SIGTERM and SIGKILL."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from cdprctl.runlog import read_messages
from cdprctl.settings.profiles import shipped_dir

pytestmark = pytest.mark.slow  # real processes paced on the wall clock


def _summary_or_none(path: Path):
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - a truncated file may fail in several ways
        return None


def _long_task(tmp_path: Path) -> Path:
    data = yaml.safe_load((shipped_dir("task") / "paper.yaml").read_text())
    data["stop"]["timeout_s"] = 120.0
    data["tracking"]["t_full_s"] = 100.0
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _start(tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdprctl", "run", "--realtime", "--task", str(_long_task(tmp_path)), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # pytest started in the background (nohup, `&`) ignores SIGINT, and the child would inherit that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    log = out / "log.mcap"
    deadline = time.monotonic() + 30
    while not (log.exists() and log.stat().st_size > 2000):  # the first chunk of messages is on disk
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"run did not start: {proc.communicate()}")
        time.sleep(0.05)
    time.sleep(1.5)
    return proc, out


@pytest.mark.parametrize("sig,name", [(signal.SIGINT, "SIGINT"), (signal.SIGTERM, "SIGTERM")])
def test_signal_ends_in_a_safe_stop_with_a_finished_log(tmp_path, sig, name):
    proc, out = _start(tmp_path)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "aborted"
    assert name in m["stop_reason"]
    with open(out / "log.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0  # finished: summary and footer
    logs = read_messages(out / "log.mcap")["/log"]
    assert logs[-1]["message"].startswith("stop: aborted") and name in logs[-1]["message"]
    assert m["iterations"] >= 20


def test_after_sigkill_recover_returns_the_log_up_to_a_second_before(tmp_path):
    proc, out = _start(tmp_path)
    time.sleep(1.0)
    killed_ns = time.time_ns()
    proc.kill()
    proc.communicate(timeout=30)
    log = out / "log.mcap"
    assert _summary_or_none(log) is None  # no footer: not readable as a finished file
    res = subprocess.run(
        [sys.executable, "-m", "cdprctl", "recover", str(log), "--out", str(tmp_path / "r.mcap")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert "truncated" in res.stdout
    with open(tmp_path / "r.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        times = [msg.log_time for _, _, msg in reader.iter_messages(topics=["/cdpr/control"])]
    assert summary is not None
    # realtime runs log wall-clock times: everything up to a second before the kill is there
    assert max(times) >= killed_ns - 1_000_000_000
    assert times == sorted(times) and len(times) >= 40
    msgs = read_messages(tmp_path / "r.mcap")
    assert msgs["/log"][0]["message"].startswith("start:")
