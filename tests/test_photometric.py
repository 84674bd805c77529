"""The photometric side of preprocessing (``--photometric``): the spec grammar, what each treatment
does to a real image, and that an index records its treatment and applies it to its queries."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.errors import OptionError
from placerec.data import photometric as pm
from placerec.data.omni import normalise

DATA = Path(__file__).parent / "data"
LITE0 = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))


@pytest.fixture(scope="module")
def real() -> np.ndarray:
    """The real fisheye frame at 96 px, black outside its image circle (as the network's input is)."""
    img = cv2.resize(cv2.imread(str(DATA / "fisheye_fau.jpg")), (96, 96), interpolation=cv2.INTER_AREA)
    yy, xx = np.mgrid[0:96, 0:96]
    img[np.hypot(xx - 47.5, yy - 47.5) > 47] = 0
    return img


def test_specs_read_in_order_and_are_recorded_in_one_spelling() -> None:
    assert pm.parse("clahe+imagenet") == (("clahe",), "imagenet")
    assert pm.parse("gamma") == (("gamma",), "model")
    assert pm.canonical("CLAHE+model") == "clahe" and pm.canonical("") == "model"
    for bad in ("imagenet+clahe", "model+imagenet", "clahe+clahe", "contrast"):  # order, two norms, twice, unknown
        with pytest.raises(OptionError, match="--photometric"):
            pm.parse(bad)


def test_model_is_the_plain_normalisation_it_always_was(real: np.ndarray) -> None:
    rgb = real[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    want = ((rgb - 0.5) / 0.5).transpose(2, 0, 1)
    assert np.array_equal(normalise(real, *LITE0), want)
    assert np.array_equal(normalise(real, *LITE0, "model"), want)


def test_standardise_removes_gain_and_white_balance_but_model_does_not(real: np.ndarray) -> None:
    """A camera that exposes at 40% and tints blue: per-image standardisation sees the same scene
    (to the rounding of the darker image); the model's own normalisation does not."""
    dim = np.clip(real.astype(np.float32) * np.array([0.5, 0.4, 0.35]), 0, 255).round().astype(np.uint8)
    dim[real.max(axis=2) == 0] = 0
    scene = real.max(axis=2) > 0
    for spec, close in (("standardise", True), ("model", False)):
        a, b = pm.apply(real, spec, *LITE0), pm.apply(dim, spec, *LITE0)
        err = float(np.abs(a - b)[:, scene].mean())
        assert (err < 0.08) == close, (spec, err)
    s = pm.apply(real, "standardise", *LITE0)
    assert np.allclose(s[:, scene].mean(1), 0, atol=1e-4) and np.allclose(s[:, scene].std(1), 1, atol=1e-3)
    assert (s[:, ~scene] == 0).all()  # the mask stays at the mean, not at a brightness of its own


def test_gamma_takes_a_dark_image_to_mid_grey_and_clahe_raises_its_contrast(real: np.ndarray) -> None:
    dark = (real.astype(np.float32) * 0.5).round().astype(np.uint8)
    scene = real.max(axis=2) > 0
    grey = lambda im: cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)[scene].astype(np.float64)  # noqa: E731
    lifted = pm.tone(dark, ("gamma",), scene)
    # the mean's gamma lifts the mean of the pixels to a little under mid-grey (the curve is concave)
    assert grey(dark).mean() < 40 and 100 < grey(lifted).mean() <= 128
    black = (real.astype(np.float32) * 0.05).round().astype(np.uint8)  # gamma is bounded: noise is not amplified
    assert grey(pm.tone(black, ("gamma",), scene)).max() <= 255 * (grey(black).max() / 255) ** pm.GAMMA_RANGE[0] + 1
    assert grey(pm.tone(dark, ("clahe",), scene)).std() > 1.5 * grey(dark).std()
    assert (pm.tone(dark, ("clahe",), scene)[~scene] == 0).all()


def test_an_index_records_its_treatment_and_applies_it_to_its_queries(tiny_wh: Path, tmp_path: Path) -> None:
    """The reference images queried against an index built with standardise find themselves at
    distance ~0: the queries got the same treatment (a query path that skipped it would not)."""
    from placerec.apps.targets import open_localizer
    from placerec.data.manifest import read_manifest
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    opts = EmbedOptions(workers=0, cache_dir=None)
    kw = dict(model="efficientnet_lite0", input_size=32, split="train", options=opts)
    a = build_index(tiny_wh / "manifest.csv", tmp_path / "std", photometric="standardise", **kw)
    b = build_index(tiny_wh / "manifest.csv", tmp_path / "model", **kw)  # the default
    assert a.meta["model"]["config"]["photometric"] == "standardise"
    assert b.meta["model"]["config"]["photometric"] == "model"
    assert a.meta["model"]["digest"] != b.meta["model"]["digest"]  # its own cache entries and features
    files = read_manifest(tiny_wh / "manifest.csv").split("train").files[:4]
    for idx in ("std", "model"):
        loc = open_localizer(tmp_path / idx, k=1, options=opts)
        with loc.single_view():
            res = loc.query(files)
        assert all(r.neighbors[0]["distance"] < 1e-3 and r.neighbors[0]["path"] == str(f) for r, f in zip(res, files))


def test_the_cli_takes_photometric_for_names_and_refuses_it_for_a_checkpoint(tiny_wh: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["index", "build", str(tiny_wh / "manifest.csv"), "--out", str(tmp_path / "i"),
                                 "--model", "efficientnet_lite0", "--size", "32", "--photometric", "gamma+standardise",
                                 "--workers", "0", "--split", "train", "--no-cache", "--quiet"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "i" / "meta.json").read_text())
    assert meta["model"]["config"]["photometric"] == "gamma+standardise"
    r = CliRunner().invoke(app, ["index", "build", str(tiny_wh / "manifest.csv"), "--out", str(tmp_path / "j"),
                                 "--model", "efficientnet_lite0", "--photometric", "imagenet+gamma", "--quiet"])
    assert r.exit_code != 0 and "--photometric" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "j").exists()
    ckpt = tmp_path / "emb.pt"
    from placerec.models.embedder import build_embedder, save_checkpoint

    save_checkpoint(ckpt, build_embedder("resnet18", "random", input_size=32))
    r = CliRunner().invoke(app, ["index", "build", str(tiny_wh / "manifest.csv"), "--out", str(tmp_path / "k"),
                                 "--model", str(ckpt), "--photometric", "standardise", "--quiet"])
    assert r.exit_code != 0 and "checkpoint" in r.output and "photometric" in r.output


def test_earlier_indexes_keep_their_digest() -> None:
    """An embedder recorded before the field existed (no 'photometric' in its config) rebuilds to the
    same digest: adding a field with its old meaning as the default must not orphan every index."""
    from dataclasses import asdict

    from placerec.models.embedder import EmbedderConfig, build_embedder, state_digest

    emb = build_embedder("resnet18", "random", input_size=32)
    old = {k: v for k, v in asdict(emb.config).items() if k != "photometric"}
    assert state_digest(EmbedderConfig.from_dict(old), emb.state_dict()) == state_digest(emb.config, emb.state_dict())
    std = EmbedderConfig.from_dict({**old, "photometric": "standardise"})
    assert state_digest(std, emb.state_dict()) != state_digest(emb.config, emb.state_dict())
