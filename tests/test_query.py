"""Yaw search at query time (an index's ``rotations``): a robot passes a place facing any way."""

import cv2
import numpy as np
import pytest

from placerec.inference.build import QUERY_ROTATIONS, build_index
from placerec.inference.options import EmbedOptions
from placerec.inference.query import IndexLocalizer

FP32 = EmbedOptions(workers=0, bf16=False, backend="torch", cache_dir=None)


@pytest.fixture(scope="module")
def rot_index(tiny_wh, tmp_path_factory):
    out = tmp_path_factory.mktemp("rot") / "idx"
    build_index(tiny_wh / "manifest.csv", out, model="resnet18", weights="random", input_size=64, split="train",
                options=FP32)
    return out


def test_a_query_turned_half_way_finds_its_place_with_quarter_turn_search(rot_index, tiny_wh, tmp_path):
    """The same reference image turned by 180 degrees is found first by the default yaw search (4 quarter
    turns), while matched once, as it is, it is not even among the 5 nearest. Fails if the rotated
    embeddings are split per view in the wrong order, or the merge keeps a worse view."""
    loc = IndexLocalizer(rot_index, k=5, options=FP32)
    assert loc.rotations == QUERY_ROTATIONS and loc.index.meta["rotations"] == QUERY_ROTATIONS
    refs = loc.index.references
    i = len(refs) // 2
    img = cv2.imread(str(tiny_wh / refs[i]["path"]))
    turned = tmp_path / "turned.png"
    cv2.imwrite(str(turned), cv2.rotate(img, cv2.ROTATE_180))
    j = len(refs) // 4  # a second image in the same batch, a quarter turn: views must not mix across images
    quarter = tmp_path / "quarter.png"
    cv2.imwrite(str(quarter), cv2.rotate(cv2.imread(str(tiny_wh / refs[j]["path"])), cv2.ROTATE_90_CLOCKWISE))
    res, res_j = loc.query([turned, quarter])
    assert int(res.ids[0]) == i and int(res_j.ids[0]) == j
    once = IndexLocalizer(rot_index, k=5, options=FP32, rotations=1).query([turned])[0]
    d_once = float(once.scores[list(map(int, once.ids)).index(i)]) if i in set(map(int, once.ids)) else np.inf
    assert d_once > 3 * float(res.scores[0])
    same = IndexLocalizer(rot_index, k=5, options=FP32).query([tiny_wh / refs[i]["path"]])[0]
    assert int(same.ids[0]) == i  # unturned: the same answer as before


def test_rotations_are_recorded_and_a_perspective_camera_matches_once(tiny_wh, tmp_path):
    from placerec.data.omni import CameraGeometry

    out = build_index(tiny_wh / "manifest.csv", tmp_path / "p", model="resnet18", weights="random", input_size=64,
                      split="train", options=FP32, geometry=CameraGeometry.whole_frame("perspective", 64, 64))
    assert out.meta["rotations"] == 1
    two = build_index(tiny_wh / "manifest.csv", tmp_path / "two", model="resnet18", weights="random",
                      input_size=64, split="train", options=FP32, rotations=2)
    assert two.meta["rotations"] == 2 and IndexLocalizer(tmp_path / "two", options=FP32).rotations == 2


def test_the_distance_printed_is_the_one_threshold_compares(rot_index, tiny_wh):
    """#31: query emitted squared L2 as ``distance`` while --threshold compared plain L2, so a user
    setting --threshold from the printed distances got the wrong cut-off."""
    img = sorted(tiny_wh.glob("sweep_02/*.jpg"))[0]
    d = IndexLocalizer(rot_index, k=1, options=FP32).query([img])[0].neighbors[0]["distance"]
    assert d > 0.05  # a held-out sweep: not the same image
    for t, unknown in ((0.98 * d, True), (1.02 * d, False)):
        r = IndexLocalizer(rot_index, k=1, threshold=t, options=FP32).query([img])[0]
        assert r.answer.unknown == unknown, (t, d)


def test_yaw_searched_queries_decode_in_workers_and_keep_their_order(rot_index, tiny_wh):
    """Issue #42 §3.5: queries matched at several turns were decoded in the main process whatever --workers said.
    With two worker processes and batches of 4, every query gets the same answers as in the main process (fails
    if the workers' batches come back out of order or a file's views are mixed with another's)."""
    from placerec.data.manifest import read_manifest

    m = read_manifest(tiny_wh / "manifest.csv").split("test")
    here = IndexLocalizer(rot_index, k=5, options=FP32)
    there = IndexLocalizer(rot_index, k=5, options=EmbedOptions(workers=2, batch_size=4, bf16=False, backend="torch",
                                                                cache_dir=None))
    assert here.rotations == there.rotations == QUERY_ROTATIONS and len(m) > 4
    a, b = here.locate(m)[0], there.locate(m)[0]
    assert [r.ids.tolist() for r in a] == [r.ids.tolist() for r in b]
    assert np.allclose([r.scores for r in a], [r.scores for r in b], atol=1e-5)


