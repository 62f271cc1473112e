"""Working images and the grid matching passes of :func:`~sadnet_sfm.registration.pipeline.
register_images`: resizing to the working size (+ CLAHE), the grid features, guided HDM and
the RANSAC gate (:func:`match_pass`), and the rescale pass when the object's scale differs
between the two working images (:func:`rescale_pass`)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.matching.guided import guided_hdm_match
from sadnet_sfm.registration.config import RegisterConfig
from sadnet_sfm.registration.ransac import ransac_inliers

logger = logging.getLogger("sadnet_sfm")

__all__ = ["MatchPass", "match_pass", "rescale_pass", "inlier_scale_ratio", "checked_sroi",
           "to_original", "resize_mask"]


def _grey01(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return img.astype(np.float32)


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    if (img.shape[1], img.shape[0]) == (w, h):
        return img
    interp = cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    if (mask.shape[1], mask.shape[0]) == (w, h):
        return mask
    return cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0


def _working_sizes(ir_shape, vis_shape, ir_mask, vis_mask, conf: RegisterConfig,
                   ir_factor: float = 1.0, vis_factor: float = 1.0):
    """Working sizes (w, h) of the infrared and visible images under ``conf.resize``, their
    scales multiplied by ``ir_factor`` / ``vis_factor`` (the rescale pass)."""
    def by_scale(shape, s):
        return max(8, round(shape[1] * s)), max(8, round(shape[0] * s))

    if conf.resize == "none":
        if ir_factor == 1.0 and vis_factor == 1.0:
            return (ir_shape[1], ir_shape[0]), (vis_shape[1], vis_shape[0])
        return by_scale(ir_shape, ir_factor), by_scale(vis_shape, vis_factor)
    s_vis = conf.working_height / vis_shape[0]
    if conf.resize == "height":
        s_ir = conf.working_height / ir_shape[0]
    else:  # roi: equal sROI areas
        a_ir, a_vis = float(ir_mask.sum()), float(vis_mask.sum())
        if a_ir <= 0 or a_vis <= 0:
            raise ValueError("resize='roi' needs non-empty sROIs on both images")
        s_ir = s_vis * np.sqrt(a_vis / a_ir)
    return by_scale(ir_shape, s_ir * ir_factor), by_scale(vis_shape, s_vis * vis_factor)



def inlier_scale_ratio(pts_ir: np.ndarray, pts_vis: np.ndarray, min_dist: float = 16.0,
                       max_pairs: int = 20000) -> float | None:
    """Scale of the infrared working image relative to the visible one, from matches.

    The median over match pairs (i, j) of |ir_i - ir_j| / |vis_i - vis_j|, for pairs at
    least ``min_dist`` px apart in the visible image (a robust similarity scale; rotation
    and shift free). 1 = the object has the same size in both working images.

    Args:
        pts_ir, pts_vis: float (K, 2) matched (inlier) points, working px.
        min_dist: ignore pairs closer than this (quantisation dominates).
        max_pairs: use at most this many pairs (fixed-seed subset).

    Returns:
        The ratio, or None with fewer than 3 matches / no usable pair.
    """
    a = np.asarray(pts_ir, np.float64).reshape(-1, 2)
    b = np.asarray(pts_vis, np.float64).reshape(-1, 2)
    if len(a) < 3 or a.shape != b.shape:
        return None
    i, j = np.triu_indices(len(a), 1)
    if i.size > max_pairs:
        sel = np.random.default_rng(0).choice(i.size, max_pairs, replace=False)
        i, j = i[sel], j[sel]
    da = np.linalg.norm(a[i] - a[j], axis=1)
    db = np.linalg.norm(b[i] - b[j], axis=1)
    ok = db >= min_dist
    if not ok.any():
        return None
    return float(np.median(da[ok] / db[ok]))


def _clahe(grey: np.ndarray) -> np.ndarray:
    """Contrast-limited adaptive histogram equalisation (8 x 8 tiles, clip 2) of a float
    [0, 1] grey image: lifts dark (night-time) regions before description."""
    u8 = np.clip(np.rint(grey * 255.0), 0, 255).astype(np.uint8)
    return cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(u8).astype(np.float32) / 255


def to_original(pts: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Working px -> original px, per axis (pixel centres at integers)."""
    s = np.asarray(scale, dtype=np.float64)
    return ((np.asarray(pts, np.float64) + 0.5) / s - 0.5).astype(np.float32)


@dataclass
class MatchPass:
    """One matching pass of :func:`register_images` at given working scales: the working
    images (float grey) and visible sROI, the grid matches in working pixels (infrared,
    visible: float32 (K, 2)), their RANSAC inliers bool (K,), the guided matcher's counts,
    timings, and the working scales (x, y) of each image (working px per original px)."""

    g_ir: np.ndarray
    g_vis: np.ndarray
    m_vis: np.ndarray
    w_ir: np.ndarray
    w_vis: np.ndarray
    inliers: np.ndarray
    stats: dict[str, int]
    timings: dict[str, float]
    scales: dict[str, tuple[float, float]]


