"""LiDAR odometry: motion algebra, pairing, ICP against known motions, a CNN that beats the constant
motion on held-out drives, and the odometry file that placerec track reads."""

from __future__ import annotations

import math

import numpy as np
import pytest

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import read_manifest
from placerec.odometry.lidar import (
    OdometryModel,
    OdometrySpec,
    compose,
    held_out_pairs,
    horizontal_points,
    icp_2d,
    make_pairs,
    read_sweeps,
    relative_motion,
    run_odometry,
    train_odometry,
)
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.trainer import OptimConfig

CFG = SceneConfig(rows=16, cols=3, size=64, seed=4, sensors="camera,lidar", lidar_bins=128, kidnaps=1,
                  drive_speed=1.0, drive_rate=5.0)


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    return render_dataset(tmp_path_factory.mktemp("odo"), CFG, sweeps=2, unlabelled=0, sequences=3,
                          sequence_frames=100) / "sequences" / "manifest.csv"


def test_relative_motion_and_compose_are_inverse():
    rng = np.random.default_rng(0)
    for _ in range(200):
        p0 = (*rng.uniform(-5, 5, 2), rng.uniform(0, 360))
        p1 = (*rng.uniform(-5, 5, 2), rng.uniform(0, 360))
        m = relative_motion(*p0, *p1)
        back = compose(*p0, *m)
        assert np.allclose(back[:2], p1[:2], atol=1e-9) and abs((back[2] - p1[2] + 180) % 360 - 180) < 1e-9
    # placerec's poses: heading 0 faces +y, 90 faces -x; motions are (forward, left, turn), as track's
    assert np.allclose(relative_motion(0, 0, 0, 0, 1, 0), (1, 0, 0))
    assert np.allclose(relative_motion(0, 0, 0, -1, 0, 0), (0, 1, 0))  # -x is the left of a robot facing +y
    assert np.allclose(relative_motion(2, 1, 90, 1, 1, 100), (1, 0, 10))
    from placerec.odometry.lidar import inverse

    # the inverse motion (the estimate b -> a turned back, run both ways) is the motion b -> a
    pa = rng.uniform(-5, 5, (50, 3)) * [1, 1, 72]
    pb = rng.uniform(-5, 5, (50, 3)) * [1, 1, 72]
    ab = np.array([relative_motion(*a, *b) for a, b in zip(pa, pb)])
    ba = np.array([relative_motion(*b, *a) for a, b in zip(pa, pb)])
    assert np.allclose(inverse(ab), ba, atol=1e-9) and np.allclose(inverse(inverse(ab)), ab, atol=1e-9)

    # issue #42 review: the tracker's motion model applies a step as compose does (in the previous frame's
    # axes); it once turned dx,dy by half the step's turn first (the mid heading) while LiDAR odometry did not
    from placerec.data.sequences import Motion
    from placerec.tracking.filter import FilterConfig, ParticleFilter
    from placerec.tracking.places import Places

    places = Places(labels=np.array(["a", "b"]), xy=np.array([[0.0, 0.0], [4.0, 4.0]]), ref_place=np.array([0, 1]))
    pf = ParticleFilter(places, FilterConfig(particles=200, odom_noise=0.0, turn_noise=0.0))
    pf.p[:] = [2.0, 1.0, 90.0]
    pf.predict(Motion("robot", forward=0.5, left=0.2, turn=40.0, dt=0.1))
    want = compose(2.0, 1.0, 90.0, 0.5, 0.2, 40.0)
    assert np.allclose(pf.p[:, :2].mean(0), want[:2], atol=0.01) and np.allclose(pf.p[:, 2], want[2])


def _seen_from(world, p):
    """World points [N, 2] in the sensor frame of pose p (x forward, y left; heading 0 faces +y)."""
    a = math.radians(p[2])
    d = world - np.array(p[:2])
    return d @ np.array([[-math.sin(a), -math.cos(a)], [math.cos(a), -math.sin(a)]])


def test_icp_recovers_a_known_motion():
    # a cluttered scene (uprights: small circles) seen from two poses 0.11 m and 2 degrees apart
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    world = np.concatenate([c + 0.05 * np.stack([np.cos(t), np.sin(t)], 1) for c in rng.uniform(-4, 4, (30, 2))])
    p0, p1 = (0.0, 0.0, 10.0), (0.1, 0.05, 12.0)

    def seen_from(p):
        return _seen_from(world, p)

    est = icp_2d(seen_from(p1), seen_from(p0))
    true = relative_motion(*p0, *p1)
    assert np.allclose(est[:2], true[:2], atol=0.005) and abs(est[2] - true[2]) < 0.1, (est, true)


def test_point_to_line_icp_holds_along_an_aisle():
    # an aisle: two long walls 1.5 m either side with uprights every 2.7 m, the robot 0.19 m further
    # along it and 3 degrees turned; walls slide along themselves under point-to-point matching
    s = np.linspace(-15, 15, 600)
    walls = [np.stack([s, np.full_like(s, side)], 1) for side in (-1.5, 1.5)]
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    posts = [np.array([x, side]) + 0.1 * np.stack([np.cos(t), np.sin(t)], 1)
             for x in np.arange(-13.5, 14, 2.7) for side in (-1.3, 1.3)]
    world = np.concatenate(walls + posts)
    p0, p1 = (0.0, 0.0, 0.0), (0.19, 0.01, 3.0)

    def seen_from(p):
        return _seen_from(world, p)

    true = relative_motion(*p0, *p1)
    est = icp_2d(seen_from(p1), seen_from(p0))
    assert np.hypot(est[0] - true[0], est[1] - true[1]) < 0.005 and abs(est[2] - true[2]) < 0.1, (est, true)
    warm = icp_2d(seen_from(p1), seen_from(p0), init=(0.15, 0.0, 2.0))  # the previous step as the start
    assert np.hypot(warm[0] - true[0], warm[1] - true[1]) < 0.005 and abs(warm[2] - true[2]) < 0.1
    point = icp_2d(seen_from(p1), seen_from(p0), metric="point")
    assert np.hypot(point[0] - true[0], point[1] - true[1]) > 0.05  # point-to-point slides along the walls
    with pytest.raises(Exception, match="line or point"):
        icp_2d(seen_from(p1), seen_from(p0), metric="plane")


