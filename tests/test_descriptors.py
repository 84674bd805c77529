"""Descriptors that keep the layout (issue #41): backbone stages, regional pooling, the ``--descriptor`` spec,
what an index records, and the camera's yaw."""

import hashlib
import json
from dataclasses import asdict

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from placerec.core.errors import OptionError
from placerec.models.embedder import (
    EmbedderConfig,
    describe_descriptor,
    load_model,
    parse_descriptor,
    state_digest,
)
from placerec.models.pooling import AvgPool, GeM, pool_regions, region_weights
from placerec.models.registry import BACKBONES, create_backbone


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_forward_stages_are_the_outputs_of_one_full_pass(name):
    """Bug caught: a stage read from a pass that stopped one block early or late (the stage list and the
    block list disagreeing), or the last stage no longer equal to forward_features."""
    net = create_backbone(name, "random").eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.inference_mode():
        full = net.forward_features(x)
        every = net.forward_stages(x, net.stage_names)
        assert torch.equal(every[-1], full)
        for stage, out, width in zip(net.stage_names, every, net.stage_widths):
            assert out.shape[1] == width == net.width(stage)
            assert torch.equal(net.forward_features(x, stage), out)
        # a later stage is computed from the earlier one: the maps shrink or keep their size, never grow
        assert all(a.shape[2] >= b.shape[2] for a, b in zip(every, every[1:]))


def test_region_pooling_is_adaptive_pooling_per_region_each_normalised():
    """Bug caught: regions in another order than row-major, a region left out where the map does not divide,
    or the regions not normalised one by one (one bright region would outvote the rest)."""
    x = torch.rand(2, 5, 14, 14)
    got = pool_regions(AvgPool(), x, 3, 3).reshape(2, 9, 5)
    want = F.adaptive_avg_pool2d(x, (3, 3)).flatten(2).transpose(1, 2)
    assert torch.allclose(got, F.normalize(want, dim=2), atol=1e-6)
    gem = GeM()
    want = F.adaptive_avg_pool2d(x.pow(3), (2, 4)).pow(1 / 3).flatten(2).transpose(1, 2)
    assert torch.allclose(pool_regions(gem, x, 2, 4).reshape(2, 8, 5), F.normalize(want, dim=2), atol=1e-5)
    w = region_weights(4, 4, 3, 3)  # overlapping bins where 4 does not divide by 3
    assert np.allclose(w.sum(1), 1) and (w.sum(0) > 0).all()
    assert torch.equal(pool_regions(gem, x, 1, 1), gem(x))  # one region: the global pooling itself


def test_descriptor_spec_names_stages_and_regions_and_refuses_what_a_backbone_lacks():
    """Bug caught: a spelling of the same descriptor (order of stages, 'last', the last stage's name) giving
    another config (and so another digest); a stage of another backbone accepted."""
    assert parse_descriptor("efficientnet_lite0", None) == BACKBONES["efficientnet_lite0"].descriptor
    assert parse_descriptor("efficientnet_lite0", "global") == ("", "")
    assert parse_descriptor("efficientnet_lite0", "head:global") == ("", "")
    assert parse_descriptor("efficientnet_lite0", "mb6+mb5:3x3") == ("mb5+mb6", "3x3")
    assert parse_descriptor("resnet18", "last:1x1") == ("", "")
    assert parse_descriptor("resnet18", "layer3:global") == ("layer3", "")
    for bad in ("layer3:3x3", "mb5+mb5:3x3", "mb5:3x", "mb5:9x9", "mb5:0x2", "", ":3x3", "mb5+mb6", "mb5+:3x3"):
        with pytest.raises(OptionError, match="--descriptor"):
            parse_descriptor("efficientnet_lite0", bad)


def test_the_pre_descriptor_digest_is_unchanged():
    """Bug caught: the new config fields entering the digest of a global descriptor, so that every index built
    before them is refused as 'built by another embedder'."""
    m = load_model("resnet18", weights="random", input_size=64, descriptor="global")
    cfg = asdict(m.config)
    for k in ("init", "prenorm", "photometric", "stage", "regions"):
        cfg.pop(k)
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
    state = m.embedder.state_dict()
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    assert m.digest == h.hexdigest()
    assert state_digest(EmbedderConfig(**{**asdict(m.config), "regions": "3x3"}), state) != m.digest


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_default_descriptor_concatenates_its_stages_regions(name):
    """Bug caught: the stages of the default descriptor not both read (the dimension of one stage), a stage's
    regions weighted unlike the other's, or the descriptor not unit length."""
    m = load_model(name, weights="random", input_size=64)
    stages, regions = BACKBONES[name].descriptor
    rows, cols = (int(v) for v in regions.split("x"))
    net = m.embedder.backbone
    assert m.embedder.dim == sum(net.width(s) for s in stages.split("+")) * rows * cols
    x = torch.rand(3, 3, 64, 64)
    with torch.inference_mode():
        y = m.embedder(x)
    assert torch.allclose(y.norm(dim=1), torch.ones(3), atol=1e-5)
    per_region = y.reshape(3, -1)
    first = net.width(stages.split("+")[0]) * rows * cols
    # every region of every stage has norm 1 before the final normalisation: each part weighs alike
    assert torch.allclose(per_region[:, :first].norm(dim=1), per_region[:, first:].norm(dim=1), rtol=1e-4)
    assert describe_descriptor(m.config) == f"{stages}:{regions}"


