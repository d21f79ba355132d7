"""The ``cdprctl`` root command and the console entry point.

:func:`main` is the one place where errors become messages and exit codes
(README, "What a run is"), and where signals are handled (:mod:`cdprctl.cli.signals`): 0 done; 1 the experiment ended badly; 2 bad input (usage,
profile, file) as one line without traceback; 130 interrupted. Set
``CDPRCTL_DEBUG=1`` to see the traceback as well.

Command modules import only ``typer`` at module level; the library (numpy,
pydantic models, backends) is imported inside the commands, so ``--help``
stays fast and never loads OpenCV or canopen.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import traceback
from collections.abc import Iterator, Sequence
from typing import Annotated

import typer

from .. import __version__
from ..errors import CdprctlError
from . import hw as hw_cli
from . import identify as identify_cli
from . import profiles as profiles_cli
from . import recover as recover_cli
from . import report as report_cli
from . import run as run_cli
from . import sweep as sweep_cli
from . import vision as vision_cli
from . import workspace as workspace_cli
from .options import fill_optional_values, typer_factory
from .signals import handle_signals

try:  # recent typer vendors click as typer._click; older releases use click itself
    from typer._click import exceptions as click_exceptions
except ImportError:  # pragma: no cover - depends on the installed typer
    import click.exceptions as click_exceptions  # type: ignore[no-redef]


class _Never(Exception):
    """Stands in for an exception class this click does not have."""

    def format_message(self) -> str:
        """Never called: nothing raises this class."""
        return str(self)


ClickException = click_exceptions.ClickException
UsageError = click_exceptions.UsageError  # BadParameter, NoSuchOption, MissingParameter, ...
NoArgsIsHelpError = getattr(click_exceptions, "NoArgsIsHelpError", _Never)  # click >= 8.2
# typer.Abort / typer.Exit are click's classes with click itself, typer's own with the vendored copy
ABORTS = tuple({typer.Abort, getattr(click_exceptions, "Abort", typer.Abort), KeyboardInterrupt})
EXITS = tuple({typer.Exit, getattr(click_exceptions, "Exit", typer.Exit)})

PROG = "cdprctl"

app = typer_factory(
    name=PROG,
    help="Run 2.5D visual servoing experiments on cable-driven parallel robots (Zake et al., RA-L 2020).",
    epilog="Exit codes: 0 done, 1 the experiment ended badly (timeout, safety stop), "
    "2 bad input, 130 interrupted. CDPRCTL_DEBUG=1 shows tracebacks.",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"{PROG} {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit."),
    ] = False,
) -> None:
    pass


app.command(name="run", short_help="Run one experiment into a run folder.")(run_cli.run)
app.add_typer(profiles_cli.profiles_cli, name="profiles")
app.add_typer(hw_cli.hw_cli, name="hw")
app.command(name="detect", short_help="Detect AprilTags and their poses in a camera, video or image folder.")(
    vision_cli.detect
)
app.command(name="calibrate", short_help="Camera intrinsics and distortion from board images.")(vision_cli.calibrate)
app.command(name="examples", short_help="Write an example video, frames and board images to try detect, calibrate.")(
    vision_cli.examples
)
app.add_typer(workspace_cli.workspace_cli, name="workspace")
app.command(name="recover", short_help="Rebuild a readable MCAP from a killed run's log.")(recover_cli.recover)
app.command(name="sweep", short_help="Run a matrix of simulated experiments into a sweep folder.")(sweep_cli.sweep)
app.command(name="report", short_help="Write report.md and figures for runs, sweeps, moves; --compare runs.")(
    report_cli.report
)
app.command(name="identify", short_help="Calibrate the geometry and hand-eye from run logs.")(identify_cli.identify)


# ------------------------------------------------------------ entry point


def _debug() -> bool:
    return os.environ.get("CDPRCTL_DEBUG", "").strip().lower() not in ("", "0", "false", "no", "off")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


@contextlib.contextmanager
def library_logs_quiet() -> Iterator[None]:
    """Keep the libraries' own log records (canopen's ``Transfer aborted by client…``) off stderr for the block.

    With no handler configured, Python prints every warning a library logs
    on stderr, before and apart from cdprctl's one-line error, which already
    says what failed. ``CDPRCTL_DEBUG=1`` shows them (with their logger's name).
    """
    root = logging.getLogger()
    if root.handlers:  # an application (a test harness) configured logging: its choice
        yield
        return
    handler: logging.Handler
    if _debug():
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("cdprctl: debug: %(name)s: %(message)s"))
    else:
        handler = logging.NullHandler()
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)


def _fail(message: str, code: int, exc: BaseException | None = None) -> int:
    if exc is not None and _debug():
        traceback.print_exception(exc, file=sys.stderr)
    sys.stderr.write(f"{PROG}: {message}\n")
    sys.stderr.flush()
    return code


def run_app(argv: Sequence[str] | None = None) -> int:
    """Run the CLI on ``argv`` (default ``sys.argv[1:]``) and return the exit code; never raises."""
    args = fill_optional_values(list(sys.argv[1:] if argv is None else argv))
    try:
        with handle_signals(), library_logs_quiet():  # the one place that handles SIGINT, SIGTERM and SIGHUP
            rv = app(args=args, prog_name=PROG, standalone_mode=False)
    except CdprctlError as exc:
        return _fail(f"error: {_one_line(str(exc))}", exc.exit_code, exc)
    except NoArgsIsHelpError as exc:
        # a group called without a command: its help, on stderr, as click does
        sys.stderr.write(str(exc.format_message()).rstrip("\n") + "\n")
        return 2
    except UsageError as exc:
        hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
        message = _one_line(exc.format_message()).replace("Value error, ", "")
        return _fail(f"error: {message}{hint}", 2, exc)
    except ClickException as exc:
        return _fail(f"error: {_one_line(exc.format_message())}", exc.exit_code, exc)
    except ABORTS as exc:
        return _fail("interrupted", 130, exc)
    except EXITS as exc:
        return int(exc.exit_code)
    except OSError as exc:  # an I/O failure no writer turned into a StorageError: still one line, naming what it can
        where = f"{exc.filename}: " if exc.filename else ""
        return _fail(f"error: {where}{exc.strerror or exc}", 1, exc)
    except Exception as exc:  # noqa: BLE001 - anything else is a bug: one line, code 1
        hint = "" if _debug() else " (set CDPRCTL_DEBUG=1 for the traceback)"
        return _fail(f"internal error: {type(exc).__name__}: {_one_line(str(exc))}{hint}", 1, exc)
    # click returns an Exit's code in non-standalone mode; a command's own return value otherwise
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point: run the CLI and exit with its code."""
    try:
        code = run_app(argv)
    except KeyboardInterrupt:  # a signal after the handlers were put back, before the exit
        code = _fail("interrupted", 130)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