def test_pairs_cover_three_gaps_both_ways_and_skip_kidnaps(drives):
    sw = read_sweeps(drives, need_pose=True)
    pairs, y = make_pairs(sw, (1, 2, 3), True)
    fwd = {(int(a), int(b)) for a, b in pairs if b > a}
    assert all((b, a) in {tuple(map(int, p)) for p in pairs} for a, b in fwd)  # every pair reversed too
    for a, b in list(fwd)[:50]:
        assert sw.sequence[a] == sw.sequence[b] and 1 <= b - a <= 3 and not sw.kidnap[a + 1: b + 1].any()
    k = {tuple(map(int, p)): i for i, p in enumerate(pairs)}
    a, b = next(iter(fwd))
    back = compose(*compose(0, 0, 0, *y[k[(a, b)]]), *y[k[(b, a)]])  # there and back: no motion
    assert np.allclose(back[:2], 0, atol=1e-4) and abs((back[2] + 180) % 360 - 180) < 1e-3
    n_kid = int(sw.kidnap.sum())
    assert n_kid >= 1 and len(fwd) < 3 * len(sw.sequence)


def test_validation_pairs_are_whole_drives_sharing_no_sweep(drives):
    """Issue #44: the validation pairs (and the calibration fitted on them) were the last 10% of the training
    pairs, one drive's end whose sweeps the training pairs beside it also used. Fails if a validation pair
    shares a sweep with a training pair, or if validation is not the last drive whole."""
    sw = read_sweeps(drives, need_pose=True)
    pairs, _ = make_pairs(sw, (1, 2, 3), True)
    tr, va = held_out_pairs(sw, pairs)
    assert len(tr) and len(va) and not set(pairs[tr].ravel()) & set(pairs[va].ravel())
    seq = np.asarray(sw.sequence)
    last = list(dict.fromkeys(seq.tolist()))[-1]
    assert set(seq[pairs[va].ravel()]) == {last} and last not in set(seq[pairs[tr].ravel()])
    assert len(tr) + len(va) == len(pairs)  # 3 drives: no pair crosses from one to another
    one = read_sweeps(drives, need_pose=True)
    one.sequence[:] = one.sequence[0]  # one drive: cut at 90% of its sweeps, the pairs across the cut dropped
    tr1, va1 = held_out_pairs(one, pairs)
    assert len(va1) and not set(pairs[tr1].ravel()) & set(pairs[va1].ravel())
    assert pairs[va1].min() >= int(0.9 * len(one.sequence)) > pairs[tr1].max()
    short = read_sweeps(drives, need_pose=True)  # one drive of 10 sweeps: its last one has no pair to validate
    keep = np.arange(10)
    short = type(short)(short.manifest.subset(keep), short.images[keep], short.ranges[keep], short.pose[keep],
                        np.zeros(10, dtype=short.sequence.dtype), short.kidnap[keep])
    p10, _ = make_pairs(short, (1, 2, 3), True)
    with pytest.raises(PlacerecError, match="0 validation pairs.*--val"):
        held_out_pairs(short, p10)


def test_icp_on_rendered_sweeps_follows_the_drive(drives):
    from placerec.odometry.lidar import consecutive_pairs, format_odometry_report

    rep = run_odometry(None, drives)
    r = rep["methods"]["icp"]
    assert r["mean_step_m"] > 0.1
    sw = read_sweeps(drives)
    n_kid = int(sw.kidnap[consecutive_pairs(sw)[:, 1]].sum())
    assert n_kid >= 1 and r["scored_pairs"] == rep["pairs"] - n_kid  # the pair across a kidnap: not scored
    assert f"{rep['pairs']} consecutive pairs ({rep['pairs'] - n_kid} scored" in format_odometry_report(rep)
    assert r["trans_err_mean_m"] < 0.5 * r["mean_step_m"] and r["heading_err_mean_deg"] < 3.0


def _absolute_rows(drives):
    """The fixture's manifest and its rows with absolute image and sweep paths (to write manifests elsewhere)."""
    man = read_manifest(drives, images=False)
    return man, [{**r, "path": str(f), "lidar": str((drives.parent / r["lidar"]).resolve())}
                 for r, f in zip(man.rows, man.files)]


def _first_frames(drives, tmp_path, n=24):
    """The first ``n`` frames of every drive of the fixture: for the tests of what a run writes and refuses, where
    the model's accuracy is not asserted (a tenth of the sweeps to read and pair)."""
    from placerec.data.manifest import write_manifest

    man, rows = _absolute_rows(drives)
    seen: dict[str, int] = {}
    kept = []
    for r in rows:
        seen[r["sequence"]] = seen.get(r["sequence"], 0) + 1
        if seen[r["sequence"]] <= n:
            kept.append(r)
    write_manifest(tmp_path / "first.csv", kept, man.columns)
    return tmp_path / "first.csv"


def _hold_out_last_drive(drives, tmp_path):
    from placerec.data.manifest import write_manifest

    man, rows = _absolute_rows(drives)
    seqs = sorted({r["sequence"] for r in rows})
    write_manifest(tmp_path / "train.csv", [r for r in rows if r["sequence"] != seqs[-1]], man.columns)
    write_manifest(tmp_path / "test.csv", [r for r in rows if r["sequence"] == seqs[-1]], man.columns)
    return tmp_path / "train.csv", tmp_path / "test.csv"


def _constant_motion_error(train_csv, test_csv):
    """The baseline: the training drives' mean motion for every consecutive pair of the held-out drive."""
    tr = read_sweeps(train_csv, need_pose=True)
    te = read_sweeps(test_csv, need_pose=True)
    _, ytr = make_pairs(tr, (1,), False)
    pairs, yte = make_pairs(te, (1,), False)
    keep = ~te.kidnap[pairs[:, 1]]
    base = np.hypot(*(yte[keep, :2] - ytr[:, :2].mean(0)).T).mean()
    base_turn = np.abs((yte[keep, 2] - ytr[:, 2].mean() + 180) % 360 - 180).mean()
    return te, float(base), float(base_turn)


