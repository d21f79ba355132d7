"""Resolved run configurations as flat ``dotted.key -> value`` maps, and what differs between several.

Lists of numbers stay one value (a pose, a list of exit points), so that a
changed pose shows as one key; mappings are walked into.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from ..errors import InputError

__all__ = ["MISSING", "differing", "flatten", "read_flat"]

#: The value shown for a key one configuration does not have.
MISSING = "(absent)"


def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; non-mapping values (lists included) are leaves."""
    if not isinstance(data, Mapping):
        return {prefix: data} if prefix else {}
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, name))
        else:
            out[name] = value
    return out


def read_flat(path: Path) -> dict[str, Any]:
    """The flattened content of a YAML file (a run's ``config.yaml``); InputError naming it when unreadable."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"cannot read: {' '.join(str(exc).split())}", file=path) from None
    if not isinstance(data, Mapping):
        raise InputError("is not a mapping", file=path)
    return flatten(data)


def differing(configs: Sequence[Mapping[str, Any]], ignore: Sequence[str] = ()) -> list[str]:
    """Dotted keys whose value is not the same in every config (a key missing from some counts), sorted.

    A key listed in ``ignore``, or under one (``"a"`` ignores ``"a.b"``), is left out.
    """
    keys = sorted({k for c in configs for k in c})

    def ignored(k: str) -> bool:
        return any(k == i or k.startswith(i + ".") for i in ignore)

    out = []
    for k in keys:
        if ignored(k):
            continue
        values = [c.get(k, MISSING) for c in configs]
        if any(v != values[0] for v in values[1:]):
            out.append(k)
    return out
