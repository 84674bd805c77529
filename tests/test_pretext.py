from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from placerec.core.errors import PlacerecError
from placerec.data.omni import CameraGeometry
from placerec.models.heads import PretextHead
from placerec.training.pretext import RadialPatchTask, _polar_grid, pretext_loss, slot_accuracy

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
    task = RadialPatchTask(n, out_size=S, max_rotation_deg=0, angle_jitter=0.1, arc_length=(0.6, 0.8),
                           labels="absolute")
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
    task = RadialPatchTask(4, out_size=S, max_rotation_deg=0, center_jitter=0.0, center_radius=(0.15, 0.15))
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
    ({"max_rotation_deg": 181}, "max_rotation_deg"),
    ({"max_rotation_deg": -1}, "max_rotation_deg"),
    ({"labels": "perm"}, "labels must be"),
    ({"labels": "absolute", "max_rotation_deg": 180}, "not identifiable"),  # a uniform rotation
    ({"labels": "absolute", "n_patches": 4, "max_rotation_deg": 23}, "not identifiable"),  # > 90 / 4
    ({"n_patches": 2, "labels": "relative"}, "no information"),  # 2 patches: slot 1 is always offset 1
])
def test_degenerate_parameters_are_rejected(kwargs, match):
    with pytest.raises(PlacerecError, match=match):
        RadialPatchTask(**kwargs)


@pytest.mark.parametrize("n", [3, 4, 5, 6, 8])
def test_images_that_are_the_same_have_the_same_label(n):
    """(perm + k, rotation + k * slot) puts the same content in every slot: same image, same label.

    The old labels (slot j labelled perm[j]) fail this for every k != 0. Integer rotations and
    slots of a whole number of degrees keep the remap bit-identical.
    """
    task = RadialPatchTask(n, out_size=S, labels="relative")
    slot = round(task.slot_deg)
    rng = np.random.default_rng(10 + n)
    noise = rng.integers(0, 250, (S, S, 3), dtype=np.uint8)
    flat_centre = noise.copy()
    rad, _ = _polar_grid(S)
    flat_centre[rad < 0.27] = (20, 140, 200)  # rotation-invariant centre disc
    outside_centre = rad > task.center_radius[1] + task.center_jitter + 2 / S
    for trial in range(4):
        p = task.draw_params(rng)
        p = replace(p, rotation=float(rng.integers(0, 360)))
        a_flat, a_noise = task.render(flat_centre, p), task.render(noise, p)
        for k in range(n):
            q = replace(p, perm=(p.perm + k) % n, rotation=float(p.rotation + k * slot))
            b_flat, b_noise = task.render(flat_centre, q), task.render(noise, q)
            assert np.array_equal(a_flat.image, b_flat.image), (trial, k)
            # with a textured centre only the centre disc differs (it turns with the rotation)
            assert np.array_equal(a_noise.image[outside_centre], b_noise.image[outside_centre]), (trial, k)
            assert np.array_equal(a_flat.labels, b_flat.labels), (trial, k, a_flat.labels, b_flat.labels)
            assert np.array_equal(a_flat.multi_hot, b_flat.multi_hot)
            if k:
                assert not np.array_equal(a_flat.perm, b_flat.perm)  # the old label differs
    # the rotation by k slots does change the image when the permutation stays
    q = replace(p, rotation=float(p.rotation + slot))
    assert not np.array_equal(task.render(flat_centre, p).image, task.render(flat_centre, q).image)


@pytest.mark.parametrize("n", [3, 4, 6])
def test_relative_labels_chance_is_one_over_n_minus_one(n):
    """Slot 0 is always label 0; slots 1..N-1 are uniform over 1..N-1, so the best image-blind
    guess scores 1/(N-1) on the informative slots (and the task reports that)."""
    from collections import Counter

    task = RadialPatchTask(n, out_size=32, labels="relative")
    rng = np.random.default_rng(n)
    labs = np.stack([task.labels_of(task.draw_params(rng).perm) for _ in range(3000)])
    assert (labs[:, 0] == 0).all()
    for j in range(1, n):
        counts = Counter(labs[:, j].tolist())
        assert set(counts) == set(range(1, n))
        best_guess = max(counts.values()) / len(labs)
        assert abs(best_guess - 1 / (n - 1)) < 4 * np.sqrt(1 / (n - 1) * (1 - 1 / (n - 1)) / len(labs)) + 0.01
    assert task.chance == pytest.approx(1 / (n - 1))
    # the loss and accuracy leave slot 0 out: a net that always answers 0 scores 0, not 1/N
    logits = torch.zeros(len(labs), n, n)
    logits[..., 0] = 1.0
    lab = torch.from_numpy(labs)
    assert slot_accuracy(logits, lab, task.first_informative_slot) == 0.0
    assert slot_accuracy(logits, lab) == pytest.approx(1 / n)
    assert float(pretext_loss(torch.zeros(len(labs), n, n), lab, "ce", 1)) == pytest.approx(np.log(n))


