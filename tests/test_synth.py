import csv
import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest
from cli_run import CliRunner
from conftest import TINY

from placerec.cli.main import app
from placerec.data.grid import FOOT, cell_id
from placerec.data.omni import detect_geometry, read_image
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene, render_dataset


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_same_seed_gives_byte_identical_data(tmp_path):
    cfg = replace(TINY, rows=3)
    a = render_dataset(tmp_path / "a", cfg, sweeps=2, unlabelled=3, workers=1)
    b = render_dataset(tmp_path / "b", cfg, sweeps=2, unlabelled=3, workers=2)
    assert _digest(a) == _digest(b)
    c = render_dataset(tmp_path / "c", replace(cfg, seed=cfg.seed + 1), sweeps=2, unlabelled=3)
    assert _digest(a) != _digest(c)


def test_manifest_layout_and_labels(tiny_wh):
    rows = list(csv.DictReader((tiny_wh / "manifest.csv").open()))
    assert list(rows[0]) == ["path", "x", "y", "heading", "cell", "section", "sweep", "split", "aisle"]
    assert len(rows) == 3 * 8 * 3
    assert {r["split"] for r in rows if r["sweep"] == "2"} == {"test"}
    assert {r["split"] for r in rows if r["sweep"] != "2"} == {"train"}
    grid = TINY.grid()
    ids = cell_id(np.array([float(r["x"]) for r in rows]), np.array([float(r["y"]) for r in rows]), grid)
    assert ids.tolist() == [r["cell"] for r in rows]  # the same cell-id function as everywhere
    assert len({r["cell"] for r in rows}) == 24
    cam = json.loads((tiny_wh / "camera.json").read_text())
    assert cam["model"] == "circle" and cam["width"] == 64
    assert (tiny_wh / "unlabelled" / "manifest.csv").is_file() and (tiny_wh / "README.txt").is_file()


def test_default_grid_is_the_thesis_aisle():
    cfg = SceneConfig()
    assert cfg.cols * cfg.rows == 438
    assert abs(cfg.width - 1.8288) < 1e-9 and abs(cfg.length - 22.2504) < 1e-9
    assert cfg.grid().cell_size == FOOT and cfg.cols == 6  # 6 x 73 cells of 1 ft, ids "ix_iy"


def _corr(a, b):
    a = a.astype(np.float64).ravel()
    b = b.astype(np.float64).ravel()
    return np.corrcoef(a, b)[0, 1]


def test_neighbours_look_more_alike_than_distant_cells_and_days_differ():
    sc = WarehouseScene(SceneConfig(size=96))
    x = 0.75
    base = sc.render(x, 5.0, 0, 0)
    near = sc.render(x, 5.0 + 0.3048, 0, 0)
    far = sc.render(x, 15.0, 0, 0)
    assert _corr(base, near) > _corr(base, far) + 0.1
    other_day = sc.render(x, 5.0, 0, 4)
    assert np.abs(base.astype(int) - other_day.astype(int)).mean() > 2
    assert _corr(base, other_day) > _corr(base, far)


def test_image_circle_and_camera_geometry():
    for cam in ("fisheye", "catadioptric"):
        for seed, (x, y, heading) in enumerate([(0.9, 6.0, 0.0), (0.2, 1.0, 40.0), (1.6, 20.0, 200.0)]):
            sc = WarehouseScene(SceneConfig(size=128, camera=cam, seed=seed))
            img = sc.render(x, y, heading, seed, np.random.default_rng(0))
            g = sc.geometry
            yy, xx = np.mgrid[0:128, 0:128]
            outside = np.hypot(xx - g.cx, yy - g.cy) > g.r_outer + 1
            assert img[outside].max() == 0  # nothing outside the image circle
            det = detect_geometry(img)
            assert abs(det.cx - g.cx) < 3 and abs(det.cy - g.cy) < 3 and abs(det.r_outer - g.r_outer) < 4


