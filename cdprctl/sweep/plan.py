"""Planning a sweep: swept settings (``--set``), seeds, and the validated matrix of runs.

Everything is checked here, before any run starts: controllers and profiles,
each swept value (against the task or robot model, as ``run`` would check
it), values that are equal once read, and the size of the matrix against a
limit (:data:`MAX_RUNS`, raised with ``max_runs``).
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Iterable, Sequence, Sized
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError
from pydantic_core import to_jsonable_python

from .. import adapter
from ..errors import InputError, ProfileError, validation_error
from ..runner.experiment import sanitize
from ..servo import controllers as registered
from ..settings.config import RunConfig, build
from ..settings.profiles import RobotProfile, TaskProfile, refuse_boolean_numbers, validate
from ..settings.registry import resolve_config
from ..settings.yamlio import parse_yaml
from .paper import DEFAULT_CONTROLLERS, DEFAULT_PERTURBATIONS, DEFAULT_REPEAT

#: Sections of the run config that ``--set`` can sweep.
SECTIONS: tuple[str, ...] = ("task", "robot")
#: Runs a sweep may plan unless the limit is raised (``--max-runs``).
MAX_RUNS = 10_000
#: Disk use of one simulated run folder of the paper's task (log.mcap, metrics.json, config.yaml),
#: measured on ``cdprctl run`` (about 0.45 MB; tracking runs are the longer ones): for the estimate only.
RUN_FOLDER_BYTES = 450_000


@dataclass(frozen=True)
class Axis:
    """A swept setting: a dotted path into the task or robot profile and its values (``--set``)."""

    path: str  # starts with "task." or "robot."
    values: tuple[Any, ...]
    texts: tuple[str, ...]  # the values as the user wrote them, for folder names and columns

    @property
    def leaf(self) -> str:
        """Last component of the path (``t_full_s``), used in run folder names."""
        return self.path.rsplit(".", 1)[-1]

    @property
    def section(self) -> str:
        """``task`` or ``robot``."""
        return self.path.split(".", 1)[0]


@dataclass
class PlannedRun:
    """One run of a sweep: its folder name, what it varies, and its fully resolved config."""

    name: str
    controller: str
    perturbation: str
    seed: int
    settings: dict[str, str]  # axis path -> value text
    config: RunConfig

    @property
    def group(self) -> tuple[str, ...]:
        """Key of the run's group: everything but the seed."""
        return (self.controller, self.perturbation, *self.settings.values())


@dataclass
class SweepPlan:
    """A validated experiment matrix, in execution order (perturbation, controller, settings, seed)."""

    runs: list[PlannedRun]
    axes: list[Axis]
    controllers: list[str]
    perturbations: list[str]
    seeds: list[int]

    @property
    def setting_columns(self) -> list[str]:
        """summary.csv columns of the swept settings."""
        return [a.path for a in self.axes]


def split_values(text: str) -> list[str]:
    """Split ``6,9,15`` on commas outside brackets, so list values like ``[1,2]`` stay whole."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return [p.strip() for p in parts]


def _children(node: Any) -> dict[str, Any] | None:
    """The settings under ``node``: a model's fields (all of them, also those its dump leaves out while
    they are off, such as ``adapters.sim.latency_s``), a mapping's entries; None for a plain value."""
    if isinstance(node, BaseModel):
        return {name: getattr(node, name) for name in type(node).model_fields}
    if isinstance(node, dict):
        return node
    return None


def _lookup(tree: dict[str, Any], path: str, where: str) -> None:
    """Check that the dotted ``path`` names a setting of ``tree`` (``{"task": model, "robot": model}``)."""
    parts = path.split(".")
    node: Any = tree
    for i, part in enumerate(parts):
        children = _children(node)
        if children is None or part not in children:
            known = ", ".join(sorted(children)) if children is not None else "none (not a section)"
            prefix = ".".join(parts[:i])
            raise InputError(f"unknown {parts[0]} setting '{path}' ({prefix} has: {known})", field=where)
        node = children[part]


def parse_axis(spec: str, base: RunConfig | TaskProfile) -> Axis:
    """Parse one ``--set SECTION.PATH=V1,V2,...`` against the run's models; bad input is an InputError.

    SECTION is ``task`` (the default when left out) or ``robot``. Each value
    is read as YAML (``9`` a number, ``null`` none, ``[1, 2]`` a list); the
    run with it must validate (see :func:`plan_sweep`).
    """
    where = f"--set {spec}"
    if "=" not in spec:
        raise InputError(
            "expected task.SETTING=VALUE[,VALUE...] or robot.SETTING=... (e.g. task.tracking.t_full_s=6,9,15)",
            field=where,
        )
    key, _, raw = spec.partition("=")
    key = key.strip()
    path = key if key.split(".", 1)[0] in SECTIONS and "." in key else f"task.{key}"
    tree: dict[str, Any] = {"task": base} if isinstance(base, TaskProfile) else {s: getattr(base, s) for s in SECTIONS}
    _lookup(tree, path, where)
    texts = split_values(raw)
    if not raw.strip() or any(t == "" for t in texts):
        raise InputError("empty value", field=where)
    if len(set(texts)) != len(texts):
        raise InputError("a value is given twice", field=where)
    values = []
    for text in texts:
        try:
            values.append(parse_yaml(text))
        except ProfileError as exc:
            raise InputError(f"cannot read value '{text}': {exc.detail}", field=where) from None
    return Axis(path, tuple(values), tuple(texts))


