"""--engine ray on a simulated two-machine cluster (ray.cluster_utils.Cluster, two 1-CPU nodes, started once
for the module): Ray embeddings equal local ones, the sharded index equals one index of the same vectors,
its shards served by actors answer what the merged index answers, and a killed job resumes from its shards."""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import ray
from cli_run import HANG_S, CliRunner, main_rc

from placerec.cli.main import app
from placerec.core.engine import Engine
from placerec.core.errors import OptionError, PlacerecError
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest
from placerec.index.store import PlaceIndex, check_out_dir
from placerec.inference.build import build_index
from placerec.inference.embed import embed
from placerec.inference.features import FeatureStore
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import load_model

pytestmark = pytest.mark.ray
runner = CliRunner()
STORE = 80 * 1024 * 1024  # object store per node: Ray's minimum is about 75 MB


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    quiet = {"include_log_monitor": False}  # nothing reads the workers' logs (log_to_driver=False): one process less
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": STORE,
                                                      "include_dashboard": False, "no_monitor": True, **quiet})
    c.add_node(num_cpus=1, object_store_memory=STORE, **quiet)
    ray.init(address=c.address, log_to_driver=False, logging_level=logging.ERROR)
    yield c
    ray.shutdown()
    c.shutdown()


@pytest.fixture(scope="module")
def model():  # Lite0: a third of ResNet18's weights to ship to every actor through the 80 MB object stores
    return load_model("efficientnet_lite0", weights="random", input_size=64)


def _opts(**kw) -> EmbedOptions:
    return EmbedOptions(backend="torch", batch_size=8, workers=0, **kw)


RAY = Engine("ray", workers=2)


def test_more_gpus_per_actor_than_the_cluster_has_are_refused_at_once(cluster, model, tiny_wh):
    # bug: the actors would wait for the GPUs forever
    m = read_manifest(tiny_wh / "manifest.csv")
    with pytest.raises(PlacerecError, match="has 0 GPU"):
        embed(model, m.files[:2], resolve_geometry(m), _opts(engine=Engine("ray", workers=1, gpus_per_worker=1)))


@pytest.fixture(scope="module")
def resumed_store(cluster, model, tiny_wh, tmp_path_factory):
    """A features store of the fixture's manifest written by an ``embed --engine ray`` job that was killed
    (SIGKILL: nothing cleans up) after its second shard, then resumed: ``(store, killed run, resume result)``.
    The sharded build below indexes it (one Ray embedding job fewer than embedding again)."""
    out = tmp_path_factory.mktemp("ray_store") / "features"
    script = textwrap.dedent(f"""
        import os, signal, sys
        import placerec.inference.embed as e
        e.FLUSH_EVERY = 16
        flush = e._StoreWriter.flush
        def dying_flush(self):
            flush(self)
            if self.appended >= 32:
                os.kill(os.getpid(), signal.SIGKILL)
        e._StoreWriter.flush = dying_flush
        from placerec.cli.main import main
        sys.argv = ["placerec", "embed", {str(tiny_wh / "manifest.csv")!r}, "--out", {str(out)!r}, "--model",
                    "efficientnet_lite0", "--weights", "random", "--size", "64", "--engine", "ray", "--ray-address",
                    {cluster.address!r}, "--workers", "1", "--batch", "8", "--backend", "torch", "-q"]
        # one actor: the kill, not the pool, is tested
        main()
    """)
    killed = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=HANG_S,
                            env={**os.environ, "RAY_ADDRESS": ""})
    after_kill = len(FeatureStore.open(out)) if (out / "features.json").is_file() else None
    m = read_manifest(tiny_wh / "manifest.csv")
    bad = out.parent / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    res = embed(model, [*m.files, bad], resolve_geometry(m), _opts(engine=RAY, features=out, skip_bad=True))
    return out, killed, after_kill, res


