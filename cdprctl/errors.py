"""One exception tree for cdprctl; the CLI maps it to messages and exit codes."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import ValidationError


class CdprctlError(Exception):
    """Base of every error cdprctl raises on purpose."""

    exit_code = 1


class InputError(CdprctlError):
    """Bad input: usage, a profile, a file. Exit code 2, nothing written.

    The message reads ``FILE: FIELD: what is wrong`` where a file and a field
    are known.
    """

    exit_code = 2

    def __init__(self, message: str, *, file: str | Path | None = None, field: str | None = None):
        self.file = str(file) if file is not None else None
        self.field = field
        self.detail = message
        parts = [p for p in (self.file, field) if p]
        # one line, whatever the input held (a key or value with a newline)
        super().__init__(": ".join(parts + [message]).replace("\r", "\\r").replace("\n", "\\n"))


class ProfileError(InputError):
    """A profile that does not load: unknown name, malformed YAML, schema violation."""


def format_loc(loc: tuple[Any, ...]) -> str:
    """Dotted field path from a pydantic error location (list indices as [i])."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            text = str(part)
            if not text.isprintable() or not text:  # a key with a newline must not break the one-line error
                text = repr(text)
            out += ("." if out else "") + text
    return out or "(top level)"


def validation_error(exc: ValidationError, file: str | Path | None, prefix: tuple[Any, ...] = ()) -> ProfileError:
    """The first error of a pydantic ValidationError as one ProfileError line (with a count of the rest)."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    msg = first["msg"]
    if first["type"] == "missing":
        msg = "required field is missing"
    elif first["type"] == "extra_forbidden":
        msg = "unknown field"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return ProfileError(msg + more, file=file, field=format_loc(prefix + tuple(first["loc"])))


class AdapterError(CdprctlError):
    """A backend could not be found, configured or connected."""

    exit_code = 2


class StorageError(CdprctlError):
    """An output could not be written: disk full, quota, file too large, read-only or failing storage.

    Exit code 1 (the command ended badly; its input was fine). The message
    names the file, which the operating system's error often does not.
    """

    def __init__(self, path: str | Path, exc: OSError):
        self.path = str(path)
        self.errno = exc.errno
        reason = exc.strerror or str(exc) or type(exc).__name__
        super().__init__(f"{self.path}: cannot write: {reason}".replace("\r", "\\r").replace("\n", "\\n"))


class SafetyStop(CdprctlError):
    """Raised inside the run loop to end the experiment with a safe stop.

    The loop catches it, stops the winches and records ``reason`` as the
    run's stop reason (status ``aborted``).
    """

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


class Interrupted(BaseException):
    """A signal (SIGTERM, SIGHUP) asked the run to end; handled like Ctrl-C (a safe stop, exit 130).

    A ``BaseException``, as ``KeyboardInterrupt`` is, so that code catching
    ``Exception`` does not swallow it.
    """

    def __init__(self, signal_name: str):
        self.signal_name = signal_name
        super().__init__(f"interrupted by {signal_name}")
