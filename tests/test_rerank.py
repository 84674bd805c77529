"""Re-ranking a shortlist by local matches (issue #41, placerec.inference.rerank): the score, the order, the
local maps an index keeps (through add and damage), and the query's yaw view they are matched with."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from placerec.core.errors import PlacerecError
from placerec.data.omni import load_and_preprocess
from placerec.index.store import LOCAL_FILE, PlaceIndex
from placerec.inference.build import add_to_index, build_index
from placerec.inference.options import EmbedOptions
from placerec.inference.rerank import mutual_scores, reference_maps, reorder

DATA = Path(__file__).parent / "data"
OPTS = EmbedOptions(workers=0, cache_dir=None)


def unit(v: np.ndarray) -> np.ndarray:
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float16)


def test_mutual_scores_count_only_pairs_that_choose_each_other():
    """Bugs: a one-way nearest neighbour counted (b's match, x, prefers a); the two axes of the similarity
    swapped; the score not translation-free (a shuffled copy of the map must match all of it)."""
    a, b, c = np.eye(4)[0], unit(np.array([0.9, 0.3, 0.0, 0.0])).astype(float), np.eye(4)[2]
    query = unit(np.stack([a, b, c]))
    ref = unit(np.stack([a, np.eye(4)[3] + 0.1 * np.eye(4)[1], c]))  # x = a, y far from all, z = c
    score = mutual_scores(query, ref[None])[0]
    assert score == pytest.approx(2.0, abs=1e-3)  # a-x and c-z; b's nearest is x, whose nearest is a
    rng = np.random.default_rng(0)
    q = unit(rng.normal(size=(16, 32)))
    shuffled, other = q[rng.permutation(16)], unit(rng.normal(size=(16, 32)))
    s = mutual_scores(q, np.stack([other, shuffled]))
    assert s[1] == pytest.approx(16.0, abs=0.05) and s[0] < 8


def test_reorder_moves_only_the_shortlist_and_keeps_ties_and_padding():
    """Bugs: candidates past the shortlist or the padding (-1) moved; ties broken against the first ranking."""
    ids = np.array([5, 3, 9, 7, -1])
    assert reorder(ids, np.array([1.0, 3.0, 1.0]), 3).tolist() == [1, 0, 2, 3, 4]
    assert reorder(ids, np.array([1.0, 3.0]), 2).tolist() == [1, 0, 2, 3, 4]
    assert reorder(np.array([4, -1, -1]), np.array([0.5, -np.inf, -np.inf]), 10).tolist() == [0, 1, 2]


def frames(folder: Path) -> Path:
    """Eight real frames (crops of the shipped photos, four places twice), split a / b, and a manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = ["path,split,section"]
    for i, name in enumerate(["chelsea.jpg", "frame_fau.jpg", "equirect_fau.jpg", "mirror_lab.jpg"]):
        img = cv2.imread(str(DATA / name))
        h, w = img.shape[:2]
        for j, split in enumerate("ab"):
            crop = img[int(h * 0.1 * j): int(h * (0.8 + 0.1 * j)), int(w * 0.1 * j): int(w * (0.8 + 0.1 * j))]
            cv2.imwrite(str(folder / f"p{i}{split}.jpg"), cv2.resize(crop, (96, 72)))
            rows.append(f"p{i}{split}.jpg,{split},p{i}")
    (folder / "m.csv").write_text("\n".join(rows) + "\n")
    return folder / "m.csv"


def test_an_index_keeps_one_local_map_per_reference_through_add_and_damage(tmp_path):
    """Bugs: the maps not in the references' order, not appended by index add (or appended out of order), a
    truncated local.npy read as maps, an index built with --rerank 0 still writing them."""
    man = frames(tmp_path / "f")
    idx = tmp_path / "idx"
    build_index(man, idx, split="a", label="section", input_size=64, options=OPTS)
    index = PlaceIndex.load(idx)
    assert index.meta["rerank"]["stage"] == "mb5" and index.meta["rerank"]["shortlist"] == 10
    assert isinstance(index.local, np.memmap) and index.local.shape == (4, 16, 112)  # 64 px: 4 x 4 positions
    from placerec.models.embedder import load_recorded_model

    model = load_recorded_model(index.meta["model"], str(idx))
    from placerec.data.omni import CameraGeometry

    geo = CameraGeometry.from_dict(index.meta["geometry"])
    files = [Path(r["path"]) for r in index.references]
    np.testing.assert_allclose(index.local, reference_maps(model, files, geo, "mb5", OPTS), atol=2e-3)
    add_to_index(idx, man, options=OPTS, split="b")
    grown = PlaceIndex.load(idx)
    assert len(grown.local) == len(grown) == 8
    new = [Path(r["path"]) for r in grown.references[4:]]
    np.testing.assert_allclose(grown.local[4:], reference_maps(model, new, geo, "mb5", OPTS), atol=2e-3)
    np.testing.assert_array_equal(grown.local[:4], index.local)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".idx.lock", "f", "idx"]  # the joined maps' staging: gone
    data = (idx / LOCAL_FILE).read_bytes()
    (idx / LOCAL_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(PlacerecError, match=LOCAL_FILE):
        PlaceIndex.load(idx)
    build_index(man, tmp_path / "plain", split="a", label="section", input_size=64, options=OPTS, rerank=0)
    assert not (tmp_path / "plain" / LOCAL_FILE).exists() and PlaceIndex.load(tmp_path / "plain").local is None


def test_queries_are_reranked_by_their_matches_in_any_chunking(tmp_path, monkeypatch):
    """The order a query gets is its shortlist sorted by mutual_scores with the references' maps (bugs: maps
    of one query used for another, kept from the embedding pass or decoded again in chunks; the shortlist not
    re-ordered), and --rerank 0 at query time leaves the descriptor's order."""
    from placerec.inference import query as query_mod
    from placerec.inference.query import IndexLocalizer
    from placerec.inference.rerank import local_maps

    man = frames(tmp_path / "f")
    build_index(man, tmp_path / "idx", split="a", label="section", input_size=64, options=OPTS)
    loc = IndexLocalizer(tmp_path / "idx", k=4, options=OPTS)
    plain = IndexLocalizer(tmp_path / "idx", k=4, options=OPTS, rerank=0)
    queries = sorted(str(p) for p in (tmp_path / "f").glob("p*b.jpg"))
    out, ok = plain.outputs_for_files([Path(q) for q in queries])
    first = plain.search(out, 4)
    cfg = loc.model.config
    x = torch.from_numpy(np.stack([load_and_preprocess(q, loc.geometry, cfg.input_size, cfg.mean, cfg.std,
                                                       cfg.photometric) for q in queries]))
    maps = local_maps(loc.model, x, "mb5", loc.options)
    expected = [first.ids[i][np.argsort(-mutual_scores(maps[i], loc.index.local[first.ids[i]]), kind="stable")]
                for i in range(len(queries))]
    assert any((e != f).any() for e, f in zip(expected, first.ids))  # the re-ranking changes something here
    for chunk in (1, 3, 32):
        c = plain.search(out, 4)
        loc.rerank_files(c, queries, chunk=chunk)
        assert [r.tolist() for r in c.ids] == [e.tolist() for e in expected], chunk
    calls: list[int] = []
    real = query_mod.local_maps
    monkeypatch.setattr(query_mod, "local_maps", lambda *a: calls.append(1) or real(*a))
    answered = loc.query(queries)  # the maps kept from the embedding pass: no second pass
    assert [r.ids.tolist() for r in answered] == [e.tolist() for e in expected] and not calls
    batches = IndexLocalizer(tmp_path / "idx", k=4, options=replace(OPTS, batch_size=3))  # kept from 2 batches
    assert [r.ids.tolist() for r in batches.query(queries)] == [e.tolist() for e in expected] and not calls
    monkeypatch.setattr(query_mod, "KEPT_MAPS_BYTES", 0)  # too many to keep: decoded again
    assert [r.ids.tolist() for r in loc.query(queries)] == [e.tolist() for e in expected] and calls
    monkeypatch.undo()
    for r, i in zip(answered, range(len(queries))):  # each candidate's score moved with it (shown by query)
        got = [n["local_matches"] for n in r.neighbors]
        want = np.sort(mutual_scores(maps[i], loc.index.local[first.ids[i]]))[::-1]
        np.testing.assert_allclose(got, want, atol=1e-2)
        totals: dict[str, float] = {}  # the vote: by those scores (bug: by the distances, which no longer rank)
        for n in r.neighbors:
            totals[n["section"]] = totals.get(n["section"], 0.0) + n["local_matches"]
        assert r.answer.label == max(totals, key=totals.get)
    # a re-ranked first that is not the nearest wins the vote by its matches (bug: weighed by the distances)
    from placerec.inference.localizer import Candidates

    c = Candidates(np.array([[1, 0]]), np.array([[0.5, 0.1]]), loc.labels[[1, 0]][None], loc.xy[[1, 0]][None],
                   None, np.array([[50.0, 5.0]]))
    assert loc.answer(c, 0)[0].label == str(loc.labels[1]) != str(loc.labels[0])
    # a single query's path: the descriptor and the maps from one pass (bugs: the two split at the wrong column,
    # the maps of another pass than the descriptor's)
    assert [loc.query_timed(q).ids.tolist() for q in queries] == [e.tolist() for e in expected]
    assert [r.ids.tolist() for r in plain.query(queries)] == [f.tolist() for f in first.ids]


def test_a_turned_query_is_matched_with_the_view_that_found_each_candidate(tmp_path, monkeypatch):
    """An upward fisheye turned by 90 degrees finds its reference through the view that turns it back; the
    local maps it is re-ranked with must be that view's (bug: view 0, the query as it came, for every one)."""
    from placerec.inference import query as query_mod
    from placerec.inference.query import IndexLocalizer
    from placerec.inference.views import rotated_views

    folder = tmp_path / "fish"
    folder.mkdir()
    img = cv2.resize(cv2.imread(str(DATA / "fisheye_fau.jpg")), (128, 128))
    rows = ["path,split,section"]
    for i, (gain, flip) in enumerate([(1.0, False), (0.6, True), (1.3, False)]):
        out = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"r{i}.png"), cv2.flip(out, 1) if flip else out)
        rows.append(f"r{i}.png,ref,p{i}")
    cv2.imwrite(str(folder / "q.png"), cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE))
    (folder / "m.csv").write_text("\n".join(rows) + "\n")
    build_index(folder / "m.csv", tmp_path / "idx", split="ref", label="section", input_size=64, rotations=4,
                options=OPTS)
    loc = IndexLocalizer(tmp_path / "idx", k=3, options=OPTS)
    assert loc.rotations == 4 and loc.shortlist == 10
    seen: list[torch.Tensor] = []
    real = query_mod.local_maps

    def recording(model, batch, stage, options):
        seen.append(batch.clone())
        return real(model, batch, stage, options)

    monkeypatch.setattr(query_mod, "local_maps", recording)
    one_pass = loc.query([folder / "q.png"])[0]  # the maps of all 4 views kept from the embedding pass
    assert not seen
    monkeypatch.setattr(query_mod, "KEPT_MAPS_BYTES", 0)  # too many to keep: decoded again, each view's maps
    res = loc.query([folder / "q.png"])[0]
    assert res.ids[0] == 0 and one_pass.ids.tolist() == res.ids.tolist()
    np.testing.assert_allclose([n["local_matches"] for n in one_pass.neighbors],
                               [n["local_matches"] for n in res.neighbors], atol=1e-2)
    timed = loc.query_timed(folder / "q.png")  # all 4 views and their maps from one pass
    assert timed.ids.tolist() == res.ids.tolist() and timed.timings["rerank"] > 0
    cfg = loc.model.config
    x = torch.from_numpy(load_and_preprocess(folder / "q.png", loc.geometry, cfg.input_size, cfg.mean, cfg.std,
                                             cfg.photometric))[None]
    views = rotated_views(x, 4, loc.geometry)
    out = loc.outputs(x)
    view_of_first = int(loc.search(out, 3).views[0, list(loc.search(out, 3).ids[0]).index(0)])
    assert view_of_first != 0  # the turned query was found by turning it back
    assert any(torch.equal(b, views[view_of_first]) for b in seen)


