"""``python -m cdprctl`` and the ``cdprctl`` command: the CLI of :mod:`cdprctl.cli.app`.

:func:`main` imports the CLI itself, so that a Ctrl-C during the first
tenth of a second (typer, pydantic being imported, before the signal
handlers are installed) ends as every interruption does, with one line and
exit code 130, not a traceback.
"""

import signal
import sys


def _ignore_late_signals() -> None:
    """The command has ended (its stop, its files and its line are done): a signal now, while the
    interpreter shuts down, must not replace its exit code with a death by that signal."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)


def main() -> None:
    """Console entry point: import and run the CLI; an interruption while importing is exit 130."""
    try:
        from cdprctl.cli.app import main as run
    except KeyboardInterrupt:
        sys.stderr.write("cdprctl: interrupted\n")
        sys.exit(130)
    try:
        run()
    except SystemExit:
        _ignore_late_signals()
        raise


if __name__ == "__main__":
    main()
