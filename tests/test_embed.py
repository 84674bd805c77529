import shutil

import numpy as np
import pytest

from placerec.core.errors import PlacerecError
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest
from placerec.inference.embed import embed_manifest
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import load_model


@pytest.fixture(scope="module")
def model():
    return load_model("resnet18", input_size=64)


def test_cache_returns_identical_vectors_and_skips_work(tiny_wh, tmp_path, model, monkeypatch):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(10))
    geo = resolve_geometry(m)
    opts = EmbedOptions(batch_size=4, workers=0, cache_dir=tmp_path, backend="torch")
    a, ok = embed_manifest(model, m, geo, opts)
    assert ok.all() and np.allclose(np.linalg.norm(a, axis=1), 1, atol=1e-5)
    import placerec.inference.embed as embed

    calls = []
    real = embed.run_model
    monkeypatch.setattr(embed, "run_model", lambda *x, **k: calls.append(1) or real(*x, **k))
    b, _ = embed_manifest(model, m, geo, opts)
    assert calls == [] and np.array_equal(a, b)
    nocache, _ = embed_manifest(model, m, geo, EmbedOptions(batch_size=3, workers=0, backend="torch"))
    assert np.allclose(a, nocache, atol=1e-5)  # batch size does not change fp32 results


def test_workers_give_the_same_embeddings(tiny_wh, model):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(16))
    geo = resolve_geometry(m)
    a, _ = embed_manifest(model, m, geo, EmbedOptions(batch_size=4, workers=0))
    b, _ = embed_manifest(model, m, geo, EmbedOptions(batch_size=4, workers=2))
    assert np.allclose(a, b, atol=1e-6)


def test_bad_image_names_manifest_line(tiny_wh, tmp_path, model, caplog):
    shutil.copytree(tiny_wh / "sweep_00", tmp_path / "sweep_00")
    shutil.copy(tiny_wh / "camera.json", tmp_path)
    lines = (tiny_wh / "manifest.csv").read_text().splitlines()[:6]
    (tmp_path / "m.csv").write_text("\n".join(lines) + "\n")
    bad = tmp_path / lines[3].split(",")[0]
    bad.write_bytes(b"\xff\xd8 broken")
    m = read_manifest(tmp_path / "m.csv")
    geo = resolve_geometry(m)
    with pytest.raises(PlacerecError, match=r"m.csv line 4 .*not a readable image"):
        embed_manifest(model, m, geo, EmbedOptions(workers=0))
    with caplog.at_level("WARNING"):
        emb, ok = embed_manifest(model, m, geo, EmbedOptions(workers=0, skip_bad=True))
    assert ok.tolist() == [True, True, False, True, True]
    assert (emb[2] == 0).all()
    assert any("skipped 1 image(s) of 5 that could not be used" in r.getMessage() for r in caplog.records)


def test_bf16_close_to_fp32(tiny_wh, model):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(4))
    geo = resolve_geometry(m)
    a, _ = embed_manifest(model, m, geo, EmbedOptions(workers=0))
    b, _ = embed_manifest(model, m, geo, EmbedOptions(workers=0, bf16=True))
    assert (np.sum(a * b, axis=1) > 0.98).all()
