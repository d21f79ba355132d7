"""Where a command may write and what it may replace: one set of rules for every output of cdprctl.

- **Checked before any work.** :func:`check_file_target` and
  :func:`check_folder_target` run before a backend connects or a
  computation starts. A path that cannot be written (a parent that is a file,
  a folder that cannot be written, ``/proc``, a name longer than the file
  system allows) is an :class:`~cdprctl.errors.InputError` (exit 2); a write
  that fails later (a full disk) stays a StorageError (exit 1).
- **Only what cdprctl wrote is replaced.** Each folder cdprctl writes into
  holds a manifest, :data:`MANIFEST`, naming the files it wrote there with
  their size and modification time. An existing output is refused without
  ``--force``; with it, only a file the manifest lists *as it was written*
  is replaced (a file the user edited, copied in or merely named like an
  output is not), and never anything under the shipped profiles, nor
  anything that is not a regular file (a FIFO, a device, a link).
- **Claimed atomically.** :func:`write_file` places a new file by a hard
  link, which fails when another process created it meanwhile, and updates
  the manifest under its lock; :func:`claim_folder` creates, locks (``flock``
  on the folder, held until the block ends, gone with the process) and
  checks a folder again under the lock. A folder inside a folder another
  cdprctl process holds (a run folder of a running sweep) is refused.
- **No leftovers.** A folder :func:`claim_folder` created is removed again
  when its block fails before anything was written in it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from .durable import atomic_output, write_error, writing
from .errors import CdprctlError, InputError
from .files import special_kind

__all__ = [
    "MANIFEST",
    "check_creatable",
    "check_file_target",
    "check_folder_target",
    "claim_folder",
    "folder_lock",
    "place_file",
    "record",
    "replacing",
    "write_file",
    "written_by_cdprctl",
]

#: The manifest file in each folder cdprctl writes into: ``{"files": {name: [size, mtime_ns]}}``.
MANIFEST = ".cdprctl-written"
#: Longest file name and path (bytes) where ``pathconf`` cannot say (Linux's NAME_MAX and PATH_MAX).
NAME_MAX, PATH_MAX = 255, 4096

#: Folders this process holds locked (a forked sweep worker inherits its parent's, and its lock).
_held: set[str] = set()


# ------------------------------------------------------------------ manifest


def _identity(path: Path) -> list[int] | None:
    """``[size, mtime_ns]`` of the regular file ``path``; None when it is missing or not a regular file."""
    try:
        st = os.lstat(path)
    except OSError:
        return None
    return None if special_kind(st.st_mode) else [st.st_size, st.st_mtime_ns]


def _parse(raw: bytes) -> dict[str, list[int]]:
    try:
        files = json.loads(raw.decode("utf-8")).get("files", {})
    except (ValueError, AttributeError):
        return {}  # a damaged manifest vouches for nothing
    return {str(k): v for k, v in files.items() if isinstance(v, list)} if isinstance(files, dict) else {}


def _read_manifest(folder: Path) -> dict[str, list[int]]:
    """The files the manifest of ``folder`` lists (empty when there is none or it is not a regular file)."""
    try:
        fd = os.open(folder / MANIFEST, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return {}
    try:
        if special_kind(os.fstat(fd).st_mode):
            return {}
        with os.fdopen(os.dup(fd), "rb") as f:
            return _parse(f.read())
    finally:
        os.close(fd)


@contextlib.contextmanager
def _manifest(folder: Path) -> Iterator[dict[str, list[int]]]:
    """The manifest of ``folder``, locked (``flock``) for the block and written back when the block changed it."""
    path = folder / MANIFEST
    flags = os.O_RDWR | os.O_CREAT | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        if special_kind(os.fstat(fd).st_mode):
            raise InputError("is not a regular file", file=path)
        fcntl.flock(fd, fcntl.LOCK_EX)
        with os.fdopen(os.dup(fd), "rb") as f:
            entries = _parse(f.read())
        before = dict(entries)
        yield entries
        if entries != before:
            payload = (
                json.dumps({"written_by": "cdprctl", "files": entries}, indent=1, sort_keys=True) + "\n"
            ).encode()
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, payload, 0)
                os.fsync(fd)
            except OSError as exc:
                raise write_error(path, exc) from None
    finally:
        os.close(fd)


def written_by_cdprctl(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a regular file its folder's manifest lists with its present size and modification time."""
    p = Path(path)
    ident = _identity(p)
    return ident is not None and _read_manifest(p.parent).get(p.name) == ident


