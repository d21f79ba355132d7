"""The garbage collector while a backend is connected: what was allocated before is out of its sight.

A full (generation 2) collection walks every tracked object with the
interpreter held: in a process that has loaded numpy, scipy, OpenCV and a
profile, and more so in one that has run many experiments (a test suite),
that is 10–250 ms during which no other thread runs — the CAN backend's
heartbeat and receive threads included, so a drive's heartbeat looks lost
and a period is missed. :func:`frozen_heap` moves every object that exists
when the loop starts into the collector's permanent generation
(``gc.freeze``), so the collections during the loop only walk what the loop
allocates; they are moved back when it ends (``gc.unfreeze``). The run and
the operator's commands hold it from the backend's creation (its connection
and configuration, with their SDO timeouts and heartbeat watch) to its
close, the loop included. Nothing is collected up front: garbage
that exists when the block starts waits until it ends.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["frozen_heap"]

_depth = 0


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Freeze the heap for the ``with`` block (re-entrant: the outermost block unfreezes)."""
    global _depth
    if _depth == 0:
        gc.freeze()
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0:
            gc.unfreeze()