def match_pass(ir: np.ndarray, vis: np.ndarray, ir_mask: np.ndarray, vis_mask: np.ndarray,
                desc: Any, conf: RegisterConfig, ir_factor: float = 1.0,
                vis_factor: float = 1.0) -> MatchPass:
    """Working images, grid features, guided HDM and the RANSAC gate with the working
    scales multiplied by ``ir_factor`` / ``vis_factor``."""
    from sadnet_sfm.matching.hdm import extract_features

    tm: dict[str, float] = {}
    t1 = time.perf_counter()
    size_ir, size_vis = _working_sizes(ir.shape, vis.shape, ir_mask, vis_mask, conf,
                                       ir_factor, vis_factor)
    g_ir = _resize(_grey01(ir), size_ir)
    g_vis = _resize(_grey01(vis), size_vis)
    if conf.clahe:
        g_ir, g_vis = _clahe(g_ir), _clahe(g_vis)
    m_ir = resize_mask(ir_mask, size_ir)
    m_vis = resize_mask(vis_mask, size_vis)
    tm["prepare"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    f_ir = extract_features(g_ir, m_ir, desc, stride=conf.stride, refine=conf.grid_refine)
    f_vis = extract_features(g_vis, m_vis, desc, stride=conf.stride, refine=conf.grid_refine)
    tm["features"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    stats: dict[str, int] = {}
    if len(f_ir) == 0 or len(f_vis) == 0:
        matches = np.zeros((0, 2), np.int64)
    else:
        matches, stats = guided_hdm_match(f_ir, f_vis, conf.guided)
    w_ir = f_ir.keypoints[matches[:, 0]].astype(np.float32)
    w_vis = f_vis.keypoints[matches[:, 1]].astype(np.float32)
    tm["matching"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    inl = ransac_inliers(w_vis, w_ir, conf.ransac_model, conf.ransac_threshold)
    tm["ransac"] = time.perf_counter() - t1
    return MatchPass(g_ir, g_vis, m_vis, w_ir, w_vis, inl, stats, tm,
                     {"ir": (size_ir[0] / ir.shape[1], size_ir[1] / ir.shape[0]),
                      "vis": (size_vis[0] / vis.shape[1], size_vis[1] / vis.shape[0])})


def rescale_pass(run: MatchPass, ir: np.ndarray, vis: np.ndarray, ir_mask: np.ndarray,
                  vis_mask: np.ndarray, desc: Any, conf: RegisterConfig
                  ) -> tuple[MatchPass, dict[str, Any] | None]:
    """(the pass to keep, what the rescale pass did or None): when the first pass's inliers
    say the object's scale differs between the working images (different fields of view /
    focal lengths), match again with the image showing it smaller enlarged by the ratio
    (at most 2x: a larger ratio from a wrong first pass must not blow up the sizes; the
    other image is never shrunk, its detail is kept)."""
    ratio = inlier_scale_ratio(run.w_ir[run.inliers], run.w_vis[run.inliers])
    if not (conf.rescale_tol > 0 and int(run.inliers.sum()) >= conf.rescale_min_inliers
            and ratio is not None and abs(np.log(ratio)) > np.log1p(conf.rescale_tol)):
        return run, None
    f = float(np.clip(ratio if ratio > 1 else 1.0 / ratio, 1.0, 2.0))
    ir_f, vis_f = (1.0, f) if ratio > 1 else (f, 1.0)
    second = match_pass(ir, vis, ir_mask, vis_mask, desc, conf, ir_f, vis_f)
    n1, n2 = int(run.inliers.sum()), int(second.inliers.sum())
    ratio2 = inlier_scale_ratio(second.w_ir[second.inliers], second.w_vis[second.inliers])
    kept = (n2 >= max(conf.min_inliers, n1 // 2) and ratio2 is not None
            and abs(np.log(ratio2)) < abs(np.log(ratio)))
    logger.info("working scale ratio infrared/visible %.3f (%d inliers): rematched with "
                "the working scales x (%.3f, %.3f) -> ratio %s, %d inliers; %s", ratio, n1,
                ir_f, vis_f, None if ratio2 is None else round(ratio2, 3), n2,
                "kept" if kept else "first pass kept")
    info = {"ratio": ratio, "ir_factor": ir_f, "vis_factor": vis_f, "ratio_after": ratio2,
            "inliers_before": n1, "inliers_after": n2, "kept": bool(kept)}
    for k, v in second.timings.items():
        run.timings[k] += v
    if kept:
        second.timings = run.timings
        return second, info
    return run, info


def checked_sroi(ir: np.ndarray, vis: np.ndarray, ir_mask: np.ndarray,
                  vis_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two sROIs as bool arrays; a size mismatch or an empty one raises ValueError."""
    ir_mask = np.asarray(ir_mask, bool)
    vis_mask = np.asarray(vis_mask, bool)
    if ir_mask.shape != ir.shape[:2] or vis_mask.shape != vis.shape[:2]:
        raise ValueError(f"sROI sizes {ir_mask.shape}, {vis_mask.shape} differ from the images "
                         f"{ir.shape[:2]}, {vis.shape[:2]}")
    if not ir_mask.any() or not vis_mask.any():
        raise ValueError(f"an sROI is empty (infrared: {int(ir_mask.sum())} px, visible: "
                         f"{int(vis_mask.sum())} px); check the masks / boxes, or use the "
                         "'full' source")
    return ir_mask, vis_mask

