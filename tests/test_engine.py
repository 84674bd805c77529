"""The engine-independent half of --engine ray: sharding and merging a Faiss index
(placerec.index.sharded), merging shards' top-k, and the refusals a user meets before any Ray work
(Ray missing, an address nothing answers at, a factory that cannot be merged)."""

from __future__ import annotations

import socket
import sys
import threading

import faiss
import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.engine import Engine, ray_session
from placerec.core.errors import OptionError, PlacerecError
from placerec.index import sharded

runner = CliRunner()


def _vectors(n: int = 3000, d: int = 32) -> np.ndarray:
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, d))
    return (centres[rng.integers(0, 40, n)] + 0.3 * rng.normal(size=(n, d))).astype(np.float32)


@pytest.mark.parametrize("factory", ["IVF16,Flat", "IVF16_HNSW8,Flat", "Flat"])
def test_shards_merged_equal_one_index_filled_from_the_same_quantiser(factory):
    # bugs: a shard's ids not global, merge_from dropping a list, the shards' count mis-added
    x = _vectors()
    trained = sharded.to_bytes(sharded.train(factory, x))
    one = sharded.from_bytes(trained)
    one.add(x)
    bounds = [0, 1000, 1700, 3000]
    parts = [(a, sharded.fill(trained, x[a:b], a)) for a, b in zip(bounds[:-1], bounds[1:])]
    merged = sharded.merge(trained, parts[::-1])  # any order: merged by first id
    assert merged.ntotal == len(x)
    for ix in (one, merged):
        if faiss.try_extract_index_ivf(ix) is not None:
            faiss.extract_index_ivf(ix).nprobe = 4
    q = x[::37] + 0.01
    d1, i1 = one.search(q, 10)
    d2, i2 = merged.search(q, 10)
    assert (i1 == i2).all() and np.array_equal(d1, d2)
    assert sharded.quantiser_digest(merged) == sharded.quantiser_digest(one) == sharded.digest(
        sharded.empty_copy(sharded.from_bytes(trained)))

    # the shards searched one by one, their top-k merged: the merged index's answer (serve --engine ray)
    results = []
    for first, data in parts:
        s = sharded.from_bytes(data)
        if faiss.try_extract_index_ivf(s) is not None:
            faiss.extract_index_ivf(s).nprobe = 4
        d, i = s.search(q, 10)
        results.append((d, i if faiss.try_extract_index_ivf(s) is not None else np.where(i >= 0, i + first, -1)))
    d3, i3 = sharded.merge_results(results, 10)
    assert (i3 == i2).all() and np.allclose(d3, d2)


def test_merge_results_pads_as_one_index_does():
    # bug: a shard holding fewer than k vectors leaking its -1 ids (distance 3.4e38) ahead of real neighbours
    a = (np.array([[0.5, np.inf]], np.float32), np.array([[7, -1]]))
    b = (np.array([[0.2, 0.9]], np.float32), np.array([[3, 4]]))
    d, i = sharded.merge_results([a, b], 4)
    assert i.tolist() == [[3, 7, 4, -1]] and d[0, 3] == np.inf


def test_unmergeable_factories_are_refused_and_the_auto_factory_shards():
    # bugs: a bad factory string escaping as a RuntimeError; --factory auto refused under Ray
    with pytest.raises(OptionError, match="cannot be sharded"):
        sharded.kind("HNSW32")
    with pytest.raises(OptionError, match="bad Faiss factory string"):  # not a Faiss traceback
        sharded.kind("IVFxx,Flat")
    assert sharded.kind("IVF64,PQ8") == "ivf" and sharded.kind("Flat") == "flat"
    assert sharded.kind("auto") == "auto"  # --factory auto --engine ray: auto_factory decides by size
    assert sharded.auto_factory(5_000) == "Flat" and sharded.auto_factory(1_000_000).startswith("IVF4096")


def test_without_ray_the_error_names_the_extra_and_nothing_is_written(tiny_wh, tmp_path, monkeypatch):
    # bug: a traceback (ImportError deep in Ray Data), or an empty features folder left behind
    monkeypatch.setitem(sys.modules, "ray", None)
    r = runner.invoke(app, ["embed", str(tiny_wh / "manifest.csv"), "--out", str(tmp_path / "f"), "--model",
                            "resnet18", "--size", "64", "--engine", "ray"])
    assert r.exit_code == 1 and r.output.count("\n") == 1, r.output
    assert '.[ray]' in r.output and not (tmp_path / "f").exists()


def test_a_dead_address_is_refused_at_once_and_options_are_checked():
    # bugs: ray.init retrying a dead address for minutes; --gpus-per-worker silently ignored without Ray
    with pytest.raises(PlacerecError, match="no Ray cluster answers there"):
        with ray_session(Engine("ray", address="127.0.0.1:1")):
            pass
    with pytest.raises(PlacerecError, match="not a Ray address"):
        with ray_session(Engine("ray", address="headnode")):
            pass
    # something listening that is not Ray (ray.init would wait on it for minutes)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)

    def answer() -> None:
        conn, _ = server.accept()
        conn.recv(64)
        conn.sendall(b"HTTP/1.0 400 Bad request\r\n\r\n")
        conn.close()

    threading.Thread(target=answer, daemon=True).start()
    with pytest.raises(PlacerecError, match="not a Ray cluster"):
        with ray_session(Engine("ray", address=f"127.0.0.1:{server.getsockname()[1]}")):
            pass
    server.close()
    with pytest.raises(OptionError, match="needs --engine ray"):
        Engine("local", gpus_per_worker=1)
    with pytest.raises(OptionError, match="--engine must be local or ray"):
        Engine("spark")