def test_cnn_beats_the_constant_motion_on_a_held_out_drive(drives, tmp_path):
    _hold_out_last_drive(drives, tmp_path)
    out = tmp_path / "odo.pt"
    train_odometry(tmp_path / "train.csv", out, OdometrySpec(conv=(8, 8, 16, 16), fc=(64, 32)),
                   OptimConfig(epochs=6, lr=1e-3, batch=16, optimizer="adam"))
    rep = run_odometry(out, tmp_path / "test.csv", tmp_path / "with_odometry.csv")
    cnn = rep["methods"]["cnn"]
    te, base, base_turn = _constant_motion_error(tmp_path / "train.csv", tmp_path / "test.csv")
    # turning is read from the sweeps (the held-out drive's turns are its own), and with the range-difference
    # channel the step too (heading 0.86 vs 8.1 deg)
    # the heading is the azimuth alignment's (spec.align, the default): this checks the method as shipped,
    # not the network; the network's own part is the step, held to 0.65 of the guess's error (measured
    # 3.2 vs 6.4 cm, 0.51x, on 2026-12-21; the bound `< base` let a 2x regression pass, #31)
    assert cnn["heading_err_mean_deg"] < 0.7 * base_turn, (cnn, base_turn)
    assert cnn["trans_err_mean_m"] < 0.65 * base, (cnn, base)
    # the written odometry is what placerec track reads: its steps are the true steps, up to the error
    from placerec.data.sequences import motions

    w = read_manifest(tmp_path / "with_odometry.csv")
    mo = motions(w)
    assert all(m.frame == "robot" for m in mo[1:]) and mo[0].forward == 0
    truth = [relative_motion(*te.pose[i - 1], *te.pose[i]) for i in range(1, len(mo))]
    err = [np.hypot(m.forward - t[0], m.left - t[1]) for m, t, k in zip(mo[1:], truth, te.kidnap[1:]) if not k]
    assert np.mean(err) < 1.5 * base + 1e-9
    # the same axis is forward, the same way round: an axis swap or a sign flip would put the mean step aside
    fwd = np.array([t[0] for t, k in zip(truth, te.kidnap[1:]) if not k])
    est = np.array([(m.forward, m.left) for m, k in zip(mo[1:], te.kidnap[1:]) if not k])
    assert abs(est[:, 0].mean() / fwd.mean() - 1) < 0.25 and np.abs(est[:, 1]).mean() < 0.5 * fwd.mean()
    assert np.corrcoef(fwd, est[:, 0])[0, 1] > 0.3


def test_a_lidar_only_manifest_needs_no_path_column(drives, tmp_path):
    """A robot with no camera lists its sweeps in a 'lidar' column only: odometry reads it (the same
    motions as with the camera's 'path' column) and writes the odometry manifest without a path; a
    header with neither column is a one-line error naming both."""
    from placerec.data.manifest import write_manifest

    man = read_manifest(drives, images=False)
    cols = [c for c in man.columns if c != "path"]
    rows = [{c: (str((drives.parent / r[c]).resolve()) if c == "lidar" else r[c]) for c in cols}
            for r in man.rows if r["sequence"] == man.rows[0]["sequence"]][:12]
    write_manifest(tmp_path / "lidar_only.csv", rows, cols)
    rep = run_odometry(None, tmp_path / "lidar_only.csv", tmp_path / "odo.csv")
    both = [{**r, "path": str(f)} for r, f in zip(man.rows, man.files) if r["sequence"] == rows[0]["sequence"]][:12]
    write_manifest(tmp_path / "with_path.csv", [{**r, "lidar": q["lidar"]} for r, q in zip(both, rows)], man.columns)
    run_odometry(None, tmp_path / "with_path.csv", tmp_path / "odo_ref.csv")
    assert rep["pairs"] == 11 and rep["methods"]["icp"]["mean_step_m"] > 0.1
    head = (tmp_path / "odo.csv").read_text().splitlines()[0].split(",")
    assert "path" not in head and {"lidar", "x_odom", "lidar_dx"} <= set(head)
    cols = ("lidar_dx", "lidar_dy", "lidar_dheading")
    got, want = (read_manifest(tmp_path / f, images=False, keys=("path", "lidar")) for f in ("odo.csv", "odo_ref.csv"))
    assert [[r[c] for c in cols] for r in got.rows] == [[r[c] for c in cols] for r in want.rows]
    assert np.abs([float(r["lidar_dx"]) for r in got.rows]).sum() + np.abs([float(r["lidar_dy"]) for r in got.rows]
                                                                          ).sum() > 0.5  # 11 steps, not zeros
    (tmp_path / "neither.csv").write_text("sequence,x,y\ns,1,2\n")
    with pytest.raises(PlacerecError, match="no 'path' or 'lidar' column"):
        read_sweeps(tmp_path / "neither.csv")


def test_bad_odometry_inputs_are_one_line_errors(drives, tmp_path, caplog):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    with pytest.raises(PlacerecError, match="bad.pt: not an odometry model .not a torch file at all"):
        OdometryModel(bad)
    with pytest.raises(PlacerecError, match="is a folder; name the odometry model file"):
        OdometryModel(tmp_path)
    p = tmp_path / "m.csv"
    p.write_text("path,x,y\na.jpg,1,2\n")
    with pytest.raises(PlacerecError, match="no 'lidar' column"):
        read_sweeps(p)
    p.write_text("lidar,x,y,heading\n")  # a header only: no rows (not "no images": there are none to have)
    with pytest.raises(PlacerecError, match="needs at least one row"):
        read_sweeps(p)
    pts = horizontal_points(np.zeros((16, 32)))
    assert pts.shape == (0, 2)
    # the level channels for any channel count: VLP-16's 6-9 (within 3 deg), else the middle two
    assert len(horizontal_points(np.full((16, 32), 3.0))) == 4 * 32
    assert len(horizontal_points(np.full((4, 32), 3.0))) == 2 * 32
    # a misspelt heading: training names the missing column, run warns instead of silently not scoring
    for f in ("s0.npz", "s1.npz"):
        np.savez(tmp_path / f, range=np.full((16, 32), 3.0, np.float32))
    p.write_text("lidar,x,y,headng\ns0.npz,1,2,0\ns1.npz,1,2.1,0\n")
    with pytest.raises(PlacerecError, match="there is no heading column"):
        read_sweeps(p, need_pose=True)
    with caplog.at_level("WARNING", logger="placerec.odometry.lidar"):
        assert read_sweeps(p).pose is None
    assert any("has x, y but no heading column" in r.getMessage() for r in caplog.records)


