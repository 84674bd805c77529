"""Videos and cameras where query, track and serve take frames: frames in order with the container's
times, thinned, a cut or corrupt file named in one line, answers the same as for the frames as images;
and hloc's retrieval pairs."""

from __future__ import annotations

import csv
import json
import logging

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from placerec.cli.main import app
from placerec.data.video import frames, is_camera, is_video

FPS = 10.0


def drive_frames(small_drive):
    """The first 24 frames of the drive, in order."""
    seq = small_drive / "wh" / "sequences"
    return [seq / r["path"] for r in list(csv.DictReader((seq / "manifest.csv").open()))[:24]]


def write_video(path, images, fourcc="MJPG"):
    h, w = images[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), FPS, (w, h))
    assert out.isOpened()
    for im in images:
        out.write(im)
    out.release()
    return path


@pytest.fixture(scope="module")
def clip(small_drive, tmp_path_factory):
    """The drive's first 24 frames as an MJPEG AVI at 10 frames a second, and those frames."""
    imgs = [cv2.imread(str(p)) for p in drive_frames(small_drive)]
    return write_video(tmp_path_factory.mktemp("video") / "drive.avi", imgs), imgs


def test_frames_come_in_order_with_the_containers_times_and_thinned(clip):
    # plausible bugs: times counted from the decoder's position after the frame (one frame late), --every
    # keeping frames 1, N+1, ... instead of 0, N, ..., --fps keeping every frame
    video, imgs = clip
    got = list(frames(video))
    assert [f.index for f in got] == list(range(24))
    assert [f.time for f in got] == pytest.approx([i / FPS for i in range(24)])
    assert np.abs(got[5].image.astype(int) - imgs[5]).mean() < 6  # MJPEG: close, not equal
    assert [f.index for f in frames(video, every=5)] == [0, 5, 10, 15, 20]
    # 4 a second on average on a 10 fps clock (a new user's: the rule 'at least 0.25 s apart' gave 3.3)
    assert [f.index for f in frames(video, fps=4.0)] == [0, 3, 5, 8, 10, 13, 15, 18, 20, 23]


def test_ingest_a_video_then_a_cut_and_a_corrupt_one(clip, tmp_path, caplog):
    video, _ = clip
    r = CliRunner().invoke(app, ["ingest", str(video), "--out", str(tmp_path / "v"), "--every", "4", "-q"])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((tmp_path / "v" / "manifest.csv").open()))
    assert [(r["frame"], float(r["timestamp"]), r["sequence"]) for r in rows] == \
        [(str(i), i / FPS, "drive") for i in range(0, 24, 4)]
    assert json.loads((tmp_path / "v" / "ingest.json").read_text())["spacing"] == 4.0  # what thinning scales by
    assert all((tmp_path / "v" / r["path"]).is_file() for r in rows)
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])  # an AVI's header keeps its frame count: the cut is noticed
    with caplog.at_level(logging.WARNING):
        kept = list(frames(cut))
    assert 3 < len(kept) < 24 and "decoding stopped at frame" in caplog.text and "cut.avi" in caplog.text
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video" * 50)
    r = CliRunner().invoke(app, ["ingest", str(junk), "--out", str(tmp_path / "j")])
    assert r.exit_code == 1 and "junk.mp4: OpenCV cannot open this video" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "j").exists()


