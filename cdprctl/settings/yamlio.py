"""The one YAML reader of cdprctl: profiles, run configs and ``--set`` values all go through it.

It reads only regular files of at most :data:`MAX_FILE_BYTES` (a FIFO or a
device is refused at once, never read), parses with the safe loader, refuses
duplicate keys (naming the key and both lines), and turns every failure of a
scalar constructor (a 5000-digit integer, ``!!int abc``, ``!!timestamp`` of a
non-date) into a :class:`~cdprctl.errors.ProfileError` naming the file and the
line, like any other malformed YAML.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.constructor import ConstructorError

from ..errors import ProfileError
from ..files import NotRegular, open_regular

#: Largest YAML file read (bytes). The shipped robot profile is about 6 kB, a run's config.yaml about 10 kB.
MAX_FILE_BYTES = 1 << 20

# libyaml's safe loader and dumper where PyYAML has them: the same documents, 5-8x faster
_BaseLoader: Any = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
SafeDumper: Any = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

_MERGE_TAG = "tag:yaml.org,2002:merge"


class StrictLoader(_BaseLoader):  # type: ignore[misc]
    """The safe loader, refusing duplicate mapping keys and reporting constructor failures as YAML errors."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        """Construct one node; a non-YAML exception of a constructor becomes a ConstructorError at the node."""
        try:
            return super().construct_object(node, deep=deep)
        except yaml.YAMLError:
            raise
        except Exception as exc:  # noqa: BLE001 - int('9' * 5000), a timestamp that is no date, ...
            what = node.tag.rpartition(":")[2] or "value"
            raise ConstructorError(None, None, f"cannot read {what} value: {exc}", node.start_mark) from None

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> Any:
        """Construct a mapping whose keys are all different (merge keys ``<<`` aside)."""
        if isinstance(node, yaml.MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    seen = key in first_line
                except TypeError:  # unhashable: the base constructor reports it
                    continue
                line = key_node.start_mark.line + 1
                if seen:
                    raise ConstructorError(
                        None, None, f"duplicate key '{key}' (lines {first_line[key]} and {line})", None
                    )
                first_line[key] = line
        return super().construct_mapping(node, deep=deep)


def _yaml_message(exc: yaml.YAMLError) -> str:
    def at(mark: Any) -> str:
        return f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""

    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    context = getattr(exc, "context", None)
    text = f"{problem}{at(getattr(exc, 'problem_mark', None))}"
    if context:
        text = f"{context}{at(getattr(exc, 'context_mark', None))}: {text}"
    return text


def parse_yaml(text: str, *, file: str | Path | None = None, field: str | None = None) -> Any:
    """Parse YAML text strictly; any failure is a ProfileError ``malformed YAML: ...`` naming file/field and line."""
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - a safe loader
    except yaml.YAMLError as exc:
        raise ProfileError(f"malformed YAML: {_yaml_message(exc)}", file=file, field=field) from None
    except RecursionError:
        raise ProfileError("malformed YAML: nested too deeply", file=file, field=field) from None


def read_text(path: Path, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of a regular file of at most ``max_bytes``; anything else is a ProfileError.

    The file is opened non-blocking and checked before reading, so a FIFO, a
    device (``/dev/zero``, ``/dev/urandom``) or a socket is refused at once.
    """
    try:
        f = open_regular(path)
    except FileNotFoundError:
        raise ProfileError("no such file", file=path) from None
    except IsADirectoryError:
        raise ProfileError("is a directory, not a profile file", file=path) from None
    except NotRegular as exc:
        detail = "is a directory, not a profile file" if exc.detail.startswith("is a folder") else exc.detail
        raise ProfileError(detail, file=path) from None
    except OSError as exc:
        raise ProfileError(f"cannot read: {exc.strerror or exc}", file=path) from None
    try:
        with f:
            chunks: list[bytes] = []
            size = 0
            while size <= max_bytes:
                chunk = f.read(max_bytes + 1 - size)
                if not chunk:
                    break
                chunks.append(chunk)
                size += len(chunk)
        if size > max_bytes:
            raise ProfileError(f"larger than {max_bytes // 1024} KiB: not a profile", file=path)
    except OSError as exc:
        raise ProfileError(f"cannot read: {exc.strerror or exc}", file=path) from None
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProfileError(f"cannot read: {exc}", file=path) from None


def read_yaml(path: Path) -> Any:
    """Read and parse a YAML file (:func:`read_text`, then :func:`parse_yaml`); errors name the file and line."""
    path = Path(path)
    return parse_yaml(read_text(path), file=path)