def _set_path(data: dict[str, Any], path: str, value: Any) -> None:
    parts = path.split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})  # a section the dump leaves out while it is off: its defaults
    node[parts[-1]] = copy.deepcopy(value)


def with_settings(base: RunConfig, settings: Sequence[tuple[Axis, int]]) -> RunConfig:
    """``base`` with each axis set to its value number ``i``, validated as ``run`` validates a profile.

    Validation errors name the ``--set`` options. The robot is validated again
    (adapter sections included) only when a robot setting is swept.
    """
    given = ", ".join(f"{a.path}={a.texts[i]}" for a, i in settings)
    data = {s: getattr(base, s).model_dump(mode="json") for s in SECTIONS}
    for axis, i in settings:
        _set_path(data, axis.path, axis.values[i])
    update: dict[str, Any] = {}
    try:
        update["task"] = TaskProfile.model_validate(data["task"])
        refuse_boolean_numbers(data["task"], update["task"])
    except ValidationError as exc:
        err = validation_error(exc, None)
        raise InputError(f"task.{err.field}: {err.detail}", field=f"--set {given}") from None
    except ProfileError as exc:
        raise InputError(f"task.{exc.field}: {exc.detail}", field=f"--set {given}") from None
    if any(a.section == "robot" for a, _ in settings):
        try:
            robot: RobotProfile = validate("robot", data["robot"])  # type: ignore[assignment]
            if base.adapter not in robot.adapters:  # recorded in full, as config.build records it
                sections = {**robot.adapters, base.adapter: resolve_config(robot.adapters, base.adapter)}
                robot = robot.model_copy(update={"adapters": sections})
        except ProfileError as exc:
            raise InputError(
                f"robot.{exc.field}: {exc.detail}" if exc.field else f"robot: {exc.detail}", field=f"--set {given}"
            ) from None
        update["robot"] = robot
    return base.model_copy(update=update, deep=True)


def _setting(cfg: RunConfig, path: str) -> Any:
    """The validated value of the setting at the dotted ``path`` (``robot.adapters.sim.latency_s``), as JSON data."""
    node: Any = cfg
    for part in path.split("."):
        node = _children(node)[part]  # type: ignore[index]
    return to_jsonable_python(node)


def _check_distinct(axis: Axis, base: RunConfig) -> None:
    """Refuse values that are one value once read and validated (``9``, ``9.0``, ``9e0``)."""
    seen: dict[str, str] = {}
    for i, text in enumerate(axis.texts):
        cfg = with_settings(base, [(axis, i)])
        value = _setting(cfg, axis.path)
        key = yaml.safe_dump(value)
        if key in seen:
            raise InputError(
                f"'{seen[key]}' and '{text}' are the same value ({value!r})",
                field=f"--set {axis.path}={','.join(axis.texts)}",
            )
        seen[key] = text


def _check_simulated(cfg: RunConfig) -> None:
    if getattr(adapter.resolve_config(cfg.robot.adapters, cfg.adapter), "needs_confirmation", False):
        raise InputError("sweeps run in simulation only; this robot's 'sim' adapter moves hardware", field="--robot")


def _size_error(n: int, limit: int, field: str) -> InputError:
    gb = n * RUN_FOLDER_BYTES / 1e9
    return InputError(
        f"{n:,} runs planned (about {gb:,.1f} GB of run folders), more than the limit of "
        f"{limit:,}; raise it with --max-runs",
        field=field,
    )