def test_query_and_serve_answer_a_video_as_its_frames(clip, small_drive, tmp_path):
    # plausible bugs: frames answered out of order or named by their temporary files; serve's stream
    # losing the frames' times; a video answered other than the frames placerec ingest writes
    video, _ = clip
    idx = small_drive / "idx"
    r = CliRunner().invoke(app, ["query", str(idx), str(video), "--every", "8", "--json", "--rotations", "1"])
    assert r.exit_code == 0, r.output
    got = [json.loads(s) for s in r.output.splitlines() if s.startswith("{")]
    assert [g["query"] for g in got] == [f"{video}#t={t:.3f}" for t in (0.0, 0.8, 1.6)]
    r = CliRunner().invoke(app, ["ingest", str(video), "--out", str(tmp_path / "v"), "--every", "8", "-q"])
    stills = sorted(str(p) for p in (tmp_path / "v" / "frames").iterdir())
    r = CliRunner().invoke(app, ["query", str(idx), *stills, "--json", "--rotations", "1"])
    ref = [json.loads(s) for s in r.output.splitlines() if s.startswith("{")]
    for g, s in zip(got, ref):
        assert [n["id"] for n in g["neighbors"]] == [n["id"] for n in s["neighbors"]]
    r = CliRunner().invoke(app, ["serve", str(idx), "--frames", str(video), "--every", "8", "--rotations", "1"])
    assert r.exit_code == 0, r.output
    served = [json.loads(s) for s in r.output.splitlines() if s.startswith("{")]
    assert [(s["frame"], s["time"]) for s in served] == [(0, 0.0), (8, 0.8), (16, 1.6)]
    assert [s["answer"]["label"] for s in served] == [g["answer"]["label"] for g in got]


def test_track_a_video_with_its_times(clip, small_drive, tmp_path):
    video, _ = clip
    r = CliRunner().invoke(app, ["track", str(small_drive / "idx"), str(video), "--fps", "5", "--json",
                                 "--tum", str(tmp_path / "run.tum")])
    assert r.exit_code == 0, r.output
    got = [json.loads(s) for s in r.output.splitlines() if s.startswith("{")]
    assert [g["query"] for g in got] == [f"{video}#t={i * 0.2:.3f}" for i in range(12)]
    stamps = [float(ln.split()[0]) for ln in (tmp_path / "run.tum").read_text().splitlines()
              if ln and not ln.startswith("#")]
    assert stamps and set(stamps) <= {round(i * 0.2, 6) for i in range(12)}  # the container's, not 1 / --rate


def test_cameras_are_told_from_files_and_stand_alone(small_drive, tmp_path, monkeypatch):
    assert is_camera("0") and is_camera("rtsp://10.0.0.2/stream") and not is_camera("0.mp4")
    assert is_video("a/B.MKV") and not is_video("a/b.png")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "7").write_bytes(b"")
    assert not is_camera("7")  # a file of that name is the file (a new user's)
    (tmp_path / "frames.mp4").mkdir()
    r = CliRunner().invoke(app, ["query", str(small_drive / "idx"), "frames.mp4"])
    assert r.exit_code == 1 and "frames.mp4: a folder, not a video file" in r.output
    # a new user's: the URL reached OpenCV as 'http:/127...' (a Path folds '//'), so no stream ever opened
    from placerec.apps.stream import frame_name

    # a camera's token and password stay out of every answer's name (a new user's)
    assert frame_name("http://me:pw@cam.local:8080/live.mjpg?Token=AbC", 1.5) == "http://cam.local:8080/live.mjpg#t=1.500"
    url = "http://127.0.0.1:9/cam.mjpg"  # nothing listens on the discard port
    for cmd in (["query", str(small_drive / "idx"), url], ["track", str(small_drive / "idx"), url, "--fps", "2"]):
        r = CliRunner().invoke(app, cmd)
        assert r.exit_code == 1 and f"{url}: the camera or stream cannot be opened" in r.output, r.output
    r = CliRunner().invoke(app, ["query", str(small_drive / "idx"), "0", "x.png"])
    assert r.exit_code == 2 and "a camera is answered alone" in r.output
    r = CliRunner().invoke(app, ["track", str(small_drive / "idx"), "0", "--tum", "t.tum"])
    assert r.exit_code == 2 and "--tum writes a finished track" in r.output


