"""Warped re-measurement of dense control points (registration.dense.refine_controls_warped)
on a synthetic cross-modal pair with a strong known local deformation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.matching.guided import DenseConfig
from sadnet_sfm.registration.dense import dense_control_points, refine_controls_warped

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
