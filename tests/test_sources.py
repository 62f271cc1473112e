"""sROI sources built from an image's own pixels, and the CLI's sROI choice."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.registration.pipeline import cli_sroi_specs
from sadnet_sfm.sroi.sources import get_sroi


def test_hot_sroi_finds_the_warm_objects() -> None:
    rng = np.random.default_rng(0)
    ir = (40 + 10 * rng.random((120, 160))).astype(np.float32)
    ir[30:70, 20:40] = 220  # a warm person, 800 px = 4.2 % of the image
    ir[80:100, 100:140] = 200  # a warm engine, 800 px
    mask = get_sroi("hot", ir.astype(np.uint8), fraction=0.1, grow_px=0)
    assert mask[30:70, 20:40].all() and mask[80:100, 100:140].all()
    assert mask.sum() == 1600  # nothing of the background
    grown = get_sroi("hot", ir.astype(np.uint8), fraction=0.1, grow_px=2)
    assert grown.sum() > mask.sum() and grown[mask].all()
    with pytest.raises(ValueError, match="fraction"):
        get_sroi("hot", ir.astype(np.uint8), fraction=1.5)


def test_hot_sroi_falls_back_to_the_whole_image() -> None:
    flat = np.full((50, 60), 90, np.uint8)
    assert get_sroi("hot", flat).all()


def test_cli_roi_hot(tmp_path) -> None:
    ir, vis = cli_sroi_specs("hot")
    assert ir.source == "hot" and vis.source == "full"
    boxes = tmp_path / "vis.txt"
    boxes.write_text("0 0.5 0.5 0.2 0.4\n")
    ir, vis = cli_sroi_specs("hot", vis_boxes=boxes)
    assert ir.source == "hot" and vis.source == "boxes"
    with pytest.raises(ValueError, match="own pixels"):
        cli_sroi_specs("hot", ir_boxes=boxes)
