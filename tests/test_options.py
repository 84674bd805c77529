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
    rc, text = cli(capsys, *base, "--camera-encoder", "mlp", "--out", tmp_path / "z.pt", "--epochs", "0")
    assert rc == 2 and "--epochs must be >= 1" in text, text
    rc, text = cli(capsys, *base, "--camera-encoder", "mlp", "--out", tmp_path / "s.pt", "--epochs", "1",
                   "--lr", "0.01")
    assert rc == 0, text
    cfg = json.loads((tmp_path / "s.config.json").read_text())
    assert cfg["optim"]["lr"] == 0.01, cfg.get("optim")
    # the default camera (match) trains no network: a learning rate for it is a mistake said in one line
    rc, text = cli(capsys, *base, "--out", tmp_path / "m.pt", "--lr", "0.01")
    assert rc == 2 and "nothing is trained" in text and not (tmp_path / "m.pt").exists(), text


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


# --------------------------------------------------------------------------- expert options from --config


def _commands():
    import typer

    from placerec.cli.main import app

    def walk(cmd, path):
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from walk(sub, [*path, name])
        if not hasattr(cmd, "commands"):
            yield " ".join(path), cmd

    return dict(walk(typer.main.get_command(app), []))


def test_every_hidden_option_is_named_by_its_commands_config_and_the_help_lists_the_rest():
    """Issue #42 §4: expert knobs leave --help for a --config file. Bugs: an option hidden with no --config to
    set it from (only someone who read the source could find it), a --config help naming an option that is
    not hidden (or no longer exists)."""
    with_config = 0
    for path, cmd in _commands().items():
        hidden = {p.name for p in cmd.params if getattr(p, "hidden", False)}
        config = next((p for p in cmd.params if p.name == "config"), None)
        if config is None:
            assert not hidden, (path, hidden)
            continue
        with_config += 1
        named = config.help.split("by name (", 1)[1].split(":", 1)[0].split(", ")
        assert {n.replace("-", "_") for n in named} == hidden, path
    assert with_config == 4  # train, adapt, pretrain, odometry train


def test_config_sets_expert_options_and_the_command_line_wins(tiny_wh, capsys, tmp_path, monkeypatch):
    """Bugs: the file's table read for another command (or not at all), its values not converted as the
    command line's (a string where a number belongs), a nested table ([odometry.train]) not found, the file
    winning over what the user typed."""
    import placerec.odometry.lidar as lidar
    import placerec.training.train as train_mod

    seen = {}
    monkeypatch.setattr(train_mod, "train", lambda manifest, out, spec, optim, aug, **kw: seen.update(
        spec=spec, optim=optim, aug=aug))
    monkeypatch.setattr(lidar, "train_odometry", lambda sequences, out, spec, optim, **kw: seen.update(
        odo=spec, odo_optim=optim))
    cfg = tmp_path / "expert.toml"
    cfg.write_text('[train]\nmax-yaw = 30\nlighting = false\ninit_stages = 2\n\n'
                   '[odometry.train]\nconv = "4,4,8,8"\ngaps = "1"\nalign = false\n')
    man = tiny_wh / "manifest.csv"
    args = ["train", man, "--task", "classify", "--init", "imagenet", "--model", "efficientnet_lite0",
            "--out", tmp_path / "c.pt", "--config", cfg]
    assert main_rc(*args) == 0, capsys.readouterr()
    aug, spec = seen["aug"], seen["spec"]
    assert aug.max_yaw_deg == 30.0 and isinstance(aug.max_yaw_deg, float)
    assert aug.brightness == 0.0 and aug.blur > 0  # lighting off from the file, blur left at its default
    assert spec.init_stages == 2
    assert main_rc(*args, "--max-yaw", "5") == 0
    assert seen["aug"].max_yaw_deg == 5.0 and seen["aug"].brightness == 0.0  # the command line wins
    assert main_rc(*args[:-2]) == 0
    assert seen["aug"].max_yaw_deg is None and seen["aug"].brightness > 0  # no file: the defaults
    assert main_rc("odometry", "train", man, "--out", tmp_path / "o.pt", "--config", cfg) == 0, capsys.readouterr()
    assert seen["odo"].conv == (4, 4, 8, 8) and seen["odo"].gaps == (1,) and seen["odo"].align is False


@pytest.mark.parametrize("text, words", [
    ("[train]\nepochs = 3\n", ["sets epochs", "pass it there", "max-yaw"]),
    ("[train]\nmax-yaw = \"lots\"\n", ["max-yaw = 'lots'", "number"]),
    ("[adapt]\ngroups = 4\n", ["no [train] table", "max-yaw"]),
    ("[train\n", ["not a TOML file", "under [train]"]),
    (None, ["expert.toml", "No such file"]),
    # from a new user's pass: each of these was taken silently
    ("[trian]\nmax-yaw = 3\n[train]\nmax-yaw = 2\n", ["no command reads [trian]", "[odometry.train]"]),
    ("[train]\nmax-yaw = 20\nmax_yaw = 40\n", ["max-yaw twice"]),
    ("[train]\nlighting = \"no\"\n", ["a switch", "true or false"]),
    ("[train]\n", ["[train] is empty"]),
    ("twice", ["--config given 2 times"]),
    ("[train]\nval-fraction = 2\n", ["--val-fraction must lie in [0, 1)", "is set in --config"]),
])
def test_a_bad_config_is_one_line_naming_the_file(tiny_wh, capsys, tmp_path, text, words):
    cfg = tmp_path / "expert.toml"
    twice = text == "twice"
    if text is not None:
        cfg.write_text("[train]\nmax-yaw = 3\n" if twice else text)
    rc, out = cli(capsys, "train", tiny_wh / "manifest.csv", "--task", "classify", "--out", tmp_path / "c.pt",
                  "--config", cfg, *(["--config", cfg] if twice else []), "--workers", "0")
    errors = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert rc == 2 and len(errors) == 1 and "Traceback" not in out, out
    assert all(w in errors[0] for w in ["expert.toml", *words]), errors[0]
    assert not (tmp_path / "c.pt").exists()


def test_an_option_typed_on_the_command_line_is_not_blamed_on_the_config(tiny_wh, capsys, tmp_path):
    cfg = tmp_path / "expert.toml"
    cfg.write_text("[train]\nval-fraction = 2\n")
    rc, out = cli(capsys, "train", tiny_wh / "manifest.csv", "--task", "classify", "--out", tmp_path / "c.pt",
                  "--config", cfg, "--val-fraction", "3", "--workers", "0")
    assert rc == 2 and "got 3.0" in out and "expert.toml" not in out, out


def test_reference_lists_every_expert_option_with_its_table():
    """Bug: an option hidden from --help that docs/REFERENCE.md does not describe (its type and default are
    then nowhere a user looks)."""
    import re

    text = (Path(__file__).parents[1] / "docs" / "REFERENCE.md").read_text()
    listed: dict[str, set[str]] = {}
    table = None
    for line in text.splitlines():
        m = re.match(r"\| `\[([a-z.]+)\]` \|", line)
        if m:
            table = m.group(1)
            listed[table] = set()
        elif table and (o := re.match(r"\| `([a-z-]+)` \|", line)):
            listed[table].add(o.group(1).replace("-", "_"))
        elif not line.startswith("|"):
            table = None
    paths = {"train": "train", "adapt": "adapt", "pretrain": "pretrain run", "odometry.train": "odometry train"}
    commands = _commands()
    for name, path in paths.items():
        hidden = {p.name for p in commands[path].params if getattr(p, "hidden", False)}
        assert listed.get(name) == hidden, (name, listed.get(name), hidden)
