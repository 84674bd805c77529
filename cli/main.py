"""placerec: localise a robot from one omnidirectional image.

Each command parses its options and calls one library function; no torch or Faiss code
lives here. User errors are printed as one line on stderr: exit status 1 for bad input, 2 for a bad
command line."""

from __future__ import annotations

import functools
import sys
from typing import Any

import typer
import typer.core

from placerec.cli import data, learn, localize, maps, odometry, tools  # noqa: F401  (they register the commands)
from placerec.cli.common import app, click_errors, quiet_stdout
from placerec.core.errors import OptionError, PlacerecError, one_line, os_error_line


@functools.cache
def command() -> Any:
    """The click command tree of ``app``, built once per process: typer builds it from every command's
    annotations (90 ms on the 2-core EPYC), which each in-process call of :func:`main` paid again."""
    return typer.main.get_command(app)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: user errors, bad options included, become one line on stderr (exit status 1
    for bad input, 2 for a bad command line) instead of a traceback or a box. Libraries' warnings
    (torch's, ONNX's) are kept from the terminal: placerec says what a user must act on itself, in its
    log; ``python -W`` or ``PYTHONWARNINGS`` still shows them."""
    if not sys.warnoptions:
        import warnings

        warnings.simplefilter("ignore")
    try:
        rv = command()(args=argv, standalone_mode=False)
    except click_errors.UsageError as e:
        if type(e).__name__ == "NoArgsIsHelpError":  # the help was printed; nothing to run
            sys.exit(2)
        cmd = e.ctx.command_path if e.ctx is not None else "placerec"
        cmd = cmd[: -len(" run")] if cmd.endswith(" run") else cmd  # the hidden default command
        typer.echo(f"error: {one_line(e.format_message())} (see '{cmd} --help')", err=True)
        sys.exit(2)
    except click_errors.ClickException as e:
        typer.echo(f"error: {one_line(e.format_message())}", err=True)
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except PlacerecError as e:
        typer.echo(f"error: {one_line(str(e))}", err=True)
        sys.exit(2 if isinstance(e, OptionError) else 1)
    except BrokenPipeError:
        quiet_stdout()
        sys.exit(0)
    except OSError as e:
        typer.echo(f"error: {os_error_line(e)}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    if rv == 130:  # click turned a Ctrl-C into this status without a word (a new user's: a silent exit)
        typer.echo("interrupted", err=True)
    sys.exit(rv if isinstance(rv, int) else 0)
