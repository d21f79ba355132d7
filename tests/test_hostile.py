"""The hostile-input corpus, third pass: one section per class of defect, each through the command line.

1 a user's file replaced or deleted; 2 hangs on a FIFO; 3 unbounded work in
``workspace map``; 4 internal errors; 5 a second signal cutting a safe stop
short; 6 bad input accepted; 7 concurrent writers; 8 bad paths found late or
with the wrong exit code; 9 noise on stderr; 10 leftovers on a full disk.
The malformed profiles of classes 4 and 6 are files of ``tests/corpus``
(run by ``tests/test_bad_input.py``).
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import yaml

from cdprctl import outputs, shield
from cdprctl.cli import signals
from cdprctl.errors import InputError
from cdprctl.settings.profiles import shipped_dir

CLI = [sys.executable, "-m", "cdprctl"]
ENV = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}


def _one_line(code: int, err: str, *needles: str, exit_code: int = 2) -> str:
    assert code == exit_code, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _sub(args: list[str], timeout: float = 60, **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=timeout, env=ENV, **kw)


def _hil_robot(tmp_path: Path, **hil) -> Path:
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["adapters"]["hil"] = {"kind": "hil", **hil}
    data["assumptions"] = {k: v for k, v in data["assumptions"].items() if not k.startswith("adapters.")}
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# ------------------------------------------------- 1. only what cdprctl wrote is replaced


def test_a_shipped_profile_is_never_replaced_even_with_force(cli, tmp_path):
    shipped = shipped_dir("robot") / "acrobot.yaml"
    before = shipped.read_bytes()
    for extra in ([], ["--force"]):
        code, out, err = cli("profiles", "schema", "robot", "--out", shipped, *extra)
        _one_line(code, err, str(shipped), "shipped profile")
    assert shipped.read_bytes() == before


def test_force_replaces_a_file_cdprctl_wrote_and_never_a_users(cli, tmp_path):
    mine = tmp_path / "schema.json"
    mine.write_text("my notes\n")
    _one_line(*cli("profiles", "schema", "robot", "--out", mine)[::2], "exists; use --force")
    _one_line(*cli("profiles", "schema", "robot", "--out", mine, "--force")[::2], "not written by cdprctl")
    assert mine.read_text() == "my notes\n"
    ours = tmp_path / "ours.json"
    assert cli("profiles", "schema", "task", "--out", ours)[0] == 0
    assert outputs.written_by_cdprctl(ours)
    assert cli("profiles", "schema", "robot", "--out", ours, "--force")[0] == 0
    assert "adapters" in json.loads(ours.read_text())["properties"]
    ours.write_text(ours.read_text() + " ")  # edited since: the user's now
    assert not outputs.written_by_cdprctl(ours)
    _one_line(*cli("profiles", "schema", "robot", "--out", ours, "--force")[::2], "not written by cdprctl")


def test_identify_refuses_a_report_beside_its_output_before_calibrating(cli, tmp_path):
    (tmp_path / "identify.md").write_text("my notes\n")
    missing_log = tmp_path / "nothing.mcap"  # never read: the outputs are refused first
    code, _, err = cli("identify", missing_log, "--out", tmp_path / "new.yaml", "--force")
    _one_line(code, err, "identify.md", "not written by cdprctl")
    assert (tmp_path / "identify.md").read_text() == "my notes\n"


def test_excite_force_keeps_a_users_file_in_the_excitation_folder(cli, tmp_path):
    out = tmp_path / "exc"
    (out / "excite").mkdir(parents=True)
    (out / "excite" / "mine.txt").write_text("x")
    code, _, err = cli("identify", "--excite", "--excite-by", "goto", "-a", "hil", "--out", out, "--force", "--yes")
    _one_line(code, err, "mine.txt", "cdprctl did not write")
    assert (out / "excite" / "mine.txt").read_text() == "x"


@pytest.mark.slow
def test_report_keeps_a_users_report_md(cli, run_cache, tmp_path):
    run = run_cache("classic")
    out = tmp_path / "rep"
    out.mkdir()
    (out / "report.md").write_text("my report\n")
    _one_line(*cli("report", run.out_dir, "--out", out)[::2], "report.md", "not written by cdprctl")
    assert (out / "report.md").read_text() == "my report\n"
    other = tmp_path / "rep2"
    assert cli("report", run.out_dir, "--out", other)[0] == 0
    assert cli("report", run.out_dir, "--out", other)[0] == 0  # its own earlier report: replaced


def test_run_force_refuses_a_folder_of_files_that_merely_carry_run_file_names(cli, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    for name in ("config.yaml", "log.mcap", "metrics.json"):
        (out / name).write_text("mine\n")
    _one_line(*cli("run", "--out", out, "--force")[::2], "cdprctl did not write")
    assert all((out / n).read_text() == "mine\n" for n in ("config.yaml", "log.mcap", "metrics.json"))


# ------------------------------------------------------------- 2. no hang on a FIFO


@pytest.mark.parametrize(
    "case",
    [pytest.param("state_file", marks=pytest.mark.slow), pytest.param("metrics", marks=pytest.mark.slow), "schema_out"],
)
def test_a_fifo_is_refused_at_once_not_waited_on(tmp_path, run_cache, case):
    import shutil

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    if case == "state_file":
        robot = _hil_robot(tmp_path, state_file=str(fifo))
        args = ["hw", "set-lengths", "--robot", robot, "-a", "hil", "--pose", "initial", "--write", tmp_path / "n.yaml"]
    elif case == "metrics":
        run = tmp_path / "run"
        shutil.copytree(run_cache("classic").out_dir, run)
        os.replace(fifo, run / "metrics.json")
        fifo = run / "metrics.json"
        args = ["report", run, "--out", tmp_path / "rep"]
    else:
        args = ["profiles", "schema", "robot", "--out", fifo]
    p = _sub(args, timeout=60)
    assert "Traceback" not in p.stderr and "a FIFO" in p.stderr, p.stderr
    if case != "metrics":  # the report lists the run's problem and goes on; the others refuse
        _one_line(p.returncode, p.stderr, str(fifo), "a FIFO, not a regular file")


def test_the_one_reader_refuses_every_special_file(tmp_path):
    from cdprctl.files import NotRegular, open_regular

    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    for path, kind in ((fifo, "a FIFO"), (tmp_path, "a folder"), (Path("/dev/null"), "a device")):
        with pytest.raises(NotRegular, match=kind):
            open_regular(path)


# ------------------------------------------------ 3. workspace map: bounded before it starts


def test_a_map_over_the_memory_limit_is_refused_before_anything_is_allocated(cli):
    t0 = time.perf_counter()
    code, _, err = cli("workspace", "map", "--kind", "sfw", "--grid", "0:1:2000,0:1:2000,0:1:100")
    _one_line(code, err, "400000000 positions", "GiB of memory", "--grid")
    code, _, err = cli(
        "workspace", "map", "--kind", "sfw", "--orientations", "10:100000000:1", "--max-checks", "1000000000000000"
    )
    _one_line(code, err, "200000001 orientations", "GiB of memory")
    assert time.perf_counter() - t0 < 30  # refused from the counts: no 10^8 rotations were built


def test_the_budget_counts_what_the_map_builds():
    from cdprctl import workspace

    for text in ("const", "30", "30:5", "30:7:3"):
        o = workspace.parse_orientations(text)
        assert workspace.orientation_count(o) == len(workspace.orientation_set(o))
    g = workspace.parse_grid("0:1:3,0:1:4,0:1:5")
    b = workspace.map_budget(g, workspace.parse_orientations("30:7:3"), 16)
    assert (b.positions, b.orientations, b.poses, b.checks) == (60, 43, 60 * 43, 60 * 43 * 16)


def test_the_estimated_time_extrapolates_the_probe(monkeypatch):
    from cdprctl.workspace import budget

    clock = [0.0]
    monkeypatch.setattr(budget.time, "perf_counter", lambda: clock[0])
    calls = []

    def probe(n: int) -> None:  # 10 ms a pose, on the fake clock
        calls.append(n)
        clock[0] += 0.01 * n

    b = budget.MapBudget(positions=1000, orientations=41, samples=0)
    assert budget.estimate_seconds(probe, b) == pytest.approx(0.01 * 41_000)
    assert calls == [1, 64]  # a warm-up pose, then the timed probe


@pytest.mark.slow
def test_a_map_evaluated_in_blocks_is_the_map_evaluated_at_once():
    from cdprctl.cli.workspace import _setup
    from cdprctl.workspace import compute_map, maps, parse_grid, parse_orientations

    b, model = _setup(None, None, "fig5c", None)
    g = parse_grid("-0.2:0.2:3,-0.2:0.2:3,0.4:0.6:2")
    o = parse_orientations("10:3")
    at_once = compute_map(model, g, o, b, "fc", 4, evaluator=maps.evaluate, refine=False)
    in_blocks = compute_map(
        model, g, o, b, "fc", 4, evaluator=maps.progress_evaluator(lambda d, t: None, 7), refine=False
    )
    default = compute_map(model, g, o, b, "fc", 4, refine=False)
    for name in ("sfw", "sfw_slack", "csw", "csw_margin"):
        assert (getattr(at_once.results, name) == getattr(in_blocks.results, name)).all()
        assert (getattr(at_once.results, name) == getattr(default.results, name)).all()


# ---------------------------------------------------------- 4. no internal errors


@pytest.mark.parametrize("flag,value", [("--sigma-exit-m", "inf"), ("--sigma-offset-m", "1e-300")])
def test_identify_sigmas_out_of_range_are_bad_input(cli, tmp_path, flag, value):
    code, _, err = cli("identify", tmp_path / "log.mcap", "--out", tmp_path / "n.yaml", flag, value)
    _one_line(code, err, flag, "must be a finite number in")


def test_a_pose_beyond_any_robot_is_refused_by_set_lengths_before_connecting(cli, tmp_path):
    robot = _hil_robot(tmp_path, state_file=str(tmp_path / "state.json"))
    code, out, err = cli(
        "hw",
        "set-lengths",
        "--robot",
        robot,
        "-a",
        "hil",
        "--pose",
        "1e308,0,0.3,0,0,0",
        "--write",
        tmp_path / "n.yaml",
    )
    _one_line(code, err, "--pose", "out of range")
    assert not (tmp_path / "state.json").exists()  # no backend was made


# ------------------------------------------------- 5. a second signal cannot cut a stop short


@pytest.fixture
def handlers():
    """The CLI's signal handlers installed in this (main) thread for the test."""
    with signals.handle_signals():
        yield