def test_absolute_labels_under_bounded_rotation_are_the_permutation():
    task = RadialPatchTask(4, out_size=32, max_rotation_deg=20, labels="absolute")
    rng = np.random.default_rng(0)
    rots = []
    for _ in range(50):
        p = task.draw_params(rng)
        smp = task.render(np.zeros((32, 32, 3), np.uint8), p)
        assert np.array_equal(smp.labels, p.perm)
        assert smp.assignment[np.arange(4), p.perm].sum() == 4
        rots.append(p.rotation)
    assert max(np.abs(rots)) <= 20 and np.std(rots) > 5
    assert task.first_informative_slot == 0 and task.chance == 0.25


def test_old_task_dicts_are_recognised():
    from dataclasses import asdict

    t = RadialPatchTask(3, out_size=64)
    assert RadialPatchTask.from_dict(asdict(t)) == t
    old = {k: v for k, v in asdict(t).items() if k not in ("labels", "max_rotation_deg")} | {"rotate": True}
    with pytest.raises(PlacerecError, match="older placerec"):
        RadialPatchTask.from_dict(old)


def colour_wheel(rng: np.random.Generator, s: int) -> np.ndarray:
    """An image whose hue turns once around the centre, from a random phase, with random
    saturation, brightness, a random dark blob and noise: every patch tells where it came
    from only relative to the others (the phase is unknown). The centre is flat grey: a
    coloured centre disc turns with the rotation and would reveal it (absolute labels then
    learn through the centre: measured 0.998 held-out accuracy)."""
    _, ang = _polar_grid(s)
    hsv = np.empty((s, s, 3), np.uint8)
    hsv[..., 0] = (((ang + rng.uniform(0, 360)) % 360) / 2).astype(np.uint8)
    hsv[..., 1] = rng.integers(150, 256)
    hsv[..., 2] = rng.integers(150, 256)
    img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR).astype(np.int16)
    cy, cx = rng.uniform(0.2 * s, 0.8 * s, 2)
    yy, xx = np.mgrid[0:s, 0:s]
    img[np.hypot(yy - cy, xx - cx) < 0.12 * s] //= 3
    img[_polar_grid(s)[0] < 0.27] = 128
    img += rng.normal(0, 12, img.shape).astype(np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


class TinyNet(torch.nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        c = torch.nn
        self.features = c.Sequential(c.Conv2d(3, 16, 3, 2, 1), c.ReLU(), c.Conv2d(16, 32, 3, 2, 1), c.ReLU(),
                                     c.Conv2d(32, 64, 3, 2, 1), c.ReLU())
        self.head = PretextHead(64, n, hidden=128)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def _batch(task: RadialPatchTask, imgs: list[np.ndarray], rng: np.random.Generator, old: bool
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Images in [-1, 1] ``[B, 3, S, S]`` and labels ``[B, N]`` (``old``: the pre-#11 label, perm)."""
    smp = [task.sample_cropped(im, rng) for im in imgs]
    x = np.stack([t.image for t in smp]).astype(np.float32).transpose(0, 3, 1, 2) / 127.5 - 1
    return torch.from_numpy(x), torch.from_numpy(np.stack([t.perm if old else t.labels for t in smp]))


@pytest.mark.parametrize("labels", ["relative", "old"])
def test_pretext_learns_on_fresh_samples_and_generalises_to_held_out_images(labels):
    """Trained on samples drawn fresh every step (no sample is seen twice), the informative-slot
    accuracy on images never seen in training is far above chance. With the old labelling
    (absolute labels under a free rotation) the same run stays at chance: the label is not a
    function of the image."""
    n, s = 4, 32
    task = RadialPatchTask(n, out_size=s, labels="relative")  # uniform rotation
    gen = np.random.default_rng(0)
    train = [colour_wheel(gen, s) for _ in range(200)]
    held = [colour_wheel(gen, s) for _ in range(150)]
    torch.manual_seed(0)
    net = TinyNet(n)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(1)
    old = labels == "old"
    first = 0 if old else task.first_informative_slot
    for _ in range(600):  # relative labels: a plateau at ln 3, then a jump to ~1.0 by step ~500
        x, y = _batch(task, [train[i] for i in rng.integers(0, len(train), 32)], rng, old)
        loss = pretext_loss(net(x), y, "ce", first)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    x, y = _batch(task, held, np.random.default_rng(2), old)
    with torch.inference_mode():
        acc = slot_accuracy(net(x), y, first)
    chance = 1 / n if old else 1 / (n - 1)
    # binomial std of the held-out accuracy at chance, counted on images (slots of one image
    # are not independent, so this is the conservative count): ~0.04 for 150 images
    sd = np.sqrt(chance * (1 - chance) / len(held))
    if not old:
        assert acc > chance + 6 * sd, (acc, chance, sd)  # 0.33 + 0.23: a clear margin, not luck
    else:
        assert acc < chance + 3 * sd, (acc, chance, sd)  # stuck at 1/N, as the issue found


def test_pretrain_checkpoint_loads_into_the_embedder(tiny_wh, tmp_path, caplog):
    """The transfer path: a short pretraining run writes a checkpoint whose backbone the
    embedder (``placerec index build`` / ``train --init``) loads strictly; a run this short stays at
    chance, and says so."""
    import csv
    import logging

    from placerec.models.embedder import load_model
    from placerec.training.init import TrainSpec, init_embedder
    from placerec.training.pretrain import pretrain
    from placerec.training.trainer import OptimConfig

    out = tmp_path / "pt.pt"
    task = RadialPatchTask(3, out_size=48)
    with caplog.at_level(logging.WARNING, logger="placerec.training.pretrain"):
        pretrain(tiny_wh / "unlabelled", out, task, optim=OptimConfig(epochs=2, lr=1e-3, batch=6, optimizer="adam"),
                 workers=0)
    log = list(csv.DictReader((tmp_path / "pt.log.csv").open()))
    assert len(log) == 2 and all(np.isfinite(float(r["train_loss"])) for r in log)
    # 4 steps on 12 images x 2 informative slots: chance 0.5 + 3 sd = 0.81, far above what this run reaches
    assert float(log[-1]["train_slot_acc"]) < 0.5 + 3 * np.sqrt(0.25 / (12 * 2))
    assert "not above chance beyond noise" in caplog.text
    assert (tmp_path / "pt.png").is_file()
    m = load_model(str(out))
    r = load_model("resnet18", input_size=48, pooling="avg", descriptor="global")  # the checkpoint's descriptor
    assert m.config.backbone == "resnet18" and m.config.input_size == 48
    x = torch.randn(2, 3, 48, 48)
    with torch.inference_mode():
        assert not torch.allclose(m.embedder(x), r.embedder(x), atol=1e-3)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="placerec.training.train"):
        e = init_embedder(TrainSpec(task="embed", model="resnet18", init=str(out), size=48), seed=1, pooling="avg")
    # train --init from it says the pretext learned nothing
    assert "not above chance beyond noise" in caplog.text
    want = m.embedder.backbone.state_dict()
    assert all(torch.equal(v, want[k]) for k, v in e.backbone.state_dict().items())


def test_a_pretext_at_chance_is_told_from_one_that_learned():
    """3 binomial sd over the epoch's informative slots: 4 patches, 1,000 images, absolute labels
    (chance 0.25, 4,000 slots, sd 0.0068): 0.263 (the demo's seed 1) is chance, 0.30 is not."""
    from placerec.training.pretext import stayed_at_chance

    task = RadialPatchTask(4, out_size=64, labels="absolute", max_rotation_deg=22.5)
    assert "not above chance beyond noise" in stayed_at_chance([{"train_slot_acc": 0.263}], task, 1000)
    assert stayed_at_chance([{"train_slot_acc": 0.30}], task, 1000) is None
    assert stayed_at_chance([{"train_slot_acc": 0.263}], task, 10) is not None  # few samples: a wide margin
    rel = RadialPatchTask(3, out_size=64, labels="relative")  # chance 1/2 over 2 informative slots
    assert stayed_at_chance([{"train_slot_acc": 0.52}], rel, 1000) is not None
    assert stayed_at_chance([{"train_slot_acc": 0.56}], rel, 1000) is None
    assert stayed_at_chance([], rel, 1000) is None
    # a new user's pass: 0.75 against chance 0.5 on 4 held-out images was called "stayed at chance"; within noise
    # it is, and the sentence says so and what would tell the two apart (bug: the old wording, no slot count)
    few = stayed_at_chance([{"val_slot_acc": 0.75}], rel, 4)
    assert few is not None and "held-out slot accuracy 0.750, chance 0.500" in few
    assert "counts 8 slot(s)" in few and "more images" in few
    assert "more images" not in stayed_at_chance([{"train_slot_acc": 0.263}], task, 1000)  # a tight margin
    # what the warning advises must be possible: relative labels need 3 patches, and an ImageNet start is
    # not a random init (nor advice to start from ImageNet)
    said = stayed_at_chance([{"train_slot_acc": 0.52}], rel, 1000)
    # not "a random init in effect": a frozen probe of such a run was below the untrained network (RESULTS §0)
    assert "fewer --patches" not in said and "learned nothing, yet its weights have left their random init" in said
    said = stayed_at_chance([{"train_slot_acc": 0.263}], task, 1000, init="imagenet")
    assert "nothing beyond its init (imagenet)" in said and "random init" not in said
    assert "--init imagenet" not in said and "fewer --patches" in said


def test_resume_gives_the_same_weights(tiny_wh, tmp_path):
    from placerec.models.embedder import read_checkpoint
    from placerec.training.pretrain import pretrain
    from placerec.training.trainer import OptimConfig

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
    # a new user's pass: another --samples-per-image went on unnoticed (and the record said the new one)
    with pytest.raises(PlacerecError, match=r"--samples-per-image 1 \(now 2\)"):
        pretrain(tiny_wh / "unlabelled", part, task, optim=OptimConfig(epochs=3, batch=8), workers=0, resume=True,
                 samples_per_image=2)


def test_cli_pretrain_defaults_are_the_measured_ones(tiny_wh, tmp_path, capsys):
    """``placerec pretrain`` without task flags: 3 patches, absolute labels, a quarter-slot rotation
    (docs/RESULTS.md §2e); ``--labels relative`` alone gets the full circle, ``--patches 4`` 22.5°."""
    from placerec.cli.learn import _task
    from placerec.cli.main import main
    from placerec.models.embedder import read_checkpoint

    out = tmp_path / "pt.pt"
    with pytest.raises(SystemExit) as e:
        main(["pretrain", str(tiny_wh / "unlabelled"), "--out", str(out), "--epochs", "1", "--size", "32",
              "--batch", "6", "--workers", "0", "--quiet"])
    assert e.value.code in (0, None)
    meta = read_checkpoint(out)["meta"]
    said = capsys.readouterr().out  # the last line: how far above chance, and the next command
    assert f"slot accuracy {meta['history'][-1]['train_slot_acc']:.2f} (chance 0.33)" in said
    assert "next: retrain it" in said  # one epoch on 12 images stays at chance: no train command offered
    t = meta["task"]
    assert (t["n_patches"], t["labels"], t["max_rotation_deg"]) == (3, "absolute", 30.0)

    def task_of(patches, labels, rotation):
        t = _task(patches, 32, labels, rotation)
        return t.n_patches, t.labels, t.max_rotation_deg

    assert task_of(3, "relative", None) == (3, "relative", 180.0)
    assert task_of(4, "absolute", None) == (4, "absolute", 22.5)
    assert task_of(3, "relative", 10.0) == (3, "relative", 10.0)
    with pytest.raises(PlacerecError, match="quarter slot"):
        _task(3, 32, "absolute", 60.0)


def test_the_command_pretrain_suggests_next_runs_and_pretrain_continues_from_a_placerec_checkpoint(tiny_wh, tmp_path):
    """The last line's 'next:' command is pasteable (it once lacked train's required --task and --out);
    and a placerec checkpoint is a valid --init of pretrain as of train."""
    from placerec.cli.learn import next_train_command
    from placerec.cli.main import main
    from placerec.models.embedder import read_checkpoint

    def cli(*args):
        with pytest.raises(SystemExit) as e:
            main([str(a) for a in args])
        return e.value.code or 0

    small = ["--size", "48", "--workers", "0", "--quiet"]
    pt = tmp_path / "pt.pt"
    assert cli("pretrain", tiny_wh / "unlabelled", "--out", pt, "--epochs", "1", "--batch", "6", *small) == 0
    cmd = next_train_command(pt, "resnet18").split()
    assert cmd[:3] == ["placerec", "train", "MANIFEST"]
    args = [str(tiny_wh / "manifest.csv") if a == "MANIFEST" else a for a in cmd[1:]]
    assert cli(*args, "--epochs", "1", *small) == 0
    out = pt.with_name("pt_classifier.pt")
    assert read_checkpoint(out)["meta"]["spec"]["init_stages"] == 1  # the stem: what paid (issue #43)
    plain = tmp_path / "plain.pt"  # a pretext given without --init-stages: its stem too (the whole lost frozen)
    assert cli("train", tiny_wh / "manifest.csv", "--task", "classify", "--init", pt, "--out", plain, "--epochs", "1",
               *small) == 0
    assert read_checkpoint(plain)["meta"]["spec"]["init_stages"] == 1
    again = tmp_path / "again.pt"
    assert cli("pretrain", tiny_wh / "unlabelled", "--out", again, "--init", out, "--epochs", "1", "--batch", "6",
               *small) == 0
    assert read_checkpoint(again)["meta"]["init"] == str(out)


def test_pretrain_on_a_labelled_manifest_leaves_out_its_test_rows(tiny_wh, tmp_path):
    """Held-out images are never trained on, with or without their labels (as train): pretraining on
    the test sweep would let the pretext see the very queries the evaluation asks about."""
    import csv

    from placerec.models.embedder import read_checkpoint
    from placerec.training.pretrain import pretrain
    from placerec.training.trainer import OptimConfig

    rows = list(csv.DictReader((tiny_wh / "manifest.csv").open()))
    n_test = sum(r["split"] == "test" for r in rows)
    assert 0 < n_test < len(rows)
    out = tmp_path / "pt.pt"
    pretrain(tiny_wh / "manifest.csv", out, RadialPatchTask(3, out_size=32),
             optim=OptimConfig(epochs=1, lr=1e-3, batch=8, optimizer="adam"), workers=0)
    assert read_checkpoint(out)["meta"]["images"] == len(rows) - n_test


def test_the_pretext_is_scored_on_images_it_never_trains_on(tmp_path):
    """The held-out images are a seeded tenth (at most 200), disjoint from the training images, none
    below 20 images; the checkpoint's meta says how many; a run logs val_slot_acc. Fails if the
    pretext reports training accuracy only, or trains on its held-out images."""
    from placerec.training.pretrain import VAL_MAX, held_out_images

    files = [tmp_path / f"{i}.jpg" for i in range(150)]
    tr, va = held_out_images(files, seed=0)
    assert len(va) == 15 and not set(tr) & set(va) and len(tr) + len(va) == 150
    assert held_out_images(files, seed=0) == (tr, va) and held_out_images(files, seed=1)[1] != va
    assert held_out_images(files[:19], seed=0)[1] == []
    assert len(held_out_images([tmp_path / f"{i}.jpg" for i in range(5000)], 0)[1]) == VAL_MAX
    from placerec.training.pretext import stayed_at_chance

    task = RadialPatchTask(3, out_size=48, labels="absolute", max_rotation_deg=30.0)
    memorised = [{"train_slot_acc": 0.95, "val_slot_acc": 0.34}]  # learned the training images, nothing else
    assert "held-out slot accuracy 0.340" in stayed_at_chance(memorised, task, 200)
    assert stayed_at_chance([{"train_slot_acc": 0.95, "val_slot_acc": 0.80}], task, 200) is None


def test_the_library_default_pretext_is_the_command_lines_and_the_demos():
    """#31: RadialPatchTask() / pretrain() defaulted to 4 patches, relative labels and a uniform
    rotation while the CLI and the demo ran 3, absolute, +-30 degrees."""
    from placerec.apps.demo import DemoConfig
    from placerec.cli.learn import _task
    from placerec.training.pretext import RadialPatchTask

    lib = RadialPatchTask(out_size=64)
    assert lib == _task(3, 64, "absolute", None)  # the CLI's defaults: --patches 3 --labels absolute
    d = DemoConfig.from_preset("demo")
    demo = RadialPatchTask(d.patches, out_size=64, labels=d.pretrain_labels, max_rotation_deg=d.pretrain_max_rotation)
    assert lib == demo
