import csv

import numpy as np
import pytest
import torch

from placerec.core.errors import PlacerecError
from placerec.data.augment import AugmentConfig, augment
from placerec.models.embedder import load_model, read_checkpoint
from placerec.training.init import TrainSpec
from placerec.training.tasks.embed import batch_hard_triplet
from placerec.training.train import train
from placerec.training.trainer import OptimConfig, Task

FAST = dict(model="efficientnet_lite0", init="imagenet", size=64)


def _log(path):
    return list(csv.DictReader(path.with_suffix(".log.csv").open()))


LABEL = "grid:0.61"  # 2 ft places: 6 along the test aisle


@pytest.fixture(scope="module")
def classifier(train_wh, tmp_path_factory):
    """The default augmentation: yaw measured from the headings (the sweeps pass each place within 2 deg).
    One run serves every test here (issue #42 §4: a second fixture differed only in full-circle yaw)."""
    out = tmp_path_factory.mktemp("train") / "cls.pt"
    train(train_wh / "manifest.csv", out, TrainSpec(task="classify", label=LABEL, **FAST),
          OptimConfig(epochs=8, batch=8), AugmentConfig(brightness=0.1, gamma=0.1, lights_off=0, blur=0,
                                                        center_jitter=0), workers=0)
    return out


def test_classifier_learns(classifier):
    log = _log(classifier)
    assert float(log[-1]["train_loss"]) < 0.8 * float(log[0]["train_loss"])
    assert float(log[-1]["train_acc"]) > 0.4  # 6 places: chance 0.17
    # and on the held-out sweep (issue #42 §3.9: only training-set scores were asserted): measured 1.75 -> 0.55
    # at 2 threads, 1.86 -> 0.55 at 1 (pytest -n 2); a full-circle yaw run reached only 0.83 of its first at 1
    assert min(float(r["val_loss"]) for r in log) < 0.8 * float(log[0]["val_loss"])
    ck = read_checkpoint(classifier)
    assert ck["task"] == "classify" and len(ck["head"]["classes"]) == 6
    assert ck["meta"]["init"] == "imagenet" and ck["embedder"]["init"] == "imagenet"
    assert classifier.with_suffix(".png").is_file() and classifier.with_suffix(".last.pt").is_file()


def test_classifier_answers_query_and_evaluate(classifier, train_wh, tmp_path):
    from placerec.evaluation.evaluate import evaluate_checkpoint

    assert read_checkpoint(classifier)["meta"]["augment"]["max_yaw_deg"] < 20  # measured, not the full circle
    rep = evaluate_checkpoint(classifier, train_wh / "manifest.csv", split="test", out_dir=tmp_path / "r",
                              latency_samples=2)
    rec = [rep["recall"][k] for k in ("1", "5", "10", "20")]
    assert rep["accuracy"] == rec[0]
    _recall_matches_per_query(rep, tmp_path / "r" / "per_query.csv")
    # 6 places on a 3.7 m aisle: chance is 1/6 and a median error of about 1.2 m. Measured over 3 seeds
    # 0.42-0.75 and 0.24-0.47 m; with full-circle yaw augmentation 0.21-0.29 and 0.51-1.38 m.
    assert rep["accuracy"] > 0.3
    assert rep["error"]["median_m"] < 0.8
    assert (tmp_path / "r" / "report.json").is_file()
    m = load_model(str(classifier))  # the checkpoint also fills an index
    assert m.embedder.dim == 1280