def test_a_regional_descriptor_exports_to_onnx_after_running_in_inference_mode(tmp_path):
    """Bug caught (found by the descriptor benchmark): the regions' weights cached as a tensor made under
    torch.inference_mode, which ONNX tracing then refused ('Inference tensors cannot be saved for backward'),
    so every index silently fell back to torch (2x slower queries)."""
    from placerec.inference.onnx_backend import available, check_parity, export_onnx

    if not available():
        pytest.skip("onnxruntime not installed")
    m = load_model("efficientnet_lite0", weights="random", input_size=64)
    with torch.inference_mode():
        m.embedder(torch.rand(1, 3, 64, 64))
    export_onnx(m, tmp_path / "m.onnx")
    assert check_parity(m, tmp_path / "m.onnx") < 1e-3


def test_a_checkpoint_keeps_its_descriptor(tmp_path):
    """Bug caught: --descriptor silently ignored for a checkpoint (its trained global descriptor used while the
    user believes the grid is), or applied to weights trained for another one."""
    from placerec.models.embedder import save_checkpoint

    m = load_model("resnet18", weights="random", input_size=64, descriptor="global")
    ck = save_checkpoint(tmp_path / "m.pt", m.embedder)
    assert describe_descriptor(load_model(str(ck)).config) == "last:global"
    assert load_model(str(ck), descriptor="last:global").digest == m.digest
    with pytest.raises(OptionError, match="keeps; drop --descriptor"):
        load_model(str(ck), descriptor="layer3:3x3")


def test_yaw_views_go_to_the_network_in_bounded_calls_in_view_order():
    """Bugs caught: every view of a batch sent to the network in one call, which held rotations x the
    batch's activations (issue #42: evaluate peaked at 4.6 GB where index build took 1.2); a single query's
    views sent one at a time (issue #41: 61 against 14 ms for 8 views at 64 px); the views of an image put
    side by side in another order than view 0 first, or the images of a stacked call mixed up."""
    from placerec.data.omni import CameraGeometry
    from placerec.inference.views import embed_views, rotated_views

    geo = CameraGeometry(cx=15.5, cy=15.5, r_outer=16.0, width=32, height=32)
    batch = torch.rand(5, 3, 32, 32)
    want = np.concatenate([v.mean((2, 3)).numpy() for v in rotated_views(batch, 4, geo)], axis=1)  # [B, 4 * 3]
    for max_images, calls in ((5, [5, 5, 5, 5]), (10, [10, 10]), (32, [20])):
        sizes: list[int] = []

        def run(x, sizes=sizes):
            sizes.append(len(x))
            return x.mean((2, 3)).numpy()

        out = embed_views(run, batch, 4, geo, max_images=max_images)
        assert sizes == calls and out.shape == (5, 12)
        assert np.allclose(out, want)
        assert np.allclose(out[:, :3], batch.mean((2, 3)).numpy())  # view 0 is the image as it is
    sizes.clear()
    one = embed_views(run, batch[3:4], 8, geo)  # a single query: its 8 views in one pass
    assert sizes == [8] and np.allclose(one[:, :3], batch[3:4].mean((2, 3)).numpy())


def test_onnx_sessions_are_kept_for_the_most_recent_models_only(tmp_path):
    """Bug caught (issue #42, memory): one ONNX Runtime session (and its arena of activations) kept for every
    model a process ever ran: evaluate --compare over 8 variants was killed at 23 GB."""
    from placerec.inference import onnx_backend

    if not onnx_backend.available():
        pytest.skip("onnxruntime not installed")
    onnx_backend._sessions.clear()
    models = [load_model("resnet18", weights="random", input_size=32, seed=s, descriptor="global") for s in range(3)]
    for m in models:
        onnx_backend.ort_session(m, tmp_path)
    kept = {k[0] for k in onnx_backend._sessions}
    assert kept == {models[1].digest, models[2].digest}
    onnx_backend.ort_session(models[1], tmp_path)  # used again: the most recent, so model 2 is the next to go
    onnx_backend.ort_session(models[0], tmp_path)
    assert {k[0] for k in onnx_backend._sessions} == {models[0].digest, models[1].digest}
