"""The one reader of a platform pose given on the command line: ``X,Y,Z,RX,RY,RZ`` (m, deg).

Every command that takes ``--pose`` (``workspace check``, ``hw goto``,
``hw set-lengths``) reads it here, so a pose one refuses the others refuse
too: six finite numbers, positions within :data:`MAX_COORD_M` and angles
within :data:`MAX_ANGLE_DEG`. Beyond them the numbers mean nothing for a
robot (a 1e308 m position makes the forward kinematics singular, a 1e308°
angle is a rotation no one can have meant).
"""

from __future__ import annotations

import math

from ..errors import InputError

__all__ = ["MAX_ANGLE_DEG", "MAX_COORD_M", "parse_pose_values"]

#: Largest position coordinate accepted (m), as for a workspace grid's bounds.
MAX_COORD_M = 1e3
#: Largest rotation-vector component accepted (deg).
MAX_ANGLE_DEG = 1e4


def parse_pose_values(text: str, field: str = "--pose") -> list[float]:
    """The six numbers of ``text`` (separated by commas or spaces); InputError naming ``field`` otherwise."""
    parts = [p.strip() for p in str(text).replace(" ", ",").split(",") if p.strip()]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise InputError(f"expected six finite numbers X,Y,Z,RX,RY,RZ (m, deg), got {text!r}", field=field)
    if max(map(abs, values[:3])) > MAX_COORD_M or max(map(abs, values[3:])) > MAX_ANGLE_DEG:
        raise InputError(
            f"out of range: positions within ±{MAX_COORD_M:g} m, angles within ±{MAX_ANGLE_DEG:g} deg, got {text!r}",
            field=field,
        )
    return values
