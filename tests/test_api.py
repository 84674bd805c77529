"""docs/api.md runs as written: its bash block (placerec commands) and then its Python blocks in order,
in one namespace, in an empty folder. An API function renamed, a default changed so that an example's
assertion fails, or a documented name missing from ``import placerec`` fails here."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from cli_run import CliRunner

from placerec.cli.main import app

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def _blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)


def test_import_placerec_is_cheap_and_names_every_documented_function():
    """``import placerec`` must not load torch (the CLI's --help and a script's start pay for it), and
    every function the API table names must be there."""
    code = "import sys, placerec; print('torch' in sys.modules, sorted(placerec.__all__))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.startswith("False")
    import placerec

    names = set(re.findall(r"`placerec\.(\w+)\(", DOC.read_text(encoding="utf-8")))
    assert names and names <= set(placerec.__all__), names - set(placerec.__all__)
    for n in placerec.__all__:
        assert getattr(placerec, n).__doc__, f"placerec.{n} has no docstring"


def test_the_api_guide_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for block in _blocks("bash"):
        for line in block.strip().splitlines():
            args = shlex.split(line)
            assert args[0] == "placerec", line
            r = CliRunner().invoke(app, args[1:])
            assert r.exit_code == 0, (line, r.output)
    scope: dict = {}
    python = _blocks("python")
    assert len(python) >= 5
    for i, block in enumerate(python):
        try:
            exec(compile(block, f"docs/api.md python block {i + 1}", "exec"), scope)
        except Exception as e:  # pragma: no cover - the message says which block
            pytest.fail(f"docs/api.md python block {i + 1} failed: {type(e).__name__}: {e}")
    out = capsys.readouterr().out
    assert "references" in out and "recall@1" in out and "refused:" in out and "APE" in out