def test_yaw_changes_the_answer_less_than_moving_far(classifier, train_wh, capsys):
    """Measured, not assumed: total-variation change of the class probabilities when the robot turns
    in place (30, 100, 200 degrees) vs when it moves 7 rows (2.1 m) down the aisle."""
    from placerec.data.grid import FOOT
    from placerec.data.omni import crop_circle, normalise, rotate_about_centre
    from placerec.inference.predict import CheckpointLocalizer
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import WarehouseScene

    # the fixture's aisle on a day it never trained on, at grid points of column 0 (its held-out sweeps
    # are robot queries at any pose: this needs a place and the same place 7 rows on)
    scene = WarehouseScene(SceneConfig(rows=12, cols=2, size=64, seed=5))
    rng = np.random.default_rng(0)
    views = {r: scene.render(0.5 * FOOT, (r + 0.5) * FOOT, 0.0, 7, rng) for r in range(12)}
    ratios = {}
    for rotations in (1, 8):
        pred = CheckpointLocalizer(classifier, rotations=rotations)
        cfg = pred.model.config

        def probs(img, pred=pred, cfg=cfg):
            x = normalise(crop_circle(img, pred.geometry, cfg.input_size), cfg.mean, cfg.std)
            return pred.outputs(torch.from_numpy(x)[None])[0]

        turn, move = [], []
        for a in range(5):
            img = views[a]
            p = probs(img)
            turn += [0.5 * np.abs(probs(rotate_about_centre(img, ang)) - p).sum() for ang in (30, 100, 200)]
            move.append(0.5 * np.abs(probs(views[a + 7]) - p).sum())
        ratios[rotations] = np.mean(turn) / np.mean(move)
    with capsys.disabled():
        print(f"\nyaw change / move change: plain {ratios[1]:.2f}, 8-rotation averaging {ratios[8]:.2f}")
    # The plain classifier trained for 8 epochs on 72 images (yaw augmentation within the measured spread) is only
    # partly yaw-invariant (0.56-0.57 here at 1 and 2 threads); averaging over 8 rotations at query time makes a
    # turn matter far less than a move (0.21-0.22).
    assert ratios[8] < 0.5
    assert ratios[8] < ratios[1]


@pytest.mark.parametrize("task, kw", [("regress", {}), ("embed", {"embed_loss": "ce"}),
                                      ("embed", {"embed_loss": "triplet"})])
def test_other_tasks_learn(train_wh, tmp_path, task, kw):
    out = tmp_path / "m.pt"
    # the triplet run asserts only its training loss: 2 epochs show it (the other two need 5 to pass their bounds)
    epochs = 2 if kw.get("embed_loss") == "triplet" else 5
    train(train_wh / "manifest.csv", out, TrainSpec(task=task, label=LABEL, **FAST, **kw),
          OptimConfig(epochs=epochs, batch=8), None, workers=0)
    log = _log(out)
    assert float(log[-1]["train_loss"]) < float(log[0]["train_loss"])
    if task == "regress":  # held out: guessing the aisle's middle is about 0.95 m off; measured 0.58 m
        assert float(log[-1]["val_err_m"]) < 0.75  # (the bound val_l1 < 0.9 was above the guess's 0.5 per axis)
    if kw.get("embed_loss") == "ce":
        assert float(log[-1]["train_acc"]) > 0.3
        assert float(log[-1]["val_loss"]) < 0.8 * float(log[0]["val_loss"])  # held out: measured 1.69 -> 1.09
    # the triplet run's held-out recall@1 does not move at this budget from ImageNet's (measured 0.67 -> 0.71):
    # only its training loss is asserted


def test_resume_matches_uninterrupted_run(tiny_wh, tmp_path):
    spec = TrainSpec(task="classify", label="section", **FAST)
    aug = AugmentConfig(blur=0.5)
    full, part = tmp_path / "full.pt", tmp_path / "part.pt"
    train(tiny_wh / "manifest.csv", full, spec, OptimConfig(epochs=2, batch=8), aug, workers=0)
    train(tiny_wh / "manifest.csv", part, spec, OptimConfig(epochs=1, batch=8), aug, workers=0)
    train(tiny_wh / "manifest.csv", part, spec, OptimConfig(epochs=2, batch=8), aug, workers=0, resume=True)
    a = read_checkpoint(full.with_suffix(".last.pt"))
    b = read_checkpoint(part.with_suffix(".last.pt"))
    for k in a["embedder_state"]:
        assert torch.equal(a["embedder_state"][k], b["embedder_state"][k]), k
    for k in a["head_state"]:
        assert torch.equal(a["head_state"][k], b["head_state"][k]), k
    # rebuilt from the files alone, the resumed and the uninterrupted run embed identically
    m1, m2 = load_model(str(full.with_suffix(".last.pt"))), load_model(str(part.with_suffix(".last.pt")))
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        assert torch.equal(m1.embedder.eval()(x), m2.embedder.eval()(x))


