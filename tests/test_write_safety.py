"""The write-safety rule (placerec.core.outputs) on every command that writes: never over one of its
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
from cli_run import HANG_S, cli, main_rc

from placerec.models.embedder import build_embedder, save_checkpoint

_DIGESTS: dict[tuple[str, int, int, int, int], str] = {}


def _digest(f: Path) -> str:
    """sha256 of a file's bytes, read again only where its inode, size, mtime or ctime changed (any write
    changes the ctime, which no one can set back, and a replacement the inode; a same-size write in place
    within the clock tick of the snapshot would be missed, and no command writes that fast after starting):
    the data sets' images were hashed over and over (21,518 hashes, 4.1 s)."""
    st = f.stat()
    key = (str(f), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if key not in _DIGESTS:
        _DIGESTS[key] = hashlib.sha256(f.read_bytes()).hexdigest()
    return _DIGESTS[key]


def snapshot(*paths: Path) -> dict[str, str]:
    """Every file under ``paths`` (links followed) -> digest of its bytes; links -> their target."""
    seen: dict[str, str] = {}
    for p in paths:
        if p.is_symlink():
            seen[f"link {p}"] = os.readlink(p)
        files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else []
        for f in files:
            seen[str(f)] = _digest(f)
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
    (user / "truth.tum").write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")  # a TUM file of the user's
    (user / "theirs.rrd").write_bytes(b"RRF2 a recording of the user's")
    folder = d / "notes"  # a folder of the user's, with placerec's own file names in it
    folder.mkdir()
    (folder / "manifest.csv").write_text("path,x,y\na.jpg,1,2\n")
    (folder / "camera.json").write_text("{}\n")
    (folder / "README.txt").write_text("my notes\n")
    (folder / "report.json").write_text(json.dumps({"mine": 1}))
    return {"wh": tiny_wh, "ck": ck, "index": d / "index", "image": image, "user": user, "folder": folder, "d": d}


# (command with OUT in place of the output, the output's extension or "dir", the case's own input)
def commands(w: dict[str, Path]) -> dict[str, tuple[list[object], str, Path | None]]:
    wh, ck, idx = w["wh"], w["ck"], w["index"]
    man, unl = wh / "manifest.csv", wh / "unlabelled"
    fast = ["--epochs", "1", "--quiet"]
    return {
        "export": (["export", ck, "--onnx", "OUT", "--overwrite"], ".onnx", ck),
        "train": (["train", man, "--task", "embed", "--out", "OUT", "--init", ck, "--size", "32", *fast,
                   "--overwrite"], ".pt", ck),
        "train --sensors": (["train", man, "--task", "classify", "--sensors", "camera", "--out", "OUT", "--quiet",
                             "--overwrite"], ".pt", man),  # the camera matched to references: nothing to train
        "adapt": (["adapt", unl, "--out", "OUT", "--model", "resnet18", "--init", ck, "--quiet", "--overwrite"], ".pt",
                  ck),
        "pretrain": (["pretrain", unl, "--out", "OUT", "--size", "32", *fast, "--overwrite"], ".pt",
                     unl / "manifest.csv"),
        "odometry train": (["odometry", "train", man, "--out", "OUT", "--quiet", "--overwrite"], ".pt", man),
        "odometry run": (["odometry", "run", man, "--model", ck, "--out", "OUT", "--overwrite"], ".csv", man),
        "odometry run --tum": (["odometry", "run", man, "--model", ck, "--tum", "OUT", "--overwrite"], ".tum", man),
        "odometry run --rerun": (["odometry", "run", man, "--model", ck, "--rerun", "OUT", "--overwrite"], ".rrd", man),
        "track --tum": (["track", idx, man, "--tum", "OUT", "--overwrite", "--quiet"], ".tum", man),
        "track --rerun": (["track", idx, man, "--rerun", "OUT", "--overwrite", "--quiet"], ".rrd", man),
        "evaluate --rerun": (["evaluate", idx, man, "--split", "test", "--rerun", "OUT", "--overwrite", "--quiet"],
                             ".rrd", idx),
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
    return w["user"] / {".pt": "weights.pt", ".onnx": "model.onnx", ".png": "photo.png", ".csv": "table.csv",
                        ".tum": "truth.tum", ".rrd": "theirs.rrd"}[ext]


NAMES = ["export", "train", "train --sensors", "adapt", "pretrain", "odometry train", "odometry run",
         "odometry run --tum", "odometry run --rerun", "track --tum", "track --rerun", "evaluate --rerun",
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


# ----------------------------------------------------------------------------- the cases, one by one


def test_export_replaces_only_its_own_earlier_export_and_only_when_asked(w, capsys, tmp_path):
    """(1) export wrote over anything, its own input checkpoint included."""
    out = tmp_path / "e.onnx"
    assert cli(capsys, "export", w["ck"], "--onnx", out)[0] == 0
    first = out.read_bytes()
    rc, text = cli(capsys, "export", w["ck"], "--onnx", out)
    assert rc == 2 and "earlier ONNX export" in text and "--overwrite" in text and out.read_bytes() == first
    assert cli(capsys, "export", w["ck"], "--onnx", out, "--overwrite")[0] == 0
    before = w["ck"].read_bytes()
    rc, text = cli(capsys, "export", w["ck"], "--onnx", w["ck"])
    assert rc == 2 and "input of this command" in text and w["ck"].read_bytes() == before


def test_adapt_run_again_is_refused_unless_resumed_or_overwritten(w, capsys, tmp_path):
    """(3) an adapt re-run replaced the earlier model silently (and broke every index built from it)."""
    out = tmp_path / "ad.pt"
    # Lite0's regional descriptor (2,736 dims) whitens in a second; ResNet18's (6,912) took 49 s a run here
    args = ["adapt", w["wh"] / "sweep_00", "--out", out, "--model", "efficientnet_lite0", "--init", "random",
            "--size", "32", "--whiten", "4", "--whitening", "pca", "--workers", "0", "--quiet"]
    rc, text = cli(capsys, *args)
    assert rc == 0, text
    first = out.read_bytes()
    rc, text = cli(capsys, *args)
    assert rc == 2 and "--resume" in text and "--overwrite" in text and out.read_bytes() == first, text
    rc, text = cli(capsys, *args, "--overwrite")
    assert rc == 0, text


def _sizes(d: Path) -> set[tuple[int, int]]:
    return {cv2.imread(str(f)).shape[:2] for f in d.rglob("*.jpg")}


def test_a_data_set_is_never_rendered_over_with_other_settings(capsys, tmp_path):
    """(4) a re-render with other --size kept the old images and rewrote manifest.csv and camera.json."""
    d = tmp_path / "wh"
    base = ["synth", "warehouse", d, "--rows", "3", "--cols", "2", "--sweeps", "2", "--unlabelled", "2", "--quiet"]
    assert cli(capsys, *base, "--size", "32")[0] == 0
    before = snapshot(d)
    rc, text = cli(capsys, *base, "--size", "48")
    assert rc == 2 and "other settings" in text and "size 32 (now 48)" in text, text
    assert snapshot(d) == before
    img = sorted(d.glob("sweep_00/*.jpg"))[0]
    img.unlink()  # an interrupted run: the same settings complete it, without --overwrite
    assert cli(capsys, *base, "--size", "32")[0] == 0 and snapshot(d) == before
    assert cli(capsys, *base, "--size", "48", "--overwrite")[0] == 0
    assert _sizes(d) == {(48, 48)}  # every image anew, none of the 32 px ones left
    listed = {r["path"] for r in csv.DictReader((d / "manifest.csv").open())}
    assert listed == {str(f.relative_to(d)) for f in d.glob("sweep_*/*.jpg")}
    assert json.loads((d / "scene.json").read_text())["size"] == 48


def test_training_that_takes_no_step_is_an_error_and_writes_nothing(tmp_path):
    """(5) odometry train on 2 sweeps wrote a model after zero optimiser steps."""
    from placerec.core.errors import PlacerecError
    from placerec.training.trainer import OptimConfig, RunFiles, Task, fit

    class Empty(Task):
        name = "lidar odometry"

        def __init__(self) -> None:
            self.net = torch.nn.Linear(2, 2)
            self.tr = [0]  # one pair: no batch of two
            self.meta = {}

        def batches(self, epoch):
            return []

        def step(self, batch):
            raise AssertionError("no batch to step on")

        def state(self):
            return {}

    files = RunFiles(best=tmp_path / "m.pt", last=tmp_path / "m.last.pt")
    with pytest.raises(PlacerecError, match=r"took no training step \(1 training example"):
        fit(Empty(), OptimConfig(epochs=2, batch=32), files)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def _rows_manifest(tmp_path: Path, rows: list[dict[str, object]], cols: list[str]):
    from placerec.data.manifest import read_manifest, write_manifest

    for r in rows:
        (tmp_path / str(r["path"])).write_bytes(b"")
    write_manifest(tmp_path / "m.csv", rows, cols)
    return read_manifest(tmp_path / "m.csv")


def test_a_timestamp_that_goes_backwards_is_an_error_naming_its_line(tmp_path):
    """(6) frames out of time order were re-sorted without a word (frame 10 became second)."""
    from placerec.core.errors import PlacerecError
    from placerec.data.sequences import sequences_of

    t = [0.0, 0.1, 0.2, 0.3, 5.0, 0.5, 0.6]
    m = _rows_manifest(tmp_path, [{"path": f"f{i}.jpg", "timestamp": v} for i, v in enumerate(t)],
                       ["path", "timestamp"])
    with pytest.raises(PlacerecError, match=r"line 7 \(f5.jpg\): timestamp 0.5 is earlier"):
        sequences_of(m)
    t[4] = 0.4
    m = _rows_manifest(tmp_path, [{"path": f"f{i}.jpg", "timestamp": v} for i, v in enumerate(t)],
                       ["path", "timestamp"])
    assert [g.tolist() for g in sequences_of(m)] == [list(range(7))]


@pytest.mark.parametrize("value", ["2", "abc", "nan", "-1"])
def test_a_kidnap_value_that_is_not_yes_or_no_is_an_error(tmp_path, value):
    """(7) kidnap values other than 0/1/yes were read as "no kidnap"."""
    from placerec.core.errors import PlacerecError
    from placerec.data.manifest import kidnap_flags

    rows = [{"path": f"f{i}.jpg", "kidnap": v} for i, v in enumerate(["0", "", "yes", value])]
    with pytest.raises(PlacerecError, match=rf"line 5 \(f3.jpg\): kidnap '{value}' is not 1 or 0"):
        kidnap_flags(_rows_manifest(tmp_path, rows, ["path", "kidnap"]))
    rows[3]["kidnap"] = "True"
    assert kidnap_flags(_rows_manifest(tmp_path, rows, ["path", "kidnap"])).tolist() == [False, False, True, True]


def test_vectors_changed_on_disk_are_never_used(tmp_path, caplog):
    caplog.set_level("WARNING")
    """(8) rows of a cached shard rolled by hand were used as the vectors (cosine 0.74 to the right ones)."""
    from placerec.core.errors import PlacerecError
    from placerec.data.omni import CameraGeometry
    from placerec.inference.features import FeatureStore, StoreSpec, open_cache_store
    from placerec.models.embedder import load_model

    spec = StoreSpec.of(load_model("resnet18", weights="random", input_size=32), CameraGeometry.parse("32,32,30"))
    store = FeatureStore.create(tmp_path / "f", spec)
    vecs = np.random.default_rng(0).normal(size=(4, store.dim)).astype(np.float32)
    store.append(["a", "b", "c", "d"], vecs)
    shard = next((tmp_path / "f" / "shards").glob("*.npz"))
    with np.load(shard) as z:
        parts = {k: z[k] for k in z.files}
    parts["vecs"] = np.roll(parts["vecs"], 1, axis=0)  # the same vectors, each under another key
    with shard.open("wb") as fh:
        np.savez(fh, **parts)
    with pytest.raises(PlacerecError, match="not the ones written"):
        FeatureStore.open(tmp_path / "f")
    cache = tmp_path / "cache"
    store = open_cache_store(cache, spec)
    store.append(["a", "b"], vecs[:2])
    shard = next(store.path.glob("shards/*.npz"))
    with np.load(shard) as z:
        parts = {k: z[k] for k in z.files}
    parts["vecs"] = parts["vecs"][::-1].copy()
    with shard.open("wb") as fh:
        np.savez(fh, **parts)
    again = open_cache_store(cache, spec)  # a cache is only a speed-up: started again, the images re-embedded
    assert again is not None and len(again) == 0 and "unusable" in caplog.text


def test_index_add_keeps_a_private_index_private(w, capsys, tmp_path):
    """(9) index add on a 0700/0600 index left it 0755/0644."""
    idx = tmp_path / "idx"
    shutil.copytree(w["index"], idx)
    os.chmod(idx, 0o700)
    for f in idx.iterdir():
        os.chmod(f, 0o600)
    rows = list(csv.DictReader((w["wh"] / "manifest.csv").open()))[:2]
    new = tmp_path / "new.csv"
    with new.open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows([{**r, "path": str(w["wh"] / r["path"])} for r in rows])
    assert cli(capsys, "index", "add", idx, new, "--workers", "0", "--quiet")[0] == 0
    assert idx.stat().st_mode & 0o777 == 0o700
    assert {f.stat().st_mode & 0o777 for f in idx.iterdir()} == {0o600}


def test_a_damaged_meta_json_is_named_and_a_missing_label_is_an_error(w, capsys, tmp_path):
    """(11) a corrupt meta.json field was reported as a bad --label/--search-params the user never gave;
    a missing label silently voted on cells."""
    img = w["image"]
    for change, word in (({"label": "grid:-1"}, "label 'grid:-1'"), ({"label": None}, "no 'label' field"),
                         ({"search": {"search_params": "nprobe=abc"}}, "search_params 'nprobe=abc'")):
        idx = tmp_path / f"idx{len(word)}"
        shutil.copytree(w["index"], idx)
        meta = json.loads((idx / "meta.json").read_text())
        for k, v in change.items():
            meta.pop(k) if v is None else meta.__setitem__(k, v)
        (idx / "meta.json").write_text(json.dumps(meta))
        rc, text = cli(capsys, "query", idx, img)
        assert rc == 1 and "meta.json" in text and word in text and "--label" not in text, text
        assert "--search-params" not in text and "Traceback" not in text


def test_a_full_disk_names_the_file_and_the_int8_line_has_no_nan(tmp_path):
    """(12) disk full during evaluate --out said "No space left" naming no file; index info of an int8
    index that fell back to fp32 printed nan/None; torch warnings leaked on a legacy-pickle .pt."""
    import errno
    import warnings

    from placerec.core.errors import PlacerecError
    from placerec.core.io import atomic_dir, load_torch
    from placerec.inference.build import _int8_text

    with pytest.raises(OSError) as e, atomic_dir(tmp_path / "rep") as tmp:
        (tmp / "a.json").write_text("{}")
        raise OSError(errno.ENOSPC, "No space left on device")  # as numpy and torch raise it: no file named
    assert e.value.filename == str(tmp_path / "rep")
    with pytest.raises(OSError) as e, atomic_dir(tmp_path / "rep") as tmp:
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp / "per_query.csv"))
    assert e.value.filename == str(tmp_path / "rep" / "per_query.csv")  # the report's name, not the temp folder's
    line = _int8_text({"accepted": False, "why_not": "ONNX Runtime has no int8 kernels here"})
    assert line == "not used (ONNX Runtime has no int8 kernels here)"
    legacy = tmp_path / "old.pt"
    torch.save({"w": torch.ones(2)}, legacy, _use_new_zipfile_serialization=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning fails the test
        with pytest.raises(PlacerecError, match="not a placerec checkpoint"):
            load_torch(legacy, "placerec.checkpoint", "checkpoint", "", "", "")


def test_no_library_warning_reaches_the_terminal(w, tmp_path):
    """A torch UserWarning leaked on a legacy-pickle .pt and on a zero-step run; the CLI keeps every
    library warning from stderr (placerec's own messages are log lines), unless -W asks for them."""
    import subprocess
    import sys

    code = ("import warnings, sys; import placerec.inference.build as b; orig = b.index_summary\n"
            "def noisy(*a):\n    warnings.warn('a library says hi', UserWarning)\n    return orig(*a)\n"
            "b.index_summary = noisy\nfrom placerec.cli.main import main\nmain(['index', 'info', sys.argv[1]])\n")
    for flags, shown in (([], False), (["-W", "default"], True)):
        p = subprocess.run([sys.executable, *flags, "-c", code, str(w["index"])], capture_output=True, text=True,
                           cwd=tmp_path, timeout=HANG_S)
        assert p.returncode == 0, p.stderr
        assert ("a library says hi" in p.stderr) == shown, p.stderr


@pytest.mark.parametrize("path, value", [
    (("rotations",), "abc"), (("rotations",), -1), (("rotations",), None), (("backend",), "torch"),
    (("model", "config", "init"), None), (("model", "config", "seed"), "abc"), (("model", "config", "mean"), None),
    (("model", "config", "pooling"), []), (("model", "config", "proj_dim"), "abc"), (("geometry", "width"), "abc"),
])
def test_a_damaged_meta_json_field_is_one_line_naming_meta_json(w, capsys, tmp_path, path, value):
    """Found by a new user: ten meta.json fields edited by hand gave tracebacks in query."""
    idx = tmp_path / "idx"
    shutil.copytree(w["index"], idx)
    meta = json.loads((idx / "meta.json").read_text())
    node = meta
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (idx / "meta.json").write_text(json.dumps(meta))
    rc, text = cli(capsys, "query", idx, w["image"])
    errors = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert rc == 1 and "Traceback" not in text and len(errors) == 1 and "meta.json" in errors[0], text
    before = snapshot(idx)  # and index add never extends an index that query refuses (it did, for rotations)
    rc, text = cli(capsys, "index", "add", idx, w["wh"] / "manifest.csv", "--split", "test", "--quiet")
    assert rc == 1 and "meta.json" in text and snapshot(idx) == before, text


def test_index_add_refuses_a_damaged_shard(tmp_path):
    """Bug caught (issue #42 §2): index add appended to an index whose shards/000.faiss was truncated (only
    serve --engine ray noticed)."""
    from placerec.core.errors import PlacerecError
    from placerec.index.sharded import check_shards, digest

    (tmp_path / "shards").mkdir()
    data = b"faiss shard bytes" * 100
    (tmp_path / "shards" / "000.faiss").write_bytes(data)
    records = [{"file": "shards/000.faiss", "first_id": 0, "count": 3, "sha256": digest(data)}]
    check_shards(tmp_path, records)  # intact: passes
    (tmp_path / "shards" / "000.faiss").write_bytes(data[:-7])
    with pytest.raises(PlacerecError, match=r"000\.faiss: missing or damaged"):
        check_shards(tmp_path, records)
    (tmp_path / "shards" / "000.faiss").unlink()
    with pytest.raises(PlacerecError, match="missing or damaged"):
        check_shards(tmp_path, records)


# ----------------------------------------------------------------------------- found by a new user


def test_a_rerender_never_deletes_the_users_files_inside_a_data_set(capsys, tmp_path):
    """synth warehouse --overwrite with other settings deleted every entry of the folder, a user's
    notes inside a sweep folder and hidden files included."""
    d = tmp_path / "wh"
    base = ["synth", "warehouse", d, "--rows", "3", "--cols", "2", "--unlabelled", "0", "--size", "32", "--quiet"]
    assert cli(capsys, *base, "--sweeps", "2")[0] == 0
    for mine in (d / "sweep_00" / "notes.txt", d / ".mynotes", d / "sweep_notes.txt"):
        mine.write_text("mine")
        before = snapshot(d)
        rc, text = cli(capsys, *base, "--sweeps", "3", "--overwrite")
        assert rc == 2 and mine.name in text and snapshot(d) == before, text
        mine.unlink()
    assert cli(capsys, *base, "--sweeps", "3", "--overwrite")[0] == 0


def test_a_demo_folder_is_one_the_demo_made(capsys, tmp_path):
    """demo --out X took a folder holding only a data set of the user's for its own and re-rendered it."""
    x = tmp_path / "x"
    assert cli(capsys, "synth", "warehouse", x / "warehouse", "--rows", "3", "--cols", "2", "--sweeps", "2",
               "--unlabelled", "0", "--size", "32", "--quiet")[0] == 0
    before = snapshot(x)
    rc, text = cli(capsys, "demo", "--out", x, "--quiet")
    assert rc == 2 and "not a placerec demo" in text and snapshot(x) == before, text
    (tmp_path / "f").write_text("mine")
    rc, text = cli(capsys, "demo", "--out", tmp_path / "f", "--quiet")
    assert rc == 2 and "is a file" in text and (tmp_path / "f").read_text() == "mine", text


@pytest.mark.parametrize("name", ["run.png", "run.pth", "run", "."])
def test_a_training_out_is_a_pt_file(name, w, capsys, tmp_path, monkeypatch):
    """train --out run.png wrote the plot over the model; --out a.pth resumed and rewrote a.pt's run."""
    monkeypatch.chdir(tmp_path)
    rc, text = cli(capsys, "train", w["wh"] / "manifest.csv", "--task", "classify", "--size", "32", "--epochs", "1",
                   "--out", name, "--quiet")
    assert rc == 2 and ("NAME.pt" in text or "is a folder" in text) and sorted(os.listdir(tmp_path)) == [], text


def test_a_run_never_replaces_a_log_plot_or_config_of_the_users(w, capsys, tmp_path):
    """With an earlier run in OUT, the plot, log and config beside it were replaced unchecked."""
    out = tmp_path / "m.pt"
    args = ["train", w["wh"] / "manifest.csv", "--task", "classify", "--size", "32", "--epochs", "1", "--workers", "0",
            "--out", out, "--quiet"]
    assert cli(capsys, *args)[0] == 0
    cv2.imwrite(str(out.with_suffix(".png")), np.full((8, 8, 3), 9, np.uint8))  # the user's photo under the name
    before = snapshot(out.with_suffix(".png"))
    rc, text = cli(capsys, *args, "--overwrite")
    assert rc == 2 and "m.png" in text and snapshot(out.with_suffix(".png")) == before, text


def test_nothing_is_written_inside_an_index(w, capsys, tmp_path):
    """embed --out INDEX/F, evaluate --features INDEX/G and train --out INDEX/m.pt wrote into the index
    (whose next add then refused, or silently dropped them)."""
    idx = tmp_path / "idx"
    shutil.copytree(w["index"], idx)
    before = snapshot(idx)
    man = w["wh"] / "manifest.csv"
    for args in (["embed", man, "--model", idx, "--out", idx / "F", "--quiet"],
                 ["evaluate", idx, man, "--split", "test", "--rotations", "1", "--features", idx / "G", "--quiet"],
                 ["train", man, "--task", "classify", "--out", idx / "m.pt", "--quiet"],
                 ["export", w["ck"], "--onnx", idx / "x.onnx"]):
        rc, text = cli(capsys, *args)
        assert rc in (1, 2) and "inside the index" in text and snapshot(idx) == before, (args, text)


def test_embed_never_deletes_a_file_of_the_users_in_shards(w, capsys, tmp_path):
    f = tmp_path / "F"
    man = w["wh"] / "manifest.csv"
    assert cli(capsys, "embed", man, "--model", w["index"], "--split", "train", "--out", f, "--quiet")[0] == 0
    (f / "shards" / "mine.npz").write_bytes(b"mine")
    assert cli(capsys, "embed", man, "--model", w["index"], "--split", "test", "--out", f, "--quiet")[0] == 0
    assert (f / "shards" / "mine.npz").read_bytes() == b"mine"


def test_a_batch_of_one_or_a_single_training_row_is_refused_in_one_line(w, capsys, tmp_path):
    rc, text = cli(capsys, "train", w["wh"] / "manifest.csv", "--task", "classify", "--batch", "1", "--out",
                   tmp_path / "b.pt", "--quiet")
    assert rc == 2 and "--batch must be >= 2" in text, text


def test_nothing_is_written_among_the_images_of_an_input(w, capsys, tmp_path):
    """Bug caught (issue #42 §2): train --out wh/sweep_00/m.pt, evaluate --out wh/sweep_02/rep, index build --out
    wh/sweep_00/idx, adapt --out and embed --out inside an image folder of their own manifest were written
    (a plot among the images is read as one by the next run over that folder). A folder beside the images is
    still fine."""
    from placerec.data.manifest import sample_folders

    wh = tmp_path / "wh"
    shutil.copytree(w["wh"], wh)
    man = wh / "manifest.csv"
    before = snapshot(wh)
    idx, s0, s2 = w["index"], wh / "sweep_00", wh / "sweep_02"
    for args in (["train", man, "--task", "classify", "--out", s0 / "m.pt", "--size", "32", "--quiet"],
                 ["evaluate", idx, man, "--split", "test", "--out", s2 / "rep", "--quiet"],
                 ["index", "build", man, "--out", s0 / "idx", "--quiet"],
                 ["adapt", man, "--out", s2 / "m.pt", "--model", "resnet18", "--quiet"],
                 ["embed", man, "--out", s0 / "F", "--quiet"],
                 ["evaluate", idx, man, "--track", "--out", s0 / "rep", "--quiet"]):
        rc, text = cli(capsys, *args)
        assert rc in (1, 2) and "inside the input folder" in text and "sweep_0" in text, (args, text)
        assert snapshot(wh) == before, args
    assert sample_folders(man) == [s0, wh / "sweep_01", s2] and sample_folders(wh / "unlabelled") == [wh / "unlabelled"]
    table = tmp_path / "odo.csv"  # a robot's sweeps count as its samples too
    table.write_text("path,lidar\nimg/a.jpg,scans/a.npy\nr7,\n")  # r7: a radio row's name, no file
    for f in ("img/a.jpg", "scans/a.npy"):
        (tmp_path / f).parent.mkdir()
        (tmp_path / f).write_bytes(b"x")
    assert sample_folders(table) == [tmp_path / "img", tmp_path / "scans"]
    (tmp_path / "flat.jpg").write_bytes(b"x")  # images beside their manifest: its folder is the user's, not an input
    table.write_text("path\nflat.jpg\nimg/a.jpg\n")
    assert sample_folders(table) == [tmp_path / "img"]
    rc, text = cli(capsys, "evaluate", idx, man, "--split", "test", "--out", wh / "rep", "--quiet")
    assert rc == 0, text  # beside the image folders, in the data set's own folder: allowed


def test_tum_must_name_a_new_file(w, capsys, tmp_path, monkeypatch):
    """Bugs caught (issue #42 §2): --tum . was a traceback ('PosixPath('.') has an empty name'), and --tum naming
    the input manifest wrote NAME.SEQ.csv files beside it, into the input folder."""
    wh = tmp_path / "wh"
    shutil.copytree(w["wh"], wh)
    man = wh / "manifest.csv"
    before = snapshot(wh)
    monkeypatch.chdir(tmp_path)
    for args in (["track", w["index"], man, "--tum", ".", "--quiet"],
                 ["odometry", "run", man, "--model", w["ck"], "--tum", str(tmp_path)],
                 ["track", w["index"], man, "--tum", man, "--quiet"],
                 ["odometry", "run", man, "--model", w["ck"], "--tum", man]):
        rc, text = cli(capsys, *args)
        assert rc in (1, 2) and "--tum" in text and ("is a folder" in text or "input" in text), (args, text)
        assert "Traceback" not in text and len(text.strip().splitlines()) == 1, text
        assert snapshot(wh) == before, args


def test_a_run_replaces_only_a_model_of_its_own_command(w, capsys, tmp_path):
    """Bug caught (issue #42 §2): adapt --overwrite (and pretrain --overwrite) replaced a model that train wrote,
    a result of another kind."""
    ck = tmp_path / "trained.pt"
    shutil.copy(w["ck"], ck)  # an embedder as train writes it
    before = snapshot(ck)
    for args in (["adapt", w["wh"] / "unlabelled", "--out", ck, "--model", "resnet18", "--quiet", "--overwrite"],
                 ["pretrain", w["wh"] / "unlabelled", "--out", ck, "--size", "32", "--epochs", "1", "--quiet",
                  "--overwrite"]):
        rc, text = cli(capsys, *args)
        # the line says what the file is (a new user's pass: it said "is not a placerec run's checkpoint")
        assert rc in (1, 2) and f"is a model placerec train wrote, not placerec {args[0]}" in text, (args, text)
        assert "not a placerec" not in text and snapshot(ck) == before


def test_an_embed_stopped_by_a_bad_image_leaves_no_empty_store(w, capsys, tmp_path):
    """Bug caught (issue #42 §2): embed refused on a bad image left features.json without shards, and a retry with
    another --model was then refused as another embedder's store."""
    data = tmp_path / "data"
    shutil.copytree(w["wh"] / "unlabelled", data)
    (data / "zz_broken.jpg").write_bytes(b"not a jpeg")
    feats = tmp_path / "F"
    rc, text = cli(capsys, "embed", data, "--out", feats, "--model", "resnet18", "--size", "32", "--batch", "64",
                   "--workers", "0", "--quiet")
    assert rc == 1 and "zz_broken.jpg" in text and not feats.exists(), text
    (data / "zz_broken.jpg").unlink()
    rc, text = cli(capsys, "embed", data, "--out", feats, "--model", "efficientnet_lite0", "--size", "32",
                   "--workers", "0", "--quiet")
    assert rc == 0 and (feats / "features.json").is_file(), text


def test_an_output_folder_that_cannot_be_written_is_refused_before_any_work(capsys, tmp_path, monkeypatch,
                                                                           tiny_wh):
    """A local index build into a read-only folder embedded every reference, then failed on its lock file
    (a new user's, on a read-only mount). Refused now in one line naming the folder, before anything is
    embedded. Plausible bugs: the check missing, or asking about ``--out`` itself (not there yet) instead
    of the folder it is written in. (Read-only is simulated: os.access says no for that folder, as it does
    on a read-only mount or without permission; root passes chmod.)"""
    import placerec.core.outputs as outputs
    import placerec.inference.build as build

    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(outputs.os, "access", lambda p, mode: Path(p) != ro and real_access(p, mode))

    def embedded(*a, **k):  # noqa: ANN002, ANN003
        raise AssertionError("embedded before the output folder was checked")

    monkeypatch.setattr(build, "embed_manifest", embedded)
    rc, out = cli(capsys, "index", "build", tiny_wh / "manifest.csv", "--out", ro / "sub" / "idx", "--model",
                  "resnet18", "--weights", "random", "--size", "32", "--workers", "0", "--quiet")
    assert rc != 0 and "Traceback" not in out and len(out.strip().splitlines()) == 1, out
    assert f"{ro} is not writable" in out and "write to a writable folder" in out
    assert not (ro / "sub").exists()


def test_an_output_that_is_a_mount_point_is_refused_before_any_work(capsys, tmp_path, monkeypatch, tiny_wh):
    """A result is built beside --out and renamed over it; a mount point refuses the rename (EBUSY), so a new
    user's build into a mounted folder ran to the end, then failed with 'Device or resource busy'. Refused
    now, before the embedding, with the fix (a folder inside it). Plausible bug: the check only for a folder
    that does not exist yet. (The mount is simulated: os.path.ismount says yes for that folder.)"""
    import placerec.core.outputs as outputs
    import placerec.inference.build as build

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    real_ismount = os.path.ismount
    monkeypatch.setattr(outputs.os.path, "ismount", lambda p: Path(p) == mnt or real_ismount(p))

    def embedded(*a, **k):  # noqa: ANN002, ANN003
        raise AssertionError("embedded before the output folder was checked")

    monkeypatch.setattr(build, "embed_manifest", embedded)
    rc, out = cli(capsys, "index", "build", tiny_wh / "manifest.csv", "--out", mnt, "--model", "resnet18",
                  "--weights", "random", "--size", "32", "--workers", "0", "--quiet")
    assert rc != 0 and len(out.strip().splitlines()) == 1 and "is a mount point" in out and str(mnt / "out") in out
