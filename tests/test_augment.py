import numpy as np
import pytest

from placerec.core.errors import OptionError
from placerec.data.augment import YAW_MARGIN_DEG, AugmentConfig, augment, yaw_from_headings
from placerec.data.omni import circle_mask, rotate_about_centre


def test_yaw_is_the_spread_of_headings_within_each_place():
    rng = np.random.default_rng(0)
    places = np.repeat(np.array(["a", "b", "c"], dtype=object), 40)
    base = np.repeat([10.0, 200.0, 355.0], 40)  # c straddles 0/360: circular, not arithmetic, spread
    noise = rng.normal(0, 2.0, 120)
    yaw = yaw_from_headings((base + noise) % 360, places)
    pairs = [abs(noise[i] - noise[j]) for p in range(3) for i in range(p * 40, (p + 1) * 40)
             for j in range(i + 1, (p + 1) * 40)]  # brute force: every pair within a place
    assert yaw == pytest.approx(np.percentile(pairs, 95) + YAW_MARGIN_DEG, abs=1e-9)
    assert yaw < 16  # different headings *between* places do not count


def test_places_seen_facing_both_ways_or_any_way_get_the_full_circle():
    places = np.repeat(np.array(["a", "b"], dtype=object), 20)
    both_ways = np.tile([90.0, 270.0], 20)
    assert yaw_from_headings(both_ways, places) == 180.0
    anyway = np.random.default_rng(1).uniform(0, 360, 40)
    assert yaw_from_headings(anyway, places) > 150
    assert yaw_from_headings(np.full(40, np.nan), places) is None
    assert yaw_from_headings(np.array([0.0, 90.0]), np.array(["a", "b"], dtype=object)) is None  # 1 per place


def test_yaw_augmentation_stays_within_its_bound():
    img = np.zeros((65, 65, 3), np.uint8)
    img[30:35, 33:64] = 255  # a bar pointing along +x
    cfg = AugmentConfig(max_yaw_deg=10.0, brightness=0, gamma=0, lights_off=0, blur=0, center_jitter=0)
    for seed in range(5):
        out = augment(img, cfg, np.random.default_rng(seed))
        angle = np.random.default_rng(seed).uniform(-10.0, 10.0)  # the draw augment makes
        expect = rotate_about_centre(img, angle)
        expect[~circle_mask(65, 0.0)] = 0
        assert np.array_equal(out, expect)
        ys, xs = np.nonzero(out[:, :, 0] > 128)
        assert (xs > 28).all()  # the bar never turns by more than 10 degrees (0..360 would send it anywhere)
    none = AugmentConfig(max_yaw_deg=0.0, brightness=0, gamma=0, lights_off=0, blur=0, center_jitter=0)
    same = img.copy()
    same[~circle_mask(65, 0.0)] = 0
    assert np.array_equal(augment(img, none, np.random.default_rng(0)), same)
    with pytest.raises(OptionError, match="max-yaw"):
        AugmentConfig(max_yaw_deg=200)


def test_training_measures_yaw_from_the_training_rows_only(tmp_path):
    from placerec.data.manifest import Manifest
    from placerec.training.train import resolve_yaw

    rows = [{"path": f"{i}.jpg", "cell": str(i % 3), "heading": str(h)}
            for i, h in enumerate([0, 1, 2, 1, 0, 2, 180, 90, 270])]  # the last three rows are not training rows
    m = Manifest(tmp_path / "m.csv", ["path", "cell", "heading"], rows, [tmp_path / r["path"] for r in rows])
    tr = np.arange(6)
    got = resolve_yaw(AugmentConfig(), m, "cell", tr)
    assert got is not None and got.max_yaw_deg == pytest.approx(yaw_from_headings(np.array([0, 1, 2, 1, 0, 2.0]),
                                                                                   np.array(["0", "1", "2"] * 2)))
    assert got.max_yaw_deg < 10
    assert resolve_yaw(AugmentConfig(), m, "cell", np.arange(9)).max_yaw_deg == 180.0
    assert resolve_yaw(AugmentConfig(max_yaw_deg=33.0), m, "cell", tr).max_yaw_deg == 33.0  # explicit wins
    no_heading = Manifest(m.source, ["path", "cell"], [{k: r[k] for k in ("path", "cell")} for r in rows], m.files)
    assert resolve_yaw(AugmentConfig(), no_heading, "cell", tr).max_yaw_deg == 180.0
    assert resolve_yaw(None, m, "cell", tr) is None
