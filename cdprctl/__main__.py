"""``python -m cdprctl`` and the ``cdprctl`` command: the CLI of :mod:`cdprctl.cli.app`.

:func:`main` imports the CLI itself, so that a Ctrl-C during the first
tenth of a second (typer, pydantic being imported, before the signal
handlers are installed) ends as every interruption does, with one line and
exit code 130, not a traceback.
"""

import sys


def main() -> None:
    """Console entry point: import and run the CLI; an interruption while importing is exit 130."""
    try:
        from cdprctl.cli.app import main as run
    except KeyboardInterrupt:
        sys.stderr.write("cdprctl: interrupted\n")
        sys.exit(130)
    run()


if __name__ == "__main__":
    main()
