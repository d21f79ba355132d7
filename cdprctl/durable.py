"""Making writes survive a power cut: a file written whole or not at all, and ``fsync`` of a folder.

A new or renamed file is only durable once the folder holding its name is
synced too; :func:`fsync_dir` does that. :func:`atomic_output` writes a file
through a synced temporary file and a rename (or another placing step).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_output", "fsync_dir"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """``fsync`` the folder ``path``, so the names created, renamed or removed in it are on disk."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)  # read by setting and restoring it
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output(path: Path, place: Callable[[Path, Path], None] | None = None,
                  prefix: str | None = None) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new content to; ``path`` is only touched when the block succeeds.

    The temporary file lies in ``path``'s folder, gets the permissions a plain
    ``open()`` would give, and is synced; then ``place(tmp, path)`` puts it
    there (``os.replace`` when None) and the folder is synced, so after a power cut
    ``path`` holds the old or the new content. On any failure the temporary
    file is removed and the error goes on.
    """
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=prefix or f".{path.name}.", suffix=".tmp")
    tmp = Path(name)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes it 0600
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        (os.replace if place is None else place)(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.unlink(missing_ok=True)  # a placing step that links leaves it behind
    fsync_dir(path.parent)