def parse_seeds(text: str, limit: int = MAX_RUNS) -> list[int]:
    """``0,1,5`` or ``0-14`` or a mix of both into a list of distinct non-negative seeds.

    A reversed range (``9-5``) is an error, and so is a list longer than
    ``limit`` (checked before the list is built).
    """
    ranges: list[tuple[int, int]] = []
    for part in split_values(text):
        lo, dash, hi = part.partition("-")
        try:
            a, b = (int(lo), int(hi)) if dash else (int(part), int(part))
        except ValueError:
            raise InputError(f"'{part}' is not a seed or a range a-b of seeds", field="--seeds") from None
        if b < a:
            raise InputError(f"'{part}' is a reversed range (write {b}-{a})", field="--seeds")
        ranges.append((a, b))
    n = sum(b - a + 1 for a, b in ranges)
    if n > limit:
        raise _size_error(n, limit, "--seeds")
    seeds = [s for a, b in ranges for s in range(a, b + 1)]
    if not seeds:
        raise InputError("no seeds", field="--seeds")
    if any(s < 0 for s in seeds):
        raise InputError("seeds must be non-negative", field="--seeds")
    if len(set(seeds)) != len(seeds):
        raise InputError("a seed is given twice", field="--seeds")
    return seeds


def plan_sweep(
    *,
    controllers: Sequence[str] = DEFAULT_CONTROLLERS,
    perturbations: Sequence[str | Path] = DEFAULT_PERTURBATIONS,
    seeds: Iterable[int] = range(DEFAULT_REPEAT),
    sets: Sequence[str] = (),
    robot: str | Path = "acrobot",
    task: str | Path = "paper",
    max_runs: int = MAX_RUNS,
) -> SweepPlan:
    """Resolve and validate a whole matrix; raises InputError before anything runs.

    ``sets`` are ``task.PATH=V1,V2`` or ``robot.PATH=V1,V2`` strings: each is
    an axis, and the matrix is the product of controllers, perturbations, all
    axes and seeds. A matrix of more than ``max_runs`` runs is refused.
    """
    if isinstance(seeds, Sized) and len(seeds) * max(1, len(controllers)) * max(1, len(perturbations)) > max_runs:
        raise _size_error(
            len(seeds) * max(1, len(controllers)) * max(1, len(perturbations)), max_runs, "--repeat/--seeds"
        )
    seeds = list(seeds)
    if not controllers:
        raise InputError("no controller", field="--controller")
    for c in controllers:
        if c not in registered.names():
            raise InputError(f"unknown controller '{c}' (one of {', '.join(registered.names())})", field="--controller")
    if len(set(controllers)) != len(controllers):
        raise InputError("a controller is given twice", field="--controller")
    if not perturbations:
        raise InputError("no perturbation", field="--perturbation")
    if not seeds:
        raise InputError("no seeds", field="--repeat")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise InputError("seeds must be distinct non-negative integers", field="--seeds")
    if max_runs < 1:
        raise InputError("must be at least 1", field="--max-runs")
    n = len(controllers) * len(perturbations) * len(seeds)

    bases: dict[tuple[str, str], RunConfig] = {}
    names: list[str] = []
    for p in perturbations:
        for c in controllers:
            cfg = build(robot=robot, task=task, perturbation=p, controller=c, seed=seeds[0])
            bases[(str(p), c)] = cfg
        name = bases[(str(p), controllers[0])].perturbation.name
        if name in names:
            raise InputError(
                f"two perturbations are named '{name}': run folders and groups would clash", field="--perturbation"
            )
        names.append(name)

    first = next(iter(bases.values()))
    _check_simulated(first)
    axes = [parse_axis(s, first) for s in sets]
    if len({a.path for a in axes}) != len(axes):
        raise InputError("the same setting is swept twice", field="--set")
    n *= math.prod(len(a.values) for a in axes)
    if n > max_runs:
        raise _size_error(n, max_runs, "--set")
    for a in axes:
        _check_distinct(a, first)
    combos = list(itertools.product(*[range(len(a.values)) for a in axes]))
    # one validation per combination (the controller, perturbation and seed do not enter it)
    variants = {combo: with_settings(first, list(zip(axes, combo))) for combo in combos}
    if any(a.section == "robot" for a in axes):
        for cfg in variants.values():
            _check_simulated(cfg)

    runs: list[PlannedRun] = []
    for p, pname in zip(perturbations, names):
        for c in controllers:
            base = bases[(str(p), c)]
            for combo in combos:
                variant = variants[combo]
                settings = {a.path: a.texts[i] for a, i in zip(axes, combo)}
                tag = "".join(f"-{a.leaf}{a.texts[i]}" for a, i in zip(axes, combo))
                for seed in seeds:
                    cfg = base.model_copy(
                        update={
                            "seed": seed,
                            "task": variant.task.model_copy(deep=True),
                            "robot": variant.robot.model_copy(deep=True),
                        },
                        deep=True,
                    )
                    runs.append(PlannedRun(sanitize(f"{c}-{pname}{tag}-s{seed}"), c, pname, seed, settings, cfg))
    if len({r.name for r in runs}) != len(runs):
        raise InputError(
            "two runs would share a folder name (axis values that differ only in punctuation?)", field="--set"
        )
    return SweepPlan(runs, axes, list(controllers), names, seeds)
