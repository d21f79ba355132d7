"""The poses a map covers: a grid of positions (``--grid``) times an orientation set (``--orientations``).

Orientation sets: a position belongs to a workspace when every orientation of
the set does (the paper's Fig. 5c: "up to ±30° rotation about any axis").
The set is the base orientation plus, for each of ``axes`` Fibonacci-sphere
axes ``u`` and each level ``k = 1…levels``, ``R(u, ±k·θ/levels)·R_base``:
both signs are listed explicitly (a Fibonacci sphere has no antipodal pairs,
so the opposite axes are not in it), ``1 + 2·axes·levels`` rotations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from ..errors import InputError
from ..geometry import se3
from ..settings.profiles import OrientationSet
from . import pointsets

DEFAULT_GRID = "-0.45:0.45:10,-0.45:0.45:10,0.05:1.05:11"
#: Largest grid coordinate accepted (m): beyond it an offset of a few cm is lost to rounding.
MAX_COORD_M = 1e3


@dataclass(frozen=True)
class Grid:
    """A regular grid of positions: per axis ``(start, stop, count)``, ends included."""

    axes: tuple[tuple[float, float, int], tuple[float, float, int], tuple[float, float, int]]

    def values(self) -> list[np.ndarray]:
        """The coordinates along x, y, z."""
        return [np.linspace(a, b, n) for a, b, n in self.axes]

    def positions(self) -> np.ndarray:
        """All positions (n×3), x slowest, z fastest."""
        g = np.meshgrid(*self.values(), indexing="ij")
        return np.stack([c.ravel() for c in g], axis=1)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Counts along x, y, z."""
        return tuple(n for _, _, n in self.axes)  # type: ignore[return-value]

    @property
    def cell_volume(self) -> float | None:
        """Volume of one grid cell (m³); None when an axis has a single value."""
        steps = [(b - a) / (n - 1) if n > 1 else 0.0 for a, b, n in self.axes]
        return None if 0.0 in steps else math.prod(steps)


def parse_grid(text: str, option: str = "--grid") -> Grid:
    """``x0:x1:n,y0:y1:n,z0:z1:n`` (m); empty or inverted ranges are InputErrors naming the option and axis."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise InputError(f"expected x0:x1:n,y0:y1:n,z0:z1:n (three ranges), got {text!r}", field=option)
    axes = []
    for name, part in zip("xyz", parts):
        bits = part.split(":")
        try:
            if len(bits) != 3:
                raise ValueError
            a, b, n = float(bits[0]), float(bits[1]), int(bits[2])
        except ValueError:
            raise InputError(f"{name}: expected start:stop:count, got {part!r}", field=option) from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise InputError(f"{name}: bounds must be finite numbers, got {part!r}", field=option)
        if max(abs(a), abs(b)) > MAX_COORD_M:
            raise InputError(f"{name}: bounds must be within ±{MAX_COORD_M:g} m, got {part!r}", field=option)
        if n < 1:
            raise InputError(f"{name}: empty range {part!r} (count must be at least 1)", field=option)
        if n > 1 and b < a:
            raise InputError(f"{name}: inverted range {part!r} (need start < stop)", field=option)
        if n > 1 and b == a:
            raise InputError(f"{name}: empty range {part!r} (start = stop with {n} points; use count 1)", field=option)
        axes.append((a, b, n))
    return Grid(tuple(axes))  # type: ignore[arg-type]


def parse_orientations(text: str, base: list[float] | None = None, option: str = "--orientations") -> OrientationSet:
    """``const`` or ``THETA_DEG[:AXES[:LEVELS]]`` as an :class:`OrientationSet`."""
    base = [0.0, 0.0, 0.0] if base is None else base
    if text.strip().lower() in ("const", "constant", "0"):
        return OrientationSet(max_rotation_deg=0.0, base_deg=base)
    bits = text.split(":")
    try:
        if not 1 <= len(bits) <= 3:
            raise ValueError
        theta = float(bits[0])
        axes = int(bits[1]) if len(bits) > 1 else 20
        levels = int(bits[2]) if len(bits) > 2 else 1
    except ValueError:
        raise InputError(f"expected 'const' or THETA_DEG[:AXES[:LEVELS]], got {text!r}", field=option) from None
    try:
        return OrientationSet(max_rotation_deg=theta, axes=axes, levels=levels, base_deg=base)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        raise InputError(f"{err['loc'][0]}: {err['msg']}", field=option) from None


def orientation_set(o: OrientationSet) -> np.ndarray:
    """The rotations of an orientation set (k×3×3), the base orientation first; ``R(u, −θ)`` is in it with ``R(u, θ)``."""
    R0 = se3.rotation_xyz(*(math.radians(v) for v in o.base_deg))
    out = [R0[None]]
    if o.max_rotation_deg > 0.0:
        axes = pointsets.fibonacci_sphere(o.axes)
        for k in range(1, o.levels + 1):
            angle = math.radians(o.max_rotation_deg) * k / o.levels
            out.append(pointsets.signed_axis_rotations(axes, angle) @ R0)
    return np.concatenate(out)