def test_ceiling_in_the_centre_of_the_fisheye():
    sc = WarehouseScene(SceneConfig(size=64))
    d = sc.rays.reshape(64, 64, 3)
    assert d[32, 32, 2] > 0.99  # the centre looks straight up
    assert d[32, 1, 2] < 0  # the rim looks below the horizon (235 deg)


def test_turning_in_place_rotates_the_image():
    sc = WarehouseScene(SceneConfig(size=96))
    a = sc.render(0.9, 8.0, 0, 0)
    b = sc.render(0.9, 8.0, 90, 0)
    import cv2

    from placerec.data.omni import rotate_about_centre

    best = max(range(0, 360, 15), key=lambda ang: _corr(rotate_about_centre(a, ang), b))
    assert best in (90, 270)
    assert _corr(rotate_about_centre(a, best), b) > 0.8
    assert cv2 is not None


def test_cli_warehouse_and_preview(tmp_path):
    r = CliRunner().invoke(app, ["synth", "warehouse", str(tmp_path / "d"), "--sweeps", "2", "--rows", "3",
                                 "--size", "48", "--unlabelled", "2", "--sequences", "1", "--sequence-frames", "4",
                                 "--quiet"])
    assert r.exit_code == 0, r.output
    assert "36 labelled images" in r.output and "1 drives x 4 frames" in r.output  # 2 sweeps x 3 rows x 6 columns
    assert len((tmp_path / "d" / "sequences" / "manifest.csv").read_text().splitlines()) == 5
    r = CliRunner().invoke(app, ["synth", "preview", str(tmp_path / "d")])
    assert r.exit_code == 0, r.output
    img = read_image(tmp_path / "d" / "preview.png")
    assert img.shape[0] > 300 and img.shape[1] > 600
    r = CliRunner().invoke(app, ["synth", "warehouse", str(tmp_path / "e"), "--box-change", "2"])
    assert r.exit_code == 2 and "--box-change must lie in [0, 1]" in r.output


def test_look_alike_aisles_have_their_own_cells_and_sections(tmp_path):
    cfg = replace(TINY, rows=2, cols=2, aisles=2, size=48)
    out = render_dataset(tmp_path / "two", cfg, sweeps=1, unlabelled=0)
    rows = list(csv.DictReader((out / "manifest.csv").open()))
    assert len(rows) == 2 * 2 * 2
    by_aisle = {a: {r["cell"] for r in rows if r["aisle"] == a} for a in ("0", "1")}
    assert len(by_aisle["0"]) == 4 and len(by_aisle["1"]) == 4 and not by_aisle["0"] & by_aisle["1"]
    secs = {a: {r["section"] for r in rows if r["aisle"] == a} for a in ("0", "1")}
    assert not secs["0"] & secs["1"]
    xs = sorted(float(r["x"]) for r in rows if r["aisle"] == "1")
    assert xs[0] > cfg.width  # the second aisle lies beyond the first one's shelves
    a = read_image(out / "sweep_00" / "a0_r00_c0.jpg")
    b = read_image(out / "sweep_00" / "a1_r00_c0.jpg")
    assert a.shape == b.shape and not np.array_equal(a, b)  # look-alike, not identical (other boxes)


def test_unlabelled_drives_follow_the_aisle_both_ways_with_some_turns():
    import pytest

    from placerec.core.errors import PlacerecError
    from placerec.synth.warehouse import unlabelled_poses

    cfg = SceneConfig(seed=2)
    poses = unlabelled_poses(cfg, 2000)
    h = np.array([float(p["heading"]) for p in poses])
    y = np.array([float(p["y"]) for p in poses])
    dev = np.minimum(np.abs((h + 180) % 360 - 180), np.abs(h - 180))  # degrees off the aisle axis
    along = dev < 15
    forward = along & ((h < 90) | (h > 270))
    assert 0.85 < along.mean() < 0.95  # 10% turning, some of which happen to point along
    assert abs(forward.sum() / along.sum() - 0.5) < 0.05  # both directions, equal odds
    assert 3.0 < np.std(np.where(h[forward] > 180, h[forward] - 360, h[forward])) < 5.5  # yaw noise 4 deg
    turning = ~along
    assert ((y[turning] < 1.5) | (y[turning] > cfg.length - 1.5)).all()  # turns at the aisle ends
    assert y.min() < 1 and y.max() > cfg.length - 1  # the whole aisle is driven
    uni = np.array([float(p["heading"]) for p in unlabelled_poses(replace(cfg, drives="uniform"), 2000)])
    counts = np.histogram(uni, bins=8, range=(0, 360))[0]
    assert counts.min() > 180 and counts.max() < 320  # uniform: 250 per 45 deg bin
    assert (np.minimum(np.abs((uni + 180) % 360 - 180), np.abs(uni - 180)) < 15).mean() < 0.3
    with pytest.raises(PlacerecError, match="drives must be"):
        unlabelled_poses(replace(cfg, drives="random"), 3)


