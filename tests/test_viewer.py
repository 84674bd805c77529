"""--rerun: recordings that Rerun's own reader reads back with the entities, timelines and counts the
README documents, under the write rule (never over a file placerec did not write, never half a file)."""

from __future__ import annotations

import csv
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app

rr = pytest.importorskip("rerun")  # the [viz] extra (in [test], so CI runs these)


def _read(path: Path) -> tuple[Counter, set[str], dict[str, list]]:
    """Rows per entity, the timelines, and each entity's record batches (Rerun's RrdReader)."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    timelines: set[str] = set()
    batches: dict[str, list] = {}
    reader = RrdReader(str(path))
    assert [s.application_id for s in reader.recordings()] == ["placerec"]
    for ch in reader.stream():
        rows[ch.entity_path] += ch.num_rows
        timelines |= set(ch.timeline_names)
        batches.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return rows, timelines, batches


def _points(batches: list, column: str = "Points2D:positions") -> int:
    return sum(len(v) for b in batches if column in b.schema.names for v in b.column(column).to_pylist() if v)


def _strip(batches: list) -> int:
    """Points in the (one) line strip of a path entity."""
    strips = [s for b in batches for v in b.column("LineStrips2D:strips").to_pylist() if v for s in v]
    assert len(strips) == 1
    return len(strips[0])


@pytest.fixture(scope="module")
def drive(small_drive):
    return small_drive


def test_track_recording_holds_every_frame_the_map_and_the_particles(drive, tmp_path):
    """A frame logged at the wrong time (one timeline), the map logged per frame instead of once, the
    particles or thumbnails missing, or the truth path dropped would each change a count below."""
    frames = drive / "wh" / "sequences" / "manifest.csv"
    out = tmp_path / "run.rrd"
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--particles", "200", "--rerun", str(out),
                                 "--quiet"])
    assert r.exit_code == 0, r.output
    rows, timelines, batches = _read(out)
    n = 40
    assert {"frame", "timestamp"} <= timelines
    for entity in ("/query/image", "/query/top/0", "/query/top/2", "/query/distances", "/map/candidates",
                   "/map/particles", "/map/estimate", "/map/truth", "/tracker/confidence", "/tracker/lost"):
        assert rows[entity] == n, (entity, rows[entity])
    refs = sum(1 for _ in csv.DictReader((drive / "idx" / "references.csv").open()))
    assert rows["/map/references"] == 1 and _points(batches["/map/references"]) == refs
    assert _points(batches["/map/particles"]) == 200 * n
    assert _strip(batches["/map/trajectory/truth/seq00"]) == n  # one strip of n points
    assert "/tracker/costs" not in rows  # the filter ran, not sequence matching
    lost = [v[0] for b in batches["/tracker/lost"] for v in b.column("Scalars:scalars").to_pylist()]
    estimates = _strip(batches["/map/trajectory/estimate/seq00"])
    assert estimates == n - int(sum(lost))  # the estimated path holds the frames not lost

    # the write rule: no second recording over it without --overwrite; none over another program's file
    again = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--rerun", str(out), "--quiet"])
    assert again.exit_code == 2 and "--overwrite" in again.output
    theirs = tmp_path / "theirs.rrd"
    rec = rr.RecordingStream("someone_else")
    rec.save(str(theirs))
    rec.log("x", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    before = theirs.read_bytes()
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--rerun", str(theirs), "--overwrite"])
    assert r.exit_code == 2 and "another application" in r.output and theirs.read_bytes() == before
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--rerun", str(tmp_path / "a.txt")])
    assert r.exit_code == 2 and "FILE.rrd" in r.output


def test_evaluate_track_seqslam_records_the_costs_and_a_failed_run_leaves_no_file(drive, tmp_path, monkeypatch):
    frames = drive / "wh" / "sequences" / "manifest.csv"
    out = tmp_path / "seq.rrd"
    r = CliRunner().invoke(app, ["evaluate", str(drive / "idx"), str(frames), "--track", "--method", "seqslam",
                                 "--rerun", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    rows, _, batches = _read(out)
    assert rows["/tracker/costs"] == 40 and "/map/particles" not in rows and rows["/query/image"] == 40
    refs = list(csv.DictReader((drive / "idx" / "references.csv").open()))
    bars = [t for b in batches["/tracker/costs"] for v in b.column("BarChart:values").to_pylist() for t in v]
    sizes = {t["shape"][0] for t in bars}
    assert sizes in ({len(refs)}, {len({r["cell"] for r in refs})})  # a cost per reference (route) or place

    import placerec.tracking.viewing as viewing

    def broken(*a, **kw):
        raise RuntimeError("disk gone")

    monkeypatch.setattr(viewing.Viewer, "fix", broken)
    with pytest.raises(RuntimeError):
        CliRunner().invoke(app, ["evaluate", str(drive / "idx"), str(frames), "--track", "--rerun",
                                 str(tmp_path / "half.rrd"), "--quiet"], catch_exceptions=False)
    assert not (tmp_path / "half.rrd").exists() and not list(tmp_path.glob(".half.rrd.*"))


def test_recording_without_the_sdk_is_one_line(monkeypatch, tmp_path):
    import builtins

    from placerec.core.errors import PlacerecError
    from placerec.evaluation.viewer import ViewerTarget, open_viewer

    real = builtins.__import__

    def no_rerun(name, *a, **kw):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    with pytest.raises(PlacerecError, match=r"placerec\[viz\]"):
        with open_viewer(ViewerTarget.parse(tmp_path / "x.rrd"), "x"):
            pass
    assert not (tmp_path / "x.rrd").exists()


def test_odometry_recording_holds_the_sweeps_and_each_methods_path(tmp_path):
    """Every sweep as 3-D points and one path per method per drive; a recording of the wrong sweep
    (another frame's points) or of only the first method would change the counts."""
    from test_odometry import _room_sweep

    from placerec.data.manifest import write_manifest
    from placerec.odometry.lidar import compose, points_3d

    poses, rows = [(0.5, 0.0, 30.0)], []
    for _ in range(5):
        poses.append(compose(*poses[-1], 0.15, 0.0, 2.0))
    for i, p in enumerate(poses):
        np.savez(tmp_path / f"s{i}.npz", range=_room_sweep(p, bins=120))
        rows.append({"lidar": f"s{i}.npz", "x": p[0], "y": p[1], "heading": p[2], "sequence": "a"})
    write_manifest(tmp_path / "m.csv", rows, ["lidar", "x", "y", "heading", "sequence"])
    out = tmp_path / "odo.rrd"
    r = CliRunner().invoke(app, ["odometry", "run", str(tmp_path / "m.csv"), "--method", "icp,kiss-icp",
                                 "--rerun", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    rows_, _, batches = _read(out)
    assert rows_["/lidar/sweep"] == 6 and rows_["/map/truth"] == 6 and "/tracker/lost" not in rows_
    assert _points(batches["/lidar/sweep"], "Points3D:positions") == 6 * len(points_3d(_room_sweep(poses[0], 120)))
    for m in ("icp", "kiss-icp"):
        assert rows_[f"/map/odometry/{m}/pose"] == 6 and _strip(batches[f"/map/odometry/{m}/a"]) == 6


def test_serve_track_records_every_request(drive, tmp_path):
    """serve --track --rerun: one frame per tracked request (an error request adds none), written when
    standard input ends; without --track it is refused (nothing would be recorded)."""
    import json

    frames = sorted((drive / "wh" / "sequences" / "seq00").glob("*.jpg"))[:5]
    lines = [json.dumps({"path": str(f), "dx": 0.1, "dy": 0.0, "dheading": 0.0}) for f in frames]
    lines.insert(2, '{"path": 3}')
    out = tmp_path / "serve.rrd"
    r = CliRunner().invoke(app, ["serve", str(drive / "idx"), "--track", "--particles", "100", "--rerun", str(out),
                                 "--quiet"], input="\n".join(lines) + "\n")
    assert r.exit_code == 0, r.output
    rows, timelines, _ = _read(out)
    assert rows["/query/image"] == 5 and rows["/map/particles"] == 5 and rows["/map/references"] == 1
    assert {"frame", "timestamp"} <= timelines
    r = CliRunner().invoke(app, ["serve", str(drive / "idx"), "--rerun", str(tmp_path / "x.rrd")], input="")
    assert r.exit_code == 2 and "--track" in r.output and not (tmp_path / "x.rrd").exists()


def test_a_stream_no_viewer_takes_is_refused_at_once(drive, monkeypatch):
    """From a new user's pass: --rerun spawn without a display and a URL where nothing listens waited
    for ever in Rerun's flush, saying nothing."""
    import socket

    frames = drive / "wh" / "sequences" / "manifest.csv"
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--rerun", "spawn"])
    assert r.exit_code == 1 and "no display" in r.output
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port where nothing listens
    r = CliRunner().invoke(app, ["track", str(drive / "idx"), str(frames), "--rerun", f"rerun+http://127.0.0.1:{port}/proxy"])
    assert r.exit_code == 1 and "no viewer listens" in r.output
