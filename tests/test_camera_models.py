"""Camera models: detection on one real image of each kind, what each model's network input is,
yaw per model (augmentation and test-time rotations), and the command line with each."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest
from placerec.data.omni import (
    CameraGeometry,
    ModelOnly,
    detect_camera,
    input_mask,
    rotate_about_centre,
    to_input,
    turn_input,
    yaw_matrix,
)
from placerec.inference.build import QUERY_ROTATIONS
from placerec.inference.localizer import rotated_views

DATA = Path(__file__).parent / "data"
KINDS = {"fisheye_fau.jpg": "circle", "frame_fau.jpg": "frame", "mirror_lab.jpg": "catadioptric",
         "equirect_fau.jpg": "equirect", "chelsea.jpg": "perspective"}


@pytest.mark.parametrize("name", sorted(KINDS))
def test_detection_picks_the_model_of_each_real_image_and_says_why(name: str) -> None:
    geo, why = detect_camera(cv2.imread(str(DATA / name)))
    assert geo.model == KINDS[name], why
    assert why.startswith(KINDS[name] + ":")
    if name == "mirror_lab.jpg":  # the README's OCamCalib figures: centre ~(974, 546), radii 600 / 235
        assert abs(geo.cx - 974) < 15 and abs(geo.cy - 546) < 20
        assert 540 < geo.r_outer < 640 and 200 < geo.r_inner < 290
    if name == "frame_fau.jpg":  # cut from the 1088 px circle of radius ~540 reduced by 2: radius ~270
        assert abs(geo.r_outer - 270) < 10 and geo.r_outer > geo.height / 2


def test_a_circle_cut_by_the_edges_is_fitted_to_the_black_corners() -> None:
    """A fisheye whose circle runs past two or four edges (only the corners black) is a frame lens,
    its circle fitted to the corners' arcs, the same circle in every crop and in a mirrored crop; a
    crop with no black corner at all stays a perspective image."""
    img = cv2.imread(str(DATA / "fisheye_fau.jpg"))  # circle radius ~540 about (543.5, 543.5)
    full, _ = detect_camera(img)
    centres = []
    for w, h in ((900, 700), (1000, 750), (1088, 700), (1088, 600)):  # four edges cut; top and bottom only
        x0, y0 = 544 - w // 2, 544 - h // 2
        crop = img[y0:y0 + h, x0:x0 + w]
        geo, why = detect_camera(crop)
        assert geo.model == "frame" and "corners" in why, why
        tol = 0.015 * full.r_outer  # the two estimates (whole circle, corner arcs) agree within 1%
        assert abs(geo.cx - (full.cx - x0)) < tol and abs(geo.cy - (full.cy - y0)) < tol
        assert abs(geo.r_outer - full.r_outer) < tol
        mirrored, _ = detect_camera(crop[:, ::-1].copy())
        assert abs((w - 1 - mirrored.cx) - geo.cx) < 2 and abs(mirrored.r_outer - geo.r_outer) < 2
        centres.append((geo.cx + x0, geo.cy + y0, geo.r_outer))
    assert np.ptp(np.array(centres), axis=0).max() < 2  # one circle, whatever the crop
    geo, why = detect_camera(img[244:844, 144:944])  # 800 x 600: the circle covers the whole frame
    assert geo.model == "perspective", why


def test_a_forced_model_is_kept_and_its_circle_measured() -> None:
    img = cv2.imread(str(DATA / "fisheye_fau.jpg"))
    geo, why = detect_camera(img, "frame")
    assert geo.model == "frame" and abs(geo.r_outer - 540) < 10 and "given" in why
    geo, _ = detect_camera(img, "perspective")
    assert geo.model == "perspective" and (geo.width, geo.height) == (1088, 1088)


def _frame_geo(turn: str = "rotate") -> CameraGeometry:
    """A lens circle cut by a 4:3 frame; by default declared to look up (camera.json ``"yaw": "rotate"``), as the
    yaw tests need: the model alone is taken to look forward."""
    return CameraGeometry(cx=272.0, cy=203.5, r_outer=272.0, width=544, height=408, model="frame", turn=turn)


def test_frame_input_is_the_whole_frame_black_only_outside_the_circle() -> None:
    img = cv2.imread(str(DATA / "frame_fau.jpg"))
    geo, s = _frame_geo(), 64
    out = to_input(img, geo, s)
    # brute force: every input pixel's centre in frame pixels, inside the circle or not
    want = np.zeros((s, s), dtype=bool)
    for v in range(s):
        for u in range(s):
            x, y = (u + 0.5) * 544 / s - 0.5, (v + 0.5) * 408 / s - 0.5
            want[v, u] = np.hypot(x - geo.cx, y - geo.cy) <= geo.r_outer
    assert (input_mask(geo, s) == want).all()
    assert (out[~want] == 0).all()
    plain = cv2.resize(img, (s, s), interpolation=cv2.INTER_AREA)
    assert (out[want] == plain[want]).all()  # inside the circle: the frame itself, not a crop of it
    assert want[0].any() and want[-1].any()  # the top and bottom rows are scene (the circle is cut there)
    # the circle model of the same frame pads the cut parts black and loses the corners' layout
    circ = to_input(img, CameraGeometry(cx=geo.cx, cy=geo.cy, r_outer=geo.r_outer, width=544, height=408), s)
    assert (circ[:4] == 0).all()


@pytest.mark.parametrize("name", ["equirect_fau.jpg", "chelsea.jpg"])
def test_whole_frame_models_are_a_plain_resize(name: str) -> None:
    img = cv2.imread(str(DATA / name))
    geo, _ = detect_camera(img)
    assert input_mask(geo, 48) is None
    assert (to_input(img, geo, 48) == cv2.resize(img, (48, 48), interpolation=cv2.INTER_AREA)).all()


def test_equirect_yaw_is_a_circular_shift_in_augmentation_and_rotations() -> None:
    img = cv2.imread(str(DATA / "equirect_fau.jpg"))
    geo = CameraGeometry.whole_frame("equirect", 512, 256)
    x = to_input(img, geo, 64)
    assert (turn_input(x, geo, 90.0) == np.roll(x, 16, axis=1)).all()
    assert (turn_input(x, geo, -45.0) == np.roll(x, -8, axis=1)).all()
    t = torch.from_numpy(x.transpose(2, 0, 1)[None].astype(np.float32))
    views = rotated_views(t, 4, geo)
    for i, v in enumerate(views):
        assert torch.equal(v, torch.roll(t, 16 * i, dims=3))
    # averaging over the views is the same for the panorama turned by a quarter: the point of it
    turned = torch.roll(t, 16, dims=3)
    assert torch.allclose(sum(rotated_views(turned, 4, geo)), sum(views))


def test_frame_yaw_rotates_about_the_circle_centre_in_frame_pixels() -> None:
    geo, s = _frame_geo(), 64
    sx, sy = s / geo.width, s / geo.height
    m = yaw_matrix(geo, s, 30.0)
    rng = np.random.default_rng(0)
    for _ in range(20):  # a frame point keeps its distance from the circle's centre, in frame pixels
        p = rng.uniform(0, [geo.width, geo.height])
        q_in = m @ np.r_[(p[0] + 0.5) * sx - 0.5, (p[1] + 0.5) * sy - 0.5, 1.0]
        q = np.array([(q_in[0] + 0.5) / sx - 0.5, (q_in[1] + 0.5) / sy - 0.5])
        assert np.hypot(*(q - [geo.cx, geo.cy])) == pytest.approx(np.hypot(*(p - [geo.cx, geo.cy])), rel=1e-9)
        ang = np.degrees(np.arctan2(-(q[1] - geo.cy), q[0] - geo.cx) - np.arctan2(-(p[1] - geo.cy), p[0] - geo.cx))
        assert (ang - 30.0 + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)  # counter-clockwise on screen
    square = CameraGeometry(cx=31.5, cy=31.5, r_outer=40.0, width=64, height=64, model="frame")
    assert np.allclose(yaw_matrix(square, 64, 30.0), cv2.getRotationMatrix2D((31.5, 31.5), 30.0, 1.0))


def test_test_time_rotations_of_a_frame_input_match_the_augmentations_yaw() -> None:
    """The torch path (rotated_views) and the OpenCV path (turn_input) turn a frame input alike,
    with the same relation of sign as for a circle input."""
    img = cv2.GaussianBlur(cv2.imread(str(DATA / "frame_fau.jpg")), (0, 0), 3)
    s = 96
    circle = CameraGeometry(cx=47.5, cy=47.5, r_outer=48.0, width=96, height=96)
    sq = cv2.resize(img, (s, s), interpolation=cv2.INTER_AREA)
    t_sq = torch.from_numpy(sq.transpose(2, 0, 1)[None].astype(np.float32))
    view = rotated_views(t_sq, 4, circle)[1][0].numpy().transpose(1, 2, 0)
    def off(g: int) -> float:
        return float(np.abs(view - rotate_about_centre(sq, g * 90.0).astype(np.float32))[20:-20, 20:-20].mean())

    sign = min((1, -1), key=off)
    geo = _frame_geo()
    x = to_input(img, geo, s)
    t = torch.from_numpy(x.transpose(2, 0, 1)[None].astype(np.float32))
    got = rotated_views(t, 8, geo)[1][0].numpy().transpose(1, 2, 0)
    want = turn_input(x, geo, sign * 45.0).astype(np.float32)
    inner = input_mask(geo, s) & cv2.erode(input_mask(geo, s).astype(np.uint8), np.ones((9, 9))).astype(bool)
    assert np.abs(got - want)[inner].mean() < 4.0  # bilinear both ways; the wrong direction gives ~25
    assert np.abs(got - turn_input(x, geo, -sign * 45.0))[inner].mean() > 8.0


def test_a_perspective_camera_has_no_yaw() -> None:
    geo = CameraGeometry.whole_frame("perspective", 451, 300)
    x = to_input(cv2.imread(str(DATA / "chelsea.jpg")), geo, 32)
    assert (turn_input(x, geo, 40.0) == x).all()
    with pytest.raises(OptionError, match="perspective camera does not turn"):
        rotated_views(torch.zeros(1, 3, 32, 32), 4, geo)


def test_geometry_spec_and_old_files() -> None:
    assert CameraGeometry.parse("CIRCLE").model == "circle" and CameraGeometry.parse("fisheye").model == "circle"
    assert CameraGeometry.parse("Frame:10,10,20").model == "frame"
    assert isinstance(CameraGeometry.parse("frame"), ModelOnly)
    assert CameraGeometry.parse("frame:272,203,272").model == "frame"
    assert CameraGeometry.parse("974,546,600,235").model == "catadioptric"
    assert CameraGeometry.parse("64,64,60").model == "circle"
    for bad in ("equirect:1,2,3", "fish:1,2,3", "1,2"):
        with pytest.raises(OptionError):
            CameraGeometry.parse(bad)
    for old in ("fisheye", "unknown"):  # what placerec wrote before camera models
        assert CameraGeometry.from_dict({"cx": 1, "cy": 1, "r_outer": 2, "model": old}).model == "circle"
    with pytest.raises(PlacerecError, match="unknown model"):
        CameraGeometry.from_dict({"cx": 1, "cy": 1, "r_outer": 2, "model": "pinhole"})


def _manifest(tmp_path: Path, images: list[np.ndarray], name: str = "m.csv") -> Path:
    rows = []
    for i, im in enumerate(images):
        cv2.imwrite(str(tmp_path / f"im{i}.jpg"), im)
        rows.append({"path": f"im{i}.jpg", "x": float(i), "y": 0.0, "cell": str(i)})
    with (tmp_path / name).open("w", newline="") as fh:
        w = csv.DictWriter(fh, ["path", "x", "y", "cell"])
        w.writeheader()
        w.writerows(rows)
    return tmp_path / name


def test_resolve_geometry_detects_the_model_over_the_data_set_and_logs_why(tmp_path: Path,
                                                                           caplog: pytest.LogCaptureFixture) -> None:
    img = cv2.imread(str(DATA / "frame_fau.jpg"))
    m = read_manifest(_manifest(tmp_path, [np.roll(img, 5 * i, axis=1) for i in range(4)]))
    with caplog.at_level("INFO"):
        geo = resolve_geometry(m)
    assert geo.model == "frame" and "cut by the frame" in caplog.text
    forced = resolve_geometry(m, CameraGeometry.parse("circle"))
    assert forced.model == "circle" and abs(forced.r_outer - geo.r_outer) < 5
    caplog.clear()
    with caplog.at_level("INFO"):
        resolve_geometry(m, CameraGeometry.parse("equirect"))  # 4:3 frames given as a 2:1 panorama: said
        resolve_geometry(m, CameraGeometry.parse("catadioptric"))  # a fisheye has no camera reflection
    assert "a 360-degree panorama is 2:1" in caplog.text and "no camera reflection" in caplog.text
    assert "overrides it" not in caplog.text  # the model was given: no hint to give it
    shifted = np.zeros_like(img)
    shifted[:, 60:] = img[:, :-60]  # the same lens 60 px to the right: two cameras in one data set
    caplog.clear()
    with caplog.at_level("WARNING"):
        resolve_geometry(read_manifest(_manifest(tmp_path, [img, shifted] * 2, "two.csv")))
    assert "circles disagree by up to" in caplog.text


def test_mixed_frame_sizes_warn_only_where_the_size_matters(tmp_path: Path,
                                                             caplog: pytest.LogCaptureFixture) -> None:
    """A perspective frame is resized whole, so photos of several sizes are one camera (a new user's set of
    phone photos was warned 'using the most common, 960x540'); fisheye frames of two sizes are not."""
    photo = cv2.imread(str(DATA / "chelsea.jpg"))
    photos = [photo, cv2.resize(photo, (photo.shape[1] // 2, photo.shape[0] // 2))] * 3
    with caplog.at_level("INFO"):
        geo = resolve_geometry(read_manifest(_manifest(tmp_path, photos, "photos.csv")))
    assert geo.model == "perspective"
    assert "resized whole" in caplog.text and not [r for r in caplog.records if r.levelname == "WARNING"]
    lens = cv2.imread(str(DATA / "fisheye_fau.jpg"))
    # photos that each look like another lens (dark backgrounds): no camera wins, so none is imposed (bug: the
    # first of a three-way tie, a circle, whose frame size then refused every photo of another size)
    odd = [cv2.resize(cv2.imread(str(DATA / n)), (400, 300)) for n in ("frame_fau.jpg", "mirror_lab.jpg")]
    caplog.clear()
    with caplog.at_level("WARNING"):
        geo = resolve_geometry(read_manifest(_manifest(tmp_path, [*odd, photo[:300, :400]], "odd.csv")))
    assert geo.model == "perspective" and "disagree on the camera" in caplog.text, caplog.text
    mirrors = resolve_geometry(read_manifest(_manifest(tmp_path, [odd[1], odd[1], photo[:300, :400]], "two.csv")))
    assert mirrors.model == "catadioptric"  # two of three: a camera most images show is kept
    caplog.clear()
    with caplog.at_level("WARNING"):
        resolve_geometry(read_manifest(_manifest(tmp_path, [lens, lens[:, :-40]] * 3, "lenses.csv")))
    assert "frame sizes; using the most common among the 5 probed" in caplog.text


def test_an_index_of_panoramas_detects_them_answers_and_refuses_another_frame_size(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from placerec.cli.main import main

    pano = cv2.imread(str(DATA / "equirect_fau.jpg"))
    rng = np.random.default_rng(0)
    refs = []
    for i in range(6):  # six "places": the panorama with different blocks painted over
        im = pano.copy()
        im[130:250, 80 * i:80 * i + 70] = rng.integers(0, 255, 3)
        refs.append(im)
    man = _manifest(tmp_path, refs)
    with pytest.raises(SystemExit) as e:
        main(["index", "build", str(man), "--out", str(tmp_path / "idx"), "--size", "64", "--quiet", "--no-cache"])
    assert e.value.code in (0, None)
    meta = json.loads((tmp_path / "idx" / "meta.json").read_text())
    assert meta["geometry"]["model"] == "equirect" and meta["geometry"]["width"] == 512
    qdir = tmp_path / "q"
    qdir.mkdir()
    brighter = np.clip(refs[3] * 1.08 + 3, 0, 255).astype(np.uint8)
    cv2.imwrite(str(qdir / "again.jpg"), brighter)  # place 3 seen again, another exposure
    with pytest.raises(SystemExit) as e:
        main(["query", str(tmp_path / "idx"), str(qdir / "again.jpg"), "--json", "--k", "1"])
    out = capsys.readouterr().out
    assert '"cell": "3"' in out
    with pytest.raises(SystemExit):  # a model without numbers: the geometry is detected on the query itself
        main(["query", str(tmp_path / "idx"), str(qdir / "again.jpg"), "--json", "--k", "1", "--geometry", "equirect"])
    assert '"cell": "3"' in capsys.readouterr().out
    cv2.imwrite(str(qdir / "other.jpg"), cv2.imread(str(DATA / "frame_fau.jpg")))
    with pytest.raises(SystemExit) as e:
        main(["query", str(tmp_path / "idx"), str(qdir / "other.jpg")])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "544x408" in err and "512x256" in err and "Traceback" not in err
    (qdir / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    batch = [str(qdir / n) for n in ("other.jpg", "again.jpg", "broken.jpg")]
    with pytest.raises(SystemExit) as e:  # one bad image stops the batch, naming it
        main(["query", str(tmp_path / "idx"), *batch, "--json", "--k", "1"])
    assert e.value.code == 1 and capsys.readouterr().out == ""
    with pytest.raises(SystemExit) as e:  # --skip-bad: the good one answered, the others named in warnings
        main(["query", str(tmp_path / "idx"), *batch, "--json", "--k", "1", "--skip-bad"])
    cap = capsys.readouterr()
    answers = [json.loads(line) for line in cap.out.splitlines()]
    assert e.value.code in (0, None) and [a["query"] for a in answers] == [batch[1]]
    assert answers[0]["answer"]["label"] == "3"
    assert "other.jpg" in cap.err and "broken.jpg" in cap.err


def test_the_pretext_cuts_patches_around_a_circle_and_refuses_images_without_one() -> None:
    from placerec.training.pretrain import pretext_geometry

    assert pretext_geometry(_frame_geo(), "drives").model == "circle"  # the square around the cut circle
    mirror = CameraGeometry(cx=974, cy=546, r_outer=600, r_inner=235, model="catadioptric")
    assert pretext_geometry(mirror, "drives") == mirror
    for model in ("equirect", "perspective"):
        with pytest.raises(OptionError, match=f"drives: .* images are {model}"):
            pretext_geometry(CameraGeometry.whole_frame(model, 512, 256), "drives")


def test_serve_matches_a_perspective_camera_at_one_rotation_as_track_does(tmp_path: Path) -> None:
    """``serve --rotations 8`` on a perspective camera answers each frame as it is (like ``track``),
    instead of stopping at rotated_views' error."""
    import io

    from placerec.apps.serve import Server
    from placerec.apps.targets import open_localizer
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    img = cv2.imread(str(DATA / "chelsea.jpg"))
    man = _manifest(tmp_path, [img, cv2.flip(img, 1), img[::-1].copy()])
    opts = EmbedOptions(workers=0, cache_dir=None)
    build_index(man, tmp_path / "idx", model="resnet18", weights="random", input_size=32, options=opts,
                geometry=CameraGeometry.whole_frame("perspective", img.shape[1], img.shape[0]))
    loc = open_localizer(tmp_path / "idx", k=2, options=opts)
    answers = []
    for rotations in (1, 8):
        out = io.StringIO()
        Server(loc, rotations=rotations).run([str(tmp_path / "im1.jpg")], out)
        answers.append(json.loads(out.getvalue()))
    assert "error" not in answers[1], answers[1]
    assert answers[1]["answer"] == answers[0]["answer"] and answers[1]["answer"]["label"] == "1"