def test_pretext_checkpoint_initialises_the_backbone(tiny_wh, tmp_path):
    from placerec.training.pretext import RadialPatchTask
    from placerec.training.pretrain import pretrain

    pt = tmp_path / "pt.pt"
    pretrain(tiny_wh / "unlabelled", pt, RadialPatchTask(3, out_size=48), optim=OptimConfig(epochs=1, batch=8),
             workers=0)
    out = tmp_path / "c.pt"
    train(tiny_wh / "manifest.csv", out, TrainSpec(task="classify", label="section", size=48, init=str(pt)),
          OptimConfig(epochs=1, batch=8), None, workers=0)
    ck = read_checkpoint(out)
    assert ck["meta"]["init"].startswith("pretext:")
    with pytest.raises(PlacerecError, match="its backbone is resnet18, not efficientnet_lite0"):
        train(tiny_wh / "manifest.csv", tmp_path / "x.pt",
              TrainSpec(task="classify", model="efficientnet_lite0", init=str(pt)), OptimConfig(epochs=1), None,
              workers=0)


def test_init_stages_take_the_first_stages_from_the_init_and_leave_the_rest_random(tiny_wh, tmp_path):
    from placerec.models.embedder import build_embedder
    from placerec.training.init import init_embedder
    from placerec.training.pretext import RadialPatchTask
    from placerec.training.pretrain import pretrain

    pt = tmp_path / "pt.pt"
    pretrain(tiny_wh / "unlabelled", pt, RadialPatchTask(3, out_size=48), optim=OptimConfig(epochs=1, batch=8),
             workers=0)
    pre = {k[len("backbone."):]: v for k, v in read_checkpoint(pt)["embedder_state"].items()
           if k.startswith("backbone.")}
    rnd = build_embedder("resnet18", "random", pooling="avg", input_size=48, seed=0).backbone.state_dict()
    emb = init_embedder(TrainSpec(task="classify", size=48, init=str(pt), init_stages=3), 0, "avg")
    got = emb.backbone.state_dict()
    for k, v in got.items():
        src = pre if k.startswith(("conv1.", "bn1.", "layer1.", "layer2.")) else rnd
        assert torch.equal(v, src[k]), k
    assert not torch.equal(got["layer3.0.conv1.weight"], pre["layer3.0.conv1.weight"])  # pretraining moved it
    assert not torch.equal(got["layer2.0.conv1.weight"], rnd["layer2.0.conv1.weight"])
    assert emb.config.init.endswith("#stages1-3")
    with pytest.raises(PlacerecError, match="init-stages must be 1..5"):
        init_embedder(TrainSpec(task="classify", size=48, init=str(pt), init_stages=6), 0, "avg")
    with pytest.raises(PlacerecError, match="needs an --init"):
        init_embedder(TrainSpec(task="classify", size=48, init="random", init_stages=2), 0, "avg")


def test_wrong_inputs_are_clear_errors(tiny_wh, tmp_path, classifier):
    from placerec.evaluation.evaluate import evaluate_checkpoint

    p = tmp_path / "m.csv"
    rows = (tiny_wh / "manifest.csv").read_text().splitlines()
    head = rows[0].split(",")
    keep = [i for i, c in enumerate(head) if c not in ("x", "y", "section")]
    p.write_text("\n".join(",".join(r.split(",")[i] for i in keep) for r in rows[:10]) + "\n")
    for name in ("sweep_00",):
        import shutil

        shutil.copytree(tiny_wh / name, tmp_path / name)
    shutil.copy(tiny_wh / "camera.json", tmp_path)
    with pytest.raises(PlacerecError, match="missing column.*x, y"):
        train(p, tmp_path / "r.pt", TrainSpec(task="regress"), OptimConfig(epochs=1), workers=0)
    with pytest.raises(PlacerecError, match="no 'section' column"):
        train(p, tmp_path / "c.pt", TrainSpec(task="classify", label="section"), OptimConfig(epochs=1), workers=0)
    with pytest.raises(PlacerecError, match="ranks grid:0.61 labels"):
        evaluate_checkpoint(classifier, tiny_wh / "manifest.csv", positives="cell")
    with pytest.raises(PlacerecError, match="need x,y columns"):
        evaluate_checkpoint(classifier, p)
    moved = tmp_path / "moved.csv"
    lines = (tiny_wh / "manifest.csv").read_text().splitlines()
    moved.write_text("\n".join([lines[0]] + [",".join([r.split(",")[0], str(float(r.split(",")[1]) + 50)]
                                                       + r.split(",")[2:]) for r in lines[1:10]]) + "\n")
    with pytest.raises(PlacerecError, match="none of its grid:0.61 labels .* is among the 6 classes"):
        evaluate_checkpoint(classifier, moved)
    with pytest.raises(PlacerecError, match="not random, imagenet or an existing file"):
        train(tiny_wh / "manifest.csv", tmp_path / "c.pt", TrainSpec(init="nope.pt"), OptimConfig(epochs=1))


