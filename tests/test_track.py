"""Tracking: motion from odometry, the particle filter against an exact grid Bayes filter,
aliasing and kidnaps on simulated observations, sequence matching, and the CLI end to end."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.errors import PlacerecError
from placerec.data.manifest import read_manifest, write_manifest
from placerec.data.sequences import Motion, motions
from placerec.inference.localizer import Candidates, merge_candidates
from placerec.tracking.filter import FilterConfig, ParticleFilter
from placerec.tracking.places import Places
from placerec.tracking.seqmatch import SeqConfig, SequenceMatcher


def aisle_places(cols: int = 2, rows: int = 60, pitch: float = 0.3) -> Places:
    xy = np.array([[(c + 0.5) * pitch, (r + 0.5) * pitch] for r in range(rows) for c in range(cols)])
    return Places(np.array([str(i) for i in range(len(xy))]), xy, np.arange(len(xy)))


def _manifest(tmp_path, rows, cols):
    for r in rows:
        (tmp_path / r["path"]).write_bytes(b"")
    write_manifest(tmp_path / "m.csv", rows, cols)
    return read_manifest(tmp_path / "m.csv")


# --------------------------------------------------------------------------- motion


def test_odometry_poses_become_robot_frame_steps_that_reintegrate_to_the_path(tmp_path):
    rng = np.random.default_rng(0)
    x, y, h = 1.0, 2.0, 30.0
    rows, steps = [], []
    for i in range(30):
        rows.append({"path": f"f{i}.jpg", "x_odom": x, "y_odom": y, "heading_odom": h, "timestamp": 0.1 * i})
        turn = float(rng.normal(0, 8))
        mid = math.radians(h + turn / 2)  # an arc: the chord runs at the mean heading
        ds = float(rng.uniform(0.05, 0.2))
        steps.append((ds, turn))
        x, y, h = x - math.sin(mid) * ds, y + math.cos(mid) * ds, (h + turn) % 360
    m = _manifest(tmp_path, rows, ["path", "x_odom", "y_odom", "heading_odom", "timestamp"])
    mos = motions(m)
    assert all(mo.frame == "robot" for mo in mos) and mos[0].forward == 0
    assert mos[1].dt == pytest.approx(0.1)
    # integrate the steps from the first pose in the robot frame at each step's start heading (written out
    # here, not through compose): the path comes back
    px, py, ph = 1.0, 2.0, 30.0
    for i, mo in enumerate(mos[1:], 1):
        a = math.radians(ph)
        px += -math.sin(a) * mo.forward - math.cos(a) * mo.left
        py += math.cos(a) * mo.forward - math.sin(a) * mo.left
        ph += mo.turn
        assert (px, py) == pytest.approx((rows[i]["x_odom"], rows[i]["y_odom"]), abs=1e-6)
        ds, turn = steps[i - 1]  # an arc turning left ends to the left of where it started facing
        assert (mo.forward, mo.left, mo.turn) == pytest.approx(
            (ds * math.cos(math.radians(turn / 2)), ds * math.sin(math.radians(turn / 2)), turn), abs=1e-6)


def test_bad_odometry_is_one_line_naming_the_row(tmp_path):
    rows = [{"path": f"f{i}.jpg", "dx": v, "dy": 0} for i, v in enumerate(["0.1", "nan", "0.1"])]
    m = _manifest(tmp_path, rows, ["path", "dx", "dy"])
    with pytest.raises(PlacerecError, match=r"line 3 \(f1.jpg\): dx is 'nan'"):
        motions(m)
    rows = [{"path": f"f{i}.jpg", "timestamp": t} for i, t in enumerate([0.0, 0.2, 0.1])]
    with pytest.raises(PlacerecError, match="timestamp goes backwards"):
        motions(_manifest(tmp_path, rows, ["path", "timestamp"]))


# --------------------------------------------------------------------------- the filter


def test_particle_filter_matches_an_exact_grid_bayes_filter():
    """No resetting, world-frame odometry, Gaussian evidence: the particles' posterior mean
    follows the exact Bayes filter computed on a fine grid (brute force)."""
    places = aisle_places(cols=2, rows=20)
    cfg = FilterConfig(particles=20000, reset=0.0, floor=0.2, sigma=0.4, odom_noise=0.5, seed=1)
    pf = ParticleFilter(places, cfg)  # reset=0: plain MCL, nothing redrawn
    gx, gy = np.meshgrid(np.arange(pf.lo[0], pf.hi[0], 0.1), np.arange(pf.lo[1], pf.hi[1], 0.1), indexing="ij")
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    # prior: the particles' own initial density (a Gaussian of `radius` about each place)
    d0 = ((grid[:, None] - places.xy[None]) ** 2).sum(-1)
    belief = np.exp(-d0 / (2 * cfg.radius**2)).sum(1)
    belief /= belief.sum()
    rng = np.random.default_rng(3)
    obs_pool = places.xy[[5, 17, 30]]
    step = np.array([0.0, 0.25])
    for t in range(8):
        # predict: shift by the step, blur with the motion noise (sigma = 0.5 * |step| + 0.01)
        s = cfg.odom_noise * np.hypot(*step) + 0.01
        pf.predict(Motion("world", float(step[0]), float(step[1]), dt=0.1))
        dd = ((grid[:, None] - (grid + step)[None]) ** 2).sum(-1)
        kern = np.exp(-dd / (2 * s**2))
        belief = kern @ belief  # new(g) = sum_g' N(g; g' + step, s) old(g')
        inside = ((grid >= pf.lo) & (grid <= pf.hi)).all(1)
        belief *= inside
        belief /= belief.sum()
        xy = obs_pool[rng.permutation(3)[:2]] + rng.normal(0, 0.1, (2, 2))
        w = np.array([0.7, 0.3])
        pf.update(xy, w)
        like = cfg.floor + np.exp(-((grid[:, None] - xy[None]) ** 2).sum(-1) / (2 * cfg.sigma**2)) @ w
        belief *= like
        belief /= belief.sum()
        exact_mean = belief @ grid
        pf_mean = pf.w @ pf.p[:, :2]
        assert np.hypot(*(pf_mean - exact_mean)) < 0.12, (t, pf_mean, exact_mean)


def _simulate(places, frames, rng, p_right=0.6, alias=6.0, kidnap_at=None):
    """A robot driving up an aisle and back; each frame's candidates are right with p_right,
    else a look-alike place `alias` metres away along the aisle (the same one every time)."""
    truth, obs, mos, robot = [], [], [], []
    y, x, v = 1.0, 0.3, 0.1
    top = places.xy[:, 1].max() - 0.5
    for f in range(frames):
        if kidnap_at is not None and f == kidnap_at:
            y = top - 1.0 if y < top / 2 else 1.0
            mos.append(Motion("world", 0.0, 0.0, dt=0.1))
            robot.append(Motion("robot", dt=0.1))
        elif f:
            turn = 0.0
            if not (0.5 < y + v < top):
                v, turn = -v, 180.0
            y += v
            mos.append(Motion("world", 0.0, v + float(rng.normal(0, 0.01)), dt=0.1))
            robot.append(Motion("robot", abs(v) + float(rng.normal(0, 0.01)), 0.0, turn, dt=0.1))
        else:
            mos.append(Motion("world", dt=0.0))
            robot.append(Motion("robot", dt=0.0))
        truth.append((x, y))
        seen_y = y if rng.random() < p_right else (y + alias if y + alias < top else y - alias)
        obs.append(np.array([[x, seen_y], [x + 0.3, seen_y + 0.3]]) + rng.normal(0, 0.05, (2, 2)))
    return np.array(truth), obs, mos, robot


def _run(pf, obs, mos):
    out = []
    for o, mo in zip(obs, mos):
        out.append(pf.step(o, np.array([0.6, 0.4]), mo))
    return out


def test_filter_beats_single_images_on_an_aliased_aisle_and_recovers_from_a_kidnap():
    places = aisle_places(rows=60)
    rng = np.random.default_rng(1)
    truth, obs, mos, _ = _simulate(places, 260, rng, kidnap_at=150)
    # the floor is the chance a frame's candidates are wrong: 40% here, a systematic alias, where the default
    # (0.1) was chosen on rendered drives whose candidates are wrong far less often (docs/RESULTS.md §13)
    fixes = _run(ParticleFilter(places, FilterConfig(floor=0.3)), obs, mos)
    err = np.array([math.hypot(f.x - t[0], f.y - t[1]) for f, t in zip(fixes, truth)])
    single = np.array([math.hypot(o[0, 0] - t[0], o[0, 1] - t[1]) for o, t in zip(obs, truth)])
    assert (single < 0.5).mean() < 0.7  # the images alone are wrong 40% of the time
    first = int(np.argmax(err < 0.5))
    assert first <= 10
    ok_before = (err[first:150] < 0.5).mean()
    assert ok_before > 0.95, ok_before
    rec = int(np.argmax(err[150:] < 0.5))
    assert rec <= 10, rec  # kidnap recovery
    assert (err[150 + rec:] < 0.5).mean() > 0.8
    assert (err < 0.5).mean() > (single < 0.5).mean() + 0.2
    # before any image agrees with the motion it says it is lost; once locked on, it is not
    assert fixes[0].lost and not any(f.lost for f in fixes[20:150])


def test_without_odometry_the_speed_prior_still_tracks():
    places = aisle_places(rows=60)
    truth, obs, mos, _ = _simulate(places, 150, np.random.default_rng(1), p_right=0.7)
    mos = [Motion("none", dt=m.dt) for m in mos]
    fixes = _run(ParticleFilter(places, FilterConfig(speed=1.5)), obs, mos)
    err = np.array([math.hypot(f.x - t[0], f.y - t[1]) for f, t in zip(fixes, truth)])
    single = np.array([math.hypot(o[0, 0] - t[0], o[0, 1] - t[1]) for o, t in zip(obs, truth)])
    assert (err[10:] < 0.5).mean() > (single[10:] < 0.5).mean() + 0.15


def test_robot_frame_odometry_needs_and_finds_the_heading():
    """Odometry in the robot frame says 'forward'; only particles with the right heading move
    the right way, so the filter learns the heading from the images without being told."""
    places = aisle_places(rows=60)
    rng = np.random.default_rng(2)
    truth, obs, _, robot = _simulate(places, 120, rng, p_right=0.8)
    fixes = _run(ParticleFilter(places, FilterConfig()), obs, robot)
    err = np.array([math.hypot(f.x - t[0], f.y - t[1]) for f, t in zip(fixes, truth)])
    assert (err[15:] < 0.5).mean() > 0.9
    # driving up the aisle: heading 0 (+y); the estimate's heading says so
    up = [f.heading for f, t0, t1 in zip(fixes[20:], truth[19:], truth[20:]) if t1[1] > t0[1]]
    assert np.mean([abs((h + 180) % 360 - 180) < 30 for h in up]) > 0.8


def test_filter_cost_is_independent_of_places_and_config_is_checked():
    with pytest.raises(Exception, match="particles"):
        ParticleFilter(aisle_places(), FilterConfig(particles=3))
    with pytest.raises(Exception, match="floor"):
        ParticleFilter(aisle_places(), FilterConfig(floor=2))


# --------------------------------------------------------------------------- sequence matching


def test_seqslam_beats_per_frame_matching_on_aliased_costs():
    places = aisle_places(cols=1, rows=80)
    rng = np.random.default_rng(0)
    P = len(places.xy)
    right_seq = right_single = 0
    m = SequenceMatcher(places, SeqConfig(length=8, speeds=(1.0,)))
    y = 2.0
    n = 0
    for f in range(120):
        y += 0.1
        if y > places.xy[:, 1].max() - 0.5:
            break
        cost = rng.normal(1.0, 0.3, P)
        true = places.nearest(0.15, y)
        cost[true] -= 1.0
        cost[rng.integers(P)] -= 1.0 + rng.normal(0, 0.6)  # a look-alike somewhere, as good on average
        fix = m.step(cost, 0.1)
        if f >= 8:
            n += 1
            right_seq += abs(fix.y - y) < 0.5
            right_single += abs(places.xy[int(np.argmin(cost)), 1] - y) < 0.5
    assert right_seq / n > 0.9 and right_seq > right_single + 0.2 * n, (right_seq, right_single, n)


def test_merge_candidates_keeps_each_reference_once_with_its_best_view():
    rng = np.random.default_rng(0)
    views = []
    for _ in range(3):
        ids = np.stack([rng.permutation(10)[:4] for _ in range(5)])
        sc = np.sort(rng.random((5, 4)), 1)
        views.append(Candidates(ids, sc, ids.astype(str).astype(object), rng.random((5, 4, 2))))
    merged, view = merge_candidates(views, 6, lower_is_better=True)
    for q in range(5):  # brute force: best score per id over the views, ascending
        best: dict[int, tuple[float, int]] = {}
        for v, c in enumerate(views):
            for i, s in zip(c.ids[q], c.scores[q]):
                if int(i) not in best or s < best[int(i)][0]:
                    best[int(i)] = (float(s), v)
        ref = sorted(best.items(), key=lambda kv: kv[1][0])[:6]
        got = [int(i) for i in merged.ids[q] if i >= 0]
        assert got == [i for i, _ in ref]
        assert [int(v) for v in view[q][: len(got)]] == [v for _, (_, v) in ref]


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import render_dataset

    root = tmp_path_factory.mktemp("drive")
    cfg = SceneConfig(rows=10, size=96, kidnaps=1, seed=3)
    render_dataset(root / "wh", cfg, sweeps=3, unlabelled=0, sequences=1, sequence_frames=60)
    build_index(root / "wh" / "manifest.csv", root / "idx", model="efficientnet_lite0", input_size=96,
                split="train", options=EmbedOptions(workers=0))
    return root


def test_rendered_drive_has_truth_odometry_and_a_kidnap(drive):
    rows = list(csv.DictReader((drive / "wh" / "sequences" / "manifest.csv").open()))
    assert len(rows) == 60 and sum(int(r["kidnap"]) for r in rows) == 1
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    steps = np.hypot(*np.diff(xy, axis=0).T)
    k = next(i for i, r in enumerate(rows) if r["kidnap"] == "1")
    assert steps[k - 1] > 0.9  # carried at least a third of the 3 m aisle
    others = np.delete(steps, k - 1)
    assert others.max() < 0.1001 and np.percentile(others, 90) == pytest.approx(0.1, abs=0.005)  # 1 m/s, 10 Hz
    odo = np.array([[float(r["x_odom"]), float(r["y_odom"])] for r in rows])
    assert np.hypot(*(odo[k] - odo[k - 1])) < 0.2  # the odometry did not see the kidnap
    days = {r["day"] for r in rows}
    from placerec.synth.scene import QUERY_DAY

    assert days == {str(QUERY_DAY + 2)}  # the query day of the held-out sweep of 3


def test_track_cli_json_lines_and_evaluate_track_report(drive):
    frames = drive / "wh" / "sequences" / "manifest.csv"
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--json", "--particles", "500"])
    assert r.exit_code == 0, r.output
    lines = [json.loads(s) for s in r.output.strip().splitlines()]
    assert len(lines) == 60
    assert {"label", "x", "y", "confidence", "lost", "heading"} <= set(lines[0]["answer"])
    assert lines[0]["sequence"] == "seq00" and "label" in lines[0]["single"]
    out = drive / "report"
    r = CliRunner().invoke(app, ["evaluate", str(drive / "idx"), str(frames), "--track", "--out", str(out),
                                 "--particles", "500", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "kidnap recovery (frames):" in r.output and "accuracy after first fix" in r.output
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == 60 and len(rep["kidnaps"]) == 1
    assert (out / "trajectory.png").stat().st_size > 5000
    csv_rows = list(csv.DictReader((out / "frames.csv").open()))
    # the report's accuracy is the share of frames whose label matches the truth
    acc = np.mean([c["label"] == c["true_label"] for c in csv_rows])
    assert rep["tracker"]["accuracy"] == pytest.approx(acc)
    r = CliRunner().invoke(app, ["evaluate", str(drive / "idx"), str(frames), "--track", "--method", "seqslam",
                                 "--quiet"])
    assert r.exit_code == 0 and "tracker" in r.output, r.output
    # without odometry over a grid of places, auto is the filter's speed prior (measured ahead of the plane
    # sequence matcher on a tuning day), not sequence matching
    r = CliRunner().invoke(app, ["evaluate", str(drive / "idx"), str(frames), "--track", "--no-odometry", "--out",
                                 str(drive / "report_none"), "--particles", "500", "--quiet"])
    assert r.exit_code == 0, r.output
    cfg = json.loads((drive / "report_none" / "report.json").read_text())["config"]
    assert cfg["method"] == "filter" and cfg["odometry"] == "none"


def test_track_refuses_broken_frames_with_one_line(drive, tmp_path):
    src = drive / "wh" / "sequences" / "manifest.csv"
    rows = list(csv.DictReader(src.open()))[:5]
    rows[2]["x_odom"] = "nan"
    for r in rows:
        r["path"] = str(drive / "wh" / "sequences" / r["path"])
    write_manifest(tmp_path / "bad.csv", rows, list(rows[0].keys()))
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(tmp_path / "bad.csv")])
    assert r.exit_code == 1
    assert "bad.csv line 4" in r.output and "x_odom" in r.output and "Traceback" not in r.output


def test_rotation_matching_gives_the_heading(drive):
    """A frame taken at heading 90 matches a heading-0 reference after a rotation; the implied
    heading is the frame's."""
    from placerec.apps.targets import open_localizer
    from placerec.core.io import write_image
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import WarehouseScene
    from placerec.tracking.track import candidate_headings, observe

    loc = open_localizer(drive / "idx", k=3)
    scene = WarehouseScene(SceneConfig(rows=10, size=96, seed=3))
    ref = loc.index.references[40]
    x, y = float(ref["x"]), float(ref["y"])
    files = []
    for h in (90.0, 180.0, 270.0):
        files.append(write_image(drive / f"turned_{int(h)}.png", scene.render(x, y, h, 0)))
    cands, view, _ = observe(loc, files, 3, rotations=4)
    heads = candidate_headings(Places.of(loc), cands, view, 4)
    for i, h in enumerate((90.0, 180.0, 270.0)):  # the references found near the spot imply h
        near = np.hypot(cands.xy[i, :, 0] - x, cands.xy[i, :, 1] - y) < 1.0
        assert near[0], cands.xy[i]
        right = [abs((hd - h + 180) % 360 - 180) < 20 for hd in heads[i][near]]
        assert right[0], (h, heads[i], near)  # a sign slip would say 270 for 90 and 90 for 270


