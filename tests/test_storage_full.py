"""Storage that refuses writes (a full disk, a quota, a file size limit): one line naming the file, nothing
inconsistent, and a clean resume.

The refusal is real: the commands run as subprocesses under ``RLIMIT_FSIZE``
(with SIGXFSZ ignored), so a write past the limit fails in the kernel with
``EFBIG`` and no file name, as ``ENOSPC`` does on a full disk.
"""

from __future__ import annotations

import csv
import json
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "cdprctl"]


def _limit(max_bytes: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    return apply


def _cli(args: list[str], max_bytes: int | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=None if max_bytes is None else _limit(max_bytes),
    )


def test_a_run_whose_log_cannot_be_written_names_the_log_and_is_not_done(tmp_path):
    out = tmp_path / "run"
    p = _cli(["run", "--out", str(out)], max_bytes=30_000)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert lines == [f"cdprctl: error: {out / 'log.mcap'}: cannot write: File too large"]
    assert not (out / "metrics.json").exists()  # not a finished run
    again = _cli(["run", "--out", str(out), "--force", "--json"])
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["status"] == "converged"


@pytest.mark.slow
def test_a_sweep_on_full_storage_records_each_failed_run_and_resumes_cleanly(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--controller", "classic", "--perturbation", "none", "--seeds", "0-1", "--out", str(out)]
    p = _cli([*args, "--jobs", "1"], max_bytes=30_000)
    assert p.returncode == 1
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr
    with (out / "summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["failed", "failed"]
    for r in rows:
        assert f"{out / r['run']}/log.mcap: cannot write: File too large" in r["error"]
        assert not (out / r["run"] / "metrics.json").exists()
    resumed = _cli(args)
    assert resumed.returncode == 0, resumed.stderr
    assert "2 run now, 0 already done" in resumed.stdout
    with (out / "summary.csv").open() as f:
        assert [r["status"] for r in csv.DictReader(f)] == ["converged", "converged"]


def test_an_atomic_write_that_cannot_finish_names_the_file_and_keeps_the_old_content(tmp_path):
    target = tmp_path / "metrics.json"
    target.write_text("old")
    code = (
        "import sys; from pathlib import Path; from cdprctl.runner.experiment import atomic_write\n"
        "from cdprctl.errors import StorageError\n"
        "try:\n"
        f"    atomic_write(Path({str(target)!r}), 'x' * 100_000)\n"
        "except StorageError as exc:\n"
        "    print(exc); sys.exit(3)\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, preexec_fn=_limit(10_000)
    )
    assert p.returncode == 3, p.stderr
    assert p.stdout.strip() == f"{target}: cannot write: File too large"
    assert target.read_text() == "old"
    assert sorted(Path(tmp_path).iterdir()) == [target]  # no temporary file left behind


@pytest.mark.slow
def test_a_hil_run_whose_log_writer_thread_fails_stops_safely_and_names_the_log(tmp_path):
    """A paced run writes its log on the writer thread: its failure ends the run as the loop's own would."""
    out = tmp_path / "run"
    p = _cli(["run", "--adapter", "hil", "--out", str(out)], max_bytes=30_000)
    assert p.returncode == 1
    assert p.stderr.strip().splitlines() == [f"cdprctl: error: {out / 'log.mcap'}: cannot write: File too large"]
    assert not (out / "metrics.json").exists()
