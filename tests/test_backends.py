"""The backend auto runs: chosen by measurement per machine and embedder, never one that changes
the vectors, cached, and recorded in the index."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from placerec.inference import backends
from placerec.inference.backends import BackendChoice, candidates, choose, effective_options, has_bf16_units, run_model
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import load_model


@pytest.fixture
def model():
    return load_model("resnet18", weights="random", input_size=32)


@pytest.fixture(autouse=True)
def fresh(monkeypatch):
    monkeypatch.setattr(backends, "_CHOICES", {})


def test_the_fastest_backend_that_keeps_the_vectors_wins_and_is_cached(model, tmp_path, monkeypatch):
    opts = EmbedOptions(cache_dir=tmp_path)
    monkeypatch.setattr(backends, "candidates", lambda allow_bf16=True: [("onnx", False), ("torch", False),
                                                                         ("torch", True)][: 3 if allow_bf16 else 2])
    calls = []

    def fake(m, o, cands):
        calls.append(cands)
        return ({"onnx": 3.0, "torch": 2.0, "torch-bf16": 1.0}, {"onnx": 1.0, "torch": 1.0, "torch-bf16": 0.99})

    monkeypatch.setattr(backends, "_measure", fake)
    c = choose(model, opts)
    assert (c.backend, c.bf16, c.source) == ("torch", False, "measured")  # bf16 is faster but changes vectors
    saved = json.loads((tmp_path / "backends.json").read_text())
    assert len(saved) == 1 and next(iter(saved.values()))["backend"] == "torch"
    monkeypatch.setattr(backends, "_CHOICES", {})  # a new process: the file answers, nothing is measured
    assert choose(model, opts).source == "cached" and len(calls) == 1
    # with a vector-exact bf16 it would have been chosen; and the effective options say so
    monkeypatch.setattr(backends, "_measure", lambda m, o, c: ({"onnx": 3.0, "torch": 2.0, "torch-bf16": 1.0},
                                                               {"onnx": 1.0, "torch": 1.0, "torch-bf16": 0.9995}))
    c = choose(model, opts, remeasure=True)
    assert c.name == "torch-bf16"
    eff = effective_options(model, opts)
    assert (eff.backend, eff.bf16) == ("torch", True)
    # a features folder keeps one precision: bf16 is no candidate there
    eff = effective_options(model, EmbedOptions(cache_dir=tmp_path, features=tmp_path / "f"))
    assert not eff.bf16 and eff.backend == "torch"


def test_a_forced_backend_is_not_measured(model, tmp_path, monkeypatch):
    monkeypatch.setattr(backends, "_measure", lambda *a: pytest.fail("measured a forced backend"))
    assert choose(model, EmbedOptions(backend="onnx", cache_dir=tmp_path)).describe() == "onnx (forced)"
    assert choose(model, EmbedOptions(bf16=True, cache_dir=tmp_path)).name == "torch-bf16"
    assert effective_options(model, EmbedOptions(backend="torch")).backend == "torch"


def test_a_damaged_cache_is_measured_again_and_rewritten(model, tmp_path, monkeypatch):
    (tmp_path / "backends.json").write_text("{not json")
    monkeypatch.setattr(backends, "_measure", lambda m, o, c: ({"torch": 1.0}, {"torch": 1.0}))
    assert choose(model, EmbedOptions(cache_dir=tmp_path)).name == "torch"
    assert json.loads((tmp_path / "backends.json").read_text())


def test_real_measurement_on_this_machine(model, tmp_path):
    c = choose(model, EmbedOptions(cache_dir=tmp_path))
    assert c.source == "measured" and set(c.ms_per_image) == {b + ("-bf16" if f else "") for b, f in candidates()}
    assert all(v > 0 for v in c.ms_per_image.values())
    assert c.cosine[c.name] >= backends.MIN_COSINE
    assert c.ms_per_image[c.name] == min(v for k, v in c.ms_per_image.items() if c.cosine[k] >= backends.MIN_COSINE)
    # the chosen backend's vectors agree with torch fp32 on a new input
    x = torch.randn(3, 3, 32, 32)
    a = run_model(model, x, effective_options(model, EmbedOptions(cache_dir=tmp_path)))
    b = run_model(model, x, EmbedOptions(backend="torch"))
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cos.min() > 0.998


def test_bf16_is_a_candidate_only_with_bf16_units():
    assert has_bf16_units({"avx512f", "avx512_bf16"}) and has_bf16_units({"amx_bf16"})
    assert not has_bf16_units({"avx2", "avx512f"})
    assert ("torch", True) not in candidates(allow_bf16=False)


def test_the_index_records_and_shows_its_backend(tiny_wh, tmp_path):
    from cli_run import CliRunner

    from placerec.cli.main import app
    from placerec.inference.build import build_index, index_summary

    opts = EmbedOptions(workers=0)
    idx = build_index(tiny_wh / "manifest.csv", tmp_path / "idx", model="resnet18", weights="random",
                      input_size=32, options=opts)
    rec = idx.meta["backend"]
    # the backend recorded is the one this machine's measurement picked (the fastest that keeps the
    # vectors), not merely some backend (#31: the test accepted any)
    picked = choose(load_model("resnet18", weights="random", input_size=32), opts)
    assert rec["built_with"] == picked.name and rec["ms_per_image"] == picked.ms_per_image
    assert rec["source"].startswith(("measured", "cached"))
    assert index_summary(idx, tmp_path / "idx")["backend"] == rec["built_with"]
    r = CliRunner().invoke(app, ["index", "info", str(tmp_path / "idx")])
    assert r.exit_code == 0 and rec["built_with"] in r.output


def test_a_backend_choice_says_what_was_measured():
    c = BackendChoice("torch", False, "measured", {"torch": 2.0, "onnx": 3.25}, {"torch": 1.0, "onnx": 0.99912})
    assert c.describe() == "torch: 2.00 ms/image (onnx 3.25; cosine to fp32 >= 0.9991), measured on this machine"
    assert BackendChoice("onnx", False, "forced").describe() == "onnx (forced)"


def _bf16_fastest(monkeypatch):
    """A machine where bf16 is the fastest and keeps the vectors (cosine 0.9995)."""
    monkeypatch.setattr(backends, "candidates", lambda allow_bf16=True: [("onnx", False), ("torch", False),
                                                                         ("torch", True)][: 3 if allow_bf16 else 2])
    monkeypatch.setattr(backends, "_measure", lambda m, o, c: ({"onnx": 3.0, "torch": 2.0, "torch-bf16": 1.0},
                                                               {"onnx": 1.0, "torch": 1.0, "torch-bf16": 0.9995}))


def test_a_map_too_small_to_check_bf16_is_built_and_queried_in_fp32(tiny_wh, tmp_path, monkeypatch):
    """bf16 moves vectors a little; below 100 references its effect on recall cannot be checked, so the
    map is built in fp32, and queries of an fp32 map run in fp32 (both sides of a distance share a
    precision); a map built in bf16 is queried in bf16."""
    from placerec.inference.build import build_index
    from placerec.inference.query import IndexLocalizer

    _bf16_fastest(monkeypatch)
    opts = EmbedOptions(cache_dir=tmp_path / "cache", workers=0)
    idx = build_index(tiny_wh / "manifest.csv", tmp_path / "idx", model="resnet18", weights="random",
                      input_size=32, options=opts)
    assert len(idx) < 100 and idx.meta["backend"]["built_with"] == "torch"  # the fastest fp32 candidate
    assert idx.meta["backend"]["bf16_check"]["why_not"] == "too few references"
    loc = IndexLocalizer(tmp_path / "idx", options=opts)
    assert (loc.options.backend, loc.options.bf16) == ("torch", False)
    meta = json.loads((tmp_path / "idx" / "meta.json").read_text())
    meta["backend"]["built_with"] = "torch-bf16"  # as a checked bf16 build records it
    (tmp_path / "idx" / "meta.json").write_text(json.dumps(meta))
    loc = IndexLocalizer(tmp_path / "idx", options=opts)
    assert (loc.options.backend, loc.options.bf16) == ("torch", True)


def test_where_bf16_is_fastest_a_features_folder_stays_fp32_and_the_cache_keeps_precisions_apart(
        tiny_wh, tmp_path, monkeypatch):
    """On a machine where auto picks bf16 (AMX, say), the vectors a features folder keeps are still fp32
    (they must match whatever embeds into it later), and the hidden cache files bf16 vectors apart from
    fp32 ones, so an fp32 run never gets a bf16 vector back from the cache."""
    from placerec.data.camera import resolve_geometry
    from placerec.data.manifest import read_manifest
    from placerec.inference.embed import embed
    from placerec.inference.features import FeatureStore, StoreSpec, cache_store_dir

    m = read_manifest(tiny_wh / "manifest.csv").subset(range(6))
    geo = resolve_geometry(m)
    net = load_model("resnet18", weights="random", input_size=64)
    fp32 = embed(net, m.files, geo, EmbedOptions(workers=0, backend="torch")).vectors
    _bf16_fastest(monkeypatch)
    kept = embed(net, m.files, geo, EmbedOptions(workers=0, features=tmp_path / "F"))
    assert FeatureStore.open(tmp_path / "F").header["bf16"] is False and np.allclose(kept.vectors, fp32, atol=1e-5)
    cache = EmbedOptions(workers=0, cache_dir=tmp_path / "cache")
    auto = embed(net, m.files, geo, cache)
    assert auto.embedded == 6 and not np.allclose(auto.vectors, fp32, atol=1e-5)  # it did run in bf16
    assert (auto.vectors * fp32).sum(1).min() > 0.998
    assert cache_store_dir(tmp_path / "cache", StoreSpec.of(net, geo, bf16=True)).is_dir()
    again = embed(net, m.files, geo, cache)
    assert again.reused == 6 and np.array_equal(again.vectors, auto.vectors)
    forced = embed(net, m.files, geo, EmbedOptions(workers=0, cache_dir=tmp_path / "cache", backend="torch"))
    assert forced.reused == 0 and np.allclose(forced.vectors, fp32, atol=1e-5)
