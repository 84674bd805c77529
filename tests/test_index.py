import numpy as np
import pytest

from placerec.core.errors import PlacerecError
from placerec.index.store import PlaceIndex, search_exact


def _data(n=50, d=16, seed=0):
    rng = np.random.default_rng(seed)
    emb = rng.normal(size=(n, d)).astype(np.float32)
    rows = [{"path": f"/r/{i}.jpg", "x": f"{i * 0.1:.1f}", "y": "0", "cell": str(i // 5)} for i in range(n)]
    return emb, rows


def test_flat_search_equals_numpy_brute_force():
    emb, rows = _data()
    idx = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"])
    q = np.random.default_rng(1).normal(size=(7, 16)).astype(np.float32)
    d, i = idx.search(q, 10)
    d_ref, i_ref = search_exact(emb, q, 10)
    assert np.array_equal(i, i_ref)
    assert np.allclose(d, d_ref, rtol=1e-4, atol=1e-4)


def test_padding_with_minus_one_when_k_exceeds_count():
    emb, rows = _data(n=3)
    idx = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"])
    d, i = idx.search(emb[:1], 5)
    assert i[0, 0] == 0 and set(i[0, :3].tolist()) == {0, 1, 2}
    assert i[0, 3:].tolist() == [-1, -1]
    assert np.isinf(d[0, 3:]).all()
    _, ir = search_exact(emb, emb[:1], 5)
    assert ir[0, 3:].tolist() == [-1, -1]
    half = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"], "SQbf16")  # the bf16 pass pads alike
    half._half_path = "bf16-pass"
    dh, ih = half.search(emb[:2], 5)
    assert ih[:, 3:].tolist() == [[-1, -1]] * 2 and np.isinf(dh[:, 3:]).all() and set(ih[0, :3].tolist()) == {0, 1, 2}


def test_save_load_roundtrip_and_add(tmp_path):
    emb, rows = _data()
    idx = PlaceIndex.build(emb[:30], rows[:30], ["path", "x", "y", "cell"], meta={"model": {"digest": "abc"}})
    idx.save(tmp_path / "ix")
    back = PlaceIndex.load(tmp_path / "ix", expect_digest="abc")
    assert back.references == idx.references and back.dim == 16 and len(back) == 30
    q = emb[30:35]
    assert np.array_equal(idx.search(q, 4)[1], back.search(q, 4)[1])
    back.add(emb[30:], [{**r, "extra": "1"} for r in rows[30:]], ["path", "x", "y", "cell", "extra"])
    back.save(tmp_path / "ix")
    again = PlaceIndex.load(tmp_path / "ix")
    assert len(again) == 50 and "extra" in again.columns
    d, i = again.search(emb[40:41], 1)
    assert i[0, 0] == 40


def test_any_factory_string_and_its_recall(tmp_path):
    emb, rows = _data(n=400, d=8)
    flat = PlaceIndex.build(emb, rows, ["path"], "Flat")
    hnsw = PlaceIndex.build(emb, rows, ["path"], "HNSW16")
    q = emb[:50] + 0.01
    assert (flat.search(q, 1)[1] == hnsw.search(q, 1)[1]).mean() > 0.95
    with pytest.raises(PlacerecError, match="bad Faiss factory"):
        PlaceIndex.build(emb, rows, ["path"], "NotAnIndex")
    with pytest.raises(PlacerecError, match="needs at least"):
        PlaceIndex.build(emb[:10], rows[:10], ["path"], "IVF64,Flat")


def test_load_refuses_damaged_or_foreign_indexes(tmp_path):
    emb, rows = _data()
    PlaceIndex.build(emb, rows, ["path"], meta={"model": {"digest": "abc"}}).save(tmp_path / "ix")
    with pytest.raises(PlacerecError, match="built by embedder abc.*not by this one"):
        PlaceIndex.load(tmp_path / "ix", expect_digest="zzz")
    f = tmp_path / "ix" / "index.faiss"
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(PlacerecError, match="index.faiss: unreadable .*rebuild"):
        PlaceIndex.load(tmp_path / "ix")
    with pytest.raises(PlacerecError, match="not found"):
        PlaceIndex.load(tmp_path / "nothing")
    (tmp_path / "half").mkdir()
    with pytest.raises(PlacerecError, match="missing index.faiss"):
        PlaceIndex.load(tmp_path / "half")


def test_failed_save_keeps_the_old_index(tmp_path, monkeypatch):
    emb, rows = _data()
    PlaceIndex.build(emb, rows, ["path"]).save(tmp_path / "ix")
    before = (tmp_path / "ix" / "references.csv").read_bytes()
    idx = PlaceIndex.build(emb[:5], rows[:5], ["path"])
    import placerec.index.store as store

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(store.faiss, "write_index", boom)
    with pytest.raises(OSError):
        idx.save(tmp_path / "ix")
    assert (tmp_path / "ix" / "references.csv").read_bytes() == before
    assert len(PlaceIndex.load(tmp_path / "ix")) == 50
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ix.lock", "ix"]  # the writers' lock; no temp dirs left


def test_small_batch_blas_path_equals_faiss_path():
    emb, rows = _data(n=500, d=32)
    idx = PlaceIndex.build(emb, rows, ["path"])
    q = np.random.default_rng(3).normal(size=(40, 32)).astype(np.float32)
    d_big, i_big = idx.search(q, 7)  # Faiss path (more than SMALL_BATCH queries)
    for j in range(0, 40, 4):
        d_small, i_small = idx.search(q[j:j + 4], 7)  # BLAS path
        assert np.array_equal(i_small, i_big[j:j + 4])
        assert np.allclose(d_small, d_big[j:j + 4], rtol=1e-4, atol=1e-4)
    _, i_ref = search_exact(emb, q, 7)
    assert np.array_equal(i_big, i_ref)
    idx.add(emb[:3] + 0.001, rows[:3], ["path"])  # the view follows additions
    _, i = idx.search(emb[:1] + 0.001, 1)
    assert i[0, 0] == 500


def test_auto_factory_by_map_size():
    from placerec.index.store import choose_factory

    assert choose_factory(5_000) == "Flat"
    assert choose_factory(250_000) == "HNSW32"
    emb, rows = _data(n=20)
    idx = PlaceIndex.build(emb, rows, ["path"], "auto")
    assert idx.meta["factory"] == "Flat"


def _clustered(n=4000, d=32, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(200, d)).astype(np.float32)  # places whose neighbours straddle IVF lists
    emb = centres[rng.integers(0, 200, n)] + 0.8 * rng.normal(size=(n, d)).astype(np.float32)
    return emb.astype(np.float32), [{"path": f"/r/{i}.jpg"} for i in range(n)]


@pytest.mark.parametrize("factory, param", [("IVF64,Flat", "nprobe"), ("HNSW16", "efSearch")])
def test_approximate_indexes_are_tuned_to_the_recall_target_and_keep_it(tmp_path, factory, param):
    from placerec.index.store import TARGET_RECALL, recall_against_exact

    emb, rows = _clustered()
    idx = PlaceIndex.build(emb, rows, ["path"], factory)
    search = idx.meta["search"]
    assert search["search_params"].startswith(f"{param}=")
    assert search["recall_at_10_vs_flat"] >= TARGET_RECALL
    if param == "nprobe":  # Faiss's default nprobe=1 is far below the target on this data
        assert search["tried"]["nprobe=1"] < TARGET_RECALL
    idx.save(tmp_path / "ix")
    back = PlaceIndex.load(tmp_path / "ix")  # the tuned value is applied again on load
    r, _, _ = recall_against_exact(back.index, emb)
    assert abs(r - search["recall_at_10_vs_flat"]) < 1e-9


def test_search_params_by_hand_and_bad_ones(tmp_path):
    from placerec.index.store import set_search_params

    emb, rows = _clustered(n=2000)
    idx = PlaceIndex.build(emb, rows, ["path"], "IVF32,Flat", search_params="nprobe=32")
    assert idx.meta["search"]["search_params"] == "nprobe=32"
    assert idx.meta["search"]["recall_at_10_vs_flat"] > 0.999  # every list probed: exact
    with pytest.raises(PlacerecError, match="efSearch"):
        set_search_params(idx.index, "efSearch=64")
    flat = PlaceIndex.build(emb[:50], rows[:50], ["path"], "Flat")
    with pytest.raises(PlacerecError, match="exact"):
        set_search_params(flat.index, "nprobe=4")


def test_the_blas_fast_path_runs_on_a_fresh_factory_flat_index(monkeypatch):
    emb, rows = _data()
    idx = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"], "Flat")
    calls = []
    real = idx._search_flat
    monkeypatch.setattr(idx, "_search_flat", lambda q, k: calls.append(1) or real(q, k))
    q = np.random.default_rng(2).normal(size=(3, 16)).astype(np.float32)
    d, i = idx.search(q, 6)
    assert calls == [1]
    d_ref, i_ref = search_exact(emb, q, 6)
    assert np.array_equal(i, i_ref) and np.allclose(d, d_ref, rtol=1e-4, atol=1e-4)


def test_small_flat_searches_run_on_one_blas_thread_large_ones_on_all(monkeypatch):
    """One BLAS thread for short passes (spinning threads slowed the next embedding 2x); all
    threads for long ones; results the same either way (brute force)."""
    import contextlib

    import placerec.index.store as store_mod

    rng = np.random.default_rng(0)
    vecs = rng.normal(size=(300, 16)).astype(np.float32)
    refs = [{"path": f"{i}.jpg"} for i in range(300)]
    ix = store_mod.PlaceIndex.build(vecs, refs, ["path"], "Flat", {})
    used = []

    def spy():
        used.append(1)
        return contextlib.nullcontext()

    monkeypatch.setattr(store_mod, "one_blas_thread", spy)
    q = rng.normal(size=(2, 16)).astype(np.float32)
    d1, i1 = ix.search(q, 5)
    assert used == [1]
    monkeypatch.setattr(store_mod, "SINGLE_THREAD_FLOATS", 100)
    d2, i2 = ix.search(q, 5)
    assert used == [1] and np.array_equal(i1, i2)
    brute = np.argsort(((q[:, None] - vecs[None]) ** 2).sum(-1), axis=1)[:, :5]
    assert np.array_equal(i1, brute)


def _bf16(x):
    """Round-to-nearest-even float32 -> bf16 -> float32, in numpy (the reference for Faiss's SQbf16)."""
    u = x.astype(np.float32).view(np.uint32).astype(np.uint64)
    u = (u + 0x7FFF + ((u >> 16) & 1)) >> 16 << 16
    return u.astype(np.uint32).view(np.float32)


@pytest.mark.parametrize("path", ["bf16-pass", "faiss"])
def test_bf16_store_search_equals_brute_force_over_bf16_vectors(tmp_path, path):
    emb, rows = _data(n=3000, d=64)
    idx = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"], "SQbf16")
    idx._half_path = path  # both small-batch paths answer the same
    q = np.random.default_rng(1).normal(size=(6, 64)).astype(np.float32)
    ref_d, ref_i = search_exact(_bf16(emb), q, 10)
    got = [idx.search(q[qi:qi + 1], 10) for qi in range(len(q))]
    # either path: exact over the bf16 vectors, the query kept in float32 (#31: the path a timing picked
    # changed the answer on near-ties)
    for qi, (d, i) in enumerate(got):
        assert np.array_equal(i[0], ref_i[qi])
        assert np.allclose(d[0], ref_d[qi], rtol=1e-5, atol=1e-5)
    if path == "bf16-pass":
        assert idx.index.codes.size() == 0 and idx._half is not None  # one copy of the codes, not two
    big = np.repeat(q, 20, axis=0)  # a batch, in chunks: the same answers as one by one
    bd, bi = idx.search(big, 10)
    assert np.array_equal(bi[::20], ref_i) and np.allclose(bd[::20], ref_d, rtol=1e-5, atol=1e-5)
    idx.save(tmp_path / "ix")  # the codes go back into Faiss for writing
    back = PlaceIndex.load(tmp_path / "ix")
    back._half_path = "bf16-pass"
    assert np.array_equal(back.search(q[:1], 10)[1][0], ref_i[0])
    idx.add(q[:2], [{"path": "/new/a.jpg"}, {"path": "/new/b.jpg"}], ["path"])
    d, i = idx.search(q[:1], 3)
    assert i[0, 0] == 3000 and d[0, 0] < 1e-3 * float((q[0] ** 2).sum())


def test_bf16_store_recall_against_float32_is_recorded():
    emb, rows = _data(n=2000, d=128)
    idx = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"], "SQbf16")
    r = idx.meta["search"]["recall_at_10_vs_flat"]
    assert 0.97 <= r < 1.0 or r == 1.0
    _, gt = search_exact(emb, emb[:50] + 0.01, 5)
    got = np.vstack([idx.search(emb[i:i + 1] + 0.01, 5)[1] for i in range(50)])
    assert np.mean([len(set(a) & set(b)) / 5 for a, b in zip(gt, got)]) >= 0.97


def test_tuning_recall_masks_the_query_itself_and_matches_held_out_queries():
    """A stored vector used as a tuning query finds itself, which no real query does: counting that
    made the tuned recall optimistic. With the self-match masked the estimate is close to the recall
    of truly held-out queries of the same distribution; unmasked it is well above. Fails if the mask
    is dropped (or applied to one side only)."""
    import faiss

    from placerec.index.store import recall_against_exact

    emb, _ = _clustered(n=3000)
    held, stored = emb[:300], emb[300:]
    index = faiss.index_factory(stored.shape[1], "IVF64,Flat")
    index.train(stored)
    index.add(stored)
    faiss.ParameterSpace().set_index_parameters(index, "nprobe=2")
    masked, _, ref = recall_against_exact(index, stored)
    exact = faiss.IndexFlatL2(stored.shape[1])
    exact.add(stored)
    q = stored[ref[:, 0]]
    _, truth = exact.search(q, 10)
    _, got = index.search(q, 10)
    unmasked = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got.tolist(), truth.tolist())])
    _, truth_h = exact.search(held, 10)
    _, got_h = index.search(held, 10)
    held_out = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got_h.tolist(), truth_h.tolist())])
    assert unmasked > masked + 0.02
    assert abs(masked - held_out) < abs(unmasked - held_out)
    assert (ref[:, 1:] != ref[:, :1]).all()  # the query's own id is never among its neighbours