def test_the_yaw_follows_the_camera_and_camera_json_overrides_it(tmp_path: Path) -> None:
    """Bug caught (issue #41): a forward-looking lens matched at four turns of itself (each extra view a chance of
    a false match), a turn searched for a perspective frame, or camera.json's yaw ignored or not written back."""
    assert CameraGeometry.whole_frame("equirect", 512, 256).yaw == "shift"
    assert CameraGeometry.whole_frame("perspective", 64, 32).yaw == "none"
    assert CameraGeometry(cx=50, cy=50, r_outer=50).yaw == "rotate"  # an image circle: taken to look up
    frame = _frame_geo(turn="")
    assert frame.yaw == "none" and "looking forward" in frame.yaw_reason() and "camera.json" in frame.yaw_reason()
    up = _frame_geo()
    assert up.yaw == "rotate" and up.to_dict()["yaw"] == "rotate" and "yaw" not in frame.to_dict()
    assert CameraGeometry.from_dict(up.to_dict()) == up
    assert CameraGeometry.from_dict({**frame.to_dict(), "yaw": "none"}).to_dict() == frame.to_dict()  # the default
    with pytest.raises(PlacerecError, match="does not fit the circle model"):
        CameraGeometry(cx=50, cy=50, r_outer=50, turn="shift")
    with pytest.raises(ValueError, match="yaw"):
        CameraGeometry.from_dict({**frame.to_dict(), "yaw": "sideways"})
    (tmp_path / "camera.json").write_text(json.dumps({**frame.to_dict(), "yaw": "sideways"}))
    with pytest.raises(PlacerecError, match="not a valid camera.json"):
        from placerec.data.omni import load_camera_json

        load_camera_json(tmp_path / "camera.json")


