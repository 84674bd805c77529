"""Bad input through the command line: one line on stderr naming the file or option, exit status
1 (bad data) or 2 (bad command line), no traceback, and nothing already written is damaged.

Each case is a mistake a user makes; the words asserted are those that tell them what to fix.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import faiss
import numpy as np
import pytest
import torch

from placerec.cli.main import main
from placerec.core.errors import OptionError
from placerec.models.embedder import read_checkpoint


def cli(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(e.value.code or 0), out, err


def one_error(capsys: pytest.CaptureFixture[str], *args: object, code: int = 1, words: tuple[str, ...] = ()
              ) -> str:
    """Run a command that must fail; return its single error line after checking it."""
    rc, out, err = cli(capsys, *args)
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert rc == code, (rc, out, err)
    assert "Traceback" not in err and "Traceback" not in out, err
    assert len(errors) == 1, err
    for w in words:
        assert w in errors[0], (w, errors[0])
    return errors[0]


def strict_json(text: str) -> object:
    def no_constants(name: str) -> None:
        raise AssertionError(f"invalid JSON token {name}")

    return json.loads(text, parse_constant=no_constants)


# ----------------------------------------------------------------------------- data


@pytest.fixture(scope="module")
def data(tiny_wh: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 labelled images of tiny_wh in a folder of their own, with a camera.json copy."""
    out = tmp_path_factory.mktemp("bad_input")
    rows = list(csv.DictReader((tiny_wh / "manifest.csv").open()))[:12]
    for r in rows:
        (out / Path(r["path"]).name).write_bytes((tiny_wh / r["path"]).read_bytes())
    shutil.copy(tiny_wh / "camera.json", out / "camera.json")
    write(out / "m.csv", ["path", "x", "y", "cell"], [[Path(r["path"]).name, r["x"], r["y"], r["cell"]] for r in rows])
    return out


