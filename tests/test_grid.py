import numpy as np
import pytest

from placerec.data.grid import Grid, cell_id, cell_index, section_of


def test_a_data_sets_cell_column_is_the_cell_its_x_y_give(tiny_wh):
    """#31: synth wrote row-major integer cells while cells derived from x,y were "ix_iy" strings, so
    queries with x,y and no cell column had no positive in a synthetic index."""
    import csv

    from placerec.data.manifest import read_manifest

    rows = list(csv.DictReader((tiny_wh / "manifest.csv").open()))
    written = [r["cell"] for r in rows]
    derived = cell_id(np.array([float(r["x"]) for r in rows]), np.array([float(r["y"]) for r in rows]), Grid())
    assert written == derived.tolist()
    m = read_manifest(tiny_wh / "manifest.csv")
    assert m.labels("cell").tolist() == written


def test_cell_ids_and_negative_positions():
    g = Grid(cell_size=0.5)
    assert cell_id(np.array([-0.1, 1.2]), np.array([0.2, -0.7]), g).tolist() == ["-1_0", "2_-2"]


def test_centre_is_inside_its_cell():
    g = Grid(cell_size=0.5, origin=(1.0, -2.0))
    ix, iy = np.array([0, 3, -2]), np.array([0, 1, 5])
    cx, cy = 1.0 + (ix + 0.5) * 0.5, -2.0 + (iy + 0.5) * 0.5  # centres, by hand
    jx, jy = cell_index(cx, cy, g)
    assert (jx == ix).all() and (jy == iy).all()


def test_sections_split_rows_evenly():
    s = section_of(np.arange(73), 73, 17)
    assert s.min() == 0 and s.max() == 16
    counts = np.bincount(s)
    assert counts.max() - counts.min() <= 1
    assert (np.diff(s) >= 0).all()


def test_parse_and_bad_sizes():
    assert Grid.parse("grid:0.25").cell_size == 0.25
    with pytest.raises(ValueError):
        Grid.parse("grid:abc")
    with pytest.raises(ValueError):
        Grid(cell_size=0)
