"""The package list in pyproject.toml names every package folder, so a regular (non-editable) install is whole."""

import tomllib
from pathlib import Path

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