@pytest.fixture(scope="module")
def index(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bad_index") / "idx"
    with pytest.raises(SystemExit) as e:
        main(["index", "build", str(data / "m.csv"), "--out", str(out), "--model", "resnet18", "--size", "64",
              "--quiet", "--workers", "0", "--no-cache"])
    assert e.value.code == 0
    return out


def write(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    path.write_text("\n".join([",".join(header)] + [",".join(map(str, r)) for r in rows]) + "\n")
    return path


def copy_index(index: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "idx"
    shutil.copytree(index, dst)
    return dst


# ----------------------------------------------------------------------------- manifests


def test_missing_manifest(capsys, index, tmp_path):
    one_error(capsys, "evaluate", index, tmp_path / "nope.csv", words=("nope.csv", "not found"))


def test_manifest_without_path_column(capsys, data, index, tmp_path):
    m = write(tmp_path / "m.csv", ["file", "x", "y"], [["a.jpg", 0, 0]])
    one_error(capsys, "evaluate", index, m, words=("m.csv", "'path'"))


@pytest.mark.parametrize("skip", [False, True])
def test_row_with_more_fields_than_the_header(capsys, data, index, tmp_path, skip):
    m = tmp_path / "m.csv"
    lines = (data / "m.csv").read_text().splitlines()
    lines[2] = lines[2] + ",extra,1.5"
    m.write_text("\n".join(lines) + "\n")
    for f in data.glob("*.jpg"):
        (tmp_path / f.name).symlink_to(f)
    shutil.copy(data / "camera.json", tmp_path)
    if not skip:
        one_error(capsys, "evaluate", index, m, "--workers", "0", words=("m.csv line 3", "fields"))
        return
    rc, out, err = cli(capsys, "evaluate", index, m, "--workers", "0", "--skip-bad", "--latency-samples", "0")
    assert rc == 0 and "Traceback" not in err and "line 3" in err
    assert "queries: 11" in out


def test_nan_position(capsys, data, index, tmp_path):
    m = write(tmp_path / "m.csv", ["path", "x", "y"], [[str(next(data.glob("*.jpg"))), "nan", 1]])
    one_error(capsys, "evaluate", index, m, words=("m.csv line 2", "not finite"))


def test_missing_corrupt_and_truncated_images(capsys, data, index, tmp_path):
    good = next(data.glob("*.jpg"))
    (tmp_path / "corrupt.jpg").write_bytes(b"this is not a jpeg at all" * 10)
    (tmp_path / "trunc.jpg").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    shutil.copy(data / "camera.json", tmp_path)
    for name, words in (("gone.jpg", ("gone.jpg", "not found")), ("corrupt.jpg", ("corrupt.jpg", "not a readable")),
                        ("trunc.jpg", ("trunc.jpg", "truncated"))):
        m = write(tmp_path / f"{name}.csv", ["path", "x", "y", "cell"], [[name, 0, 0, 0]])
        # the manifest's line too (a new user's pass: a truncated JPEG at the index's 4 yaw views named only the file)
        one_error(capsys, "evaluate", index, m, "--workers", "0", words=(*words, f"{name}.csv line 2"))
        one_error(capsys, "query", index, tmp_path / name, words=(name,))
    shutil.copy(good, tmp_path / good.name)
    m = write(tmp_path / "two.csv", ["path", "x", "y", "cell"], [[good.name, 0, 0, 0], ["trunc.jpg", 0, 0, 0]])
    rc, out, err = cli(capsys, "evaluate", index, m, "--workers", "0", "--skip-bad", "--no-cache",
                       "--latency-samples", "0", "--out", tmp_path / "rep")
    assert rc == 0 and "two.csv line 3 (trunc.jpg)" in err and "skipped 1 image(s) of 2" in err, err


def test_duplicate_spellings_of_one_image_are_one_image(capsys, data, tmp_path):
    names = sorted(p.name for p in data.glob("*.jpg"))[:3]
    m = write(data / "dup.csv", ["path", "x", "y", "cell"],
              [[names[0], 0, 0, 0], [f"./{names[0]}", 0, 0, 0], [names[1], 0, 1, 1], [f"sub/../{names[2]}", 1, 1, 2]])
    (data / "sub").mkdir(exist_ok=True)
    try:
        one_error(capsys, "index", "build", m, "--out", tmp_path / "i", "--model", "resnet18", "--size", "64",
                  words=("dup.csv line 3", "duplicate"))
        rc, out, err = cli(capsys, "index", "build", m, "--out", tmp_path / "i", "--model", "resnet18", "--size",
                           "64", "--skip-bad", "--quiet", "--workers", "0")
        assert rc == 0 and "3 references" in out, err
    finally:
        m.unlink()


# ----------------------------------------------------------------------------- options


@pytest.mark.parametrize("args, word", [
    (["--k", "0"], "--k"), (["--k", "-1"], "--k"), (["--latency-samples", "-5"], "--latency-samples"),
])
def test_bad_numbers_for_evaluate(capsys, data, index, args, word):
    one_error(capsys, "evaluate", index, data / "m.csv", *args, code=2, words=(word,))


@pytest.mark.parametrize("k", ["0", "-1"])
def test_bad_k_for_query(capsys, data, index, k):
    one_error(capsys, "query", index, next(data.glob("*.jpg")), "--k", k, code=2, words=("--k",))


@pytest.mark.parametrize("spec", ["radius:inf", "radius:-1", "radius:nan", "nearby"])
def test_bad_positives(capsys, data, index, spec):
    one_error(capsys, "evaluate", index, data / "m.csv", "--positives", spec, code=2, words=("--positives",))


@pytest.mark.parametrize("args, word, code", [
    (["--batch", "0"], "--batch", 2), (["--size", "0"], "--size", 2), (["--size", "-5"], "--size", 2),
    (["--size", "100000"], "--size", 2), (["--workers", "-1"], "--workers", 2), (["--factory", "Bogus9"], "Bogus9", 2),
    (["--factory", "IVF2,PQ8"], "IVF2,PQ8", 1),  # a valid factory that these 12 references cannot train
    (["--search-params", "nprobe=4"], "does not apply", 2),  # an exact index has no search parameter
    (["--factory", "IVF2,Flat", "--search-params", "nprobe=nan"], "nprobe", 2),
    (["--factory", "IVF2,Flat", "--search-params", "nprobe=9"], "[1, 2]", 2),
    (["--factory", "HNSW8", "--search-params", "efSearch=-1"], "efSearch", 2),
    (["--factory", "HNSW8", "--search-params", "junk"], "junk", 2),
    (["--geometry", "500,500,10"], "--geometry", 2),
])
def test_bad_build_options(capsys, data, tmp_path, args, word, code):
    one_error(capsys, "index", "build", data / "m.csv", "--out", tmp_path / "i", "--model", "resnet18",
              "--workers", "0", "--size", "32", *args, code=code, words=(word,))
    assert not (tmp_path / "i").exists()


@pytest.mark.parametrize("args, word", [
    (["--size", "0"], "--size"), (["--size", "-3"], "--size"), (["--val-fraction", "1"], "--val-fraction"),
    (["--batch", "0"], "--batch"), (["--workers", "-2"], "--workers"), (["--size", "5000"], "--size"),
    (["--lr", "nan"], "--lr"), (["--epochs", "0"], "--epochs"), (["--proj-dim", "-1"], "--proj-dim"),
])
def test_bad_train_options(capsys, data, tmp_path, args, word):
    one_error(capsys, "train", data / "m.csv", "--task", "classify", "--out", tmp_path / "c.pt", "--epochs", "1",
              *args, code=2, words=(word,))


def test_out_dot_is_refused(capsys, data, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.txt").write_text("mine")
    one_error(capsys, "index", "build", data / "m.csv", "--out", ".", code=2, words=("--out", "current folder"))
    assert (tmp_path / "keep.txt").read_text() == "mine"


# ----------------------------------------------------------------------------- damaged indexes


@pytest.mark.parametrize("edit, word", [
    (lambda m: m.update(dimension="abc"), "'dimension'"),
    (lambda m: m.update(version=None), "'version'"),
    (lambda m: m.pop("model"), "'model'"),
    (lambda m: m.pop("geometry"), "'geometry'"),
    (lambda m: m.update(geometry={"cx": 1}), "'geometry'"),
    (lambda m: m["model"].pop("digest"), "'model'"),
])
def test_malformed_meta_json(capsys, data, index, tmp_path, edit, word):
    idx = copy_index(index, tmp_path)
    meta = json.loads((idx / "meta.json").read_text())
    edit(meta)
    (idx / "meta.json").write_text(json.dumps(meta))
    one_error(capsys, "query", idx, next(data.glob("*.jpg")), words=("meta.json", word))
    one_error(capsys, "evaluate", idx, data / "m.csv", words=("meta.json", word))
    one_error(capsys, "index", "add", idx, data / "m.csv", words=("meta.json", word))


def test_truncated_and_non_utf8_index_files(capsys, data, index, tmp_path):
    idx = copy_index(index, tmp_path)
    raw = (idx / "references.csv").read_bytes()
    (idx / "references.csv").write_bytes(raw.replace(b"cell", b"c\xffll", 1))
    one_error(capsys, "index", "info", idx, words=("references.csv",))
    (idx / "references.csv").write_bytes(raw)
    f = (idx / "index.faiss").read_bytes()
    (idx / "index.faiss").write_bytes(f[: len(f) // 3])
    one_error(capsys, "query", idx, next(data.glob("*.jpg")), words=("index.faiss", "truncated"))


def test_empty_index(capsys, data, index, tmp_path):
    idx = copy_index(index, tmp_path)
    meta = json.loads((idx / "meta.json").read_text())
    faiss.write_index(faiss.IndexFlatL2(meta["dimension"]), str(idx / "index.faiss"))
    header = (idx / "references.csv").read_text().splitlines()[0]
    (idx / "references.csv").write_text(header + "\n")
    meta["count"] = 0
    (idx / "meta.json").write_text(json.dumps(meta))
    one_error(capsys, "evaluate", idx, data / "m.csv", words=("no references",))
    one_error(capsys, "query", idx, next(data.glob("*.jpg")), words=("no references",))


def test_index_built_by_another_model(capsys, data, tmp_path):
    from placerec.models.embedder import build_embedder

    weights = tmp_path / "w.pth"
    torch.save(build_embedder("resnet18", "random", seed=1).backbone.state_dict(), weights)
    cli(capsys, "index", "build", data / "m.csv", "--out", tmp_path / "i", "--model", "resnet18", "--weights", weights,
        "--size", "64", "--quiet", "--workers", "0")
    torch.save(build_embedder("resnet18", "random", seed=2).backbone.state_dict(), weights)  # the file changed
    one_error(capsys, "query", tmp_path / "i", next(data.glob("*.jpg")), words=("w.pth",))


def test_nan_vector_in_an_index_gives_strict_json(capsys, data, index, tmp_path):
    idx = copy_index(index, tmp_path)
    fi = faiss.read_index(str(idx / "index.faiss"))
    xb = faiss.rev_swig_ptr(fi.get_xb(), fi.ntotal * fi.d).reshape(fi.ntotal, fi.d).copy()
    xb[:] = np.nan
    new = faiss.IndexFlatL2(fi.d)
    new.add(xb)
    faiss.write_index(new, str(idx / "index.faiss"))
    rc, out, err = cli(capsys, "query", idx, next(data.glob("*.jpg")), "--json", "--k", "3")
    assert rc == 0, err
    obj = strict_json(out.strip().splitlines()[0])
    assert all(n["distance"] is None for n in obj["neighbors"])  # type: ignore[index]


def test_evaluate_without_any_positive_warns_and_writes_strict_json(capsys, data, index, tmp_path):
    rows = list(csv.DictReader((data / "m.csv").open()))
    m = write(data / "elsewhere.csv", ["path", "x", "y", "cell"], [[r["path"], 99, 99, "far"] for r in rows[:3]])
    try:
        rc, out, err = cli(capsys, "evaluate", index, m, "--out", tmp_path / "rep", "--workers", "0",
                           "--latency-samples", "0")
    finally:
        m.unlink()
    assert rc == 0 and "Traceback" not in err
    assert "none of the 3 queries has a positive" in err and "n/a" in out and "nan" not in out.lower()
    report = strict_json((tmp_path / "rep" / "report.json").read_text())
    assert report["recall"]["1"] is None and report["queries_without_positive"] == 3  # type: ignore[index]


# ----------------------------------------------------------------------------- training


def test_one_place_is_refused(capsys, data, tmp_path):
    rows = list(csv.DictReader((data / "m.csv").open()))
    m = write(data / "one.csv", ["path", "x", "y", "cell"], [[r["path"], r["x"], r["y"], "7"] for r in rows])
    try:
        one_error(capsys, "train", m, "--task", "classify", "--out", tmp_path / "c.pt", "--epochs", "1",
                  "--workers", "0", words=("one.csv", "at least 2 places"))
    finally:
        m.unlink()
    assert not (tmp_path / "c.pt").exists()


def test_bad_training_image_is_found_before_the_first_epoch(capsys, data, tmp_path):
    for f in data.glob("*.jpg"):
        (tmp_path / f.name).symlink_to(f)
    shutil.copy(data / "camera.json", tmp_path)
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    lines = (data / "m.csv").read_text().splitlines() + ["broken.jpg,0.1,0.1,0"]
    m = tmp_path / "m.csv"
    m.write_text("\n".join(lines) + "\n")
    args = ("train", m, "--task", "classify", "--out", tmp_path / "c.pt", "--epochs", "1", "--size", "32",
            "--workers", "0", "--batch", "4", "--quiet")
    one_error(capsys, *args, words=("m.csv line 14", "broken.jpg"))
    assert not (tmp_path / "c.log.csv").exists()  # stopped before any epoch
    rc, out, err = cli(capsys, *args, "--skip-bad")
    assert rc == 0 and "broken.jpg" in err, err
    assert json.loads((tmp_path / "c.config.json").read_text())["train_rows"] + \
        json.loads((tmp_path / "c.config.json").read_text())["val_rows"] == 12


def test_resume_on_other_data_is_refused(capsys, data, tmp_path):
    args = ["train", data / "m.csv", "--task", "classify", "--out", tmp_path / "c.pt", "--epochs", "1", "--size", "32",
            "--workers", "0", "--batch", "4", "--quiet"]
    assert cli(capsys, *args)[0] == 0
    rows = list(csv.DictReader((data / "m.csv").open()))[:8]
    other = write(data / "other.csv", ["path", "x", "y", "cell"],
                  [[r["path"], r["x"], r["y"], r["cell"]] for r in rows])
    try:
        args[1] = other
        args[7] = "2"
        one_error(capsys, *args, "--resume", words=("--resume", "other.csv"))
    finally:
        other.unlink()


# ----------------------------------------------------------------------------- geometry and frame sizes


def test_skip_bad_with_a_bad_first_image_and_no_camera_json(capsys, data, tmp_path):
    cv2.imwrite(str(tmp_path / "aaa_strip.jpg"), np.full((20, 2000, 3), 128, np.uint8))  # sorts first
    names = sorted(p.name for p in data.glob("*.jpg"))
    for n in names:
        (tmp_path / n).symlink_to(data / n)
    m = write(tmp_path / "m.csv", ["path", "x", "y", "cell"],
              [["aaa_strip.jpg", 0, 0, 0]] + [[n, 0, i * 0.3, i] for i, n in enumerate(names)])
    one_error(capsys, "index", "build", m, "--out", tmp_path / "i", "--model", "resnet18", "--size", "64",
              "--workers", "0", words=("aaa_strip.jpg",))
    rc, out, err = cli(capsys, "index", "build", m, "--out", tmp_path / "i", "--model", "resnet18", "--size", "64",
                       "--workers", "0", "--skip-bad", "--quiet", "--no-cache")
    assert rc == 0, err
    assert f"{len(names)} references" in out
    refs = (tmp_path / "i" / "references.csv").read_text()
    assert "aaa_strip.jpg" not in refs


def test_reduced_decode_still_checks_the_frame_size(tmp_path):
    from placerec.core.errors import PlacerecError
    from placerec.data.omni import CameraGeometry, load_cropped, reduce_factor

    geo = CameraGeometry(cx=511.5, cy=511.5, r_outer=500, width=1024, height=1024)
    assert reduce_factor(geo, 64) > 1  # the reduced decode path is the one under test
    cv2.imwrite(str(tmp_path / "ok.jpg"), np.full((1024, 1024, 3), 90, np.uint8))
    cv2.imwrite(str(tmp_path / "small.jpg"), np.full((600, 800, 3), 90, np.uint8))
    assert load_cropped(tmp_path / "ok.jpg", geo, 64).shape == (64, 64, 3)
    with pytest.raises(PlacerecError, match="small.jpg.*1024x1024"):
        load_cropped(tmp_path / "small.jpg", geo, 64)


# ----------------------------------------------------------------------------- found by a new user


def test_a_folder_with_only_a_meta_json_is_not_an_index(capsys, data, index, tmp_path):
    fake = tmp_path / "fake"
    fake.mkdir()
    shutil.copy(index / "meta.json", fake / "meta.json")
    (fake / "precious.txt").write_text("mine")
    one_error(capsys, "index", "build", data / "m.csv", "--out", fake, "--model", "resnet18", "--size", "32",
              code=2, words=("not a placerec index",))
    assert (fake / "precious.txt").read_text() == "mine"


def test_files_of_the_user_inside_an_index_are_never_deleted(capsys, data, index, tmp_path):
    idx = copy_index(index, tmp_path)
    (idx / "notes.txt").write_text("mine")
    one_error(capsys, "index", "build", data / "m.csv", "--out", idx, "--model", "resnet18", "--size", "32",
              "--overwrite", code=2, words=("notes.txt", "move them out"))
    one_error(capsys, "index", "add", idx, data / "m.csv", words=("notes.txt", "move them out"))
    assert (idx / "notes.txt").read_text() == "mine"
    (idx / "notes.txt").unlink()
    one_error(capsys, "evaluate", idx, data / "m.csv", "--out", idx, "--latency-samples", "0", code=2,
              words=("--out", "index directory"))
    assert sorted(p.name for p in idx.iterdir()) == ["index.faiss", "local.npy", "meta.json", "references.csv"]


def test_out_through_a_symlink_keeps_the_link_and_leaves_nothing_behind(capsys, data, tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    for again in ([], ["--overwrite"]):
        rc, _, err = cli(capsys, "index", "build", data / "m.csv", "--out", tmp_path / "link", "--model", "resnet18",
                         "--size", "32", "--workers", "0", "--quiet", "--no-cache", *again)
        assert rc == 0, err
    assert (tmp_path / "link").is_symlink() and (tmp_path / "real" / "index.faiss").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".real.lock", "link", "real"]


@pytest.mark.parametrize("header, rows, word", [
    ("path,x,y,x", [["{img}", 1, 2, 3]], "'x' appears more than once"),
    ("path,x,y,cell", [["{img}", 1, 2, ""]], "'cell' is empty"),
])
def test_ambiguous_manifests(capsys, data, index, tmp_path, header, rows, word):
    img = next(data.glob("*.jpg"))
    m = write(tmp_path / "m.csv", header.split(","), [[str(v).format(img=img) for v in r] for r in rows])
    one_error(capsys, "index", "build", m, "--out", tmp_path / "i", "--model", "resnet18", "--size", "32",
              words=("m.csv", word))


@pytest.mark.parametrize("damage, word", [
    ("count", "meta.json says 11"), ("metric", "not an L2 index"), ("x", "not a finite number"),
    ("folder", "is a folder"), ("nopath", "no 'path' column"),
])
def test_more_hand_edited_indexes(capsys, data, index, tmp_path, damage, word):
    idx = copy_index(index, tmp_path)
    meta = json.loads((idx / "meta.json").read_text())
    refs = (idx / "references.csv").read_text()
    if damage == "count":
        meta["count"] = 11
    elif damage == "metric":
        meta["metric"] = "IP"
    elif damage == "x":
        lines = refs.splitlines()
        cols = lines[0].split(",")
        row = lines[3].split(",")
        row[cols.index("x")] = "abc"
        lines[3] = ",".join(row)
        refs = "\n".join(lines) + "\n"
    elif damage == "folder":
        (idx / "index.faiss").unlink()
        (idx / "index.faiss").mkdir()
    else:
        refs = refs.replace("path", "file", 1)
    (idx / "meta.json").write_text(json.dumps(meta))
    (idx / "references.csv").write_text(refs)
    one_error(capsys, "query", idx, next(data.glob("*.jpg")), words=(word,))


def test_train_out_naming_a_folder_is_refused_before_training(capsys, data, tmp_path):
    (tmp_path / "models").mkdir()
    one_error(capsys, "train", data / "m.csv", "--task", "classify", "--out", tmp_path / "models", "--epochs", "1",
              "--size", "32", "--workers", "0", code=2, words=("--out", "is a folder"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["models"]


def test_hnsw_returns_k_neighbours_whatever_efsearch(capsys, data, tmp_path):
    rc, _, err = cli(capsys, "index", "build", data / "m.csv", "--out", tmp_path / "h", "--model", "resnet18", "--size",
                     "32", "--workers", "0", "--factory", "HNSW8", "--search-params", "efSearch=1", "--quiet")
    assert rc == 0, err
    rc, out, err = cli(capsys, "query", tmp_path / "h", next(data.glob("*.jpg")), "--k", "6", "--json")
    assert rc == 0, err
    assert len(strict_json(out.strip().splitlines()[0])["neighbors"]) == 6  # type: ignore[index]
    one_error(capsys, "query", tmp_path / "h", next(data.glob("*.jpg")), "--search-params", "efSearch=0", code=2,
              words=("efSearch",))


def test_train_never_overwrites_what_is_not_its_own_checkpoint(capsys, data, tmp_path):
    m = tmp_path / "m.csv"
    shutil.copy(data / "m.csv", m)
    text = m.read_text()
    lines = [ln if i == 0 else f"{data / ln.split(',', 1)[0]},{ln.split(',', 1)[1]}" for i, ln in
             enumerate(text.splitlines())]
    m.write_text("\n".join(lines) + "\n")
    shutil.copy(data / "camera.json", tmp_path / "camera.json")
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    for out in (m, tmp_path / "camera.json"):
        for cmd in (["train", m, "--task", "classify"], ["pretrain", data]):
            one_error(capsys, *cmd, "--out", out, "--epochs", "1", "--size", "32", "--workers", "0", code=2,
                      words=("--out",))
    one_error(capsys, "train", m, "--task", "classify", "--out", m, code=2, words=("NAME.pt",))
    assert {f.name: f.read_bytes() for f in tmp_path.iterdir()} == before


def test_nothing_is_written_inside_an_index(capsys, data, index, tmp_path):
    idx = copy_index(index, tmp_path)
    one_error(capsys, "index", "build", data / "m.csv", "--out", idx / "sub", "--model", "resnet18", "--size", "32",
              code=2, words=("inside the index",))
    one_error(capsys, "evaluate", idx, data / "m.csv", "--out", idx / "report", "--latency-samples", "0",
              "--workers", "0", code=2, words=("index directory",))
    assert sorted(p.name for p in idx.iterdir()) == ["index.faiss", "local.npy", "meta.json", "references.csv"]


@pytest.mark.parametrize("args, word", [
    (["--label", "grid:0"], "grid"), (["--label", "grid:nan"], "grid"), (["--geometry", "32,32,nan"], "--geometry"),
    (["--geometry", "32,32,10,20"], "--geometry"),
])
def test_more_bad_option_values_exit_2(capsys, data, tmp_path, args, word):
    err = one_error(capsys, "index", "build", data / "m.csv", "--out", tmp_path / "i", "--model", "resnet18",
                    "--size", "32", "--workers", "0", *args, code=2, words=(word,))
    assert "CameraGeometry(" not in err


# ----------------------------------------------------------------------------- found by a new user (issue #12)


def test_previews_never_overwrite_an_image_and_refuse_other_formats(capsys, data, tmp_path):
    img = next(data.glob("*.jpg"))
    before = img.read_bytes()
    other = sorted(data.glob("*.jpg"))[1]
    other_before = other.read_bytes()
    one_error(capsys, "pretrain", "preview", img, "--out", img, code=2, words=("input",))
    one_error(capsys, "pretrain", "preview", img, "--out", other, "--overwrite", code=2,
              words=("exists", "not a placerec figure"))
    one_error(capsys, "pretrain", "preview", img, "--out", tmp_path / "p.txt", code=2, words=(".png",))
    assert img.read_bytes() == before and other.read_bytes() == other_before
    rc, out, _ = cli(capsys, "pretrain", "preview", img, "--out", tmp_path / "p.png", "--size", "64")
    assert rc == 0 and (tmp_path / "p.png").stat().st_size > 0
    one_error(capsys, "pretrain", "preview", img, "--out", tmp_path / "p.png", "--size", "64", code=2,
              words=("earlier figure", "--overwrite"))
    rc, _, _ = cli(capsys, "pretrain", "preview", img, "--out", tmp_path / "p.png", "--size", "64", "--overwrite")
    assert rc == 0


def test_a_geometry_outside_the_image_is_refused(capsys, data, index):
    img = next(data.glob("*.jpg"))
    one_error(capsys, "query", index, img, "--geometry", "500,500,10", words=(img.name, "centre", "--geometry"))
    rc, out, _ = cli(capsys, "query", index, img, "--geometry", "32,32,30", "--json")
    assert rc == 0 and strict_json(out.strip().splitlines()[0])


def test_options_that_do_not_apply_are_refused(capsys, data, index, tmp_path):
    img = next(data.glob("*.jpg"))
    one_error(capsys, "query", data / "m.csv", img, words=("m.csv", "neither an index"))
    ds = tmp_path / "ds"  # a data set's folder passed where the index goes
    ds.mkdir()
    shutil.copy(data / "m.csv", ds / "manifest.csv")
    one_error(capsys, "query", ds, img, words=("a data set, not an index", "index build"))


def test_query_rotations_override_the_index_like_evaluate(data, index):
    """#31 newcomer pass: query refused --rotations on an index while evaluate --rotations took it; both
    now match the queries at the given rotations, and without it at the index's own (meta.json)."""
    from placerec.apps.targets import open_localizer

    recorded = json.loads((index / "meta.json").read_text())["rotations"]
    assert open_localizer(index).rotations == recorded
    assert open_localizer(index, rotations=2).rotations == 2
    with pytest.raises(OptionError, match="takes no workers"):
        open_localizer(index, workers=0)


def test_evaluate_report_never_lands_among_a_users_files(capsys, data, index, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    one_error(capsys, "evaluate", index, data / "m.csv", "--out", mine, "--latency-samples", "0", code=2,
              words=("mine", "report.json"))
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    rc, _, _ = cli(capsys, "evaluate", index, data / "m.csv", "--out", tmp_path / "r", "--latency-samples", "0")
    assert rc == 0 and (tmp_path / "r" / "report.json").is_file()
    one_error(capsys, "evaluate", index, data / "m.csv", "--out", tmp_path / "r", "--latency-samples", "0", code=2,
              words=("earlier report", "--overwrite"))
    rc, _, _ = cli(capsys, "evaluate", index, data / "m.csv", "--out", tmp_path / "r", "--latency-samples", "0",
                   "--overwrite")
    assert rc == 0  # a previous report is replaced when asked


def test_inference_flushes_subnormal_floats(index):
    # subnormal activations made some queries 20x slower (350 vs 15 ms); the localizers flush them
    from placerec.apps.targets import open_localizer

    torch.set_flush_denormal(False)
    assert (torch.tensor([1e-39]) * 0.5).item() != 0.0
    open_localizer(index)
    assert (torch.tensor([1e-39]) * 0.5).item() == 0.0


def test_synth_preview_never_writes_into_the_data_set_it_reads(capsys, tiny_wh, tmp_path):
    img = next(tiny_wh.glob("sweep_00/*.jpg"))
    before = img.read_bytes()
    one_error(capsys, "synth", "preview", tiny_wh, "--out", img, "--overwrite", code=2,
              words=("inside the input folder",))
    assert img.read_bytes() == before
    rc, _, _ = cli(capsys, "synth", "preview", tiny_wh, "--out", tmp_path / "sheet.png")
    assert rc == 0 and (tmp_path / "sheet.png").is_file()


def test_a_replaced_report_keeps_no_plot_of_the_old_one(capsys, data, index, tmp_path, monkeypatch):
    rep = tmp_path / "rep"
    rc, _, _ = cli(capsys, "evaluate", index, data / "m.csv", "--out", rep, "--latency-samples", "0")
    assert rc == 0 and (rep / "worst_queries.png").is_file()
    (rep / "notes.txt").write_text("mine")  # the user's file in the report: replacing it would lose it
    one_error(capsys, "evaluate", index, data / "m.csv", "--out", rep, "--latency-samples", "0", "--overwrite",
              code=2, words=("notes.txt", "move them out"))
    assert (rep / "notes.txt").read_text() == "mine" and (rep / "worst_queries.png").is_file()
    (rep / "notes.txt").unlink()
    import placerec.evaluation.plots

    monkeypatch.setattr(placerec.evaluation.plots, "worst_queries", lambda *a, **k: None)  # this report makes no strip
    rc, _, _ = cli(capsys, "evaluate", index, data / "m.csv", "--out", rep, "--latency-samples", "0", "--overwrite")
    assert rc == 0 and not (rep / "worst_queries.png").exists() and (rep / "report.json").is_file()


def test_a_bad_image_in_a_folder_input_is_named_by_its_path_not_a_line(capsys, data, tmp_path):
    """A folder has no manifest lines: its errors name the file (a 'line 5' would send the user to a
    CSV that does not exist)."""
    folder = tmp_path / "unlabelled"
    folder.mkdir()
    for p in sorted(data.glob("*.jpg"))[:6]:
        shutil.copy(p, folder / p.name)
    shutil.copy(data / "camera.json", folder / "camera.json")
    (folder / "zz_broken.jpg").write_bytes(b"\xff\xd8\xff not a jpeg")
    line = one_error(capsys, "pretrain", folder, "--out", tmp_path / "pt.pt", "--epochs", "1", "--size", "32",
                     "--workers", "0", "--quiet", words=("zz_broken.jpg",))
    assert " line " not in line, line
    assert not (tmp_path / "pt.pt").exists()


def test_a_rerun_onto_an_earlier_training_run_is_refused_unless_asked(capsys, data, tmp_path):
    """pretrain/train onto an --out that holds a run: refused (the earlier model untouched) unless
    --resume continues it or --overwrite starts afresh; a pretrain --out inside its input folder is
    refused (its plot would be read as an image by the next run over the folder)."""
    import hashlib

    small = ["--epochs", "1", "--size", "32", "--workers", "0", "--quiet"]
    pt = tmp_path / "pt.pt"
    assert cli(capsys, "pretrain", data, "--out", pt, "--batch", "6", *small)[0] == 0
    digest = hashlib.md5(pt.read_bytes()).hexdigest()
    one_error(capsys, "pretrain", data, "--out", pt, "--batch", "6", *small, code=2,
              words=("holds an earlier run", "--resume", "--overwrite"))
    one_error(capsys, "pretrain", data, "--out", pt, "--resume", "--overwrite", *small, code=2,
              words=("--resume", "--overwrite"))
    assert hashlib.md5(pt.read_bytes()).hexdigest() == digest
    line = one_error(capsys, "pretrain", data, "--out", pt, "--resume", "--epochs", "2", "--size", "48",
                     "--workers", "0", "--quiet", words=("--size 32 (now 48)",))
    assert "--patches" not in line  # only what changed is named
    assert cli(capsys, "pretrain", data, "--out", pt, "--batch", "6", "--overwrite", *small)[0] == 0
    one_error(capsys, "pretrain", data, "--out", data / "inside.pt", *small, code=2,
              words=("inside the input folder", ".pt"))
    assert not (data / "inside.pt").exists() and not (data / "inside.png").exists()

    clf = tmp_path / "clf.pt"
    args = ["train", data / "m.csv", "--task", "classify", "--out", clf, "--val-fraction", "0", *small]
    assert cli(capsys, *args)[0] == 0
    digest = hashlib.md5(clf.read_bytes()).hexdigest()
    one_error(capsys, *args, code=2, words=("holds an earlier run", "--overwrite"))
    assert hashlib.md5(clf.read_bytes()).hexdigest() == digest
    assert cli(capsys, *args, "--overwrite")[0] == 0
    # --resume continues the run: a new --seed (another validation split), --batch or optimiser is refused,
    # naming the file and what changed, with nothing written; a longer run and a new --lr go on
    files = {f.name: f.read_bytes() for f in tmp_path.glob("clf*")}
    for extra, changed in ((["--seed", "3"], "--seed 0 (now 3)"), (["--batch", "4"], "--batch 16 (now 4)"),
                           (["--no-blur"], "augment blur 0.3 (now 0.0)"), (["--size", "48"], "size 32 (now 48)")):
        line = one_error(capsys, *args, "--resume", "--epochs", "2", *extra, words=("clf.last.pt", changed))
        assert "--lr" not in line and "--epochs" not in line
        assert {f.name: f.read_bytes() for f in tmp_path.glob("clf*")} == files
    assert cli(capsys, *args, "--resume", "--epochs", "2", "--lr", "0.005")[0] == 0
    assert len(read_checkpoint(clf.with_suffix(".last.pt"))["meta"]["history"]) == 2
    # a best checkpoint without its .last.pt cannot be resumed: the fix offered is --overwrite, not a loop
    # between 'drop --resume' and 'pass --resume'
    shutil.copy(clf, tmp_path / "alone.pt")
    alone = [a if a != clf else tmp_path / "alone.pt" for a in args]
    one_error(capsys, *alone, "--resume", words=("no ", "alone.last.pt", "--overwrite"))
    # a checkpoint embeds at the size it was trained at: another --size is refused, not ignored
    one_error(capsys, "index", "build", data / "m.csv", "--model", clf, "--size", "64", "--out", tmp_path / "ix",
              "--workers", "0", "--quiet", code=2, words=("--size 64", "trained at 32 px"))
    assert not (tmp_path / "ix").exists()
    one_error(capsys, "index", "info", clf, words=("clf.pt", "is a file, not an index directory"))
