import json

import pytest
from cli_run import CliRunner

from placerec.cli.main import app

runner = CliRunner()


def run(*args: str, code: int = 0):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == code, r.output + (repr(r.exception) if r.exception else "")
    return r


@pytest.fixture(scope="module")
def built(tiny_wh, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "idx"
    run("index", "build", tiny_wh / "manifest.csv", "--out", out, "--split", "train", "--model", "resnet18",
        "--size", "64", "--quiet", "--workers", "0")
    return out


def test_build_query_evaluate(tiny_wh, built, tmp_path):
    info = json.loads(run("index", "info", built, "--json").output)
    assert info["references"] == 48 and info["places"] == 24 and info["model"] == "resnet18"
    q = tiny_wh / "sweep_02" / "q0003.jpg"  # a held-out robot query
    r = run("query", built, q, "--k", "3", "--json")
    obj = json.loads(r.output.strip().splitlines()[0])
    assert obj["query"].endswith("q0003.jpg")
    assert [n["rank"] for n in obj["neighbors"]] == [1, 2, 3]
    assert set(obj["answer"]) == {"label", "x", "y", "confidence", "unknown", "heading", "heading_confidence"}
    table = run("query", built, q, "--quiet").output
    assert "answer:" in table and "rank" in table
    rep = tmp_path / "rep"
    out = run("evaluate", built, tiny_wh / "manifest.csv", "--split", "test", "--out", rep, "--quiet",
              "--latency-samples", "3", "--workers", "0").output
    assert "recall@k" in out and "voted accuracy" in out
    report = json.loads((rep / "report.json").read_text())
    assert report["queries"] == 24 and report["queries_without_positive"] == 0
    import csv

    rows = list(csv.DictReader((rep / "per_query.csv").open()))
    ranks = [int(r["first_positive_rank"]) for r in rows]
    for k in (1, 5, 10):  # recomputed by hand from each query's first positive rank
        assert report["recall"][str(k)] == pytest.approx(sum(1 <= f <= k for f in ranks) / len(ranks)), k
    assert report["recall"]["1"] > 1 / 24  # a held-out sweep of 24 places: far above chance
    for f in ("per_query.csv", "recall_at_k.png", "error_histogram.png", "confusion.png", "worst_queries.png"):
        assert (rep / f).is_file(), f
    assert set(report["latency"]) >= {"load", "preprocess", "embed", "search", "vote", "total"}


def test_queries_that_are_references_are_found_first(tiny_wh, built, tmp_path):
    out = tmp_path / "self"
    run("evaluate", built, tiny_wh / "manifest.csv", "--split", "train", "--out", out, "--quiet",
        "--latency-samples", "0", "--workers", "0")
    report = json.loads((out / "report.json").read_text())
    assert report["recall"]["1"] == 1.0


def test_index_add_appends_without_reembedding(tiny_wh, built, tmp_path):
    import shutil

    copy = tmp_path / "idx"
    shutil.copytree(built, copy)
    r = run("index", "add", copy, tiny_wh / "manifest.csv", "--split", "test", "--quiet", "--workers", "0")
    assert "added 24, now 72" in r.output
    r = run("index", "add", copy, tiny_wh / "manifest.csv", "--split", "test", "--quiet", "--workers", "0")
    assert "added 0, now 72" in r.output


def test_user_errors_are_one_line_without_traceback(tiny_wh, built, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("file,x\nfoo.jpg,1\n")
    r = run("index", "build", bad, "--out", tmp_path / "i", code=1)
    assert r.output.strip().count("\n") == 0 and "no 'path' column" in r.output
    assert "Traceback" not in r.output
    r = run("query", tmp_path / "nothing", tiny_wh / "sweep_00" / "a0_r00_c0.jpg", code=1)
    assert "index directory not found" in r.output
    r = run("evaluate", built, tiny_wh / "manifest.csv", "--positives", "radius:x", code=2)  # a bad option value
    assert "bad --positives" in r.output
    r = run("index", "build", tiny_wh / "manifest.csv", "--out", tmp_path / "i", "--model", "nonet", code=2)
    assert "unknown model 'nonet'" in r.output


@pytest.mark.parametrize("change", ["seed", "digest"])
def test_index_built_by_another_model_is_refused(tiny_wh, built, tmp_path, change):
    import shutil

    copy = tmp_path / "idx"
    shutil.copytree(built, copy)
    meta = json.loads((copy / "meta.json").read_text())
    if change == "seed":
        meta["model"]["config"]["seed"] = 7  # the recipe now makes other weights
    else:
        meta["model"]["digest"] = "0" * 64  # filled by another embedder
    (copy / "meta.json").write_text(json.dumps(meta))
    r = run("query", copy, tiny_wh / "sweep_00" / "a0_r00_c0.jpg", code=1)
    assert "is not the one that built this index" in r.output


def test_a_command_leaves_the_process_logging_and_progress_as_it_found_them(tiny_wh, tmp_path):
    """CLI commands run in-process (tests, notebooks, wrappers): --quiet must not silence the
    placerec logger or the progress bars for whatever runs next (a leaked WARNING level made
    another test's INFO assertions depend on test order)."""
    import logging

    from placerec.core import progress

    logger = logging.getLogger("placerec")
    before_level, before_bars = logger.level, progress.forced()
    run("index", "build", tiny_wh / "missing.csv", "--out", tmp_path / "i", "--quiet", code=1)
    assert (logger.level, progress.forced()) == (before_level, before_bars)
    run("index", "build", tiny_wh / "missing.csv", "--out", tmp_path / "i", code=1)
    assert (logger.level, progress.forced()) == (before_level, before_bars)


def test_an_answer_prints_a_position_only_where_its_places_have_one(tiny_wh, built, tmp_path):
    """Places named by section alone printed 'x= y=' (empty) after every answer."""
    import csv

    rows = [r for r in csv.DictReader((tiny_wh / "manifest.csv").open()) if r["split"] == "train"][:12]
    m = tmp_path / "sections.csv"
    with m.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["path", "section"])
        w.writerows([[str(tiny_wh / r["path"]), f"bay{int(r['cell']) // 4}"] for r in rows])
    idx = tmp_path / "sections"
    hint = run("index", "build", m, "--out", idx, "--model", "resnet18", "--size", "64", "--quiet", code=1).output
    assert "--label section" in hint and not idx.exists()  # the default label (cell) needs cells or x,y: said how
    run("index", "build", m, "--out", idx, "--label", "section", "--model", "resnet18", "--size", "64", "--quiet",
        "--workers", "0")
    q = tiny_wh / "sweep_02" / "q0003.jpg"
    answer = [ln for ln in run("query", idx, q, "--quiet").output.splitlines() if ln.startswith("answer:")]
    assert len(answer) == 1 and "bay" in answer[0] and "x=" not in answer[0], answer
    table = run("query", idx, q, "--quiet").output.splitlines()
    header = next(ln.split() for ln in table if ln.startswith("rank"))
    assert "section" in header and not {"cell", "x", "y"} & set(header), header  # no column empty in every row
    positioned = [ln for ln in run("query", built, q, "--quiet").output.splitlines() if ln.startswith("answer:")]
    assert "x=" in positioned[0] and "y=" in positioned[0], positioned
