"""placerec serve: one loaded model, one JSON line per request, errors answered not raised, and a
tracker that keeps its state between requests."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import numpy as np
import pytest
from cli_run import HANG_S

from placerec.apps.serve import Server
from placerec.apps.targets import open_localizer
from placerec.inference.build import QUERY_ROTATIONS
from placerec.inference.options import EmbedOptions


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from placerec.inference.build import build_index
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import render_dataset

    root = tmp_path_factory.mktemp("serve")
    render_dataset(root / "wh", SceneConfig(rows=10, size=96, seed=5), sweeps=3, unlabelled=0, sequences=1,
                   sequence_frames=40)
    build_index(root / "wh" / "manifest.csv", root / "idx", model="efficientnet_lite0", input_size=96,
                split="train", options=EmbedOptions(workers=0))
    return root


def test_answers_match_query_and_errors_keep_the_loop_alive(drive):
    loc = open_localizer(drive / "idx", k=5, options=EmbedOptions(workers=0))
    rows = list(csv.DictReader((drive / "wh" / "manifest.csv").open()))
    imgs = [str(drive / "wh" / r["path"]) for r in rows if r["split"] == "test"][:3]
    # the last: a path as a JSON string is the bare path's request (a new user's: it was "bad request")
    lines = [imgs[0], "", "/no/such.jpg", "{not json", json.dumps({"path": imgs[1]}), imgs[2], json.dumps(imgs[2])]
    out = io.StringIO()
    n = Server(loc).run(lines, out)
    got = [json.loads(s) for s in out.getvalue().splitlines()]
    assert n == 6 and len(got) == 6  # the blank line is no request
    assert got[5]["answer"] == got[4]["answer"] and got[5]["neighbors"] == got[4]["neighbors"]
    assert "such.jpg" in got[1]["error"] and "not JSON" in got[2]["error"]
    ref = loc.query([imgs[0], imgs[1], imgs[2]])
    one = loc.query(str(imgs[0]))  # one path, not a list (issue #42: the string was walked letter by letter)
    assert len(one) == 1 and [nb["id"] for nb in one[0].neighbors] == [nb["id"] for nb in ref[0].neighbors]
    for g, r in zip([got[0], got[3], got[4]], ref):  # same answer as placerec query
        assert g["answer"]["label"] == r.answer.label and g["ms"] > 0
        assert [nb["id"] for nb in g["neighbors"]] == [nb["id"] for nb in r.neighbors]


def test_serve_rotations_apply_to_single_images(drive):
    """Bug caught (issue #42 review): serve --rotations 1 without --track was ignored (each answer still
    searched the index's 4 turns), and --rotations 1000 ran at 30 s an answer where every other command caps it."""
    loc = open_localizer(drive / "idx", k=5, options=EmbedOptions(workers=0))
    assert loc.rotations == QUERY_ROTATIONS  # the index's own
    assert Server(loc).rotations == QUERY_ROTATIONS and loc.rotations == QUERY_ROTATIONS
    Server(loc, rotations=1)
    assert loc.rotations == 1
    rows = list(csv.DictReader((drive / "wh" / "manifest.csv").open()))
    img = next(str(drive / "wh" / r["path"]) for r in rows if r["split"] == "test")
    with loc.single_view():
        want = loc.query([img])[0]
    out = io.StringIO()
    Server(loc, rotations=1).run([img], out)
    got = json.loads(out.getvalue())
    assert [nb["id"] for nb in got["neighbors"]] == [nb["id"] for nb in want.neighbors]
    r = subprocess.run([sys.executable, "-c", "from placerec.cli.main import main; main()", "serve", str(drive / "idx"),
                        "--rotations", "1000"],
                       capture_output=True, text=True, input="")
    assert r.returncode == 2 and "--rotations" in r.stderr and "36" in r.stderr
    # a tracker asked for without --track was accepted and never ran (a new user's pass)
    r = subprocess.run([sys.executable, "-c", "from placerec.cli.main import main; main()", "serve", str(drive / "idx"),
                        "--method", "seqslam"], capture_output=True, text=True, input="")
    assert r.returncode == 2 and "add --track" in r.stderr and "Traceback" not in r.stderr


def test_tracking_server_keeps_state_and_follows_the_drive(drive):
    loc = open_localizer(drive / "idx", k=10, options=EmbedOptions(workers=0))
    rows = list(csv.DictReader((drive / "wh" / "sequences" / "manifest.csv").open()))
    reqs = []
    for i, r in enumerate(rows):
        q = {"path": str(drive / "wh" / "sequences" / r["path"]), "dt": 0.1 if i else 0.0, "dx": 0.0, "dy": 0.0}
        if i:  # robot-frame odometry from the odometry poses, as a robot would send it
            p = rows[i - 1]
            h0, h1 = float(p["heading_odom"]), float(r["heading_odom"])
            turn = (h1 - h0 + 180) % 360 - 180
            mid = np.radians(h0 + turn / 2)
            ddx, ddy = float(r["x_odom"]) - float(p["x_odom"]), float(r["y_odom"]) - float(p["y_odom"])
            q.update(dx=-np.sin(mid) * ddx + np.cos(mid) * ddy, dy=-np.cos(mid) * ddx - np.sin(mid) * ddy,
                     dheading=turn)
        reqs.append(json.dumps(q))
    srv = Server(loc, track=True, rotations=8)
    out = io.StringIO()
    srv.run(reqs + [json.dumps({"reset": True}), json.dumps({"path": reqs and json.loads(reqs[0])["path"],
                                                              "dx": "fast"})], out)
    got = [json.loads(s) for s in out.getvalue().splitlines()]
    assert got[-2] == {"reset": True} and "not a number" in got[-1]["error"]
    fixes = got[:-2]
    # the server is the batch tracker, one frame at a time: same candidates, same filter draws
    from placerec.data.manifest import read_manifest
    from placerec.tracking.track import track

    batch = track(loc, read_manifest(drive / "wh" / "sequences" / "manifest.csv"), rotations=8)
    est = np.array([[f["answer"]["x"], f["answer"]["y"]] for f in fixes])
    ref = np.array([[r.fix.x, r.fix.y] for r in batch])
    assert np.median(np.hypot(*(est - ref).T)) < 0.02, np.hypot(*(est - ref).T)
    assert [f["single"]["label"] for f in fixes] == [r.single["label"] for r in batch]
    assert [f["answer"]["lost"] for f in fixes] == [r.fix.lost for r in batch]
    assert {"label", "confidence", "heading"} <= set(fixes[5]["answer"])


def test_cli_serve_over_a_pipe(drive):
    rows = list(csv.DictReader((drive / "wh" / "manifest.csv").open()))
    img = str(drive / "wh" / rows[-1]["path"])
    cmd = [sys.executable, "-c", "from placerec.cli.main import main; main()", "serve", str(drive / "idx")]
    p = subprocess.run(cmd, input=f"{img}\n/missing.jpg\n", capture_output=True, text=True, timeout=HANG_S)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [json.loads(s) for s in p.stdout.splitlines()]
    assert len(lines) == 2 and "answer" in lines[0] and "error" in lines[1]


def test_malformed_and_implausible_requests_are_refused_and_the_tracker_survives(drive):
    loc = open_localizer(drive / "idx", k=10, options=EmbedOptions(workers=0))
    rows = list(csv.DictReader((drive / "wh" / "sequences" / "manifest.csv").open()))
    img = str(drive / "wh" / "sequences" / rows[0]["path"])
    srv = Server(loc, track=True, rotations=1)
    bad = [{"path": 5}, {"path": None}, [1, 2], {"path": img, "dx": True}, {"path": img, "dx": 1e308},
           {"path": img, "dheading": 720}, {"path": img, "dt": -1}, {"reset": "yes"}, {"path": img, "reset": True}]
    for req in bad:
        r = srv.handle(json.dumps(req))
        assert r is not None and "error" in r, (req, r)
    assert "at most" in srv.handle("x" * 70000)["error"] and len(srv.handle("x" * 70000)["error"]) < 200
    good = srv.handle(json.dumps({"path": img, "dx": 0.1, "dy": 0.0}))
    assert good["answer"]["x"] is not None and np.isfinite(good["answer"]["x"])  # the filter was not broken


def test_a_pure_turn_is_odometry():
    """#31: {"dheading": 30} without dx/dy was read as no odometry at all."""
    from placerec.apps.serve import _motion

    m = _motion({"path": "a.jpg", "dheading": 30}, rate=10.0)
    assert (m.frame, m.forward, m.left, m.turn) == ("robot", 0.0, 0.0, 30.0)
    assert _motion({"path": "a.jpg"}, rate=10.0).frame == "none"


def test_sequence_matching_server_is_the_causal_tracker_one_frame_at_a_time(drive, tmp_path):
    """An index of a recorded drive is a route: serve --track (auto) matches along it without odometry,
    frame by frame exactly as track does in one batch (same references, same headings); a reset forgets."""
    from placerec.data.manifest import read_manifest, write_manifest
    from placerec.inference.build import build_index
    from placerec.tracking.track import track

    seq = drive / "wh" / "sequences"
    rows = list(csv.DictReader((seq / "manifest.csv").open()))[:30]
    for r in rows:
        r["path"] = str(seq / r["path"])
    write_manifest(tmp_path / "route.csv", rows, list(rows[0].keys()))
    build_index(tmp_path / "route.csv", tmp_path / "ridx", model="efficientnet_lite0", input_size=96,
                options=EmbedOptions(workers=0))
    keep = ["path", "x", "y", "heading", "cell", "sequence", "timestamp"]
    write_manifest(tmp_path / "frames.csv", [{k: r[k] for k in keep} for r in rows[::2]], keep)
    loc = open_localizer(tmp_path / "ridx", k=10, options=EmbedOptions(workers=0))
    srv = Server(loc, track=True, rotations=8)
    assert srv.method == "seqslam"
    out = io.StringIO()
    paths = [r["path"] for r in rows[::2]]
    srv.run(paths + [json.dumps({"reset": True}), paths[0]], out)
    got = [json.loads(s) for s in out.getvalue().splitlines()]
    batch = track(loc, read_manifest(tmp_path / "frames.csv"), rotations=8)
    assert [g["answer"]["ref"] for g in got[:len(paths)]] == [r.fix.ref for r in batch]
    assert [g["answer"]["heading"] for g in got[:len(paths)]] == pytest.approx([r.fix.heading for r in batch])
    assert got[len(paths)] == {"reset": True} and got[-1]["answer"]["lost"]  # after the reset: one frame, lost
