"""Coarse-to-fine control points for the TPS (eq. 24): dense re-matching around the grid fit.

The grid matches (HDM, 8 px cells) give control points quantised to the grid.
:func:`dense_control_points` fits a first TPS on the grid inliers (UBRE choice of eq. 24's
regularisation with the grid quantisation noise), then
re-matches visible points on a finer grid inside the visible sROI in a small window around
the predicted infrared position by orientation correlation only (no HOL, no descriptor
prior: :func:`sadnet_sfm.matching.guided.dense_rematch`), with a backward and a local
consistency check; the kept dense matches are the control points of the final fit.
With ``grow_rounds`` (whole-image configuration) the stage is re-run seeded by its own
dense matches, so that the sampled region grows from the grid inliers outward (seed and
grow) instead of the grid TPS extrapolating far from its data.

:func:`refine_controls_warped` (optional, ``refine_radius`` > 0) re-measures each dense
match after the infrared orientation field is warped into the visible frame by a TPS of
the dense matches: the correlation window then compares undeformed content (a window
across a strong local bend no longer averages several displacements), the residual shift is
searched within +-``radius`` px with a quadratic peak, and matches whose peak is at the
window border or weak are dropped.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from sadnet_sfm.matching.guided import DenseConfig, dense_rematch, orientation_field
from sadnet_sfm.registration.select import subsample_controls
from sadnet_sfm.registration.tps import fit_tps

logger = logging.getLogger("sadnet_sfm")

__all__ = ["dense_control_points", "refine_controls_warped", "MIN_DENSE"]

#: fewer dense matches than this -> keep the grid control points
MIN_DENSE = 10


def dense_control_points(
    ir: np.ndarray, vis: np.ndarray, vis_mask: np.ndarray, vis_pts: np.ndarray,
    ir_pts: np.ndarray, conf: DenseConfig, grid_noise_std: float, max_points: int = 1000,
    max_dist_px: float = 0.0, refine_radius: int = 0, refine_min_score: float = 0.0,
    refine_half_patch: int = 0, grow_rounds: int = 0,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Dense control points (visible -> infrared) from the grid inliers.

    Args:
        ir, vis: float32 grey working images; vis_mask: bool visible sROI (working size).
        vis_pts, ir_pts: float (N, 2) grid inlier matches (working px), visible / infrared.
        conf: dense stage options (``conf.stride == 0``: off).
        grid_noise_std: per-axis noise of the grid ends (px), for the first TPS (UBRE).
        max_points: each TPS of the stage is fitted on at most this many points (a
            fixed-seed subset, as ``RegisterConfig.tps_max_points``; the solve is O(N^3)).
        max_dist_px: > 0: dense samples only within this distance (visible px) of a grid
            inlier: farther away the grid TPS extrapolates, and a wrong prediction there
            yields self-consistent wrong dense matches (whole-image sROIs: sky, flat
            ground). 0 = the whole visible sROI.
        grow_rounds: with ``max_dist_px`` > 0: this many more rounds, each seeded by the
            previous round's dense matches instead of the grid inliers (samples within
            ``max_dist_px`` of a dense match, predicted by their TPS): the covered region
            grows by up to ``max_dist_px`` per round while every prediction stays a short
            extrapolation from verified matches. 0 = off.
        refine_radius, refine_min_score, refine_half_patch: ``refine_radius`` > 0:
            :func:`refine_controls_warped` on the dense matches (search radius px, minimum
            peak correlation, window half side px, 0 = ``conf.half_patch``); 0 = off.

    Returns:
        (vis float32 (K, 2), ir float32 (K, 2), used): the dense matches and True, or the
        input points and False when the stage is off or keeps fewer than :data:`MIN_DENSE`.
    """
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    ir_pts = np.asarray(ir_pts, np.float64).reshape(-1, 2)
    keep = (vis_pts.astype(np.float32), ir_pts.astype(np.float32), False)
    if conf.stride <= 0 or len(vis_pts) < 5:
        return keep
    sroi = vis_mask
    if max_dist_px > 0:  # no samples where the grid fit only extrapolates
        vis_mask = _near(sroi, vis_pts, max_dist_px)
    try:
        predict = fit_tps(*subsample_controls(vis_pts, ir_pts, max_points), reg="ubre",
                          noise_std=grid_noise_std)
        out = keep
        for it in range(conf.iterations):
            a, b, _s = dense_rematch(ir, vis, vis_mask, predict, conf)
            if len(a) < MIN_DENSE:
                break
            out = (b, a, True)
            if it + 1 < conf.iterations:  # the last round's fit would be unused
                predict = fit_tps(*subsample_controls(b, a, max_points), reg="ubre",
                                  noise_std=conf.noise_std_px)
        for _ in range(grow_rounds if out[2] and max_dist_px > 0 else 0):
            predict = fit_tps(*subsample_controls(out[0], out[1], max_points), reg="ubre",
                              noise_std=conf.noise_std_px)
            a, b, _s = dense_rematch(ir, vis, _near(sroi, out[0], max_dist_px), predict, conf)
            if len(a) < MIN_DENSE:
                break
            out = (b, a, True)
        if out[2] and refine_radius > 0:
            b, a, ok = refine_controls_warped(ir, vis, out[0], out[1], refine_radius, conf,
                                              max_points, refine_min_score, refine_half_patch)
            if int(ok.sum()) >= MIN_DENSE:
                out = (b[ok], a[ok], True)
    except ValueError as exc:  # degenerate fit: keep the grid points
        logger.info("dense stage skipped (%s)", exc)
        return keep
    return out


