"""The embeddings store (placerec.inference.features): appending, keys, refusals, damage, concurrency, and its
use by placerec embed, index build --features and evaluate --features."""

import json
import multiprocessing as mp
import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_run import CliRunner

import placerec.inference.embed as embed_mod
from placerec.cli.main import app
from placerec.core.errors import PlacerecError
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest
from placerec.data.omni import CameraGeometry
from placerec.inference.embed import embed, timed_input
from placerec.inference.features import HEADER, FeatureStore, StoreSpec, cache_store_dir
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import load_model

runner = CliRunner()


def cli(*args, code=0):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == code, r.output + (repr(r.exception) if r.exception else "")
    return r


@pytest.fixture(scope="module")
def model():
    return load_model("resnet18", input_size=64)


def _shards(folder: Path) -> dict[str, tuple[int, int, bytes]]:
    return {f.name: (f.stat().st_ino, f.stat().st_mtime_ns, f.read_bytes()) for f in (folder / "shards").glob("*.npz")}


@pytest.mark.parametrize("where", ["features", "cache"])
def test_append_keeps_old_shards_and_gives_a_fresh_embeddings_bits(tiny_wh, tmp_path, model, where):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(10))
    geo = resolve_geometry(m)
    opts = (EmbedOptions(backend="torch", batch_size=2, workers=0, features=tmp_path / "F") if where == "features"
            else EmbedOptions(backend="torch", batch_size=2, workers=0, cache_dir=tmp_path / "cache"))
    folder = tmp_path / "F" if where == "features" else cache_store_dir(tmp_path / "cache", StoreSpec.of(model, geo))
    first = embed(model, m.files[:6], geo, opts)
    assert (first.reused, first.embedded, first.appended) == (0, 6, 6)
    before = _shards(folder)
    assert len(before) == 1
    second = embed(model, m.files, geo, opts)
    assert (second.reused, second.embedded, second.appended) == (6, 4, 4)
    after = _shards(folder)
    assert len(after) == 2 and all(after[name] == before[name] for name in before)  # same inode, mtime, bytes
    assert np.array_equal(second.vectors[:6], first.vectors)
    fresh = embed(model, m.files, geo, EmbedOptions(backend="torch", batch_size=2, workers=0)).vectors  # no store
    assert np.array_equal(second.vectors, fresh)
    store = FeatureStore.open(folder)
    assert len(store) == 10 and store.info()["shards"] == 2
    keys, vecs, paths = store.entries()
    assert paths == [str(f.resolve()) for f in m.files] and np.array_equal(vecs, fresh)
    third = embed(model, m.files[::-1], geo, opts)  # nothing new: no shard written, rows in the caller's order
    assert third.appended == 0 and len(_shards(folder)) == 2 and np.array_equal(third.vectors, fresh[::-1])


def test_a_changed_image_is_embedded_again(tiny_wh, tmp_path, model):
    src = sorted((tiny_wh / "sweep_00").glob("*.jpg"))[:4]
    files = []
    for f in src:
        shutil.copy(f, tmp_path / f.name)
        files.append(tmp_path / f.name)
    geo = resolve_geometry(read_manifest(tiny_wh / "manifest.csv").subset(range(4)))
    opts = EmbedOptions(backend="torch", batch_size=1, workers=0, features=tmp_path / "F")
    a = embed(model, files, geo, opts)
    other = sorted((tiny_wh / "sweep_01").glob("*.jpg"))[0]
    shutil.copy(other, files[1])  # same path, another picture (new content, size and mtime)
    b = embed(model, files, geo, opts)
    assert (b.reused, b.embedded) == (3, 1)
    fresh = embed(model, [other], geo, EmbedOptions(backend="torch", batch_size=1, workers=0)).vectors
    assert np.array_equal(b.vectors[1], fresh[0]) and not np.allclose(b.vectors[1], a.vectors[1])
    assert np.array_equal(np.delete(b.vectors, 1, 0), np.delete(a.vectors, 1, 0))
    assert len(FeatureStore.open(tmp_path / "F")) == 5  # the old picture's vector stays, under its own key
    shutil.copy(src[3], files[2])  # a picture the store holds already (under another path): reused
    c = embed(model, files, geo, opts)
    assert (c.reused, c.embedded) == (4, 0) and np.array_equal(c.vectors[2], a.vectors[3])


