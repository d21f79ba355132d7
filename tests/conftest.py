"""Shared fixtures: run configs built from the shipped profiles, a cache of finished runs, and a guard
that fails a test leaving threads, python-can virtual channels or child processes behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

# Bytecode caching on for the suite even where PYTHONDONTWRITEBYTECODE is set (as in many CI images): the suite
# imports the package in every xdist worker and in some sixty `python -m cdprctl` subprocesses, and with no .pyc
# each of them compiles it from source and pytest rewrites every test module again (13 s of a 100 s run on two
# cores). Set before anything below imports the package; the children inherit the environment.
sys.dont_write_bytecode = False
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

import pytest  # noqa: E402
from can.interfaces import virtual  # noqa: E402
from hypothesis import settings  # noqa: E402

from cdprctl.cli.app import main  # noqa: E402
from cdprctl.runner import experiment  # noqa: E402
from cdprctl.settings import config  # noqa: E402

# CI replays a fixed set of fuzzed inputs (a landing must not depend on luck);
# local runs keep exploring new ones.
settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("CI"):
    settings.load_profile("ci")


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker more than the machine has cores. About a fifth of the suite's time is spent waiting
    (child processes starting, the live view's and the drives' bounded waits, wall-clock pacing): on two cores
    three workers ended the default run in 78-82 s against 88-90 s with two."""
    return (os.cpu_count() or 1) + 1


def pytest_collection_modifyitems(items):
    """Give the slow tests their longer time limit."""
    for item in items:
        if item.get_closest_marker("slow") is not None and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))


def ideal(cfg: config.RunConfig) -> config.RunConfig:
    """A copy of the run config with measurement noise and winch lag switched off."""
    return cfg.with_adapter_settings(
        "sim", {"noise": {"center_px": 0.0, "translation_rel": 0.0, "rotation_deg": 0.0}, "lag": False}
    )


#: Time limit of a test marked slow (s): 2-13 s each on the idle 2-core machine, up to 80 s when it is
#: loaded; the others keep pyproject's 60 s. An explicit @pytest.mark.timeout wins.
SLOW_TIMEOUT_S = 240.0
#: How long a test's threads and child processes may take to end after it returns (s).
LEAK_GRACE_S = 2.0
#: Threads a library starts on first use and keeps for the life of the process, by name prefix:
#: distributed's offload pool (one per process, never shut down).
LIBRARY_THREADS = ("Dask-Offload",)


def _child_processes() -> dict[int, str]:
    """Live processes below this one: pid → command line (zombies, already ended, are not counted).

    From Linux's ``/proc/PID/task/TID/children`` lists, walked down (tens of µs when there are none: the guard
    runs twice per test); psutil where the kernel has no such lists.
    """
    if not Path(f"/proc/self/task/{threading.get_native_id()}/children").exists():
        return _child_processes_psutil()
    out: dict[int, str] = {}
    parents = [os.getpid()]
    while parents:
        pid = parents.pop()
        for listing in Path(f"/proc/{pid}/task").glob("*/children"):
            try:
                kids = [int(k) for k in listing.read_text().split()]
            except OSError:  # the task ended meanwhile
                continue
            for kid in kids:
                try:
                    if (Path(f"/proc/{kid}/stat").read_text().rsplit(")", 1)[1].split() or ["Z"])[0] == "Z":
                        continue
                    out[kid] = Path(f"/proc/{kid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
                except (OSError, IndexError):
                    continue
                parents.append(kid)
    return out


def child_pids(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux: from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and has not ended (a zombie has; Linux: from /proc)."""
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _child_processes_psutil() -> dict[int, str]:
    import psutil

    out = {}
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() != psutil.STATUS_ZOMBIE:
                out[p.pid] = " ".join(p.cmdline())
        except psutil.Error:
            continue
    return out


@pytest.fixture(autouse=True)
def no_leaks(request):
    """Fail the test (at teardown) if it leaves a thread, a virtual CAN channel or a child process behind.

    Module- and session-scoped fixtures are set up before and torn down after this, so what they hold
    for several tests is not counted; ``@pytest.mark.leak_exempt(reason)`` skips the check for a test whose
    leftovers belong to such a fixture. Leftover processes are killed, so the next test starts clean.
    """
    if request.node.get_closest_marker("leak_exempt") is not None:
        yield
        return
    threads, channels, children = set(threading.enumerate()), set(virtual.channels), set(_child_processes())
    yield
    deadline = time.monotonic() + LEAK_GRACE_S
    for t in set(threading.enumerate()) - threads:
        t.join(max(0.0, deadline - time.monotonic()))
    procs = {pid: cmd for pid, cmd in _child_processes().items() if pid not in children}
    while procs and time.monotonic() < deadline:
        time.sleep(0.02)
        procs = {pid: cmd for pid, cmd in _child_processes().items() if pid in procs}
    leaks = [
        f"thread {t.name!r}"
        for t in set(threading.enumerate()) - threads
        if t.is_alive() and not t.name.startswith(LIBRARY_THREADS)
    ]
    leaks += [f"virtual CAN channel {c!r}" for c in set(virtual.channels) - channels]
    leaks += [f"process {pid} ({cmd[:120]})" for pid, cmd in procs.items()]
    for pid in procs:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    if leaks:
        pytest.fail("left behind: " + "; ".join(sorted(leaks)), pytrace=False)


@pytest.fixture(scope="session")
def run_cache(tmp_path_factory):
    """``run(controller, perturbation, seed=0, ideal=False)`` → RunOutcome, each computed once per session."""
    cache: dict[tuple, experiment.RunOutcome] = {}
    root: Path = tmp_path_factory.mktemp("runs")

    def run(controller: str, perturbation: str = "none", seed: int = 0, ideal_sim: bool = False):
        key = (controller, perturbation, seed, ideal_sim)
        if key not in cache:
            cfg = config.build(controller=controller, perturbation=perturbation, seed=seed)
            if ideal_sim:
                cfg = ideal(cfg)
            out = root / "-".join(str(k) for k in key)
            cache[key] = experiment.run_experiment(cfg, out)
        return cache[key]

    return run


@pytest.fixture
def cli(capsys, monkeypatch):
    """``cli(*args)`` runs cdprctl's ``main(args)`` in-process → (exit code, stdout, stderr)."""
    monkeypatch.delenv("CDPRCTL_DEBUG", raising=False)

    def run(*args) -> tuple[int, str, str]:
        capsys.readouterr()
        with pytest.raises(SystemExit) as info:
            main([str(a) for a in args])
        out, err = capsys.readouterr()
        code = info.value.code
        return (0 if code is None else code), out, err

    return run


def interrupt_run(args: list[str], out_dir: Path, after_s: float, sig: int = signal.SIGINT) -> tuple[int, str]:
    """Start ``cdprctl run ARGS --out OUT_DIR`` as a real process, send ``sig`` ``after_s`` after its
    config.yaml appears, and return (exit code, stderr)."""
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdprctl", "run", *args, "--out", str(out_dir)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        # a runner started in the background may ignore SIGINT; the child must not
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 30
        while not (out_dir / "config.yaml").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(after_s)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err


_EXIT_STATUS: list[int] = []


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """With CDPRCTL_TEST_EXIT_AFTER_REPORT=1 (.ci/run's slow stage) leave without the interpreter's finalization,
    once every result is reported: in that stage's one process a native thread of a library the tests started
    has crashed the finalization (a segmentation fault after the last test passed; cause not found yet)."""
    if os.environ.get("CDPRCTL_TEST_EXIT_AFTER_REPORT") == "1" and _EXIT_STATUS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS[-1])
