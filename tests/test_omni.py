import cv2
import numpy as np
import pytest
from conftest import DATA

from placerec.core.errors import PlacerecError
from placerec.data.omni import (
    CameraGeometry,
    circle_mask,
    crop_circle,
    detect_geometry,
    load_and_preprocess,
    read_image,
    rotate_about_centre,
)


def test_detects_catadioptric_mirror_centre_within_2_percent():
    img = read_image(DATA / "mirror_lab.jpg")
    g = detect_geometry(img)
    # OCamCalib: centre row 545.87, column 674.32 in an image cropped by 300 px on the left.
    assert abs(g.cx - (674.32 + 300)) < 0.02 * img.shape[1]
    assert abs(g.cy - 545.87) < 0.02 * img.shape[1]
    assert abs(g.r_outer - 600) < 0.05 * 600
    assert 150 < g.r_inner < 350  # camera reflection (ROI inner radius 235)


def test_detects_fisheye_circle():
    img = read_image(DATA / "fisheye_fau.jpg")
    g = detect_geometry(img)
    h, w = img.shape[:2]
    assert abs(g.cx - w / 2) < 0.02 * w and abs(g.cy - h / 2) < 0.02 * w
    assert 0.46 * w < g.r_outer < 0.52 * w
    assert g.r_inner == 0.0


def test_detects_a_drawn_circle_exactly():
    img = np.zeros((300, 400, 3), np.uint8)
    cv2.circle(img, (210, 140), 110, (200, 180, 160), -1)
    g = detect_geometry(img)
    assert abs(g.cx - 210) < 3 and abs(g.cy - 140) < 3 and abs(g.r_outer - 110) < 3


def test_crop_masks_outside_and_inside():
    img = np.full((100, 120, 3), 200, np.uint8)
    g = CameraGeometry(cx=60, cy=50, r_outer=40, r_inner=10)
    out = crop_circle(img, g, 64)
    assert out.shape == (64, 64, 3)
    assert (out[0, 0] == 0).all() and (out[32, 32] == 0).all()  # corner and centre masked
    assert (out[32, 8] == 200).all()  # in the ring
    m = circle_mask(64, 0.25)
    assert not m[0, 0] and not m[32, 32] and m[32, 8]


def test_crop_pads_when_circle_leaves_the_frame():
    img = np.full((100, 100, 3), 90, np.uint8)
    out = crop_circle(img, CameraGeometry(cx=10, cy=50, r_outer=40), 40)
    assert out.shape == (40, 40, 3)
    assert (out[20, 2] == 0).all()  # left of the frame: padding
    assert (out[20, 30] == 90).all()


@pytest.mark.parametrize("cx, cy, r", [(63.5, 63.5, 62.72), (63.0, 64.0, 60.3), (100.25, 70.6, 55.0)])
def test_crop_is_centred_so_a_quarter_turn_commutes(cx, cy, r):
    # the bug: a crop rounded to whole pixels sat half a pixel off the circle's centre (cx 63.5,
    # r 62.72 cropped 125 px from x 1: centre 63.0), so a robot turned 90 degrees saw its scene
    # shifted and answered a neighbouring cell
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (140, 200, 3), dtype=np.uint8)
    g = CameraGeometry(cx=cx, cy=cy, r_outer=r)
    turned = rotate_about_centre(img, 90.0, center=(cx, cy), interpolation=cv2.INTER_LINEAR)
    a = np.rot90(crop_circle(img, g, 64)).astype(int)
    b = crop_circle(turned, g, 64).astype(int)
    inner = circle_mask(64, 0.0, 0.9)  # the rim mixes in black differently under a turn
    err = np.abs(a - b)[inner].mean()
    shifted = np.abs(np.roll(a, 1, axis=1) - b)[inner].mean()
    assert err < 0.25 * shifted, (err, shifted)


def test_rotation_about_centre_moves_a_dot_by_the_angle():
    img = np.zeros((101, 101), np.uint8)
    img[50, 90] = 255  # right of the centre
    out = rotate_about_centre(img, 90.0, interpolation=cv2.INTER_NEAREST)
    y, x = np.unravel_index(np.argmax(out), out.shape)
    assert (y, x) == (10, 50)  # counter-clockwise on screen: now above the centre


def test_four_quarter_turns_are_identity():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (65, 65, 3), dtype=np.uint8)
    out = img
    for _ in range(4):
        out = rotate_about_centre(out, 90.0, interpolation=cv2.INTER_NEAREST)
    assert np.array_equal(out, img)


def test_truncated_and_corrupt_images_are_reported(tmp_path):
    data = (DATA / "fisheye_fau.jpg").read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(PlacerecError, match="cut.jpg.*truncated"):
        read_image(cut)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    with pytest.raises(PlacerecError, match="junk.png.*not a readable image"):
        read_image(junk)
    with pytest.raises(PlacerecError, match="cannot read"):
        read_image(tmp_path / "missing.jpg")


def test_preprocess_normalises_and_reduces(tmp_path):
    g = detect_geometry(read_image(DATA / "fisheye_fau.jpg"))
    x = load_and_preprocess(DATA / "fisheye_fau.jpg", g, 96, (0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    assert x.shape == (3, 96, 96) and x.dtype == np.float32
    assert x.min() >= -1.0 and x.max() <= 1.0
    assert np.allclose(x[:, 0, 0], -1.0)  # masked corner is black


def test_geometry_validation():
    with pytest.raises(PlacerecError, match="inner radius"):
        CameraGeometry(cx=1, cy=1, r_outer=5, r_inner=6)
    with pytest.raises(PlacerecError):
        CameraGeometry.parse("1,2")
    assert CameraGeometry.parse("1,2,3,1").r_inner == 1.0


def test_an_unreadable_path_is_one_line_that_says_what_it_is(tmp_path):
    """Bug caught: a folder given where an image belongs (serve, query) was told "check the file exists"
    although it exists; a missing file and an unreadable one each get their own fix."""
    from placerec.core.errors import PlacerecError
    from placerec.data.omni import read_image

    with pytest.raises(PlacerecError, match=r"is a folder, not an image; name one image file") as e:
        read_image(tmp_path)
    assert str(tmp_path) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(PlacerecError, match=r"cannot read image \(No such file or directory\); check the path"):
        read_image(tmp_path / "missing.jpg")
