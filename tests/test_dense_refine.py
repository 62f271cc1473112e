"""Warped re-measurement of dense control points (registration.dense.refine_controls_warped,
remeasure_controls and its ambiguity tests) on synthetic cross-modal pairs with a known
deformation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.matching.guided import DenseConfig
from sadnet_sfm.registration.dense import (
    RemeasureConfig,
    dense_control_points,
    peak_stats,
    refine_controls_warped,
    remeasure_controls,
    warped_surfaces,
)

H, W = 240, 300


def _ir_to_vis(p: np.ndarray) -> np.ndarray:
    """Known deformation: four Gaussian bumps of 11-12 px (sigma 20-24 px) -> local gradients
    up to ~0.35, so a 33 x 33 window sees several displacements."""
    x, y = p[..., 0], p[..., 1]

    def bump(cx, cy, s):
        return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * s * s))

    dx = 12.0 * bump(90, 80, 22.0) - 11.0 * bump(200, 150, 20.0)
    dy = -11.0 * bump(150, 70, 20.0) + 12.0 * bump(100, 170, 24.0)
    return np.stack([x + dx, y + dy], -1)


def _vis_to_ir(q: np.ndarray) -> np.ndarray:
    p = q.copy()
    for _ in range(60):
        p = p + (q - _ir_to_vis(p))
    return p


def _make_bent_pair():
    rng = np.random.default_rng(3)
    noise = cv2.GaussianBlur(rng.normal(size=(H, W)).astype(np.float32), (0, 0), 2.0)
    vis = ((noise - noise.min()) / (noise.max() - noise.min())).astype(np.float32)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    g = _ir_to_vis(np.stack([xs, ys], -1)).astype(np.float32)
    # "infrared": inverted, non-linear intensity of the visible texture, deformed
    ir = cv2.remap(1.0 - vis**0.7, g[..., 0], g[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REFLECT)
    gy, gx = np.mgrid[16 : H - 16 : 12, 16 : W - 16 : 12]
    grid_vis = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
    grid_ir = _vis_to_ir(grid_vis) + rng.uniform(-2.0, 2.0, grid_vis.shape)
    return ir, vis, grid_vis, grid_ir


@pytest.fixture(scope="module")
def bent_pair():
    return _make_bent_pair()


def _errors(vis_pts: np.ndarray, ir_pts: np.ndarray) -> np.ndarray:
    return np.linalg.norm(ir_pts - _vis_to_ir(vis_pts.astype(np.float64)), axis=1)


def test_warped_refinement_reduces_control_error(bent_pair):
    ir, vis, grid_vis, grid_ir = bent_pair
    mask = np.ones((H, W), bool)
    conf = DenseConfig()
    v0, i0, used0 = dense_control_points(ir, vis, mask, grid_vis, grid_ir, conf, 2.0)
    v1, i1, used1 = dense_control_points(ir, vis, mask, grid_vis, grid_ir, conf, 2.0,
                                         refine_radius=2)
    assert used0 and used1 and len(v1) > 0.8 * len(v0)
    e0, e1 = _errors(v0, i0), _errors(v1, i1)
    # measured: p90 1.05 -> 0.29 px, mean 0.29 -> 0.16 px, median 0.07 -> 0.11 px
    assert np.percentile(e1, 90) < 0.5 * np.percentile(e0, 90)
    assert np.percentile(e1, 90) < 0.5 and e1.mean() < 0.6 * e0.mean()
    assert np.median(e1) < 0.25


def test_refine_controls_warped_rejects_bad_radius(bent_pair):
    ir, vis, grid_vis, grid_ir = bent_pair
    with pytest.raises(ValueError, match="radius"):
        refine_controls_warped(ir, vis, grid_vis, grid_ir, 0, DenseConfig())


def test_seed_and_grow_extends_coverage_and_stays_accurate(bent_pair):
    """Grid inliers on the left third only: without growth the dense samples stay within
    ``max_dist_px`` of them; three grow rounds reach across the image, the new controls
    as accurate as the first ones (known deformation)."""
    ir, vis, grid_vis, grid_ir = bent_pair
    left = grid_vis[:, 0] < 100
    mask = np.ones((H, W), bool)
    conf = DenseConfig()
    v0, i0, used0 = dense_control_points(ir, vis, mask, grid_vis[left], grid_ir[left], conf,
                                         2.0, max_dist_px=40.0)
    v3, i3, used3 = dense_control_points(ir, vis, mask, grid_vis[left], grid_ir[left], conf,
                                         2.0, max_dist_px=40.0, grow_rounds=3)
    assert used0 and used3
    assert v0[:, 0].max() < 100 + 40 + 1
    assert v3[:, 0].max() > 100 + 2 * 40 and len(v3) > 1.5 * len(v0)
    e0, e3 = _errors(v0, i0), _errors(v3, i3)
    assert np.median(e3) < 0.3 and np.percentile(e3, 90) < max(1.5, 1.5 * np.percentile(e0, 90))


def _smooth(p: np.ndarray) -> np.ndarray:
    """A smooth known deformation: translation, shear and one 6-px bump of sigma 70 px."""
    x, y = p[..., 0], p[..., 1]
    b = np.exp(-((x - 150) ** 2 + (y - 120) ** 2) / (2 * 70.0**2))
    return np.stack([x + 5 + 6 * b, y - 3 + 0.01 * x - 4 * b], -1)


def _smooth_inv(q: np.ndarray) -> np.ndarray:
    p = q.copy()
    for _ in range(60):
        p = p + (q - _smooth(p))
    return p


def _cross_modal_pair():
    """vis: texture A; ir: the inverted, non-linear A deformed by :func:`_smooth`, plus an
    independent texture B of larger amplitude (content one modality has and the other has
    not), so that a small correlation window gives a noisy peak."""
    rng = np.random.default_rng(7)

    def tex():
        t = cv2.GaussianBlur(rng.normal(size=(H, W)).astype(np.float32), (0, 0), 2.0)
        return (t - t.min()) / np.ptp(t)

    a, b = tex(), tex()
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    g = _smooth(np.stack([xs, ys], -1)).astype(np.float32)
    ir = cv2.remap(1.0 - a**0.7, g[..., 0], g[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REFLECT) + 1.2 * b
    gy, gx = np.mgrid[16 : H - 16 : 12, 16 : W - 16 : 12]
    grid_vis = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
    grid_ir = _smooth_inv(grid_vis) + rng.uniform(-2.0, 2.0, grid_vis.shape)
    return ir.astype(np.float32), a.astype(np.float32), grid_vis, grid_ir


def test_remeasure_with_larger_window_reduces_control_error():
    """After the warp by the dense matches' TPS, a 65-px window (the dense stage's: 33)
    re-measures the controls more precisely; the same window after the warp does not
    (measured: median 0.47 -> 0.30 px, p90 0.96 -> 0.57; same window 0.45 px)."""
    ir, vis, grid_vis, grid_ir = _cross_modal_pair()
    mask = np.ones((H, W), bool)
    conf = DenseConfig()

    def err(v, i):
        return np.linalg.norm(i - _smooth_inv(v.astype(np.float64)), axis=1)

    v0, i0, used0 = dense_control_points(ir, vis, mask, grid_vis, grid_ir, conf, 2.0)
    rem = RemeasureConfig(half_patch=32, radius=3, max_peak_ratio=0.8, min_sharpness=0.01)
    v1, i1, used1 = dense_control_points(ir, vis, mask, grid_vis, grid_ir, conf, 2.0,
                                         remeasure=rem)
    assert used0 and used1 and len(v1) > 0.95 * len(v0)
    e0, e1 = err(v0, i0), err(v1, i1)
    assert np.median(e1) < 0.75 * np.median(e0), (np.median(e0), np.median(e1))
    assert np.percentile(e1, 90) < 0.7 * np.percentile(e0, 90)
    v2, i2, _ = dense_control_points(ir, vis, mask, grid_vis, grid_ir, conf, 2.0,
                                     remeasure=RemeasureConfig(half_patch=16, drop=False))
    assert len(v2) == len(v0)  # drop=False keeps every control
    assert np.median(err(v2, i2)) > 0.9 * np.median(e0)  # the gain is the window's


def _stripes_and_texture():
    """vis: random texture on the left half, vertical stripes (period 10 px) on the right,
    flat at the bottom; ir: contrast-inverted copy shifted by (3, -2) px."""
    rng = np.random.default_rng(5)
    h, w = 160, 240
    tex = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.min()) / np.ptp(tex)
    xs = np.arange(w, dtype=np.float32)
    stripes = np.tile(0.5 + 0.5 * np.sin(2 * np.pi * xs / 10.0), (h, 1))
    vis = np.where(np.arange(w)[None] < w // 2, tex, stripes).astype(np.float32)
    vis[120:] = 0.5
    shift = np.float32([[1, 0, 3], [0, 1, -2]])
    ir = cv2.warpAffine(1.0 - vis, shift, (w, h), borderMode=cv2.BORDER_REFLECT)
    ys, xs2 = np.mgrid[0:h, 0:w].astype(np.float32)
    bmap = np.dstack([xs2 + 3.0, ys - 2.0])  # the true backward map visible -> ir
    return ir, vis, bmap


def test_ambiguity_tests_drop_repetitive_and_flat_controls():
    ir, vis, bmap = _stripes_and_texture()
    pts = np.array([[60, 60], [40, 40], [180, 60], [200, 40], [60, 140], [180, 140]],
                   np.float64)
    surf = warped_surfaces(ir, vis, pts, bmap, 12, 8)
    st = peak_stats(surf, 3)
    tex, rep, flat = slice(0, 2), slice(2, 4), slice(4, 6)
    assert np.all(st["ratio"][tex] < 0.7) and np.all(st["ratio"][rep] > 0.9)
    assert np.all(st["sharpness"][tex] > 0.05) and np.all(st["sharpness"][flat] < 0.01)
    assert np.all(np.abs(st["dx"][tex]) < 0.3) and np.all(np.abs(st["dy"][tex]) < 0.3)
    conf = RemeasureConfig(half_patch=12, radius=3, max_peak_ratio=0.8, min_sharpness=0.02)
    v, i, ok = remeasure_controls(ir, vis, pts, bmap, conf)
    assert ok.tolist() == [True, True, False, False, False, False]
    assert np.abs(i[ok] - (pts[ok] + [3.0, -2.0])).max() < 0.3


def test_remeasure_config_rejects_bad_values():
    with pytest.raises(ValueError, match="ambiguity_radius"):
        RemeasureConfig(half_patch=16, radius=6, ambiguity_radius=8)
    with pytest.raises(ValueError, match="warp"):
        RemeasureConfig(warp="final")
    with pytest.raises(ValueError, match="half_patch"):
        remeasure_controls(np.zeros((8, 8), np.float32), np.zeros((8, 8), np.float32),
                           np.zeros((1, 2)), np.zeros((8, 8, 2), np.float32),
                           RemeasureConfig())
