import numpy as np
import pytest
import torch

from placerec.errors import PlacerecError
from placerec.omni import CameraGeometry
from placerec.pretext import RadialPatchTask, _polar_grid

S = 128
COLOURS = np.array([[0, 0, 255], [0, 255, 0], [255, 0, 0], [0, 255, 255], [255, 0, 255], [255, 255, 0],
                    [40, 90, 160], [160, 40, 90], [90, 160, 40], [30, 30, 30]], np.uint8)


def sector_image(n: int) -> np.ndarray:
    """Each nominal slot's angular sector in its own colour."""
    _, ang = _polar_grid(S)
    return COLOURS[(ang // (360.0 / n)).astype(int)]


GEO = CameraGeometry(cx=(S - 1) / 2, cy=(S - 1) / 2, r_outer=S / 2)


@pytest.mark.parametrize("n", range(2, 11))
def test_pixels_in_each_slot_come_from_the_patch_its_label_names(n):
    task = RadialPatchTask(n, out_size=S, rotate=False, angle_jitter=0.1, arc_length=(0.6, 0.8))
    img = sector_image(n)
    smp = task.sample(img, GEO, np.random.default_rng(n))
    rad, ang = _polar_grid(S)
    slot = (ang // (360.0 / n)).astype(int)
    white = (smp.image == 255).all(-1)
    ring = (rad > 0.45) & (rad < 0.8)  # safely inside every patch's radii
    for j in range(n):
        pix = smp.image[(slot == j) & ring & ~white]
        assert len(pix) > 20
        # all non-white pixels of slot j carry patch perm[j]'s colour (edges blend a little)
        share = (np.abs(pix.astype(int) - COLOURS[smp.perm[j]]).max(1) < 40).mean()
        assert share > 0.97, (j, share)
    assert smp.assignment.sum(1).tolist() == [1] * n and smp.assignment.sum(0).tolist() == [1] * n
    assert np.array_equal(smp.multi_hot, smp.assignment.reshape(-1)) and len(smp.multi_hot) == n * n


def test_centre_unchanged_and_everything_else_white():
    task = RadialPatchTask(4, out_size=S, rotate=False, center_jitter=0.0, center_radius=(0.15, 0.15))
    rng = np.random.default_rng(1)
    img = rng.integers(0, 250, (S, S, 3), dtype=np.uint8)
    smp = task.sample_cropped(img, np.random.default_rng(3))
    rad, _ = _polar_grid(S)
    centre = rad < 0.14
    assert np.abs(smp.image[centre].astype(int) - img[centre].astype(int)).max() <= 1
    gap = (rad > 0.16) & (rad < 0.3 - 0.05 - 0.01)  # between the centre disc and the ring
    assert (smp.image[gap] == 255).all()
    assert (smp.image[rad > 0.99] == 255).all()


def test_permutations_are_uniform():
    from collections import Counter
    from itertools import permutations

    task = RadialPatchTask(3, out_size=32)
    img = np.zeros((32, 32, 3), np.uint8)
    geo = CameraGeometry(cx=15.5, cy=15.5, r_outer=16)
    rng = np.random.default_rng(0)
    draws = 1800
    counts = Counter(tuple(task.sample(img, geo, rng).perm.tolist()) for _ in range(draws))
    assert set(counts) == set(permutations(range(3)))
    expected = draws / 6
    chi2 = sum((c - expected) ** 2 / expected for c in counts.values())
    assert chi2 < 20.5  # 5 degrees of freedom, p = 0.001


def test_same_seed_same_sample_and_other_seed_other_sample():
    task = RadialPatchTask(5, out_size=64)
    img = sector_image(5)
    a = task.sample(img, GEO, np.random.default_rng(7))
    b = task.sample(img, GEO, np.random.default_rng(7))
    c = task.sample(img, GEO, np.random.default_rng(8))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.perm, b.perm)
    assert not np.array_equal(a.image, c.image)


@pytest.mark.parametrize("kwargs, match", [
    ({"n_patches": 1}, "n_patches"),
    ({"n_patches": 11}, "n_patches"),
    ({"arc_length": (0.5, 1.2)}, "arc_length"),
    ({"angle_jitter": 0.3, "arc_length": (0.7, 0.9)}, "leave its slot"),
    ({"ring": (0.9, 0.5)}, "inner < outer"),
    ({"center_radius": (0.3, 0.2)}, "center_radius"),
    ({"center_radius": (0.2, 0.35)}, "reaches into the radial patches"),
])
def test_degenerate_parameters_are_rejected(kwargs, match):
    with pytest.raises(PlacerecError, match=match):
        RadialPatchTask(**kwargs)


def test_short_pretraining_learns_and_transfers(tiny_wh, tmp_path):
    from placerec.models.embedder import load_model
    from placerec.pretrain import pretrain
    from placerec.trainer import OptimConfig

    out = tmp_path / "pt.pt"
    task = RadialPatchTask(2, out_size=64)
    pretrain(tiny_wh / "unlabelled", out, task, optim=OptimConfig(epochs=6, lr=0.01, batch=8),
             samples_per_image=2, workers=0, fixed_samples=True)
    import csv

    log = list(csv.DictReader((tmp_path / "pt.log.csv").open()))
    assert len(log) == 6
    first, last = log[0], log[-1]
    assert float(last["train_loss"]) < float(first["train_loss"])
    assert float(last["train_slot_acc"]) > 0.6  # chance is 0.5 for two patches
    assert (tmp_path / "pt.png").is_file()
    # the checkpoint feeds the embedder; its weights differ from the random init
    m = load_model(str(out))
    r = load_model("resnet18", input_size=64, pooling="avg")
    assert m.config.backbone == "resnet18" and m.config.input_size == 64
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        assert not torch.allclose(m.embedder(x), r.embedder(x), atol=1e-3)


def test_resume_gives_the_same_weights(tiny_wh, tmp_path):
    from placerec.models.embedder import read_checkpoint
    from placerec.pretrain import pretrain
    from placerec.trainer import OptimConfig

    task = RadialPatchTask(3, out_size=48)
    full = tmp_path / "full.pt"
    pretrain(tiny_wh / "unlabelled", full, task, optim=OptimConfig(epochs=2, batch=8), workers=0)
    part = tmp_path / "part.pt"
    pretrain(tiny_wh / "unlabelled", part, task, optim=OptimConfig(epochs=1, batch=8), workers=0)
    pretrain(tiny_wh / "unlabelled", part, task, optim=OptimConfig(epochs=2, batch=8), workers=0, resume=True)
    a, b = read_checkpoint(full), read_checkpoint(part)
    for k in a["embedder_state"]:
        assert torch.equal(a["embedder_state"][k], b["embedder_state"][k]), k
    with pytest.raises(PlacerecError, match="other settings"):
        pretrain(tiny_wh / "unlabelled", part, RadialPatchTask(4, out_size=48),
                 optim=OptimConfig(epochs=3, batch=8), workers=0, resume=True)
