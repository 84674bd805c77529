from pathlib import Path

import cv2
import numpy as np
import pytest

from placerec.core.errors import PlacerecError
from placerec.data.manifest import read_image_folder, read_manifest


def _img(p: Path) -> None:
    p.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(p), np.full((16, 16, 3), 128, np.uint8))


def _csv(tmp: Path, text: str) -> Path:
    for name in ("a.png", "b.png", "sub/c.png"):
        _img(tmp / name)
    p = tmp / "m.csv"
    p.write_text(text)
    return p


def test_reads_columns_by_name_and_keeps_unknown(tmp_path):
    m = read_manifest(_csv(tmp_path, "y,path,x,cell,note\n1,a.png,2,7,hello\n3.5,sub/c.png,4,8,x\n"))
    assert len(m) == 2
    assert m.files[1] == (tmp_path / "sub/c.png").resolve()
    assert m.xy().tolist() == [[2.0, 1.0], [4.0, 3.5]]
    assert m.labels("cell").tolist() == ["7", "8"]
    assert m.rows[0]["note"] == "hello"


def test_labels_from_grid(tmp_path):
    m = read_manifest(_csv(tmp_path, "path,x,y\na.png,0.1,0.1\nb.png,0.6,0.1\n"))
    assert m.labels("grid:0.5").tolist() == ["0_0", "1_0"]
    assert m.labels("cell").tolist() == ["0_0", "1_0"]  # 1 ft grid: 0.6 m is column 1
    with pytest.raises(PlacerecError, match="section"):
        m.labels("section")


@pytest.mark.parametrize(
    "text, match",
    [
        ("file,x,y\na.png,1,2\n", "no 'path' column"),
        ("path,x,y\nmissing.png,1,2\n", "line 2 .*not found"),
        ("path,x,y\na.png,1,2\nb.png,nan,2\n", "line 3 .*not finite"),
        ("path,x,y\na.png,one,2\n", "line 2 .*not a number"),
        ("path,x,y\na.png,1,2\na.png,1,2\n", "line 3 .*duplicate path .*line 2"),
        ("path,x\na.png,1\n", "only one of the columns"),
    ],
)
def test_bad_rows_give_one_clear_error(tmp_path, text, match):
    with pytest.raises(PlacerecError, match=match) as e:
        read_manifest(_csv(tmp_path, text))
    assert "\n" not in str(e.value)
    assert "m.csv" in str(e.value) or "path" in str(e.value)


def test_skip_bad_warns_per_row_and_counts(tmp_path, caplog):
    p = _csv(tmp_path, "path,x,y\na.png,1,2\nmissing.png,1,2\nb.png,inf,1\nsub/c.png,0,0\n")
    with caplog.at_level("WARNING"):
        m = read_manifest(p, skip_bad=True)
    assert [r["path"] for r in m.rows] == ["a.png", "sub/c.png"]
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("line" in s for s in msgs) == 2
    assert any("skipped 2 bad row(s) of 4" in s for s in msgs)


def test_required_columns_and_missing_manifest(tmp_path):
    with pytest.raises(PlacerecError, match="missing column"):
        read_manifest(_csv(tmp_path, "path\na.png\n"), require=("x", "y"))
    with pytest.raises(PlacerecError, match="not found"):
        read_manifest(tmp_path / "nope.csv")


def test_split_selection(tmp_path):
    m = read_manifest(_csv(tmp_path, "path,split\na.png,train\nb.png,test\n"))
    assert [r["path"] for r in m.split("test").rows] == ["b.png"]
    with pytest.raises(PlacerecError, match="no rows with split='val'"):
        m.split("val")


def test_image_folder(tmp_path):
    _csv(tmp_path, "path\n")
    m = read_image_folder(tmp_path)
    assert [r["path"] for r in m.rows] == ["a.png", "b.png", "sub/c.png"]
    with pytest.raises(PlacerecError, match="no images"):
        empty = tmp_path / "empty"
        empty.mkdir()
        read_image_folder(empty)


def test_natural_order_is_one_order_whatever_order_the_labels_come_in():
    """The class order of a classifier: the old key read cell "0_12" as the number 012 (Python's float
    takes underscores), so "0_12", "1_2" and "12" tied and their order was the order a set held them in,
    which Python's string hashing changes from run to run: seeded training was not reproducible."""
    from placerec.data.manifest import natural_key

    labels = ["1_2", "0_12", "12", "0_3", "img10", "img2", "2"]
    want = ["0_3", "0_12", "1_2", "2", "12", "img2", "img10"]
    assert sorted(labels, key=natural_key) == want
    assert sorted(reversed(labels), key=natural_key) == want



def test_files_are_resolved_through_links_of_files_and_of_folders(tmp_path):
    """read_manifest resolves each folder once (not each file's every component): a file that is itself a link
    must still resolve to its target, and a linked folder to the real one. Fails if the per-folder shortcut
    stops at the link (a duplicate by another name read twice, an output check missing an input)."""
    _csv(tmp_path, "")
    (tmp_path / "link.png").symlink_to(tmp_path / "sub" / "c.png")
    (tmp_path / "alias").symlink_to(tmp_path / "sub", target_is_directory=True)
    m = read_manifest(_csv(tmp_path, "path\na.png\nlink.png\nalias/c.png\n../" + tmp_path.name + "/b.png\n"),
                      skip_bad=True)
    real = (tmp_path / "sub" / "c.png").resolve()
    assert m.files == [(tmp_path / "a.png").resolve(), real, (tmp_path / "b.png").resolve()]  # alias/c.png: twice
    with pytest.raises(PlacerecError, match=r"line 4 .*duplicate"):
        read_manifest(tmp_path / "m.csv")
