"""Bad input everywhere: a corpus of broken files and property-based fuzzing of profile loading.

Every bad input must give exit code 2, exactly one line on stderr naming the
file and the field, no traceback, and write nothing.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdprctl.cli.app import main
from cdprctl.errors import ProfileError
from cdprctl.settings.profiles import read_yaml, shipped_dir, validate

CORPUS = Path(__file__).parent / "corpus"
ENTRIES = sorted(p for p in CORPUS.glob("*.yaml"))


def _expectation(path: Path) -> tuple[str, str]:
    first = path.read_bytes().split(b"\n", 1)[0].decode("ascii")
    option, _, text = first.lstrip("# ").partition(": ")
    return option, text


def _assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_corpus_is_not_empty():
    assert len(ENTRIES) >= 22


@pytest.mark.parametrize("path", ENTRIES, ids=[p.stem for p in ENTRIES])
def test_corpus_entry_exits_2_with_one_line_and_writes_nothing(cli, monkeypatch, tmp_path, path):
    monkeypatch.delenv("CDPRCTL_DEBUG", raising=False)
    option, needle = _expectation(path)
    out = tmp_path / "out"
    code, stdout, err = cli("run", option, path, "--out", out)
    _assert_one_line_error(code, err, path.name, needle)
    assert not out.exists()
    assert stdout == ""


@pytest.mark.parametrize("case", ["missing", "directory"])
def test_missing_file_and_directory_as_profile(cli, tmp_path, case):
    target = tmp_path / "robot.yaml"
    if case == "directory":
        target.mkdir()
    code, _, err = cli("run", "--robot", target, "--out", tmp_path / "out")
    _assert_one_line_error(code, err, "robot.yaml", "no such file" if case == "missing" else "is a directory")
    assert not (tmp_path / "out").exists()


def test_output_folder_holding_a_run_is_not_overwritten(cli, tmp_path):
    out = tmp_path / "out"
    code, _, _ = cli("run", "--controller", "classic", "--out", out)
    assert code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = cli("run", "--controller", "tracking", "--out", out)
    _assert_one_line_error(code, err, "--out", "not empty")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


# ---------------------------------------------------------------- fuzzing

SHIPPED = {
    kind: yaml.safe_load((shipped_dir(kind) / f"{name}.yaml").read_text())
    for kind, name in (("robot", "acrobot"), ("task", "paper"), ("perturbation", "V2"))
}

leaf_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**30), 10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.floats(allow_nan=True), max_size=9),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


@st.composite
def mutated(draw, kind: str) -> Any:
    data = copy.deepcopy(SHIPPED[kind])
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        path = draw(st.sampled_from(paths))
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if not path:
            return draw(leaf_values) if action == "replace" else data
        parent = data
        for p in path[:-1]:
            parent = parent[p]
        key = path[-1]
        if action == "replace":
            parent[key] = draw(leaf_values)
        elif action == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=6))] = draw(leaf_values)
        else:
            parent.append(draw(leaf_values))
    return data


def _check(kind: str, data: Any, tmp_path: Path) -> None:
    path = tmp_path / f"fuzz-{kind}.yaml"
    try:
        path.write_text(yaml.dump(data, Dumper=DUMPER, allow_unicode=True))
    except (yaml.YAMLError, ValueError):
        return
    try:
        validate(kind, read_yaml(path), file=path)
    except ProfileError as exc:
        msg = str(exc)
        assert "\n" not in msg.strip()
        assert msg.startswith(str(path))


#: libyaml's safe dumper where PyYAML has it (5× faster than the Python one: 450 examples are dumped)
DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(data=mutated("robot"))
def test_fuzzed_robot_profiles_load_or_fail_cleanly(tmp_path, data):
    _check("robot", data, tmp_path)


@FUZZ
@given(data=mutated("task"))
def test_fuzzed_task_profiles_load_or_fail_cleanly(tmp_path, data):
    _check("task", data, tmp_path)


@FUZZ
@given(data=mutated("perturbation"))
def test_fuzzed_perturbation_profiles_load_or_fail_cleanly(tmp_path, data):
    _check("perturbation", data, tmp_path)


@FUZZ
@given(text=st.text(max_size=200))
def test_arbitrary_text_as_yaml_fails_cleanly(tmp_path, text):
    path = tmp_path / "text.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        validate("task", read_yaml(path), file=path)
    except ProfileError as exc:
        assert str(exc).startswith(str(path))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=mutated("task"))
def test_fuzzed_task_through_the_cli_is_one_line_exit_2_or_a_run(capsys, tmp_path_factory, data):
    tmp = tmp_path_factory.mktemp("cli")
    path = tmp / "task.yaml"
    try:
        path.write_text(yaml.safe_dump(data))
    except (yaml.YAMLError, ValueError):
        return
    out = tmp / "out"
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(["run", "--task", str(path), "--out", str(out)])
    _, err = capsys.readouterr()
    code = info.value.code or 0
    assert "Traceback" not in err
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and "task.yaml" in err
        assert not out.exists()
    else:
        assert code in (0, 1) and (out / "metrics.json").exists()


# ------------------------------------------------- the one YAML reader

HOSTILE_SCALARS = {
    "int-5000-digits": ("9" * 5000, "cannot read int value"),
    "int-tag-not-a-number": ("!!int abc", "cannot read int value"),
    "timestamp-not-a-date": ("!!timestamp not-a-date", "cannot read timestamp value"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE_SCALARS))
def test_a_scalar_whose_constructor_raises_is_malformed_yaml_with_its_line(tmp_path, case):
    text, needle = HOSTILE_SCALARS[case]
    path = tmp_path / "p.yaml"
    path.write_text(f"name: p\ninitial_pose:\n  rotation_deg: {text}\n", encoding="utf-8")
    with pytest.raises(ProfileError) as info:
        read_yaml(path)
    assert info.value.file == str(path)
    assert needle in str(info.value) and "line 3" in str(info.value)


@pytest.mark.parametrize("case", sorted(HOSTILE_SCALARS))
def test_hostile_scalars_are_one_line_exit_2_from_every_path(cli, baseline_config, tmp_path, case):
    text, needle = HOSTILE_SCALARS[case]
    pert = tmp_path / "pert.yaml"
    pert.write_text(f"name: p\ninitial_pose:\n  rotation_deg: {text}\n", encoding="utf-8")
    run_config = tmp_path / "config.yaml"
    run_config.write_text(baseline_config.replace("seed: 0\n", f"seed: {text}\n", 1), encoding="utf-8")
    assert run_config.read_text() != baseline_config
    for args, names in [
        (["run", "--perturbation", pert], "pert.yaml"),
        (["profiles", "validate", pert], "pert.yaml"),
        (["profiles", "show", pert], "pert.yaml"),
        (["run", "--config", run_config], "config.yaml"),
        (["profiles", "validate", run_config], "config.yaml"),
        (["sweep", "--set", f"task.stop.timeout_s={text}", "--seeds", "0"], "--set"),
    ]:
        out = tmp_path / "out"
        code, stdout, err = cli(*args, "--out", out) if args[0] in ("run", "sweep") else cli(*args)
        _assert_one_line_error(code, err, names, needle)
        assert not out.exists()


@pytest.fixture
def baseline_config() -> str:
    from cdprctl.settings.config import build

    return build(controller="classic").to_yaml()


def test_duplicate_keys_are_refused_naming_the_key_and_both_lines(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text(
        "name: r\nplatform:\n  mass_kg: 1.5\n  center_of_mass_m: [0, 0, 0]\n  mass_kg: 15\n", encoding="utf-8"
    )
    with pytest.raises(ProfileError) as info:
        read_yaml(path)
    assert "duplicate key 'mass_kg' (lines 3 and 5)" in str(info.value)
    path.write_text("stop: {threshold: 1}\nname: t\nstop: {threshold: 2}\n", encoding="utf-8")
    with pytest.raises(ProfileError, match="duplicate key 'stop' \\(lines 1 and 3\\)"):
        read_yaml(path)


def test_merge_keys_and_equal_keys_in_different_mappings_are_fine(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nover:\n  <<: *b\n  x: 3\nother: {x: 1}\n", encoding="utf-8")
    assert read_yaml(path) == {"base": {"x": 1, "y": 2}, "over": {"x": 3, "y": 2}, "other": {"x": 1}}


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom", "/dev/null"])
def test_a_device_as_profile_is_refused_at_once(cli, tmp_path, device):
    if not Path(device).exists():
        pytest.skip(f"no {device}")
    code, _, err = cli("run", "--robot", device, "--out", tmp_path / "out")
    _assert_one_line_error(code, err, device, "a device, not a regular file")
    code, _, err = cli("profiles", "validate", device)
    _assert_one_line_error(code, err, device, "not a regular file")


def test_a_file_over_the_size_cap_is_refused(cli, tmp_path):
    from cdprctl.settings.yamlio import MAX_FILE_BYTES

    big = tmp_path / "big.yaml"
    big.write_bytes(b"# " + b"x" * MAX_FILE_BYTES + b"\nname: p\n")
    code, _, err = cli("run", "--perturbation", big, "--out", tmp_path / "out")
    _assert_one_line_error(code, err, "big.yaml", "larger than")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--task", "{fifo}", "--out", "{out}"],
        ["profiles", "validate", "{fifo}"],
        ["run", "--config", "{fifo}", "--out", "{out}"],
    ],
)
def test_a_fifo_as_profile_is_refused_without_waiting_for_a_writer(tmp_path, argv):
    import os
    import subprocess
    import sys

    fifo = tmp_path / "task.yaml"
    os.mkfifo(fifo)
    args = [a.format(fifo=fifo, out=tmp_path / "out") for a in argv]
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.run([sys.executable, "-m", "cdprctl", *args], capture_output=True, text=True, timeout=60, env=env)
    _assert_one_line_error(proc.returncode, proc.stderr, "task.yaml", "a FIFO, not a regular file")
    assert not (tmp_path / "out").exists()


# ------------------------------------------- validate and run agree

AGREE = ["perturbation_rotation_over_180", "robot_coincident_exit_points", "robot_seven_cables"]


@pytest.mark.parametrize("stem", AGREE)
def test_profiles_validate_refuses_what_run_refuses(cli, stem):
    path = CORPUS / f"{stem}.yaml"
    _, needle = _expectation(path)
    code, out, err = cli("profiles", "validate", path)
    _assert_one_line_error(code, err, path.name, needle)
    assert out == ""


def test_a_hardware_section_needs_one_drive_per_cable(tmp_path):
    data = copy.deepcopy(SHIPPED["robot"])
    data["adapters"]["acrobot"]["drives"] = data["adapters"]["acrobot"]["drives"][:7]
    path = tmp_path / "r.yaml"
    with pytest.raises(ProfileError) as info:
        validate("robot", data, file=path)
    assert info.value.field == "adapters.acrobot.drives" and "7 drives for 8 cables" in str(info.value)