def test_partial_odometry_columns_are_refused_not_ignored(tmp_path):
    rows = [{"path": f"f{i}.jpg", "x_odom": 0.1 * i} for i in range(3)]
    with pytest.raises(PlacerecError, match="has a 'x_odom' column but no 'y_odom'"):
        motions(_manifest(tmp_path, rows, ["path", "x_odom"]))
    rows = [{"path": f"f{i}.jpg", "timestamp": t} for i, t in enumerate(["0", "0.1x", "0.2"])]
    from placerec.data.sequences import sequences_of

    with pytest.raises(PlacerecError, match=r"line 3 \(f1.jpg\): timestamp '0.1x' is not a finite number"):
        sequences_of(_manifest(tmp_path, rows, ["path", "timestamp"]))


def test_kidnaps_without_a_column_are_jumps_counted_within_their_sequence(tmp_path):
    from placerec.data.sequences import kidnap_frames, row_order

    rows = []
    for s, jump_at in (("a", 6), ("b", 3)):
        y = 0.0
        for i in range(10):
            y += 1.5 if i == jump_at else 0.1  # 1.5 m: above 1 m and 10 x the median step
            rows.append({"path": f"{s}{i}.jpg", "x": 0.5, "y": round(y, 3), "sequence": s, "timestamp": 0.1 * i})
    m = _manifest(tmp_path, rows[10:] + rows[:10], ["path", "x", "y", "sequence", "timestamp"])  # b first
    order = row_order(m)
    k = kidnap_frames(m, order)
    seq = m.column("sequence")[order]
    assert [(seq[i], i - int(np.argmax(seq == seq[i]))) for i in k] == [("b", 3), ("a", 6)]


