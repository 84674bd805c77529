"""Public VPR benchmark folders read directly (placerec/layouts.py): VPR-Bench and VPR-methods."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.errors import PlacerecError
from placerec.data.layouts import detect_layout, read_layout

runner = CliRunner()
FAST = ("--workers", "0", "--backend", "torch", "--quiet")

# references in natural order img0, img1, img2, img3, img10, img11 (lexicographic order differs)
REF_NAMES = ["img0", "img1", "img2", "img3", "img10", "img11"]
# queries in natural order q1, q2, q3, q10; each a near-copy of the reference with this row number
QUERY_OF = {"q1": 4, "q2": 1, "q3": 0, "q10": 5}


def pattern(i: int) -> np.ndarray:
    """A 48x48 image unlike the other references: its own colour and stripe frequency."""
    rng = np.random.default_rng(i)
    img = np.empty((48, 48, 3), np.uint8)
    img[:] = rng.integers(40, 216, 3)
    yy, xx = np.mgrid[:48, :48]
    stripes = ((xx * (i + 1) + yy * (5 - i % 5)) // 6) % 2 == 0
    img[stripes] = 255 - img[stripes]
    return img


def noisy(img: np.ndarray, seed: int) -> np.ndarray:
    n = np.random.default_rng(100 + seed).normal(0, 3, img.shape)
    return np.clip(img + n, 0, 255).astype(np.uint8)


def write(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def make_vpr_bench(root: Path, gt: object | None = "pairs") -> Path:
    for i, name in enumerate(REF_NAMES):
        write(root / "ref" / f"{name}.jpg", pattern(i))
    for k, (name, ref) in enumerate(QUERY_OF.items()):
        write(root / "query" / f"{name}.jpg", noisy(pattern(ref), k))
    truth = [QUERY_OF[q] for q in ("q1", "q2", "q3", "q10")]
    if isinstance(gt, str) and gt == "pairs":  # VPR-Bench's own form: [query_index, [reference indices]], shape (Q, 2)
        arr = np.empty((4, 2), dtype=object)
        for q, r in enumerate(truth):
            arr[q, 0], arr[q, 1] = q, [r]
    elif isinstance(gt, str) and gt == "lists":  # just the positive lists
        arr = np.empty(4, dtype=object)
        for q, r in enumerate(truth):
            arr[q] = [r]
    else:
        arr = gt
    if arr is not None:
        np.save(root / "ground_truth_new.npy", arr, allow_pickle=True)
    return root


EAST0, NORTH0 = 543200.0, 4178900.0


def utm_name(east: float, north: float, extra: str = "17@T@37.7@-122.4@pano@@@@") -> str:
    return f"@{east:.2f}@{north:.2f}@{extra}.jpg"


def make_vpr_methods(root: Path) -> Path:
    for i in range(6):  # references 100 m apart along east, half of them in a subfolder
        sub = "a" if i < 3 else "b"
        write(root / "database" / sub / utm_name(EAST0 + 100 * i, NORTH0 + 7 * i), pattern(i))
    for k, ref in enumerate([4, 1, 0, 5]):  # queries 5 m from their reference, names without extra fields
        write(root / "queries" / f"@{EAST0 + 100 * ref + 3:.2f}@{NORTH0 + 7 * ref + 4:.2f}@.jpg",
              noisy(pattern(ref), k))
    return root


def run(*args: object, code: int = 0):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == code, r.output + (repr(r.exception) if r.exception else "")
    return r


# catches: detection that mixes the layouts up, or claims a plain image folder / a CSV file
def test_detect_layout(tmp_path):
    assert detect_layout(make_vpr_bench(tmp_path / "vb")) == "vpr-bench"
    assert detect_layout(make_vpr_methods(tmp_path / "vm")) == "vpr-methods"
    write(tmp_path / "plain" / "a.jpg", pattern(0))
    assert detect_layout(tmp_path / "plain") is None
    (tmp_path / "m.csv").write_text("path\na.jpg\n")
    assert detect_layout(tmp_path / "m.csv") is None


# catches: lexicographic instead of natural order (img10 before img2), ref/query rows swapped, the
# (Q, 2) [query_index, refs] form read as a list of two positives, a section label that is not the row number
@pytest.mark.parametrize("form", ["pairs", "lists"])
def test_read_vpr_bench(tmp_path, form):
    lay = read_layout(make_vpr_bench(tmp_path / "vb", form))
    assert len(lay.references) == 6 and len(lay.queries) == 4 and lay.radius is None
    assert [Path(r["path"]).stem for r in lay.references.rows] == REF_NAMES
    assert [f.stem for f in lay.queries.files] == ["q1", "q2", "q3", "q10"]
    assert [r["section"] for r in lay.references.rows] == [str(i) for i in range(6)]
    assert not lay.references.has_xy and not lay.queries.has_xy
    assert all(f.is_absolute() and f.is_file() for f in lay.references.files)
    assert lay.references.rows[0]["path"] == "ref/img0.jpg"
    assert [p.tolist() for p in lay.positives] == [[4], [1], [0], [5]]


# catches: east/north swapped, the wrong '@' fields taken, subfolders not searched, a radius other than 25 m
def test_read_vpr_methods(tmp_path):
    lay = read_layout(make_vpr_methods(tmp_path / "vm"))
    assert len(lay.references) == 6 and len(lay.queries) == 4
    assert lay.radius == 25.0 and lay.positives is None
    xy = lay.references.xy()
    np.testing.assert_allclose(xy[:, 0], EAST0 + 100 * np.arange(6))
    np.testing.assert_allclose(xy[:, 1], NORTH0 + 7 * np.arange(6))
    assert lay.references.rows[3]["path"].startswith("database/b/")
    assert np.isfinite(lay.queries.xy()).all() and "section" not in lay.queries.columns


# catches: a ground truth of the wrong length, or pointing outside ref/, silently accepted (or a
# traceback / several lines instead of one line naming the file)
@pytest.mark.parametrize("gt, words", [
    (None, "not found"),
    (np.array([[0], [1], [2]], dtype=object), "3 entries for 4"),
    (np.array([[4], [1], [9], [5]], dtype=object), "reference 9, out of range"),
])
def test_bad_ground_truth(tmp_path, gt, words):
    root = make_vpr_bench(tmp_path / "vb", gt=gt)
    with pytest.raises(PlacerecError) as e:
        read_layout(root)
    msg = str(e.value)
    assert "\n" not in msg and "ground_truth_new.npy" in msg and words in msg


# catches: an unparsable '@' name read as position 0,0 (or crashing with a bare ValueError)
def test_bad_utm_name(tmp_path):
    root = make_vpr_methods(tmp_path / "vm")
    write(root / "database" / "@east@4178900@.jpg", pattern(0))
    with pytest.raises(PlacerecError) as e:
        read_layout(root)
    assert "\n" not in str(e.value) and "@east@4178900@.jpg" in str(e.value)
    r = run("index", "build", root, "--out", tmp_path / "idx", "--model", "resnet18", "--weights", "random",
            "--size", "32", *FAST, code=1)
    assert "@east@4178900@.jpg" in r.output


# catches: listed reference indices mapped to index ids in the wrong order (natural vs stored), the
# ground truth ignored (a shuffled one must score lower), recall not computed over the same candidates
def test_vpr_bench_end_to_end(tmp_path):
    root = make_vpr_bench(tmp_path / "vb")
    idx = tmp_path / "idx"
    out = run("index", "build", root, "--out", idx, "--model", "resnet18", "--weights", "random", "--size", "32",
              *FAST).output
    assert "6 references" in out and "label section" in out
    rep = tmp_path / "rep"
    out = run("evaluate", idx, root, "--out", rep, "--latency-samples", "1", *FAST).output
    assert "recall@k" in out
    report = json.loads((rep / "report.json").read_text())
    assert report["config"]["positives"] == "listed" and report["queries_without_positive"] == 0
    # brute force over the same candidates: is each query's top-1 reference one it lists?
    gt = read_layout(root).positives
    refs = {str(f): i for i, f in enumerate(read_layout(root).references.files)}
    rows = list(csv.DictReader((rep / "per_query.csv").open()))
    top1 = [refs[r["top1"]] for r in rows]
    assert report["recall"]["1"] == pytest.approx(np.mean([t in p for t, p in zip(top1, gt)]))
    assert report["recall"]["1"] == 1.0  # every query is a near-copy of its positive
    # the same queries against a shuffled ground truth (each query given another query's reference)
    arr = np.empty(4, dtype=object)
    for q, r in enumerate([1, 0, 5, 4]):
        arr[q] = [r]
    np.save(root / "ground_truth_new.npy", arr, allow_pickle=True)
    out = run("evaluate", idx, root, "--out", rep, "--latency-samples", "1", "--overwrite", *FAST).output
    assert json.loads((rep / "report.json").read_text())["recall"]["1"] < 1.0


# catches: UTM positions not carried into the index, or positives not defaulting to radius:25 for this layout
def test_vpr_methods_end_to_end(tmp_path):
    root = make_vpr_methods(tmp_path / "vm")
    idx = tmp_path / "idx"
    run("index", "build", root, "--out", idx, "--model", "resnet18", "--weights", "random", "--size", "32", *FAST)
    rep = tmp_path / "rep"
    out = run("evaluate", idx, root, "--out", rep, "--latency-samples", "1", *FAST).output
    assert "recall@k" in out
    report = json.loads((rep / "report.json").read_text())
    assert report["config"]["positives"] == "radius:25" and report["queries_without_positive"] == 0
    assert report["recall"]["1"] == 1.0
    assert report["error"]["median_m"] == pytest.approx(5.0, abs=0.01)  # the voted reference is 5 m away


# catches: [query_index, refs] entries assigned by their position instead of their query index, and
# padding candidates (-1) or another query's list counted as hits
def test_query_index_and_listed_hits(tmp_path):
    arr = np.empty((4, 2), dtype=object)
    for row, (q, r) in enumerate([(3, [5]), (2, [0]), (1, [1, 2]), (0, [4])]):  # listed in reverse
        arr[row, 0], arr[row, 1] = q, r
    lay = read_layout(make_vpr_bench(tmp_path / "vb", gt=arr))
    assert [p.tolist() for p in lay.positives] == [[4], [1, 2], [0], [5]]
    from placerec.evaluation.evaluate import hits_by_ids

    hits = hits_by_ids(np.array([[4, -1], [2, 4], [-1, 5]]), [np.array([4]), np.array([1, 2]), np.array([-1, 0])])
    assert hits.tolist() == [[True, False], [True, False], [False, False]]


# catches: np.load(allow_pickle=True) on a downloaded ground truth, which runs any code the pickle names
def test_a_ground_truth_that_names_code_is_refused_unrun(tmp_path):
    import pickle

    class Boom:
        def __reduce__(self):
            return (Path.touch, (tmp_path / "ran",))

    root = make_vpr_bench(tmp_path / "vb")
    arr = np.empty(4, dtype=object)
    arr[:] = [Boom(), [1], [0], [5]]
    with open(root / "ground_truth_new.npy", "wb") as fh:
        from numpy.lib import format as npy

        npy.write_array_header_1_0(fh, {"descr": "|O", "fortran_order": False, "shape": (4,)})
        pickle.dump(arr, fh, protocol=3)
    with pytest.raises(PlacerecError, match="ground_truth_new.npy: not a readable .npy file .*never holds"):
        read_layout(root)
    assert not (tmp_path / "ran").exists()


# catches: ragged ground truths ([q, array], [q, [refs]] mixed in a 1-D object array) raising a traceback,
# and [q, ref] rows with a bare reference read as the two references {q, ref}
def test_ground_truth_rows_as_users_write_them(tmp_path):
    truth = [QUERY_OF[q] for q in ("q1", "q2", "q3", "q10")]
    ragged = np.empty(4, dtype=object)
    ragged[:] = [[0, np.array([truth[0]])], [1, [truth[1]]], [2, np.array([truth[2], 2])], [3, [truth[3]]]]
    root = make_vpr_bench(tmp_path / "ragged", gt=ragged)
    got = read_layout(root).positives
    assert [p.tolist() for p in got] == [[truth[0]], [truth[1]], sorted({truth[2], 2}), [truth[3]]]
    bare = np.empty(4, dtype=object)
    bare[:] = [[q, r] for q, r in enumerate(truth)]  # [query_index, reference] with a bare reference
    root = make_vpr_bench(tmp_path / "bare", gt=bare)
    assert [p.tolist() for p in read_layout(root).positives] == [[r] for r in truth]