def test_triplet_loss_hand_computed():
    e = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 3.0], [0.0, 2.5]])
    y = torch.tensor([0, 0, 1, 1])
    # anchor 0: pos 1.0, neg 2.5 -> 0; anchor 1: pos 1, neg sqrt(1+6.25)=2.69 -> 0;
    # anchor 2: pos 0.5, neg 3 -> 0; anchor 3: pos 0.5, neg 2.5 -> 0; margin 2.2 makes anchors 0, 3 count
    assert float(batch_hard_triplet(e, y, margin=0.2)) == 0.0
    v = float(batch_hard_triplet(e, y, margin=2.2))
    expected = np.mean([max(0, 1 - 2.5 + 2.2), max(0, 1 - np.sqrt(7.25) + 2.2), max(0, 0.5 - 3 + 2.2),
                        max(0, 0.5 - 2.5 + 2.2)])
    assert abs(v - expected) < 1e-5


def test_triplet_loss_of_pytorch_metric_learning_matches_brute_force():
    """The batch-hard triplet loss (now pytorch-metric-learning's miner and loss) against the
    hand-written definition it replaced, on random batches with singleton labels."""
    def reference(emb: torch.Tensor, labels: torch.Tensor, margin: float) -> float:
        d = torch.cdist(emb, emb)
        same = labels[:, None] == labels[None]
        eye = torch.eye(len(labels), dtype=torch.bool)
        pos = torch.where(same & ~eye, d, torch.full_like(d, -1)).amax(1)
        neg = torch.where(~same, d, torch.full_like(d, 1e9)).amin(1)
        ok = (pos >= 0) & (neg < 1e9)
        return float(torch.relu(pos[ok] - neg[ok] + margin).mean()) if ok.any() else 0.0

    g = torch.Generator().manual_seed(0)
    for trial in range(6):
        e = torch.randn(24, 8, generator=g) * (1 + trial)  # not normalised: distances as given
        y = torch.randint(0, 5, (24,), generator=g)
        y[0] = 99  # an anchor without a positive counts nothing
        for margin in (0.2, 1.0):
            assert float(batch_hard_triplet(e, y, margin)) == pytest.approx(reference(e, y, margin), rel=1e-5, abs=1e-6)
    assert float(batch_hard_triplet(torch.randn(4, 8), torch.arange(4))) == 0.0


def test_augmentations_keep_the_mask_and_are_seeded():
    rng = np.random.default_rng(0)
    img = rng.integers(1, 255, (64, 64, 3), dtype=np.uint8)
    a = augment(img, AugmentConfig(), np.random.default_rng(5), inner_ratio=0.2)
    b = augment(img, AugmentConfig(), np.random.default_rng(5), inner_ratio=0.2)
    assert np.array_equal(a, b)
    assert (a[0, 0] == 0).all() and (a[32, 32] == 0).all()
    assert np.array_equal(augment(img, AugmentConfig.none(), rng)[10:54, 10:54], img[10:54, 10:54])


def _recall_matches_per_query(report, per_query_csv):
    """recall@k recomputed by hand from each query's first positive rank in per_query.csv."""
    rows = list(csv.DictReader(open(per_query_csv)))
    ranks = [int(r["first_positive_rank"]) for r in rows if r["has_positive"] == "1"]
    for k in (1, 5):
        assert report["recall"][str(k)] == pytest.approx(sum(1 <= f <= k for f in ranks) / len(ranks)), k