def _kill(sig=signal.SIGINT) -> None:
    os.kill(os.getpid(), sig)
    time.sleep(0.01)  # the handler runs at the next bytecode boundary


def test_two_signals_during_a_shielded_stop_let_it_complete(handlers):
    done = []
    with signals.stop_request() as stop:
        _kill(signal.SIGTERM)  # asks the stop
        with shield.shielded() as s:
            _kill()  # a second Ctrl-C: would have raised KeyboardInterrupt at once
            done.append("zero velocity, quick stop, disable")
    assert done and s.signals == ["SIGINT"] and s.abandoned is None
    assert stop.reason == "SIGTERM"


def test_the_third_signal_abandons_the_stop_and_says_so(handlers):
    with signals.stop_request():
        _kill(signal.SIGTERM)
        with pytest.raises(KeyboardInterrupt, match=shield.ABANDONED), shield.shielded() as s:
            _kill()
            _kill()
            time.sleep(0.5)
    assert s.abandoned == "SIGINT"


def test_a_signal_without_a_stop_request_waits_for_the_stop_then_interrupts(handlers):
    done = []
    with pytest.raises(KeyboardInterrupt, match="the stop completed first"):
        with shield.shielded():
            _kill()
            done.append("stopped")
    assert done == ["stopped"]


