import numpy as np
import pytest

from placerec.core.errors import PlacerecError
from placerec.evaluation.evaluate import Positives, error_stats, hits_by_label, hits_by_radius, recall_at_k, summarise
from placerec.inference.vote import Answer


def test_hand_computed_recall():
    cand = np.array([["a", "b", "c"], ["x", "y", "q"], ["z", "q", "q"], ["k", "", ""]], dtype=object)
    truth = np.array(["b", "q", "q", "nope"], dtype=object)
    hits = hits_by_label(cand, truth)
    has = np.array([True, True, True, False])
    r = recall_at_k(hits, has, ks=(1, 2, 3))
    assert r == {1: 0.0, 2: pytest.approx(2 / 3), 3: 1.0}


def test_recall_equals_a_brute_force_count_and_is_one_when_queries_are_references():
    rng = np.random.default_rng(0)
    hits = rng.random((200, 20)) < 0.05
    has = rng.random(200) < 0.9
    r = recall_at_k(hits, has)
    for k in (1, 5, 10, 20):  # a query counts at k when any of its first k candidates is a positive
        expect = np.mean([any(hits[i, :k]) for i in range(200) if has[i]])
        assert r[k] == pytest.approx(expect), k
    from placerec.index.store import search_exact

    ref = rng.normal(size=(30, 8)).astype(np.float32)
    labels = np.array([str(i % 7) for i in range(30)], dtype=object)
    _, ids = search_exact(ref, ref, 5)
    assert recall_at_k(hits_by_label(labels[ids], labels), np.ones(30, bool))[1] == 1.0


def test_radius_positives():
    cand = np.array([[[0, 0], [3, 4]], [[np.nan, np.nan], [1, 1]]])
    q = np.array([[3, 3.5], [0, 0]])
    assert hits_by_radius(cand, q, 1.0).tolist() == [[False, True], [False, False]]
    assert hits_by_radius(cand, q, 1.5).tolist() == [[False, True], [False, True]]
    assert Positives.parse("radius:2.5") == Positives("radius", 2.5)
    with pytest.raises(PlacerecError):
        Positives.parse("radius:-1")


def test_error_stats_and_summary():
    s = error_stats(np.array([0.1, 0.4, 0.9, 3.0, np.nan]))
    assert s["within_0.5m"] == pytest.approx(2 / 5) and s["within_1m"] == pytest.approx(3 / 5)
    assert s["median_m"] == pytest.approx(0.65) and s["count"] == 4
    answers = [Answer("a", 0.0, 0.0, 1.0, False), Answer(None, np.nan, np.nan, 0.0, True)]
    rep = summarise(np.array([[True], [False]]), np.array([True, True]), answers,
                    np.array(["a", "b"], dtype=object), np.array([[0.0, 0.1], [5.0, 5.0]]), {})
    assert rep["accuracy"] == 0.5 and rep["unknown"] == 1
    assert rep["recall"]["1"] == 0.5
    assert rep["error"]["mean_m"] == pytest.approx(0.1)


