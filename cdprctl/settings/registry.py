"""The backend registry: a backend kind's name → its :class:`AdapterSpec` (config model and factory).

Backends are found by name: the built-in table below plus the entry-point
group ``cdprctl.adapters`` (each entry point loads an :class:`AdapterSpec`).
A spec names its config model and factory as ``module:attribute`` strings,
loaded only when asked for, so ``cdprctl --help`` never loads OpenCV or
canopen (the config modules import only pydantic).

The ``adapters:`` sections of a robot profile are validated here, each by the
model of its ``kind`` (default: the section's name), chosen when the profile
is validated: the parsed profile holds the typed section objects. This module
imports nothing of cdprctl but :mod:`cdprctl.errors`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, SerializeAsAny, TypeAdapter, ValidationError, WithJsonSchema
from pydantic_core import InitErrorDetails, PydanticCustomError

from ..errors import AdapterError, ProfileError, validation_error

ENTRY_POINT_GROUP = "cdprctl.adapters"

#: The type of one ``adapters:`` section: the config model of its kind (dumped as that model).
AdapterConfig = Annotated[
    BaseModel,
    SerializeAsAny(),
    WithJsonSchema({"type": "object", "description": "a backend's configuration (by its kind)"}),
]


@dataclass(frozen=True)
class AdapterSpec:
    """How to find a backend: its config model and its factory, as ``module:attribute`` strings.

    The factory is called as ``factory(run_config, adapter_config)`` and
    returns a :class:`~cdprctl.adapter.Backend`.
    """

    kind: str
    config: str
    factory: str
    description: str = ""

    def config_model(self) -> type[BaseModel]:
        """The pydantic model of this backend's configuration (imported on first use)."""
        model = _load(self.config)
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise AdapterError(f"{self.config} is not a pydantic model")
        return model

    def load_factory(self) -> Callable[[Any, Any], Any]:
        """The backend factory (imported on first use)."""
        return _load(self.factory)


BUILTIN: dict[str, AdapterSpec] = {
    "sim": AdapterSpec(
        "sim",
        config="cdprctl_adapters.sim.config:SimConfig",
        factory="cdprctl_adapters.sim.backend:create",
        description="simulated robot: kinematic plant, winch lag and limits, noisy tag measurements",
    ),
    "canopen": AdapterSpec(
        "canopen",
        config="cdprctl_adapters.canopen.config:CanopenConfig",
        factory="cdprctl_adapters.canopen.backend:create",
        description="CiA 402 winch drives over CANopen on a python-can bus (real motion)",
    ),
    "hil": AdapterSpec(
        "hil",
        config="cdprctl_adapters.canopen.config:HilConfig",
        factory="cdprctl_adapters.canopen.hil:create",
        description="simulated robot whose winches are emulated CiA 402 drives on a virtual CAN bus",
    ),
    "v4l": AdapterSpec(
        "v4l",
        config="cdprctl_adapters.v4l.config:V4LConfig",
        factory="cdprctl_adapters.v4l.camera:create",
        description="V4L2 camera or video file with AprilTag detection; simulated winches (camera on the bench)",
    ),
}


def _load(ref: str) -> Any:
    module, _, attr = ref.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise AdapterError(f"cannot load {ref}: {exc}") from None


_plugins: tuple[Any, dict[str, AdapterSpec]] | None = None  # (the entry_points used, what it found)


def available() -> dict[str, AdapterSpec]:
    """All known backend kinds: built-in ones and those of installed packages.

    The entry points are scanned once per process (a scan costs milliseconds
    and a run asks several times).
    """
    global _plugins
    if _plugins is None or _plugins[0] is not entry_points:
        found: dict[str, AdapterSpec] = {}
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            if ep.name in BUILTIN or ep.name in found:
                continue
            try:
                spec = ep.load()
            except Exception as exc:  # noqa: BLE001 - reported as what it is
                raise AdapterError(f"adapter plugin '{ep.name}' ({ep.value}) does not load: {exc}") from None
            if not isinstance(spec, AdapterSpec):
                raise AdapterError(f"adapter plugin '{ep.name}' ({ep.value}) is not an AdapterSpec")
            found[ep.name] = spec
        _plugins = (entry_points, found)
    return {**BUILTIN, **_plugins[1]}