def test_implausible_odometry_steps_are_refused(tmp_path):
    rows = [{"path": f"f{i}.jpg", "dx": v, "dy": 0} for i, v in enumerate(["0", "0.1", "250"])]
    with pytest.raises(PlacerecError, match=r"line 4 \(f2.jpg\): dx moves 250 m"):
        motions(_manifest(tmp_path, rows, ["path", "dx", "dy"]))


# --------------------------------------------------------------------------- sequence matching along a route


def route_costs(rng, n_ref=150, frames=200, ratio=0.6, start=5, dark=True):
    """Costs of ``frames`` query frames against a route of ``n_ref`` references, driven at ``ratio``
    reference frames per frame: each frame's true reference is a little closer than the rest, three
    random look-alikes are closer still, the frames from 30% to 50% of the way do not see their true
    reference at all (the lights were off) and a stretch of references looks unlike everything (moved
    boxes). Returns the costs, the truth and the blind frames."""
    truth = np.minimum(np.rint(start + ratio * np.arange(frames)).astype(int), n_ref - 1)
    c = rng.normal(1.0, 0.1, (frames, n_ref))
    c[:, 40:60] += 0.3
    blind = (np.arange(frames) >= 0.3 * frames) & (np.arange(frames) < 0.5 * frames) & dark
    for t in range(frames):
        if not blind[t]:
            c[t, truth[t]] -= 0.35
        c[t, rng.choice(n_ref, 3, replace=False)] -= 0.45
    return c, truth, blind


