"""The robot as Foxglove draws it: the platform and its cables, coloured by tension (``/scene``).

One ``foxglove.SceneUpdate`` per control period, in the base frame: entity
``platform`` (a box the platform's size at the true pose) and entity
``cables`` (one line per cable from its exit point to its anchor point, each
coloured from green, slack or no tension, through yellow to red at
``cables.tension_max_n``). :class:`ScenePublisher` publishes it at the end of
each period on plants that know the tensions (elastic, dynamic), in ``sim``
and ``hil`` alike.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from cdprctl.geometry import se3
from cdprctl.runlog.schemas import SCENE_UPDATE_SCHEMA

if TYPE_CHECKING:
    from .plant import SimPlant

#: the robot drawn for Foxglove's 3D panel (foxglove.SceneUpdate), plants with tensions only
SCENE_TOPIC = "/scene"

#: the platform's drawn box (m): ACROBOT's 0.10 × 0.10 × 0.07 m
PLATFORM_SIZE_M = (0.10, 0.10, 0.07)
#: colour of a slack cable (grey: it transmits nothing)
SLACK_RGBA = (0.6, 0.6, 0.6, 1.0)


def tension_colour(tension: float, tension_max: float) -> tuple[float, float, float, float]:
    """RGBA of a cable at ``tension`` (N): grey when slack, green → yellow → red up to ``tension_max``."""
    if not tension > 0.0:
        return SLACK_RGBA
    x = min(1.0, tension / tension_max)
    return (min(1.0, 2.0 * x), min(1.0, 2.0 * (1.0 - x)), 0.0, 1.0)


def _time(t: float) -> dict[str, int]:
    ns = max(0, round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _point(p: np.ndarray) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _entity(t: float, entity_id: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": _time(t),
        "frame_id": "base",
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.get(kind, [])
    return entity


def scene_update(
    t: float,
    bTp: np.ndarray,
    exit_points: np.ndarray,
    anchor_points: np.ndarray,
    tensions: np.ndarray,
    tension_max: float,
) -> dict[str, Any]:
    """The ``foxglove.SceneUpdate`` message of the robot at time ``t`` (pose ``bTp``, tensions in N)."""
    x, y, z, w = se3.quaternion_xyzw(bTp[:3, :3])
    box = {
        "pose": {"position": _point(bTp[:3, 3]), "orientation": {"x": x, "y": y, "z": z, "w": w}},
        "size": dict(zip("xyz", PLATFORM_SIZE_M)),
        "color": {"r": 0.2, "g": 0.4, "b": 0.9, "a": 0.8},
    }
    anchors_b = anchor_points.dot(bTp[:3, :3].T) + bTp[:3, 3]
    points, colours = [], []
    # (lists of floats: one conversion per array instead of three float() per point)
    for (ax, ay, az), (bx, by, bz), tau in zip(exit_points.tolist(), anchors_b.tolist(), tensions.tolist()):
        points += [{"x": ax, "y": ay, "z": az}, {"x": bx, "y": by, "z": bz}]
        r, g, bl, al = tension_colour(tau, tension_max)
        colours += [{"r": r, "g": g, "b": bl, "a": al}] * 2
    line = {
        "type": 2,  # LINE_LIST: a segment per pair of points
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "thickness": 3.0,
        "scale_invariant": True,
        "points": points,
        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
        "colors": colours,
        "indices": [],
    }
    return {
        "deletions": [],
        "entities": [_entity(t, "platform", cubes=[box]), _entity(t, "cables", lines=[line])],
    }


class ScenePublisher:
    """Draws the plant on ``/scene`` at the end of every control period (the log's tick), where it knows the
    tensions; on rigid cables it adds nothing to the log."""

    def __init__(self, plant: SimPlant, tension_max_n: float):
        self.plant, self.tension_max = plant, tension_max_n
        self._topic: Any = None

    def attach_log(self, log: Any) -> None:
        """Register ``/scene`` and the per-period drawing, on plants that know the tensions."""
        if self.plant.elastic:
            self._topic = log.add_channel(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA)
            log.every_tick(self._draw)

    def _draw(self) -> None:
        p = self.plant
        taus = p.platform.tensions
        if taus is not None:
            self._topic.publish(p.t, scene_update(p.t, p.bTp, p.cables.a, p.cables.b, taus, self.tension_max))