def record(paths: Iterable[str | os.PathLike[str]]) -> None:
    """Enter the regular files ``paths`` (just written by cdprctl) in their folders' manifests."""
    by_folder: dict[Path, list[Path]] = {}
    for p in map(Path, paths):
        by_folder.setdefault(p.parent, []).append(p)
    for folder, files in by_folder.items():
        with _manifest(folder) as entries:
            for p in files:
                ident = _identity(p)
                if ident is not None:
                    entries[p.name] = ident


def _ours(entry: Path, listed: dict[str, list[int]], names: Iterable[str], vouched: Iterable[str] = ()) -> bool:
    """Whether the folder entry ``entry`` is a file cdprctl wrote: listed in the manifest as it is now, listed
    as being written (``[]``: a write cut short by a crash), a temporary file of a cut-short atomic write, or
    one of ``vouched`` (names the folder's owner, a sweep resuming its own run folder, answers for)."""
    ident = _identity(entry)
    if ident is None:
        return False
    mark = listed.get(entry.name)
    return mark == ident or mark == [] or entry.name in vouched or _own_leftover(entry.name, [*listed, *names])


def _own_leftover(name: str, names: Iterable[str]) -> bool:
    """Whether ``name`` is a temporary file of an atomic write of one of ``names`` that was cut short."""
    return name.endswith(".tmp") and any(name.startswith(f".{n[:100]}.") for n in names)


# ---------------------------------------------------------------- path checks


def _shipped_root() -> Path | None:
    try:
        from importlib import resources

        return Path(str(resources.files("cdprctl_profiles"))).resolve()
    except (ImportError, TypeError):  # pragma: no cover - the profiles package ships with cdprctl
        return None


def _refuse_shipped(path: Path, field: str | None) -> None:
    root = _shipped_root()
    if root is not None and (path.resolve() == root or root in path.resolve().parents):
        raise InputError("is a shipped profile: write to a file of your own", file=path, field=field)


def _reason(exc: OSError) -> str:
    if exc.errno == errno.ENOTDIR:
        return "a parent is not a folder"
    if exc.errno == errno.ENOENT:
        return "its folder does not exist"
    return exc.strerror or type(exc).__name__


def check_creatable(path: str | os.PathLike[str], *, field: str | None = "--out") -> None:
    """Refuse (InputError, exit 2) a path that cannot be written: a name too long, a parent that is not a folder,
    or a folder that cannot be written in (read-only, ``/proc``, no permission).

    The first folder of the path that exists is tried with a temporary file
    (removed at once): only the file system knows what it accepts.
    """
    path = Path(path)
    p = Path(os.path.abspath(path))
    if len(os.fsencode(str(p))) >= PATH_MAX:
        raise InputError(f"path longer than {PATH_MAX} bytes", file=path, field=field)
    base = p.parent
    while True:
        try:
            if os.path.isdir(base) or base == base.parent:
                break
            os.lstat(base)
        except FileNotFoundError:
            base = base.parent
            continue
        except OSError as exc:
            raise InputError(f"cannot be written ({_reason(exc)})", file=path, field=field) from None
        raise InputError(f"cannot be written ({base} is not a folder)", file=path, field=field)
    try:
        name_max = os.pathconf(base, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = NAME_MAX
    rel = p.relative_to(base)
    for part in rel.parts:
        if len(os.fsencode(part)) > name_max:
            raise InputError(f"cannot be written (a name longer than {name_max} bytes)", file=path, field=field)
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=".cdprctl-probe-")
    except OSError as exc:
        raise InputError(
            f"cannot be written (cannot write in {base}: {exc.strerror or exc})", file=path, field=field
        ) from None
    os.close(fd)
    os.unlink(probe)


def check_file_target(
    path: str | os.PathLike[str], *, force: bool, field: str | None = "--out", make_folder: bool = False
) -> None:
    """Refuse an output file that cannot be written, or that exists and may not be replaced.

    An existing file is replaced only with ``force``, only when it is a
    regular file cdprctl wrote (:func:`written_by_cdprctl`), and never
    under the shipped profiles. Its folder must exist, unless
    ``make_folder`` (the caller creates it: a report's ``--out``).
    """
    p = Path(path)
    _refuse_shipped(p, field)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        if not make_folder and not os.path.isdir(p.parent):
            check_creatable(p, field=field)  # a parent that is a file or cannot be made, named as such
            raise InputError("cannot be written (its folder does not exist)", file=p, field=field) from None
        check_creatable(p, field=field)
        return
    except OSError as exc:
        raise InputError(f"cannot be written ({_reason(exc)})", file=p, field=field) from None
    kind = special_kind(st.st_mode)
    if kind is not None:
        raise InputError(f"exists and is {kind}, not a regular file: it is never replaced", file=p, field=field)
    if not force:
        raise InputError("exists; use --force to replace it", file=p, field=field)
    if not written_by_cdprctl(p):
        raise InputError(
            f"exists and was not written by cdprctl (not in {MANIFEST} as it is now): --force replaces only "
            "cdprctl's own outputs",
            file=p,
            field=field,
        )
    check_creatable(p, field=field)


