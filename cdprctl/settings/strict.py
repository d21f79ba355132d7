"""Booleans are not numbers: a check that a validated model took no ``true``/``yes`` as a number.

Pydantic's lax mode reads ``True`` as ``1`` for an ``int`` field and ``1.0``
for a ``float`` one, and YAML reads ``yes`` as ``True``: ``dt_s: yes`` would
run with a 1 s period. :func:`boolean_as_number` walks the raw data beside
the model validated from it and finds such a value, wherever it lies
(adapter sections and lists included); the validating functions of
:mod:`cdprctl.settings.profiles` and :mod:`cdprctl.settings.config` refuse it.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

__all__ = ["boolean_as_number"]


def _children(value: Any) -> dict[Any, Any] | list[Any] | None:
    if isinstance(value, BaseModel):
        fields = type(value).model_fields
        out = {name: getattr(value, name) for name in fields}
        out.update({f.alias: getattr(value, name) for name, f in fields.items() if f.alias})
        return out
    if isinstance(value, dict):
        return value
    if isinstance(value, (list, tuple)):
        return list(value)
    tolist = getattr(value, "tolist", None)  # a numpy array
    return tolist() if callable(tolist) and not isinstance(value, (int, float)) else None


def boolean_as_number(raw: Any, value: Any, loc: tuple[Any, ...] = ()) -> tuple[Any, ...] | None:
    """The location of the first boolean in ``raw`` that became a number in ``value`` (validated from it), or None."""
    if isinstance(raw, bool):
        return loc if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    kids = _children(value)
    if isinstance(raw, dict) and isinstance(kids, dict):
        for k, v in raw.items():
            if k in kids:
                found = boolean_as_number(v, kids[k], (*loc, k))
                if found is not None:
                    return found
    elif isinstance(raw, (list, tuple)) and isinstance(kids, list) and len(kids) == len(raw):
        for i, (r, v) in enumerate(zip(raw, kids)):
            found = boolean_as_number(r, v, (*loc, i))
            if found is not None:
                return found
    return None
