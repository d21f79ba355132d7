"""``cdprctl profiles``: list, show, validate and describe robot, task, perturbation and bounds profiles."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Annotated, Any

import typer

from .options import FileKind, FileKindOpt, ProfileKindOpt, ReplaceOpt, SchemaOutOpt, typer_factory

profiles_cli = typer_factory(
    help="List, show and validate robot, task, perturbation and bounds profiles; print their JSON Schema.",
    short_help="List, show, validate profiles; JSON Schema.",
)


@profiles_cli.command("list")
def list_profiles() -> None:
    """List the shipped profiles of each kind, with descriptions."""
    from ..settings.profiles import KINDS, load, shipped_names

    width = shutil.get_terminal_size((100, 24)).columns
    pad = max((len(n) for kind in KINDS for n in shipped_names(kind)), default=0)
    for kind in KINDS:
        typer.echo(f"{kind}:")
        for name in shipped_names(kind):
            description = " ".join(str(getattr(load(kind, name), "description", "")).split())
            line = f"  {name:<{pad}}  {description}"
            if len(line) > width:
                line = line[: max(width - 1, pad + 4)] + "…"
            typer.echo(line)


@profiles_cli.command("show")
def show(
    name: Annotated[str, typer.Argument(metavar="NAME", help="A shipped profile name or a YAML file.")],
    kind: ProfileKindOpt = None,
) -> None:
    """Print a profile as cdprctl reads it (YAML, defaults filled in).

    A shipped name is looked up in every kind; a name shipped under several
    kinds needs --kind. A file's kind is detected from its fields.
    """
    from ..errors import ProfileError
    from ..settings.config import load_run_config
    from ..settings.profiles import KINDS, resolve_path, shipped_dir, shipped_names, validate
    from ..settings.yamlio import read_yaml

    if kind is not None:
        k, path = kind.value, resolve_path(kind.value, name)
    else:
        kinds = [k for k in KINDS if name in shipped_names(k)]
        if len(kinds) > 1:
            raise ProfileError(f"'{name}' names a shipped {' and a '.join(kinds)} profile: choose one", field="--kind")
        if kinds:
            k, path = kinds[0], shipped_dir(kinds[0]) / f"{name}.yaml"
        elif Path(name).suffix in (".yaml", ".yml") or "/" in name or Path(name).exists():
            path = Path(name)
            k = _kind_of(read_yaml(path), path)
        else:
            shipped = "; ".join(f"{k}: {', '.join(shipped_names(k))}" for k in KINDS)
            raise ProfileError(f"no shipped profile named '{name}' ({shipped}; or give a path to a .yaml file)")

    if k == "run":
        cfg = load_run_config(path)
        typer.echo(f"# run config ({path})")
        typer.echo(cfg.to_yaml(), nl=False)
        return
    data = validate(k, read_yaml(path), file=path).model_dump(mode="json")
    typer.echo(f"# {k} profile '{data.get('name')}' ({path}), defaults filled in")
    typer.echo(_yaml(data), nl=False)


@profiles_cli.command("validate")
def validate_files(
    files: Annotated[list[str], typer.Argument(metavar="FILE", help="Profile files or run config.yaml files.")],
    kind: FileKindOpt = None,
) -> None:
    """Check profile files or run config.yaml files (kind detected from the fields).

    Prints 'FILE: ok (...)' for each file; stops at the first bad one with
    its error (file and field) and exit code 2.
    """
    from ..settings.config import load_run_config
    from ..settings.profiles import validate
    from ..settings.yamlio import read_yaml

    for file in files:
        path = Path(file)
        data = read_yaml(path)
        k = kind.value if kind is not None else _kind_of(data, path)
        if k == "run":
            cfg = load_run_config(path)
            what = (
                f"run config: {cfg.controller}, robot '{cfg.robot.name}', task '{cfg.task.name}', "
                f"perturbation '{cfg.perturbation.name}', seed {cfg.seed}, adapter {cfg.adapter}"
            )
        else:
            profile = validate(k, data, file=path)
            what = f"{k} profile '{getattr(profile, 'name', '?')}'"
        typer.echo(f"{path}: ok ({what})")


@profiles_cli.command("believed")
def believed(
    write: Annotated[
        Path,
        typer.Option("--write", "-w", metavar="FILE", help="Robot profile file to write; never a shipped profile."),
    ],
    source: Annotated[
        str,
        typer.Option("--from", metavar="NAME|FILE", help="The robot profile that is the truth (the simulated robot)."),
    ] = "acrobot",
    perturbation: Annotated[
        str,
        typer.Option(
            "--perturbation",
            "-p",
            metavar="NAME|FILE",
            help="The model errors: its hand-eye and geometry sections (V2: hand-eye 0.05 m and 12.5 deg, "
            "every exit and anchor point 5 mm in a random direction).",
        ),
    ] = "V2",
    seed: Annotated[
        int, typer.Option("--seed", "-s", metavar="INT", help="Seed of the random directions (as a run draws them).")
    ] = 0,
    task: Annotated[
        str, typer.Option("--task", "-t", metavar="NAME|FILE", help="Task profile (its tag pose).")
    ] = "paper",
    encoders: Annotated[
        str,
        typer.Option(
            "--encoders",
            metavar="geometric|paid_out",
            help="What its simulated encoders read (adapters.sim.encoders.reads); identification needs geometric.",
        ),
    ] = "geometric",
    force: Annotated[bool, typer.Option("--force", "-f", help="Overwrite FILE if it exists.")] = False,
) -> None:
    """Write a believed robot profile: the --from profile with model errors, simulated as the --from robot.

    The exit points, anchor points and hand-eye are moved as a run's
    controller model moves them under --perturbation with --seed (the same
    draws), and adapters.sim.truth names --from, so a run or a calibration
    with --robot FILE --adapter sim sees the true robot through a wrong model:
    what a lab believes before 'cdprctl identify'. Nothing else changes.
    """
    from ..errors import InputError
    from ..identify.believed import believed_robot
    from ..runner.lengths import check_profile_target, write_profile
    from ..settings.profiles import load_perturbation, load_robot, load_task, shipped_names

    if encoders not in ("geometric", "paid_out"):
        raise InputError(f"'{encoders}' is not geometric or paid_out", field="--encoders")
    check_profile_target(write, force)
    truth = load_robot(source)
    # a shipped name stays a name (found wherever the profile is used); a file becomes an absolute path
    truth_ref = source if source in shipped_names("robot") else str(Path(source).resolve())
    profile = believed_robot(
        truth, truth_ref, load_perturbation(perturbation), load_task(task), seed, {"encoders": {"reads": encoders}}
    )
    header = (
        f"Believed robot profile written by 'cdprctl profiles believed --from {source} --perturbation "
        f"{perturbation} --seed {seed}':\nthe geometry and hand-eye are off; adapters.sim.truth is the real robot."
    )
    write_profile(write, profile.model_dump(mode="json"), header, force=force)
    typer.echo(f"wrote {write}: '{profile.name}', simulated as {truth_ref}; use --robot {write} --adapter sim")


@profiles_cli.command("new")
def new(
    write: Annotated[
        Path,
        typer.Option(
            "--write", "-w", metavar="FILE", help="Robot profile file to write (its folder is created if needed)."
        ),
    ],
    source: Annotated[str, typer.Option("--from", metavar="NAME|FILE", help="The robot profile to start from.")] = (
        "acrobot"
    ),
    adapter: Annotated[
        str | None,
        typer.Option(
            "--adapter",
            "-a",
            metavar="hil",
            help="hil: set the profile up to rehearse a hardware session on emulated drives (adapters.hil: "
            "state_file beside FILE, homed false, wall_clock true).",
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", "-f", help="Overwrite FILE if it exists.")] = False,
) -> None:
    """Write a robot profile of your own: the --from profile, every field written out, to edit or to use.

    With --adapter hil the profile's hil section keeps its simulated robot
    between commands in a state file beside FILE (FILE's name with
    -hil-state.json; a relative state_file is read against the profile's
    folder), its drives start unhomed (homed: false: lengths are wrong until
    'cdprctl hw set-lengths', as at the robot's first power-on) and its logs
    are stamped with the wall clock: the session of docs/hardware.md runs on
    it with --adapter hil and no hand-editing.
    """
    from ..errors import InputError
    from ..runner.lengths import check_profile_target, write_profile
    from ..settings.profiles import RobotProfile, load_robot

    if adapter not in (None, "hil"):
        raise InputError(f"'{adapter}' is not a backend 'profiles new' sets up (hil)", field="--adapter")
    check_profile_target(write, force)
    data = load_robot(source).model_dump(mode="json")
    header = f"Robot profile written by 'cdprctl profiles new --from {source}"
    if adapter == "hil":
        state = f"{write.stem}-hil-state.json"
        hil = dict(data["adapters"].get("hil") or {"kind": "hil"})
        hil.update(state_file=state, homed=False, wall_clock=True)
        data["adapters"]["hil"] = hil
        header += (
            " --adapter hil': a rehearsal on emulated drives. The simulated robot is kept in\n"
            f"{state} (beside this file) between commands; delete it to power the robot off."
        )
    else:
        header += "'."
    data = RobotProfile.model_validate(data).model_dump(mode="json")
    if adapter == "hil":  # keep the state file relative: it goes with the profile's folder
        data["adapters"]["hil"]["state_file"] = f"{write.stem}-hil-state.json"
    write_profile(write, data, header, force=force)
    typer.echo(f"wrote {write}" + (f": use --robot {write} --adapter hil" if adapter == "hil" else ""))


@profiles_cli.command("schema")
def schema(
    kind: Annotated[
        FileKind, typer.Argument(metavar="KIND", case_sensitive=False, help="robot, task, perturbation, bounds or run.")
    ],
    out: SchemaOutOpt = None,
    force: ReplaceOpt = False,
) -> None:
    """Print the JSON Schema of a profile kind or of a run config.

    The robot schema includes the configuration schema of every installed
    backend as the schema of 'adapters' entries.
    """
    from ..outputs import check_file_target, write_file

    if out is not None:
        check_file_target(out, force=force)
    text = json.dumps(json_schema(kind.value), indent=2, ensure_ascii=False) + "\n"
    if out is None:
        typer.echo(text, nl=False)
        return
    write_file(out, text, force=force)
    typer.echo(f"wrote {out}")


# ------------------------------------------------------------------ helpers


def _kind_of(data: Any, path: Path) -> str:
    """The kind of a parsed file: from its fields, else the one kind it validates as.

    A file that validates as several kinds (``name`` and ``description``
    only) takes the kind its folder is named after, as the shipped profiles
    lie in ``<kind>/``; otherwise the caller must give ``--kind``.
    """
    from ..errors import ProfileError
    from ..settings.profiles import KINDS, detect_kind, validate

    kind = detect_kind(data)
    if kind is not None:
        return kind
    fits = []
    for k in KINDS:
        try:
            validate(k, data, file=path)
        except ProfileError:
            continue
        fits.append(k)
    if len(fits) == 1:
        return fits[0]
    folder = path.resolve().parent.name
    if folder in fits:
        return folder
    if fits:
        raise ProfileError(f"valid as a {' and as a '.join(fits)} profile; give --kind", file=path, field="--kind")
    raise ProfileError("cannot tell the kind of profile from its fields; give --kind", file=path, field="--kind")


def _yaml(data: Any) -> str:
    import yaml

    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True)


def json_schema(kind: str) -> dict[str, Any]:
    """JSON Schema of ``kind`` (robot, task, perturbation, bounds or run), with the backends' configs for robots."""
    from pydantic.json_schema import models_json_schema

    from ..settings import registry
    from ..settings.config import RunConfig
    from ..settings.profiles import MODELS, RobotProfile

    top = RunConfig if kind == FileKind.run.value else MODELS[kind]
    if top is not RunConfig and top is not RobotProfile:
        return {"$schema": "https://json-schema.org/draft/2020-12/schema", **top.model_json_schema()}

    backends = {name: registry.config_model(name) for name in sorted(registry.available())}
    models = list(dict.fromkeys([top, RobotProfile, *backends.values()]))
    refs, doc = models_json_schema([(m, "validation") for m in models])
    defs: dict[str, Any] = doc["$defs"]

    def name_of(model: type) -> str:
        return refs[(model, "validation")]["$ref"].split("/")[-1]

    robot = defs[name_of(RobotProfile)]
    entries = [{"$ref": refs[(m, "validation")]["$ref"]} for m in dict.fromkeys(backends.values())]
    adapters = robot["properties"]["adapters"]
    adapters["additionalProperties"] = entries[0] if len(entries) == 1 else {"anyOf": entries}
    adapters["description"] = (
        adapters.get("description", "") + f" (known backends: {', '.join(backends)};"
        " an entry's 'kind' defaults to its name)"
    ).strip()
    root = dict(defs.pop(name_of(top)))
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **root, "$defs": defs}