def test_a_store_of_another_embedder_is_refused_in_one_line(tiny_wh, tmp_path, model):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(3))
    geo = resolve_geometry(m)
    embed(model, m.files, geo, EmbedOptions(backend="torch", workers=0, features=tmp_path / "F"))
    other = load_model("resnet18", input_size=64, seed=1)
    assert other.digest != model.digest
    with pytest.raises(PlacerecError) as e:
        embed(other, m.files, geo, EmbedOptions(backend="torch", workers=0, features=tmp_path / "F"))
    msg = str(e.value)
    assert "\n" not in msg and model.digest[:12] in msg and other.digest[:12] in msg
    moved = CameraGeometry(cx=geo.cx + 1, cy=geo.cy, r_outer=geo.r_outer, width=geo.width, height=geo.height)
    with pytest.raises(PlacerecError, match="camera geometry"):
        embed(model, m.files, moved, EmbedOptions(backend="torch", workers=0, features=tmp_path / "F"))
    with pytest.raises(PlacerecError, match="--fp32"):
        embed(model, m.files, geo, EmbedOptions(backend="torch", workers=0, bf16=True, features=tmp_path / "F"))
    assert len(FeatureStore.open(tmp_path / "F")) == 3  # nothing was appended by the refused runs
    r = cli("index", "build", tiny_wh / "manifest.csv", "--out", tmp_path / "idx", "--model", "efficientnet_lite0",
            "--size", "64", "--weights", "random", "--features", tmp_path / "F", "--workers", "0", "--quiet", code=1)
    assert r.output.strip().count("\n") == 0 and "digest" in r.output and model.digest[:12] in r.output
    assert not (tmp_path / "idx").exists()


def test_damaged_or_foreign_stores_give_one_line(tiny_wh, tmp_path, model, caplog):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(4))
    geo = resolve_geometry(m)
    opts = EmbedOptions(backend="torch", workers=0, features=tmp_path / "F")
    good = embed(model, m.files, geo, opts).vectors
    shard = next((tmp_path / "F" / "shards").glob("*.npz"))
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])  # truncated
    with pytest.raises(PlacerecError) as e:
        FeatureStore.open(tmp_path / "F")
    assert "\n" not in str(e.value) and shard.name in str(e.value) and "delete it" in str(e.value)
    with pytest.raises(PlacerecError, match=shard.name):
        embed(model, m.files, geo, opts)
    for args in (["embed", "info", tmp_path / "F"],
                 ["embed", m.source, "--out", tmp_path / "F", "--model", "resnet18", "--size", "64", "--workers", "0",
                  "--backend", "torch"]):  # no backend measurement: its INFO line would depend on the test order
        r = cli(*args, code=1)
        assert r.output.strip().count("\n") == 0 and shard.name in r.output and "Traceback" not in r.output
    (tmp_path / "G").mkdir()
    (tmp_path / "G" / HEADER).write_text('{"format": "something else"}')
    r = cli("embed", "info", tmp_path / "G", code=1)
    assert "not a placerec features header" in r.output and r.output.strip().count("\n") == 0
    (tmp_path / "G" / HEADER).write_text('{"format": "placerec.features", "vers')
    assert "unreadable" in cli("embed", "info", tmp_path / "G", code=1).output
    r = cli("embed", "info", tiny_wh / "manifest.csv", code=1)
    assert "not a placerec features folder" in r.output
    # in the hidden cache, damage is only a lost speed-up: warned about, rebuilt, same vectors
    cache = EmbedOptions(backend="torch", workers=0, cache_dir=tmp_path / "cache")
    embed(model, m.files, geo, cache)
    folder = cache_store_dir(tmp_path / "cache", StoreSpec.of(model, geo))
    for f in (folder / "shards").glob("*.npz"):
        f.write_bytes(b"PK\x03\x04 not really")
    with caplog.at_level("WARNING"):
        res = embed(model, m.files, geo, cache)
        again, ok = res.vectors, res.ok
    assert ok.all() and np.allclose(again, good, atol=1e-6) and len(FeatureStore.open(folder)) == 4
    assert any("unusable" in r.getMessage() for r in caplog.records)


