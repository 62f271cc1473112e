"""Scoring of one method's matches in the Table II evaluation
(:mod:`sadnet_sfm.registration.eval_matching`): the end-point errors of the transforms fitted
on them (grid, fine level, dense stage, and the transform ``register`` fits)."""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from sadnet_sfm.matching.fine import FineConfig, refine_matches
from sadnet_sfm.matching.guided import DenseConfig
from sadnet_sfm.registration.config import RegisterConfig
from sadnet_sfm.registration.controls import dense_controls, fit_transform
from sadnet_sfm.registration.ransac import ransac_inliers
from sadnet_sfm.registration.select import subsample_controls
from sadnet_sfm.registration.warp import homography_backward_map, tps_backward_map

logger = logging.getLogger("sadnet_sfm")

__all__ = ["epe_after", "NO_EPE", "STRIDE", "CORRECT_PX", "QUANT_STD", "RANSAC_PX"]

STRIDE = 8
CORRECT_PX = 8.0
TPS_REG = "ubre"
TPS_REG_FIXED = 0.05
#: per-axis noise of a grid-quantised match end (uniform over an 8 px cell): 8 / sqrt(12)
QUANT_STD = STRIDE / math.sqrt(12.0)
RANSAC_PX = 10.0


def epe_after(p0: np.ndarray, p1: np.ndarray, ir: np.ndarray, vi: np.ndarray,
               inv_gt: np.ndarray, vi_mask: np.ndarray, none_epe: float,
               fine: FineConfig, dense: DenseConfig | None = None,
               min_inliers: int = RegisterConfig.min_inliers, whole: bool = False,
               reg_conf: RegisterConfig | None = None) -> dict:
    """Median EPE inside the visible sROI of transforms fitted on the RANSAC inliers of the
    matches (p0 in ir_warp, p1 in vi): TPS (reg by UBRE with the grid quantisation noise
    8 / sqrt(12) px), TPS (fixed reg 0.05, the former setting), least-squares
    homography, each on the grid positions and after the fine level (the infrared end of
    every inlier refined, :func:`sadnet_sfm.matching.fine.refine_matches`); with the dense
    stage also ``epe_registered``: the transform ``register`` fits by default
    (``whole``: the whole-image configuration). TPS fits use at most
    ``reg_conf.tps_max_points`` controls, as ``register``."""
    from sadnet_sfm.fusion.metrics import epe

    reg_conf = RegisterConfig() if reg_conf is None else reg_conf
    keys = ("epe_tps", "epe_tps_fixed", "epe_hom", "epe_tps_fine", "epe_tps_fixed_fine",
            "epe_hom_fine", "epe_tps_dense", "epe_hom_dense", "epe_registered")
    out = dict.fromkeys(keys, none_epe)
    out["epe_fallback"] = True
    out["num_dense"] = 0
    dense = DenseConfig(stride=0) if dense is None else dense
    if dense.stride <= 0:  # not run for this method
        out["epe_tps_dense"] = out["epe_hom_dense"] = out["epe_registered"] = None
    # min_inliers: what `register` accepts (else it fails); below it, scored unregistered
    if len(p0) < min_inliers:
        return out
    inl = ransac_inliers(p0, p1, model="homography", threshold=RANSAC_PX)
    if inl.sum() < min_inliers:
        return out
    out["epe_fallback"] = False
    vis = p1[inl].astype(np.float64)
    grid_ir = p0[inl].astype(np.float64)
    fine_ir = refine_matches(ir, vi, p0[inl], p1[inl], fine).astype(np.float64)
    d_vis, d_ir, used, trusted = dense_controls(ir, vi, vi_mask, vis, fine_ir, reg_conf, whole,
                                       QUANT_STD, dense)
    out["num_dense"] = int(len(d_vis)) if used else 0
    sets = [("", vis, grid_ir, QUANT_STD), ("_fine", vis, fine_ir, QUANT_STD)]
    if dense.stride > 0:
        noise = dense.noise_std_px if used else QUANT_STD
        sets.append(("_dense", d_vis.astype(np.float64), d_ir.astype(np.float64), noise))
    for suffix, vis_pts, irp, noise in sets:
        for key, reg in (("epe_tps", TPS_REG), ("epe_tps_fixed", TPS_REG_FIXED)):
            if key + suffix not in out:
                continue
            try:
                bmap, _ = tps_backward_map(*subsample_controls(vis_pts, irp,
                                                               reg_conf.tps_max_points),
                                           vi_mask.shape, reg=reg, noise_std=noise)
                out[key + suffix] = float(epe(bmap, inv_gt, vi_mask)["median"])
            except ValueError as exc:
                logger.info("TPS fit failed (%s); scored as unregistered", exc)
        hom, _ = cv2.findHomography(vis_pts, irp, 0)
        if hom is not None:
            out["epe_hom" + suffix] = float(
                epe(homography_backward_map(hom, vi_mask.shape), inv_gt, vi_mask)["median"])
        if suffix == "_dense":
            try:
                bmap, name, _, _ = fit_transform(vis_pts, irp, vi_mask.shape, reg_conf, whole,
                                                 noise, trusted if used else None)
                out["epe_registered"] = float(epe(bmap, inv_gt, vi_mask)["median"])
                out["registered_transform"] = name
            except ValueError as exc:
                logger.info("registration fit failed (%s); scored as unregistered", exc)
    return out


NO_EPE = {k: None for k in ("epe_tps", "epe_tps_fixed", "epe_hom", "epe_tps_fine",
                              "epe_tps_fixed_fine", "epe_hom_fine", "epe_tps_dense",
                              "epe_hom_dense", "epe_registered")} | {"epe_fallback": False,
                                                                    "num_dense": 0}

