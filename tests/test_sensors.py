"""Other sensors: the synthetic UWB / 60 GHz / LiDAR readings against their geometry, manifest parsing,
sensor dropout, and sensor models that learn on held-out rows and fuse what each sensor alone lacks."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from placerec.core.errors import PlacerecError
from placerec.data.manifest import read_manifest
from placerec.models.sensors import sensor_dropout
from placerec.sensors.data import radio_values
from placerec.sensors.query import evaluate_sensors
from placerec.sensors.training import SensorModel, SensorSpec, train_sensors
from placerec.synth import sensors as ss
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene, render_dataset
from placerec.training.trainer import OptimConfig

CFG = SceneConfig(rows=8, cols=3, size=64, seed=3, sensors="camera,uwb,mmwave,lidar", lidar_bins=90)


def write_rows(path: Path, rows: list[dict], fields: dict | list | None = None) -> None:
    """A CSV of ``rows``, its columns ``fields`` (or the first row's keys)."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields or rows[0]))
        w.writeheader()
        w.writerows(rows)


@pytest.fixture(scope="module")
def sens_wh(tmp_path_factory):
    return render_dataset(tmp_path_factory.mktemp("sens"), CFG, sweeps=2, unlabelled=0)


def test_uwb_reports_the_nearest_anchors_with_their_distances(sens_wh):
    man = read_manifest(sens_wh / "manifest.csv")
    v = radio_values(man, "uwb")
    scene = WarehouseScene(CFG)
    anchors = ss.uwb_anchors(CFG, scene.x_range, scene.y_range)
    assert v.shape == (48, ss.UWB_SLOTS) and np.isnan(v[:, CFG.uwb_anchors:]).all()  # slots 28..31 unused
    have = np.isfinite(v)
    assert (have.sum(1) <= CFG.uwb_best).all() and have.sum() > 0.9 * CFG.uwb_best * len(v)  # ~5% dropouts
    near = []
    for i, r in enumerate(man.rows):
        tag = np.array([float(r["x"]), float(r["y"]), CFG.uwb_height])
        d = np.linalg.norm(anchors - tag, axis=1)
        got = np.flatnonzero(have[i])
        err = v[i, got] - d[got]
        assert (err > -5 * CFG.uwb_noise).all() and (err < 3.0).all()  # noise, plus multipath only upwards
        near += [g in set(np.argsort(d)[:6].tolist()) for g in got]
    assert np.mean(near) > 0.8  # the shortest readings come from near anchors (multipath reorders a few)


def test_radio_days_take_anchors_down_and_bodies_block_links(sens_wh):
    """Issue #44: the radios' readings had no day (position plus noise), so they held up on robot revisits
    only because nothing about a site's day reached them. Fails if an anchor that is down is heard that day,
    if the outage is the same every day, if a blocked link is not biased (UWB) or attenuated (60 GHz), if the
    readings still depend on the day with every effect off, or if scene.json lacks a value or its reason."""
    scene = WarehouseScene(CFG)
    ua, ma = ss.uwb_anchors(CFG, scene.x_range, scene.y_range), ss.mmwave_anchors(CFG, scene.x_range, scene.y_range)
    rng = np.random.default_rng(0)
    xy = np.stack([rng.uniform(0.3, CFG.width - 0.3, 60), rng.uniform(0.3, CFG.length - 0.3, 60)], 1)

    def readings(cfg, day, kind):
        f, a = (ss.uwb_reading, ua) if kind == "uwb" else (ss.mmwave_reading, ma)
        return np.array([f(cfg, a, x, y, np.random.default_rng([i, 91]), day, np.random.default_rng([i, 93]))
                         for i, (x, y) in enumerate(xy)])

    often = replace(CFG, radio_outage=0.3)
    downs = []
    for day in (0, 1, 1005):
        for kind, stream, n in (("uwb", 94, len(ua)), ("mmwave", 95, len(ma))):
            down, _ = ss.day_effects(often, n, stream, day, None)
            assert down.any() and np.isnan(readings(often, day, kind)[:, :n][:, down]).all(), (day, kind)
            downs.append(tuple(down))
    assert len(set(downs[0::2])) > 1  # another day, other anchors down
    calm = replace(CFG, radio_outage=0.0, radio_blocking=0.0, mmwave_day_shadowing=0.0)
    for kind in ("uwb", "mmwave"):
        assert np.array_equal(readings(calm, 0, kind), readings(calm, 1005, kind), equal_nan=True)
    jammed = replace(calm, radio_blocking=1.0)  # every link through a body
    a, b = readings(calm, 0, "mmwave"), readings(jammed, 0, "mmwave")
    both = np.isfinite(a) & np.isfinite(b)
    assert both.sum() > 50 and np.allclose(b[both] - a[both], -CFG.mmwave_body_loss, atol=0.11)
    tags = np.concatenate([xy, np.full((len(xy), 1), CFG.uwb_height)], 1)
    dist = np.linalg.norm(ua[None] - tags[:, None], axis=2)

    def bias(v):
        return np.nanmean(v[:, : len(ua)] - dist)

    assert bias(readings(jammed, 0, "uwb")) > bias(readings(calm, 0, "uwb")) + 0.15  # mean 0.3 m, added
    scene_json = json.loads((sens_wh / "scene.json").read_text())
    reasons = scene_json["radio_day_reasons"]
    assert set(reasons) == {"radio_outage", "radio_blocking", "uwb_body_bias", "mmwave_body_loss",
                            "mmwave_day_shadowing"} and all(k in scene_json and reasons[k] for k in reasons)


def test_mmwave_falls_with_distance_and_shelves():
    scene = WarehouseScene(CFG)
    aps = ss.mmwave_anchors(CFG, scene.x_range, scene.y_range)
    rng = np.random.default_rng(0)
    xs, ys = rng.uniform(0.1, CFG.width - 0.1, 200), rng.uniform(0.1, CFG.length - 0.1, 200)
    rssi = np.array([ss.mmwave_reading(CFG, aps, x, y, rng) for x, y in zip(xs, ys)])
    d = np.linalg.norm(aps[None, :, :2] - np.stack([xs, ys], 1)[:, None, :], axis=2)
    ok = np.isfinite(rssi)
    assert ok.mean() > 0.3 and (rssi[ok] >= CFG.mmwave_floor).all()
    assert np.corrcoef(np.log10(d[ok]), rssi[ok])[0, 1] < -0.3
    tag = np.array([[CFG.width / 2, CFG.length / 2, 1.0]])
    far = np.array([[-CFG.shelf_depth - 1.0, CFG.length / 2, 1.0]])  # behind the left shelf
    along = tag + [0.0, 0.5, 0.0]
    assert ss.shelves_crossed(CFG, tag, far)[0, 0] == 1 and ss.shelves_crossed(CFG, tag, along)[0, 0] == 0


def test_ray_cast_against_analytic_distances():
    o = np.array([0.0, 0.0, 1.0])
    el = np.deg2rad(-15)
    d = np.array([[np.cos(el), 0, np.sin(el)], [1, 0, 0], [0, -1, 0], [0, 0, 1]])
    room = (-50.0, 50.0, -20.0, 20.0, 0.0, 10.0)
    t, _, what = ss.cast(o, d, np.zeros((0, 6)), np.zeros(0), room)
    assert np.allclose(t, [1 / np.sin(-el), 50, 20, 9]) and what.tolist() == [-1, -3, -3, -2]
    box = np.array([[3.0, 4.0, -1.0, 1.0, 0.0, 2.0]])
    t, rf, what = ss.cast(o, d, box, np.array([0.9]), room)
    # the -15 degree ray meets the box's near face at x = 3, z = 1 - 3 tan 15 = 0.20 (inside 0..2)
    assert np.isclose(t[0], 3 / np.cos(el)) and np.isclose(t[1], 3.0) and what[:2].tolist() == [0, 0]
    assert np.isclose(rf[1], 0.9) and t[2] == 20


def _cast_every_ray_against_every_box(origin, dirs, boxes):
    """The brute-force reference: each ray's slab test against every box, nearest hit, first box on ties."""
    d = np.where(np.abs(dirs) < 1e-9, 1e-9, dirs).astype(np.float32)
    inv = 1.0 / d
    lo = (boxes[:, 0::2] - origin).astype(np.float32)[None]
    hi = (boxes[:, 1::2] - origin).astype(np.float32)[None]
    t1, t2 = lo * inv[:, None, :], hi * inv[:, None, :]
    tmin, tmax = np.minimum(t1, t2).max(axis=2), np.maximum(t1, t2).min(axis=2)
    tb = np.where((tmax >= np.maximum(tmin, 0)) & (tmin > 1e-6), tmin, np.float32(np.inf))
    best = np.argmin(tb, axis=1)
    return tb[np.arange(len(dirs)), best].astype(np.float64), best


def test_ray_cast_culled_by_azimuth_matches_every_ray_against_every_box():
    """cast tests a box only against the rays in its azimuth span: bit for bit the brute force, for boxes
    all around (spans across the -180/180 degree cut), above and below the sensor, touching it, and for
    rays in every direction."""
    rng = np.random.default_rng(7)
    room = (-30.0, 30.0, -30.0, 30.0, 0.0, 12.0)
    for trial in range(30):
        origin = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0.5, 3)])
        c = rng.uniform(-12, 12, (40, 3))
        c[:, 2] = rng.uniform(0, 8, 40)
        size = rng.uniform(0.2, 4, (40, 3))
        boxes = np.stack([c[:, 0], c[:, 0] + size[:, 0], c[:, 1], c[:, 1] + size[:, 1], c[:, 2],
                          c[:, 2] + size[:, 2]], 1)
        boxes[0] = [origin[0] - 1, origin[0] + 1, origin[1] - 1, origin[1] + 1, origin[2] + 1, origin[2] + 2]  # above
        boxes[1] = [origin[0] - 5, origin[0] - 2, -0.5 + origin[1], 0.5 + origin[1], 0, 4]  # straddles +-180 deg
        boxes[2] = [origin[0], origin[0] + 2, origin[1] - 1, origin[1] + 1, 0, 4]  # the sensor on its face
        dirs = rng.normal(size=(3000, 3)) if trial % 2 else ss.lidar_rays(CFG).reshape(-1, 3)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        t, _, what = ss.cast(origin, dirs, boxes, np.full(len(boxes), 0.5), room)
        ref_t, ref_box = _cast_every_ray_against_every_box(origin, dirs, boxes)
        room_t = _room_exit(origin, dirs, room)
        box = room_t >= ref_t  # the box is nearer than the walls, floor and ceiling (cast's rule)
        assert box.sum() > 0.2 * len(dirs) and np.array_equal(t, np.where(box, ref_t, room_t))
        assert np.array_equal(what >= 0, box) and np.array_equal(what[box], ref_box[box])