def place_file(tmp: Path, dst: Path, force: bool, field: str | None) -> None:
    """Put the finished ``tmp`` at ``dst`` and enter it in the manifest, both under the manifest's lock."""
    with _manifest(dst.parent) as entries:
        if force and os.path.lexists(dst):
            if entries.get(dst.name) != _identity(dst):
                raise InputError("was replaced meanwhile by a file cdprctl did not write", file=dst, field=field)
            os.replace(tmp, dst)
        else:
            try:
                os.link(tmp, dst)  # never replaces: FileExistsError when another process was first
            except FileExistsError:
                raise InputError(
                    "was created meanwhile by another process: nothing replaced", file=dst, field=field
                ) from None
            except OSError as exc:
                if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV):
                    raise
                if os.path.lexists(dst):  # a file system without hard links: check, then rename
                    raise InputError("was created meanwhile by another process", file=dst, field=field) from None
                os.replace(tmp, dst)
        ident = _identity(dst)
        if ident is not None:
            entries[dst.name] = ident


def write_file(path: str | os.PathLike[str], data: str | bytes, *, force: bool, field: str | None = "--out") -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically, under the rules of :func:`check_file_target`.

    Without ``force`` nothing is ever replaced, not even a file another
    process creates while this one writes. Returns the path.
    """
    p = Path(path)
    check_file_target(p, force=force, field=field)
    with atomic_output(p, place=lambda tmp, dst: place_file(tmp, dst, force, field)) as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
    return p


@contextlib.contextmanager
def replacing(path: str | os.PathLike[str], *, force: bool, field: str | None = "--out") -> Iterator[Path]:
    """A block that writes ``path`` in place (a figure): checked by :func:`check_file_target` first, its
    OSError a StorageError naming it, entered in the manifest once written."""
    p = Path(path)
    check_file_target(p, force=force, field=field)
    with writing(p):
        yield p
    record([p])


# --------------------------------------------------------------------- folders


def _locked_elsewhere(folder: Path) -> bool:
    """Whether another process holds ``folder``'s lock (:func:`folder_lock`)."""
    if os.path.realpath(folder) in _held:
        return False
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def _refuse_inside_held(path: Path, field: str | None) -> None:
    """Refuse a folder inside a cdprctl output folder that another process holds (a sweep's run folder)."""
    for parent in Path(os.path.abspath(path)).parents:
        if (parent / MANIFEST).is_file() or (parent / "sweep.json").is_file():
            if _locked_elsewhere(parent):
                raise InputError(
                    f"is inside {parent}, which another cdprctl process is writing (locked); wait for it to end",
                    file=path,
                    field=field,
                )


def check_folder_target(
    path: str | os.PathLike[str],
    *,
    force: bool,
    field: str | None = "--out",
    what: str = "folder",
    names: Iterable[str] = (),
    subfolders: bool = False,
    vouched: Iterable[str] = (),
) -> None:
    """Refuse an output folder that cannot be written, or that holds anything ``--force`` may not replace.

    A new or empty folder is fine; one with files needs ``force``, and then
    every file in it must be cdprctl's (:func:`written_by_cdprctl`, or the
    temporary file of a cut-short write of one of ``names``); a sub-folder,
    a link or a user's file is never removed. With ``subfolders``, a
    sub-folder is allowed when it passes the same check (the runs of an
    excitation, each claimed and cleared by its own command).
    """
    p = Path(path)
    _refuse_shipped(p, field)
    _refuse_inside_held(p, field)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        check_creatable(p, field=field)
        return
    except OSError as exc:
        raise InputError(f"cannot be written ({_reason(exc)})", file=p, field=field) from None
    if special_kind(st.st_mode) != "a folder":
        raise InputError("exists and is not a folder", file=p, field=field)
    if _locked_elsewhere(p):
        raise InputError(
            f"the {what} is in use by another cdprctl process (locked); wait for it to end or choose another --out",
            file=p,
            field=field,
        )
    entries = [e for e in p.iterdir() if e.name != MANIFEST]
    if entries and not force:
        raise InputError(
            f"{what} is not empty; use --force to replace the files cdprctl wrote in it", file=p, field=field
        )
    listed = _read_manifest(p)
    for e in sorted(entries):
        if subfolders and not e.is_symlink() and e.is_dir():
            check_folder_target(e, force=True, field=field, what=what, names=names)
            continue
        if not _ours(e, listed, names, vouched):
            raise InputError(
                f"holds {e.name}, which cdprctl did not write (not in {MANIFEST} as it is now): --force replaces "
                "only cdprctl's own files",
                file=p,
                field=field,
            )
    check_creatable(p / MANIFEST, field=field)


