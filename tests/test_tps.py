"""Thin-plate spline (eq. 24), warps and the RANSAC gate."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.registration.ransac import ransac_inliers
from sadnet_sfm.registration.tps import fit_tps
from sadnet_sfm.registration.warp import (
    fit_homography,
    homography_backward_map,
    tps_backward_map,
    valid_region,
    warp_image,
)


def _smooth_warp(pts: np.ndarray) -> np.ndarray:
    x, y = pts[:, 0], pts[:, 1]
    return np.stack(
        [1.05 * x + 0.02 * y + 3.0 + 4.0 * np.sin(x / 40.0) * np.cos(y / 50.0),
         -0.03 * x + 0.97 * y - 2.0 + 3.0 * np.cos(x / 35.0 + y / 60.0)], axis=1)


def test_tps_recovers_smooth_warp():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 200, size=(100, 2))
    tps = fit_tps(src, _smooth_warp(src), reg=0.0)
    ys, xs = np.mgrid[20:181:4, 20:181:4].astype(np.float64)
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    err = np.linalg.norm(tps(grid) - _smooth_warp(grid), axis=1)
    assert err.max() < 0.5
    assert np.median(err) < 0.1


def test_tps_interpolates_exactly_with_reg0_and_smooths_with_reg():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 100, size=(30, 2))
    dst = src + rng.normal(0, 2.0, size=src.shape)
    np.testing.assert_allclose(fit_tps(src, dst, reg=0.0)(src), dst, atol=1e-6)
    smooth = fit_tps(src, dst, reg=10.0)(src)
    assert np.abs(smooth - dst).max() > 0.1  # no longer interpolates


def test_tps_affine_is_exact_and_scale_invariant():
    rng = np.random.default_rng(2)
    src = rng.uniform(0, 50, size=(20, 2))
    a = np.array([[1.1, 0.2], [-0.1, 0.9]])
    dst = src @ a.T + [5.0, -3.0]
    tps = fit_tps(src, dst, reg=0.5)  # an affine map has zero bending: reg changes nothing
    q = rng.uniform(0, 50, size=(10, 2))
    np.testing.assert_allclose(tps(q), q @ a.T + [5.0, -3.0], atol=1e-6)
    big = fit_tps(src * 10, dst * 10, reg=0.5)
    np.testing.assert_allclose(big(q * 10), tps(q) * 10, atol=1e-5)


def test_tps_degenerate_inputs_raise():
    line = np.stack([np.arange(10.0), 2 * np.arange(10.0) + 1], 1)
    with pytest.raises(ValueError, match="collinear"):
        fit_tps(line, line + 1)
    with pytest.raises(ValueError, match="at least 3"):
        fit_tps(np.zeros((2, 2)) + [[0, 0], [1, 1]], np.zeros((2, 2)))
    with pytest.raises(ValueError, match="equal shape"):
        fit_tps(np.zeros((5, 2)), np.zeros((4, 2)))
    # duplicates are merged, not singular
    pts = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [10, 10]], float)
    tps = fit_tps(pts, pts + 1)
    np.testing.assert_allclose(tps(pts), pts + 1, atol=1e-6)


def test_dense_grid_step_matches_exact():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 64, size=(40, 2))
    tps = fit_tps(src, _smooth_warp(src), reg=0.01)
    exact = tps.grid(48, 64, step=1)
    approx = tps.grid(48, 64, step=4)
    assert exact.shape == (48, 64, 2) and exact.dtype == np.float32
    assert np.abs(exact - approx).max() < 0.1
    np.testing.assert_allclose(exact[10, 20], tps(np.array([[20.0, 10.0]]))[0], atol=1e-4)


def test_backward_warp_translation():
    ir = np.zeros((40, 50), np.uint8)
    ir[10:20, 15:25] = 200
    # visible pixel q shows infrared pixel q + (3, 2)
    vis_pts = np.array([[5, 5], [40, 5], [5, 30], [40, 30], [20, 15]], float)
    bmap, _ = tps_backward_map(vis_pts, vis_pts + [3, 2], (40, 50), step=1)
    warped = warp_image(ir, bmap)
    assert warped.shape == (40, 50)
    assert warped[8:18, 12:22].min() == 200 and warped[18:, :].max() == 0
    assert not valid_region(bmap, ir.shape)[-1, -1]
    hom, inl = fit_homography(vis_pts, vis_pts + [3, 2])
    assert inl.all()
    np.testing.assert_allclose(homography_backward_map(hom, (40, 50)), bmap, atol=1e-3)


def test_ransac_gate():
    rng = np.random.default_rng(4)
    p0 = rng.uniform(0, 300, size=(60, 2))
    p1 = p0 * 1.1 + [5, -7]
    bad = np.arange(60) % 6 == 0
    p1[bad] += rng.uniform(40, 80, size=(bad.sum(), 2))
    inl = ransac_inliers(p0, p1, "homography", threshold=5.0)
    assert inl.dtype == bool and inl.shape == (60,)
    assert np.array_equal(inl, ~bad)
    assert ransac_inliers(p0[:3], p1[:3], "homography").all()  # too few: kept (warning)
    assert ransac_inliers(p0[:5], p1[:5], "fundamental").all()
    assert ransac_inliers(p0, p1, "affine", threshold=5.0)[~bad].all()
    assert ransac_inliers(p0, p1, "none").all()
    with pytest.raises(ValueError, match="unknown RANSAC model"):
        ransac_inliers(p0, p1, "tps")


def test_tps_reg_rules_smooth_noisy_points():
    """GCV / UBRE pick a larger regularisation for noisier control points and beat an
    interpolating TPS on noisy data (no ground truth used by the rules)."""
    rng = np.random.default_rng(5)
    src = rng.uniform(0, 200, size=(150, 2))
    ys, xs = np.mgrid[20:181:5, 20:181:5].astype(np.float64)
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    chosen = []
    for noise in (0.2, 3.0):
        dst = _smooth_warp(src) + rng.normal(0, noise, size=src.shape)
        err0 = fit_tps(src, dst, 0.0)(grid) - _smooth_warp(grid)
        interp = np.median(np.linalg.norm(err0, axis=1))
        for rule in ("gcv", "ubre"):
            tps = fit_tps(src, dst, rule, noise_std=noise)
            err = np.median(np.linalg.norm(tps(grid) - _smooth_warp(grid), axis=1))
            chosen.append((rule, noise, tps.reg))
            if noise > 1:
                assert err < 0.7 * interp, (rule, err, interp)
    regs = {(r, n): v for r, n, v in chosen}
    assert regs[("gcv", 3.0)] > regs[("gcv", 0.2)] and regs[("ubre", 3.0)] > regs[("ubre", 0.2)]
    with pytest.raises(ValueError, match="noise_std"):
        fit_tps(src, src, "ubre")
    with pytest.raises(ValueError, match="reg must be"):
        fit_tps(src, src, "loo")


def test_fit_homography_turns_an_opencv_failure_into_value_error(monkeypatch):
    import cv2

    def failing(*args, **kwargs):
        raise cv2.error("OpenCV: (-215:Assertion failed) !model.empty()")

    monkeypatch.setattr(cv2, "findHomography", failing)
    pts = np.array([[5, 5], [40, 5], [5, 30], [40, 30], [20, 15]], float)
    with pytest.raises(ValueError, match="no homography found from 5 matches"):
        fit_homography(pts, pts + [3, 2])