def test_yaw_searched_queries_are_cached_per_view_count(rot_index, tiny_wh, tmp_path, monkeypatch):
    """#42 §3.5: an evaluate at R yaw views embedded every query again on each run. The R views' vectors are
    cached side by side: a second run embeds only the new files, and what it reads back is what it would
    have embedded. Fails if the cache is skipped at R > 1, if rows come back in another file's place or
    view order, or if a store of another view count (or the one-vector store) is read for R views."""
    import placerec.inference.localizer as localizer_mod
    import placerec.inference.query as query_mod
    from placerec.inference.features import FeatureStore, StoreSpec, cache_store_dir

    files = sorted(tiny_wh.glob("sweep_02/*.jpg"))[:10]
    cached = EmbedOptions(workers=0, bf16=False, backend="torch", cache_dir=tmp_path / "cache")
    loc = IndexLocalizer(rot_index, k=5, options=cached)
    fresh, ok = IndexLocalizer(rot_index, k=5, options=FP32).outputs_for_files(files)
    assert ok.all() and fresh.shape == (10, QUERY_ROTATIONS * loc.model.embedder.dim)

    embedded: list[int] = []
    real = localizer_mod.outputs_of_files  # what view_outputs embeds the files its cache lacks with
    spy = lambda m, g, fs, *a, **kw: (embedded.append(len(fs)), real(m, g, fs, *a, **kw))[1]  # noqa: E731
    monkeypatch.setattr(localizer_mod, "outputs_of_files", spy)
    monkeypatch.setattr(query_mod, "outputs_of_files", spy)  # no cache read: descriptors and maps in one pass
    first, _ = loc.outputs_for_files(files[:6], use_cache=True)
    again, ok = loc.outputs_for_files(files[::-1], use_cache=True)  # 6 read back, 4 new, in the caller's order
    assert embedded == [6, 4] and ok.all()
    np.testing.assert_allclose(first, fresh[:6], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(again, fresh[::-1], rtol=1e-5, atol=1e-6)
    loc.outputs_for_files(files, use_cache=True)
    assert embedded == [6, 4]  # all 10 cached now
    loc.outputs_for_files(files[:2])  # a robot's query (use_cache off) embeds and caches nothing
    assert embedded == [6, 4, 2]

    geo = loc.input_geometry(files)
    r = QUERY_ROTATIONS
    store = FeatureStore.open(cache_store_dir(tmp_path / "cache", StoreSpec.of(loc.model, geo, views=r)))
    assert len(store) == 10 and store.header["views"] == r and store.dim == r * loc.model.embedder.dim
    assert not cache_store_dir(tmp_path / "cache", StoreSpec.of(loc.model, geo)).exists()  # 1 view: untouched
    two = IndexLocalizer(rot_index, k=5, options=cached, rotations=2)
    out2, _ = two.outputs_for_files(files[:3], use_cache=True)
    assert embedded[-1] == 3 and out2.shape == (3, 2 * loc.model.embedder.dim)  # its own store, not the R's


def test_tracked_frames_over_yaw_views_match_one_batch_at_a_time(rot_index, tiny_wh, monkeypatch):
    """The tracker's file-level path (frames decoded in workers, views side by side, searched per chunk of
    frames) gives the candidates and views that turning each preprocessed batch does, in one chunk or in
    several. Fails if the views are reshaped into another frame's or view's rows, or chunks are joined out of
    order or lose a frame."""
    import torch

    import placerec.tracking.track as track_mod
    from placerec.inference.embed import ImageDataset, collate_images
    from placerec.tracking.track import observe, rotated_candidates

    files = sorted(tiny_wh.glob("sweep_02/*.jpg"))[:7]
    loc = IndexLocalizer(rot_index, k=5, options=FP32)
    ds = ImageDataset(files, loc.geometry, loc.model.config)
    _, batch, _ = collate_images([ds[i] for i in range(len(files))])
    ref, ref_view = rotated_candidates(loc, torch.as_tensor(batch), 6, 8)
    for chunk in (track_mod.VIEW_CHUNK, 3):  # one chunk; three (3 + 3 + 1 frames)
        monkeypatch.setattr(track_mod, "VIEW_CHUNK", chunk)
        cands, view, _ = observe(loc, files, 6, rotations=8)
        assert np.array_equal(cands.ids, ref.ids) and np.array_equal(view, ref_view)
        np.testing.assert_allclose(cands.scores, ref.scores, rtol=1e-4, atol=1e-5)


def test_the_backend_is_measured_at_the_batch_one_frame_sends(rot_index, monkeypatch):
    """Bug caught: the backend chosen at batch 1 while each frame's 8 yaw views go to the network in one
    call of 8 images (where another backend can be the faster: bf16 on AMX is 2x ONNX Runtime at batch 8
    and slower at 1); a query matched once is still measured at batch 1."""
    from dataclasses import replace

    from placerec.inference import backends

    seen = []

    def record(model, options, allow_bf16=True):
        seen.append(options.batch_size)
        return replace(options, backend="torch")

    monkeypatch.setattr(backends, "effective_options", record)
    auto = replace(FP32, backend="auto")
    assert IndexLocalizer(rot_index, options=auto).options.batch_size == auto.batch_size  # kept for batches
    IndexLocalizer(rot_index, options=auto, rotations=1)
    IndexLocalizer(rot_index, options=replace(auto, batch_size=4))
    assert seen == [QUERY_ROTATIONS, 1, 4]