class _Line(Task):
    """The smallest task: a line fitted to ones; ``stop_at`` raises Ctrl-C in that epoch, ``full_at`` a full
    disk when that epoch is saved; ``saved``: the history length at each save."""

    meta: dict = {}

    def __init__(self, stop_at: int = 0, full_at: int = 0) -> None:
        self.net = torch.nn.Linear(2, 1)
        self.stop_at, self.full_at, self.saved = stop_at, full_at, []

    def batches(self, epoch):
        if epoch + 1 == self.stop_at:
            raise KeyboardInterrupt
        return [torch.ones(4, 2)]

    def step(self, batch):
        return ((self.net(batch) - 1) ** 2).mean(), {"n": len(batch)}

    def state(self):
        return {}

    def save_run(self, files, state, history, is_best):
        if len(history) == self.full_at:
            raise OSError(28, "No space left on device")
        self.saved.append(len(history))


@pytest.mark.parametrize("flags, bf16, warns", [({"avx2", "fma"}, True, True), ({"avx2", "avx512_bf16"}, True, False),
                                                ({"avx2", "amx_bf16"}, True, False), ({"avx2"}, False, False),
                                                (set(), True, False)])
def test_bf16_training_warns_on_a_cpu_without_bf16_units(monkeypatch, caplog, tmp_path, flags, bf16, warns):
    """--bf16 on a CPU whose flags show no bf16 units (measured 10x slower per batch there) is a
    warning; with AVX-512 BF16 or AMX, with --fp32, or where the flags are unknown (not Linux), none."""
    import placerec.inference.backends
    from placerec.training.trainer import RunFiles, fit

    monkeypatch.setattr(placerec.inference.backends, "cpu_flags", lambda: set(flags))
    with caplog.at_level("WARNING", logger="placerec.training.trainer"):
        history = fit(_Line(), OptimConfig(epochs=1, bf16=bf16), RunFiles(tmp_path / "a.pt", tmp_path / "a.last.pt"))
    assert len(history) == 1
    assert any("without bf16 units" in r.getMessage() for r in caplog.records) == warns


def test_the_plot_is_throttled_and_always_shows_the_last_epoch(monkeypatch, tmp_path):
    """A draw costs ~0.25 s, more than an epoch of a small model: the plot is drawn once PLOT_EVERY_S has
    passed (then at most that often), after the run's last epoch, and after a stop between draws; a run of
    a few seconds draws it once. The log and checkpoints are still written every epoch."""
    import placerec.training.trainer as trainer
    from placerec.training.trainer import RunFiles, fit

    drawn: list[int] = []
    monkeypatch.setattr(trainer, "_plot", lambda task, path, history: drawn.append(len(history)))
    files = RunFiles(tmp_path / "a.pt", tmp_path / "a.last.pt")
    task = _Line()
    fit(task, OptimConfig(epochs=6), files)
    assert drawn == [6] and task.saved == [1, 2, 3, 4, 5, 6] and len(files.log.read_text().splitlines()) == 7
    monkeypatch.setattr(trainer, "PLOT_EVERY_S", 0.0)  # every epoch ends a long time after the last draw
    drawn.clear()
    fit(_Line(), OptimConfig(epochs=3), files)
    assert drawn == [1, 2, 3]
    monkeypatch.setattr(trainer, "PLOT_EVERY_S", 1e9)
    drawn.clear()
    task = _Line(stop_at=4)
    with pytest.raises(KeyboardInterrupt):
        fit(task, OptimConfig(epochs=6), files)
    assert drawn == [3]  # the stop in epoch 4 still shows epochs 1-3
    drawn.clear()
    task = _Line(full_at=3)
    with pytest.raises(OSError):
        fit(task, OptimConfig(epochs=6), files)
    assert drawn == [2]  # epoch 3, whose checkpoint could not be written, is not shown