def test_a_flat_query_gets_the_same_answer_in_any_batch():
    """#31: batches of up to 8 and larger ones searched on different code and could disagree on
    near-ties; one path now, ties broken by id."""
    emb, rows = _data(n=500, d=32)
    emb[1] = emb[0]  # an exact tie
    idx = PlaceIndex.build(emb, rows, ["path", "x", "y", "cell"], "Flat")
    q = np.vstack([emb[0], np.random.default_rng(2).normal(size=(40, 32))]).astype(np.float32)
    one = [idx.search(q[i:i + 1], 5) for i in range(len(q))]
    for batch in (8, 9, 41):
        d, i = idx.search(q[:batch], 5)
        for r in range(batch):
            assert np.array_equal(i[r], one[r][1][0]) and np.array_equal(d[r], one[r][0][0]), (batch, r)
    assert list(one[0][1][0][:2]) == [0, 1]  # the tie: lower id first


def test_a_thinly_trained_ivf_is_said_in_placerecs_words_not_faiss_raw_print(capfd, caplog):
    """Faiss's k-means prints 'WARNING clustering N points to K centroids' on the process's stderr (a new user
    saw it raw, with -q too); placerec says it once in its own log instead, and stderr works after. Plausible
    bugs: the descriptor not restored (everything after lost), the print left through."""
    import logging
    import os

    x = np.random.default_rng(0).normal(size=(200, 16)).astype(np.float32)
    refs = [{"path": f"{i}.jpg"} for i in range(len(x))]
    with caplog.at_level(logging.INFO, logger="placerec"):
        PlaceIndex.build(x, refs, ["path"], "IVF16,Flat")
    os.write(2, b"after the build\n")
    err = capfd.readouterr().err
    assert "WARNING clustering" not in err and "after the build" in err, err
    assert "16 lists trained on 200 references (Faiss asks for 39 a list)" in caplog.text