def test_a_rerank_the_build_cannot_write_is_refused_before_any_work(tmp_path, capsys):
    """--rerank with --engine ray or --features: one line naming --rerank and the way out, before Ray starts
    (bug: Ray started, or the request silently dropped)."""
    import sys

    from cli_run import cli

    man = frames(tmp_path / "f")
    rc, text = cli(capsys, "index", "build", man, "--out", tmp_path / "idx", "--engine", "ray", "--rerank", 10)
    errors = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert rc != 0 and len(errors) == 1 and "--rerank 10" in errors[0] and "--rerank 0" in errors[0], text
    assert "ray" not in sys.modules or not __import__("ray").is_initialized()
    assert not (tmp_path / "idx").exists()


def test_maps_are_joined_on_disk_a_block_at_a_time(tmp_path):
    """index add joins the old (memory-mapped) and new maps in a file, a block at a time (bugs: a block's rows
    dropped or repeated at its edges; maps of another shape joined)."""
    from placerec.index.store import _join_maps

    rng = np.random.default_rng(0)
    old = rng.normal(size=(7, 4, 3)).astype(np.float16)
    np.save(tmp_path / "old.npy", old)
    new = rng.normal(size=(5, 4, 3)).astype(np.float32)
    joined = _join_maps([np.load(tmp_path / "old.npy", mmap_mode="r"), new], tmp_path / "j.npy", block=3)
    assert isinstance(joined, np.memmap) and joined.dtype == np.float16 and joined.shape == (12, 4, 3)
    np.testing.assert_array_equal(joined, np.concatenate([old, new.astype(np.float16)]))
    with pytest.raises(PlacerecError, match="rebuild the index"):
        _join_maps([old, new[:, :2]], tmp_path / "bad.npy")
