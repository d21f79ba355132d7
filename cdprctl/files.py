"""Regular files only: every file cdprctl reads is opened through :func:`open_regular`.

A FIFO would block ``open()`` until a writer appears (forever, on a FIFO no
one writes), a device (``/dev/zero``) would be read without end. The file is
opened non-blocking, checked with ``fstat`` on the descriptor actually
opened (no window between a check and the open), and only then read. The
targets of writes are checked by :mod:`cdprctl.outputs`, with the same
:func:`special_kind` wording.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO

from .errors import InputError

__all__ = ["NotRegular", "open_regular", "read_regular_bytes", "read_regular_text", "special_kind"]


class NotRegular(InputError):
    """A path that is there but is not a regular file (a folder, a FIFO, a device, a socket)."""


def special_kind(mode: int) -> str | None:
    """What a file of ``mode`` is when it is not a regular file (``a FIFO``, ``a device``…); None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    return "a special file"


def open_regular(path: str | os.PathLike[str], *, field: str | None = None) -> BinaryIO:
    """``path`` opened for binary reading, refused at once (:class:`NotRegular`) when it is not a regular file.

    A missing file raises FileNotFoundError and other failures to open their
    OSError, unchanged: each caller words them (a missing log, a profile).
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        kind = special_kind(os.fstat(fd).st_mode)
        if kind is not None:
            raise NotRegular(f"is {kind}, not a regular file", file=os.fspath(path), field=field)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular_bytes(path: str | os.PathLike[str], *, field: str | None = None) -> bytes:
    """The content of the regular file ``path`` (:func:`open_regular`)."""
    with open_regular(path, field=field) as f:
        return f.read()


def read_regular_text(path: str | os.PathLike[str], *, field: str | None = None) -> str:
    """The UTF-8 text of the regular file ``path`` (UnicodeDecodeError when it is not UTF-8)."""
    return read_regular_bytes(Path(path), field=field).decode("utf-8")
