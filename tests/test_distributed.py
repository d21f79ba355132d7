"""Sweeps and workspace maps on a Dask LocalCluster (127.0.0.1, two worker processes): identical to local runs."""

from __future__ import annotations

import filecmp
import json
import os
import sys
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

import cloudpickle  # noqa: E402 - a dependency of distributed

from cdprctl import distributed as cd  # noqa: E402
from cdprctl import sweep, workspace  # noqa: E402
from cdprctl.outputs import MANIFEST  # noqa: E402
from cdprctl.sweep.dask_executor import DaskExecutor  # noqa: E402

# the worker-killing helper below is sent to the workers by value: they cannot import this test module
cloudpickle.register_pickle_by_value(sys.modules[__name__])

MATRIX = dict(controllers=["classic", "tracking"], perturbations=["none", "V1"], seeds=[0, 1])
GRID = "-0.3:0.3:4,-0.3:0.3:3,0.3:0.9:3"


def _cluster(scratch: Path, **config):
    """A LocalCluster whose scratch (worker folders, the runs' temporary folders) is under ``scratch``."""
    import dask

    with dask.config.set({"temporary-directory": str(scratch), **config}):
        return distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        )


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A two-worker LocalCluster on loopback and a client of it."""
    with _cluster(tmp_path_factory.mktemp("dask")) as c, distributed.Client(c) as client:
        yield c, client


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory) -> Path:
    """The reference: the same matrix on two local processes."""
    out = tmp_path_factory.mktemp("local") / "s"
    sweep.run_sweep(sweep.plan_sweep(**MATRIX), out, jobs=2)
    return out


def same_tree(a: Path, b: Path) -> list[str]:
    """Relative paths of files that differ or exist on one side only (byte comparison; the manifests, which
    record when each file was written, are compared by the names they list)."""
    files_a = {p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != MANIFEST}
    files_b = {p.relative_to(b) for p in b.rglob("*") if p.is_file() and p.name != MANIFEST}
    for m in sorted(p.relative_to(a) for p in a.rglob(MANIFEST)):
        names = [sorted(json.loads((r / m).read_text())["files"]) if (r / m).is_file() else None for r in (a, b)]
        if names[0] != names[1]:
            files_a.add(m)  # reported as differing
    bad = sorted(str(p) for p in files_a ^ files_b)
    bad += [str(p) for p in sorted(files_a & files_b) if not filecmp.cmp(a / p, b / p, shallow=False)]
    return bad


def test_sweep_on_the_cluster_is_byte_identical_to_local(cluster, local_sweep, tmp_path):
    _, client = cluster
    out = tmp_path / "s"
    runner = DaskExecutor(client)
    result = sweep.run_sweep(sweep.plan_sweep(**MATRIX), out, executor=runner, jobs=2)
    assert result.count("converged") == 8
    assert (out / "classic-V1-s1" / "log.mcap").stat().st_size > 1000
    assert same_tree(local_sweep, out) == []
    # the runs really ran in the worker processes, on both of them
    pids = {w.rsplit(":", 1)[1] for w in runner.where.values()}
    assert len(runner.where) == 8 and str(os.getpid()) not in pids and len(pids) == 2
    # resuming on the cluster skips every finished run
    again = sweep.run_sweep(sweep.plan_sweep(**MATRIX), out, executor=DaskExecutor(client))
    assert (again.executed, again.skipped) == (0, 8)
    assert same_tree(local_sweep, out) == []


def test_a_run_folder_the_client_cannot_write_is_recorded_failed(cluster, tmp_path):
    _, client = cluster
    out = tmp_path / "s"
    out.mkdir()
    (out / "sweep.json").write_text("{}")
    (out / "tracking-none-s0").write_text("in the way")
    plan = sweep.plan_sweep(controllers=["classic", "tracking"], perturbations=["none"], seeds=[0])
    result = sweep.run_sweep(plan, out, executor=DaskExecutor(client))
    status = {r.run.name: r for r in result.records}
    assert status["tracking-none-s0"].status == "failed"
    assert "InputError" in status["tracking-none-s0"].error and "not a folder" in status["tracking-none-s0"].error
    assert status["classic-none-s0"].status == "converged"


def _die_on_next_run(marker: str) -> None:
    """In one worker: the next run kills the worker process mid-run (once, marked by a file)."""
    import cdprctl.sweep.dask_executor as mod

    real = mod.execute_run

    def dying(cfg, out_dir, stop=None):
        if not os.path.exists(marker):
            Path(marker).write_text(str(out_dir))
            os._exit(1)  # the worker process dies: no result, no goodbye
        return real(cfg, out_dir, stop)

    mod.execute_run = dying


def _arm_one_worker(client, marker: Path) -> str:
    addr = sorted(client.scheduler_info()["workers"])[0]
    client.run(_die_on_next_run, str(marker), workers=[addr])
    return addr


@pytest.mark.slow
@pytest.mark.leak_exempt("the module's cluster: its nanny restarts the killed worker, a process with its threads")
def test_a_worker_lost_mid_sweep_is_retried(cluster, local_sweep, tmp_path):
    c, client = cluster
    marker = tmp_path / "died"
    _arm_one_worker(client, marker)
    out = tmp_path / "s"
    result = sweep.run_sweep(sweep.plan_sweep(**MATRIX), out, executor=DaskExecutor(client))
    assert marker.exists()  # a worker died in the middle of a run ...
    assert Path(marker.read_text()).is_relative_to(tmp_path.parent)  # in Dask's scratch, not the system's temp
    assert result.count("converged") == 8  # ... and the scheduler ran it again on a worker alive
    assert same_tree(local_sweep, out) == []
    client.wait_for_workers(2, timeout=30)  # the nanny restarts the dead worker for the tests after


@pytest.mark.slow
def test_a_worker_lost_without_allowed_failures_is_recorded_failed_and_resumed(local_sweep, tmp_path):
    marker = tmp_path / "died"
    out = tmp_path / "s"
    plan = sweep.plan_sweep(**MATRIX)
    with (
        _cluster(tmp_path / "dask", **{"distributed.scheduler.allowed-failures": 0}) as c,
        distributed.Client(c) as client,
    ):
        _arm_one_worker(client, marker)
        first = sweep.run_sweep(plan, out, executor=DaskExecutor(client))
        failed = [r for r in first.records if r.status == "failed"]
        assert marker.exists() and len(failed) >= 1
        assert all("worker died while running it: KilledWorker" in r.error for r in failed)
        assert first.count("converged") == 8 - len(failed)  # the others are not lost
        assert all(not (out / r.run.name / "metrics.json").exists() for r in failed)
        client.wait_for_workers(2, timeout=30)
        again = sweep.run_sweep(plan, out, executor=DaskExecutor(client))
    assert (again.executed, again.skipped) == (len(failed), 8 - len(failed))
    assert again.count("converged") == 8
    assert same_tree(local_sweep, out) == []


@pytest.mark.slow
def test_workspace_map_in_blocks_is_identical_to_local(cluster, tmp_path):
    _, client = cluster
    b = workspace.load_bounds("fig5c")
    from cdprctl.settings import profiles

    model = workspace.RobotModel.from_profiles(profiles.load_robot("acrobot"), profiles.load_task("paper"), b)
    g = workspace.parse_grid(GRID)
    o = workspace.parse_orientations("10:4:1")
    local = workspace.compute_map(model, g, o, b, "fc", 24)
    remote = workspace.compute_map(model, g, o, b, "fc", 24, evaluator=cd.block_evaluator(client, block_poses=7))
    assert len(workspace.blocks(len(local.results.positions), 7)) > 10
    for name in ("sfw", "sfw_slack", "csw", "csw_margin", "worst"):
        assert getattr(remote.results, name).tobytes() == getattr(local.results, name).tobytes(), name
    assert 0 < local.summary()["workspaces"]["fc"]["positions"] < 36  # a map with both answers in it
    workspace.write_csv(local, tmp_path / "local.csv")
    workspace.write_csv(remote, tmp_path / "remote.csv")
    assert (tmp_path / "local.csv").read_bytes() == (tmp_path / "remote.csv").read_bytes()


@pytest.mark.slow
def test_cli_sweep_and_workspace_with_scheduler(cluster, monkeypatch, cli, tmp_path):
    c, _ = cluster
    args = ["--controller", "tracking", "-p", "V2", "--seeds", "3-4"]
    code, _, err = cli("sweep", "-q", "--out", str(tmp_path / "local"), *args, "--jobs", "2")
    assert code == 0, err
    code, stdout, err = cli("sweep", "-q", "--out", str(tmp_path / "dask"), *args, "--scheduler", c.scheduler_address)
    assert code == 0, err
    assert "2 run now, 0 already done" in stdout and "on 2 jobs" in stdout
    assert same_tree(tmp_path / "local", tmp_path / "dask") == []
    wargs = ["--grid", GRID, "--bounds", "fig5c", "--orientations", "10:4:1", "--samples", "24"]
    code, _, err = cli("workspace", "map", *wargs, "--out", str(tmp_path / "wl"))
    assert code == 0, err
    code, _, err = cli("workspace", "map", *wargs, "--out", str(tmp_path / "wd"), "--scheduler", c.scheduler_address)
    assert code == 0, err
    for f in ("points.csv", "summary.json", "workspace.ply"):
        assert (tmp_path / "wl" / f).read_bytes() == (tmp_path / "wd" / f).read_bytes(), f


@pytest.mark.parametrize(
    "address, message",
    [
        ("127.0.0.1:8786", "expected tcp://HOST:PORT"),
        ("tcp://127.0.0.1", "expected tcp://HOST:PORT"),
        pytest.param(
            "tcp://127.0.0.1:1",
            "cannot reach the Dask scheduler at tcp://127.0.0.1:1",
            # distributed's Client leaves its event-loop thread ('IO loop') running when it cannot connect
            marks=pytest.mark.leak_exempt("distributed: a Client that failed to connect keeps its IO loop thread"),
        ),
    ],
)
def test_bad_scheduler_exits_2_before_any_run(monkeypatch, cli, tmp_path, address, message):
    monkeypatch.setattr(cd, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "s"
    code, _, err = cli("sweep", "-q", "--out", str(out), "--seeds", "0", "--scheduler", address)
    assert code == 2 and "--scheduler" in err and message in err, err
    assert "Traceback" not in err and not out.exists()


def test_without_the_extra_scheduler_exits_2_naming_it(monkeypatch, cli, tmp_path):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    for cmd in (
        ["sweep", "-q", "--out", str(tmp_path / "s"), "--seeds", "0"],
        ["workspace", "map", "--grid", GRID, "--out", str(tmp_path / "w")],
    ):
        code, _, err = cli(*cmd, "--scheduler", "tcp://127.0.0.1:8786")
        assert code == 2, err
        assert 'Dask is not installed; install the optional extra: pip install -e ".[dask]" in the checkout' in err
        assert "Traceback" not in err
    assert not (tmp_path / "s").exists() and not (tmp_path / "w").exists()


@pytest.mark.slow
def test_convergence_map_in_blocks_is_identical_to_local(cluster, monkeypatch):
    from cdprctl.settings import profiles
    from cdprctl.settings.config import build
    from cdprctl.workspace import convergence

    _, client = cluster
    b = workspace.load_bounds("fig5b")
    model = workspace.RobotModel.from_profiles(profiles.load_robot("acrobot"), profiles.load_task("paper"), b)
    base = build(controller="classic")
    g = workspace.parse_grid("0.2:0.35:2,0.15:0.3:2,0.3:0.5:2")
    monkeypatch.setattr(convergence, "BLOCK_RUNS", 6)  # 2 poses of 3 runs a block: 4 tasks
    local = convergence.compute(base, model, g, b.orientations, b, 3, samples=16)
    remote = convergence.compute(base, model, g, b.orientations, b, 3, samples=16, runner=cd.convergence_runner(client))
    for name in convergence.ConvergenceResults.__dataclass_fields__:
        assert getattr(remote.results, name).tobytes() == getattr(local.results, name).tobytes(), name
    assert remote.summary() == local.summary()


@pytest.mark.slow
def test_a_stop_request_cancels_a_convergence_map_on_the_cluster(cluster):
    import time

    from cdprctl.runner.loop import StopRequest
    from cdprctl.settings import profiles
    from cdprctl.settings.config import build
    from cdprctl.workspace import convergence

    _, client = cluster
    b = workspace.load_bounds("fig5b")
    model = workspace.RobotModel.from_profiles(profiles.load_robot("acrobot"), profiles.load_task("paper"), b)
    g = workspace.parse_grid("-0.3:0.3:7,-0.3:0.3:7,0.2:0.8:7")  # six blocks of 2048 runs
    stop = StopRequest()
    stop.reason = "SIGTERM"  # a signal as the map starts: its blocks are cancelled, not waited for
    t = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        convergence.compute(
            build(controller="classic"), model, g, b.orientations, b, 32, samples=16,
            runner=cd.convergence_runner(client, stop=stop),
        )  # fmt: skip
    assert time.monotonic() - t < 10.0
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and any(client.processing().values()):
        time.sleep(0.05)
    assert not any(client.processing().values())  # nothing left running on the workers
