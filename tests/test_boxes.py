"""YOLO box files, box masks and the sROI sources."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.io.boxes import YoloBox, boxes_to_mask, boxes_to_xyxy, read_yolo_boxes
from sadnet_sfm.sroi.sources import get_sroi, list_sroi_sources


def test_read_and_filter(tmp_path):
    p = tmp_path / "b.txt"
    p.write_text("0 0.5 0.5 0.2 0.4\n\n# comment\n2 0.1 0.1 0.1 0.1 0.87\n")
    boxes = read_yolo_boxes(p)
    assert boxes == [YoloBox(0, 0.5, 0.5, 0.2, 0.4), YoloBox(2, 0.1, 0.1, 0.1, 0.1)]
    assert read_yolo_boxes(p, classes=[0]) == boxes[:1]
    assert read_yolo_boxes(p, classes=(1,)) == []
    xyxy = boxes_to_xyxy(boxes[:1], (100, 200))
    np.testing.assert_allclose(xyxy, [[79.5, 29.5, 119.5, 69.5]])


@pytest.mark.parametrize(
    "line, match",
    [("0 0.5 0.5 0.2", "5 columns"), ("0 0.5 x 0.2 0.2", "non-numeric"),
     ("0.5 0.5 0.5 0.2 0.2", "integer"), ("0 50 60 20 20", "normalised"),
     ("0 0.5 0.5 0 0.2", "normalised"), ("0 nan 0.5 0.2 0.2", "non-finite")],
)
def test_errors_name_file_and_line(tmp_path, line, match):
    p = tmp_path / "bad.txt"
    p.write_text("0 0.5 0.5 0.1 0.1\n" + line + "\n")
    with pytest.raises(ValueError, match=match) as err:
        read_yolo_boxes(p)
    assert f"{p}:2" in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        read_yolo_boxes(tmp_path / "nope.txt")


def test_boxes_to_mask():
    m = boxes_to_mask([YoloBox(0, 0.5, 0.5, 0.5, 0.5)], (8, 8))
    expected = np.zeros((8, 8), bool)
    expected[2:6, 2:6] = True  # box spans pixel coords [1.5, 5.5]
    assert m.dtype == bool and np.array_equal(m, expected)
    tiny = boxes_to_mask(np.array([[3.1, 3.1, 3.2, 3.2]]), (8, 8))
    assert tiny.sum() == 1 and tiny[3, 3]
    assert not boxes_to_mask(np.array([[20.0, 20.0, 30.0, 30.0]]), (8, 8)).any()


def test_sroi_sources(tmp_path):
    img = np.zeros((60, 80), np.uint8)
    img[15:45, 30:45] = 200  # the hot person
    img[10:50, 20:55] += 20  # its box is larger and a bit warmer than the background
    box = np.array([[20.0, 10.0, 54.0, 49.0]])
    assert {"boxes", "mask", "full"} <= set(list_sroi_sources())
    assert get_sroi("full", img).all()
    plain = get_sroi("boxes", img, boxes=box)
    assert plain.sum() == 35 * 40
    hot = get_sroi("boxes", img, boxes=box, tighten="hot")
    assert hot.sum() == 30 * 15 and hot[30, 37]
    rgb = np.repeat(img[..., None], 3, 2)
    gc = get_sroi("boxes", rgb, boxes=box, tighten="grabcut")
    assert gc.any() and not (gc & ~plain).any()
    p = tmp_path / "b.txt"
    p.write_text("0 0.5 0.5 0.25 0.5\n1 0.1 0.1 0.1 0.1\n")
    assert get_sroi("boxes", img, path=p).sum() == 20 * 30
    assert get_sroi("boxes", img, path=p, classes=None).sum() > 20 * 30
    from PIL import Image

    small = np.zeros((30, 40), np.uint8)
    small[5:10, 5:10] = 255
    Image.fromarray(small).save(tmp_path / "m.png")
    m = get_sroi("mask", img, path=tmp_path / "m.png")
    assert m.shape == (60, 80) and m.sum() == 100
    with pytest.raises(ValueError, match="unknown sROI source"):
        get_sroi("segformer", img)
    with pytest.raises(ValueError, match="needs weights"):
        get_sroi("sam", img)  # the learned SAM source exists, and needs its weights
    with pytest.raises(ValueError, match="tightening"):
        get_sroi("boxes", img, boxes=box, tighten="tight")
    with pytest.raises(ValueError, match="exactly one"):
        get_sroi("boxes", img)