def test_a_frame_lens_index_matches_queries_unturned_unless_camera_json_says_it_looks_up(tmp_path: Path) -> None:
    """Bug caught: the index's rotations not following the camera's yaw (4 turns of a forward lens), or an
    upward frame lens declared in camera.json still matched once."""
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    img = cv2.imread(str(DATA / "frame_fau.jpg"))
    man = _manifest(tmp_path, [np.roll(img, 20 * i, axis=1) for i in range(3)])
    opts = EmbedOptions(workers=0, cache_dir=None)
    forward = build_index(man, tmp_path / "fwd", model="resnet18", weights="random", input_size=32, options=opts)
    assert forward.meta["geometry"]["model"] == "frame" and forward.meta["rotations"] == 1
    geo = CameraGeometry.from_dict(forward.meta["geometry"])
    (tmp_path / "camera.json").write_text(json.dumps({**geo.to_dict(), "yaw": "rotate"}))
    up = build_index(man, tmp_path / "up", model="resnet18", weights="random", input_size=32, options=opts)
    assert up.meta["rotations"] == QUERY_ROTATIONS and up.meta["geometry"]["yaw"] == "rotate"


def test_a_two_to_one_frame_is_a_panorama_only_if_its_edges_meet() -> None:
    """Bug caught (issue #41): Nordland's 64x32 train frames were taken for 360-degree panoramas by their aspect
    alone, and every query was then matched at four 'turns' that are really shifts of a forward view."""
    pano = cv2.imread(str(DATA / "equirect_fau.jpg"))
    rng = np.random.default_rng(0)
    scene = cv2.resize(rng.integers(0, 255, (16, 32, 3), dtype=np.uint8), (512, 256), interpolation=cv2.INTER_CUBIC)
    assert detect_camera(np.roll(pano, 100, axis=1))[0].model == "equirect"
    for img in (scene[:, ::-1], cv2.resize(cv2.imread(str(DATA / "chelsea.jpg")), (128, 64))):
        geo, why = detect_camera(img)
        assert geo.model == "perspective", why