def test_a_run_stopped_by_a_bad_image_keeps_what_it_embedded(tiny_wh, tmp_path, model):
    src = sorted((tiny_wh / "sweep_00").glob("*.jpg"))[:6]
    files = [tmp_path / f.name for f in src]
    for a, b in zip(src, files):
        shutil.copy(a, b)
    files[4].write_bytes(b"\xff\xd8 broken")
    geo = resolve_geometry(read_manifest(tiny_wh / "manifest.csv").subset(range(4)))
    opts = EmbedOptions(backend="torch", batch_size=2, workers=0, features=tmp_path / "F")
    with pytest.raises(PlacerecError, match="not a readable image"):
        embed(model, files, geo, opts)
    assert len(FeatureStore.open(tmp_path / "F")) == 4  # the two batches before the bad one
    shutil.copy(src[4], files[4])
    r = embed(model, files, geo, opts)
    assert (r.reused, r.embedded) == (4, 2)


def _append_worker(folder: str, files: list[str], start, seed: int) -> None:
    from placerec.data.omni import CameraGeometry
    from placerec.inference.embed import embed
    from placerec.inference.options import EmbedOptions
    from placerec.models.embedder import load_model

    model = load_model("resnet18", input_size=32)
    geo = CameraGeometry(cx=15.5, cy=15.5, r_outer=15.0, width=32, height=32)
    opts = EmbedOptions(backend="torch", workers=0, features=Path(folder))
    start.wait()
    for f in files:  # one append per image: as many chances to race as possible
        embed(model, [Path(f)], geo, opts)


def test_two_processes_appending_at_once_lose_nothing(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    files = []
    for i in range(40):
        f = tmp_path / f"im{i:02d}.png"
        cv2.imwrite(str(f), rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))
        files.append(str(f))
    ctx = mp.get_context("spawn")
    start = ctx.Event()
    procs = [ctx.Process(target=_append_worker, args=(str(tmp_path / "F"), files[p::2], start, p)) for p in range(2)]
    for p in procs:
        p.start()
    start.set()
    for p in procs:
        p.join(240)
        assert p.exitcode == 0
    store = FeatureStore.open(tmp_path / "F")
    from placerec.inference.features import file_key

    assert sorted(store.entries()[0]) == sorted(file_key(Path(f)) for f in files)
    assert store.info()["shards"] == 40 and store.info()["rows"] == 40


def test_timed_input_is_the_batch_preprocessing(tiny_wh, model):
    m = read_manifest(tiny_wh / "manifest.csv").subset(range(2))
    geo = resolve_geometry(m)
    cfg = model.config
    x, t_load, t_pre = timed_input(m.files[1], geo, cfg)
    ds = embed_mod.ImageDataset(m.files, geo, cfg)
    assert np.array_equal(x.numpy()[0], ds[1][1]) and t_load > 0 and t_pre > 0


def _vectors(index_dir: Path) -> np.ndarray:
    from placerec.index.store import PlaceIndex

    idx = PlaceIndex.load(index_dir)
    return idx.index.reconstruct_n(0, len(idx))