def test_close_backend_records_an_abandoned_stop(handlers):
    from cdprctl.runner.loop import close_backend

    class Slow:
        def close(self) -> None:
            _kill()
            _kill()
            _kill()
            time.sleep(0.5)

    with signals.stop_request():
        assert close_backend(Slow(), None, 0.0).startswith(shield.ABANDONED)


@pytest.mark.slow
def test_goto_with_two_sigints_1_ms_apart_completes_its_stop(tmp_path):
    robot = _hil_robot(tmp_path, state_file=str(tmp_path / "state.json"), homed=True)
    out = tmp_path / "move"
    proc = subprocess.Popen(
        [*CLI, "hw", "goto", "--robot", str(robot), "-a", "hil", "--pose", "goal", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**ENV, "CDPRCTL_DEBUG": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / "log.mcap").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.001)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "Traceback" not in err, err
    summary = json.loads((out / "move.json").read_text())
    assert summary["status"] == "aborted" and "KeyboardInterrupt" not in summary["stop_reason"], summary


@pytest.mark.slow
@pytest.mark.parametrize("gap_s", [0.0, 0.01])
def test_sigterm_then_sigint_on_a_realtime_run_still_writes_metrics(tmp_path, gap_s):
    data = yaml.safe_load((shipped_dir("task") / "paper.yaml").read_text())
    data["stop"]["timeout_s"], data["tracking"]["t_full_s"] = 120.0, 100.0
    task = tmp_path / "slow.yaml"
    task.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*CLI, "run", "--realtime", "--task", str(task), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60
        while not ((out / "log.mcap").exists() and (out / "log.mcap").stat().st_size > 2000):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        time.sleep(gap_s)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "Traceback" not in err, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "aborted" and m["stop_reason"].startswith("interrupted"), m
    assert "failed" not in m["stop_reason"] and "abandoned" not in m["stop_reason"], m  # the stop completed


