"""The fully resolved configuration of one run, as stored in ``config.yaml`` and in the log.

``cdprctl run --config DIR/config.yaml`` rebuilds exactly this object, so a
simulated run reproduces bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator

from .. import __version__
from ..errors import ProfileError, validation_error
from ..servo import controllers
from .profiles import (
    OmitAtDefault,
    PerturbationProfile,
    RobotProfile,
    StrictModel,
    TaskProfile,
    load_perturbation,
    load_robot,
    load_task,
    refuse_boolean_numbers,
)
from .registry import resolve_config, validate_section
from .yamlio import SafeDumper, read_yaml


class RunConfig(OmitAtDefault, StrictModel):
    """Everything that determines a run (and, on a wall clock, when it started)."""

    OMIT_AT_DEFAULT = ("start_time_unix_ns",)

    cdprctl_version: str = __version__
    controller: str = Field(description="a registered controller (cdprctl.servo.controllers.names())")
    seed: int = Field(ge=0)
    adapter: str = "sim"
    realtime: bool = False
    robot: RobotProfile
    task: TaskProfile
    perturbation: PerturbationProfile
    start_time_unix_ns: int | None = Field(
        default=None,
        ge=0,
        description="when the run's log time 0 was, Unix epoch ns: runs whose log has the wall "
        "clock (hardware, hil --wall-clock, realtime simulation); absent when the "
        "log's times start at 0. Set by the run, not by its input",
    )

    @field_validator("controller")
    @classmethod
    def _registered(cls, v: str) -> str:
        if v not in controllers.names():
            raise ValueError(f"unknown controller '{v}' (one of {', '.join(controllers.names())})")
        return v

    def adapter_config(self, name: str | None = None) -> BaseModel:
        """The typed configuration of backend ``name`` (default: the run's), or that kind's defaults."""
        return resolve_config(self.robot.adapters, self.adapter if name is None else name)

    def with_adapter_settings(self, name: str, changes: dict[str, Any]) -> RunConfig:
        """A copy whose ``adapters.NAME`` section has ``changes`` (top-level keys) merged in, validated again."""
        data = {**self.adapter_config(name).model_dump(mode="json"), **changes}
        try:
            section = validate_section(name, data)
        except ValidationError as exc:
            raise validation_error(exc, None, prefix=("adapters",)) from None
        robot = self.robot.model_copy(update={"adapters": {**self.robot.adapters, name: section}})
        return self.model_copy(update={"robot": robot})

    def as_recorded(self) -> RunConfig:
        """This config as a run records it: without the robot's fields that only some plants use
        (:data:`PLANT_ONLY`, and their assumptions) unless the run's plant is one of them.

        They do not determine a run on any other plant, and its ``config.yaml`` (the paper's reproduction on
        rigid cables) stays what it was byte for byte; reading the file back gives this copy.
        """
        plant = getattr(self.adapter_config(), "plant", None)
        unused = [path for path, plants in PLANT_ONLY.items() if plant not in plants]
        if not unused:
            return self
        robot = self.robot
        sections: dict[str, dict[str, None]] = {}
        for path in unused:
            section, name = path.split(".")
            sections.setdefault(section, {})[name] = None
        update: dict[str, Any] = {
            section: getattr(robot, section).model_copy(update=fields) for section, fields in sections.items()
        }
        update["assumptions"] = {k: v for k, v in robot.assumptions.items() if k not in unused}
        return self.model_copy(update={"robot": robot.model_copy(update=update)})

    def to_yaml(self) -> str:
        """YAML text of the config as recorded (:meth:`as_recorded`; floats written to round-trip exactly)."""
        data = self.as_recorded().model_dump(mode="json")
        return yaml.dump(data, Dumper=SafeDumper, sort_keys=False, allow_unicode=True)


#: robot profile fields (dotted) that only some plants use, and those plants
PLANT_ONLY: dict[str, tuple[str, ...]] = {
    "cables.axial_stiffness_n": ("elastic", "dynamic"),
    "cables.axial_damping_n_s": ("dynamic",),
    "platform.inertia_kg_m2": ("dynamic",),
}


def build(
    *,
    robot: str | Path = "acrobot",
    task: str | Path = "paper",
    perturbation: str | Path = "none",
    controller: str = "tracking",
    seed: int = 0,
    adapter: str = "sim",
    realtime: bool = False,
) -> RunConfig:
    """Resolve profile names or paths into a run config; errors are ProfileErrors."""
    if controller not in controllers.names():
        raise ProfileError(
            f"unknown controller '{controller}' (one of {', '.join(controllers.names())})", field="--controller"
        )
    if seed < 0:
        raise ProfileError("seed must be a non-negative integer", field="--seed")
    r = load_option(load_robot, robot, "--robot")
    t = load_option(load_task, task, "--task")
    p = load_option(load_perturbation, perturbation, "--perturbation")
    # fail before any run starts when the backend is unknown; the config records its settings in full
    if adapter not in r.adapters:
        r = r.model_copy(update={"adapters": {**r.adapters, adapter: resolve_config(r.adapters, adapter)}})
    return RunConfig(
        controller=controller, seed=seed, adapter=adapter, realtime=realtime, robot=r, task=t, perturbation=p
    )


def load_option(loader: Any, value: str | Path, option: str) -> Any:
    """Load one profile; an error that names neither file nor field (an unknown name) names the option."""
    try:
        return loader(value)
    except ProfileError as exc:
        if exc.file is None and exc.field is None:
            raise ProfileError(exc.detail, field=option) from None
        raise


def load_run_config(path: str | Path) -> RunConfig:
    """Read a ``config.yaml`` written by a previous run."""
    path = Path(path)
    data: Any = read_yaml(path)
    if not isinstance(data, dict):
        raise ProfileError("expected a run config mapping", file=path)
    try:
        cfg = RunConfig.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc, path) from None
    refuse_boolean_numbers(data, cfg, path)
    return cfg