def test_embed_command_then_index_build_and_evaluate_with_features(tiny_wh, tmp_path, monkeypatch):
    lines = (tiny_wh / "manifest.csv").read_text().splitlines()
    part = tmp_path / "part.csv"  # the first 8 rows, absolute paths, the same camera.json
    part.write_text("\n".join([lines[0]] + [str(tiny_wh / ln) for ln in lines[1:9]]) + "\n")
    shutil.copy(tiny_wh / "camera.json", tmp_path)
    common = ["--model", "resnet18", "--size", "64", "--workers", "0", "--batch", "1", "--quiet"]
    r = cli("embed", part, "--out", tmp_path / "F", *common)
    dim = load_model("resnet18", input_size=64).embedder.dim  # its default descriptor's
    assert f"8 new, 0 reused; now 8 vectors, dimension {dim}" in r.output
    assert "0 new, 8 reused" in cli("embed", part, "--out", tmp_path / "F", *common).output
    info = json.loads(cli("embed", "info", tmp_path / "F", "--json").output)
    assert info["vectors"] == 8 and info["dim"] == dim and info["model"] == "resnet18" and info["shards"] == 1
    build = ["index", "build", tiny_wh / "manifest.csv", "--split", "train", *common]
    cli(*build, "--out", tmp_path / "plain", "--no-cache")
    cli(*build, "--out", tmp_path / "feat", "--features", tmp_path / "F")
    assert json.loads(cli("embed", "info", tmp_path / "F", "--json").output)["vectors"] == 48  # the rest appended
    calls = []
    real = embed_mod.run_model
    monkeypatch.setattr(embed_mod, "run_model", lambda *a, **k: calls.append(1) or real(*a, **k))
    cli(*build, "--out", tmp_path / "again", "--features", tmp_path / "F")
    assert calls == []  # every vector came from the store
    bare = ["index", "build", tiny_wh / "manifest.csv", "--split", "train", "--workers", "0", "--quiet"]
    cli(*bare, "--out", tmp_path / "nomodel", "--features", tmp_path / "F")  # the model comes from F
    assert calls == [] and np.array_equal(_vectors(tmp_path / "nomodel"), _vectors(tmp_path / "again"))
    plain = _vectors(tmp_path / "plain")
    assert np.array_equal(plain, _vectors(tmp_path / "feat")) and np.array_equal(plain, _vectors(tmp_path / "again"))
    assert (tmp_path / "plain" / "references.csv").read_bytes() == (tmp_path / "feat" / "references.csv").read_bytes()
    monkeypatch.setattr(embed_mod, "run_model", real)
    ev = ["evaluate", tmp_path / "plain", tiny_wh / "manifest.csv", "--split", "test", "--latency-samples", "0",
          "--workers", "0", "--batch", "1", "--quiet", "--rotations", "1"]  # stored vectors are unturned
    cli("embed", tiny_wh / "manifest.csv", "--split", "test", "--model", tmp_path / "plain", "--out", tmp_path / "Q",
        "--workers", "0", "--batch", "1", "--quiet")
    cli(*ev, "--out", tmp_path / "r1", "--no-cache")
    monkeypatch.setattr(embed_mod, "run_model", lambda *a, **k: calls.append(1) or real(*a, **k))
    cli(*ev, "--out", tmp_path / "r2", "--features", tmp_path / "Q")
    assert calls == []
    r1, r2 = (json.loads((tmp_path / r / "report.json").read_text()) for r in ("r1", "r2"))
    assert r1["recall"] == r2["recall"] and r1["error"] == r2["error"]
    cli("evaluate", tmp_path / "plain", tiny_wh / "manifest.csv", "--features", tmp_path / "Z", "--split", "test",
        "--latency-samples", "0", "--workers", "0", "--quiet", "--rotations", "1")
    turned = cli("evaluate", tmp_path / "plain", tiny_wh / "manifest.csv", "--features", tmp_path / "Z", "--split",
                 "test", "--workers", "0", "--quiet", code=2)  # the index's yaw search needs turned queries
    assert "--rotations 1" in turned.output and "\n" not in turned.output.strip()
    assert json.loads(cli("embed", "info", tmp_path / "Z", "--json").output)["vectors"] == 24