def test_perspective_frames_of_several_sizes_index_together(tmp_path: Path) -> None:
    """Bug caught: a folder of ordinary photos from several cameras (the GardensPoint-style triplets of the real
    suite) refused because one frame size was taken for the camera's, though the whole frame is resized."""
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    cat = cv2.imread(str(DATA / "chelsea.jpg"))
    man = _manifest(tmp_path, [cat, cv2.resize(cat, (300, 200)), cv2.resize(cat, (451, 300))[:, ::-1], cat[:60]])
    idx = build_index(man, tmp_path / "idx", model="resnet18", weights="random", input_size=32,
                      options=EmbedOptions(workers=0, cache_dir=None))
    assert len(idx) == 4 and idx.meta["geometry"]["model"] == "perspective"
    # a new user's find: a frame shorter than the probed ones was refused as a circle whose centre lay outside it
    from placerec.inference.query import IndexLocalizer

    cv2.imwrite(str(tmp_path / "short.jpg"), cat[100:140])
    answer = IndexLocalizer(tmp_path / "idx", k=1, options=EmbedOptions(workers=0)).query([tmp_path / "short.jpg"])
    assert answer[0].answer.label is not None


def test_a_camera_json_of_a_model_and_a_yaw_alone_is_measured_and_keeps_the_yaw(tmp_path: Path) -> None:
    """Bug caught (a new user's pass): camera.json {"model": "frame", "yaw": "rotate"} refused with Python's
    'missing 3 required positional arguments', a bad yaw refused without naming camera.json."""
    img = cv2.imread(str(DATA / "frame_fau.jpg"))
    man = _manifest(tmp_path, [img, np.roll(img, 9, axis=1)])
    (tmp_path / "camera.json").write_text(json.dumps({"model": "frame", "yaw": "rotate"}))
    geo = resolve_geometry(read_manifest(man))
    assert geo.model == "frame" and geo.yaw == "rotate" and abs(geo.r_outer - 272) < 15
    (tmp_path / "camera.json").write_text(json.dumps({"model": "frame", "yaw": "shift"}))
    with pytest.raises(PlacerecError, match=r"camera.json: not a valid camera.json \(yaw 'shift' does not fit"):
        resolve_geometry(read_manifest(man))