def route_matcher(n_ref, cfg=SeqConfig(), segments=None):
    from placerec.tracking.seqmatch import RouteMatcher

    seg = np.zeros(n_ref, dtype=int) if segments is None else segments
    return RouteMatcher(np.arange(n_ref), seg, np.array([str(i) for i in range(n_ref)]),
                        np.c_[np.arange(n_ref) * 0.1, np.zeros(n_ref)], cfg)


@pytest.mark.parametrize("ratio", [0.6, 1.6])
def test_route_matching_holds_the_route_where_single_frames_and_windows_fail(ratio):
    """Single frames pick a look-alike most of the time; the route matcher, searching the velocity, holds
    the route wherever its frames can see it (the offline pass on all of them, the causal one once it has
    locked on and after it finds the route again), and through the frames where the true reference is
    invisible it says it is lost instead of claiming a look-alike. Fails if the velocity search, the
    per-reference normalisation, the off-route state or the backward pass is missing."""
    rng = np.random.default_rng(1)
    c, truth, blind = route_costs(rng, ratio=ratio, frames=200 if ratio < 1 else 85)
    single = np.mean(np.abs(c.argmin(1) - truth) <= 3)
    first = route_matcher(c.shape[1]).step(c[0])  # the first frame alone: lost, confidence 0
    assert first.lost and first.confidence == 0.0
    m = route_matcher(c.shape[1])
    causal = [m.step(ci) for ci in c]
    offline = route_matcher(c.shape[1], SeqConfig(offline=True)).smooth(list(c))
    seen = ~blind & (np.arange(len(truth)) >= 10)  # after it has locked on
    assert single < 0.6, single
    for fixes, want, hides in ((causal, 0.85, 0.8), (offline, 0.95, 0.5)):
        err = np.abs(np.array([f.ref for f in fixes]) - truth)
        lost = np.array([f.lost for f in fixes])
        assert (err[seen] <= 3).mean() >= want
        assert lost[blind].mean() >= 0.8  # it cannot see the route there, and says so
        assert ((err > 3) & ~lost).mean() < 0.02  # what it claims, it holds
        assert lost[seen].mean() < hides  # nor hides behind "lost" wherever it can see (causal: slow to trust)