def _room_exit(origin, dirs, room):
    r = np.array(room)
    with np.errstate(divide="ignore", invalid="ignore"):
        walls = np.where(dirs > 0, (r[1::2] - origin) / dirs, (r[0::2] - origin) / dirs)
    return np.where(np.isfinite(walls) & (walls > 0), walls, np.inf).min(1)


def test_lidar_sweeps_see_the_shelves_and_the_days_boxes(sens_wh):
    man = read_manifest(sens_wh / "manifest.csv")
    r0 = man.rows[4]
    z = np.load(sens_wh / r0["lidar"])
    rng_img, pts = z["range"], z["points"]
    assert rng_img.shape == (16, 90) and pts.shape[1] == 4 and len(pts) == int((rng_img > 0).sum())
    # a point is its range along its ray in the sensor frame
    rays = ss.lidar_rays(CFG).reshape(-1, 3)[rng_img.reshape(-1) > 0]
    assert np.allclose(pts[:, :3], rays * rng_img.reshape(-1)[rng_img.reshape(-1) > 0][:, None], atol=1e-4)
    # across the aisle (azimuth 90 deg = left of a robot heading along it), level: the left shelf face or
    # deeper into the shelf, never nearer than the face
    # level beams (el -1/+1 deg) towards -x (the left shelf face at x = 0): the face, or deeper into the shelf
    x, h = float(r0["x"]), float(r0["heading"])
    az = (np.arange(90) + 0.5) * 4.0
    # azimuth 0 is forward, (-sin h, cos h): the map angle of azimuth az is h + 90 + az
    i = int(np.argmin(np.abs((h + 90.0 + az - 180.0 + 180.0) % 360.0 - 180.0)))
    level = rng_img[7:9, i]
    level = level[level > 0] * abs(np.cos(np.deg2rad(h + 90.0 + az[i])))
    assert len(level) and (level > x - 0.1).all() and (level < x + CFG.shelf_depth + 0.3).all()
    b0, _ = ss.solid_boxes(CFG, 0)
    b1, _ = ss.solid_boxes(CFG, 1)
    assert len(b0) != len(b1) or not np.allclose(b0, b1)  # boxes move between days


