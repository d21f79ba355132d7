"""Run statuses a sweep adds to the loop's (converged, timeout, aborted)."""

from __future__ import annotations

#: A run that raised, or whose worker died: recorded, the sweep goes on.
FAILED = "failed"
#: A run not (or not completely) run yet: an interrupted sweep; resuming runs it.
PENDING = "pending"