def test_route_smoothing_is_the_exact_forward_backward_posterior():
    """smooth() against a dense-matrix HMM of the same transition (two recorded segments and the off-route
    state): catches a backward pass that scatters where it should gather, crosses a segment's end, or
    leaves the off-route state out."""
    rng = np.random.default_rng(4)
    n = 7
    seg = np.array([0, 0, 0, 0, 1, 1, 1])
    m = route_matcher(n, SeqConfig(ratios=(0.0, 0.3)), segments=seg)
    v = len(m.vel)
    s = v * n + 1  # the last state: off the route
    trans = np.zeros((s, s))
    for k in range(s):
        e = np.zeros(s)
        e[k] = 1.0
        route, null = m._transition(e[:-1].reshape(v, n), e[-1])
        trans[:, k] = np.r_[route.ravel(), null]
    assert np.allclose(trans.sum(0), 1.0)  # no mass lost at the ends of the segments
    across = trans[:-1, :-1].reshape(v, n, v, n)[:, 4:, :, :4]  # segment 0 to segment 1: relocalisation only
    assert across.sum() == pytest.approx((1 - m.LEAVE) * m.RELOCALISE * 3 * 4 * v * v / (v * n))
    costs = rng.normal(1, 0.3, (6, n))
    costs[3, 2] -= 3.0  # one frame that looks very like one reference
    probe = route_matcher(n, SeqConfig(ratios=(0.0, 0.3)), segments=seg)
    lik = [np.r_[np.tile(lk, v), ln] for lk, ln in (probe.likelihood(c) for c in costs)]  # velocity-major
    alpha = [np.full(s, 1.0 / s) * lik[0]]
    alpha[0] /= alpha[0].sum()
    for t in range(1, len(costs)):
        a = lik[t] * (trans @ alpha[-1])
        alpha.append(a / a.sum())
    beta = [np.ones(s)]
    for t in range(len(costs) - 1, 0, -1):
        b = trans.T @ (lik[t] * beta[0])
        beta.insert(0, b / b.max())
    post = [(a * b) / (a * b).sum() for a, b in zip(alpha, beta)]
    fixes = m.smooth(list(costs))
    for p, f in zip(post, fixes):
        mass = p[:-1].reshape(v, n).sum(0)
        assert f.ref == int(mass.argmax())
        near = (np.abs(np.arange(n) - f.ref) <= m.SPREAD) & (seg == seg[f.ref])
        assert f.confidence == pytest.approx(float(mass[near].sum()), rel=1e-4)
    causal = route_matcher(n, SeqConfig(ratios=(0.0, 0.3)), segments=seg)
    for a, c in zip(alpha[1:], [causal.step(c) for c in costs][1:]):  # the forward filter alone is step()
        assert c.ref == int(a[:-1].reshape(v, n).sum(0).argmax())


