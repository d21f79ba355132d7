"""Compatibility names for code that still imports ``cdprctl.mcaplog``; the log lives in :mod:`cdprctl.runlog`."""

from __future__ import annotations

from .runlog import (
    CONFIG_ATTACHMENT,
    CONFIG_METADATA,
    CONTROL_SCHEMA,
    ESTIMATE_SCHEMA,
    FRAME_TRANSFORMS_SCHEMA,
    LOG_LEVELS,
    LOG_SCHEMA,
    RUN_METADATA,
    TRUTH_SCHEMA,
    RunLog,
    pose,
    read_config,
    read_messages,
)

__all__ = [
    "CONFIG_ATTACHMENT",
    "CONFIG_METADATA",
    "CONTROL_SCHEMA",
    "ESTIMATE_SCHEMA",
    "FRAME_TRANSFORMS_SCHEMA",
    "LOG_LEVELS",
    "LOG_SCHEMA",
    "RUN_METADATA",
    "TRUTH_SCHEMA",
    "RunLog",
    "pose",
    "read_config",
    "read_messages",
]