def test_queries_from_a_camera_that_does_not_turn_are_matched_once_on_an_index_that_turns(tmp_path: Path) -> None:
    """Bug caught (a new user's pass): an index built with yaw rotate, evaluated on queries whose camera.json
    says yaw none, refused with '--rotations 4: this camera does not turn' (an option never given)."""
    from placerec.evaluation.evaluate import evaluate_index
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    img = cv2.imread(str(DATA / "fisheye_fau.jpg"))
    refs = tmp_path / "refs"
    refs.mkdir()
    man = _manifest(refs, [rotate_about_centre(img, 30.0 * i) for i in range(3)])
    (refs / "camera.json").write_text(json.dumps(detect_camera(img)[0].to_dict()))  # a circle: it turns
    opts = EmbedOptions(workers=0, cache_dir=None)
    idx = build_index(man, tmp_path / "idx", model="resnet18", weights="random", input_size=32, options=opts)
    assert idx.meta["rotations"] == QUERY_ROTATIONS
    qdir = tmp_path / "q"
    qdir.mkdir()
    qman = _manifest(qdir, [rotate_about_centre(img, 30.0)])
    (qdir / "camera.json").write_text(json.dumps({**idx.meta["geometry"], "yaw": "none"}))
    rep = evaluate_index(tmp_path / "idx", qman, options=opts, latency_samples=0)
    assert rep["config"]["rotations"] == 1 and rep["queries"] == 1