def test_scene_json_records_the_drives(tmp_path):
    cfg = SceneConfig(rows=4, cols=2, size=48, drives="uniform")
    out = render_dataset(tmp_path / "d", cfg, sweeps=1, unlabelled=2)
    scene = json.loads((out / "scene.json").read_text())
    assert scene["drives"] == "uniform" and "uniform" in (out / "README.txt").read_text()
    assert SceneConfig().drives == "aisle"


def test_a_kidnap_on_a_short_aisle_does_not_hang(tmp_path):
    # 3 rows = a 0.9 m aisle: no position a third of its length away from the middle
    cfg = SceneConfig(rows=3, cols=2, size=32, seed=0, kidnaps=1)
    out = render_dataset(tmp_path / "s", cfg, sweeps=1, unlabelled=0, sequences=2, sequence_frames=6)
    rows = list(csv.DictReader((out / "sequences" / "manifest.csv").open()))
    assert len(rows) == 12 and any(r["kidnap"] == "1" for r in rows)


def test_held_out_drives_are_never_on_a_reference_day():
    """Issue #44: with one sweep (no held-out sweeps) the drives were rendered on day 0, the references' own
    day (boxes and lights), so a "held-out" drive revisited the map's day. Fails if any drive's day is one a
    reference sweep was rendered on, for one sweep and for several; the unlabelled drives stay on them."""
    from placerec.synth.warehouse import drive_poses, n_test_sweeps

    for sweeps in (1, 2, 5):
        refs = set(range(sweeps - n_test_sweeps(sweeps)))
        for cfg in (SceneConfig(rows=6), SceneConfig(rows=6, queries="grid")):
            held = {p["day"] for p in drive_poses(cfg, 3, 4, sweeps)}
            assert held and not held & refs, (sweeps, cfg.queries, held)
        assert {p["day"] for p in drive_poses(SceneConfig(rows=6), 2, 4, sweeps, training_days=True)} <= refs | {0}


def test_tuning_days_are_their_own_days_and_never_trained_on(tmp_path):
    """Issue #44: defaults are chosen on tuning days and reported on test days. Fails if a tuning query or drive
    shares a day (boxes, lights) or a pose with the test sweeps or the references, if a training run could read a
    split=tune row, or if the tuning files are not the data set's own (rendering again would then refuse them,
    and --overwrite would leave them behind)."""
    from placerec.data.manifest import read_manifest
    from placerec.synth.warehouse import dataset_files, drive_poses, labelled_poses, tuning_poses

    cfg = SceneConfig(rows=4, size=48)
    labelled, tune = labelled_poses(cfg, 3), tuning_poses(cfg, 2)
    other_days = {p["_sweep"] for p in labelled}
    assert {p["split"] for p in tune} == {"tune"} and len({p["_sweep"] for p in tune}) == 2
    assert not {p["_sweep"] for p in tune} & other_days
    test_xy = {(p["x"], p["y"]) for p in labelled if p["split"] == "test"}
    assert not {(p["x"], p["y"]) for p in tune} & test_xy
    tune_drives = drive_poses(cfg, 2, 4, 3, tuning_days=2)
    assert {p["day"] for p in tune_drives} == {p["_sweep"] for p in tune}
    assert not {p["day"] for p in tune_drives} & {p["day"] for p in drive_poses(cfg, 2, 4, 3)}
    with pytest.raises(Exception, match="robot"):
        tuning_poses(replace(cfg, queries="grid"), 1)
    with pytest.raises(Exception, match="robot"):  # refused before a scene.json could claim the folder
        render_dataset(tmp_path / "grid", replace(cfg, queries="grid"), sweeps=2, unlabelled=0, tuning_days=1)
    assert not (tmp_path / "grid").exists()
    out = render_dataset(tmp_path / "wh", cfg, sweeps=3, unlabelled=0, sequences=1, sequence_frames=3, tuning_days=1)
    m = read_manifest(out / "manifest.csv")
    assert sum(r["split"] == "tune" for r in m.rows) == 24 and (out / "tune_00" / "q0000.jpg").is_file()
    assert {r["split"] for r in m.trainable().rows} == {"train"}
    assert (out / "tune_sequences" / "manifest.csv").is_file()
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert on_disk <= dataset_files(json.loads((out / "scene.json").read_text()), out)
    render_dataset(tmp_path / "wh", cfg, sweeps=3, unlabelled=0, sequences=1, sequence_frames=3, tuning_days=1)


