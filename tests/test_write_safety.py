"""The write-safety rule (placerec.outputs) on every command that writes: never over one of its
inputs, never over a file or into a folder placerec did not write, never through a link onto a
data file, with or without --overwrite; and the bytes of everything involved are unchanged.

Each case is a mistake a user makes: ``--out`` pointed at the input, at a file of the same
extension that is theirs, or at a link to their data. The bug each would catch: a writer that
checks the name or the extension instead of the content, or that resolves no symlinks, or that
checks only without --overwrite (four commands destroyed such files before this rule).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from placerec.cli.main import main

from placerec.models.embedder import build_embedder, save_checkpoint


def cli(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(e.value.code or 0), out + err


def snapshot(*paths: Path) -> dict[str, str]:
    """Every file under ``paths`` (links followed) -> digest of its bytes; links -> their target."""
    seen: dict[str, str] = {}
    for p in paths:
        if p.is_symlink():
            seen[f"link {p}"] = os.readlink(p)
        files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else []
        for f in files:
            seen[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
        if p.is_dir():
            seen[f"entries {p}"] = ",".join(sorted(e.name for e in p.iterdir()))
    return seen


@pytest.fixture(scope="module")
def w(tiny_wh: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A checkpoint, an index of tiny_wh's training sweeps, and the user's own files of each kind."""
    d = tmp_path_factory.mktemp("safety")
    ck = save_checkpoint(d / "model.pt", build_embedder("resnet18", "random", pooling="avg", input_size=32))
    rc = main_rc("index", "build", tiny_wh / "manifest.csv", "--out", d / "index", "--model", "resnet18",
                 "--weights", "random", "--size", "32", "--split", "train", "--workers", "0", "--quiet")
    assert rc == 0
    rows = list(csv.DictReader((tiny_wh / "manifest.csv").open()))
    image = tiny_wh / rows[0]["path"]
    user = d / "user"  # the user's own files, with placerec's names and extensions
    user.mkdir()
    torch.save({"weight": torch.ones(3)}, user / "weights.pt")  # a torch file, not placerec's
    (user / "model.onnx").write_bytes(b"\x08\x07an ONNX file of the user's")
    cv2.imwrite(str(user / "photo.png"), np.full((8, 8, 3), 200, np.uint8))
    shutil.copy(tiny_wh / "manifest.csv", user / "table.csv")
    folder = d / "notes"  # a folder of the user's, with placerec's own file names in it
    folder.mkdir()
    (folder / "manifest.csv").write_text("path,x,y\na.jpg,1,2\n")
    (folder / "camera.json").write_text("{}\n")
    (folder / "README.txt").write_text("my notes\n")
    (folder / "report.json").write_text(json.dumps({"mine": 1}))
    return {"wh": tiny_wh, "ck": ck, "index": d / "index", "image": image, "user": user, "folder": folder, "d": d}


def main_rc(*args: object) -> int:
    try:
        main([str(a) for a in args])
    except SystemExit as e:
        return int(e.code or 0)
    return 0


# (command with OUT in place of the output, the output's extension or "dir", the case's own input)
def commands(w: dict[str, Path]) -> dict[str, tuple[list[object], str, Path | None]]:
    wh, ck, idx = w["wh"], w["ck"], w["index"]
    man, unl = wh / "manifest.csv", wh / "unlabelled"
    fast = ["--epochs", "1", "--quiet"]
    return {
        "export": (["export", ck, "--onnx", "OUT", "--overwrite"], ".onnx", ck),
        "train": (["train", man, "--task", "embed", "--out", "OUT", "--init", ck, "--size", "32", *fast, "--overwrite"], ".pt", ck),
        "train --sensors": (["train", man, "--task", "classify", "--sensors", "camera", "--out", "OUT", *fast, "--overwrite"], ".pt", man),
        "adapt": (["adapt", unl, "--out", "OUT", "--model", "resnet18", "--init", ck, "--quiet", "--overwrite"], ".pt",
                  ck),
        "pretrain": (["pretrain", unl, "--out", "OUT", "--size", "32", *fast, "--overwrite"], ".pt",
                     unl / "manifest.csv"),
        "odometry train": (["odometry", "train", man, "--out", "OUT", "--quiet", "--overwrite"], ".pt", man),
        "odometry run": (["odometry", "run", man, "--model", ck, "--out", "OUT", "--overwrite"], ".csv", man),
        "pretrain preview": (["pretrain", "preview", w["image"], "--out", "OUT", "--overwrite"], ".png", w["image"]),
        "synth preview": (["synth", "preview", wh, "--out", "OUT", "--overwrite"], ".png", w["image"]),
        "synth warehouse": (["synth", "warehouse", "OUT", "--sweeps", "2", "--unlabelled", "0", "--size", "64",
                             "--overwrite", "--quiet"], "dir", None),
        "evaluate": (["evaluate", idx, man, "--split", "test", "--out", "OUT", "--overwrite", "--quiet"], "dir", idx),
        "evaluate --track": (["evaluate", idx, man, "--track", "--out", "OUT", "--overwrite", "--quiet"], "dir", idx),
        "index build": (["index", "build", man, "--out", "OUT", "--overwrite", "--quiet"], "dir", wh),
        "embed": (["embed", man, "--out", "OUT", "--quiet"], "dir", wh),
        "ingest": (["ingest", man, "--out", "OUT", "--image-topic", "/camera", "--overwrite"], "dir", man),
        "demo": (["demo", "--out", "OUT", "--quiet"], "dir", None),
    }


def foreign(w: dict[str, Path], ext: str) -> Path:
    """The user's own file (or folder) of the output's kind."""
    if ext == "dir":
        return w["folder"]
    return w["user"] / {".pt": "weights.pt", ".onnx": "model.onnx", ".png": "photo.png", ".csv": "table.csv"}[ext]


NAMES = ["export", "train", "train --sensors", "adapt", "pretrain", "odometry train", "odometry run",
         "pretrain preview", "synth preview", "synth warehouse", "evaluate", "evaluate --track", "index build",
         "embed", "ingest", "demo"]


@pytest.mark.parametrize("case", ["own input", "foreign file", "link to data"])
@pytest.mark.parametrize("name", NAMES)
def test_no_command_writes_over_an_input_a_foreign_file_or_a_link_to_data(name, case, w, capsys, tmp_path):
    args, ext, own_input = commands(w)[name]
    if case == "own input":
        if own_input is None:
            pytest.skip(f"{name} reads no input it could write over")
        out = own_input
    elif case == "foreign file":
        out = foreign(w, ext)
    else:  # a link named like the output, to a data file (or the data set's folder)
        out = tmp_path / ("data_link" if ext == "dir" else f"out{ext}")
        out.symlink_to(w["wh"] / "sweep_00" if ext == "dir" else w["image"])
    watched = [out, w["wh"], w["ck"], w["index"], w["user"], w["folder"]]
    before = snapshot(*watched)
    rc, text = cli(capsys, *[out if a == "OUT" else a for a in args])
    assert rc in (1, 2), (name, case, text)
    assert "Traceback" not in text, text
    errors = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, text
    assert str(out) in errors[0], errors[0]  # refused for the output, not for some other reason
    assert snapshot(*watched) == before, (name, case, errors[0])