def test_odometry_run_never_replaces_a_file_it_was_not_asked_to(drives, tmp_path):
    from cli_run import CliRunner

    from placerec.cli.main import app

    drives = _first_frames(drives, tmp_path)
    note = tmp_path / "note.txt"
    note.write_text("hi")
    r = CliRunner().invoke(app, ["odometry", "run", str(drives), "--out", str(note), "-q"])
    assert r.exit_code != 0 and "exists" in r.output and note.read_text() == "hi"
    r = CliRunner().invoke(app, ["odometry", "run", str(drives), "--out", str(note), "--overwrite", "-q"])
    assert r.exit_code != 0 and "not a placerec table" in r.output and note.read_text() == "hi"
    table = tmp_path / "odo.csv"  # an earlier run's table is what --overwrite replaces
    assert CliRunner().invoke(app, ["odometry", "run", str(drives), "--out", str(table), "-q"]).exit_code == 0
    first = table.read_text()
    table.write_text(first + "extra\n")
    r = CliRunner().invoke(app, ["odometry", "run", str(drives), "--out", str(table), "--overwrite", "-q"])
    assert r.exit_code == 0 and table.read_text() == first
    # from a new user's pass: --overwrite replaced a sweep of the run, the model it ran, any other file
    import torch

    sweep = drives.parent / read_manifest(drives, images=False).rows[1]["lidar"]
    model, other = tmp_path / "model.pt", tmp_path / "other.pt"
    for f in (model, other):
        torch.save({"format": "x"}, f)
    keep = {f: f.read_bytes() for f in (sweep, model, other, drives)}
    other_manifest = tmp_path / "manifest.csv"  # another data set's manifest, a CSV: not --overwrite's to replace
    other_manifest.write_text(drives.read_text())
    keep[other_manifest] = other_manifest.read_bytes()
    for out, extra, want in ((sweep, [], "input of this command"), (drives, [], "input of this command"),
                             (other_manifest, [], "not a placerec table"),
                             (model, ["--model", str(model)], "input of this command"),
                             (other, [], "not a CSV"), (tmp_path, [], "is a folder")):
        r = CliRunner().invoke(app, ["odometry", "run", str(drives), "--out", str(out), "--overwrite", *extra])
        assert r.exit_code != 0 and want in r.output and "Traceback" not in r.output, (out, r.output)
        assert ".tmp" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert all(f.read_bytes() == b for f, b in keep.items())


def test_difference_channel_is_the_range_change_a_translation_makes():
    import torch

    from placerec.data.manifest import Manifest
    from placerec.odometry.lidar import OdometryNet, Sweeps, pair_batch
    from placerec.sensors.data import range_input

    bins = 64
    az = (np.arange(bins) + 0.5) * 2 * np.pi / bins
    # a robot 5 m from every wall point, moving 0.2 m forward: ahead nearer, behind farther, by 0.2 cos(az)
    ra = np.full((16, bins), 5.0)
    rb = ra - 0.2 * np.cos(az)[None, :]
    ra[0, :4] = 0.0  # no return in the first sweep: no difference there
    rb[1, 10] = 9.0  # a jump (another surface): clipped to 1 m
    ranges = np.stack([ra, rb]).astype(np.float32)
    sw = Sweeps(Manifest("m.csv", ["path"], [{"path": "a"}, {"path": "b"}], []), range_input(ranges), ranges, None,
                np.array(["s", "s"]), np.zeros(2, bool))
    x = pair_batch(sw, np.array([[0, 1]]), difference=True)
    assert x.shape == (1, 3, 16, bins)
    assert torch.equal(x[0, 0], torch.from_numpy(range_input(ranges[0]))) and torch.equal(x[0, 1], torch.from_numpy(
        range_input(ranges[1])))
    d = x[0, 2].numpy()
    assert np.allclose(d[2:], -0.2 * np.cos(az)[None, :], atol=1e-5)
    assert (d[0, :4] == 0).all() and d[1, 10] == 1.0
    assert pair_batch(sw, np.array([[0, 1]])).shape == (1, 2, 16, bins)  # the paper's input: the two sweeps
    net = OdometryNet(OdometrySpec(conv=(4, 4, 8, 8), fc=(8,)), 16, bins)
    assert net.convs[0].in_channels == 3 and net(x).shape == (1, 3)


def test_azimuth_alignment_reads_the_turn_from_the_sweeps(drives):
    """The classical turn estimate that --align gives the network is a function of the two sweeps:
    a sweep against itself turned by k bins gives k exactly (up to the turn limit), and on the
    rendered drives the shift follows the true heading change (brute force over every consecutive
    pair)."""
    from placerec.odometry.lidar import Sweeps, azimuth_shifts, pair_batch

    sw = read_sweeps(drives, need_pose=True)
    bins = sw.images.shape[-1]
    i = 10
    for k in (-7, 0, 3, 20):  # a turn of the sensor by k bins rolls its image by -k (rotate_pairs)
        turned = Sweeps(sw.manifest, np.stack([sw.images[i], np.roll(sw.images[i], -k, axis=-1)]),
                        np.stack([sw.ranges[i], np.roll(sw.ranges[i], -k, axis=-1)]), None, np.zeros(2),
                        np.zeros(2, bool))
        got = azimuth_shifts(turned, np.array([[0, 1]]))
        assert got.tolist() == [k]
        x = pair_batch(turned, np.array([[0, 1]]), True, got)
        assert np.allclose(x[0, 0], x[0, 1]) and np.allclose(x[0, 2], 0)  # aligned: no difference left
    # only turns up to MAX_TURN_DEG count (an aisle looks alike from both ends: straight pairs peaked at 180)
    k = round(100 * bins / 360)  # 100 degrees: found without the limit, outside it with it
    turned = Sweeps(sw.manifest, np.stack([sw.images[i], np.roll(sw.images[i], -k, axis=-1)]),
                    np.stack([sw.ranges[i], np.roll(sw.ranges[i], -k, axis=-1)]), None, np.zeros(2), np.zeros(2, bool))
    assert azimuth_shifts(turned, np.array([[0, 1]]), max_turn_deg=180).tolist() == [k]
    assert abs(int(azimuth_shifts(turned, np.array([[0, 1]]))[0])) * 360 / bins <= 90
    pairs, y = make_pairs(sw, (1,), False)
    keep = ~sw.kidnap[pairs[:, 1]]
    est = azimuth_shifts(sw, pairs) * 360.0 / bins
    err = np.abs((est - y[:, 2] + 180) % 360 - 180)
    turning = keep & (np.abs(y[:, 2]) > 2 * 360.0 / bins)  # the aisle-end turns (18 deg per sweep here)
    assert turning.sum() > 20 and np.sign(est[turning]).tolist() == np.sign(y[turning, 2]).tolist()
    assert err[turning].mean() < 360.0 / bins and err[keep].mean() < 360.0 / bins  # within a bin (2.8 deg)