def test_speed_jitter_varies_the_steps_and_leaves_steady_drives_alone():
    """drive_speed_jitter: the robot speeds up and slows down smoothly (steps vary from frame to frame,
    neighbouring steps alike); without it every straight step is drive_speed / drive_rate, and the
    steady drives' poses are those of a config without the field."""
    from placerec.synth.warehouse import drive_poses

    def steps(cfg):
        ps = [p for p in drive_poses(cfg, 3, 120, 4) if p["sequence"] == "seq00" and not p["kidnap"]]
        xy = np.array([[p["x"], p["y"]] for p in ps])
        turn = np.abs((np.diff([p["heading"] for p in ps]) + 180) % 360 - 180)
        return np.hypot(*np.diff(xy, axis=0).T)[turn < 1e-6]  # straight steps

    steady = SceneConfig(rows=40, drive_rate=5.0, kidnaps=0)
    s0 = steps(steady)
    assert np.allclose(s0[s0 > 0.15], 0.2, atol=2e-4)  # 1 m/s at 5 Hz (clipped steps at the lane edges aside)
    assert drive_poses(steady, 2, 50, 4) == drive_poses(replace(steady, drive_speed_jitter=0.0), 2, 50, 4)
    s1 = steps(replace(steady, drive_speed_jitter=0.3))
    assert 0.03 < s1.std() / s1.mean() < 0.5  # the speed changes...
    # ...smoothly: neighbouring steps differ by 0.76x the mean deviation here (AR(1), 0.9); independent ones 1.4x
    assert np.abs(np.diff(s1)).mean() < 1.0 * np.abs(s1 - s1.mean()).mean()
    same = replace(steady, drive_speed_jitter=0.3)
    assert drive_poses(same, 2, 50, 4) == drive_poses(same, 2, 50, 4)


