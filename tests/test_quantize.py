"""int8 embedders (placerec.inference.quantize, index build --int8): the check that judges them, and an int8
index whose query, add and reload run the same int8 network."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from placerec.core.errors import PlacerecError
from placerec.data.manifest import read_manifest, write_manifest
from placerec.index.store import PlaceIndex
from placerec.inference import quantize
from placerec.inference.build import add_to_index, build_index
from placerec.inference.embed import embed
from placerec.inference.options import EmbedOptions
from placerec.inference.query import IndexLocalizer

pytestmark = pytest.mark.skipif(not quantize.available(), reason="needs onnx and onnxruntime")


def _brute_recall(v, labels):
    hits, n = 0, 0
    for i in range(len(v)):
        if (labels == labels[i]).sum() < 2:
            continue
        d = [np.inf if j == i else -float(v[i] @ v[j] / np.linalg.norm(v[i]) / np.linalg.norm(v[j]))
             for j in range(len(v))]
        hits += labels[int(np.argmin(d))] == labels[i]
        n += 1
    return hits / n, n


def test_recall_at_1_matches_brute_force_and_skips_places_seen_once():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(40, 8)).astype(np.float32)
    labels = np.array([str(i // 3) for i in range(39)] + ["lonely"])
    v[1::3] = v[0::3][: len(v[1::3])] + 0.3 * rng.normal(size=v[1::3].shape)  # look-alike pairs
    got = quantize.recall_at_1(v, labels)
    assert got == pytest.approx(_brute_recall(v, labels))
    assert got[1] == 39  # "lonely" is not counted


def test_check_accepts_near_copies_and_refuses_what_moves_the_neighbours():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(60, 16)).astype(np.float32)
    labels = np.array([str(i // 2) for i in range(60)])
    v[1::2] = v[0::2] + 0.5 * rng.normal(size=v[1::2].shape)
    ok = quantize.check(v, v + 1e-4 * rng.normal(size=v.shape), labels)
    assert ok["accepted"] and ok["cosine_min"] > 0.999 and ok["recall_at_1_int8"] == ok["recall_at_1_fp32"]
    bad = quantize.check(v, v + 0.6 * rng.normal(size=v.shape), labels)
    assert not bad["accepted"]
    assert "cosine" in bad["why_not"] and "recall@1" in bad["why_not"]
    # without anything to count recall by, int8 is refused however close the vectors are
    nolab = quantize.check(v, v + 1e-4 * rng.normal(size=v.shape), None)
    assert not nolab["accepted"] and "only 0 probes" in nolab["why_not"] and nolab["recall_rows"] == 0


@pytest.fixture(scope="module")
def int8_index(tiny_wh, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "ix"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(quantize, "MIN_PROBES", 10)  # the tiny map has 24 probes (the default asks for 50)
        # the int8 plumbing, on the global descriptor: a random ResNet18's regional one at 64 px quantises below
        # the check's cosine (0.967 < 0.98, refused as designed); benchmarks/int8.py measures the defaults
        idx = build_index(tiny_wh / "manifest.csv", out, model="resnet18", input_size=64, split="train", int8=True,
                          descriptor="global", options=EmbedOptions(workers=0, cache_dir=None))
    return out, idx


def test_int8_index_carries_its_model_and_queries_run_it(int8_index, tiny_wh):
    out, idx = int8_index
    rep = idx.meta["backend"]["int8"]
    assert rep["calibration_images"] == 24 and rep["probes"] == 24  # the tiny map has 48 train images: half each
    assert rep["recall_rows"] >= 12  # probes are whole places first (2 train sweeps: 2 images each)
    assert idx.meta["backend"]["built_with"] == "onnx-int8", rep["why_not"]
    meta = json.loads((out / "meta.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in meta.json"))
    assert set(meta["attachments"]) == {quantize.INT8_FILE}
    loc = IndexLocalizer(out, k=3, options=EmbedOptions(workers=0))
    assert loc.options.backend == "onnx-int8"
    # a reference queried as an image finds itself at distance ~0: the query ran the same int8 network
    ref = loc.index.references[5]["path"]
    from pathlib import Path

    with loc.single_view():  # the image as it is: one vector, searched directly
        v, ok = loc.outputs_for_files([Path(ref)])
    d, i = loc.index.search(v, 1)
    assert ok.all() and i[0, 0] == 5 and d[0, 0] < 1e-6
    # the fp32 network gives a different vector for the same image (else this test proves nothing)
    v32 = embed(loc.model, [Path(ref)], loc.geometry, EmbedOptions(workers=0, backend="torch")).vectors
    assert float(((v32 - v) ** 2).sum()) > 1e-8


def test_int8_index_add_uses_the_int8_model_and_damage_is_refused(int8_index, tiny_wh, tmp_path):
    import shutil

    out, _ = int8_index
    copy = tmp_path / "ix"
    shutil.copytree(out, copy)
    man = read_manifest(tiny_wh / "manifest.csv")
    test_rows = [r for r in man.rows if r["split"] == "test"][:3]
    write_manifest(tiny_wh / "int8_add.csv", test_rows, man.columns)
    idx, added = add_to_index(copy, tiny_wh / "int8_add.csv", EmbedOptions(workers=0, cache_dir=None))
    assert added == 3 and quantize.INT8_FILE in PlaceIndex.load(copy).attachments
    loc = IndexLocalizer(copy, k=1, options=EmbedOptions(workers=0))
    with loc.single_view():
        v, _ = loc.outputs_for_files([tiny_wh / test_rows[0]["path"]])
    d, i = loc.index.search(v, 1)
    assert i[0, 0] == len(idx) - 3 and d[0, 0] < 1e-6
    data = (copy / quantize.INT8_FILE).read_bytes()
    (copy / quantize.INT8_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(PlacerecError, match="embedder.int8.onnx: damaged"):
        PlaceIndex.load(copy)
    (copy / quantize.INT8_FILE).unlink()
    with pytest.raises(PlacerecError, match="embedder.int8.onnx: missing"):
        PlaceIndex.load(copy)


def test_int8_that_fails_the_check_is_not_used(tiny_wh, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(quantize, "MIN_COSINE", 1.01)  # no int8 network can pass this
    with caplog.at_level(logging.WARNING):
        idx = build_index(tiny_wh / "manifest.csv", tmp_path / "ix", model="resnet18", input_size=64, split="train",
                          int8=True, options=EmbedOptions(workers=0, cache_dir=None))
    assert idx.meta["backend"]["built_with"] != "onnx-int8"
    assert not idx.meta["backend"]["int8"]["accepted"] and "int8 NOT used" in caplog.text
    assert not (tmp_path / "ix" / quantize.INT8_FILE).exists()
    assert IndexLocalizer(tmp_path / "ix", options=EmbedOptions(workers=0)).options.backend != "onnx-int8"


def test_a_forced_backend_on_an_int8_index_says_it_embeds_in_fp32(int8_index, caplog):
    out, _ = int8_index
    with caplog.at_level(logging.WARNING):
        loc = IndexLocalizer(out, options=EmbedOptions(workers=0, backend="torch"))
    assert loc.options.backend == "torch" and "embeds in fp32 instead" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        loc = IndexLocalizer(out, options=EmbedOptions(workers=0, bf16=True))
    assert loc.options.backend == "onnx-int8" and not loc.options.bf16 and "--bf16 does not apply" in caplog.text


def test_too_small_a_check_refuses_int8_and_writes_strict_json(tiny_wh, tmp_path, caplog):
    man = read_manifest(tiny_wh / "manifest.csv")
    rows = [{**r, "path": str(f)} for r, f in zip(man.rows, man.files)]
    write_manifest(tmp_path / "three.csv", rows[:3], man.columns)
    write_manifest(tmp_path / "one_run.csv", [r for r in rows if r["sweep"] == "0"], man.columns)
    for name in ("three", "one_run"):
        with caplog.at_level(logging.WARNING):
            idx = build_index(tmp_path / f"{name}.csv", tmp_path / name, model="resnet18", input_size=64, int8=True,
                              options=EmbedOptions(workers=0, cache_dir=None))
        q = idx.meta["backend"]["int8"]
        assert not q["accepted"] and idx.meta["backend"]["built_with"] != "onnx-int8"
        json.loads((tmp_path / name / "meta.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    # one run (each place once): recall is counted over position neighbourhoods, not skipped
    assert q["recall_rows"] > 0 and "only" in q["why_not"]  # 12 probes < 50


def test_position_labels_group_neighbours():
    xy = np.array([[0, 0], [0.3, 0], [0.6, 0], [5, 5], [5.3, 5], [9, 0], [9.3, 0]], float)
    lab = quantize.position_labels(xy)
    assert lab[0] == lab[1] == lab[2] and lab[3] == lab[4] and lab[5] == lab[6] and len(set(lab)) == 3
    assert quantize.position_labels(np.array([[0, np.nan], [1, 1]])) is None


@pytest.mark.parametrize("passes", [True, False])
def test_a_bf16_choice_is_checked_on_recall_and_refused_when_it_fails(tiny_wh, tmp_path, monkeypatch, passes):
    from placerec.inference import backends
    from placerec.inference.backends import BackendChoice

    fake = BackendChoice("torch", True, "measured", {"onnx": 1.0, "torch": 2.0, "torch-bf16": 0.5},
                         {"onnx": 1.0, "torch": 1.0, "torch-bf16": 0.9999})
    monkeypatch.setattr(backends, "choose", lambda *a, **k: fake)  # as on a CPU where bf16 is fastest
    monkeypatch.setattr(quantize, "MIN_PROBES", 10)
    if not passes:
        monkeypatch.setattr(quantize, "MIN_COSINE", 1.01)
    idx = build_index(tiny_wh / "manifest.csv", tmp_path / "ix", model="resnet18", input_size=64, split="train",
                      options=EmbedOptions(workers=0, cache_dir=None))
    b = idx.meta["backend"]
    assert b["bf16_check"]["accepted"] is passes and b["bf16_check"]["recall_rows"] >= 10
    assert b["built_with"] == ("torch-bf16" if passes else "onnx")