def test_calibration_is_the_least_squares_factor_and_is_applied(drives, tmp_path):
    """--calibrate stores, per translation component, the factor that best maps the predicted steps of
    the validation pairs onto the true ones (brute force: no other factor does better on them), and
    the model applies it to every estimate."""
    import torch

    from placerec.odometry.lidar import predict

    out = tmp_path / "cal.pt"
    drives = _first_frames(drives, tmp_path, 40)
    train_odometry(drives, out, OdometrySpec(conv=(8, 8, 16, 16), fc=(32,), calibrate=True),
                   OptimConfig(epochs=2, lr=1e-3, batch=16, optimizer="adam"))
    fac = torch.load(out, weights_only=True)["calibration"]
    import json  # the run's config names the model kept: its epoch and factors

    conf = json.loads(out.with_suffix(".config.json").read_text())
    hist = torch.load(out, weights_only=True)["meta"]["history"]
    assert conf["calibration"] == fac and conf["epoch"] == hist[-1]["epoch"] in (1, 2) and "calibration_both" in conf
    m = OdometryModel(out, fp32=True)  # exact: the comparisons below are to 1e-4
    sw = read_sweeps(drives, need_pose=True)
    pairs, y = make_pairs(sw, (1, 2, 3), True)
    va = held_out_pairs(sw, pairs)[1]  # train_odometry's validation pairs without --val
    pred = predict(m.net, sw, pairs[va], m.mean, m.scale)
    for k in range(2):
        sse = lambda f, k=k: float(((f * pred[:, k] - y[va, k]) ** 2).sum())  # noqa: E731
        assert all(sse(fac[k]) <= sse(f) + 1e-9 for f in np.linspace(0.1, 3.0, 59)), (k, fac[k])
    cp, mot, _ = OdometryModel(out, symmetric=False, fp32=True).consecutive(sw)  # fp32: exact, not bf16
    raw = predict(m.net, sw, cp, m.mean, m.scale)
    # the runner may be the optimised trace: float rounding, well under a tenth of a millimetre
    assert np.allclose(mot[:, :2], raw[:, :2] * np.array(fac), atol=1e-4)
    assert np.allclose(mot[:, 2], raw[:, 2], atol=1e-3)
    # both ways (the default): the mean of a -> b and of b -> a inverted, with the factors fitted on that mean
    from placerec.odometry.lidar import inverse

    fac2 = torch.load(out, weights_only=True)["calibration_both"]
    vmean = 0.5 * (pred + inverse(predict(m.net, sw, pairs[va][:, ::-1].copy(), m.mean, m.scale)))
    for k in range(2):
        sse2 = lambda f, k=k: float(((f * vmean[:, k] - y[va, k]) ** 2).sum())  # noqa: E731
        assert all(sse2(fac2[k]) <= sse2(f) + 1e-9 for f in np.linspace(0.1, 3.0, 59)), (k, fac2[k])
    cp2, both, _ = m.consecutive(sw)
    back = predict(m.net, sw, cp[:, ::-1].copy(), m.mean, m.scale)
    want = 0.5 * (raw + inverse(back)) * np.array([*fac2, 1.0])
    assert (cp2 == cp).all() and np.allclose(both, want, atol=1e-4) and not np.allclose(both, mot, atol=1e-3)



