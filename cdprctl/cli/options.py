"""Shared building blocks of the command modules: the Typer factory and the option aliases.

Every alias is an ``Annotated`` type, so a command declares ``robot: RobotOpt = None``
and gets the same flag, help text and metavar as every other command.

Only ``typer`` and the standard library are imported here: ``cdprctl --help``
must stay fast and must not load numpy, OpenCV or the backends.
"""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
import typer.core

# Defaults of the profile options. They are applied in the command, not in the
# option declarations, so that a command can tell "not given" from "given the
# default" (``run --config`` refuses profile options given alongside).
DEFAULTS: dict[str, Any] = {
    "robot": "acrobot",
    "task": "paper",
    "controller": "tracking",
    "perturbation": "none",
    "seed": 0,
    "adapter": "sim",
}


#: ``-h`` as well as ``--help``; click passes it down to every subcommand's context.
CONTEXT_SETTINGS: dict[str, Any] = {"help_option_names": ["-h", "--help"]}


def _argument_type_unless_named(display_type: Any) -> Any:
    """Typer's ``<type>`` label of an argument's help line, left out where a metavar already names it.

    Typer prints the Python annotation next to each argument (``IMAGES... <list[str]>``,
    ``PATH <path>``); an argument with a metavar has its help say what it takes.
    """

    def label(self: Any, ctx: Any) -> str:
        return "" if self.metavar is not None else display_type(self, ctx)

    label.__doc__ = display_type.__doc__
    return label


if not getattr(typer.core.TyperArgument.display_type, "_cdprctl", False):
    typer.core.TyperArgument.display_type = (  # type: ignore[method-assign]
        _argument_type_unless_named(typer.core.TyperArgument.display_type)
    )
    setattr(typer.core.TyperArgument.display_type, "_cdprctl", True)  # noqa: B010 - typed whatever typer declares


def typer_factory(help: str, **kwargs: Any) -> typer.Typer:
    """A Typer app or command group with the settings every cdprctl group shares."""
    kwargs.setdefault("context_settings", CONTEXT_SETTINGS)
    kwargs.setdefault("no_args_is_help", True)
    kwargs.setdefault("pretty_exceptions_enable", False)
    kwargs.setdefault("add_completion", False)
    kwargs.setdefault("rich_markup_mode", None)
    return typer.Typer(help=help, **kwargs)


class ProfileKind(str, Enum):
    """The kinds of profile files."""

    robot = "robot"
    task = "task"
    perturbation = "perturbation"
    bounds = "bounds"


class FileKind(str, Enum):
    """What ``profiles validate`` / ``profiles schema`` accept: a profile kind or a run config."""

    robot = "robot"
    task = "task"
    perturbation = "perturbation"
    bounds = "bounds"
    run = "run"


# ------------------------------------------------------------ profile options

RobotOpt = Annotated[
    str | None,
    typer.Option(
        "--robot",
        "-r",
        metavar="NAME|FILE",
        help="Robot profile: a shipped name (see 'cdprctl profiles list') or a YAML file. "
        f"Default: {DEFAULTS['robot']}.",
    ),
]
TaskOpt = Annotated[
    str | None,
    typer.Option(
        "--task",
        "-t",
        metavar="NAME|FILE",
        help=f"Task profile: a shipped name or a YAML file. Default: {DEFAULTS['task']}.",
    ),
]
ControllerOpt = Annotated[
    str | None,
    typer.Option(
        "--controller",
        metavar="classic|tracking|smooth",
        help="Control law: classic 2.5D VS (adaptive gain), 2.5D VS with trajectory tracking, or "
        "smooth (tracking a depth-aware plan, docs/beyond.md). "
        f"Default: {DEFAULTS['controller']}.",
    ),
]
PerturbationOpt = Annotated[
    str | None,
    typer.Option(
        "--perturbation",
        "-p",
        metavar="none|V1|V2|V2x2|FILE",
        help="Perturbation set: how the controller's model differs from the truth. "
        f"Default: {DEFAULTS['perturbation']}.",
    ),
]
SeedOpt = Annotated[
    int | None,
    typer.Option(
        "--seed",
        "-s",
        metavar="INT",
        help="Seed of every random draw (noise, geometry perturbation): same seed, same run. "
        f"Default: {DEFAULTS['seed']}.",
    ),
]
AdapterOpt = Annotated[
    str | None,
    typer.Option(
        "--adapter",
        "-a",
        metavar="NAME",
        help="Backend that runs the experiment; its settings come from the robot profile's 'adapters'. "
        f"Default: {DEFAULTS['adapter']}.",
    ),
]

