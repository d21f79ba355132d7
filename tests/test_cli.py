"""The command line: run folders, exit codes, one-line errors, profile helpers.

Most tests call :func:`cdprctl.cli.app.main` in-process; a handful run
``python -m cdprctl`` in a subprocess where the real exit code, the absence of
a traceback or the import footprint is the point.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import interrupt_run

from cdprctl import __version__
from cdprctl.outputs import MANIFEST
from cdprctl.settings.profiles import KINDS, shipped_dir, shipped_names

RUN_FILES = {"log.mcap", "metrics.json", "config.yaml"}


# ------------------------------------------------------------------ helpers


def cdprctl(*args: str | Path, env: dict[str, str] | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    """``python -m cdprctl ARGS`` in a subprocess."""
    full_env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    full_env.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "cdprctl", *map(str, args)],
        capture_output=True,
        text=True,
        env=full_env,
        timeout=timeout,
    )


def shipped(kind: str, name: str) -> dict[str, Any]:
    return yaml.safe_load((shipped_dir(kind) / f"{name}.yaml").read_text(encoding="utf-8"))


def dump(path: Path, data: Any) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def metrics(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith("cdprctl: error: "), lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """The default run (tracking, no perturbation), in a real subprocess."""
    out = tmp_path_factory.mktemp("baseline") / "run"
    return cdprctl("run", "--out", out), out


# ---------------------------------------------------------------------- run


def test_default_run_converges_and_writes_the_run_folder(baseline):
    proc, out = baseline
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert {p.name for p in out.iterdir()} == RUN_FILES | {MANIFEST}
    m = metrics(out)
    assert (m["status"], m["controller"], m["perturbation"], m["seed"], m["adapter"]) == (
        "converged",
        "tracking",
        "none",
        0,
        "sim",
    )
    text = proc.stdout
    assert "converged" in text
    for figure in (m["image_deviation_px"]["max"], m["image_deviation_px"]["mean"]):
        assert f"{figure:.3g} px" in text
    for figure in (m["camera_deviation_m"]["max"], m["camera_deviation_m"]["mean"]):
        assert f"{figure * 1000:.3g} mm" in text  # metrics.json keeps m; a person reads mm
    assert "s of simulated time" in text
    assert str(out / "log.mcap") in text
    assert str(out / "metrics.json") in text
    assert len(text.splitlines()) <= 10  # short


def test_metrics_json_has_the_contract_keys(baseline):
    m = metrics(baseline[1])
    for key in (
        "status",
        "stop_reason",
        "controller",
        "perturbation",
        "seed",
        "adapter",
        "iterations",
        "duration_s",
        "final_error_norm",
        "image_deviation_px",
        "camera_deviation_m",
        "metric_source",
    ):
        assert key in m
    assert set(m["image_deviation_px"]) == set(m["camera_deviation_m"]) == {"max", "mean"}


def test_rerun_from_config_reproduces_the_metrics(baseline, tmp_path, cli):
    _, first = baseline
    code, _, err = cli("run", "--config", first / "config.yaml", "--out", tmp_path / "again")
    assert code == 0, err
    assert metrics(tmp_path / "again") == metrics(first)
    assert (tmp_path / "again" / "metrics.json").read_bytes() == (first / "metrics.json").read_bytes()
    assert (tmp_path / "again" / "config.yaml").read_text() == (first / "config.yaml").read_text()


def test_same_seed_same_metrics(tmp_path, cli):
    for name in ("a", "b", "c"):
        seed = "1" if name == "c" else "3"
        code, _, err = cli(
            "run", "--perturbation", "V2", "--controller", "classic", "--seed", seed, "--out", tmp_path / name
        )
        assert code == 0, err
    assert metrics(tmp_path / "a") == metrics(tmp_path / "b")
    assert metrics(tmp_path / "a")["seed"] == 3
    assert metrics(tmp_path / "a") != metrics(tmp_path / "c")  # V2 and the noise are drawn from the seed


def test_json_prints_metrics_json(tmp_path, cli):
    code, out, _ = cli("run", "--json", "--out", tmp_path / "r")
    assert code == 0
    assert json.loads(out) == metrics(tmp_path / "r")


def test_timeout_exits_1_and_still_writes_the_folder(tmp_path, cli):
    task = shipped("task", "paper")
    task["stop"]["timeout_s"] = 1.0
    code, out, err = cli("run", "--task", dump(tmp_path / "short.yaml", task), "--out", tmp_path / "r")
    assert code == 1, err
    assert metrics(tmp_path / "r")["status"] == "timeout"
    assert "timeout" in out
    assert {p.name for p in (tmp_path / "r").iterdir()} == RUN_FILES | {MANIFEST}


def test_profile_options_clash_with_config(baseline, tmp_path, cli):
    code, _, err = cli(
        "run", "--config", baseline[1] / "config.yaml", "--seed", "1", "--robot", "acrobot", "--out", tmp_path / "r"
    )
    assert code == 2
    line = one_error_line(err)
    assert "--seed" in line and "--robot" in line and "--config" in line
    assert not (tmp_path / "r").exists()


def test_force_overwrites_an_earlier_run(baseline, tmp_path, cli):
    target = tmp_path / "r"
    shutil.copytree(baseline[1], target)  # copy2: sizes and times kept, the manifest with them
    code, _, err = cli("run", "--out", target, "--force")
    assert code == 0, err
    assert metrics(target) == metrics(baseline[1])


def test_force_does_not_replace_a_run_file_edited_since(baseline, tmp_path, cli):
    target = tmp_path / "r"
    shutil.copytree(baseline[1], target)
    (target / "metrics.json").write_text("{}", encoding="utf-8")
    code, _, err = cli("run", "--out", target, "--force")
    assert code == 2 and "metrics.json" in err and "not write" in err, err
    assert (target / "metrics.json").read_text(encoding="utf-8") == "{}"


def test_yes_is_accepted_and_changes_nothing(baseline, tmp_path, cli):
    code, _, _ = cli("run", "--yes", "--out", tmp_path / "r")
    assert code == 0
    assert metrics(tmp_path / "r") == metrics(baseline[1])


# ------------------------------------------------------------ bad input


def _unknown_name(tmp: Path):
    return ["--robot", "nosuch"], ["--robot", "nosuch"]


def _malformed_yaml(tmp: Path):
    f = tmp / "broken.yaml"
    f.write_text("name: broken\ndt_s: [0.05\n", encoding="utf-8")
    return ["--task", f], [str(f), "malformed YAML", "line"]


def _seven_exit_points(tmp: Path):
    data = shipped("robot", "acrobot")
    data["geometry"]["exit_points_m"].pop()
    f = dump(tmp / "robot7.yaml", data)
    return ["--robot", f], [str(f), "geometry", "7 exit points"]


def _dt(value: float):
    def make(tmp: Path):
        data = shipped("task", "paper")
        data["dt_s"] = value
        f = dump(tmp / "task_dt.yaml", data)
        return ["--task", f], [str(f), "dt_s"]

    return make


def _non_finite(field: str, index: int, value: float):
    def make(tmp: Path):
        data = shipped("task", "paper")
        data[field][index] = value
        f = dump(tmp / "task_nonfinite.yaml", data)
        assert (".nan" if math.isnan(value) else ".inf") in f.read_text()
        return ["--task", f], [str(f), f"{field}[{index}]", "finite"]

    return make


def _zero_axis(tmp: Path):
    data = shipped("perturbation", "V1")
    data["hand_eye"]["rotation_axis"] = [0, 0, 0]
    f = dump(tmp / "zero_axis.yaml", data)
    return ["--perturbation", f], [str(f), "hand_eye.rotation_axis"]


def _unknown_field(tmp: Path):
    data = shipped("robot", "acrobot")
    data["cables"]["stiffness"] = 1e5
    f = dump(tmp / "robot_extra.yaml", data)
    return ["--robot", f], [str(f), "cables.stiffness", "unknown field"]


def _bad_adapter_section(tmp: Path):
    data = shipped("robot", "acrobot")
    data["adapters"]["sim"]["noise"]["center_px"] = -1
    f = dump(tmp / "robot_noise.yaml", data)
    return ["--robot", f], [str(f), "adapters.sim.noise.center_px"]


def _missing_file(tmp: Path):
    return ["--task", tmp / "nosuch.yaml"], [str(tmp / "nosuch.yaml"), "no such file"]


def _directory(tmp: Path):
    d = tmp / "a_folder"
    d.mkdir()
    return ["--robot", d], [str(d), "directory"]


BAD_INPUT = {
    "unknown-profile-name": _unknown_name,
    "malformed-yaml": _malformed_yaml,
    "7-exit-points-for-8-anchors": _seven_exit_points,
    "dt-zero": _dt(0),
    "dt-negative": _dt(-0.05),
    "nan-in-pose": _non_finite("initial_platform_pose", 3, math.nan),
    "inf-in-pose": _non_finite("tag_pose_base", 0, math.inf),
    "zero-rotation-axis": _zero_axis,
    "unknown-field": _unknown_field,
    "bad-adapter-section": _bad_adapter_section,
    "unknown-controller": lambda tmp: (["--controller", "pid"], ["--controller", "pid"]),
    "unknown-adapter": lambda tmp: (["--adapter", "nosuch"], ["--adapter", "nosuch"]),
    "negative-seed": lambda tmp: (["--seed", "-1"], ["--seed"]),
    "missing-file": _missing_file,
    "directory-as-profile": _directory,
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, cli, case):
    args, expected = BAD_INPUT[case](tmp_path)
    out_dir = tmp_path / "runs" / "r"
    code, out, err = cli("run", *args, "--out", out_dir)
    assert code == 2
    line = one_error_line(err)
    for text in expected:
        assert text in line, f"{text!r} not in {line!r}"
    assert "Traceback" not in out + err
    assert not out_dir.exists() and not out_dir.parent.exists()


@pytest.mark.parametrize("case", ["unknown-profile-name", "malformed-yaml", "nan-in-pose", "directory-as-profile"])
def test_bad_input_real_process(tmp_path, case):
    args, expected = BAD_INPUT[case](tmp_path)
    out_dir = tmp_path / "r"
    proc = cdprctl("run", *args, "--out", out_dir)
    assert proc.returncode == 2
    line = one_error_line(proc.stderr)
    assert all(text in line for text in expected)
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    assert not out_dir.exists()


def test_out_holding_a_run_exits_2_and_keeps_it(baseline, tmp_path, cli):
    target = tmp_path / "r"
    shutil.copytree(baseline[1], target)
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    code, out, err = cli("run", "--out", target)
    assert code == 2
    line = one_error_line(err)
    assert str(target) in line and "--out" in line and "--force" in line
    assert "Traceback" not in out + err
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before


def test_out_holding_a_run_real_process(baseline):
    proc = cdprctl("run", "--out", baseline[1])
    assert proc.returncode == 2
    assert "--out" in one_error_line(proc.stderr)
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "args",
    [
        ["run", "--seed", "x"],
        ["run", "--no-such-option"],
        ["frobnicate"],
        ["profiles", "schema", "controller"],
    ],
)
def test_usage_errors_exit_2_with_one_line(cli, args):
    code, out, err = cli(*args)
    assert code == 2
    one_error_line(err)
    assert "Traceback" not in out + err


def test_debug_shows_the_traceback(tmp_path):
    proc = cdprctl("run", "--robot", "nosuch", "--out", tmp_path / "r", env={"CDPRCTL_DEBUG": "1"})
    assert proc.returncode == 2
    assert "Traceback" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("cdprctl: error: --robot")


def test_internal_error_is_one_line_exit_1(tmp_path, cli, monkeypatch):
    import cdprctl.runner.experiment

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(cdprctl.runner.experiment, "run_experiment", boom)
    code, out, err = cli("run", "--out", tmp_path / "r")
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cdprctl: internal error: RuntimeError: boom")
    assert "Traceback" not in out + err


def test_keyboard_interrupt_exits_130(tmp_path, cli, monkeypatch):
    import cdprctl.runner.experiment

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cdprctl.runner.experiment, "run_experiment", interrupted)
    code, _, err = cli("run", "--out", tmp_path / "r")
    assert code == 130
    assert "Traceback" not in err


def test_sigint_during_a_run_exits_130_and_keeps_the_folder(tmp_path):
    out_dir = tmp_path / "r"
    code, err = interrupt_run(["--realtime"], out_dir, 0.3)
    assert code == 130, err
    assert "Traceback" not in err
    m = metrics(out_dir)
    assert m["status"] == "aborted" and "interrupted" in m["stop_reason"]
    assert {p.name for p in out_dir.iterdir()} == RUN_FILES | {MANIFEST}


# ----------------------------------------------------------------- profiles


def test_profiles_list(cli):
    code, out, _ = cli("profiles", "list")
    assert code == 0
    for kind in KINDS:
        assert f"{kind}:" in out
        for name in shipped_names(kind):
            assert f"  {name} " in out
    assert "ACROBOT" in out


@pytest.mark.parametrize("kind,name", [(k, n) for k in KINDS for n in shipped_names(k)])
def test_profiles_show_prints_the_resolved_profile(cli, kind, name):
    from cdprctl.settings.profiles import load, validate

    several = sum(name in shipped_names(k) for k in KINDS) > 1  # 'none': a perturbation and bounds
    code, out, _ = cli("profiles", "show", name, *(["--kind", kind] if several else []))
    assert code == 0
    assert out.startswith(f"# {kind} profile '{name}'")
    assert validate(kind, yaml.safe_load(out)) == load(kind, name)


def test_profiles_show_resolves_adapter_defaults(cli, tmp_path):
    data = shipped("robot", "acrobot")
    data["adapters"]["sim"] = {"kind": "sim"}
    code, out, _ = cli("profiles", "show", dump(tmp_path / "r.yaml", data))
    assert code == 0
    # the sim adapter's defaults (the values acrobot.yaml spells out)
    assert yaml.safe_load(out)["adapters"]["sim"]["noise"] == {
        "center_px": 0.1,
        "translation_rel": 0.001,
        "rotation_deg": 0.03,
    }


def test_profiles_show_with_kind_and_unknown(cli):
    assert cli("profiles", "show", "paper", "--kind", "task")[0] == 0
    code, _, err = cli("profiles", "show", "paper", "--kind", "robot")
    assert code == 2 and "paper" in one_error_line(err)
    code, _, err = cli("profiles", "show", "nosuch")
    assert code == 2 and "nosuch" in one_error_line(err)


def test_profiles_show_ambiguous_name_needs_kind(cli, monkeypatch):
    import cdprctl.settings.profiles as profiles

    real = profiles.shipped_names
    monkeypatch.setattr(profiles, "shipped_names", lambda kind: real(kind) + (["V1"] if kind == "task" else []))
    code, _, err = cli("profiles", "show", "V1")
    assert code == 2
    line = one_error_line(err)
    assert "--kind" in line and "task" in line and "perturbation" in line
    assert cli("profiles", "show", "V1", "--kind", "perturbation")[0] == 0


def test_profiles_validate_shipped_and_run_config(cli, baseline):
    files = [shipped_dir(k) / f"{n}.yaml" for k in KINDS for n in shipped_names(k)]
    code, out, _ = cli("profiles", "validate", *files, baseline[1] / "config.yaml")
    assert code == 0
    lines = out.strip().splitlines()
    assert f"{shipped_dir('robot') / 'acrobot.yaml'}: ok (robot profile 'acrobot')" in lines
    assert f"{shipped_dir('task') / 'paper.yaml'}: ok (task profile 'paper')" in lines
    assert f"{shipped_dir('perturbation') / 'none.yaml'}: ok (perturbation profile 'none')" in lines
    assert lines[-1].startswith(f"{baseline[1] / 'config.yaml'}: ok (run config")


@pytest.mark.parametrize(
    "case",
    [
        "malformed-yaml",
        "7-exit-points-for-8-anchors",
        "nan-in-pose",
        "zero-rotation-axis",
        "unknown-field",
        "missing-file",
        "directory-as-profile",
    ],
)
def test_profiles_validate_bad_file(cli, tmp_path, case):
    args, expected = BAD_INPUT[case](tmp_path)
    code, out, err = cli("profiles", "validate", args[1])
    assert code == 2
    line = one_error_line(err)
    assert all(text in line for text in expected)
    assert out == ""


def test_profiles_validate_needs_a_kind_it_can_tell(cli, tmp_path):
    f = dump(tmp_path / "odd.yaml", {"name": "odd", "colour": "blue"})
    code, _, err = cli("profiles", "validate", f)
    assert code == 2 and "--kind" in one_error_line(err)
    code, _, err = cli("profiles", "validate", "--kind", "perturbation", f)
    assert code == 2 and "colour" in one_error_line(err)


def _refs(node: Any) -> list[str]:
    if isinstance(node, dict):
        return [v for k, v in node.items() if k == "$ref"] + [r for v in node.values() for r in _refs(v)]
    if isinstance(node, list):
        return [r for v in node for r in _refs(v)]
    return []


@pytest.mark.parametrize(
    "kind,title",
    [("robot", "RobotProfile"), ("task", "TaskProfile"), ("perturbation", "PerturbationProfile"), ("run", "RunConfig")],
)
def test_profiles_schema(cli, kind, title):
    code, out, _ = cli("profiles", "schema", kind)
    assert code == 0
    schema = json.loads(out)
    assert schema["title"] == title and schema["type"] == "object"
    for ref in _refs(schema):
        assert ref.startswith("#/$defs/") and ref.split("/")[-1] in schema["$defs"], ref
    if kind in ("robot", "run"):
        robot = schema if kind == "robot" else schema["$defs"]["RobotProfile"]
        entry = robot["properties"]["adapters"]["additionalProperties"]
        refs = [e["$ref"] for e in entry.get("anyOf", [entry])]
        kinds = {schema["$defs"][r.split("/")[-1]]["properties"]["kind"]["const"] for r in refs}
        assert "sim" in kinds


def test_profiles_schema_to_file(cli, tmp_path):
    code, out, _ = cli("profiles", "schema", "task", "--out", tmp_path / "task.json")
    assert code == 0 and "task.json" in out
    assert json.loads((tmp_path / "task.json").read_text())["title"] == "TaskProfile"


# -------------------------------------------------------------------- root


def test_help_and_version():
    proc = cdprctl("--help")
    assert proc.returncode == 0
    assert "run" in proc.stdout and "profiles" in proc.stdout
    proc = cdprctl("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"cdprctl {__version__}"


@pytest.mark.parametrize("args", [[], ["profiles"]])
def test_group_without_command_prints_its_help_and_exits_2(cli, args):
    code, out, err = cli(*args)
    assert code == 2
    assert err.startswith("Usage: cdprctl") and "Commands:" in err
    assert out == ""


@pytest.mark.parametrize("args", [["run", "--help"], ["profiles", "--help"], ["profiles", "show", "--help"]])
def test_command_help(cli, args):
    code, out, _ = cli(*args)
    assert code == 0 and "Usage:" in out


def test_help_does_not_load_the_heavy_modules():
    code = (
        "import sys\n"
        "from cdprctl.cli.app import run_app\n"
        "assert run_app(['--help']) == 0\n"
        "assert run_app(['run', '--help']) == 0\n"
        "print(sorted(m for m in ('numpy', 'cv2', 'canopen', 'scipy', 'mcap', 'cdprctl.runner.experiment',"
        " 'cdprctl.settings.config', 'cdprctl.settings.profiles') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"