def test_runner_is_chosen_by_measurement_and_never_changes_the_motions(drives, tmp_path, monkeypatch):
    """OdometryModel.runner: of the eager network, its optimised trace and its bf16 trace, the fastest
    here that gives the eager network's motions (the traces to 1e-4 of the target scale, bf16 to 1e-2)
    on pairs it was not checked on; --fp32 never uses bf16; a failure to trace falls back to the
    eager network."""

    import torch

    from placerec.odometry.lidar import azimuth_shifts, fastest, pair_batch, predict

    out = tmp_path / "run.pt"
    drives = _first_frames(drives, tmp_path)
    train_odometry(drives, out, OdometrySpec(conv=(8, 8, 16, 16), fc=(32,), align=True),
                   OptimConfig(epochs=1, lr=1e-3, batch=16, optimizer="adam"))
    sw = read_sweeps(drives)
    pairs = np.array([[i, i + 1] for i in range(40)])
    eager = None
    for fp32 in (False, True):
        m = OdometryModel(out, fp32=fp32)
        eager = predict(m.net, sw, pairs, m.mean, m.scale) if eager is None else eager
        x = pair_batch(sw, m._ways(pairs[:2]), m.net.difference, azimuth_shifts(sw, m._ways(pairs[:2])))
        cands = m.candidates(x[:2], x)
        want = {"eager network", "optimised trace"}
        if not fp32:  # the bf16 trace counts where it agrees to 1e-2 of the target scale (data-dependent)
            from placerec.odometry.lidar import _Float

            with torch.inference_mode():
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    bf = _Float(torch.jit.freeze(torch.jit.trace(m.net, x[:2]).eval()))
                if ((bf(x) - m.net(x)).abs().amax(0) <= 1e-2).all():
                    want.add("bf16 trace")
            # bf16 really differs (else the tolerance below would not be tested)
            assert not np.allclose(predict(m.net, sw, pairs, m.mean, m.scale, runner=bf), eager, atol=1e-6)
        assert set(cands) == want, (set(cands), want)
        for name, mod in cands.items():  # on 40 pairs, 2 of them checked
            tol = 1e-2 if name == "bf16 trace" else 1e-4
            got = predict(m.net, sw, pairs, m.mean, m.scale, runner=mod)
            assert got.dtype == eager.dtype and (np.abs(got - eager) <= 1.5 * tol * m.scale).all(), name
        run = m.runner(sw, pairs)
        tol = 1e-4 if fp32 else 1e-2
        assert (np.abs(predict(m.net, sw, pairs, m.mean, m.scale, runner=run) - eager) <= 1.5 * tol * m.scale).all()

    # the choice is by time: the quickest module wins whatever its name or order, its warm-up calls (a trace's
    # first calls are slow) not counted. A clock the candidates advance by their own cost: no sleeps, so a
    # loaded machine cannot reorder them (issue #42 §4)
    now = [0.0]

    def costs(ms, first_ms=None):  # first_ms: the cost of the first 8 calls
        calls = [0]

        def f(_x):
            calls[0] += 1
            now[0] += (first_ms if first_ms is not None and calls[0] <= 8 else ms) / 1000
        return f

    def clock():
        return now[0]

    assert fastest({"a": costs(6), "b": costs(0.5), "c": costs(3)}, x, clock=clock) == "b"
    assert fastest({"c": costs(3), "a": costs(0.5)}, x, clock=clock) == "a"
    # 4 warm-up rounds, then 12 timed: 4 slow calls of 12 counted, the median is the fast one's
    assert fastest({"eager": costs(2), "trace": costs(1, first_ms=500)}, x, clock=clock) == "trace"
    # counted from the first call, 8 slow of 12: the median is slow
    assert fastest({"eager": costs(2), "trace": costs(1, first_ms=500)}, x, warm=0, clock=clock) == "eager"

    def broken(*a, **k):
        raise RuntimeError("no TorchScript here")

    monkeypatch.setattr(torch.jit, "trace", broken)
    m = OdometryModel(out)
    assert m.runner(sw, pairs) is m.net
    _, mot, ms = m.consecutive(sw)
    assert np.isfinite(mot).all() and ms > 0


def test_odometry_train_keeps_an_earlier_model_and_refuses_a_mismatched_resume(drives, tmp_path):
    """From a new user's pass: a re-run onto a trained model (or any checkpoint) replaced it unasked;
    --resume with other settings, validation sweeps of another size and a one-row run ended in
    tracebacks or an empty report; a bad row's error offered a --skip-bad the command does not have."""
    from cli_run import CliRunner

    from placerec.cli.main import app
    from placerec.data.manifest import write_manifest

    run = CliRunner().invoke
    small = ["--conv", "4,4,8,8", "--fc", "8", "--epochs", "1", "-q"]
    out = tmp_path / "odo.pt"
    drives = _first_frames(drives, tmp_path)
    assert run(app, ["odometry", "train", str(drives), "--out", str(out), *small]).exit_code == 0
    before = out.read_bytes()
    r = run(app, ["odometry", "train", str(drives), "--out", str(out), *small])
    assert r.exit_code != 0 and "earlier run" in r.output and out.read_bytes() == before
    r = run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--conv", "8,8,8,8", "--resume"])
    assert r.exit_code == 1 and "other settings" in r.output and "conv [4, 4, 8, 8] (now [8, 8, 8, 8])" in r.output
    assert "Traceback" not in r.output and out.read_bytes() == before
    assert run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--overwrite"]).exit_code == 0
    # a run from before --turn-weight (its spec has none) trained with weight 1: resumes with 1, not the new default
    import torch

    last = out.with_suffix(".last.pt")
    old = torch.load(last, weights_only=True)
    del old["spec"]["turn_weight"]
    torch.save(old, last)
    r = run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--resume", "--epochs", "2"])
    assert r.exit_code == 1 and "turn_weight 1.0 (now 0.1)" in r.output, r.output
    r = run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--resume", "--epochs", "2",
                  "--turn-weight", "1"])
    assert r.exit_code == 0, r.output
    # resuming the finished run trains nothing and rewrites nothing (it used to recalibrate the model)
    done = {f.name: f.read_bytes() for f in tmp_path.glob("odo*")}
    r = run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--resume", "--epochs", "2",
                  "--turn-weight", "1"])
    assert r.exit_code == 0 and {f.name: f.read_bytes() for f in tmp_path.glob("odo*")} == done, r.output
    # a model or run from before the frame fix (no "frame": x was the robot's right) is refused, not misread
    for f in (out, last):
        ck = torch.load(f, weights_only=True)
        del ck["frame"]
        torch.save(ck, tmp_path / f"old_{f.name}")
    r = run(app, ["odometry", "run", str(drives), "--model", str(tmp_path / "old_odo.pt")])
    assert r.exit_code == 1 and "another frame" in r.output and "odometry train" in r.output, r.output
    (tmp_path / "old_odo.last.pt").replace(last)
    r = run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--resume", "--epochs", "3",
                  "--turn-weight", "1"])
    assert r.exit_code == 1 and "another frame" in r.output and "Traceback" not in r.output, r.output
    assert run(app, ["odometry", "train", str(drives), "--out", str(out), *small, "--overwrite"]).exit_code == 0
    # validation sweeps of another size: one line, nothing written
    man = read_manifest(drives, images=False)
    rows = []
    for i, (row, f) in enumerate(list(zip(man.rows, man.files))[:3]):
        npz = tmp_path / f"s{i}.npz"
        np.savez(npz, range=np.full((16, 64), 3.0, np.float32))
        rows.append({**row, "path": str(f), "lidar": str(npz)})
    write_manifest(tmp_path / "small.csv", rows, man.columns)
    r = run(app, ["odometry", "train", str(drives), "--val", str(tmp_path / "small.csv"), "--out",
                  str(tmp_path / "v.pt"), *small])
    assert r.exit_code == 1 and "training sweeps' size" in r.output and not (tmp_path / "v.pt").exists()
    write_manifest(tmp_path / "one.csv", rows[:1], man.columns)
    r = run(app, ["odometry", "run", str(tmp_path / "one.csv"), "--method", "icp"])
    assert r.exit_code == 1 and "no two consecutive sweeps" in r.output
    bad = [dict(r_) for r_ in rows]
    bad[1]["x"] = "nan"
    write_manifest(tmp_path / "nan.csv", bad, man.columns)
    r = run(app, ["odometry", "run", str(tmp_path / "nan.csv")])
    assert r.exit_code == 1 and "not finite" in r.output and "--skip-bad" not in r.output


