"""The package list in pyproject.toml names every package folder, so a regular (non-editable) install is whole."""

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _package_folders() -> set[str]:
    """Dotted names of every folder holding an ``__init__.py``, under the installed names of pyproject's package-dir."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    found = set()
    for name, folder in meta["tool"]["setuptools"]["package-dir"].items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base).parts
            found.add(".".join((name, *rel)))
    return found


def test_every_package_folder_is_listed_for_installation():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(meta["tool"]["setuptools"]["packages"])
    assert _package_folders() - listed == set()
    assert listed - _package_folders() == set()  # nothing listed that no longer exists


@pytest.mark.slow
def test_the_wheel_a_worker_installs_holds_everything_a_run_needs(tmp_path):
    """docs/distributed.md's path for workers: one command builds the wheel, the wheel alone (outside this
    checkout) runs a simulated experiment with its shipped profiles."""
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "dist").glob("cdprctl-*.whl")
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
        check=True,
        capture_output=True,
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("CDPRCTL_DEBUG", None)
    where = subprocess.run(
        [
            sys.executable,
            "-c",
            "import cdprctl, cdprctl_adapters, cdprctl_profiles as p; print(cdprctl.__file__, p.__file__)",
        ],
        cwd=tmp_path,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    assert all(Path(f).is_relative_to(site) for f in where), where  # the wheel's files, not this checkout's
    run = subprocess.run(
        [sys.executable, "-m", "cdprctl", "run", "--controller", "classic", "--out", str(tmp_path / "run")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert {"log.mcap", "metrics.json", "config.yaml"} <= {p.name for p in (tmp_path / "run").iterdir()}
