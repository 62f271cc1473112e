"""sROI grid keypoints (Sec. III-B: one feature point per 1/8 sROI cell)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from sadnet_sfm.sroi.grid import (
    cell_centers,
    cell_mask_from_mask,
    refine_keypoints,
    sroi_grid_keypoints,
)


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    img -= img.min()
    return img / img.max()


def _disc(h: int, w: int, cx: float, cy: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def test_cell_mask_coverage_by_hand():
    mask = np.zeros((20, 27), bool)  # 2 x 3 full cells; the partial border is dropped
    mask[0:4, 0:8] = True  # cell (0, 0): 32 / 64 px
    mask[0:8, 8:11] = True
    mask[0, 11] = True  # cell (0, 1): 25 px
    mask[8:16, 16:24] = True  # cell (1, 2): full
    mask[16:, :] = True  # outside the full cells
    cm = cell_mask_from_mask(mask, 8, 0.5)
    assert cm.shape == (2, 3) and cm.dtype == bool
    np.testing.assert_array_equal(cm, [[True, False, False], [False, False, True]])
    np.testing.assert_array_equal(  # 25 / 64 = 0.39 < 0.40
        cell_mask_from_mask(mask, 8, 0.40), [[True, False, False], [False, False, True]]
    )
    np.testing.assert_array_equal(
        cell_mask_from_mask(mask, 8, 0.39), [[True, True, False], [False, False, True]]
    )
    with pytest.raises(ValueError, match="min_coverage"):
        cell_mask_from_mask(mask, 8, 0.0)


@pytest.mark.parametrize("refine", ["dog", "center"])
def test_keypoints_in_cell_and_mask(refine):
    h, w = 120, 160
    mask = _disc(h, w, 80, 60, 45) & ~_disc(h, w, 95, 50, 12)
    img = _texture(h, w)
    img[:, :40] = 0.5  # texture-less band: "dog" falls back to the cell centre there
    f = sroi_grid_keypoints(img, mask, stride=8, refine=refine)
    cm = cell_mask_from_mask(mask, 8)
    assert len(f) == cm.sum() and f.descriptors is None and f.hol is None
    np.testing.assert_array_equal(cm[f.cells[:, 1], f.cells[:, 0]], True)
    assert f.keypoints.dtype == np.float32 and f.cells.dtype == np.int32
    near = np.floor(f.keypoints + 0.5).astype(int)
    np.testing.assert_array_equal(near // 8, f.cells)  # inside its own cell
    assert mask[near[:, 1], near[:, 0]].all()  # inside the mask
    flat = f.cells[:, 0] * 8 + 7 < 28  # >= 12 px (6 DoG sigmas) from the texture
    if refine == "center":
        full = mask[near[:, 1], near[:, 0]]
        assert full.all()
    centres = cell_centers(f.cells, 8)
    inside = mask[f.cells[:, 1] * 8 + 4, f.cells[:, 0] * 8 + 4]
    np.testing.assert_array_equal(f.keypoints[flat & inside], centres[flat & inside])
    if refine == "dog":
        moved = np.abs(f.keypoints[~flat] - centres[~flat]).max(axis=1) > 0.1
        assert moved.mean() > 0.9
        assert np.abs(f.keypoints - np.rint(f.keypoints)).max() > 0.05  # sub-pixel
        assert f.scores.shape == (len(f),) and f.scores.dtype == np.float32
        assert f.subset(~flat).scores.shape == ((~flat).sum(),)
    else:
        assert f.scores is None


def test_scores_are_the_dog_peak_of_each_cell():
    img = _texture(64, 96)
    img[:, :48] = 0.5  # left half texture-less
    f = sroi_grid_keypoints(img, np.ones((64, 96), bool), stride=8)
    left = f.cells[:, 0] * 8 + 7 < 48 - 12  # >= 12 px (6 DoG sigmas) from the texture
    right = f.cells[:, 0] * 8 >= 48 + 12
    assert left.sum() >= 8 and right.sum() >= 8
    assert f.scores[left].max() < 1e-6 < f.scores[right].min()


def test_center_mode_full_mask():
    f = sroi_grid_keypoints(
        np.zeros((32, 48), np.float32), np.ones((32, 48), bool), refine="center"
    )
    assert len(f) == 24
    np.testing.assert_array_equal(f.keypoints, f.cells * 8 + 3.5)
    np.testing.assert_array_equal(f.cells[:4], [[0, 0], [1, 0], [2, 0], [3, 0]])  # row-major


@pytest.mark.parametrize("shift", [(3.4, 0.0), (1.7, -2.3), (-5.0, 4.0)])
def test_dog_keypoints_repeatable_under_shift(shift):
    """The refined keypoints follow a (sub-)pixel image shift (track chaining in SfM)."""
    h, w = 240, 320
    img = _texture(h, w, seed=1)
    a = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    img2 = cv2.warpAffine(img, a, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    full = np.ones((h, w), bool)
    f1 = sroi_grid_keypoints(img, full)
    f2 = sroi_grid_keypoints(img2, full)
    k = f1.keypoints
    inner = (k[:, 0] > 16) & (k[:, 0] < w - 16) & (k[:, 1] > 16) & (k[:, 1] < h - 16)
    dist, _ = cKDTree(f2.keypoints).query(k[inner] + np.float32(shift))
    # observed 0.68-0.70 within 0.3 px, 0.72-0.76 within 1 px (median of those 0-0.065 px)
    assert (dist < 0.3).mean() > 0.6
    assert np.median(dist[dist < 1.0]) < 0.1
    # cell centres do not follow the shift at all
    fc = sroi_grid_keypoints(img, full, refine="center")
    dc, _ = cKDTree(fc.keypoints).query(fc.keypoints + np.float32(shift))
    assert (dc < 0.3).mean() < (dist < 0.3).mean() or shift[0] % 8 == 0


def test_grid_errors_and_empty():
    with pytest.raises(ValueError, match="shape"):
        sroi_grid_keypoints(np.zeros((16, 16), np.float32), np.ones((16, 8), bool))
    with pytest.raises(ValueError, match="refine"):
        sroi_grid_keypoints(np.zeros((16, 16), np.float32), np.ones((16, 16), bool), refine="x")
    f = sroi_grid_keypoints(np.zeros((16, 16), np.float32), np.zeros((16, 16), bool))
    assert len(f) == 0 and f.keypoints.shape == (0, 2) and f.cell_mask.shape == (2, 2)


def test_refine_keypoints_finds_blob_centres_at_full_resolution():
    # Gaussian blobs (sigma 4 px) at known sub-pixel centres on a 2x image; keypoints start
    # up to 1.2 px off (what a half-resolution detection mapped to full resolution gives).
    rng = np.random.default_rng(3)
    h, w = 160, 240
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    centres = np.array([[30.3, 40.7], [90.6, 41.2], [150.45, 80.1], [200.8, 120.35],
                        [60.2, 120.9], [120.7, 100.6]])
    img = np.zeros((h, w))
    for cx, cy in centres:
        img += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 4.0**2))
    img = (img / img.max()).astype(np.float32)
    start = centres + rng.uniform(-1.2, 1.2, centres.shape)
    out = refine_keypoints(img, start, sigma=2.5, radius=2)
    assert out.shape == (6, 2) and out.dtype == np.float32
    err = np.linalg.norm(out - centres, axis=1)
    assert err.max() < 0.2, err
    assert np.all(np.abs(out - start) <= 2.49 + 1e-6)  # stays inside the search window
    assert refine_keypoints(img, np.zeros((0, 2)), 2.5).shape == (0, 2)
    with pytest.raises(ValueError, match="grey"):
        refine_keypoints(np.zeros((4, 4, 3), np.float32), start, 2.5)
