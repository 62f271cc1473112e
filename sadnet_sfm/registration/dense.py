"""Coarse-to-fine control points for the TPS (eq. 24): dense re-matching around the grid fit.

The grid matches (HDM, 8 px cells) give control points quantised to the grid.
:func:`dense_control_points` fits a first TPS on the grid inliers (UBRE choice of eq. 24's
regularisation with the grid quantisation noise), then
re-matches visible points on a finer grid inside the visible sROI in a small window around
the predicted infrared position by orientation correlation only (no HOL, no descriptor
prior: :func:`sadnet_sfm.matching.guided.dense_rematch`), with a backward and a local
consistency check; the kept dense matches are the control points of the final fit.
"""

from __future__ import annotations

import logging

import numpy as np

from sadnet_sfm.matching.guided import DenseConfig, dense_rematch
from sadnet_sfm.registration.select import subsample_controls
from sadnet_sfm.registration.tps import fit_tps

logger = logging.getLogger("sadnet_sfm")

__all__ = ["dense_control_points", "MIN_DENSE"]

#: fewer dense matches than this -> keep the grid control points
MIN_DENSE = 10


def dense_control_points(
    ir: np.ndarray, vis: np.ndarray, vis_mask: np.ndarray, vis_pts: np.ndarray,
    ir_pts: np.ndarray, conf: DenseConfig, grid_noise_std: float, max_points: int = 1000,
    max_dist_px: float = 0.0,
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

    Returns:
        (vis float32 (K, 2), ir float32 (K, 2), used): the dense matches and True, or the
        input points and False when the stage is off or keeps fewer than :data:`MIN_DENSE`.
    """
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    ir_pts = np.asarray(ir_pts, np.float64).reshape(-1, 2)
    keep = (vis_pts.astype(np.float32), ir_pts.astype(np.float32), False)
    if conf.stride <= 0 or len(vis_pts) < 5:
        return keep
    if max_dist_px > 0:  # no samples where the grid fit only extrapolates
        from scipy.ndimage import distance_transform_edt

        h, w = vis_mask.shape
        seed = np.ones((h, w), bool)
        xi = np.clip(np.rint(vis_pts[:, 0]).astype(np.int64), 0, w - 1)
        yi = np.clip(np.rint(vis_pts[:, 1]).astype(np.int64), 0, h - 1)
        seed[yi, xi] = False
        vis_mask = vis_mask & (distance_transform_edt(seed) <= max_dist_px)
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
    except ValueError as exc:  # degenerate fit: keep the grid points
        logger.info("dense stage skipped (%s)", exc)
        return keep
    return out
