"""--foxglove: MCAP files that Foxglove's own reader reads back with the topics, counts and times the
docs name, under the write rule; a live server a WebSocket client can reach; and --rerun beside it."""

from __future__ import annotations

import csv
import json
import socket
from collections import Counter
from pathlib import Path

import pytest
from cli_run import CliRunner

from placerec.cli.main import app

pytest.importorskip("foxglove")  # the [foxglove] extra (in [test], so CI runs these)
mcap_reader = pytest.importorskip("mcap.reader")


def _read(path: Path) -> tuple[Counter, dict[str, list]]:
    """Messages per topic, and each topic's (log time, JSON or raw payload)."""
    with path.open("rb") as f:
        r = mcap_reader.make_reader(f)
        counts: Counter = Counter()
        msgs: dict[str, list] = {}
        for _, ch, m in r.iter_messages():
            counts[ch.topic] += 1
            body = json.loads(m.data) if ch.message_encoding == "json" else m.data
            msgs.setdefault(ch.topic, []).append((m.log_time, body))
    return counts, msgs


def test_track_run_to_mcap_holds_every_frame_at_its_time_beside_rerun(small_drive, tmp_path):
    # plausible bugs: the map sent every frame, frames logged at the wall clock instead of the manifest's
    # times, the Tee dropping one of the two recordings, the estimate sent for lost frames
    frames = small_drive / "wh" / "sequences" / "manifest.csv"
    out, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    r = CliRunner().invoke(app, ["track", str(small_drive / "idx"), str(frames), "--particles", "100",
                                 "--foxglove", str(out), "--rerun", str(rrd), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    assert rrd.is_file()
    fixes = [json.loads(s) for s in r.output.splitlines() if s.startswith("{")]
    n = len(fixes)
    counts, msgs = _read(out)
    for topic in ("/placerec/query/image", "/placerec/query/neighbors", "/placerec/map/candidates",
                  "/placerec/map/particles", "/placerec/tracker/status", "/placerec/map/truth"):
        assert counts[topic] == n, (topic, counts[topic])
    assert counts["/placerec/map/references"] == 1 and counts["/placerec/map/trajectory"] == 1
    # the map at the run's first moment, so a player shows it from the start (a new user's: it came last)
    assert msgs["/placerec/map/references"][0][0] == msgs["/placerec/tracker/status"][0][0]
    lost = [m["lost"] for _, m in msgs["/placerec/tracker/status"]]
    assert lost == [f["answer"]["lost"] for f in fixes]
    assert counts["/placerec/map/estimate"] == n - sum(lost)
    stamps = [float(row["timestamp"]) for row in csv.DictReader(frames.open())][:n]
    t = [lt for lt, _ in msgs["/placerec/tracker/status"]]
    assert [round((v - t[0]) / 1e9, 3) for v in t] == [round(s - stamps[0], 3) for s in stamps]
    neighbors = msgs["/placerec/query/neighbors"][0][1]
    assert len(neighbors["distances"]) == 10 and all(Path(f).is_file() for f in neighbors["files"])

    again = CliRunner().invoke(app, ["track", str(small_drive / "idx"), str(frames), "--foxglove", str(out)])
    assert again.exit_code == 2 and "--overwrite" in again.output
    theirs = tmp_path / "theirs.mcap"
    theirs.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    r = CliRunner().invoke(app, ["track", str(small_drive / "idx"), str(frames), "--foxglove", str(theirs),
                                 "--overwrite"])
    assert r.exit_code == 2 and "another application" in r.output
    r = CliRunner().invoke(app, ["track", str(small_drive / "idx"), str(frames), "--foxglove", "run.bag"])
    assert r.exit_code == 2 and "FILE.mcap" in r.output


def test_a_live_server_listens_while_the_run_lasts_and_serve_needs_track(small_drive):
    # plausible bugs: the server bound to another port or stopped before the run; a taken port a traceback
    from placerec.core.errors import PlacerecError
    from placerec.evaluation.foxglove import FoxgloveTarget, open_foxglove

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    target = FoxgloveTarget.parse(f"ws://127.0.0.1:{port}")
    with open_foxglove(target, "test") as viewer:
        socket.create_connection(("127.0.0.1", port), timeout=3).close()
        viewer.at(0, 0.0)
        viewer.fix(1.0, 2.0, 0.9, False, heading=90.0)
        with pytest.raises(PlacerecError, match="cannot listen there"), open_foxglove(target, "twice"):
            pass
    import time

    deadline = time.monotonic() + 5  # stopped with the run (the SDK closes its listener a moment later)
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        except OSError:
            break
        assert time.monotonic() < deadline, "the server still listens after the run"
        time.sleep(0.1)
    frames = sorted((small_drive / "wh" / "sequences" / "seq00").glob("*.jpg"))[:2]
    r = CliRunner().invoke(app, ["serve", str(small_drive / "idx"), "--track", "--foxglove", f"ws://127.0.0.1:{port}",
                                 "--quiet"], input="\n".join(map(str, frames)) + "\n")
    assert r.exit_code == 0, r.output
    assert len([ln for ln in r.output.splitlines() if ln.startswith("{")]) == 2
    r = CliRunner().invoke(app, ["serve", str(small_drive / "idx"), "--foxglove", f"ws://127.0.0.1:{port}"], input="")
    assert r.exit_code == 2 and "--track" in r.output
