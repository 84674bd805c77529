import numpy as np
import pytest
import torch
from conftest import DATA

from placerec.core.errors import PlacerecError
from placerec.data.omni import normalise, read_image
from placerec.models.embedder import load_model, read_checkpoint, save_checkpoint
from placerec.models.registry import BACKBONES, backbone_spec, create_backbone

IMAGENET_CATS = {281, 282, 283, 284, 285, 286, 287}  # tabby, tiger cat, Persian, Siamese, Egyptian, cougar, lynx


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_every_registered_model_embeds_random_input(name):
    m = load_model(name, weights="random", input_size=64, pooling="avg")
    with torch.inference_mode():
        y = m.embedder(torch.randn(3, 3, 64, 64))
    assert y.shape == (3, m.embedder.dim)
    assert torch.allclose(y.norm(dim=1), torch.ones(3), atol=1e-5)
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_random_init_keeps_the_signal_through_every_layer(name):
    # A random init is a baseline of the initialisation study: in eval mode (fresh BN statistics)
    # its features must still depend on the image. torch's kaiming fan_out counts every channel of
    # a depthwise conv, which once drove EfficientNet-Lite0's features to ~1e-10 (constant embeddings).
    m = load_model(name, weights="random", input_size=64, pooling="avg")
    x = torch.rand(6, 3, 64, 64)
    with torch.inference_mode():
        f = m.embedder.backbone.forward_features(x)
    assert f.abs().mean() > 0.05
    assert f.std(0).mean() > 0.02 * f.abs().mean()
    assert (torch.cdist(m.embedder(x), m.embedder(x[[1, 2, 3, 4, 5, 0]])).diag() > 1e-3).all()


def test_efficientnet_lite0_imagenet_weights_classify_a_cat():
    net = create_backbone("efficientnet_lite0", "imagenet").eval()
    spec = backbone_spec("efficientnet_lite0")
    img = read_image(DATA / "chelsea.jpg")
    h, w = img.shape[:2]
    import cv2

    s = 256 / min(h, w)
    img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    h, w = img.shape[:2]
    img = img[(h - 224) // 2:(h - 224) // 2 + 224, (w - 224) // 2:(w - 224) // 2 + 224]
    x = torch.from_numpy(normalise(img, spec.mean, spec.std))[None]
    with torch.inference_mode():
        p = net(x).softmax(1)[0]
    top5 = set(p.topk(5).indices.tolist())
    assert len(top5 & IMAGENET_CATS) >= 3
    assert p[list(IMAGENET_CATS)].sum() > 0.5
    # random weights know nothing about cats
    rnd = create_backbone("efficientnet_lite0", "random").eval()
    with torch.inference_mode():
        q = rnd(x).softmax(1)[0]
    assert q[list(IMAGENET_CATS)].sum() < 0.1


def test_resnet18_has_torchvision_parameter_names_and_loads_a_weights_file_strictly(tmp_path):
    net = create_backbone("resnet18", "random", seed=5)
    keys = set(net.state_dict())
    for k in ("conv1.weight", "bn1.running_mean", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
              "layer2.0.downsample.1.running_var", "layer4.1.bn2.weight", "fc.weight", "fc.bias"):
        assert k in keys
    assert len([k for k in keys if not k.endswith("num_batches_tracked")]) == 102  # as torchvision's resnet18
    f = tmp_path / "resnet18.pth"
    torch.save(net.state_dict(), f)
    loaded = create_backbone("resnet18", str(f))
    for k, v in net.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    bad = dict(net.state_dict())
    bad.pop("fc.bias")
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(PlacerecError, match="1 missing .*fc.bias"):
        create_backbone("resnet18", str(tmp_path / "bad.pth"))
    with pytest.raises(PlacerecError, match="do not fit"):
        create_backbone("efficientnet_lite0", str(f))


def test_unknown_model_lists_known_ones():
    with pytest.raises(PlacerecError, match="known models: efficientnet_lite0, resnet18"):
        load_model("vgg16")
    with pytest.raises(PlacerecError,
                       match=r"no bundled ImageNet weights .*index build --weights FILE, train --init FILE"):
        create_backbone("resnet18", "imagenet")


def test_checkpoint_roundtrip_and_digest(tmp_path):
    m = load_model("resnet18", input_size=64, proj_dim=32)
    f = save_checkpoint(tmp_path / "e.pt", m.embedder, meta={"note": "x"})
    m2 = load_model(str(f))
    assert m2.digest == m.digest
    assert m2.config.proj_dim == 32 and m2.config.input_size == 64
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        assert torch.equal(m.embedder(x), m2.embedder(x))
    other = load_model("resnet18", input_size=64, proj_dim=32, weights="random")
    assert other.digest == m.digest  # seeded random init is reproducible
    (tmp_path / "trunc.pt").write_bytes(f.read_bytes()[:1000])
    with pytest.raises(PlacerecError, match=r"trunc.pt.*not a readable checkpoint .*truncated or corrupt"):
        read_checkpoint(tmp_path / "trunc.pt")
    (tmp_path / "notes.pt").write_text("my notes, not a model\n")  # a text file: said so, not 'truncated'
    with pytest.raises(PlacerecError, match=r"notes.pt: not a checkpoint \(not a torch file at all: it starts with "
                                            r"b'my n'\); rewrite it") as e:
        read_checkpoint(tmp_path / "notes.pt")
    assert "truncated" not in str(e.value)
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")  # complete, but a pickled module: never unpickled
    with pytest.raises(PlacerecError, match=r"module.pt: not a checkpoint: it holds pickled Python objects"):
        read_checkpoint(tmp_path / "module.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(PlacerecError, match=r"empty.pt: not a checkpoint \(an empty file\)"):
        read_checkpoint(tmp_path / "empty.pt")
    torch.save({"a": torch.zeros(1)}, tmp_path / "plain.pt")
    with pytest.raises(PlacerecError, match="not a placerec checkpoint"):
        load_model(str(tmp_path / "plain.pt"))


def test_gem_pooling_between_mean_and_max():
    from placerec.models.pooling import GeM

    x = torch.rand(2, 4, 5, 5)
    g = GeM(p=3.0)(x)
    assert (g >= x.mean((2, 3)) - 1e-6).all() and (g <= x.amax((2, 3)) + 1e-6).all()
    assert np.allclose(GeM(p=1.0)(x).detach().numpy(), x.mean((2, 3)).numpy(), atol=1e-5)
