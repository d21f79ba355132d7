"""The robot as Foxglove draws it: the platform and its cables, coloured by tension (``/scene``).

One ``foxglove.SceneUpdate`` every :data:`SCENE_PERIOD_S` (every second
control period at the paper's 50 ms, every period when a period is longer),
in the base frame: entity
``platform`` (a box the platform's size at the true pose) and entity
``cables`` (one line per cable from its exit point to its anchor point, each
coloured from green, slack or no tension, through yellow to red at
``cables.tension_max_n``). :class:`ScenePublisher` publishes it at the end of
those periods on plants that know the tensions (elastic, dynamic), in ``sim``
and ``hil`` alike. 10 Hz is for a person watching Foxglove's 3D panel: the
cables' colours change over seconds, the drawn box is at most one period
behind the true pose (a paper run's platform moves at most 16 mm in 0.1 s,
classic's start; tracking's 5 mm) and ``/tf`` moves the platform frame every
period. Drawn every period it was the largest message of the log (2.6 kB,
three times ``/sim/truth``) and 60–70 µs of each elastic run-loop step.

:func:`scene_update` writes the message out as plain JSON data. The publisher
writes the same bytes (``orjson``'s of :func:`scene_update`) from a
:class:`SceneMessage`: the message's text with every number that changes from
one period to the next left as a slot, made once per pattern of slack, graded
and red (at or above the maximum) cables, and filled with one ``orjson`` serialisation of those
numbers (about half the cost of building and serialising the dicts).
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from cdprctl.geometry import se3
from cdprctl.runlog.schemas import SCENE_UPDATE_SCHEMA

if TYPE_CHECKING:
    from .plant import SimPlant

#: the robot drawn for Foxglove's 3D panel (foxglove.SceneUpdate), plants with tensions only
SCENE_TOPIC = "/scene"

#: the drawing's period (s): every ``round(SCENE_PERIOD_S / Δt)``-th control period, at least every one
SCENE_PERIOD_S = 0.1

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


#: the primitive lists of a foxglove.SceneEntity, in the order the message has them
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def _entity(timestamp: Any, entity_id: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": timestamp,
        "frame_id": "base",
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for kind in _PRIMITIVES:
        entity[kind] = primitives.get(kind, [])
    return entity


def _assemble(
    timestamps: tuple[Any, Any],
    position: list[Any],
    orientation: list[Any],
    exits: list[list[Any]],
    anchors: list[list[Any]],
    colours: list[tuple[Any, Any, Any, Any]],
) -> dict[str, Any]:
    """The message from its values: the two entities' timestamps, the box's position and xyzw orientation,
    each cable's exit and anchor point (base frame) and its RGBA (each line's two points have it)."""
    box = {
        "pose": {"position": dict(zip("xyz", position)), "orientation": dict(zip("xyzw", orientation))},
        "size": dict(zip("xyz", PLATFORM_SIZE_M)),
        "color": {"r": 0.2, "g": 0.4, "b": 0.9, "a": 0.8},
    }
    points, rgba = [], []
    for (ax, ay, az), (bx, by, bz), (r, g, bl, al) in zip(exits, anchors, colours):
        points += [{"x": ax, "y": ay, "z": az}, {"x": bx, "y": by, "z": bz}]
        rgba += [{"r": r, "g": g, "b": bl, "a": al}] * 2
    line = {
        "type": 2,  # LINE_LIST: a segment per pair of points
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "thickness": 3.0,
        "scale_invariant": True,
        "points": points,
        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
        "colors": rgba,
        "indices": [],
    }
    return {
        "deletions": [],
        "entities": [_entity(timestamps[0], "platform", cubes=[box]), _entity(timestamps[1], "cables", lines=[line])],
    }


def scene_update(
    t: float,
    bTp: np.ndarray,
    exit_points: np.ndarray,
    anchor_points: np.ndarray,
    tensions: np.ndarray,
    tension_max: float,
) -> dict[str, Any]:
    """The ``foxglove.SceneUpdate`` message of the robot at time ``t`` (pose ``bTp``, tensions in N)."""
    anchors_b = anchor_points.dot(bTp[:3, :3].T) + bTp[:3, 3]
    return _assemble(
        (_time(t), _time(t)),
        bTp[:3, 3].tolist(),
        se3.quaternion_xyzw(bTp[:3, :3]),
        np.asarray(exit_points, dtype=float).tolist(),
        anchors_b.tolist(),
        [tension_colour(tau, tension_max) for tau in tensions.tolist()],
    )


#: a cable's colour in a :class:`SceneMessage` template: slack (grey), at or above the maximum (red), between
_SLACK, _RED, _GRADED = 0, 1, 2


class SceneMessage:
    """The ``foxglove.SceneUpdate`` of one robot as ``orjson`` writes :func:`scene_update`'s, made fast.

    The message's text is made once per pattern of cable colours (slack, red at or above ``tension_max``,
    graded in between) with a ``%b`` slot for every number that changes (timestamps, the box's pose, the
    anchor points, the graded cables' red and green); :meth:`build` fills the slots with the numbers'
    ``orjson`` text, so they read as they would in the dicts (one ``orjson`` float and integer writer).
    """

    def __init__(self, exit_points: np.ndarray, anchor_points: np.ndarray, tension_max: float):
        self.exits = np.asarray(exit_points, dtype=float).tolist()
        self.anchors = np.asarray(anchor_points, dtype=float)
        self.tension_max = float(tension_max)
        self._templates: dict[tuple[int, ...], bytes] = {}

    def _template(self, pattern: tuple[int, ...]) -> bytes:
        """The message's text for one colour pattern, its changing numbers as ``%b`` slots in writing order."""
        slots: list[str] = []

        def slot() -> str:
            slots.append(f"@slot{len(slots)}@")
            return slots[-1]

        stamps = ({"sec": slot(), "nsec": slot()},)
        position, orientation = [slot() for _ in range(3)], [slot() for _ in range(4)]
        stamps += ({"sec": slot(), "nsec": slot()},)
        anchors = [[slot(), slot(), slot()] for _ in self.exits]
        order = list(range(len(slots)))  # the slots as build() fills them
        colours: list[tuple[Any, Any, Any, Any]] = []
        for kind in pattern:
            if kind == _SLACK:
                colours.append(SLACK_RGBA)
            elif kind == _RED:
                colours.append(tension_colour(self.tension_max, self.tension_max))
            else:
                colours.append((slot(), slot(), 0.0, 1.0))
                order += [len(slots) - 2, len(slots) - 1] * 2  # each of the line's two points has the colour
        text = orjson.dumps(_assemble(stamps, position, orientation, self.exits, anchors, colours))
        written = [int(m) for m in re.findall(rb'"@slot(\d+)@"', text)]
        if written != order:
            raise AssertionError("the message writes its numbers in another order than build() fills them")
        return re.sub(rb'"@slot\d+@"', b"%b", text.replace(b"%", b"%%"))

    def build(self, t: float, bTp: np.ndarray, tensions: np.ndarray) -> bytes:
        """The message's ``orjson`` text at time ``t``: the platform at ``bTp``, the cables at ``tensions`` (N)."""
        rows = bTp.tolist()
        ns = max(0, round(t * 1e9))
        sec, nsec = ns // 1_000_000_000, ns % 1_000_000_000
        # the same expression as scene_update's: the same floats
        anchors_b = self.anchors.dot(bTp[:3, :3].T) + bTp[:3, 3]
        numbers: list[float | int] = [sec, nsec, rows[0][3], rows[1][3], rows[2][3]]
        numbers += se3.quaternion_from_rows(rows)
        numbers += (sec, nsec)
        numbers += anchors_b.ravel().tolist()
        pattern = []
        tension_max = self.tension_max
        for tau in tensions.tolist():
            # tension_colour's operations (min(1.0, v) is v below 1, else 1.0)
            if not tau > 0.0:
                pattern.append(_SLACK)
                continue
            x = tau / tension_max
            if x < 1.0:
                r, g = 2.0 * x, 2.0 * (1.0 - x)
                r, g = r if r < 1.0 else 1.0, g if g < 1.0 else 1.0
                numbers += (r, g, r, g)  # the line's two points
                pattern.append(_GRADED)
            else:
                pattern.append(_RED)
        key = tuple(pattern)
        template = self._templates.get(key)
        if template is None:
            if len(self._templates) >= 512:  # (of the 3⁸ patterns a run sees a few)
                self._templates.clear()
            template = self._templates[key] = self._template(key)
        return template % tuple(orjson.dumps(numbers)[1:-1].split(b","))


class ScenePublisher:
    """Draws the plant on ``/scene`` at the end of every :attr:`every`-th control period (the log's tick, the
    first one included), where it knows the tensions; on rigid cables it adds nothing to the log."""

    def __init__(self, plant: SimPlant, tension_max_n: float):
        self.plant, self.tension_max = plant, tension_max_n
        self._topic: Any = None
        self._message = SceneMessage(plant.cables.a, plant.cables.b, tension_max_n)
        #: the drawing's period in control periods (:data:`SCENE_PERIOD_S`)
        self.every = max(1, round(SCENE_PERIOD_S / plant.control_dt))
        self._ticks = 0

    def attach_log(self, log: Any) -> None:
        """Register ``/scene`` and the per-period drawing, on plants that know the tensions."""
        if self.plant.elastic:
            self._topic = log.add_channel(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA)
            log.every_tick(self._draw)

    def _draw(self) -> None:
        tick, self._ticks = self._ticks, self._ticks + 1
        if tick % self.every:
            return
        p = self.plant
        taus = p.platform.tensions
        if taus is not None:
            # the message's text as it is (an orjson.Fragment is written unchanged)
            self._topic.publish(p.t, orjson.Fragment(self._message.build(p.t, p.bTp, taus)))
