"""Reference poses from a COLMAP model or a kapture folder (placerec ingest MODEL): a robot's known
positions and headings, written in a model frame turned and shifted away from the map's, must come back."""

import csv
import json
import math
import struct

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from placerec.cli.main import app
from placerec.data.poses import plane_frame, read_colmap, read_kapture

# map frame (x, y, up) -> model frame as COLMAP often leaves it: x, then y down (gravity), z along the map's y
M = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
SHIFT = np.array([3.0, -1.5, 7.0])  # the model's origin is not the map's
TRUTH = [(0.0, 0.0, 0.0), (2.0, 0.5, 90.0), (4.0, 3.0, 180.0), (1.0, 4.0, 270.0), (3.0, 2.0, 45.0)]


def quat(R):
    """w, x, y, z of a rotation matrix (Shepperd: from the largest of the four)."""
    t = np.array([1 + R[0, 0] + R[1, 1] + R[2, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2],
                  1 - R[0, 0] + R[1, 1] - R[2, 2], 1 - R[0, 0] - R[1, 1] + R[2, 2]])
    i = int(np.argmax(t))
    s = math.sqrt(t[i]) * 2
    if i == 0:
        return s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    if i == 1:
        return (R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    if i == 2:
        return (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s
    return (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4


def world_to_camera(x, y, h, looks_up):
    f = np.array([-math.sin(math.radians(h)), math.cos(math.radians(h)), 0.0])  # placerec's forward
    up = np.array([0.0, 0.0, 1.0])
    if looks_up:  # an omnidirectional camera: optical axis up, the image's up axis forward
        zc, yc = up, -f
    else:
        zc, yc = f, -up
    xc = np.cross(yc, zc)
    R_cw = M @ np.stack([xc, yc, zc], 1)  # camera axes in model coordinates
    C = M @ np.array([x, y, 0.4]) + SHIFT
    R = R_cw.T
    return R, -R @ C


def images(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        cv2.imwrite(str(folder / n), np.full((8, 8, 3), 100, np.uint8))


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def check(rows, truth):
    # plausible bugs: camera centre taken as t (not -R^T t), the quaternion's order (x, y, z, w), the heading
    # measured from +x or clockwise, the plane's axes swapped or mirrored
    assert len(rows) == len(truth)
    for r, (x, y, h) in zip(rows, truth):
        xm, ym = np.array([x, y, 0.4]) @ M.T @ np.eye(3)[:, [0, 2]] + SHIFT[[0, 2]]  # model x and z of the centre
        assert float(r["x"]) == pytest.approx(xm, abs=1e-4) and float(r["y"]) == pytest.approx(ym, abs=1e-4)
        dh = (float(r["heading"]) - h + 180) % 360 - 180
        assert abs(dh) < 1e-3, (r, h)


def write_colmap_txt(model, looks_up=False):
    model.mkdir(parents=True)
    lines = ["# Image list with two lines of data per image:"]
    for i, (x, y, h) in enumerate(TRUTH, 1):
        R, t = world_to_camera(x, y, h, looks_up)
        lines.append(" ".join(map(str, (i, *quat(R), *t, 1, f"frame_{i}.png"))))
        lines.append("" if i % 2 else "10.0 12.0 -1 20.5 3.0 7")  # an empty 2D-points line is legal
    (model / "images.txt").write_text("\n".join(lines) + "\n")


def test_colmap_text_model_gives_the_map_positions_and_headings(tmp_path):
    project = tmp_path / "proj"
    write_colmap_txt(project / "sparse" / "0")
    images(project / "images", [f"frame_{i}.png" for i in range(1, 6)])
    out = tmp_path / "refs"
    r = CliRunner().invoke(app, ["ingest", str(project), "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = read_rows(out / "manifest.csv")
    check(rows, TRUTH)
    assert (out / rows[0]["path"]).resolve() == (project / "images" / "frame_1.png").resolve()
    meta = json.loads((out / "ingest.json").read_text())
    assert meta["kind"] == "colmap" and "plane" in meta["map_frame"]["how"]["up"]
    assert meta["map_frame"]["up"] == pytest.approx([0, -1, 0], abs=1e-6)


def test_colmap_binary_model_reads_as_the_text_one(tmp_path):
    # plausible bug: the 2D points' 24 bytes each skipped wrongly, so every image after the first is garbage
    write_colmap_txt(tmp_path / "txt")
    txt = read_colmap(tmp_path / "txt")
    blob = struct.pack("<Q", len(txt))
    for i, p in enumerate(txt, 1):
        blob += struct.pack("<i7di", i, *quat(p.R), *p.t, 1) + p.name.encode() + b"\0"
        blob += struct.pack("<Q", i) + b"\0" * 24 * i
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "images.bin").write_bytes(blob)
    binary = read_colmap(tmp_path / "bin")
    assert [p.name for p in binary] == [p.name for p in txt]
    for a, b in zip(binary, txt):
        assert np.allclose(a.centre, b.centre) and np.allclose(a.R, b.R)


def test_kapture_upward_cameras_on_a_rig_take_heading_from_the_image_up_axis(tmp_path):
    # an omnidirectional camera looks up: its optical axis has no heading, the image's top does; the poses
    # are the rig's, turned into the camera's through rigs.txt (plausible bug: the rig ignored or inverted)
    root = tmp_path / "kap"
    sensors = root / "sensors"
    sensors.mkdir(parents=True)
    (sensors / "sensors.txt").write_text("# kapture format: 1.1\nomni, , camera, UNKNOWN_CAMERA, 8, 8\n")
    # rig -> camera: the camera is the rig turned 90 degrees about the camera's optical axis
    Rs = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    ts = np.array([0.0, 0.0, 0.0])
    (sensors / "rigs.txt").write_text("# kapture format: 1.1\nrig, omni, " + ", ".join(map(str, (*quat(Rs), *ts)))
                                      + "\n")
    traj, recs = ["# kapture format: 1.1"], ["# kapture format: 1.1"]
    for i, (x, y, h) in enumerate(TRUTH):
        R, t = world_to_camera(x, y, h, looks_up=True)  # the camera's pose; the rig's is Rs^T of it
        Rr, tr = Rs.T @ R, Rs.T @ (t - ts)
        traj.append(", ".join(map(str, (i, "rig", *quat(Rr), *tr))))
        recs.append(f"{i}, omni, map/{i:03d}.png")
    (sensors / "trajectories.txt").write_text("\n".join(traj) + "\n")
    (sensors / "records_camera.txt").write_text("\n".join(recs) + "\n")
    images(sensors / "records_data" / "map", [f"{i:03d}.png" for i in range(len(TRUTH))])
    poses = read_kapture(root)
    assert [p.timestamp for p in poses] == [str(i) for i in range(len(TRUTH))]
    out = tmp_path / "refs"
    r = CliRunner().invoke(app, ["ingest", str(root), "--out", str(out)])
    assert r.exit_code == 0, r.output
    check(read_rows(out / "manifest.csv"), TRUTH)
    assert "up axis" in json.loads((out / "ingest.json").read_text())["map_frame"]["heading_from"]


def test_centres_on_a_line_fall_back_to_the_shared_camera_axis_or_ask(tmp_path):
    line = [(float(i), 0.0, h) for i, h in enumerate((90, 270, 90, 270))]  # a corridor driven both ways
    from placerec.data.poses import CameraPose

    fwd = [CameraPose(str(i), *world_to_camera(x, y, h, looks_up=False)) for i, (x, y, h) in enumerate(line)]
    frame, how = plane_frame(fwd)
    assert frame[2] @ (M @ [0, 0, 1]) == pytest.approx(1.0) and "line" in how["up"]
    # a new user's: a forward camera on a line whose heading wanders (-90..-40) was refused; an upward reading
    # would have the robot climb its route, so it is out
    wander = [CameraPose(str(i), *world_to_camera(float(i), 0.0, h, looks_up=False))
              for i, h in enumerate((-90, -80, -70, -60, -50, -40))]
    frame, how = plane_frame(wander)
    assert frame[2] @ (M @ [0, 0, 1]) == pytest.approx(1.0)
    # looking sideways along a line, every image alike: a forward and an upward camera both fit, so it asks
    same = [CameraPose(str(i), *world_to_camera(float(i), 0.0, 0.0, looks_up=False)) for i in range(4)]
    with pytest.raises(Exception, match="--up"):
        plane_frame(same)
    frame, how = plane_frame(same, up="-y")
    assert frame[2] == pytest.approx([0, -1, 0]) and "given" in how["up"]


def test_missing_images_and_foreign_folders_are_one_line_each(tmp_path):
    write_colmap_txt(tmp_path / "proj" / "sparse" / "0")
    images(tmp_path / "proj" / "images", ["frame_1.png"])
    r = CliRunner().invoke(app, ["ingest", str(tmp_path / "proj"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "frame_2.png: no such image (4 of the model's 5 are missing)" in r.output
    assert not (tmp_path / "o").exists()
    (tmp_path / "plain").mkdir()
    r = CliRunner().invoke(app, ["ingest", str(tmp_path / "plain"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--image-topic" in r.output
    r = CliRunner().invoke(app, ["ingest", str(tmp_path / "proj"), "--out", str(tmp_path / "o"),
                                 "--image-topic", "/cam"])
    assert r.exit_code == 2 and "is for a ROS bag" in r.output


def test_the_map_frame_does_not_flip_with_a_cameras_wobble():
    # a new user's: two axes equally far from up, and a 2-degree wobble chose one or the other by seed, so
    # two near-identical models came out 90 degrees apart
    from placerec.data.poses import CameraPose

    def tilted(R, t, rng):  # a camera rocked by about 2 degrees about a random axis, its centre kept
        a = rng.normal(size=3)
        a *= np.radians(2.0) / np.linalg.norm(a)
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        th = np.linalg.norm(a)
        Q = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
        C = -R.T @ t
        R2 = Q @ R
        return R2, -R2 @ C

    for seed in range(8):
        rng = np.random.default_rng(seed)
        poses = [CameraPose(str(i), *tilted(*world_to_camera(2.0 * i, 0.0, -90 + 5 * i, looks_up=False), rng))
                 for i in range(11)]
        frame, _ = plane_frame(poses)
        assert frame[0] @ (M @ [1, 0, 0]) > 0.99, seed