def spec(kind: str) -> AdapterSpec:
    """The spec of a backend kind, or an error listing the known ones."""
    specs = available()
    if kind not in specs:
        raise ProfileError(f"unknown adapter '{kind}' (known: {', '.join(sorted(specs))})")
    return specs[kind]


def config_model(kind: str) -> type[BaseModel]:
    """The pydantic model of a backend kind's configuration."""
    return spec(kind).config_model()


# ---------------------------------------------------------------- sections


@cache
def _keyed(model: type[BaseModel]) -> TypeAdapter[dict[str, Any]]:
    # validating {name: entry} makes pydantic put the section's name into every error location
    return TypeAdapter(dict[str, model])  # type: ignore[valid-type]


def _error(name: str, loc: tuple[Any, ...], message: str, value: Any) -> ValidationError:
    detail: InitErrorDetails = {
        "type": PydanticCustomError("adapter_section", "{message}", {"message": message}),
        "loc": (name, *loc),
        "input": value,
    }
    return ValidationError.from_exception_data("adapters", [detail])


def validate_section(name: str, data: Any) -> BaseModel:
    """One ``adapters.NAME`` entry as the config model of its ``kind`` (default: NAME).

    Raises a pydantic ValidationError located at ``NAME.…``, so that inside
    the robot profile's validation it reads ``adapters.NAME.…``.
    """
    if isinstance(data, BaseModel) and isinstance(getattr(data, "kind", None), str):
        if type(data) is not config_model(data.kind):  # type: ignore[attr-defined]
            raise _error(
                name,
                ("kind",),
                f"a {type(data).__name__} is not the config of kind '{data.kind}'",  # type: ignore[attr-defined]
                data,
            )
        return data
    if not isinstance(data, dict):
        raise _error(name, (), "expected a mapping", data)
    kind = data.get("kind", name)
    if not isinstance(kind, str):
        raise _error(name, ("kind",), f"must be a backend name, got {type(kind).__name__}", kind)
    try:
        model = config_model(kind)
    except ProfileError as exc:
        raise _error(name, ("kind",), exc.detail, kind) from None
    validated: BaseModel = _keyed(model).validate_python({name: {**data, "kind": kind}})[name]
    return validated


def validate_sections(data: Any) -> Any:
    """Every entry of an ``adapters:`` mapping as its typed config (the robot profile's field validator)."""
    if not isinstance(data, dict):
        return data  # the field's own type check reports it
    return {name: validate_section(name, entry) for name, entry in data.items()}


def validate_config(name: str, data: Any, file: str | Path | None = None) -> BaseModel:
    """:func:`validate_section` with a ProfileError naming ``file`` and ``adapters.NAME.…``."""
    try:
        return validate_section(name, data)
    except ValidationError as exc:
        raise validation_error(exc, file, prefix=("adapters",)) from None


def resolve_config(sections: Mapping[str, BaseModel], name: str) -> BaseModel:
    """The configuration the robot profile gives backend ``name``, or that kind's defaults.

    ``sections`` are a validated profile's (typed) ``adapters``; an unknown
    name is an error of ``--adapter`` listing the known ones.
    """
    if name in sections:
        return sections[name]
    if name in available():
        try:
            return config_model(name).model_validate({"kind": name})
        except ValidationError as exc:  # the kind has settings without defaults: they must come from the profile
            missing = sorted({".".join(str(p) for p in e["loc"]) for e in exc.errors() if e["type"] == "missing"})
            of_kind = sorted(n for n, s in sections.items() if getattr(s, "kind", None) == name)
            hint = (
                f"; use --adapter {' or '.join(of_kind)} (kind {name})"
                if of_kind
                else f"; add a section of kind {name} under 'adapters' in the robot profile"
            )
            raise ProfileError(
                f"backend kind '{name}' has no section in the robot profile and needs settings "
                f"({', '.join(missing) or 'see its schema'}){hint}",
                field="--adapter",
            ) from None
    known = sorted(set(sections) | set(available()))
    raise ProfileError(f"unknown adapter '{name}' (known: {', '.join(known)})", field="--adapter")