def test_radio_columns_bad_values_are_one_line_errors(tmp_path):
    p = tmp_path / "m.csv"
    for body, msg in (("a.jpg,1;2;3\nb.jpg,1;2;3\nc.jpg,1;2\n", "line 4 .*has 2 fields, most rows' 3"),
                      ("a.jpg,1;x;3\n", "line 2 .*uwb field 2"),
                      ("a.jpg,1;inf;3\n", "field 2 is inf")):
        p.write_text("path,uwb\n" + body)
        with pytest.raises(PlacerecError, match=msg):
            radio_values(read_manifest(p, images=False), "uwb")
    p.write_text("path,other\na.jpg,1\n")
    with pytest.raises(PlacerecError, match="no 'uwb' column"):
        radio_values(read_manifest(p, images=False), "uwb")


def test_sensor_dropout_never_drops_every_present_sensor():
    g = torch.Generator().manual_seed(0)
    present = torch.rand(5000, 3, generator=g) < 0.8
    out = sensor_dropout(present, 0.5, g)
    assert not (out & ~present).any()  # an absent sensor stays absent
    assert (out.any(1) == present.any(1)).all()  # at least one kept where any was there
    rate = 1 - out[present].float().mean()
    assert 0.3 < rate < 0.5  # about half dropped, fewer where all would go


def test_radio_readings_are_hidden_at_random_in_training_only():
    """READING_DROPOUT: in training a tenth of the present readings reach the network as missing (bugs: hidden at
    query time too, so answers change from call to call; a missing reading made present; no dropout at all)."""
    from placerec.models.sensors import READING_DROPOUT, RadioEncoder

    torch.manual_seed(0)
    enc = RadioEncoder(8, 5.0, 5.0)
    x = torch.rand(4000, 8) * 10
    x[:, 0] = float("nan")
    seen = []
    enc.net[0].register_forward_hook(lambda m, inp, out: seen.append(inp[0][:, 8:].clone()))
    enc.train()
    a, b = enc(x), enc(x)
    assert not torch.equal(a, b)
    mask = seen[0]
    assert (mask[:, 0] == 0).all()  # missing stays missing
    assert abs(float(1 - mask[:, 1:].mean()) - READING_DROPOUT) < 0.02
    enc.eval()
    assert torch.equal(enc(x), enc(x)) and (seen[-1][:, 1:] == 1).all()


