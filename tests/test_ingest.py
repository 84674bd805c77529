"""placerec ingest: ROS 1 and ROS 2 bags that the test writes with rosbags, read back into frames
and a manifest that placerec track takes."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.core.errors import PlacerecError
from placerec.data.ingest import ingest, interpolate_odometry
from placerec.data.sequences import motions

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

T0 = 1_700_000_000 * 10**9


def frame(i: int) -> np.ndarray:
    img = np.zeros((24, 32, 3), np.uint8)
    img[:, :, 0] = 10 * i  # blue grows with i, red stays 0: a channel swap shows
    img[:, :, 2] = 200
    return img


def write_bag(path, ros1: bool, raw: bool = False, n: int = 6):
    """n images at 10 Hz (stamped 5 ms after receipt) and odometry at 20 Hz: the robot drives along
    +x of the odometry frame (ROS yaw 0) at 1 m/s."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def header(t: int, i: int):
        kw = {"stamp": Time(sec=t // 10**9, nanosec=t % 10**9), "frame_id": "cam"}
        return Header(seq=i, **kw) if ros1 else Header(**kw)

    G = {k.split("/")[-1]: T[k] for k in ("geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
                                          "geometry_msgs/msg/Pose", "geometry_msgs/msg/PoseWithCovariance",
                                          "geometry_msgs/msg/Vector3", "geometry_msgs/msg/Twist",
                                          "geometry_msgs/msg/TwistWithCovariance")}
    Odom = T["nav_msgs/msg/Odometry"]
    img_t = "sensor_msgs/msg/Image" if raw else "sensor_msgs/msg/CompressedImage"
    writer = Writer1(path) if ros1 else Writer2(path, version=9)
    with writer as w:
        ci = w.add_connection("/cam", img_t, typestore=ts)
        od = w.add_connection("/odom", Odom.__msgtype__, typestore=ts)
        msgs = []
        for j in range(2 * n + 2):
            t = T0 + j * 50_000_000
            pose = G["Pose"](position=G["Point"](x=0.05 * j, y=0.0, z=0.0),
                             orientation=G["Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            tw = G["Twist"](linear=G["Vector3"](x=1.0, y=0.0, z=0.0), angular=G["Vector3"](x=0.0, y=0.0, z=0.0))
            m = Odom(header=header(t, j), child_frame_id="base_link",
                     pose=G["PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                     twist=G["TwistWithCovariance"](twist=tw, covariance=np.zeros(36)))
            msgs.append((t, od, ser(m, Odom.__msgtype__)))
        for i in range(n):
            t = T0 + i * 100_000_000
            img = frame(i)
            if raw:
                rgb = img[..., ::-1].copy()
                m = T[img_t](header=header(t + 5_000_000, i), height=24, width=32, encoding="rgb8", is_bigendian=0,
                             step=96, data=rgb.reshape(-1))
            else:
                m = T[img_t](header=header(t + 5_000_000, i), format="png",
                             data=np.frombuffer(cv2.imencode(".png", img)[1].tobytes(), np.uint8))
            msgs.append((t, ci, ser(m, img_t)))
        for t, c, data in sorted(msgs, key=lambda m: m[0]):
            w.write(c, t, data)
    return path


@pytest.mark.parametrize("ros1,raw", [(True, False), (False, False), (False, True)])
def test_bag_to_frames_and_manifest(tmp_path, ros1, raw):
    bag = write_bag(tmp_path / ("drive.bag" if ros1 else "drive"), ros1, raw)
    out = tmp_path / "frames"
    s = ingest(bag, out, "/cam", "/odom")
    assert s["frames"] == 6 and s["odometry_messages"] == 14
    rows = list(csv.DictReader((out / "manifest.csv").open()))
    assert [r["sequence"] for r in rows] == ["drive"] * 6
    t = np.array([float(r["timestamp"]) for r in rows])
    assert t[0] == pytest.approx(T0 / 1e9 + 0.005)  # the header stamp, not the receive time
    assert np.allclose(np.diff(t), 0.1)
    for i, r in enumerate(rows):  # pixels come back as written (PNG: exact), channels in order
        img = cv2.imread(str(out / r["path"]))
        assert np.array_equal(img, frame(i)), i
    # odometry interpolated to each image's time: x = 1 m/s * t, ROS yaw 0 -> heading 270
    x = np.array([float(r["x_odom"]) for r in rows])
    assert np.allclose(x, (t - T0 / 1e9), atol=1e-4)
    assert all(float(r["heading_odom"]) == pytest.approx(270.0) for r in rows)
    # the manifest drives the tracker's motion model: 0.1 m forward per frame, no turning
    from placerec.data.manifest import read_manifest

    mos = motions(read_manifest(out / "manifest.csv"))
    assert all(m.frame == "robot" for m in mos)
    assert [round(m.forward, 4) for m in mos[1:]] == [0.1] * 5 and all(abs(m.left) < 1e-6 for m in mos)


def test_interpolated_heading_takes_the_short_way_round():
    x, y, h = interpolate_odometry(np.array([0.5]), np.array([0.0, 1.0]), np.zeros(2), np.zeros(2),
                                   np.array([350.0, 10.0]))
    assert h[0] == pytest.approx(0.0, abs=1e-9) or h[0] == pytest.approx(360.0)


def test_ingest_errors_are_one_line_and_leave_the_folder(tmp_path):
    bag = write_bag(tmp_path / "d", ros1=False)
    with pytest.raises(PlacerecError, match=r"no topic '/camera'; its topics: /cam \(sensor_msgs/msg/"):
        ingest(bag, tmp_path / "o", "/camera")
    with pytest.raises(PlacerecError, match="is nav_msgs/msg/Odometry, not an image"):
        ingest(bag, tmp_path / "o", "/odom")
    assert not (tmp_path / "o").exists()  # nothing half-written
    (tmp_path / "notabag.bag").write_bytes(b"garbage")
    with pytest.raises(PlacerecError, match="not a readable ROS bag"):
        ingest(tmp_path / "notabag.bag", tmp_path / "o", "/cam")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    r = CliRunner().invoke(app, ["ingest", str(bag), "--image-topic", "/cam", "--out", str(mine)])
    assert r.exit_code == 2 and "not a placerec ingest" in r.output
    assert (mine / "notes.txt").read_text() == "keep"


def test_cli_ingest_then_track_reads_it(tmp_path):
    bag = write_bag(tmp_path / "d.bag", ros1=True, n=4)
    out = tmp_path / "f"
    r = CliRunner().invoke(app, ["ingest", str(bag), "--image-topic", "/cam", "--odom-topic", "/odom",
                                 "--out", str(out), "--every", "2", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "2 frames" in r.output
    meta = json.loads((out / "ingest.json").read_text())
    assert meta["frames"] == 2 and meta["every"] == 2
    r = CliRunner().invoke(app, ["ingest", str(bag), "--image-topic", "/cam", "--out", str(out)])
    assert r.exit_code == 2 and "--overwrite" in r.output
    r = CliRunner().invoke(app, ["ingest", str(bag), "--image-topic", "/cam", "--out", str(out), "--overwrite",
                                 "--quiet"])
    assert r.exit_code == 0 and "4 frames" in r.output
    assert math.isclose(json.loads((out / "ingest.json").read_text())["seconds"], 0.3, abs_tol=1e-6)


def test_overwrite_never_deletes_what_ingest_did_not_write(tmp_path, monkeypatch):
    bag = write_bag(tmp_path / "d.bag", ros1=True, n=3)
    out = tmp_path / "f"
    ingest(bag, out, "/cam")
    (out / "calib.yaml").write_text("mine")
    (out / "frames" / "note.txt").write_text("mine")
    with pytest.raises(PlacerecError, match=r"calib.yaml, frames/note.txt\), which replacing it would lose"):
        ingest(bag, out, "/cam", overwrite=True)
    assert (out / "calib.yaml").read_text() == "mine" and (out / "frames" / "note.txt").is_file()
    (out / "calib.yaml").unlink()
    (out / "frames" / "note.txt").unlink()
    assert ingest(bag, out, "/cam", "/odom", overwrite=True)["odometry_messages"] == 8
    monkeypatch.chdir(out)
    with pytest.raises(PlacerecError, match="is the current folder"):
        ingest(bag, Path("."), "/cam", overwrite=True)
    bag2 = write_bag(tmp_path / "ros2", ros1=False, n=2)
    with pytest.raises(PlacerecError, match="lies inside the input folder"):
        ingest(bag2, bag2 / "sub", "/cam")
    (tmp_path / "notabag").mkdir()
    with pytest.raises(PlacerecError, match="without metadata.yaml"):
        ingest(tmp_path / "notabag", tmp_path / "g", "/cam")


def test_a_copied_ingest_json_does_not_make_a_users_manifest_ingests(tmp_path):
    """Found by a new user: an earlier ingest.json copied beside the user's own manifest.csv let
    --overwrite replace that manifest."""
    bag = write_bag(tmp_path / "d.bag", ros1=True, n=3)
    ingest(bag, tmp_path / "a", "/cam")
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(tmp_path / "a" / "ingest.json", mine / "ingest.json")
    (mine / "manifest.csv").write_text("path,x\nfoo.png,1\n")
    with pytest.raises(PlacerecError, match="manifest.csv"):
        ingest(bag, mine, "/cam", overwrite=True)
    assert (mine / "manifest.csv").read_text() == "path,x\nfoo.png,1\n"