def test_a_bad_init_file_is_one_line_saying_what_it_is(tmp_path):
    """--init names a weights file or a placerec checkpoint: a folder, a text file, an empty file, a
    pickled module, a damaged file and a tensor each get one line that says which and what to save."""
    from placerec.models.registry import load_state_dict_file
    from placerec.training.init import init_embedder

    (tmp_path / "dir.pt").mkdir()
    (tmp_path / "notes.pt").write_text("hello")
    (tmp_path / "empty.pt").write_bytes(b"")
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")
    torch.save({"w": torch.zeros(3)}, tmp_path / "good.pt")
    (tmp_path / "trunc.pt").write_bytes((tmp_path / "good.pt").read_bytes()[:200])
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    cases = {"dir.pt": "is a folder", "notes.pt": "not a torch file at all: it starts with b'hell'",
             "empty.pt": "an empty file", "module.pt": "pickled Python objects", "trunc.pt": "truncated or corrupt"}
    for name, words in cases.items():
        with pytest.raises(PlacerecError) as e:
            init_embedder(TrainSpec(task="classify", model="resnet18", init=str(tmp_path / name), size=32), 0, "gem")
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith("--init ") and name in msg and words in msg, msg
        assert name == "dir.pt" or "state_dict" in msg, msg  # what to save instead
    with pytest.raises(PlacerecError, match=r"tensor.pt: expected a state dict .*found Tensor; save model.state_dict"):
        load_state_dict_file(tmp_path / "tensor.pt")


def test_validation_holds_out_whole_sweeps(tmp_path):
    """Validation rows are whole sweeps (days) the training rows never come from, about the asked share;
    without a sweep/day/drive column, random rows with a warning. Fails with a random-row split on data
    that has sweeps (validation images then sit within 3 cm of training images of the same day)."""
    from placerec.data.manifest import Manifest
    from placerec.training.tasks.labelled import split_rows

    rows = [{"path": f"{s}_{i}.jpg", "cell": str(i), "sweep": str(s), "split": "test" if s == 9 else "train"}
            for s in range(10) for i in range(20)]
    m = Manifest(tmp_path / "m.csv", ["path", "cell", "sweep", "split"], rows, [tmp_path / r["path"] for r in rows])
    tr, va = split_rows(m, 0.2, seed=0)
    sweeps_tr = {rows[i]["sweep"] for i in tr}
    sweeps_va = {rows[i]["sweep"] for i in va}
    assert not sweeps_tr & sweeps_va and "9" not in sweeps_tr | sweeps_va
    assert len(sweeps_va) == 2 and len(va) == 40 and len(tr) == 140
    assert split_rows(m, 0.2, seed=1)[1].tolist() != va.tolist()  # the seed picks which sweeps
    plain = [{"path": r["path"], "cell": r["cell"]} for r in rows[:20]]
    one = Manifest(m.source, ["path", "cell"], plain, m.files[:20])
    tr1, va1 = split_rows(one, 0.1, seed=0)
    assert len(va1) == 2 and len(tr1) == 18


def test_a_classifier_averages_each_images_own_turned_views_in_a_batch(classifier, train_wh):
    """Bug caught: a batch's turned views stacked into one call of the network (issue #41's latency) and
    split back in the wrong order, so an image's answer averaged other images' views: a batch of three
    must answer each image as it is answered alone. Three real frames of places far apart (noise images all
    got the same saturated answer from the trained classifier on some machines, so the check that the
    images' answers differ failed there)."""
    from placerec.data.manifest import read_manifest
    from placerec.data.omni import load_and_preprocess
    from placerec.inference.options import EmbedOptions
    from placerec.inference.predict import CheckpointLocalizer

    m = read_manifest(train_wh / "manifest.csv")
    by_y = sorted(range(len(m.files)), key=lambda i: float(m.rows[i]["y"]))
    files = [m.files[by_y[0]], m.files[by_y[len(by_y) // 2]], m.files[by_y[-1]]]
    for batch_size in (1, 32):  # one view per call; all 4 views of the 3 images in one call
        pred = CheckpointLocalizer(classifier, rotations=4, options=EmbedOptions(batch_size=batch_size))
        cfg, geo = pred.model.config, pred.input_geometry(files)
        batch = torch.from_numpy(np.stack([load_and_preprocess(f, geo, cfg.input_size, cfg.mean, cfg.std,
                                                               cfg.photometric) for f in files]))
        together = pred.outputs(batch)
        alone = np.concatenate([pred.outputs(batch[i:i + 1]) for i in range(3)])
        assert together.shape == alone.shape and np.allclose(together, alone, atol=1e-5)
        assert not np.allclose(together[0], together[1], atol=1e-3)  # the images differ, so do their answers