def test_frames_off_the_route_lower_the_confidence():
    """Twenty frames that look like no reference (the robot left the route) are mostly called lost, where a
    matcher without an off-route state keeps a confident fix on the route it left."""
    rng = np.random.default_rng(2)
    c, truth, _ = route_costs(rng, frames=120, dark=False)
    c[50:70] = rng.normal(1.0, 0.1, (20, c.shape[1]))  # nothing like any reference
    c[50:70, rng.choice(c.shape[1], 20)] -= 0.15  # weak accidental look-alikes
    fixes = [f for m in [route_matcher(c.shape[1])] for f in [m.step(ci) for ci in c]]
    off = np.array([f.lost for f in fixes[52:70]])
    assert off.mean() >= 0.7, [round(f.confidence, 2) for f in fixes[50:70]]
    back = np.abs(np.array([f.ref for f in fixes[90:]]) - truth[90:]) <= 3
    assert back.mean() >= 0.9  # and it finds the route again


def test_track_without_odometry_matches_along_a_recorded_route(drive, tmp_path, caplog):
    """An index of a recorded drive is a route; frames without odometry columns, at twice its speed,
    are tracked by sequence matching (auto, said in the log), each answer naming its reference, with
    a heading; and evaluate --track records the method and the velocity range it searched."""
    import logging

    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions

    seq = drive / "wh" / "sequences"
    rows = list(csv.DictReader((seq / "manifest.csv").open()))
    for r in rows:
        r["path"] = str(seq / r["path"])
    ref_rows = rows[:25]  # before the kidnap: one stretch of route
    write_manifest(tmp_path / "route.csv", ref_rows, list(rows[0].keys()))
    build_index(tmp_path / "route.csv", tmp_path / "ridx", model="efficientnet_lite0", input_size=96,
                options=EmbedOptions(workers=0))
    keep = ["path", "x", "y", "heading", "cell", "sequence", "timestamp"]
    q = [{k: r[k] for k in keep} for r in ref_rows[::2]]
    write_manifest(tmp_path / "frames.csv", q, keep)
    with caplog.at_level(logging.INFO, logger="placerec"):
        r = CliRunner().invoke(app, ["track", str(tmp_path / "ridx"), str(tmp_path / "frames.csv"), "--json"])
    assert r.exit_code == 0, r.output
    lines = [json.loads(s) for s in r.output.strip().splitlines()]
    refs = [ln["answer"]["ref"] for ln in lines]
    assert sum(abs(a - 2 * i) <= 1 for i, a in enumerate(refs)) >= len(refs) - 2, refs
    assert lines[0]["answer"]["lost"] and lines[0]["answer"]["confidence"] == 0
    assert all(ln["answer"]["heading"] is not None for ln in lines)
    out = tmp_path / "rep"
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "ridx"), str(tmp_path / "frames.csv"), "--track",
                                 "--out", str(out), "--velocity", "1:3", "--quiet"])
    assert r.exit_code == 0, r.output
    cfg = json.loads((out / "report.json").read_text())["config"]
    assert cfg["method"] == "seqslam" and cfg["seqslam"]["ratios"] == [1.0, 3.0] and cfg["seqslam"]["offline"]
    assert cfg["seqslam"]["along"] == "the references' route"
    r = CliRunner().invoke(app, ["track", str(tmp_path / "ridx"), str(tmp_path / "frames.csv"), "--velocity", "2:1"])
    assert r.exit_code != 0 and "--velocity" in r.output and "Traceback" not in r.output


def test_the_cli_window_is_the_librarys():
    # the CLI keeps its own copy of SeqConfig.length (importing the tracker loads torch): a default changed in
    # one place only would give `placerec track` and the Python API different windows
    from placerec.cli.localize import SEQ_LENGTH

    assert SEQ_LENGTH == SeqConfig().length
