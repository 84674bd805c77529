"""A heading in every answer: the compass's sign and wrap-around on rendered and real images, and the
heading that query, evaluate and track report."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.io import write_json
from placerec.data.manifest import write_manifest
from placerec.data.omni import CameraGeometry, turn_input
from placerec.inference import heading as compass
from placerec.synth.cameras import CAMERAS
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene

DATA = Path(__file__).parent / "data"
SCENE = SceneConfig(rows=8, cols=3, size=128, seed=3)


@pytest.fixture(scope="module")
def turned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One place rendered facing 350 degrees (the reference) and, from the same spot, facing 20, 80, 170 and
    300 degrees (queries), noise-free, with the camera geometry."""
    out = tmp_path_factory.mktemp("turned")
    scene = WarehouseScene(SCENE)
    rows = []
    for name, h in (("ref", 350.0), ("q020", 20.0), ("q080", 80.0), ("q170", 170.0), ("q300", 300.0)):
        cv2.imwrite(str(out / f"{name}.png"), scene.render(0.45, 1.05, h, 0))
        rows.append({"path": f"{name}.png", "x": 0.45, "y": 1.05, "heading": h, "cell": "0_3"})
    write_manifest(out / "refs.csv", rows[:1], ["path", "x", "y", "heading", "cell"])
    write_manifest(out / "queries.csv", rows[1:], ["path", "x", "y", "heading", "cell"])
    write_json(out / "camera.json", CAMERAS[SCENE.camera]().geometry(SCENE.size).to_dict())
    return out


def test_the_compass_finds_a_turn_of_a_real_fisheye_and_of_an_equirectangular_image() -> None:
    """turn_input(query, r) looks like the reference: the compass must return r, not -r, and wrap at 360."""
    img = cv2.resize(cv2.imread(str(DATA / "fisheye_fau.jpg")), (256, 256))
    geo = CameraGeometry(cx=127.5, cy=127.5, r_outer=127.0)
    ref = compass.polar(img, geo)
    for r in (30.0, 135.0, 350.0, 0.7):
        q = turn_input(img, geo, -r)  # the query is the reference turned back by r
        turn, conf = compass.relative_yaw(compass.polar(q, geo), ref)
        assert compass.angle_error(turn, r) < 1.0, (r, turn)
        assert conf > 0.9
    eq = cv2.imread(str(DATA / "equirect_fau.jpg"))
    g = CameraGeometry.whole_frame("equirect", eq.shape[1], eq.shape[0])
    q = np.roll(eq, -int(round(50 / 360 * eq.shape[1])), axis=1)  # turn_input's shift, by -50 degrees
    assert compass.angle_error(compass.relative_yaw(compass.polar(q, g), compass.polar(eq, g))[0], 50.0) < 1.5
    assert compass.polar(eq, CameraGeometry.whole_frame("perspective", eq.shape[1], eq.shape[0])) is None


def test_heading_of_wraps_and_is_relative_without_a_reference_heading() -> None:
    h = compass.heading_of(350.0, 330.0, 0.9)  # the query turned by +330 looks like a reference at 350
    assert h.heading == pytest.approx(20.0) and not h.relative
    r = compass.heading_of(None, 90.0, 0.5)
    assert r.heading == pytest.approx(270.0) and r.relative
    assert compass.angle_error(np.array([359.0, 10.0]), np.array([1.0, 350.0])).tolist() == [2.0, 20.0]


def test_query_answers_carry_the_heading_of_rendered_turns(turned: Path, tmp_path: Path) -> None:
    """Rendered at 20, 80, 170 and 300 degrees against a reference at 350: the answer's heading is the
    rendered one (sign: a compass read the wrong way round gives 320, 260, 170, 40; wrap: 350 + 30 = 20)."""
    r = CliRunner().invoke(app, ["index", "build", str(turned / "refs.csv"), "--out", str(tmp_path / "idx"),
                                 "--model", "resnet18", "--weights", "random", "--size", "64", "--workers", "0",
                                 "--no-cache", "--quiet"])
    assert r.exit_code == 0, r.output
    qs = sorted(turned.glob("q*.png"))
    r = CliRunner().invoke(app, ["query", str(tmp_path / "idx"), *map(str, qs), "--json", "--k", "1"])
    assert r.exit_code == 0, r.output
    answers = [json.loads(line)["answer"] for line in r.output.strip().splitlines()]
    for q, a in zip(qs, answers):
        want = float(q.stem[1:])
        assert compass.angle_error(a["heading"], want) < 5.0, (q.name, a)
        assert 0.3 < a["heading_confidence"] <= 1.0 and "heading_relative" not in a


def test_evaluate_reports_the_heading_error(turned: Path, tmp_path: Path) -> None:
    from placerec.evaluation.evaluate import evaluate_index
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    opts = EmbedOptions(workers=0, cache_dir=None)
    build_index(turned / "refs.csv", tmp_path / "idx", model="resnet18", weights="random", input_size=64, options=opts)
    rep = evaluate_index(tmp_path / "idx", turned / "queries.csv", options=opts, latency_samples=1, k=1)
    assert rep["heading"]["queries"] == 4 and rep["heading"]["median_deg"] < 5.0
    assert "heading" in rep["latency"]