def test_turn_weight_weighs_the_turn_in_the_loss(drives):
    """The training loss is the squared error of the standardised dx, dy and turn, weighted 1, 1 and
    turn_weight (their weighted mean): the paper's mean squared error at 1, and at 0 the turn's output
    gets no gradient at all."""
    from dataclasses import asdict

    import torch
    import torch.nn.functional as F

    from placerec.odometry.lidar import OdometryNet, OdometryTask, pair_batch

    sw = read_sweeps(drives, need_pose=True)
    pairs, y = make_pairs(sw, (1,), False)
    b = np.arange(8)
    for w in (1.0, 0.1, 0.0):
        spec = OdometrySpec(conv=(4, 4, 8, 8), fc=(16,), turn_weight=w, dropout=0.0)
        torch.manual_seed(0)
        net = OdometryNet(spec, *sw.images.shape[1:]).eval()  # eval: batch norm's running statistics, fixed
        task = OdometryTask(net, sw, pairs, y, np.arange(len(pairs)), np.arange(0),
                            OptimConfig(epochs=1, optimizer="adam"), {"spec": asdict(spec)})
        loss, _ = task.step(b)
        out = net(pair_batch(sw, pairs[b], True, task.shifts[b]))
        t = torch.from_numpy((task.raw[b] - task.mean) / task.scale)
        want = (((out - t) ** 2) * torch.tensor([1.0, 1.0, w])).sum(1).mean() / (2 + w)
        assert torch.allclose(loss, want, rtol=1e-5), (w, loss, want)
        if w == 1.0:
            assert torch.allclose(loss, F.mse_loss(out, t), rtol=1e-5)
        net.zero_grad()
        loss.backward()
        last = net.fc[-1].weight.grad
        assert (last[2].abs().max() == 0) == (w == 0.0) and last[:2].abs().max() > 0
    with pytest.raises(Exception, match="turn-weight"):
        OdometrySpec(turn_weight=-1)


def _room_sweep(pose, bins=180):
    """A range image [16, bins] in the README's format (azimuth 0 = the robot's forward direction,
    counter-clockwise; placerec's heading, 0 facing +y) of vertical walls: a 10 x 12 m room and
    square posts, ray-cast in the plane independently of placerec's renderer."""
    posts = [(-2.0, 1.0), (1.5, 4.0), (3.0, -1.5), (-1.0, 6.5), (4.5, 7.0), (0.5, -2.0), (-3.0, 3.5), (2.5, 1.5)]
    lo = np.array([[x - 0.15, y - 0.15] for x, y in posts])
    hi = lo + 0.3
    x, y, h = pose
    a = math.radians(h)
    fwd, left = np.array([-math.sin(a), math.cos(a)]), np.array([-math.cos(a), -math.sin(a)])
    az = (np.arange(bins) + 0.5) * 2 * np.pi / bins
    dirs = np.cos(az)[:, None] * fwd + np.sin(az)[:, None] * left
    d = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    o = np.array([x, y])
    walls = np.where(d > 0, (np.array([6.0, 9.0]) - o) / d, (np.array([-4.0, -3.0]) - o) / d).min(1)
    t1, t2 = (lo[None] - o) / d[:, None], (hi[None] - o) / d[:, None]
    tmin, tmax = np.minimum(t1, t2).max(2), np.maximum(t1, t2).min(2)
    hit = np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf).min(1)
    dist = np.minimum(walls, hit)
    el = np.deg2rad(np.linspace(-15, 15, 16))
    return (dist[None] / np.cos(el)[:, None]).astype(np.float32)


def test_sweeps_in_the_documented_frame_give_forward_motion_and_the_true_trajectory(tmp_path):
    """From a new user's pass: sweeps written as the README says (azimuth 0 forward) came out as
    sideways motion (lidar_dx was the robot's right) and a trajectory turned by 90 degrees, because
    the motions took heading 0 as +x while placerec's heading 0 faces +y."""
    from placerec.data.manifest import write_manifest

    poses, rows = [(0.5, 0.0, 30.0)], []
    for _ in range(7):  # 0.15 m forward and 2 degrees left per sweep
        poses.append(compose(*poses[-1], 0.15, 0.0, 2.0))
    for i, p in enumerate(poses):
        np.savez(tmp_path / f"s{i}.npz", range=_room_sweep(p))
        rows.append({"lidar": f"s{i}.npz", "x": f"{p[0]:.5f}", "y": f"{p[1]:.5f}", "heading": f"{p[2]:.4f}",
                     "sequence": "a"})
    write_manifest(tmp_path / "m.csv", rows, ["lidar", "x", "y", "heading", "sequence"])
    rep = run_odometry(None, tmp_path / "m.csv", tmp_path / "out.csv")
    assert rep["methods"]["icp"]["trans_err_mean_m"] < 0.01, rep["methods"]["icp"]
    import csv

    got = list(csv.DictReader((tmp_path / "out.csv").open()))
    dx = np.array([float(r["lidar_dx"]) for r in got[1:]])
    dy = np.array([float(r["lidar_dy"]) for r in got[1:]])
    dh = np.array([float(r["lidar_dheading"]) for r in got[1:]])
    assert np.allclose(dx, 0.15, atol=0.01) and np.abs(dy).max() < 0.01 and np.allclose(dh, 2.0, atol=0.3)
    end = np.array([float(got[-1][c]) for c in ("x_odom", "y_odom")])
    assert np.hypot(*(end - poses[-1][:2])) < 0.03, (end, poses[-1])