@contextlib.contextmanager
def folder_lock(path: Path, what: str = "run folder", field: str | None = "--out") -> Iterator[None]:
    """Hold an exclusive lock on the folder ``path`` (flock on the folder itself) for the block.

    A second cdprctl process writing into the same folder is refused with an
    InputError (exit 2) instead of mixing its files with this one's. The lock
    goes with the process: a killed writer leaves nothing to clean up.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError as exc:
        raise InputError(f"cannot open the {what}: {exc.strerror}", file=path, field=field) from None
    key = os.path.realpath(path)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(
                f"the {what} is in use by another cdprctl process (locked); wait for it to end or choose another --out",
                file=path,
                field=field,
            ) from None
        _held.add(key)
        try:
            yield
        finally:
            _held.discard(key)
    finally:
        os.close(fd)  # releases the lock


def _make_dirs(path: Path, field: str | None) -> list[Path]:
    """Create ``path`` and its missing parents; returns those created, outermost first."""
    missing = [q for q in [path, *path.parents] if not os.path.lexists(q)]
    created: list[Path] = []
    for q in reversed(missing):
        try:
            q.mkdir()
        except FileExistsError:
            continue  # another process made it meanwhile: the lock decides who writes
        except OSError as exc:
            _remove_empty(created)
            raise InputError(f"cannot be written ({exc.strerror or exc})", file=path, field=field) from None
        created.append(q)
    return created


def _remove_empty(created: list[Path]) -> None:
    for q in reversed(created):
        with contextlib.suppress(OSError):
            (q / MANIFEST).unlink(missing_ok=True)
            q.rmdir()


def _clear(path: Path, names: tuple[str, ...], vouched: Iterable[str]) -> None:
    """Remove cdprctl's files from ``path`` (checked by :func:`check_folder_target`), then list ``names`` as
    being written: a crash before the block's end leaves files the next ``--force`` knows as cdprctl's."""
    with _manifest(path) as entries:
        listed = dict(entries)
        for e in list(path.iterdir()):
            if e.name != MANIFEST and _ours(e, listed, names, vouched):
                e.unlink()
        entries.clear()
        entries.update({n: [] for n in names})


def _record_new(path: Path) -> None:
    """Enter every regular file in ``path`` in its manifest (the block of :func:`claim_folder` wrote them)."""
    with _manifest(path) as entries:
        for name in [n for n, mark in entries.items() if mark == []]:
            del entries[name]
        for e in path.iterdir():
            ident = _identity(e)
            if e.name != MANIFEST and not e.name.endswith(".tmp") and ident is not None:
                entries[e.name] = ident


@contextlib.contextmanager
def claim_folder(
    path: str | os.PathLike[str],
    *,
    force: bool,
    field: str | None = "--out",
    what: str = "folder",
    names: Iterable[str] = (),
    vouched: Iterable[str] = (),
) -> Iterator[Path]:
    """Create and lock the output folder ``path`` for the block, check it again under the lock, clear cdprctl's
    earlier files from it; the files written in it during the block are entered in its manifest at the end.

    When the block fails and the folder holds nothing, the folders this call
    created are removed again (a full disk leaves no empty run folder).
    """
    p = Path(path)
    names = tuple(names)
    created = _make_dirs(p, field)
    try:
        with folder_lock(p, what, field):
            try:
                check_folder_target(p, force=force, field=field, what=what, names=names, vouched=vouched)
                _clear(p, names, vouched)
                yield p
            except BaseException:
                if _holds_files(p):
                    created = []
                    with contextlib.suppress(OSError, CdprctlError):  # the block's own error is the one to report
                        _record_new(p)
                raise
            if _holds_files(p):
                _record_new(p)
            else:
                (p / MANIFEST).unlink(missing_ok=True)
    except BaseException:
        _remove_empty(created)
        raise


def _holds_files(path: Path) -> bool:
    try:
        return any(e.name != MANIFEST for e in path.iterdir())
    except OSError:
        return True