def test_thinned_frames_scale_the_default_velocity_only():
    # plausible bug (a new user's): --fps 2 on a 10 fps drive left sequence matching expecting 0.5-2
    # reference frames per frame where each kept frame is 5, so every frame was lost
    from placerec.cli.localize import _thinned_velocity
    from placerec.tracking.seqmatch import SeqConfig

    assert _thinned_velocity(None, 5.0) == "2.5:10" and _thinned_velocity(None, 1.0) == "0.5:2"
    assert _thinned_velocity("1:3", 5.0) == "1:3"  # the user's own range
    assert _thinned_velocity("0.5:2", 5.0) == "0.5:2"  # typed as the default is still typed (a new user's)
    SeqConfig(ratios=(4.0, 16.0)).check()
    assert len(SeqConfig(ratios=(4.0, 16.0)).route_velocities()) == len(SeqConfig().route_velocities()) == 16


def test_query_pairs_are_hlocs_format_relative_to_each_root(small_drive, tmp_path):
    # plausible bugs: absolute names (hloc joins them to its image_dir), the query's name relative to the
    # reference root, fewer or more than k lines a query, pairs not in rank order
    rows = list(csv.DictReader((small_drive / "wh" / "manifest.csv").open()))
    qdir = tmp_path / "queries" / "cam"
    qdir.mkdir(parents=True)
    tests = [r for r in rows if r["split"] == "test"][:2]
    for r in tests:
        (qdir / r["path"].replace("/", "_")).write_bytes((small_drive / "wh" / r["path"]).read_bytes())
    pairs = tmp_path / "pairs.txt"
    qs = sorted(qdir.iterdir())
    r = CliRunner().invoke(app, ["query", str(small_drive / "idx"), *map(str, qs), "--k", "3", "--pairs", str(pairs),
                                 "--json", "--rotations", "1"])
    assert r.exit_code == 0, r.output
    answers = [json.loads(s) for s in r.output.splitlines() if s.startswith("{")]
    lines = pairs.read_text().splitlines()
    assert len(lines) == 3 * len(qs)
    refs = {str((small_drive / "wh" / row["path"]).resolve()): row["path"] for row in rows}
    for i, a in enumerate(answers):
        mine = lines[3 * i: 3 * i + 3]
        assert {ln.split()[0] for ln in mine} == {qs[i].name}  # relative to the queries' folder
        assert [ln.split()[1] for ln in mine] == [refs[n["path"]] for n in a["neighbors"]]
    r = CliRunner().invoke(app, ["query", str(small_drive / "idx"), str(qs[0]), "--pairs", str(pairs)])
    assert r.exit_code == 2 and "--overwrite" in r.output  # the write rule: an earlier file is kept


def test_evaluate_pairs_name_queries_as_their_manifest_does(small_drive, tmp_path):
    # plausible bug: evaluate writing the pairs of the voted answers instead of the ranked neighbours, or
    # naming queries by absolute path
    man = small_drive / "wh" / "manifest.csv"
    pairs = tmp_path / "p.txt"
    r = CliRunner().invoke(app, ["evaluate", str(small_drive / "idx"), str(man), "--split", "test", "--k", "2",
                                 "--pairs", str(pairs), "--latency-samples", "0", "--rotations", "1"])
    assert r.exit_code == 0, r.output
    tests = [row["path"] for row in csv.DictReader(man.open()) if row["split"] == "test"]
    lines = pairs.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == [p for p in tests for _ in range(2)]
    assert all(not ln.split()[1].startswith("/") for ln in lines)
    r = CliRunner().invoke(app, ["evaluate", str(small_drive / "idx"), str(man), "--track", "--pairs", "x.txt"])
    assert r.exit_code == 2 and "--pairs" in r.output


def test_ctrl_c_says_interrupted_and_exits_130(monkeypatch, capsys):
    # a new user's: Ctrl-C while a video's frames were embedded exited 130 with nothing on stderr (click
    # returned the status instead of raising)
    import placerec.apps.targets as targets
    from placerec.cli.main import main

    def interrupted(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(targets, "open_localizer", interrupted)
    with pytest.raises(SystemExit) as e:
        main(["query", "idx", "x.png"])
    assert e.value.code == 130 and "interrupted" in capsys.readouterr().err
