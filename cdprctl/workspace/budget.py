"""What a workspace map costs, known before it starts: poses, checks, memory and an estimated time.

:func:`map_budget` counts a map's poses from the grid and the orientation
set's *parameters* (an orientation set of 10⁸ axes is never built to be
counted), its checks (poses × perturbation samples for the maps that sample
them) and the memory it holds: the pose arrays and per-pose results it
keeps (:data:`BYTES_PER_POSE`) plus one block of poses under evaluation
(:data:`BLOCK_POSES` × samples × :data:`BYTES_PER_SAMPLE`; the maps are
evaluated block by block). :func:`check_budget` refuses (exit 2) a map over
``--max-checks`` or over :func:`memory_limit` before anything is allocated;
:func:`estimate_seconds` times a probe block and extrapolates. Every map
kind calls these.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from ..settings.profiles import OrientationSet
from .grid import Grid

__all__ = [
    "BLOCK_POSES",
    "BYTES_PER_POSE",
    "BYTES_PER_SAMPLE",
    "MapBudget",
    "check_budget",
    "estimate_seconds",
    "map_budget",
    "memory_limit",
    "orientation_count",
]

#: Poses evaluated at once (the block of :func:`cdprctl.workspace.maps.progress_evaluator`).
BLOCK_POSES = 1024
#: Memory kept per pose for the whole map: position and rotation (96 B), results and the worst
#: perturbation (≈ 300 B), the point's share of points.csv / workspace.ply being written.
BYTES_PER_POSE = 512
#: Working memory per pose and perturbation sample while a block is evaluated (the stability test's arrays).
BYTES_PER_SAMPLE = 1000
#: Ceiling of :func:`memory_limit` (bytes).
MAX_MEMORY_BYTES = 8 << 30


@dataclass(frozen=True)
class MapBudget:
    """A map's size: what :func:`check_budget` tests and the CLI prints."""

    positions: int
    orientations: int
    samples: int  #: perturbation samples per pose (0 for a map that samples none)

    @property
    def poses(self) -> int:
        """Positions × orientations."""
        return self.positions * self.orientations

    @property
    def checks(self) -> int:
        """Pose checks: poses, times the samples for a map that samples perturbations."""
        return self.poses * max(1, self.samples)

    @property
    def memory_bytes(self) -> int:
        """Memory the map holds at most (module doc)."""
        block = min(self.poses, BLOCK_POSES) * max(1, self.samples) * BYTES_PER_SAMPLE
        return self.poses * BYTES_PER_POSE + block

    def describe(self) -> str:
        """``N positions x M orientations [x S perturbation samples]``."""
        text = f"{self.positions} positions x {self.orientations} orientations"
        return text + (f" x {self.samples} perturbation samples" if self.samples else "")


def orientation_count(o: OrientationSet) -> int:
    """Rotations in the orientation set ``o`` (``1 + 2·axes·levels``, or 1 without rotation), without building it."""
    return 1 if o.max_rotation_deg <= 0.0 else 1 + 2 * o.axes * o.levels


def map_budget(grid: Grid, orientations: OrientationSet, samples: int) -> MapBudget:
    """The size of a map over ``grid`` × ``orientations`` with ``samples`` perturbation samples per pose (0: none)."""
    return MapBudget(math.prod(grid.shape), orientation_count(orientations), samples)


def memory_limit() -> int:
    """Largest memory a map may hold: half the machine's physical memory, at most :data:`MAX_MEMORY_BYTES`."""
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return MAX_MEMORY_BYTES
    return min(MAX_MEMORY_BYTES, physical // 2)


def _gib(n: float) -> str:
    return f"{n / (1 << 30):.3g} GiB"


def check_budget(b: MapBudget, max_checks: int, max_memory: int | None = None) -> None:
    """Refuse (InputError naming the option) a map of more than ``max_checks`` checks or ``max_memory`` bytes."""
    if b.checks > max_checks:
        raise InputError(
            f"{b.describe()} = {b.checks:.3g} checks, more than the limit {max_checks:.3g}; raise it with --max-checks N",
            field="--max-checks",
        )
    limit = memory_limit() if max_memory is None else max_memory
    if b.memory_bytes > limit:
        raise InputError(
            f"{b.describe()} would hold about {_gib(b.memory_bytes)} of memory, more than the limit {_gib(limit)} "
            "(half the machine's memory, at most 8 GiB): use a coarser grid or fewer orientations",
            field="--grid",
        )


def estimate_seconds(probe: Callable[[int], Any], b: MapBudget, probe_poses: int = 64) -> float:
    """Seconds the whole map should take: ``probe(n)`` evaluates ``n`` of its poses, timed and extrapolated.

    The first call of an evaluation pays one-off costs (imports, caches): a
    first probe of one pose absorbs them and is not counted.
    """
    n = max(1, min(probe_poses, b.poses))
    probe(1)
    t0 = time.perf_counter()
    probe(n)
    return (time.perf_counter() - t0) * b.poses / n
