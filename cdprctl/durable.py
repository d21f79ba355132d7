"""Making writes survive a power cut: a file written whole or not at all, and ``fsync`` of a folder.

A new or renamed file is only durable once the folder holding its name is
synced too; :func:`fsync_dir` does that. :func:`atomic_output` writes a file
through a synced temporary file and a rename (or another placing step).

Every failure to write (``ENOSPC``, ``EDQUOT``, ``EFBIG``, ``EIO``…) leaves
these functions as a :class:`~cdprctl.errors.StorageError` naming the file:
the operating system's error on a ``write`` or ``fsync`` names none.
:class:`OutputFile` does the same for a file written in place (the run log).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from .errors import StorageError

__all__ = ["OutputFile", "atomic_output", "fsync_dir", "write_error", "writing"]


def write_error(path: str | os.PathLike[str], exc: OSError) -> StorageError:
    """The :class:`StorageError` for a failure ``exc`` to write ``path``."""
    return StorageError(os.fspath(path), exc)


@contextlib.contextmanager
def writing(path: str | os.PathLike[str]) -> Iterator[None]:
    """A block that writes ``path`` in place (a figure, a table): its OSError becomes a StorageError naming it."""
    try:
        yield
    except OSError as exc:
        raise write_error(path, exc) from None


class OutputFile:
    """A binary file opened for writing whose write, flush, fsync and close failures name it (StorageError)."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = os.fspath(path)
        try:
            self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise write_error(self.path, exc) from None

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write ``data`` (buffered)."""
        try:
            return self._f.write(data)
        except OSError as exc:
            raise write_error(self.path, exc) from None

    def flush(self) -> None:
        """Flush the buffer to the operating system."""
        try:
            self._f.flush()
        except OSError as exc:
            raise write_error(self.path, exc) from None

    def fsync(self) -> None:
        """Flush, then ``fsync`` the file to its storage."""
        self.flush()
        try:
            os.fsync(self._f.fileno())
        except OSError as exc:
            raise write_error(self.path, exc) from None

    def tell(self) -> int:
        """The write position."""
        return self._f.tell()

    def fileno(self) -> int:
        """The file descriptor."""
        return self._f.fileno()

    @property
    def closed(self) -> bool:
        """Whether the file is closed."""
        return self._f.closed

    def close(self) -> None:
        """Close the file (flushing what is buffered); the file is closed even when the flush fails."""
        try:
            self._f.close()
        except OSError as exc:
            raise write_error(self.path, exc) from None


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
def atomic_output(
    path: Path, place: Callable[[Path, Path], None] | None = None, prefix: str | None = None
) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new content to; ``path`` is only touched when the block succeeds.

    The temporary file lies in ``path``'s folder, gets the permissions a plain
    ``open()`` would give, and is synced; then ``place(tmp, path)`` puts it
    there (``os.replace`` when None) and the folder is synced, so after a power cut
    ``path`` holds the old or the new content. On any failure the temporary
    file is removed and the error goes on; a failure to write, sync or
    rename is a :class:`~cdprctl.errors.StorageError` naming ``path``.
    """
    # a folder that does not exist or cannot be written to is the caller's to name (an OSError, unchanged)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=prefix or f".{path.name[:100]}.", suffix=".tmp")
    tmp = Path(name)
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes it 0600
            with os.fdopen(fd, "wb") as f:
                yield f
                f.flush()
                os.fsync(f.fileno())
            if place is None:
                os.replace(tmp, path)
        except OSError as exc:
            raise write_error(path, exc) from None
        if place is not None:
            place(tmp, path)  # its own errors (e.g. FileExistsError) are the caller's to interpret
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.unlink(missing_ok=True)  # a placing step that links leaves it behind
    try:
        fsync_dir(path.parent)
    except OSError as exc:
        raise write_error(path, exc) from None
