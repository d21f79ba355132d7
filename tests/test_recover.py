"""``cdprctl recover``: what it refuses to replace, and unwritable outputs (one line, exit 2, nothing left)."""

from __future__ import annotations

import os
import stat

import pytest

from cdprctl.runlog import RunLog, read_messages


@pytest.fixture
def cut_log(tmp_path):
    """A run log without its summary and footer, as a killed run leaves it."""
    src = tmp_path / "log.mcap"
    with RunLog(src, config_yaml="x: 1\n") as log:
        for k in range(5):
            log.log(0.1 * k, "INFO", f"m{k}")
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(src.read_bytes()[:-150])
    return cut


@pytest.fixture
def _recover(cli):
    """``_recover(*args)`` → (exit code, what it printed on stderr, or on stdout when it succeeded)."""

    def run(*args):
        code, out, err = cli("recover", *args)
        return code, err if code else out

    return run


def _one_line_exit_2(code, output, *needles, exit_code=2):
    assert code == exit_code, output
    lines = output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in output, output
    for n in needles:
        assert n in lines[0], lines[0]


def test_recovers_into_a_new_file(_recover, cut_log, tmp_path):
    code, out = _recover(cut_log, "--out", tmp_path / "r.mcap")
    assert code == 0, out
    assert len(read_messages(tmp_path / "r.mcap")["/log"]) == 5
    assert oct(os.stat(tmp_path / "r.mcap").st_mode & 0o777) == oct(0o666 & ~_umask())
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".cdprctl-written",
        "killed.mcap",
        "log.mcap",
        "r.mcap",
    ]  # and the manifest of what cdprctl wrote


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


def test_an_existing_log_is_refused_without_force_and_replaced_with_it_only_when_cdprctl_wrote_it(
    _recover, cut_log, tmp_path
):
    other = tmp_path / "log.mcap"  # a log no cdprctl command recorded writing there
    before = other.read_bytes()
    _one_line_exit_2(*_recover(cut_log, "--out", other), str(other), "--out", "--force")
    _one_line_exit_2(*_recover(cut_log, "--out", other, "--force"), str(other), "not written by cdprctl")
    assert other.read_bytes() == before
    mine = tmp_path / "mine.mcap"
    assert _recover(cut_log, "--out", mine)[0] == 0
    mine.write_bytes(mine.read_bytes()[:-1])  # edited since: no longer what cdprctl wrote
    _one_line_exit_2(*_recover(cut_log, "--out", mine, "--force"), str(mine), "not written by cdprctl")
    mine.unlink()
    assert _recover(cut_log, "--out", mine)[0] == 0
    first = mine.read_bytes()
    code, out = _recover(cut_log, "--out", mine, "--force")
    assert code == 0, out
    assert mine.read_bytes() == first and len(read_messages(mine)["/log"]) == 5


def test_the_default_output_is_refused_too_when_it_exists(_recover, cut_log, tmp_path):
    default = tmp_path / "killed.recovered.mcap"
    default.write_bytes(b"mine")
    _one_line_exit_2(*_recover(cut_log), str(default), "--force")
    assert default.read_bytes() == b"mine"


@pytest.mark.parametrize("force", [False, True])
def test_a_symlink_to_dev_null_is_never_replaced(_recover, cut_log, tmp_path, force):
    link = tmp_path / "null.mcap"
    link.symlink_to(os.devnull)  # the link is what recover sees; /dev/null itself is never opened for writing
    args = [cut_log, "--out", link] + (["--force"] if force else [])
    _one_line_exit_2(*_recover(*args), str(link), "symbolic link")
    assert link.is_symlink() and os.readlink(link) == os.devnull
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)


@pytest.mark.parametrize("force", [False, True])
def test_a_fifo_and_a_folder_are_never_replaced(_recover, cut_log, tmp_path, force):
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.mcap"
    folder.mkdir()
    (folder / "keep").write_text("x")
    extra = ["--force"] if force else []
    _one_line_exit_2(*_recover(cut_log, "--out", fifo, *extra), str(fifo), "a FIFO, not a regular file")
    _one_line_exit_2(*_recover(cut_log, "--out", folder, *extra), str(folder), "folder")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert (folder / "keep").read_text() == "x"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_one_line_and_leaves_nothing(_recover, cut_log, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _one_line_exit_2(*_recover(cut_log, "--out", ro / "r.mcap"), str(ro / "r.mcap"), "cannot be written")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_unwritable_outputs_are_one_line_and_leave_nothing(_recover, cut_log, tmp_path):
    before = sorted(p.name for p in tmp_path.iterdir())
    under_a_file = tmp_path / "killed.mcap" / "r.mcap"
    _one_line_exit_2(*_recover(cut_log, "--out", under_a_file), str(under_a_file), "cannot be written")
    missing = tmp_path / "no" / "such" / "r.mcap"
    _one_line_exit_2(*_recover(cut_log, "--out", missing), str(missing), "does not exist")
    too_long = tmp_path / ("x" * 300 + ".mcap")
    _one_line_exit_2(*_recover(cut_log, "--out", too_long), "cannot be written")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_write_failure_midway_leaves_nothing(_recover, cut_log, tmp_path, monkeypatch):
    """Disk full while writing the recovered file: one line naming it, exit 1 (storage, not input), no temporary file."""
    from cdprctl.runlog import writer

    def full(self):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writer.McapWriter, "finish", full)
    before = sorted(p.name for p in tmp_path.iterdir())
    _one_line_exit_2(
        *_recover(cut_log, "--out", tmp_path / "r.mcap"),
        f"{tmp_path / 'r.mcap'}: cannot write",
        "No space left on device",
        exit_code=1,
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == before