def test_train_out_never_replaces_a_file_beside_it_and_icp_refuses_an_empty_sweep(drives, tmp_path):
    """From a new user's pass: train --out d.pt over a manifest named d.log.csv replaced the manifest
    with the training log (and a user's d.png, d.config.json likewise); --out x.last.pt wrote
    x.last.last.pt; ICP on a sweep with no returns ended in a traceback."""
    from cli_run import CliRunner

    from placerec.cli.main import app
    from placerec.data.manifest import write_manifest

    run = CliRunner().invoke
    small = ["--conv", "4,4,8,8", "--fc", "8", "--epochs", "1", "-q"]
    man = read_manifest(_first_frames(drives, tmp_path), images=False)
    rows = [{**r, "path": str(f)} for r, f in zip(man.rows, man.files)]
    data = tmp_path / "d.log.csv"
    write_manifest(data, rows, man.columns)
    photo = tmp_path / "vic.png"
    photo.write_bytes(b"\x89PNG not really")
    keep = {f: f.read_bytes() for f in (data, photo)}
    for out, want in (("d.pt", "an input of this run"), ("vic.pt", "no run into"), ("odo.last.pt", "ends in .last.pt")):
        r = run(app, ["odometry", "train", str(data), "--out", str(tmp_path / out), *small])
        assert r.exit_code != 0 and want in r.output and "Traceback" not in r.output, (out, r.output)
        assert not (tmp_path / out).exists()
    assert all(f.read_bytes() == b for f, b in keep.items())
    ok = tmp_path / "ok.pt"  # an earlier run's own log, plot and config are its to replace
    assert run(app, ["odometry", "train", str(data), "--out", str(ok), *small]).exit_code == 0
    assert ok.with_suffix(".log.csv").exists()
    assert run(app, ["odometry", "train", str(data), "--out", str(ok), *small, "--overwrite"]).exit_code == 0
    empty = [dict(r) for r in rows[:4]]
    np.savez(tmp_path / "empty.npz", range=np.zeros((16, CFG.lidar_bins), np.float32))
    empty[2]["lidar"] = str(tmp_path / "empty.npz")
    write_manifest(tmp_path / "empty.csv", empty, man.columns)
    with pytest.raises(PlacerecError, match=r"line 4 .*0 returns in the sweep's near-horizontal channels"):
        run_odometry(None, tmp_path / "empty.csv")


@pytest.mark.parametrize("damage", [b"PK\x03\x04 truncated", b""])
def test_resume_from_a_damaged_last_checkpoint_is_one_line(drives, tmp_path, damage):
    """#31: odometry train --resume on a damaged .last.pt gave a traceback (it bypassed the common loader)."""
    from cli_run import CliRunner

    from placerec.cli.main import app

    (tmp_path / "o.last.pt").write_bytes(damage)
    r = CliRunner().invoke(app, ["odometry", "train", str(drives), "--out", str(tmp_path / "o.pt"), "--resume",
                                 "--epochs", "1", "-q"])
    assert r.exit_code in (1, 2) and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert "o.last.pt" in r.output and (tmp_path / "o.last.pt").read_bytes() == damage


def test_kiss_icp_follows_the_room_and_odometry_run_writes_tum_files(tmp_path):
    """KISS-ICP gets the same 3-D sweeps in the same frame as our ICP: a mirrored azimuth or a pose
    taken the wrong way round (earlier in the later's frame) would give backward or sideways motion;
    the TUM files must hold the first method's integrated trajectory and the truth."""
    from placerec.data.manifest import write_manifest
    from placerec.evaluation.trajectory import read_tum

    poses, rows = [(0.5, 0.0, 30.0)], []
    for _ in range(11):  # 0.15 m forward and 2 degrees left per sweep
        poses.append(compose(*poses[-1], 0.15, 0.0, 2.0))
    for i, p in enumerate(poses):
        np.savez(tmp_path / f"s{i}.npz", range=_room_sweep(p, bins=360))
        rows.append({"lidar": f"s{i}.npz", "x": f"{p[0]:.5f}", "y": f"{p[1]:.5f}", "heading": f"{p[2]:.4f}",
                     "sequence": "a"})
    write_manifest(tmp_path / "m.csv", rows, ["lidar", "x", "y", "heading", "sequence"])
    rep = run_odometry(None, tmp_path / "m.csv", methods=["kiss-icp", "icp"], tum=tmp_path / "o.tum")
    k = rep["methods"]["kiss-icp"]
    assert k["trans_err_mean_m"] < 0.03 and k["heading_err_mean_deg"] < 0.5, k
    assert k["evo"]["ape_m"]["pairs"] == len(poses) and k["evo"]["ape_m"]["max"] < 0.1
    est, truth = read_tum(tmp_path / "o.tum"), read_tum(tmp_path / "o.truth.tum")
    assert rep["tum"]["method"] == "kiss-icp" and np.allclose(truth.xy, np.array(poses)[:, :2], atol=1e-4)
    assert np.hypot(*(est.xy[-1] - truth.xy[-1])) < 0.15 and np.hypot(*(est.xy[-1] - truth.xy[0])) > 1.5
    with pytest.raises(OptionError, match="--overwrite"):
        run_odometry(None, tmp_path / "m.csv", methods=["icp"], tum=tmp_path / "o.tum")
    with pytest.raises(OptionError, match="needs --model"):
        run_odometry(None, tmp_path / "m.csv", methods=["cnn"])
    with pytest.raises(OptionError, match="not an odometry method"):
        run_odometry(None, tmp_path / "m.csv", methods=["loam"])


def test_odometry_tum_files_give_evo_the_reported_ape(drives, tmp_path):
    """From a new user's pass: the TUM file integrated straight through the kidnap while the report
    restarts each stretch from its true pose, so evo_ape on the files disagreed with the report."""
    import evo.main_ape
    from evo.core.metrics import PoseRelation
    from evo.tools import file_interface

    rep = run_odometry(None, drives, methods=["icp"], tum=tmp_path / "o.tum")
    seqs = sorted({r["sequence"] for r in read_manifest(drives, images=False).rows})
    errors = []
    for s in seqs:
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / f"o.{s}.truth.tum"))
        est = file_interface.read_tum_trajectory_file(str(tmp_path / f"o.{s}.tum"))
        errors.append(evo.main_ape.ape(ref, est, PoseRelation.translation_part).np_arrays["error_array"])
    e = np.concatenate(errors)
    assert rep["methods"]["icp"]["evo"]["ape_m"]["rmse"] == pytest.approx(float(np.sqrt((e ** 2).mean())), rel=1e-6)
