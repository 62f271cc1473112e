"""``segment`` (default method) on the shared multi-view sets against the issue's targets.

Slow; skipped without ../shared/data. Targets not reached are ``xfail`` (strict where the
figure repeats) with the measured figure in the reason.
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


def test_lego_auto_masks_median(lego: dict) -> None:
    iou = lego["iou"]
    assert lego["report"]["method"] == "auto"
    assert np.median(iou) >= 0.96, np.round(np.sort(iou), 3)


@pytest.mark.xfail(strict=False, reason="issue 10: lego none below 0.90 is met in some runs "
                   "only: min 0.926 (bench on cached quick cameras) and >= 0.90 in one "
                   "clean-checkout CI run, 0.874 in the next (the quick model is not "
                   "bit-repeatable and its mirrored cameras vary)")
def test_lego_auto_masks_no_view_below_090(lego: dict) -> None:
    iou = lego["iou"]
    assert iou.min() >= 0.90, np.round(np.sort(iou), 3)


def test_fox_auto_masks_no_view_below_080(fox: dict) -> None:
    iou = fox["iou"]
    assert fox["report"]["method"] == "auto"
    assert iou.min() >= 0.80, np.round(np.sort(iou), 3)


def test_fox_auto_masks_median(fox: dict) -> None:
    # issue 10's target (figures over quick models: BENCHMARKS.md)
    iou = fox["iou"]
    assert np.median(iou) >= 0.92, np.round(np.sort(iou), 3)
