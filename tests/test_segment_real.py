"""``segment`` (default method) on the shared multi-view sets against the issue's targets.

Slow; skipped without ../shared/data. Targets not reached are ``xfail(strict=True)`` with
the measured figure in the reason.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datasets.multiview import multiview_root, prepare_fox, prepare_lego
from sadnet_sfm.io.images import list_images, mask_path_for, read_mask
from sadnet_sfm.segment import segment_images
from sadnet_sfm.segment.salient import salient_available

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(salient_available() is not None,
                                 reason="needs the segment extra (onnxruntime)")]


def _ious(images: Path, pred: Path, ref: Path) -> np.ndarray:
    out = []
    for n in list_images(images):
        a = read_mask(mask_path_for(ref, n))
        b = read_mask(mask_path_for(pred, n), a.shape)
        out.append((a & b).sum() / max((a | b).sum(), 1))
    return np.array(out)


def _segmented(name: str, prepare, tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = multiview_root(name)
    if root is None:
        pytest.skip(f"../shared/data/multiview/{name} is absent (shared evaluation data)")
    tmp = tmp_path_factory.mktemp(f"seg_{name}")
    data = prepare(root, tmp / "data")
    report = segment_images(data.images_dir, tmp / "masks")
    return {"report": report, "iou": _ious(data.images_dir, tmp / "masks", data.masks_dir)}


@pytest.fixture(scope="module")
def lego(tmp_path_factory: pytest.TempPathFactory) -> dict:
    # the RGB composites on grey 128 (datasets.multiview.prepare_lego): the alpha is only
    # the reference, never an input
    return _segmented("lego", prepare_lego, tmp_path_factory)


@pytest.fixture(scope="module")
def fox(tmp_path_factory: pytest.TempPathFactory) -> dict:
    return _segmented("fox", prepare_fox, tmp_path_factory)


@pytest.mark.xfail(strict=True, reason="issue 10: measured median 0.963, 5 of 50 views below "
                   "0.90 (min 0.656): 3 views the quick SIFT model does not register (their "
                   "salient guess misses the base plate) and 2 with mirrored quick cameras")
def test_lego_auto_masks(lego: dict) -> None:
    iou = lego["iou"]
    assert lego["report"]["method"] == "auto"
    assert np.median(iou) >= 0.96, np.round(np.sort(iou), 3)
    assert iou.min() >= 0.90, np.round(np.sort(iou), 3)


@pytest.mark.xfail(strict=True, reason="issue 10: measured median 0.782, 27 of 50 views "
                   "below 0.80 (salient alone: 0.864, 19 below): the salient guesses miss the "
                   "dark plaque in more views than the hull tolerates, and GrabCut's colour "
                   "models confuse the plaque with the wallpaper's shadows")
def test_fox_auto_masks(fox: dict) -> None:
    iou = fox["iou"]
    assert fox["report"]["method"] == "auto"
    assert np.median(iou) >= 0.92, np.round(np.sort(iou), 3)
    assert iou.min() >= 0.80, np.round(np.sort(iou), 3)