# --------------------------------------------------------------- run options

OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        "-o",
        metavar="DIR",
        help="Run folder to write (log.mcap, metrics.json, config.yaml). "
        "Default: runs/<time>-<controller>-<perturbation>-s<seed>.",
    ),
]
ForceOpt = Annotated[
    bool,
    typer.Option("--force", "-f", help="Replace the files an earlier run wrote in the folder (never a file of yours)."),
]
ReplaceOpt = Annotated[
    bool,
    typer.Option(
        "--force",
        "-f",
        help="Replace an output file cdprctl wrote earlier (never a file of yours, never a shipped profile).",
    ),
]
RealtimeOpt = Annotated[
    bool,
    typer.Option("--realtime", help="Pace a simulation at wall-clock time (results are the same)."),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config",
        "-c",
        metavar="FILE",
        help="Rerun a run folder's config.yaml. It fixes robot, task, controller, perturbation, "
        "seed and adapter: giving any of those options with it is an error (exit 2).",
    ),
]
YesOpt = Annotated[
    bool,
    typer.Option(
        "--yes",
        "-y",
        help="Answer yes to confirmation prompts. Only backends that move real hardware ask; "
        "in simulation this flag does nothing.",
    ),
]
JsonOpt = Annotated[
    bool,
    typer.Option("--json", help="Print the run's metrics.json document instead of the summary."),
]

#: Where ``--live`` given without a value listens (kept equal to cdprctl.live.DEFAULT_ADDRESS, which a test checks).
LIVE_DEFAULT_ADDRESS = "127.0.0.1:8765"
#: Options whose value may be left out (the typer parser cannot): :func:`fill_optional_values` puts in the default.
OPTIONAL_VALUES: dict[str, str] = {"--live": LIVE_DEFAULT_ADDRESS}

LiveOpt = Annotated[
    str | None,
    typer.Option(
        "--live",
        metavar="[HOST:PORT]",
        help="Serve the run's log topics live to the Foxglove app (WebSocket) with a stop service "
        f"that ends the run as Ctrl-C does. Without a value: {LIVE_DEFAULT_ADDRESS}; port 0 picks "
        'a free one. Needs the extra [live] (pip install -e ".[live]").',
    ),
]


def fill_optional_values(args: list[str]) -> list[str]:
    """``args`` with the default value put after each :data:`OPTIONAL_VALUES` option given without one.

    An option is without a value when it is last or followed by another
    option (``--live --yes``); ``--live=HOST:PORT`` and ``--live HOST:PORT``
    pass unchanged, and nothing after ``--`` is touched.
    """
    out: list[str] = []
    for i, arg in enumerate(args):
        if arg == "--":
            return out + args[i:]
        out.append(arg)
        if arg in OPTIONAL_VALUES and (i + 1 == len(args) or args[i + 1].startswith("-")):
            out.append(OPTIONAL_VALUES[arg])
    return out


# ----------------------------------------------------------- profile helpers

ProfileKindOpt = Annotated[
    ProfileKind | None,
    typer.Option("--kind", "-k", case_sensitive=False, help="Profile kind (default: found from the name)."),
]
FileKindOpt = Annotated[
    FileKind | None,
    typer.Option("--kind", "-k", case_sensitive=False, help="Kind of file (default: detected from its fields)."),
]
SchemaOutOpt = Annotated[
    Path | None,
    typer.Option("--out", "-o", metavar="FILE", help="Write the schema to FILE instead of standard output."),
]


def fmt_number(v: Any, fmt: str) -> str:
    """``format(v, fmt)``, or ``n/a`` for a missing or NaN metric (the summaries' numbers)."""
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)
