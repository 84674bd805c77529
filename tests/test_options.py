"""Options the user gives are used as given (#31): a value equal to some default was silently
replaced by another (``--k 5`` became 10 with --track, ``--lr 0.01`` became 0.001 with --sensors,
``--positives cell`` became the model's label), ``--epochs 0`` was accepted, and ``--step 0`` (the
odometry paper's constant rate, as the README gives it) was refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_run import cli, main_rc


@pytest.fixture(scope="module")
def index(tiny_wh: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("opts") / "idx"
    assert main_rc("index", "build", tiny_wh / "manifest.csv", "--out", out, "--model", "resnet18", "--weights",
                   "random", "--size", "32", "--split", "train", "--workers", "0", "--quiet") == 0
    return out


def test_evaluate_track_keeps_an_explicit_k(index, tiny_wh, capsys, tmp_path):
    for given, used in ((["--k", "5"], 5), ([], 10)):
        rep = tmp_path / f"r{used}"
        rc, text = cli(capsys, "evaluate", index, tiny_wh / "manifest.csv", "--track", "--out", rep, "--quiet",
                       *given)
        assert rc == 0, text
        assert json.loads((rep / "report.json").read_text())["config"]["k"] == used


def test_sensor_training_keeps_an_explicit_lr_and_refuses_zero_epochs(tiny_wh, capsys, tmp_path):
    base = ["train", tiny_wh / "manifest.csv", "--task", "classify", "--sensors", "camera", "--quiet"]
    rc, text = cli(capsys, *base, "--out", tmp_path / "z.pt", "--epochs", "0")
    assert rc == 2 and "--epochs must be >= 1" in text, text
    rc, text = cli(capsys, *base, "--out", tmp_path / "s.pt", "--epochs", "1", "--lr", "0.01")
    assert rc == 0, text
    cfg = json.loads((tmp_path / "s.config.json").read_text())
    assert cfg["optim"]["lr"] == 0.01, cfg.get("optim")


def test_odometry_step_zero_means_a_constant_rate(tiny_wh, capsys, tmp_path, monkeypatch):
    """--step 0 reaches the trainer as no decay, and the schedule then keeps the rate over every epoch (the
    old test stopped at the data and never saw a rate)."""
    import torch

    import placerec.odometry.lidar as lidar
    from placerec.training.trainer import OptimConfig, make_optimizer

    seen = {}
    monkeypatch.setattr(lidar, "train_odometry", lambda sequences, out, spec, optim, **kw: seen.update(optim=optim))
    rc, text = cli(capsys, "odometry", "train", tiny_wh / "manifest.csv", "--step", "0", "--lr", "0.01",
                   "--epochs", "6", "--out", tmp_path / "o.pt")
    cfg = seen.get("optim")
    assert cfg is not None and cfg.step is None and cfg.lr == 0.01, (rc, text, cfg)
    opt, sched = make_optimizer(torch.nn.Linear(2, 2), cfg)
    rates = []
    for _ in range(cfg.epochs):
        rates.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert rates == [0.01] * 6
    _, sched = make_optimizer(torch.nn.Linear(2, 2), OptimConfig(epochs=6, lr=0.01, step=2, gamma=0.5))
    for _ in range(4):
        sched.step()
    assert sched.get_last_lr()[0] == pytest.approx(0.0025)  # and a step that is given decays


def test_train_refuses_options_of_the_other_kind_of_model(tiny_wh, capsys, tmp_path):
    """Bug caught (issue #42 review): train --sensors silently ignored 13 image options (--model, --init, --size,
    --step, --init-stages, --preset, --max-yaw, the augmentations, --geometry, --workers, --bf16), and an image
    run the sensor ones: the user believed a setting was used."""
    base = ["train", tiny_wh / "manifest.csv", "--task", "classify", "--out", tmp_path / "m.pt", "--quiet"]
    rc, text = cli(capsys, *base, "--sensors", "camera", "--size", "96", "--init", "imagenet")
    assert rc == 2 and "--init, --size" in text and "do not apply" in text, text
    rc, text = cli(capsys, *base, "--fusion", "early")
    assert rc == 2 and "--fusion" in text and "add --sensors" in text, text
    assert not (tmp_path / "m.pt").exists()