def test_a_report_folder_is_only_replaced_when_it_holds_a_placerec_report(tmp_path):
    """Issue #30 (10): an evaluate report over an earlier --track report left its frames.csv and
    trajectory.png mixed into the new one; a report is now replaced whole, only with overwrite, and
    never when it holds the user's files."""
    import os

    import numpy as np

    from placerec.core.errors import OptionError
    from placerec.core.io import write_image
    from placerec.evaluation.report import publish_report

    def track(d):
        (d / "report.json").write_text('{"config": {"method": "filter"}, "tracker": {}}')
        (d / "frames.csv").write_text("sequence,frame\na,1\n")
        write_image(d / "trajectory.png", np.zeros((4, 4, 3), np.uint8))  # a figure placerec drew

    def single(d):
        (d / "report.json").write_text('{"config": {}, "queries": 1}')
        (d / "per_query.csv").write_text("query\n")

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.json").write_text("my own notes")
    (mine / "notes.txt").write_text("precious")
    with pytest.raises(OptionError, match="not a placerec report"):
        publish_report(mine, single, overwrite=True)
    assert (mine / "report.json").read_text() == "my own notes"
    rep = tmp_path / "rep"
    publish_report(rep, track)
    os.chmod(rep, 0o700)
    os.chmod(rep / "report.json", 0o600)
    with pytest.raises(OptionError, match="earlier report; pass --overwrite"):
        publish_report(rep, single)
    publish_report(rep, single, overwrite=True)
    assert sorted(p.name for p in rep.iterdir()) == ["per_query.csv", "report.json"]  # nothing of the track's
    assert (rep.stat().st_mode & 0o777, (rep / "report.json").stat().st_mode & 0o777) == (0o700, 0o600)
    (rep / "extra.txt").write_text("kept")
    with pytest.raises(OptionError, match="extra.txt"):
        publish_report(rep, track, overwrite=True)
    assert (rep / "extra.txt").read_text() == "kept"
    (rep / "extra.txt").unlink()
    (rep / "per_query.csv").write_text("a,b\n")  # the user's table, and photo, under a report's names
    with pytest.raises(OptionError, match="per_query.csv"):
        publish_report(rep, track, overwrite=True)
    (rep / "per_query.csv").write_text("query\n")
    (rep / "recall_at_k.png").write_bytes(b"\x89PNG\r\n\x1a\n a photo")
    with pytest.raises(OptionError, match="recall_at_k.png"):
        publish_report(rep, track, overwrite=True)
    assert (rep / "recall_at_k.png").read_bytes().endswith(b"a photo")


def test_queries_that_are_references_are_counted_and_warned_about(tiny_wh, tmp_path, caplog):
    """An index built on every row and evaluated on the same manifest answers each query with itself:
    the report says how many queries the index holds, and a warning says why recall means nothing."""
    import logging

    from placerec.evaluation.evaluate import evaluate_index
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    opts = EmbedOptions(workers=0, cache_dir=None)
    man = tiny_wh / "manifest.csv"
    build_index(man, tmp_path / "all", model="resnet18", weights="random", input_size=32, options=opts)
    build_index(man, tmp_path / "train", model="resnet18", weights="random", input_size=32, split="train",
                options=opts)
    with caplog.at_level(logging.WARNING, logger="placerec.evaluation.evaluate"):
        rep = evaluate_index(tmp_path / "train", man, split="test", options=opts, latency_samples=0)
    assert rep["config"]["queries_in_index"] == 0 and "reference images" not in caplog.text
    with caplog.at_level(logging.WARNING, logger="placerec.evaluation.evaluate"):
        rep = evaluate_index(tmp_path / "all", man, split="test", options=opts, latency_samples=0)
    assert rep["config"]["queries_in_index"] == rep["queries"] > 0
    assert f"{rep['queries']} of {rep['queries']} queries are reference images" in caplog.text


