"""Making writes survive a power cut: ``fsync`` of a folder (a file's own ``fsync`` is :func:`os.fsync`).

A new or renamed file is only durable once the folder holding its name is
synced too; :func:`fsync_dir` does that.
"""

from __future__ import annotations

import os

__all__ = ["fsync_dir"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """``fsync`` the folder ``path``, so the names created, renamed or removed in it are on disk."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
