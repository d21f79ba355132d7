"""A real `cdprctl sweep` process and its workers, sent SIGTERM, SIGHUP and SIGKILL."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import alive as _alive
from conftest import child_pids as _children
from test_signals import _long_task as _slow_task  # the paper's task with a 100 s plan

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the worker processes"),
]


def _in_a_run(pid: int, out: Path) -> bool:
    """The process has a run's log.mcap under ``out`` open."""
    try:
        fds = list((Path("/proc") / str(pid) / "fd").iterdir())
    except OSError:
        return False
    for fd in fds:
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith(str(out)) and target.endswith("/log.mcap"):
            return True
    return False


def _resume(pids: list[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


def _start(tmp_path: Path, seeds: str = "0-1") -> tuple[subprocess.Popen, Path, list[int]]:
    """A two-worker sweep of slow tracking runs, its workers each stopped (SIGSTOP) as soon as it has a
    run's log open: whatever the machine's speed, both runs are early in their 2000 periods when the test
    acts (then ``_resume``), not a sleep's guess away from their end."""
    out = tmp_path / "s"
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cdprctl",
            "sweep",
            "-q",
            "--out",
            str(out),
            "--controller",
            "tracking",
            "-p",
            "none",
            "--seeds",
            seeds,
            "--jobs",
            "2",
            "--task",
            str(_slow_task(tmp_path)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 60
    stopped: list[int] = []
    while len(stopped) < 2:
        for pid in _children(proc.pid):
            if pid not in stopped and _in_a_run(pid, out):
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)
        if proc.poll() is not None or time.monotonic() > deadline:
            _resume(stopped)
            proc.kill()
            pytest.fail(f"sweep did not start: {proc.communicate()}")
        time.sleep(0.005)
    return proc, out, stopped


def _rows(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="") as f:
        return {r["run"]: r for r in csv.DictReader(f)}


def _wait_gone(pids: list[int], timeout: float = 15.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


def test_sigterm_to_one_worker_fails_that_run_only(tmp_path):
    proc, out, workers = _start(tmp_path, seeds="0-2")
    try:
        os.kill(workers[0], signal.SIGTERM)
        _resume(workers)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, (stdout, stderr)  # a failed run: not 130, the sweep was not cancelled
    assert "Traceback" not in stderr
    rows = _rows(out / "summary.csv")
    failed = [r for r in rows.values() if r["status"] == "failed"]
    assert len(failed) == 1 and "killed by SIGTERM" in failed[0]["error"], rows
    assert {r["status"] for r in rows.values() if r["status"] != "failed"} <= {"converged", "timeout", "aborted"}
    assert len(rows) == 3


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_or_sighup_to_the_sweep_is_ctrl_c(tmp_path, sig):
    proc, out, workers = _start(tmp_path)
    try:
        proc.send_signal(sig)
        _resume(workers)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr and "interrupted" in stderr
    rows = _rows(out / "summary.csv")
    assert [r["status"] for r in rows.values()] == ["pending", "pending"]
    assert _wait_gone(workers) == []
    # the runs cut short stopped safely, and a resume runs them again
    again = subprocess.run(
        [
            sys.executable,
            "-m",
            "cdprctl",
            "sweep",
            "-q",
            "--out",
            str(out),
            "--controller",
            "tracking",
            "-p",
            "none",
            "--seeds",
            "0-1",
            "--jobs",
            "2",
            "--task",
            str(tmp_path / "slow.yaml"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode == 0, again.stderr
    assert "2 run now, 0 already done" in again.stdout


def test_workers_die_with_a_killed_sweep(tmp_path):
    proc, out, workers = _start(tmp_path)
    proc.kill()
    proc.communicate(timeout=30)
    _resume(workers)
    assert _wait_gone(workers) == []
