"""A real `cdprctl workspace map --kind convergence` process sent SIGTERM, or Ctrl-C to its process group."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import alive as _alive
from conftest import child_pids as _children

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the worker processes"),
]

# 7 × 7 × 7 positions at fig5b's one orientation × 32 runs: 6 blocks of 64 poses (2048 runs, a second or two
# each here), the first progress line after the first block
GRID = "-0.3:0.3:7,-0.3:0.3:7,0.2:0.8:7"


def _start(tmp_path: Path, jobs: int) -> tuple[subprocess.Popen[str], Path]:
    """The map, read until its first progress line (a tenth of the poses done: blocks are running)."""
    out = tmp_path / "maps" / "m"
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    env["OPENBLAS_NUM_THREADS"] = "1"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdprctl", "workspace", "map", "--kind", "convergence", "--bounds", "fig5b",
         "--grid", GRID, "--samples", "16", "--jobs", str(jobs), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,  # its own process group: a Ctrl-C to it reaches the workers, not pytest
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    assert proc.stderr is not None
    line = proc.stderr.readline()
    if "%" not in line:
        proc.kill()
        pytest.fail(f"the map did not start: {line!r} {proc.communicate()}")
    return proc, out


def _stopped(proc: subprocess.Popen[str], out: Path, t_signal: float) -> tuple[str, float]:
    try:
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    elapsed = time.monotonic() - t_signal
    assert proc.returncode == 130, rest
    assert "100 %" not in rest  # stopped, not run to the end
    assert "Traceback" not in rest and "interrupted" in rest and "nothing written" in rest, rest
    # nothing half-written: neither the map nor its staging folder, nor the parent folder it created
    assert not (out.parent).exists(), list(out.parent.iterdir())
    return rest, elapsed


def test_sigterm_stops_a_serial_map_within_a_block(tmp_path):
    proc, out = _start(tmp_path, jobs=1)
    t = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rest, elapsed = _stopped(proc, out, t)
    assert "by SIGTERM" in rest
    assert elapsed < 30.0  # within a block (on a loaded machine), not the rest of the map


def test_ctrl_c_to_the_process_group_stops_a_map_on_two_workers(tmp_path):
    proc, out = _start(tmp_path, jobs=2)
    workers = _children(proc.pid)
    assert workers
    t = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the workers get it too (and ignore it)
    rest, elapsed = _stopped(proc, out, t)
    assert "by SIGINT" in rest
    assert elapsed < 30.0
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.05)
    assert not [p for p in workers if _alive(p)]