def test_a_sigint_while_the_cli_is_imported_is_exit_130_without_traceback(monkeypatch, capsys):
    """The first tenth of a second of a command imports typer and pydantic, before the handlers exist."""
    import types

    from cdprctl import __main__ as entry

    class Importing(types.ModuleType):
        def __getattr__(self, name: str):
            raise KeyboardInterrupt  # Ctrl-C arriving while the CLI module is being imported

    monkeypatch.setitem(sys.modules, "cdprctl.cli.app", Importing("cdprctl.cli.app"))
    with pytest.raises(SystemExit) as info:
        entry.main()
    assert info.value.code == 130 and capsys.readouterr().err == "cdprctl: interrupted\n"


# ------------------------------------------------------------------ 6. bad input accepted


@pytest.mark.parametrize("argv", [["workspace", "check"], ["hw", "goto", "-a", "hil", "--yes"]])
def test_every_command_refuses_the_same_pose(cli, argv):
    code, _, err = cli(*argv, "--pose", "0,0,0.3,1e308,0,0")
    _one_line(code, err, "--pose", "out of range")


@pytest.mark.parametrize("setting", ["robot.adapters.sim.substeps=true", "task.dt_s=yes"])
def test_a_boolean_is_not_a_number(cli, tmp_path, setting):
    code, _, err = cli("sweep", "--set", setting, "--seeds", "0", "--out", tmp_path / "s")
    _one_line(code, err, setting.split("=")[0], "not a boolean")
    assert not (tmp_path / "s").exists()


def test_a_300_digit_value_makes_a_folder_name_the_file_system_takes():
    from cdprctl.runner.experiment import MAX_NAME, sanitize

    long_a, long_b = "t" + "9" * 300, "t" + "9" * 299 + "8"
    assert len(sanitize(long_a)) <= MAX_NAME and sanitize(long_a) == sanitize(long_a)
    assert sanitize(long_a) != sanitize(long_b)
    assert sanitize("tracking-none-s0") == "tracking-none-s0"  # the usual names are unchanged


# ----------------------------------------------------------------------- 7. concurrency