def test_worst_queries_mosaic_shows_each_query_and_its_neighbours(tmp_path):
    """One row per query: the query picture, then its neighbours in rank order, each resized to the tile
    width over its caption; an unreadable picture, or a missing neighbour, leaves its tile grey."""
    from types import SimpleNamespace

    import cv2

    from placerec.evaluation.plots import CAPTION, TILE, worst_queries

    rng = np.random.default_rng(0)
    pics = []
    for i in range(3):
        f = tmp_path / f"p{i}.png"
        cv2.imwrite(str(f), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
        pics.append(f)
    nb = [{"path": str(pics[2]), "rank": 1, "cell": "c7", "distance": 0.25},
          {"path": str(tmp_path / "gone.jpg"), "rank": 2, "cell": "c8", "distance": 0.5}]
    results = [SimpleNamespace(query=str(pics[0]), answer=SimpleNamespace(label="c7"), neighbors=nb),
               SimpleNamespace(query=str(pics[1]), answer=SimpleNamespace(label="c1"), neighbors=nb[:1])]
    out = worst_queries(tmp_path / "w.png", results, ["c7", "c2"], n_neighbors=3)
    m = cv2.imread(str(out))
    assert m.shape == (2 * (TILE + CAPTION), 4 * TILE, 3)
    tile = lambda r, c: m[r * (TILE + CAPTION):r * (TILE + CAPTION) + TILE, c * TILE:(c + 1) * TILE]  # noqa: E731
    for (r, c), f in {(0, 0): pics[0], (1, 0): pics[1], (0, 1): pics[2], (1, 1): pics[2]}.items():
        want = cv2.resize(cv2.imread(str(f)), (TILE, TILE), interpolation=cv2.INTER_AREA)
        assert np.array_equal(tile(r, c), want), (r, c)
    assert (tile(0, 2) == 235).all() and (tile(1, 2) == 235).all() and (tile(0, 3) == 235).all()
    caption = m[TILE:TILE + CAPTION, :TILE]
    assert (caption < 128).any() and (m[TILE:TILE + CAPTION, 3 * TILE:] == 255).all()  # text, and none for no tile


def test_recall_by_radius_counts_a_reference_within_each_radius():
    """Hand-computed: query 0's first candidate is 0.4 m away (a hit at 0.5 m), query 1's first is 1.5 m
    and its second 0.8 m (a hit at 1 m from rank 2), query 2 has no reference within 0.5 m in the map.
    Fails if the radius is compared squared, or queries without a positive are scored as misses."""
    from types import SimpleNamespace

    from placerec.evaluation.evaluate import recall_by_radius

    refs = np.array([[0.0, 0.4], [0.0, 1.5], [3.0, 0.8], [10.0, 10.0]])
    q = np.array([[0.0, 0.0], [3.0, 0.0], [8.5, 10.0]])
    loc = SimpleNamespace(place_xy=refs)
    res = [SimpleNamespace(xy=refs[[0, 3]]), SimpleNamespace(xy=refs[[1, 2]]), SimpleNamespace(xy=refs[[3, 0]])]
    out = recall_by_radius(res, loc, q)
    assert out["0.5"]["1"] == 1.0  # only query 0 has a reference within 0.5 m, and it is ranked first
    assert out["1"]["1"] == pytest.approx(0.5) and out["1"]["5"] == 1.0  # query 1 from rank 2
    assert out["2"]["1"] == pytest.approx(2 / 3) and out["2"]["5"] == 1.0  # query 2's reference is 1.5 m away
    assert recall_by_radius(res, SimpleNamespace(place_xy=np.full((4, 2), np.nan)), q) == {}


def test_latency_leaves_out_a_stage_the_localizer_does_not_run():
    """#31: a stage missing from the timings (a classifier has no search) was reported with the total."""
    from placerec.evaluation.evaluate import latency_stats

    lat = latency_stats([{"load": 0.001, "embed": 0.004, "vote": 0.001},
                         {"load": 0.001, "embed": 0.006, "vote": 0.001}])
    assert "search" not in lat and "preprocess" not in lat
    assert lat["embed"]["mean_ms"] == pytest.approx(5.0) and lat["total"]["mean_ms"] == pytest.approx(7.0)


def test_queries_with_only_x_y_find_their_cells_in_a_synthetic_index(tiny_wh, tmp_path):
    """#31: an x,y-only query manifest against a synthetic index had zero positives (two cell schemes)."""
    import csv

    from placerec.evaluation.evaluate import evaluate_index
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    opts = EmbedOptions(workers=0, cache_dir=None, backend="torch")
    build_index(tiny_wh / "manifest.csv", tmp_path / "idx", model="resnet18", weights="random", input_size=32,
                split="train", options=opts)
    rows = [r for r in csv.DictReader((tiny_wh / "manifest.csv").open()) if r["split"] == "test"]
    q = tmp_path / "q.csv"
    with q.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["path", "x", "y"])
        w.writerows([[str(tiny_wh / r["path"]), r["x"], r["y"]] for r in rows])
    rep = evaluate_index(tmp_path / "idx", q, options=opts, latency_samples=0)
    assert rep["queries"] == len(rows) and rep["queries_without_positive"] == 0