def test_a_killed_embed_job_resumes_from_its_shards_and_equals_local_embeddings(resumed_store, model, tiny_wh):
    # bugs: vectors embedded again after a restart, or lost (every image must be in the store once); rows put
    # back in the wrong order (batches finish out of order); the actors' preprocessing differing from the local
    # one; a bad image dropped silently
    out, killed, after_kill, res = resumed_store
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert after_kill == 32
    m = read_manifest(tiny_wh / "manifest.csv")
    n = len(m)
    assert (res.reused, res.embedded) == (32, n - 32)
    assert res.ok.tolist() == [True] * n + [False]
    store = FeatureStore.open(out)
    assert len(store) == n and sum(s["count"] for s in store.header["shards"]) == n  # nothing twice
    local = embed(model, m.files, resolve_geometry(m), _opts())
    assert np.abs(res.vectors[:-1] - local.vectors).max() <= 1e-6


def test_sharded_build_equals_one_index_and_its_shards_serve_the_same(cluster, tiny_wh, resumed_store,
                                                                     tmp_path):
    # bugs: global ids lost in the merge, a shard left out, the shards' search parameters not the index's,
    # index add not extending the shards, the actors' top-k merged in the wrong order
    man = tiny_wh / "manifest.csv"
    kw = dict(model="efficientnet_lite0", weights="random", input_size=64, factory="IVF4,Flat", split="train")
    one = build_index(man, tmp_path / "one", options=_opts(), **kw)
    # the references' vectors from the Ray job's store (resumed after a kill); the shards filled by Ray tasks
    ix = build_index(man, tmp_path / "ix", options=_opts(engine=RAY, features=resumed_store[0]), **kw)
    eng = ix.meta["engine"]
    assert eng["name"] == "ray" and [s["count"] for s in eng["shards"]] == [len(ix) // 2, len(ix) - len(ix) // 2]
    assert sorted(p.name for p in (tmp_path / "ix" / "shards").iterdir()) == ["000.faiss", "001.faiss"]
    q = np.random.default_rng(0).normal(size=(30, ix.dim)).astype(np.float32)
    d1, i1 = one.search(q, 10)
    d2, i2 = PlaceIndex.load(tmp_path / "ix").search(q, 10)  # the merged index, opened as any other
    assert (i1 == i2).all() and np.allclose(d1, d2)

    r = runner.invoke(app, ["index", "add", str(tmp_path / "ix"), str(man), "--split", "test", "-q"])
    assert r.exit_code == 0, r.output
    merged = PlaceIndex.load(tmp_path / "ix")
    assert [s["first_id"] for s in merged.meta["engine"]["shards"]] == [0, len(ix) // 2, len(ix)]

    # serve --engine ray: the three shards held by actors (index.faiss unread), their top-k merged; per query
    # the neighbours and distances that one process serving the merged index answers
    queries = [f for f, r in zip(read_manifest(man).files, read_manifest(man).rows) if r["split"] == "test"]
    answers = []
    for extra in ([], ["--engine", "ray"]):
        if extra:  # the merged index.faiss swapped for another index's (fewer references): only the shards'
            shutil.copy(tmp_path / "one" / "index.faiss", tmp_path / "ix" / "index.faiss")  # actors answer right
        answers.append(runner.invoke(app, ["serve", str(tmp_path / "ix"), "-q", "--backend", "torch", "--k", "10",
                                           *extra], input="".join(f"{f}\n" for f in queries)))
    assert all(a.exit_code == 0 for a in answers), [a.output for a in answers]
    here, there = ([json.loads(line) for line in x.output.strip().splitlines()] for x in answers)
    assert len(here) == len(there) == len(queries)
    for a, b in zip(here, there):
        assert [n["id"] for n in a["neighbors"]] == [n["id"] for n in b["neighbors"]]
        assert np.allclose([n["distance"] for n in a["neighbors"]], [n["distance"] for n in b["neighbors"]],
                           atol=1e-4)

    # evaluate --engine ray: the queries embedded at the index's 4 yaw views in an actor (bugs: views turned or
    # preprocessed otherwise there, a query's views split from it): per query the same answer, heading and
    # confidence (one actor: rows finishing out of order are the resumed embedding's test above)
    reports = []
    for extra in ([], ["--engine", "ray", "--workers", "1"]):
        r = runner.invoke(app, ["evaluate", str(tmp_path / "one"), str(man), "--split", "test", "--backend", "torch",
                                "--no-cache", "--latency-samples", "0", "--out", str(tmp_path / f"rep{len(reports)}"),
                                "-q", *extra])
        assert r.exit_code == 0, r.output
        reports.append(json.loads((tmp_path / f"rep{len(reports)}" / "report.json").read_text()))
    assert reports[0]["recall"] == reports[1]["recall"]
    here, there = ([*csv.DictReader((tmp_path / f"rep{i}" / "per_query.csv").open())] for i in (0, 1))
    assert [(r["query"], r["top1"], r["pred_label"], r["est_heading"]) for r in here] == \
        [(r["query"], r["top1"], r["pred_label"], r["est_heading"]) for r in there]
    assert np.allclose([float(r["confidence"]) for r in here], [float(r["confidence"]) for r in there], atol=1e-4)


def test_the_local_engine_imports_no_ray(tiny_wh, tmp_path):
    # bug: a module importing Ray at the top, so that every local run pays for (or needs) the extra
    code = textwrap.dedent(f"""
        import sys
        from placerec.cli.main import main
        sys.argv = ["placerec", "index", "build", {str(tiny_wh / "manifest.csv")!r}, "--out", {str(tmp_path / "ix")!r},
                    "--model", "resnet18", "--size", "64", "--weights", "random", "--backend", "torch", "-q"]
        try:
            main()
        except SystemExit as e:
            assert not e.code, e.code
        assert "ray" not in sys.modules, "ray imported by a local run"
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "ix" / "meta.json").is_file()


def test_a_streamed_build_never_ships_vectors_resumes_per_shard_and_equals_one_process(cluster, tmp_path):
    """Shards filled by the workers from part files they read themselves and merged on disk answer exactly
    what one process adding every vector to the same quantiser answers; a shard damaged after a build is
    filled again and the others kept. Plausible bugs: ids offset per part, a part read whole into the
    driver, a damaged shard kept, the merged lists in another order."""
    import faiss

    from placerec.index import sharded
    from placerec.inference.distributed import stream_shards

    rng = np.random.default_rng(1)
    x = (rng.normal(size=(40, 16))[rng.integers(0, 40, 9000)] + 0.3 * rng.normal(size=(9000, 16))).astype(np.float32)
    parts = []
    for i, (a, b) in enumerate(((0, 2500), (2500, 6000), (6000, 9000))):
        np.save(tmp_path / f"part{i}.npy", x[a:b])
        parts.append((tmp_path / f"part{i}.npy", b - a))
    out = tmp_path / "map"
    eng = Engine("ray", workers=2)
    res = stream_shards("IVF16,PQ4", parts, out, eng)
    assert res["kept"] == 0 and [r["first_id"] for r in res["records"]] == [0, 2500, 6000]
    files = [out / r["file"] for r in res["records"]]
    merged = sharded.merge_on_disk(res["trained"], files, out / "index.faiss")
    one = sharded.from_bytes(res["trained"])
    one.add_with_ids(x, np.arange(len(x), dtype=np.int64))
    q = x[::90] + 0.01
    for index in (merged, faiss.read_index(str(out / "index.faiss")), one):
        faiss.extract_index_ivf(index).nprobe = 4
    d1, i1 = merged.search(q, 10)
    d0, i0 = one.search(q, 10)
    assert (i1 == i0).all() and np.array_equal(d1, d0)
    reread = faiss.read_index(str(out / "index.faiss"))
    faiss.extract_index_ivf(reread).nprobe = 4
    assert (reread.search(q, 10)[1] == i0).all()
    files[1].write_bytes(files[1].read_bytes()[:-8])  # damaged after the build
    again = stream_shards("IVF16,PQ4", parts, out, eng)
    assert again["kept"] == 2 and again["trained"] == res["trained"]
    assert [r["sha256"] for r in again["records"]] == [r["sha256"] for r in res["records"]]


def test_index_build_streams_an_ivf_resumes_and_answers_as_one_process(cluster, tiny_wh, tmp_path, capfd, caplog):
    """``index build --engine ray`` with an IVF: the actors write the vectors as parts, the shards are filled
    from them and merged into on-disk lists. A build stopped by a bad image keeps its parts and says where; run
    again with --skip-bad (one part's record lost, as a kill leaves it) it embeds only that part, and the
    index answers what a one-process build of the good rows answers, opens after a move and in plain Faiss,
    refuses ``index add`` in one line and is overwritten like any index. Plausible bugs: ids following the
    order batches finished in instead of the parts', a bad image's row shifting the references, lists named
    by the folder they were written in (a moved index breaks), a part without its record kept, Faiss's own
    prints on stdout, index.ivfdata taken for a stranger's file."""
    import faiss

    man = tiny_wh / "manifest.csv"
    kw = dict(model="efficientnet_lite0", weights="random", input_size=64, factory="IVF4,Flat")
    one = build_index(man, tmp_path / "one", options=_opts(), split="train", **kw)
    rows = [r for r in csv.DictReader(man.open()) if r["split"] == "train"]
    for r in rows:
        r["path"] = str(tiny_wh / r["path"])
    (tmp_path / "bad.png").write_bytes(b"not an image")
    rows.insert(20, {**rows[20], "path": str(tmp_path / "bad.png")})
    man2 = tmp_path / "with_bad.csv"
    shutil.copy(tiny_wh / "camera.json", tmp_path / "camera.json")  # its camera, not detected from the images
    with man2.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(PlacerecError, match=r"bad\.png.*kept in .*\.ix\.build"):
        build_index(man2, tmp_path / "ix", options=_opts(engine=RAY), **kw)
    parts = sorted((tmp_path / ".ix.build" / "parts").glob("part-*.json"))
    assert len(parts) > 2
    parts[-1].unlink()  # its vectors without their record: embedded again
    kept = sum(sum(json.loads(p.read_text())["good"]) for p in parts[:-1])  # row 20, the bad one, is in the first
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="placerec"):
        ix = build_index(man2, tmp_path / "ix", options=_opts(engine=RAY, skip_bad=True), **kw)
    assert f"{kept} image(s) kept from {len(parts) - 1} part(s)" in caplog.text, caplog.text
    assert "(1 unreadable)" in caplog.text
    assert ix.meta["inverted_lists"] == "index.ivfdata" and (tmp_path / "ix" / "index.ivfdata").is_file()
    assert sorted(p.name for p in (tmp_path / "ix" / "shards").iterdir()) == ["000.faiss", "001.faiss"]
    assert not (tmp_path / ".ix.build").exists()  # its parts went into the index
    assert [r["path"] for r in ix.references] == [r["path"] for r in one.references]
    plain = faiss.read_index(str(tmp_path / "ix" / "index.faiss"))  # plain Faiss finds its lists where they are
    assert plain.ntotal == len(one)
    shutil.move(tmp_path / "ix", tmp_path / "moved")
    q = np.random.default_rng(0).normal(size=(30, one.dim)).astype(np.float32)
    d1, i1 = one.search(q, 10)
    capfd.readouterr()
    moved = PlaceIndex.load(tmp_path / "moved")
    assert capfd.readouterr().out == ""  # file descriptor 1, where Faiss's C++ prints (query --json's stdout)
    d2, i2 = moved.search(q, 10)
    assert (i1 == i2).all() and np.allclose(d1, d2, atol=1e-4)
    lists = faiss.downcast_InvertedLists(faiss.extract_index_ivf(moved.index).invlists)
    assert lists.read_only  # opened "r+" (Faiss's default) a read-only mount refuses the index
    capfd.readouterr()
    assert main_rc("index", "add", tmp_path / "moved", man, "--split", "test", "-q") != 0
    err = capfd.readouterr().err
    assert "rebuild" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    check_out_dir(tmp_path / "moved", overwrite=True)  # index.ivfdata is the index's own: --overwrite replaces it
    with pytest.raises(OptionError, match="needs at least"):  # before any embedding: nothing written
        build_index(man, tmp_path / "big", options=_opts(engine=RAY), **{**kw, "factory": "IVF100000,Flat"})
    assert not (tmp_path / ".big.build").exists()