@contextlib.contextmanager
def _held_by_another_process(folder: Path):
    """``folder`` locked as a cdprctl command holds its output folder, by another process, for the block."""
    folder.mkdir(parents=True, exist_ok=True)
    code = (
        f"import fcntl,os,time;fd=os.open({str(folder)!r},os.O_RDONLY);"
        "fcntl.flock(fd,fcntl.LOCK_EX);print('locked',flush=True);time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        yield
    finally:
        holder.kill()
        holder.wait()


def test_a_folder_another_command_holds_is_refused_before_connecting(cli, tmp_path):
    out = tmp_path / "move"
    with _held_by_another_process(out):
        code, stdout, err = cli("hw", "goto", "-a", "hil", "--pose", "goal", "--out", out, "--yes")
    _one_line(code, err, "in use by another cdprctl process")
    assert stdout == "" and list(out.iterdir()) == []  # no plan (no connection), nothing written


def test_a_file_created_meanwhile_is_never_replaced(tmp_path):
    dst = tmp_path / "new.yaml"
    tmp = tmp_path / "tmp"
    tmp.write_text("second")
    dst.write_text("first")  # the other writer won between the check and the rename
    with pytest.raises(InputError, match="created meanwhile by another process"):
        outputs.place_file(tmp, dst, force=False, field="--write")
    assert dst.read_text() == "first"


def test_a_run_folder_of_a_sweep_in_progress_is_refused(cli, tmp_path):
    sweep = tmp_path / "s"
    sweep.mkdir()
    (sweep / "sweep.json").write_text("{}")
    with _held_by_another_process(sweep):
        code, _, err = cli("run", "--out", sweep / "classic-none-s0", "--force")
    _one_line(code, err, "another cdprctl process is writing")
    assert not (sweep / "classic-none-s0").exists()


# ---------------------------------------------- 8. every output path checked first, exit 2


@pytest.mark.parametrize(
    "argv",
    [
        ["hw", "goto", "-a", "hil", "--pose", "goal", "--yes", "--out", "{file}/sub"],
        ["run", "--out", "{file}/sub"],
        ["run", "--out", "/proc/cdprctl-run"],
        ["run", "--out", "{tmp}/" + "n" * 300],
        ["profiles", "schema", "robot", "--out", "{tmp}/" + "n" * 300 + ".json"],
        ["workspace", "map", "--kind", "sfw", "--out", "/proc/cdprctl-map"],
    ],
)
def test_a_path_that_cannot_be_made_is_exit_2_before_any_work(cli, tmp_path, argv):
    (tmp_path / "file").write_text("x")
    args = [a.format(file=tmp_path / "file", tmp=tmp_path) for a in argv]
    code, stdout, err = cli(*args)
    _one_line(code, err, "cannot be written")
    assert stdout == ""  # no plan printed, no work done
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_identify_refuses_a_folder_as_its_output_before_calibrating(cli, tmp_path):
    (tmp_path / "dir.yaml").mkdir()
    code, _, err = cli("identify", tmp_path / "never-read.mcap", "--out", tmp_path / "dir.yaml", "--force")
    _one_line(code, err, "dir.yaml", "a folder, not a regular file")


# ----------------------------------------------------------------------- 9. stderr noise


@pytest.mark.slow
def test_an_absent_hil_drive_is_one_line_on_stderr(tmp_path):
    robot = _hil_robot(tmp_path, faults=[{"kind": "absent", "node_id": 7}])
    p = _sub(["hw", "check", "--robot", robot, "--adapter", "hil"])
    _one_line(p.returncode, p.stderr, "drive 7 (cable 7) does not answer")


@pytest.mark.slow
def test_a_one_point_map_warns_of_nothing(cli, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a matplotlib warning would end the command as an internal error
        code, _, err = cli(
            "workspace", "map", "--kind", "sfw", "--grid", "0:0:1,0:0:1,0.3:0.3:1", "--out", tmp_path / "m"
        )
    # stderr not being a terminal, the map says its progress there (a line per 10 %); nothing else
    noise = [line for line in err.splitlines() if not line.startswith("workspace map: ")]
    assert code == 0 and noise == [], err


# ----------------------------------------------------------------- 10. no leftovers


@pytest.mark.slow
def test_a_run_on_full_storage_leaves_no_folder(tmp_path):
    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))  # the manifest fits, config.yaml does not

    out = tmp_path / "a" / "run"
    p = _sub(["run", "--out", out], timeout=120, preexec_fn=limit)
    _one_line(p.returncode, p.stderr, "config.yaml", "cannot write", exit_code=1)
    assert list(tmp_path.iterdir()) == []  # neither the run folder nor the parent it made
