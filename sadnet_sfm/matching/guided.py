"""Guided two-stage HOL-Deep matching and dense re-matching (paper Sec. III-B).

Shared by the registration pipeline (``sadnet-sfm register``) and the Table II protocol
(``sadnet-sfm eval-matching``); built on :func:`sadnet_sfm.matching.hdm.hdm_match`, whose
defaults and behaviour it does not change.

Guided matching (:func:`guided_hdm_match`):

1. one-stage HDM (eqs. 12-16; delta 0.001, omega 0.5, mutual nearest neighbours, no threshold,
   optional search-window prior);
2. a local-consistency check of those matches (:func:`local_consistency`: the displacement
   of each agrees within 8 px with the median displacement of its neighbours within 48 px,
   >= 2 neighbours);
3. a smooth displacement field interpolated from the survivors
   (:func:`interpolate_displacement`: Gaussian weights, sigma 24 px, up to 64 px away);
4. guided HDM: every point of image 0 is matched (mutual NN of eq. 13, delta 0.001) among
   the points of image 1 within one cell (8 px) of its predicted position.

Both ends of a match stay on the sROI grids (the paper's 1/8 resolution), so these are the
matches Table II counts. Their positions are quantised to the 8 px grid, which limits a
transform fitted on them (a correct match may be up to ~4 px off in each axis).

The sub-cell fine level that moves the inliers' infrared ends off the grid
(:func:`sadnet_sfm.matching.fine.refine_matches`) lives in :mod:`sadnet_sfm.matching.fine`.

Dense re-matching (:func:`dense_rematch`, used by ``registration/dense.py``): visible points
every 4 px inside the visible sROI are matched by the fine level's orientation correlation in a
+-6 px window around the infrared position predicted by a TPS of the (fine) grid inliers,
with a sub-pixel peak, a backward check (1.5 px) and a local-consistency check (1 px from
the median correction within 24 px). It uses neither HOL nor the sROI shapes, and its
matches are not quantised to the 8-px grid; the kept matches are the control points of the
final TPS.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sadnet_sfm.matching.fine import refine_points_orientation
from sadnet_sfm.matching.hdm import HDMConfig, hdm_match
from sadnet_sfm.types import ImageFeatures

__all__ = [
    "GuidedConfig",
    "local_consistency",
    "whole_image_sroi",
    "interpolate_displacement",
    "guided_hdm_match",
    "DenseConfig",
    "dense_rematch",
]


@dataclass(frozen=True)
class GuidedConfig:
    """Two-stage (guided) HDM options; see the module docstring.

    Attributes:
        stage1: HDM options of stage 1 (delta of eq. 13, window prior, ...).
        delta2: delta of eq. 13 in the guided stage (HOL matters less once positions are known).
        radius_px: guided search radius around the predicted position (one cell).
        consistency_radius_px, consistency_tol_px, consistency_min_neighbours: the local
            consistency check of stage-1 matches (:func:`local_consistency`).
        sigma_px: Gaussian width of the displacement interpolation.
        max_dist_px: points farther than this from every consistent match get no prediction.
        enabled: False = stage 1 only (the paper's one-shot HDM).
        full_roi_fraction: when both sROIs cover at least this fraction of their cell grids
            (the whole image or most of it), both stages run without the HOL term unless
            ``full_roi_hol``: a point's HOL histogram in a rectangle that fills the image
            encodes only its position, so the term favours the identity displacement
            (BENCHMARKS.md, IR/visible). A value > 1 = never.
        full_roi_hol: keep the HOL term on whole-image sROIs.
    """

    stage1: HDMConfig = HDMConfig(delta=0.001, theta=None, mutual=True)
    delta2: float = 0.001
    radius_px: float = 8.0
    consistency_radius_px: float = 48.0
    consistency_tol_px: float = 8.0
    consistency_min_neighbours: int = 2
    sigma_px: float = 24.0
    max_dist_px: float = 64.0
    enabled: bool = True
    full_roi_fraction: float = 0.5
    full_roi_hol: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.stage1, dict):  # from JSON / from_dict
            from sadnet_sfm.config import from_dict

            object.__setattr__(self, "stage1", from_dict(HDMConfig, self.stage1))
        for name in ("radius_px", "consistency_radius_px", "consistency_tol_px", "sigma_px",
                     "max_dist_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GuidedConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.delta2 < 0:
            raise ValueError(f"GuidedConfig.delta2 must be >= 0, got {self.delta2}")
        if not self.full_roi_fraction > 0:
            raise ValueError(f"GuidedConfig.full_roi_fraction must be > 0, got "
                             f"{self.full_roi_fraction}")


def whole_image_sroi(f0: ImageFeatures, f1: ImageFeatures, fraction: float) -> bool:
    """True when both sROIs cover at least ``fraction`` of their cell grids."""
    def cover(f: ImageFeatures) -> float:
        m = np.asarray(f.cell_mask, bool)
        return float(m.mean()) if m.size else 0.0

    return cover(f0) >= fraction and cover(f1) >= fraction


def local_consistency(
    pts0: np.ndarray, pts1: np.ndarray, radius: float = 48.0, tol: float = 8.0,
    min_neighbours: int = 2,
) -> np.ndarray:
    """bool (K,): match k's displacement pts1 - pts0 lies within ``tol`` px of the median
    displacement of the other matches whose pts0 is within ``radius`` px of pts0[k]
    (at least ``min_neighbours`` of them; isolated matches fail).

    Args:
        pts0, pts1: float (K, 2) matched points (x, y).
    """
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    disp = np.asarray(pts1, np.float64).reshape(-1, 2) - pts0
    keep = np.zeros(len(pts0), dtype=bool)
    if len(pts0) == 0:
        return keep
    near = np.linalg.norm(pts0[:, None] - pts0[None], axis=2) <= radius
    np.fill_diagonal(near, False)
    for k in range(len(pts0)):
        if near[k].sum() < min_neighbours:
            continue
        med = np.median(disp[near[k]], axis=0)
        keep[k] = np.linalg.norm(disp[k] - med) < tol
    return keep


def interpolate_displacement(
    anchors: np.ndarray, disp: np.ndarray, query: np.ndarray, sigma: float, max_dist: float
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-weighted mean displacement at ``query`` from the anchors' displacements.

    Args:
        anchors: float (K, 2) anchor points; disp: float (K, 2) their displacements;
        query: float (M, 2) points; sigma: Gaussian width (px); max_dist: anchors farther
            than this do not count.

    Returns:
        (displacements float64 (M, 2), valid bool (M,): some anchor within ``max_dist``).
    """
    anchors = np.asarray(anchors, np.float64).reshape(-1, 2)
    disp = np.asarray(disp, np.float64).reshape(-1, 2)
    query = np.asarray(query, np.float64).reshape(-1, 2)
    d = np.linalg.norm(query[:, None] - anchors[None], axis=2)
    w = np.exp(-(d**2) / (2.0 * sigma**2)) * (d <= max_dist)
    ws = w.sum(axis=1)
    ok = ws > 1e-8
    out = (w @ disp) / np.maximum(ws, 1e-12)[:, None]
    return out, ok


def guided_hdm_match(
    f0: ImageFeatures, f1: ImageFeatures, conf: GuidedConfig = GuidedConfig()
) -> tuple[np.ndarray, dict[str, int]]:
    """Two-stage HDM: one-shot HDM, consistency check, then guided HDM around the prediction.

    Args:
        f0: sROI features of image 0 (infrared): keypoints, cells, cell_mask, descriptors, hol.
        f1: sROI features of image 1 (visible), same descriptor.
        conf: options (``conf.enabled=False``: stage 1 only).

    Returns:
        matches int64 (K, 2) into f0 / f1 (both ends on the sROI grids) and counts
        ``{"stage1", "consistent", "guided", "hol"}`` (guided = -1 when stage 2 did not
        run; hol = 0 when the whole-image rule dropped the HOL term, see
        :class:`GuidedConfig`).
    """
    stage1 = conf.stage1
    hol = stage1.use_hol
    if hol and not conf.full_roi_hol and whole_image_sroi(f0, f1, conf.full_roi_fraction):
        stage1 = replace(stage1, use_hol=False)
        hol = False
    m1, _ = hdm_match(f0, f1, stage1)
    stats = {"stage1": int(len(m1)), "consistent": 0, "guided": -1, "hol": int(hol)}
    if not conf.enabled or len(m1) < 3:
        return m1, stats
    x0, x1 = f0.keypoints[m1[:, 0]], f1.keypoints[m1[:, 1]]
    keep = local_consistency(x0, x1, conf.consistency_radius_px, conf.consistency_tol_px,
                             conf.consistency_min_neighbours)
    stats["consistent"] = int(keep.sum())
    if keep.sum() < 3:
        return m1[keep], stats
    disp, ok = interpolate_displacement(x0[keep], x1[keep] - x0[keep], f0.keypoints,
                                        conf.sigma_px, conf.max_dist_px)
    pred = f0.keypoints.astype(np.float64) + disp
    pred[~ok] = -1e7  # no candidate within the radius -> unmatched
    moved = replace(f0, keypoints=pred.astype(np.float32))
    conf2 = replace(stage1, delta=conf.delta2, window_px=conf.radius_px)
    m2, _ = hdm_match(moved, f1, conf2)
    stats["guided"] = int(len(m2))
    return m2, stats


@dataclass(frozen=True)
class DenseConfig:
    """Dense re-matching around a predicted transform (:func:`dense_rematch`).

    The classical coarse-to-fine step after the grid matches: visible points on a finer
    grid are matched in a small window around the infrared position that the current
    transform predicts, by the HOL-free orientation correlation of the fine level, with a
    sub-pixel peak, a backward (infrared -> visible) check and a local-consistency check.

    Attributes:
        stride: visible sample spacing (px, working resolution); 0 = off.
        radius: search radius (px) around the prediction (1 px steps).
        half_patch: correlation patch half side (px).
        smoothing, norm_sigma: orientation field options
            (:func:`sadnet_sfm.matching.fine.orientation_field`).
        min_score: minimum normalised correlation at the peak.
        backward_tol_px: the backward search from the infrared match must land within this
            distance of the visible point (0 = no backward check).
        consistency_radius_px, consistency_tol_px: a correction (match - prediction) must lie
            within ``tol`` of the median correction of the kept points within ``radius``.
        iterations: re-match / refit rounds.
        noise_std_px: per-axis noise of a dense match end (working px), for the UBRE choice
            of the TPS regularisation of the refit. Larger than the measured spread of the
            dense matches (1-2.5 px): their errors are correlated between neighbours, and a
            smoother TPS did better.

    Defaults chosen on the synthetic-warp TNO / LLVIP development set
    (``datasets/ir_vis_dev.py``, every other pair, 35 pairs; msrs_flow kept for testing):
    median EPE of the TPS on the dense control points 2.72 px against 3.65 px on the
    fine-level grid inliers (homography: 3.37 / 3.53). Tried there: half_patch 8 / 12 / 16 /
    20 (3.27 / 3.28 / 3.16 / 2.97 at tol 2 or noise 2), radius 9 (3.32), stride 3 (3.14),
    2 iterations (2.86 vs 2.94), consistency tol 1 vs 2 px (3.06 vs 3.16), noise_std_px
    0.5 / 1 / 2 / 3 / 4 / 6 (3.11 / 3.06 / 2.94 / 2.75 / 2.72 / 2.67), min_score 0.15
    (no change), starting from the grid ends instead of the fine level (3.15).
    """

    stride: int = 4
    radius: int = 6
    half_patch: int = 16
    smoothing: float = 1.0
    norm_sigma: float = 4.0
    min_score: float = 0.0
    backward_tol_px: float = 1.5
    consistency_radius_px: float = 24.0
    consistency_tol_px: float = 1.0
    iterations: int = 1
    noise_std_px: float = 4.0

    def __post_init__(self) -> None:
        if self.stride < 0 or self.radius < 1 or self.half_patch < 2:
            raise ValueError(f"DenseConfig: stride must be >= 0, radius >= 1, half_patch >= 2; "
                             f"got {self.stride}, {self.radius}, {self.half_patch}")
        if self.iterations < 1 or not self.noise_std_px > 0:
            raise ValueError(f"DenseConfig: iterations must be >= 1 and noise_std_px > 0, got "
                             f"{self.iterations}, {self.noise_std_px}")


def _median_consistency(pts: np.ndarray, corr: np.ndarray, radius: float, tol: float,
                        ok: np.ndarray) -> np.ndarray:
    """bool (K,): corr[k] within ``tol`` of the median correction of the ``ok`` points within
    ``radius`` of pts[k] (including itself); points with fewer than 3 such neighbours fail."""
    from scipy.spatial import cKDTree

    keep = np.zeros(len(pts), bool)
    idx_ok = np.flatnonzero(ok)
    if idx_ok.size < 3:
        return keep
    tree = cKDTree(pts[idx_ok])
    for k in idx_ok:
        nb = idx_ok[tree.query_ball_point(pts[k], radius)]
        if nb.size < 3:
            continue
        keep[k] = np.linalg.norm(corr[k] - np.median(corr[nb], axis=0)) <= tol
    return keep


def dense_rematch(
    image0: np.ndarray, image1: np.ndarray, mask1: np.ndarray, predict, conf: DenseConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense matches of image 1 (visible) points in image 0 (infrared) near a prediction.

    Args:
        image0: float32 (H0, W0) grey infrared image; image1: float32 (H1, W1) visible.
        mask1: bool (H1, W1) visible sROI; samples on a ``conf.stride`` grid inside it.
        predict: callable float (M, 2) visible points -> (M, 2) predicted infrared points
            (e.g. the TPS of the grid matches).
        conf: options.

    Returns:
        (pts0 float32 (K, 2) infrared, pts1 float32 (K, 2) visible, score float32 (K,)) of
        the kept matches (K may be 0).
    """
    empty = (np.zeros((0, 2), np.float32),) * 2 + (np.zeros(0, np.float32),)
    if conf.stride <= 0:
        return empty
    h1, w1 = mask1.shape
    off = conf.stride // 2
    ys, xs = np.mgrid[off:h1:conf.stride, off:w1:conf.stride]
    inside = mask1[ys, xs]
    pts1 = np.stack([xs[inside], ys[inside]], 1).astype(np.float64)
    if len(pts1) < 3:
        return empty
    pred = np.asarray(predict(pts1), np.float64)
    h0, w0 = image0.shape[:2]
    ok = (pred[:, 0] >= 0) & (pred[:, 0] <= w0 - 1) & (pred[:, 1] >= 0) & (pred[:, 1] <= h0 - 1)
    pts1, pred = pts1[ok], pred[ok]
    if len(pts1) < 3:
        return empty
    opts = dict(radius=conf.radius, half_patch=conf.half_patch, smoothing=conf.smoothing,
                norm_sigma=conf.norm_sigma)
    pts0, score = refine_points_orientation(image0, image1, pred, pts1, **opts)
    pts0 = pts0.astype(np.float64)
    corr = pts0 - pred
    good = (score >= conf.min_score) & (np.abs(corr).max(1) < conf.radius - 0.5)
    if conf.backward_tol_px > 0 and good.any():
        back, _ = refine_points_orientation(image1, image0, pts1[good], pts0[good], **opts)
        bad = np.linalg.norm(back - pts1[good], axis=1) > conf.backward_tol_px
        good[np.flatnonzero(good)[bad]] = False
    good &= _median_consistency(pts1, corr, conf.consistency_radius_px,
                                conf.consistency_tol_px, good)
    return (pts0[good].astype(np.float32), pts1[good].astype(np.float32),
            score[good].astype(np.float32))
