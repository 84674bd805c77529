"""docs/walkthrough.md runs as written: its bash and Python blocks in document order, in one namespace,
in an empty folder. A command's option renamed, a video that no longer tracks, a pairs file in another
format or a step that stops writing what the page says it writes fails here."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from cli_run import CliRunner

from placerec.cli.main import app

DOC = Path(__file__).resolve().parents[1] / "docs" / "walkthrough.md"

pytest.importorskip("foxglove")  # step 5 writes an MCAP file (the [foxglove] extra, in [test])


def test_the_walkthrough_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    outputs = []
    for kind, block in re.findall(r"```(bash|python)\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S):
        if kind == "python":
            exec(compile(block, "docs/walkthrough.md", "exec"), scope)
            continue
        for line in block.strip().splitlines():
            args = shlex.split(line)
            assert args[0] == "placerec", line
            r = CliRunner().invoke(app, args[1:])
            assert r.exit_code == 0, (line, r.output)
            outputs.append(r.output)
    for f in ("idx/meta.json", "report/report.json", "drive.avi", "drive.tum", "drive.mcap", "pairs.txt"):
        assert (tmp_path / f).is_file(), f
    assert "answer:" in outputs[2]  # the query of step 2
    assert any(line.startswith('{"query": "drive.avi#t=') for line in outputs[5].splitlines())  # serve --frames
    assert "tracked poses over" in capsys.readouterr().out
