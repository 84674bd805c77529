"""placerec evaluate --compare: each variant equals building and evaluating that index by hand,
and the choice is recorded in the index so queries get it too."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from placerec.cli.main import main
from placerec.core.errors import OptionError, PlacerecError
from placerec.evaluation.compare import compare, parse_compare
from placerec.evaluation.evaluate import evaluate_index


def _run(*args: object) -> None:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    assert e.value.code in (0, None)


def test_compare_matches_indexes_built_by_hand(tiny_wh: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    man = tiny_wh / "manifest.csv"
    _run("index", "build", man, "--out", tmp_path / "gem", "--size", 32, "--split", "train", "--quiet", "--no-cache")
    _run("index", "build", man, "--out", tmp_path / "avg", "--size", 32, "--pooling", "avg", "--split", "train",
         "--quiet", "--no-cache")
    meta = json.loads((tmp_path / "avg" / "meta.json").read_text())
    assert meta["model"]["config"]["pooling"] == "avg"  # recorded: queries are pooled the same way
    capsys.readouterr()
    rows = compare(tmp_path / "gem", man, "pooling=avg,gem;size=32,48", split="test")
    assert [r["variant"] for r in rows].count("as built") == 1 and len(rows) == 4  # gem/32 is the index itself
    by_hand = {p: evaluate_index(tmp_path / p, man, split="test", latency_samples=0)["recall"]["1"]
               for p in ("gem", "avg")}
    got = {(r["pooling"], r["size"]): r["recall"]["1"] for r in rows}
    assert got[("gem", "32")] == pytest.approx(by_hand["gem"])
    assert got[("avg", "32")] == pytest.approx(by_hand["avg"])
    assert [r["recall"]["1"] for r in rows] == sorted((r["recall"]["1"] for r in rows), reverse=True)
    _run("evaluate", tmp_path / "gem", man, "--split", "test", "--compare", "pooling=avg", "--quiet")
    out = capsys.readouterr().out
    assert "as built" in out and "pooling=avg" in out and "best:" in out
    from placerec.evaluation.compare import format_compare

    variant = next(r for r in rows if r["variant"] != "as built")  # as if a variant had won
    table = format_compare([variant, *(r for r in rows if r is not variant)])
    hint = table.split("rebuild the index with it (", 1)[1].rsplit(")", 1)[0]
    # a command to paste: the index's own references (their split: without it the rebuilt index held the test
    # queries too, a new user's pass), a new folder beside it, no "..."
    assert hint.startswith(f"placerec index build {man.resolve()} --out {tmp_path / 'gem'}_best --split train "
                           "--model ")


@pytest.mark.parametrize(("spec", "words"), [
    ("pooling=max", "pooling is avg or gem"), ("colour=1,2", "KEY one of"), ("size=big", "whole pixels"),
    ("", "at least one"), ("model=a,b,c;size=64,96,128", "9 variants"), ("size=8", "[32, 1024]"),
    ("size=64;size=96", "size is named twice"), ("geometry=circle,frame", "separated by |"),
    ("geometry=circle|", "empty value"), ("pooling=avg,,gem", "empty value"), ("rerank=0,all", "rerank values")])
def test_bad_compare_specs_are_refused(spec: str, words: str) -> None:
    with pytest.raises(OptionError, match=None) as e:
        parse_compare(spec)
    assert words in str(e.value) and "--compare" in str(e.value)
    assert parse_compare("geometry=circle|frame:1,2,3") == {"geometry": ["circle", "frame:1,2,3"]}


def test_the_rebuild_hint_names_only_flags_index_build_accepts() -> None:
    from placerec.evaluation.compare import rebuild_flags

    built = {"variant": "as built", "model": "efficientnet_lite0", "pooling": "gem", "descriptor": "mb5+mb6:3x3",
             "size": "64", "geometry": "circle"}
    named = {**built, "variant": "pooling=avg", "pooling": "avg"}
    assert rebuild_flags(named, [built, named]) == ("--model efficientnet_lite0 --pooling avg --descriptor mb5+mb6:3x3 "
                                                    "--size 64")
    flat = {**built, "variant": "descriptor=global", "descriptor": "last:global"}
    assert "--descriptor last:global" in rebuild_flags(flat, [built, flat])
    ckpt = {**built, "variant": "model=emb.pt", "model": "emb.pt", "size": "64"}
    assert rebuild_flags(ckpt, [built, ckpt]) == "--model emb.pt"  # a checkpoint fixes its pooling and size
    frame = {**built, "variant": "geometry=frame", "geometry": "frame"}
    assert rebuild_flags(frame, [built, frame]).endswith("--geometry frame")
    tone = {**built, "variant": "photometric=clahe+imagenet", "photometric": "clahe+imagenet"}
    assert rebuild_flags(tone, [built, tone]).endswith("--photometric clahe+imagenet")
    tone_ckpt = {**tone, "model": "emb.pt"}
    assert rebuild_flags(tone_ckpt, [built, tone_ckpt]) == "--model emb.pt"  # a checkpoint keeps its own
    plain = {**built, "variant": "rerank=0", "rerank": "0"}
    assert rebuild_flags(plain, [built, plain]).endswith("--rerank 0")  # not the default: named
    assert "--rerank" not in rebuild_flags({**plain, "rerank": "10"}, [built, plain])


def test_variants_are_checked_before_anything_is_built(tiny_wh: Path, tmp_path: Path, monkeypatch) -> None:
    from placerec.inference import build
    from placerec.inference.options import EmbedOptions

    build.build_index(tiny_wh / "manifest.csv", tmp_path / "idx", model="resnet18", weights="random", input_size=32,
                      split="train", options=EmbedOptions(workers=0, cache_dir=None))
    monkeypatch.setattr(build, "build_index", lambda *a, **k: pytest.fail("built before the spec was checked"))
    for spec, words in (("model=nowhere.pt", "neither a backbone"), ("geometry=500,500,40", "outside the index's"),
                        ("geometry=frame;geometry=circle", "geometry=V1|V2")):
        with pytest.raises(OptionError) as e:
            compare(tmp_path / "idx", tiny_wh / "manifest.csv", spec, split="test")
        assert words in str(e.value), (spec, str(e.value))


def test_compare_keeps_one_variants_session_at_a_time(tiny_wh: Path, tmp_path: Path, monkeypatch) -> None:
    """Bug caught (issue #42 §1): the ONNX sessions of finished variants stayed beside the next one's (each
    holds its arena: --compare peaked at 2.3 GB where evaluate alone takes 1.4 GB)."""
    from placerec.inference import onnx_backend
    from placerec.inference.options import EmbedOptions

    if not onnx_backend.available():
        pytest.skip("onnxruntime is not installed")
    man = tiny_wh / "manifest.csv"
    _run("index", "build", man, "--out", tmp_path / "idx", "--size", 32, "--split", "train", "--quiet", "--no-cache",
         "--backend", "onnx", "--rerank", 0)  # one network a variant (its variants inherit --rerank 0)
    held: list[int] = []
    real = onnx_backend.ort_session

    def counting(*a, **kw):
        sess = real(*a, **kw)
        held.append(len(onnx_backend._sessions))
        return sess

    monkeypatch.setattr(onnx_backend, "ort_session", counting)
    onnx_backend.release_sessions()
    rows = compare(tmp_path / "idx", man, "size=48,64", split="test", options=EmbedOptions(backend="onnx", workers=0))
    assert len(rows) == 3 and held and max(held) == 1


def test_tune_chooses_on_other_queries_and_only_scores_these(tiny_wh: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    """Issue #44: --compare named its best on the queries it reported. With --tune the variants are ranked on
    the tuning rows (split=tune) and scored on the others. Fails if the ranking still uses the scored queries,
    if the tuning queries are read with the references (all rows, not split=tune), or if an overlap passes."""
    import csv

    from placerec.evaluation.compare import format_compare

    rows = list(csv.DictReader((tiny_wh / "manifest.csv").open()))
    test = [r for r in rows if r["split"] == "test"]
    for i, r in enumerate(test):
        r["split"] = "tune" if i % 2 else "test"
    man = tmp_path / "manifest.csv"  # the same images (absolute paths), half the queries marked tune
    with man.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "path": str((tiny_wh / r["path"]).resolve())} for r in rows)
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    build_index(man, tmp_path / "idx", model="resnet18", weights="random", input_size=32, split="train",
                options=EmbedOptions(workers=0, cache_dir=None))
    got = compare(tmp_path / "idx", man, "pooling=avg", split="test", tune=man)
    assert [r["tune_recall"]["1"] for r in got] == sorted((r["tune_recall"]["1"] for r in got), reverse=True)
    built = next(r for r in got if r["variant"] == "as built")
    for split, key in (("tune", "tune_recall"), ("test", "recall")):  # each as evaluate gives it on those rows
        by_hand = evaluate_index(tmp_path / "idx", man, split=split, latency_samples=0)["recall"]["1"]
        assert built[key]["1"] == pytest.approx(by_hand)
    assert "chosen on the tuning queries" in format_compare(got) and "tuning recall@1" in format_compare(got)
    plain = [{k: v for k, v in r.items() if not k.startswith("tune")} for r in got]  # as compare gives without
    assert "chosen and scored on the same queries" in format_compare(plain)
    with pytest.raises(OptionError, match="among the queries scored"):  # tuning on the scored queries
        compare(tmp_path / "idx", man, "pooling=avg", split="tune", tune=man)
    with pytest.raises(PlacerecError, match="no split=tune rows") as bad_file:  # the file's fault: exit status 1
        compare(tmp_path / "idx", man, "pooling=avg", split="test", tune=tiny_wh / "manifest.csv")
    assert not isinstance(bad_file.value, OptionError)
    with pytest.raises(SystemExit) as e:
        main(["evaluate", str(tmp_path / "idx"), str(man), "--tune", str(man), "--quiet"])
    assert e.value.code == 2 and "--tune chooses among --compare's variants" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # an option compare does not use is named, with what to do
        main(["evaluate", str(tmp_path / "idx"), str(man), "--compare", "pooling=avg", "--latency-samples", "0"])
    assert e.value.code == 2 and "drop --latency-samples" in capsys.readouterr().err
    # the ranking follows the tuning queries: a variant best on them and worst on the scored ones comes first
    from placerec.evaluation import evaluate as ev

    real = ev.evaluate_index

    def rigged(idx, queries, **kw):
        rep = real(idx, queries, **kw)
        tuned = kw.get("split") == "tune"
        good = (Path(idx) != tmp_path / "idx") == tuned  # the variant wins on tune, the index as built on test
        return {**rep, "recall": {**rep["recall"], "1": 0.9 if good else 0.1}}

    monkeypatch.setattr(ev, "evaluate_index", rigged)
    got = compare(tmp_path / "idx", man, "pooling=avg", split="test", tune=man)
    assert got[0]["variant"] == "pooling=avg" and got[0]["recall"]["1"] == 0.1 and got[0]["tune_recall"]["1"] == 0.9