def _near(mask: np.ndarray, pts: np.ndarray, dist: float) -> np.ndarray:
    """bool mask & (within ``dist`` px of one of the float (N, 2) points)."""
    from scipy.ndimage import distance_transform_edt

    h, w = mask.shape
    seed = np.ones((h, w), bool)
    xi = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
    yi = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
    seed[yi, xi] = False
    return mask & (distance_transform_edt(seed) <= dist)


def _quadratic_offset(sm: np.ndarray, s0: np.ndarray, sp: np.ndarray) -> np.ndarray:
    """Vertex offset in [-0.5, 0.5] of the parabola through (-1, sm), (0, s0), (1, sp)."""
    den = sm - 2.0 * s0 + sp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (sm - sp) / den, 0.0)
    return np.clip(off, -0.5, 0.5)


def refine_controls_warped(
    ir: np.ndarray, vis: np.ndarray, vis_pts: np.ndarray, ir_pts: np.ndarray, radius: int,
    conf: DenseConfig, max_points: int = 1000, min_score: float = 0.0, half_patch: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-measure matches after warping the infrared field by their TPS (module docstring).

    Args:
        ir, vis: float32 grey working images.
        vis_pts, ir_pts: float (K, 2) matches (visible, infrared), working px.
        radius: residual search radius (px, >= 1).
        conf: window and orientation-field options (``half_patch``, ``smoothing``,
            ``norm_sigma``, ``noise_std_px`` for the TPS).
        max_points: the TPS is fitted on at most this many matches (fixed-seed subset).
        min_score: minimum normalised correlation at the peak.
        half_patch: window half side (px); 0 = ``conf.half_patch``. After the warp the
            window holds little deformation, so it can be larger than the dense stage's.

    Returns:
        (vis float32 (K, 2) unchanged, refined ir float32 (K, 2), ok bool (K,): the peak is
        inside the window, at least ``min_score``, and the refined point inside the image).

    Raises:
        ValueError: radius < 1 or a degenerate TPS.
    """
    if radius < 1:
        raise ValueError(f"refine_controls_warped: radius must be >= 1, got {radius}")
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    ir_pts = np.asarray(ir_pts, np.float64).reshape(-1, 2)
    k = len(vis_pts)
    h1, w1 = vis.shape[:2]
    h0, w0 = ir.shape[:2]
    tps = fit_tps(*subsample_controls(vis_pts, ir_pts, max_points), reg="ubre",
                  noise_std=conf.noise_std_px)
    bmap = tps.grid(h1, w1, step=2).astype(np.float32)  # visible px -> infrared px
    f0 = orientation_field(ir, conf.smoothing, conf.norm_sigma)
    f1 = orientation_field(vis, conf.smoothing, conf.norm_sigma)
    fw = cv2.remap(f0, bmap[..., 0], bmap[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    hp = half_patch if half_patch > 0 else conf.half_patch
    b = hp + radius + 1
    f1 = cv2.copyMakeBorder(f1, b, b, b, b, cv2.BORDER_REFLECT)
    fw = cv2.copyMakeBorder(fw, b, b, b, b, cv2.BORDER_CONSTANT, value=0)
    r1 = np.rint(vis_pts).astype(np.int64)
    r1[:, 0] = np.clip(r1[:, 0], 0, w1 - 1)
    r1[:, 1] = np.clip(r1[:, 1], 0, h1 - 1)
    n = 2 * radius + 1
    surf = np.full((k, n, n), -1.0, np.float32)
    rr = hp + radius
    for i in range(k):
        x, y = r1[i] + b
        tpl = f1[y - hp : y + hp + 1, x - hp : x + hp + 1]
        reg = fw[y - rr : y + rr + 1, x - rr : x + rr + 1]
        if np.any(tpl) and np.any(reg):
            surf[i] = cv2.matchTemplate(reg, tpl, cv2.TM_CCORR_NORMED)
    best = surf.reshape(k, -1).argmax(1)
    by, bx = np.divmod(best, n)
    rows = np.arange(k)
    peak = surf[rows, by, bx]
    inner = (bx > 0) & (bx < n - 1) & (by > 0) & (by < n - 1)
    cx, cy = np.clip(bx, 1, n - 2), np.clip(by, 1, n - 2)
    dx = bx - radius + _quadratic_offset(surf[rows, cy, cx - 1], surf[rows, cy, cx],
                                         surf[rows, cy, cx + 1]) * inner
    dy = by - radius + _quadratic_offset(surf[rows, cy - 1, cx], surf[rows, cy, cx],
                                         surf[rows, cy + 1, cx]) * inner
    # the visible point p matches the warped field at p + d, i.e. infrared bmap(p + d)
    q = np.stack([vis_pts[:, 0] + dx, vis_pts[:, 1] + dy], 1).astype(np.float32)
    q[:, 0] = np.clip(q[:, 0], 0, w1 - 1)
    q[:, 1] = np.clip(q[:, 1], 0, h1 - 1)
    refined = np.stack([cv2.remap(bmap[..., c], q[:, None, 0].copy(), q[:, None, 1].copy(),
                                  cv2.INTER_LINEAR)[:, 0] for c in range(2)], 1)
    ok = inner & (peak >= min_score)
    ok &= (refined[:, 0] >= 0) & (refined[:, 0] <= w0 - 1)
    ok &= (refined[:, 1] >= 0) & (refined[:, 1] <= h0 - 1)
    return vis_pts.astype(np.float32), refined.astype(np.float32), ok
