"""Running the command line in-process, for the tests: ``main(argv)`` always ends in ``sys.exit``."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner as _TyperRunner

from placerec.cli.common import app
from placerec.cli.main import command, main

# The time limit of every process a test starts: the longest takes ~20 s on 2 cores, so one still running after
# 15 minutes hangs (a machine several times slower stays far below it; CI's 90 minutes survive it).
HANG_S = 900


def main_rc(*args: object) -> int:
    """The exit status of ``placerec ARGS`` (output left to the caller's capture)."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return int(e.value.code or 0)


def cli(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str]:
    """``(exit status, stdout + stderr)`` of ``placerec ARGS``."""
    rc = main_rc(*args)
    out, err = capsys.readouterr()
    return rc, out + err


class CliRunner(_TyperRunner):
    """typer's test runner on the command tree :func:`placerec.cli.main.command` built once per process
    (typer's own rebuilds it from the annotations at every call: 90 ms each)."""

    def invoke(self, cli, args=None, **kw):  # type: ignore[no-untyped-def, override]
        import typer.testing

        assert cli is app, "the placerec app"
        build = typer.testing._get_command  # the one place typer's runner builds the tree
        typer.testing._get_command = lambda _app: command()
        try:
            return super().invoke(cli, args, **kw)
        finally:
            typer.testing._get_command = build