def test_held_out_queries_are_robot_revisits_not_the_reference_grid():
    """The default held-out sweeps (queries="robot") sit between the grid points, face both ways along
    the aisle (and any way when turning) and are rendered on days of their own; "grid" keeps the old
    near-duplicate sweeps. Fails if the queries fall back onto the grid, all face one way, or share
    the reference days."""
    from placerec.data.grid import FOOT
    from placerec.synth.scene import QUERY_DAY
    from placerec.synth.warehouse import labelled_poses

    cfg = SceneConfig(seed=4)
    poses = labelled_poses(cfg, 11)
    test = [p for p in poses if p["split"] == "test"]
    train = [p for p in poses if p["split"] == "train"]
    assert len(test) == 3 * 438 and len(train) == 8 * 438
    assert {p["_sweep"] for p in test} == {QUERY_DAY + s for s in (8, 9, 10)}
    assert all(str(p["path"]).split("/")[1].startswith("q") for p in test)
    qxy = np.array([[p["x"], p["y"]] for p in test], dtype=float)
    grid = np.array([[p["x"], p["y"]] for p in train if p["sweep"] == 0], dtype=float)
    d = np.sqrt(((qxy[:, None] - grid[None]) ** 2).sum(2)).min(1)
    assert np.median(d) > 0.25 * FOOT and d.max() > 0.45 * FOOT  # between grid points, up to half a cell and more
    assert qxy[:, 0].min() < 0.3 and qxy[:, 0].max() > cfg.width - 0.3  # across the whole aisle
    h = np.array([p["heading"] for p in test], dtype=float)
    off_axis = np.minimum(np.abs((h + 180) % 360 - 180), np.abs(h - 180))
    back = np.abs(h - 180) < 30
    assert 0.35 < back.mean() < 0.5  # both driving directions
    assert 0.05 < (off_axis > 30).mean() < 0.2  # and turns (query_turns 0.15; some turns point along)
    tilts = np.array([p["_query"]["tilt"] for p in test])
    assert 1.0 < tilts.std() < 2.0 and np.abs(tilts).max() <= 3.0
    old = labelled_poses(replace(cfg, queries="grid"), 11)
    assert [p for p in old if p["split"] == "train"] == train  # the references do not change
    old_test = [p for p in old if p["split"] == "test"]
    assert {p["_sweep"] for p in old_test} == {8, 9, 10} and "_query" not in old_test[0]


def test_a_query_day_switches_off_a_bank_of_lights():
    from placerec.synth.scene import QUERY_DAY
    from placerec.synth.warehouse import lights_on

    cfg = SceneConfig(seed=1, lights_off=0.0)
    n = len(lights_on(cfg, 0, 0))
    bank = int(round(cfg.query_light_bank * n))
    assert lights_on(cfg, 3, 0).all()  # a reference day: no light off with lights_off=0
    for day in range(QUERY_DAY, QUERY_DAY + 4):
        on = lights_on(cfg, day, 0)
        runs = np.diff(np.flatnonzero(np.diff(np.r_[1, on.astype(int), 1])))[::2]  # lengths of runs of off
        assert (~on).sum() == bank and runs.max() == bank  # one bank, in a row
    assert lights_on(replace(cfg, queries="grid"), QUERY_DAY, 0).all()


def test_tilt_and_height_change_the_view_a_little():
    scene = WarehouseScene(SceneConfig(rows=8, cols=3, size=64, seed=3))
    base = scene.render(0.45, 1.2, 0.0, 0).astype(float)
    tilted = scene.render(0.45, 1.2, 0.0, 0, tilt=(2.0, 0.0)).astype(float)
    lower = scene.render(0.45, 1.2, 0.0, 0, dz=-0.04).astype(float)
    far = scene.render(0.45, 1.8, 0.0, 0).astype(float)
    for near in (tilted, lower):
        assert 0 < np.abs(near - base).mean() < np.abs(far - base).mean()  # changed, less than 0.6 m of travel


def test_scene_json_and_readme_record_the_query_settings(tmp_path):
    out = render_dataset(tmp_path / "d", SceneConfig(rows=4, cols=2, size=48), sweeps=2, unlabelled=0, sequences=0)
    scene = json.loads((out / "scene.json").read_text())
    assert scene["queries"] == "robot" and scene["query_turns"] == 0.15 and scene["query_light_bank"] == 0.25
    rows = list(csv.DictReader((out / "manifest.csv").open()))
    test = [r for r in rows if r["split"] == "test"]
    assert len(test) == 8 and all((out / r["path"]).is_file() for r in test)
    assert "robot" in (out / "README.txt").read_text()


def test_a_bad_choice_is_refused_before_anything_is_written(tmp_path):
    """A --drives or --queries that names no kind of data set was refused only after scene.json (complete
    false) was written, so the corrected re-run was refused as 'other settings'; now the config refuses it."""
    from placerec.cli.main import main

    for opt in ("--drives", "--queries"):
        with pytest.raises(SystemExit) as e:
            main(["synth", "warehouse", str(tmp_path / "d"), opt, "foo", "--sweeps", "2", "--size", "32", "-q"])
        assert e.value.code == 2
        assert not (tmp_path / "d").exists()
