"""Dense coarse-to-fine stage (matching/guided.py dense_rematch, registration/dense.py) and
the TNO / LLVIP development set generator (datasets/ir_vis_dev.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.matching.guided import DenseConfig, dense_rematch
from sadnet_sfm.registration.dense import dense_control_points

W, H = 192, 144


def _texture(seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 2.0)
    img += 0.7 * cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 6.0)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return ((img - img.min()) / (img.max() - img.min())).astype(np.float32)


def _pair(shift=(2.6, -1.7)):
    """vi texture and an inverted-contrast 'infrared' whose pixel p shows vi pixel p + shift."""
    vi = _texture()
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    ir = cv2.remap((1.0 - vi**0.6).astype(np.float32), xs + shift[0], ys + shift[1],
                   cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    mask = np.zeros((H, W), bool)
    mask[24:120, 40:152] = True
    return ir, vi, mask, np.asarray(shift)


def test_dense_rematch_recovers_subpixel_shift_from_a_biased_prediction():
    ir, vi, mask, shift = _pair()
    # prediction off by 3 px (a biased coarse fit): the true ir point of vi q is q - shift
    pts0, pts1, score = dense_rematch(ir, vi, mask, lambda q: q - shift + [3.0, 0.0],
                                      DenseConfig(stride=4, radius=6))
    assert len(pts0) > 200 and np.all(mask[pts1[:, 1].astype(int), pts1[:, 0].astype(int)])
    err = np.linalg.norm(pts0 - (pts1 - shift), axis=1)
    assert np.median(err) < 0.5, np.median(err)
    assert np.all(np.isfinite(score))
    assert dense_rematch(ir, vi, mask, lambda q: q, DenseConfig(stride=0))[0].shape == (0, 2)


def test_dense_rematch_rejects_unrelated_images():
    ir, vi, mask, shift = _pair()
    noise = np.random.default_rng(1).random((H, W)).astype(np.float32)
    a, _, _ = dense_rematch(noise, vi, mask, lambda q: q - shift, DenseConfig())
    good, _, _ = dense_rematch(ir, vi, mask, lambda q: q - shift, DenseConfig())
    assert len(a) < 0.2 * len(good)


def test_dense_control_points_improve_on_quantised_grid_points():
    ir, vi, mask, shift = _pair()
    ys, xs = np.mgrid[28:118:8, 44:150:8]
    vis = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    grid_ir = np.round((vis - shift) / 8.0) * 8.0  # ends quantised to an 8 px grid
    c_vis, c_ir, used = dense_control_points(ir, vi, mask, vis, grid_ir, DenseConfig(),
                                             8 / np.sqrt(12))
    assert used and len(c_vis) > 100
    err = np.linalg.norm(c_ir - (c_vis - shift), axis=1)
    assert np.median(err) < 0.5
    off = dense_control_points(ir, vi, mask, vis, grid_ir, DenseConfig(stride=0), 2.3)
    assert not off[2] and np.array_equal(off[1], grid_ir.astype(np.float32))


def test_dense_config_validates():
    with pytest.raises(ValueError, match="radius"):
        DenseConfig(radius=0)
    with pytest.raises(ValueError, match="noise_std_px"):
        DenseConfig(noise_std_px=0)


def test_dev_set_generator(tmp_path):
    import scipy.io

    from datasets.ir_vis_dev import hot_boxes, random_warp, write_dev_set
    from sadnet_sfm.registration.msrs import evaluation_pairs, load_pair, sroi_masks

    gt = random_warp((120, 160), np.random.default_rng(0), mean_disp_px=10.0)
    ys, xs = np.mgrid[0:120, 0:160]
    d = gt - np.stack([xs, ys], -1)
    assert abs(np.mean(np.hypot(d[..., 0], d[..., 1])) - 10.0) < 1e-3
    # a fake TNO folder: one warm person-sized blob on a textured background
    vi = (_texture(2) * 255).astype(np.uint8)
    ir = (vi * 0.3).astype(np.uint8)
    ir[40:90, 80:92] = 230  # narrower than the top-hat disc (10 % of 192 px)
    for sub in ("ir", "vi"):
        (tmp_path / "src" / "tno" / sub).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "src" / "tno" / "ir" / "01.png"), ir)
    cv2.imwrite(str(tmp_path / "src" / "tno" / "vi" / "01.png"), cv2.merge([vi, vi, vi]))
    boxes = hot_boxes(ir)
    assert len(boxes) == 1 and boxes[0][0] <= 80 and boxes[0][2] >= 91
    names = write_dev_set(tmp_path / "dev", tmp_path / "src")
    assert names == ["tno_01.png"]
    flow = scipy.io.loadmat(str(tmp_path / "dev" / "flow" / "tno_01.png.mat"))["flow"]
    assert flow.shape == (1, H, W, 2)
    used, skipped = evaluation_pairs(tmp_path / "dev")
    assert used == names and not skipped
    pair = load_pair(tmp_path / "dev", "tno_01.png")
    m_ir, m_vi = sroi_masks(pair)
    assert m_ir.any() and m_vi.any()
    # ir_warp(p) = ir(gt(p)) with the loaded ground truth
    back = cv2.remap(ir, pair.gt[..., 0], pair.gt[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)
    assert np.abs(back.astype(int) - pair.ir_warp.astype(int)).mean() < 1.0