def _sure_and_wrong_rows(seed: int, n: int = 800, c: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """``[n, 2, c]`` log posteriors of two members and the true places: A is right (0.6) on 70% of the rows and
    on the rest sure of a wrong place with the true one all but ruled out (1e-12, as a LiDAR sweep matched to the
    other end of an aisle); B is right (0.5) on 80% and otherwise as sure of a wrong place."""
    rng = np.random.default_rng(seed)
    y = rng.integers(c, size=n)
    other = (y + 1 + rng.integers(c - 1, size=n)) % c
    wrong = rng.random(n) < 0.3
    pa = np.full((n, c), 0.4 / (c - 1))
    pa[np.arange(n), y] = 0.6
    pa[wrong] = 1e-3 / (c - 2)
    pa[wrong, other[wrong]] = 0.999
    pa[wrong, y[wrong]] = 1e-12
    pb = np.full((n, c), 0.5 / (c - 1))
    pb[np.arange(n), np.where(rng.random(n) < 0.8, y, (y + 1 + rng.integers(c - 1, size=n)) % c)] = 0.5
    lp = np.log(np.stack([pa / pa.sum(1, keepdims=True), pb / pb.sum(1, keepdims=True)], 1))
    return torch.from_numpy(lp), torch.from_numpy(y)


def test_a_floor_bounds_the_veto_of_a_sensor_sure_of_a_wrong_place():
    """fusion_minimising_nll's floors (a robust product of experts): weighed without floors, A's rows that rule
    the true place out cost so much likelihood that A's weight falls to nothing and its right answers are lost
    with them; a floor bounds that veto, so A keeps a real weight and the fused posterior is better calibrated
    on other rows of the same kind (NLL measured: 0.68 against 1.03), never less accurate. Bugs: the floors
    never leave their start (0.018), the uniform mixed in with the wrong sign, fuse_log_probs ignoring them, a
    row without a member changing the answer."""
    import torch.nn.functional as F

    from placerec.sensors.training import fuse_log_probs, fusion_minimising_nll

    fit, fit_y = _sure_and_wrong_rows(0)
    held, held_y = _sure_and_wrong_rows(1)
    w, e = fusion_minimising_nll(fit, fit_y)
    assert e[0] > 0.3 and e[1] < 0.1 and w[0] > 0.5, (w, e)
    floored = fuse_log_probs(held, w, e)
    plain_w, none = fusion_minimising_nll(fit, fit_y, floors=False)  # weights only: the fusion before floors
    plain = fuse_log_probs(held, plain_w, none)
    assert float(plain_w[0]) < 0.05 and not none.any()  # A thrown away
    assert float(F.cross_entropy(floored, held_y)) < float(F.cross_entropy(plain, held_y)) - 0.2
    assert (floored.argmax(1) == held_y).double().mean() >= (plain.argmax(1) == held_y).double().mean()
    absent = held.clone()
    absent[:, 1] = 0  # a row without B: B's floored term is the same for every place
    assert torch.equal(fuse_log_probs(absent, w, e).argmax(1), fuse_log_probs(absent[:, :1], w[:1], e[:1]).argmax(1))


def test_a_few_tuning_rows_answered_all_right_keep_the_weights_finite():
    """12 tuning rows that both members answer right: the likelihood alone has no finite optimum (every weight
    to infinity; a new user's run reached 3.8e6 and lost half its test answers), the fit's prior keeps them a
    few units (bug: no prior, or one that vanishes with few rows), and the members stay in the answer."""
    from placerec.sensors.training import fuse_log_probs, fusion_minimising_nll

    rng = np.random.default_rng(0)
    n, c = 12, 30
    y = torch.from_numpy(rng.integers(c, size=n))
    lp = torch.from_numpy(rng.normal(size=(n, 2, c))).log_softmax(2)
    lp[torch.arange(n), :, y] += 3.0  # both right on every row
    lp = lp.log_softmax(2)
    w, e = fusion_minimising_nll(lp, y)
    assert torch.isfinite(w).all() and float(w.max()) < 20 and float(e.max()) < 0.9, (w, e)
    assert bool((fuse_log_probs(lp, w, e).argmax(1) == y).all())


def _radio_manifest(path: Path, n_per_place: int, seed: int) -> None:
    """Two radios that each see only one coordinate of a 6 x 6 grid of places (a: x, b: y), with
    missing readings: alone each can tell 6 of 36 places, together all 36."""
    rng = np.random.default_rng(seed)
    rows = []
    for s, split in ((0, "train"), (1, "train"), (2, "train"), (3, "test")):
        for cell in range(36):
            ix, iy = cell % 6, cell // 6
            for k in range(n_per_place if split == "train" else 1):
                a = ix + 0.12 * rng.normal(size=4)
                b = -60 + 3 * iy + 0.36 * rng.normal(size=3)
                a[rng.random(4) < 0.2] = np.nan
                rows.append({"path": f"s{s}_{cell}_{k}.jpg", "x": ix * 0.3, "y": iy * 0.3, "cell": cell, "split": split,
                             "uwb": ";".join("" if np.isnan(v) else f"{v:.3f}" for v in a),
                             "mmwave": ";".join(f"{v:.1f}" for v in b)})
    write_rows(path, rows)


@pytest.mark.parametrize("fusion", ["late", "early"])
def test_fusion_learns_on_held_out_rows_and_answers_with_a_sensor_missing(tmp_path, fusion):
    man = tmp_path / "radio.csv"
    _radio_manifest(man, 2, 0)
    out = tmp_path / "fused.pt"
    train_sensors(man, out, SensorSpec(sensors=("uwb", "mmwave"), drop=0.5, fusion=fusion),
                  OptimConfig(epochs=40, lr=5e-3, batch=32, optimizer="adam", seed=0))
    rep = evaluate_sensors(out, man, split="test", out_dir=tmp_path / "rep")
    c = rep["cases"]
    # chance is 1/36; each sensor alone can reach at most 1/6 (it sees one coordinate)
    assert c["all"]["accuracy"] > 0.6
    assert 0.08 < c["uwb only"]["accuracy"] <= 1 / 6 + 0.1 and 0.08 < c["mmwave only"]["accuracy"] <= 1 / 6 + 0.1
    assert c["all"]["accuracy"] > max(c["uwb only"]["accuracy"], c["mmwave only"]["accuracy"]) + 0.3
    assert (tmp_path / "rep" / "report.json").is_file()
    model = SensorModel(out)
    ans = model.predict(model.read(read_manifest(man, images=False).split("test")), ("mmwave",))
    assert set(ans["used"]) == {"mmwave"}
    from placerec.sensors.training import trained_epochs

    spec = SensorSpec(sensors=("uwb", "mmwave"), fusion=fusion)
    assert trained_epochs(out, spec) == 40  # what the demo checks before training again
    other = SensorSpec(sensors=("uwb", "mmwave"), fusion="early" if fusion == "late" else "late")
    assert trained_epochs(out, other) == 0


def test_sensor_model_files_are_checked(tmp_path, sens_wh):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(PlacerecError, match="bad.pt: not a sensor model .not a torch file at all"):
        SensorModel(bad)
    man = read_manifest(sens_wh / "manifest.csv")
    lid = sens_wh / man.rows[0]["lidar"]
    data = lid.read_bytes()
    try:
        lid.write_bytes(data[:100])
        from placerec.sensors.data import load_sensor_data

        with pytest.raises(PlacerecError, match="line 2 .*LiDAR file .* unreadable"):
            load_sensor_data(man, ("lidar",))
    finally:
        lid.write_bytes(data)


def test_resume_with_more_epochs_keeps_the_learning_rate(tmp_path):
    man = tmp_path / "radio.csv"
    _radio_manifest(man, 1, 1)
    out = tmp_path / "uwb.pt"
    spec = SensorSpec(sensors=("uwb",))
    train_sensors(man, out, spec, OptimConfig(epochs=2, lr=1e-3, batch=32, optimizer="adam"))
    train_sensors(man, out, spec, OptimConfig(epochs=4, lr=1e-3, batch=32, optimizer="adam"), resume=True)
    lrs = [float(r["lr"]) for r in csv.DictReader(out.with_suffix(".log.csv").open())]
    assert len(lrs) == 4 and set(lrs) == {1e-3}  # the first run's schedule (decay after epoch 3) is not kept


def test_resume_on_other_data_is_refused_in_one_line(tmp_path):
    """#31 newcomer pass: a sensor run resumed on another manifest ended in a size-mismatch traceback
    (other places: another classifier) or, on a copy, resumed silently; the shared resume check now
    compares the data as it does for images."""
    man, other = tmp_path / "radio.csv", tmp_path / "half.csv"
    _radio_manifest(man, 1, 1)
    rows = list(csv.DictReader(man.open()))
    write_rows(other, rows[: len(rows) // 2])
    out = tmp_path / "uwb.pt"
    spec = SensorSpec(sensors=("uwb",))
    optim = OptimConfig(epochs=1, lr=1e-3, batch=32, optimizer="adam")
    train_sensors(man, out, spec, optim)
    with pytest.raises(PlacerecError, match=r"--resume: .*uwb.last.pt was trained on .*radio.csv") as e:
        train_sensors(other, out, spec, replace(optim, epochs=2), resume=True)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("loss", ["ce", "triplet"])
def test_sensor_embedding_index_learns_and_matches_brute_force(tmp_path, loss):
    from placerec.inference.vote import vote
    from placerec.sensors.query import SensorIndex, build_sensor_index

    man = tmp_path / "radio.csv"
    _radio_manifest(man, 2, 0)
    model_path = tmp_path / "emb.pt"
    train_sensors(man, model_path, SensorSpec(sensors=("uwb", "mmwave"), task="embed", fusion="early", drop=0.5,
                                              embed_loss=loss, embed_dim=32),
                  OptimConfig(epochs=40, lr=5e-3, batch=32, optimizer="adam", seed=0))
    idx = tmp_path / "idx"
    build_sensor_index(model_path, man, idx, split="train")
    rep = evaluate_sensors(idx, man, split="test", out_dir=tmp_path / "rep", latency_samples=3)
    c = rep["cases"]
    # held-out rows (split=test) against the training rows: chance 1/36, one radio alone at most 1/6
    assert c["all"]["recall"]["1"] > 0.6 and c["all"]["accuracy"] > 0.6
    assert c["uwb only"]["recall"]["1"] <= 1 / 6 + 0.1 and c["mmwave only"]["recall"]["1"] <= 1 / 6 + 0.1
    assert {"recall_at_k.png", "confusion.png", "per_query.csv"} <= {p.name for p in (tmp_path / "rep").iterdir()}
    # the index answers as a brute-force search over the model's own embeddings, and votes on those neighbours
    model = SensorModel(model_path)
    full = read_manifest(man, images=False)
    ref = model.predict(model.read(full.split("train")))["embedding"]
    q_man = full.split("test")
    q_data = model.read(q_man)
    q = model.predict(q_data)["embedding"]
    d = ((q[:, None, :] - ref[None]) ** 2).sum(2)
    nearest = np.argsort(d, 1, kind="stable")[:, :5]
    loc = SensorIndex(idx, k=5)
    ranked = loc.answer(q_data)
    assert (ranked.ids[:, :5] == nearest).mean() > 0.97  # float ties aside
    assert np.allclose(ranked.scores[:, 0], d[np.arange(len(q)), nearest[:, 0]], atol=1e-4)
    for i in range(len(q)):
        if (ranked.ids[i, :5] == nearest[i]).all():
            a = vote(nearest[i], d[i, nearest[i]], loc.labels, loc.place_xy)
            assert ranked.answers[i].label == a.label
    # rows without readings get no answer, and the answer names the sensors it used
    q_data.present["uwb"][:2] = False
    q_data.present["mmwave"][:1] = False
    r = loc.answer(q_data)
    assert r.answers[0].unknown and r.answers[0].label is None and (r.ids[0] == -1).all()
    assert r.used[0] == "" and r.used[1] == "mmwave" and r.used[2] == "uwb+mmwave"


def test_sensor_index_refusals(tmp_path):
    from placerec.sensors.query import SensorAnswerer, build_sensor_index

    man = tmp_path / "radio.csv"
    _radio_manifest(man, 1, 1)
    cls, emb = tmp_path / "cls.pt", tmp_path / "emb.pt"
    opt = OptimConfig(epochs=1, lr=1e-3, batch=32, optimizer="adam")
    train_sensors(man, cls, SensorSpec(sensors=("uwb",)), opt)
    train_sensors(man, emb, SensorSpec(sensors=("uwb",), task="embed"), opt)
    with pytest.raises(PlacerecError, match="answers on its own"):
        build_sensor_index(cls, man, tmp_path / "i1")
    with pytest.raises(PlacerecError, match="through an index"):
        SensorAnswerer(emb)
    with pytest.raises(PlacerecError, match="--fusion early"):
        SensorSpec(sensors=("uwb", "mmwave"), task="embed", fusion="late")
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    (data_dir / "keep.txt").write_text("mine")
    with pytest.raises(PlacerecError):
        build_sensor_index(emb, man, data_dir)  # a folder of the user's is never replaced
    assert (data_dir / "keep.txt").read_text() == "mine"
    idx = tmp_path / "idx"
    build_sensor_index(emb, man, idx, split="train")
    from placerec.inference.query import IndexLocalizer

    with pytest.raises(PlacerecError, match="not of images: it answers manifests of sensor readings"):
        IndexLocalizer(idx)
    blob = idx / "sensor_model.pt"  # the model travels inside the index, checked like every index file
    blob.write_bytes(blob.read_bytes()[:-10])
    from placerec.sensors.query import SensorIndex

    with pytest.raises(PlacerecError, match="sensor_model.pt"):
        SensorIndex(idx)


def test_sensor_cli_train_build_query_evaluate_add(tmp_path):
    import json

    from cli_run import CliRunner

    from placerec.cli.main import app

    runner = CliRunner()

    def run(*args: object, code: int = 0) -> str:
        r = runner.invoke(app, [str(a) for a in args])
        assert r.exit_code == code, r.output + (repr(r.exception) if r.exception else "")
        return r.output

    man = tmp_path / "radio.csv"
    _radio_manifest(man, 2, 0)
    model, idx = tmp_path / "emb.pt", tmp_path / "idx"
    # a sensor placerec does not know is a bad option (exit status 2), not bad data (1)
    assert "unknown sonar" in run("train", man, "--task", "embed", "--sensors", "uwb,sonar", "--out", model, code=2)
    run("train", man, "--task", "embed", "--sensors", "uwb,mmwave", "--out", model, "--epochs", "3", "-q")
    assert "uwb+mmwave" in run("index", "build", man, "--model", model, "--out", idx, "--split", "train", "-q")
    info = json.loads(run("index", "info", idx, "--json"))
    assert info["references"] == 216 and info["sensors"] == "uwb+mmwave" and info["places"] == 36
    rows = list(csv.DictReader(man.open()))
    test = [r for r in rows if r["split"] == "test"][:3]
    test[1]["uwb"] = ""
    test[2]["uwb"] = test[2]["mmwave"] = ""
    q = tmp_path / "q.csv"
    write_rows(q, test, rows[0])
    out = [json.loads(line) for line in run("query", idx, q, "--json", "--k", "2").splitlines()]
    assert [o["used"] for o in out] == [["uwb", "mmwave"], ["mmwave"], []]
    assert len(out[0]["neighbors"]) == 2 and out[2]["answer"]["unknown"]
    assert "unknown place" in run("query", idx, q, "-q")
    rep = tmp_path / "rep"
    text = run("evaluate", idx, man, "--split", "test", "--out", rep, "-q", "--latency-samples", "2")
    assert "without uwb" in text and "recall@1" in text
    assert json.loads((rep / "report.json").read_text())["queries"] == 36
    # a field that is not a number: one line without --skip-bad; with it a missing reading, in the timed rows too
    # (issue #42 §2: the latency samples read their rows without --skip-bad and stopped)
    bad = tmp_path / "q_bad.csv"
    write_rows(bad, [{**test[0], "uwb": "abc;" + test[0]["uwb"].split(";", 1)[-1]}, *test[1:]], rows[0])
    assert "not a number" in run("evaluate", idx, bad, "-q", "--latency-samples", "3", code=1)
    assert "recall@1" in run("evaluate", idx, bad, "-q", "--latency-samples", "3", "--skip-bad")
    assert "added 36, now 252" in run("index", "add", idx, man, "--split", "test", "-q")
    assert "has no lidar" in run("query", idx, q, "--sensors", "lidar", code=2)
    assert "--int8 applies only to image embedders" in run("index", "build", man, "--model", model, "--out",
                                                          tmp_path / "i2", "--int8", code=2)
    err = run("track", idx, man, code=1)
    assert "not of images" in err and "Traceback" not in err
    # a classify model answers the same manifests directly, with its top classes as candidates
    cls = tmp_path / "cls.pt"
    run("train", man, "--task", "classify", "--sensors", "uwb", "--out", cls, "--epochs", "2", "-q")
    out = [json.loads(line) for line in run("query", cls, q, "--json", "--k", "3").splitlines()]
    assert len(out[0]["candidates"]) == 3 and out[0]["used"] == ["uwb"] and out[1]["answer"]["unknown"]


def test_skip_bad_readings_count_as_missing_and_never_stop_the_run(tmp_path, sens_wh):
    import shutil

    from placerec.sensors.data import load_sensor_data

    data = tmp_path / "wh"
    shutil.copytree(sens_wh, data)
    man_path = data / "manifest.csv"
    rows = list(csv.DictReader(man_path.open()))
    (data / rows[0]["lidar"]).write_bytes(b"truncated")  # a broken sweep
    rows[1]["uwb"] = rows[1]["uwb"].replace(";", ";oops", 1)  # a field that is not a number
    (data / rows[2]["path"]).write_bytes(b"")  # an empty image
    write_rows(man_path, rows)
    man = read_manifest(man_path, images=False)
    with pytest.raises(PlacerecError, match="line 2 .*unreadable"):
        load_sensor_data(man, ("lidar",))
    with pytest.raises(PlacerecError, match="line 3 .*uwb field 2"):
        load_sensor_data(man, ("uwb",))
    d = load_sensor_data(man, ("uwb", "lidar", "camera"), camera={"model": "efficientnet_lite0", "size": 64},
                         skip_bad=True)
    assert not d.present["lidar"][0] and d.present["lidar"][1:].all()
    assert not d.present["uwb"][1] and np.isnan(d.values["uwb"][1]).all() and d.present["uwb"][0]
    assert not d.present["camera"][2] and d.present["camera"][[0, 1, 3]].all()
    # a late fusion trains through them, and the answers for those rows say what they used
    out = tmp_path / "fused.pt"
    train_sensors(man_path, out, SensorSpec(sensors=("uwb", "lidar")), OptimConfig(epochs=1, batch=16),
                  skip_bad=True)
    used = SensorModel(out).predict(SensorModel(out).read(man, skip_bad=True))["used"]
    assert used[0] == "uwb" and used[1] == "lidar" and used[3] == "uwb+lidar"
    # the broken row read alone (a query, or evaluate's timed row): its LiDAR missing, not "no readable LiDAR"
    one = SensorModel(out).read(man.subset(np.array([0])), skip_bad=True)
    assert not one.present["lidar"].any() and SensorModel(out).predict(one)["used"][0] == "uwb"


def test_answers_follow_the_model_not_the_query_manifest(tmp_path, monkeypatch):
    from placerec.sensors.query import SensorAnswerer

    man = tmp_path / "radio.csv"
    _radio_manifest(man, 1, 1)
    out = tmp_path / "fused.pt"
    train_sensors(man, out, SensorSpec(sensors=("uwb", "mmwave"), fusion="early"),
                  OptimConfig(epochs=2, lr=1e-3, batch=32, optimizer="adam"))
    rows = list(csv.DictReader(man.open()))[:4]
    q = tmp_path / "q.csv"

    def write(rows_, cols):
        with q.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows_)

    loc = SensorAnswerer(out)
    # a UWB reading with another number of fields than the model's 4: one line, or missing with skip_bad
    bad = [dict(r) for r in rows]
    bad[1]["uwb"] = "1;2;3;4;5;6"
    write(bad, list(rows[0]))
    with pytest.raises(PlacerecError, match="line 3 .*uwb has 6 fields, the model's 4"):
        loc.read(read_manifest(q, images=False))
    d = loc.read(read_manifest(q, images=False), skip_bad=True)
    assert not d.present["uwb"][1] and d.present["uwb"][[0, 2, 3]].all()
    # a sensor off on every row: absent, the others answer
    off = [{**r, "uwb": ""} for r in rows]
    write(off, list(rows[0]))
    r = loc.answer(loc.read(read_manifest(q, images=False)))
    assert set(r.used) == {"mmwave"}
    # --sensors uwb: the mmwave column need not exist
    write(rows, [c for c in rows[0] if c != "mmwave"])
    with pytest.raises(PlacerecError, match="no 'mmwave' column"):
        loc.read(read_manifest(q, images=False))
    r = loc.answer(loc.read(read_manifest(q, images=False), use=("uwb",)), ("uwb",))
    assert set(r.used) == {"uwb"}
    # the camera of a query goes past the embedding cache
    import placerec.inference.embed as embed_mod

    seen = []
    monkeypatch.setattr(embed_mod, "embed_manifest",
                        lambda model, m, geo, opts, desc="": (seen.append(opts.cache_dir),
                                                              (np.zeros((len(m.rows), 4), np.float32),
                                                               np.ones(len(m.rows), bool)))[1])
    monkeypatch.setattr("placerec.data.camera.resolve_geometry", lambda m, skip_bad=False: None)
    monkeypatch.setattr("placerec.models.embedder.load_model", lambda *a, **k: None)
    from placerec.sensors.data import load_sensor_data

    load_sensor_data(read_manifest(q, images=False), ("camera",), camera={"cache": False})
    load_sensor_data(read_manifest(q, images=False), ("camera",), camera={})
    assert seen[0] is None and seen[1] is not None


def test_a_sensor_model_passed_where_an_image_model_belongs_says_what_it_is(tmp_path):
    from placerec.models.embedder import read_checkpoint

    man = tmp_path / "radio.csv"
    _radio_manifest(man, 1, 1)
    out = tmp_path / "uwb.pt"
    train_sensors(man, out, SensorSpec(sensors=("uwb",)), OptimConfig(epochs=1, batch=32))
    with pytest.raises(PlacerecError, match="not a placerec checkpoint but a sensor model"):
        read_checkpoint(out)


def test_late_fusion_is_not_outvoted_by_an_overconfident_useless_sensor(tmp_path):
    """UWB tells 12 places apart, the '60 GHz' column is pure noise: trained to overfit, the noise
    model is confidently wrong on new rows; temperature scaling on the validation rows flattens it, so
    the fusion keeps UWB's accuracy."""
    from placerec.sensors.query import evaluate_sensors

    rng = np.random.default_rng(0)
    rows = []
    for s, split in ((0, "train"), (1, "train"), (2, "train"), (3, "train"), (4, "test")):
        for cell in range(12):
            a = cell + 0.3 * rng.normal(size=2)
            b = rng.normal(size=6) * 10 - 60
            rows.append({"path": f"s{s}_{cell}.jpg", "x": cell * 0.3, "y": 0, "cell": cell, "split": split,
                         "uwb": ";".join(f"{v:.3f}" for v in a), "mmwave": ";".join(f"{v:.2f}" for v in b)})
    man = tmp_path / "m.csv"
    write_rows(man, rows)
    out = tmp_path / "late.pt"
    train_sensors(man, out, SensorSpec(sensors=("uwb", "mmwave"), val_fraction=0.25),
                  OptimConfig(epochs=60, lr=5e-3, batch=16, optimizer="adam"))
    t_uwb = SensorModel(out.with_suffix(".uwb.pt")).head["temperature"]
    t_mm = SensorModel(out.with_suffix(".mmwave.pt")).head["temperature"]
    assert t_mm > 2 * t_uwb  # the useless sensor is told to be unsure
    c = evaluate_sensors(out, man, split="test", latency_samples=0)["cases"]
    assert c["uwb only"]["accuracy"] > 0.5 and c["mmwave only"]["accuracy"] < 0.3
    assert c["all"]["accuracy"] >= c["uwb only"]["accuracy"] - 1 / 12


def test_lidar_scans_match_over_circular_shifts_exactly_and_survive_a_turn():
    """shift_distances is the brute-force minimum over every np.roll of the reference (bugs: the conjugate on
    the wrong side reverses the shift, a norm term left out); the scan descriptor is the same at every shift;
    and on rendered sweeps of the aisle, a robot turned by 90 degrees is matched to its place with the heading
    recovered, where the same range images compared as they are are not."""
    from placerec.sensors.scan import scan_descriptor, shift_distances

    rng = np.random.default_rng(0)
    refs = rng.uniform(0, 20, (5, 4, 36)).astype(np.float32)
    refs[:, :, :3] = 0  # no returns
    q = np.roll(refs[2], 7, axis=1) + rng.normal(0, 0.05, (4, 36)).astype(np.float32)
    d, s = shift_distances(q, refs)
    lq, lr = np.log1p(np.maximum(q, 0)), np.log1p(refs)
    brute = np.array([[((lq - np.roll(r, k, axis=1)) ** 2).sum() for k in range(36)] for r in lr])
    assert np.allclose(d, brute.min(1), rtol=1e-4, atol=1e-3) and (s == brute.argmin(1)).all() and s[2] == 7
    desc = scan_descriptor(np.stack([refs[2], np.roll(refs[2], 11, axis=1), refs[3]]))
    assert np.allclose(desc[0], desc[1], atol=1e-3) and not np.allclose(desc[0], desc[2], atol=1.0)

    scene = WarehouseScene(CFG)
    boxes, refl = ss.solid_boxes(CFG, 0)
    room = (*scene.x_range, *scene.y_range, 0.0, CFG.ceiling_height)
    x, ys = np.mean(scene.x_range), np.linspace(scene.y_range[0] + 0.5, scene.y_range[1] - 0.5, 10)
    sweep = np.random.default_rng(1)
    ref = np.stack([ss.lidar_sweep(CFG, boxes, refl, room, x, y, 0.0, sweep)["range"] for y in ys])
    turned = np.stack([ss.lidar_sweep(CFG, boxes, refl, room, x + 0.05, y + 0.05, 90.0, sweep)["range"] for y in ys])
    exact, heading, desc_hit, plain = 0, [], 0, 0
    dr, dq = scan_descriptor(ref), scan_descriptor(turned)
    for i in range(len(ys)):
        d, s = shift_distances(turned[i], ref)
        exact += int(d.argmin() == i)
        heading.append((-s[i] * 360 / CFG.lidar_bins) % 360)
        desc_hit += int(((dq[i] - dr) ** 2).sum(1).argmin() == i)
        plain += int(((np.log1p(turned[i]) - np.log1p(ref)) ** 2).sum((1, 2)).argmin() == i)
    # measured: exact 9/10, descriptor 10/10, as they are 0/10; the heading 88-92 deg (4 deg bins)
    assert exact >= 8 and desc_hit >= 8 and plain <= 3, (exact, desc_hit, plain)
    assert np.abs(np.array(heading) - 90).max() <= 8, heading


def test_the_scan_lidar_model_matches_held_out_sweeps_and_says_nothing_without_one(sens_wh, tmp_path):
    """train --sensors lidar --lidar-encoder scan: no network, the training sweeps as references (bugs: their
    places misaligned with them, the log range stored otherwise than the queries are read, a calibrated scale of
    0); its answers on the other day's sweeps (half facing back) beat the range-image CNN's (16.7% measured on
    this fixture), and a row without a sweep gets the uniform posterior, not a confident place."""
    man = sens_wh / "manifest.csv"
    out = train_sensors(man, tmp_path / "scan.pt", SensorSpec(sensors=("lidar",), lidar_encoder="scan"))
    assert not out.with_suffix(".last.pt").exists()  # nothing to resume: nothing trained
    rep = evaluate_sensors(out, man, split="test")
    assert rep["cases"]["all"]["accuracy"] >= 0.6, rep["cases"]["all"]  # measured 79.2% (24 queries, 72 cells)
    model = SensorModel(out)
    assert model.head["scale"] > 0 and 0.25 <= model.head["temperature"] <= 8
    m = read_manifest(man)
    data = model.read(m)
    data.present["lidar"][0] = False
    p = model.predict(data)
    k = len(model.head["classes"])
    assert p["used"][0] == "" and p["confidence"][0] == pytest.approx(1 / k) and p["used"][1] == "lidar"
    with pytest.raises(PlacerecError, match="--task classify"):
        SensorSpec(sensors=("lidar",), lidar_encoder="scan", task="embed")


def test_late_fusion_weights_fitted_on_a_tuning_day_turn_down_a_sensor_that_is_wrong_on_new_days(tmp_path, caplog):
    """The '60 GHz' fingerprint tells 12 places apart on the training days, and on every later day it is the
    fingerprint of the place 5 along (the boxes moved): its validation rows (training days) say it is right
    and sure. UWB is noisy but the same every day. Weighed by validation temperatures alone the fusion follows
    the 60 GHz and is wrong on the test day; with the tuning day's rows (split=tune, never trained on) the
    60 GHz weight falls and the fusion keeps UWB's answers."""
    from placerec.sensors.query import evaluate_sensors
    from placerec.sensors.training import combine_late, fuse_log_probs, member_log_probs, read_rows

    rng = np.random.default_rng(0)
    code = rng.normal(size=(12, 6)) * 6 - 60
    rows = []
    for s, split in ((0, "train"), (1, "train"), (2, "train"), (3, "train"), (4, "tune"), (5, "test")):
        for cell in range(12):
            for k in range(3 if split != "train" else 1):
                a = cell + 0.45 * rng.normal(size=2)
                b = code[(cell + 5) % 12 if split != "train" else cell] + 0.5 * rng.normal(size=6)
                rows.append({"path": f"s{s}_{cell}_{k}.jpg", "x": cell * 0.3, "y": 0, "cell": cell, "split": split,
                             "sweep": s, "uwb": ";".join(f"{v:.3f}" for v in a),
                             "mmwave": ";".join(f"{v:.2f}" for v in b)})
    man = tmp_path / "m.csv"
    write_rows(man, rows)
    out = tmp_path / "late.pt"
    train_sensors(man, out, SensorSpec(sensors=("uwb", "mmwave")),
                  OptimConfig(epochs=60, lr=5e-3, batch=16, optimizer="adam"))
    member = torch.load(out.with_suffix(".uwb.pt"), weights_only=False)["meta"]
    assert member["train_rows"] + member["val_rows"] == 48  # the tuning and test rows are never trained on
    fused = torch.load(out, weights_only=False)
    assert fused["calibration"]["split"] == "tune" and fused["calibration"]["rows"] == 36
    assert fused["weights"]["mmwave"] < 0.3 * fused["weights"]["uwb"]
    assert set(fused["floors"]) == {"uwb", "mmwave"} and all(0 <= v < 1 for v in fused["floors"].values())
    model = SensorModel(out)  # answers fused as the weights and floors were fitted (not weights alone)
    data = model.read(read_rows(man, ("uwb", "mmwave")).split("test"))
    w, e = (torch.tensor([d[s] for s in model.members], dtype=torch.float64) for d in (model.weights, model.floors))
    want = fuse_log_probs(torch.from_numpy(member_log_probs(model, data)), w, e).log_softmax(1).numpy()
    assert np.allclose(model.predict(data)["log_prob"], want, atol=1e-6)
    c = evaluate_sensors(out, man, split="test", latency_samples=0)["cases"]
    assert c["mmwave only"]["accuracy"] < 0.2 and c["uwb only"]["accuracy"] > 0.4
    assert c["all"]["accuracy"] >= c["uwb only"]["accuracy"] - 1 / 36
    unweighted = combine_late({s: out.with_suffix(f".{s}.pt") for s in ("uwb", "mmwave")}, tmp_path / "plain.pt")
    plain = evaluate_sensors(unweighted, man, split="test", latency_samples=0)["cases"]["all"]["accuracy"]
    assert plain < c["all"]["accuracy"] - 0.2  # what the tuning day's weights buy
    caplog.clear()
    evaluate_sensors(out, man, split="tune", latency_samples=0)  # the rows the weights came from: flattering
    assert any("weighed on (split=tune)" in r.getMessage() for r in caplog.records)
    caplog.clear()
    evaluate_sensors(out, man, split="test", latency_samples=0)
    assert not any("flatter" in r.getMessage() for r in caplog.records)


def test_the_match_camera_model_answers_as_the_index_of_the_same_images_does(tmp_path):
    """train --sensors camera --camera-encoder match: no network, the training images' descriptors as references,
    each query at the index's yaw turns. Its place is the place of the nearest reference over the turns, so it
    must agree with a 1-NN image index of the same embedder and images (bugs: the views not searched, references
    misaligned with their places, the validation rows left out of the references after calibration, other
    preprocessing than the index's); a row without an image is uniform."""
    from placerec.inference.build import build_index
    from placerec.inference.query import IndexLocalizer

    wh = render_dataset(tmp_path / "wh", SceneConfig(rows=6, cols=3, size=64, seed=5), sweeps=3, unlabelled=0)
    man = wh / "manifest.csv"  # two training sweeps: validation holds one out whole, and it joins the references
    spec = SensorSpec(sensors=("camera",), camera_encoder="match", camera_size=64)  # the images' own size
    out = train_sensors(man, tmp_path / "cam.pt", spec)
    meta = torch.load(out, weights_only=False)["meta"]
    assert meta["val_rows"] == 18 and meta["references"] == 36
    model = SensorModel(out)
    test = read_manifest(man).split("test")
    data = model.read(test)
    from placerec.inference.build import QUERY_ROTATIONS

    assert data.values["camera"].shape[1] == QUERY_ROTATIONS * model.matcher.dim  # the index's yaw turns, side by side
    ans = model.predict(data)
    build_index(man, tmp_path / "idx", input_size=64, split="train", rerank=0)  # the descriptor's own 1-NN
    loc = IndexLocalizer(tmp_path / "idx", k=1)
    results, ok = loc.locate(test)
    assert ok.all()
    top = [r.labels[0] for r in results]
    agree = float(np.mean([str(a) == str(b) for a, b in zip(ans["label"], top)]))
    assert agree >= 0.95, agree  # float16 references may flip a near tie
    acc = evaluate_sensors(out, man, split="test", latency_samples=0)["cases"]["all"]["accuracy"]
    assert acc == pytest.approx(float(np.mean([str(a) == r["cell"] for a, r in zip(ans["label"], test.rows)])))
    data.present["camera"][0] = False
    p = model.predict(data)
    assert p["used"][0] == "" and p["confidence"][0] == pytest.approx(1 / len(model.head["classes"]))
    from placerec.sensors.training import NOTHING_TO_TRAIN, trained_epochs

    assert trained_epochs(out, SensorSpec(sensors=("camera",))) == NOTHING_TO_TRAIN  # the demo's check: done
    assert trained_epochs(out, SensorSpec(sensors=("camera",), camera_encoder="mlp")) == 0  # another encoder
    with pytest.raises(PlacerecError, match="--task classify"):
        SensorSpec(sensors=("camera", "uwb"), camera_encoder="match", fusion="early")
    assert SensorSpec(sensors=("camera", "uwb"), fusion="early").camera_encoder == "mlp"  # auto: what can answer
