"""Semantic-region IR -> visible registration and fusion (paper Sec. III-B/C, Fig. 2).

Stages: sROI of each image -> resize to a working size (+ CLAHE) -> sROI grid features
(``folded_orient_ms``) -> guided two-stage HOL-Deep matching
(:func:`sadnet_sfm.matching.guided.guided_hdm_match`, the same code and defaults as the
Table II protocol of ``eval_matching.py``) -> RANSAC gate on the grid matches -> fine level:
the infrared end of each inlier refined at 1 px steps with a sub-pixel fit
(:func:`sadnet_sfm.matching.fine.refine_matches`) -> dense coarse-to-fine stage: visible
points every 4 px re-matched by orientation correlation around the prediction of a TPS on
those inliers (:mod:`sadnet_sfm.registration.dense`) -> TPS (eq. 24, regularisation by
generalised cross-validation; or a homography for the ablation) fitted in ORIGINAL pixel
coordinates from visible to infrared -> backward warp of the infrared image into the
visible frame -> fusion -> metrics. ``num_matches`` / ``num_inliers`` count the grid
matches (what Table II counts); the fine level and the dense stage only change the
transform's control points (``num_dense_matches`` in the report).

Input handling (different sizes, fields of view, grey or colour):
- both images are read as RGB (grey files are replicated), matched on grey;
- ``resize="height"`` (default): each image is resized (area interpolation, aspect kept)
  to ``working_height`` px high; ``resize="roi"``: the visible image goes to
  ``working_height`` and the infrared is scaled so that its sROI has the same area as the
  visible sROI (compensates a different field of view / focal length when the object is
  the same); ``resize="none"``: original sizes;
- rescale pass (``rescale_tol``): when the first pass's RANSAC inliers show the object at
  a different scale in the two working images (:func:`inlier_scale_ratio`), the image
  showing it smaller is enlarged by the ratio and the pair matched again (fields of view
  differ);
- matching happens in working coordinates; matches are converted back to each image's
  original pixels (per-axis scale, pixel centres at integers) and the transform is fitted
  there, so the output (``warped_ir.png``) has the visible image's original size.

Outputs in ``out_dir``: ``warped_ir.png`` (infrared in visible coordinates), ``fused.png``
(RGB if the visible image is colour), ``matches.png`` (side by side, working resolution,
inliers green, outliers red as in the paper's Fig. 9), ``report.json`` and ``config.json``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.config import to_dict, write_config
from sadnet_sfm.fusion.classical import fuse
from sadnet_sfm.fusion.metrics import fusion_metrics
from sadnet_sfm.matching.fine import FineConfig, refine_matches
from sadnet_sfm.matching.guided import DenseConfig, GuidedConfig, guided_hdm_match
from sadnet_sfm.registration.dense import RemeasureConfig, dense_control_points
from sadnet_sfm.registration.ransac import ransac_inliers
from sadnet_sfm.registration.select import fit_control_transform, sroi_coverage
from sadnet_sfm.registration.warp import valid_region, warp_image

logger = logging.getLogger("sadnet_sfm")

__all__ = ["RegisterConfig", "SroiSpec", "RegistrationResult", "register_images", "register",
           "resolve_sroi", "cli_sroi_specs", "draw_matches", "inlier_scale_ratio",
           "is_whole_image"]

TRANSFORMS = ("tps", "homography", "auto")
RESIZE_POLICIES = ("height", "roi", "none")


@dataclass(frozen=True)
class SroiSpec:
    """Where an image's sROI comes from: a source of ``sadnet_sfm.sroi.sources`` by name
    (``"mask"``, ``"boxes"``, ``"full"``, ``"hot"``) and its options (e.g. ``{"path": ...,
    "tighten": "hot"}``)."""

    source: str = "full"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RegisterConfig:
    """Options of :func:`register`.

    Attributes:
        transform: ``"tps"`` (paper), ``"homography"`` (ablation (ii)) or ``"auto"`` (chosen
            per pair, ``registration.select.fit_control_transform``), for sROIs that are not
            the whole image.
        whole_image_transform: the transform when both sROIs cover at least
            ``guided.full_roi_fraction`` of their images (the whole-image configuration, in
            which the guided matcher also drops HOL): default ``"auto"``: the dense controls
            gated by a ``auto_gate_px`` homography, then TPS or homography by blocked
            cross-validation (a TPS on the whole image bends where it has no control
            points and follows clusters of wrong dense matches).
        whole_image_dense_max_dist_px: whole-image configuration: dense samples only
            within this distance (working px) of a grid inlier (``registration.dense``); 0 =
            everywhere.
        auto_gate_px: homography gate of ``"auto"`` (original px; 0 = off).
        auto_reject_k: ``"auto"``, after the gate: controls farther than this many robust
            standard deviations from the TPS of the kept ones are dropped, three rounds
            (``registration.select.reject_by_tps``); 0 = off (the default: no consistent
            gain on the dev set, BENCHMARKS.md).
        whole_image_grow_rounds: whole-image configuration: seed-and-grow rounds of the
            dense stage (``registration.dense.dense_control_points``): each round samples
            within ``whole_image_dense_max_dist_px`` of the previous round's dense matches,
            predicted by their TPS; 0 = samples near the grid inliers only.
        whole_image_refine_radius, whole_image_refine_half_patch: whole-image
            configuration: > 0: each dense match is re-measured after the infrared
            orientation field is warped by the TPS of the dense matches, within +- radius px
            with a window of this half side (0 = ``dense.half_patch``)
            (``registration.dense.refine_controls_warped``); 0 = off (the default: no
            consistent gain on the dev set, notes in BENCHMARKS.md).
        whole_image_remeasure: whole-image configuration: ``half_patch`` > 0: every dense
            control is re-measured after the warp by a TPS with a larger correlation window
            over a small search radius, ambiguous peaks dropped
            (``registration.dense.RemeasureConfig``); default off (BENCHMARKS.md).
        whole_image_fade_px, whole_image_fade_model: whole-image configuration, > 0: a TPS
            chosen by ``"auto"`` becomes a ``fade_model`` global model (``"homography"`` or
            ``"affine"``) plus the TPS of the residuals faded to zero with the distance to
            the nearest control (Gaussian of this length, original px;
            ``registration.warp.FadedTPS``); 0 = off (the default, BENCHMARKS.md).
        whole_image_fade_select: with ``whole_image_fade_px`` > 0: the faded TPS is a third
            candidate of ``"auto"``'s blocked cross-validation instead of replacing the TPS.
        tps_reg: TPS regularisation lambda (K + lambda I, eq. 24) in normalised units
            (scale-invariant, see ``registration.tps``); 0 interpolates every inlier;
            ``"ubre"`` (default) chooses it per pair by the unbiased risk estimate with the
            known quantisation noise of grid positions, stride / sqrt(12) working px per
            axis (``registration.tps``; chosen over GCV and fixed values on synthetic warps
            of TNO / LLVIP pairs, not on msrs_flow); ``"gcv"``: generalised cross-validation.
        tps_step: TPS dense evaluation step (px), bilinear in between.
        tps_max_points: at most this many inliers are TPS control points (a fixed-seed
            random subset; the TPS solve is O(N^3) and its evaluation O(N) per pixel).
        tps_fallback: when the TPS cannot be fitted (too few / collinear inliers) use a
            homography instead of failing.
        ransac_model: outlier gate model (``registration.ransac.MODELS``).
        ransac_threshold: gate threshold in working-resolution px (loose: the object's
            non-rigid residual must pass).
        homography_threshold: MAGSAC threshold (original px) of the homography transform.
        working_height: working image height in px (``resize`` policy).
        resize: ``"height"``, ``"roi"`` or ``"none"`` (module docstring).
        descriptor: dense descriptor name (``sadnet_sfm.features.get_descriptor``).
        patch_size: descriptor window side (working px) for descriptors that take one
            (``dense_sift_folded``); None = the descriptor's default.
        descriptor_weights: checkpoint for a learned descriptor (``"learned_xmodal"``,
            ``pipelines/train_xdesc.py``).
        stride: sROI grid stride (the paper's 1/8).
        grid_refine: keypoint placement in a cell (``"center"`` or ``"dog"``); ``"center"``
            is modality-agnostic.
        guided: the two-stage HDM matcher (``matching.guided.GuidedConfig``: stage-1 HDM
            options of eqs. 13-16, consistency check, guided stage; ``enabled=False`` =
            the paper's one-shot HDM).
        fine: the sub-cell fine level of the inlier matches (``matching.fine.FineConfig``;
            ``radius=0`` = off, control points stay on the 8 px grid).
        dense: the dense coarse-to-fine stage (``matching.guided.DenseConfig``,
            ``registration.dense``): visible points every ``stride`` px re-matched by
            orientation correlation around the prediction of a TPS fitted on the (fine)
            grid inliers; the kept dense matches are the TPS control points. ``stride=0`` =
            off (the grid inliers are the control points).
        clahe: equalise both working images (CLAHE, 8 x 8 tiles, clip 2) before
            description (default on: it lifts dark night-time visible images; on
            msrs_flow it turned 3 catastrophic night pairs (EPE 75-177 px) into 11-34 px).
        fusion: fusion method (``sadnet_sfm.fusion.list_fusers()``: ``"laplacian"``, the
            weight-free default, ``"average"``, or ``"ifm"``, the paper's learned module,
            which needs ``fusion_weights``).
        fusion_weights: checkpoint of ``pipelines/train_ifm.py`` for ``fusion="ifm"``.
        metrics_region: ``"bbox"`` or ``"pixels"`` (``fusion.metrics``).
        min_inliers: fewer inlier matches -> ValueError (registration failed). A RANSAC
            homography finds 4-7 "inliers" among a handful of random matches: msrs_flow's
            00016N (8 matches, none correct, 7 inliers) was warped 90 px off (no
            registration: 14 px) when 4 were enough; every pair that registers there has
            30-369.
        ir_box_tighten, vis_box_tighten: how YOLO boxes given to :func:`register` become
            sROIs (``sroi.sources``: ``"none"``, ``"hot"`` / ``"cold"`` for infrared,
            ``"grabcut"`` for visible).
        rescale_tol: rescale pass: when the RANSAC inliers say the object is larger or
            smaller in the infrared working image than in the visible one by more than this
            fraction (:func:`inlier_scale_ratio`; the two cameras have different fields of
            view, so ``resize="height"`` leaves a scale difference), the image showing the
            object smaller is enlarged by the ratio (at most 2x) and matched again; the second
            pass is kept when it has >= max(``min_inliers``, half the first pass's) inliers
            and a ratio closer to 1. The grid descriptor and the dense orientation
            correlation are not scale invariant: on the unregistered pair 006393 (car boxes,
            ratio 1.2) the dense control points went from 131 to 535. 0 = off.
        rescale_min_inliers: the first pass needs this many inliers to trust its ratio.
    """

    transform: str = "tps"
    whole_image_transform: str = "auto"
    whole_image_dense_max_dist_px: float = 40.0
    auto_gate_px: float = 5.0
    auto_reject_k: float = 0.0
    whole_image_grow_rounds: int = 0
    whole_image_refine_radius: int = 0
    whole_image_refine_half_patch: int = 0
    whole_image_remeasure: RemeasureConfig = RemeasureConfig()
    whole_image_fade_px: float = 0.0
    whole_image_fade_model: str = "homography"
    whole_image_fade_select: bool = False
    tps_reg: float | str = "ubre"
    tps_step: int = 4
    tps_max_points: int = 1000
    tps_fallback: bool = True
    ransac_model: str = "homography"
    ransac_threshold: float = 10.0
    homography_threshold: float = 3.0
    working_height: int = 480
    resize: str = "height"
    descriptor: str = "folded_orient_ms"
    patch_size: float | None = None
    descriptor_weights: str | None = None
    stride: int = 8
    grid_refine: str = "center"
    guided: GuidedConfig = GuidedConfig()
    fine: FineConfig = FineConfig()
    dense: DenseConfig = DenseConfig()
    clahe: bool = True
    fusion: str = "laplacian"
    fusion_weights: str | None = None
    metrics_region: str = "bbox"
    min_inliers: int = 10
    ir_box_tighten: str = "none"
    vis_box_tighten: str = "none"
    rescale_tol: float = 0.1
    rescale_min_inliers: int = 20

    def __post_init__(self) -> None:
        for name in ("transform", "whole_image_transform"):
            if getattr(self, name) not in TRANSFORMS:
                raise ValueError(f"{name} must be one of {TRANSFORMS}, got "
                                 f"{getattr(self, name)!r}")
        if min(self.whole_image_dense_max_dist_px, self.auto_gate_px, self.auto_reject_k) < 0:
            raise ValueError(f"whole_image_dense_max_dist_px, auto_gate_px and auto_reject_k "
                             f"must be >= 0, got {self.whole_image_dense_max_dist_px}, "
                             f"{self.auto_gate_px}, {self.auto_reject_k}")
        if min(self.whole_image_grow_rounds, self.whole_image_refine_radius,
               self.whole_image_refine_half_patch) < 0:
            raise ValueError(f"whole_image_grow_rounds, whole_image_refine_radius and "
                             f"whole_image_refine_half_patch must be >= 0 (0 = off / "
                             f"dense.half_patch), got {self.whole_image_grow_rounds}, "
                             f"{self.whole_image_refine_radius}, "
                             f"{self.whole_image_refine_half_patch}")
        if not self.whole_image_fade_px >= 0:
            raise ValueError(f"whole_image_fade_px must be >= 0 (0 = off), got "
                             f"{self.whole_image_fade_px}")
        from sadnet_sfm.registration.warp import FADE_MODELS

        if self.whole_image_fade_model not in FADE_MODELS:
            raise ValueError(f"whole_image_fade_model must be one of {FADE_MODELS}, got "
                             f"{self.whole_image_fade_model!r}")
        if self.resize not in RESIZE_POLICIES:
            raise ValueError(f"resize must be one of {RESIZE_POLICIES}, got {self.resize!r}")
        if self.working_height < 16:
            raise ValueError(f"working_height must be >= 16 px, got {self.working_height}")
        if isinstance(self.tps_reg, str):
            if self.tps_reg not in ("gcv", "ubre"):
                raise ValueError(f"tps_reg must be a number >= 0, 'gcv' or 'ubre', got "
                                 f"{self.tps_reg!r}")
        elif not self.tps_reg >= 0:
            raise ValueError(f"tps_reg must be >= 0, 'gcv' or 'ubre', got {self.tps_reg}")
        if not self.rescale_tol >= 0:
            raise ValueError(f"rescale_tol must be >= 0 (0 = off), got {self.rescale_tol}")
        if self.rescale_min_inliers < 3:
            raise ValueError(f"rescale_min_inliers must be >= 3, got {self.rescale_min_inliers}")
        if self.tps_max_points < 3:
            raise ValueError(f"tps_max_points must be >= 3, got {self.tps_max_points}")
        from sadnet_sfm.sroi.sources import TIGHTEN_MODES

        for name in ("ir_box_tighten", "vis_box_tighten"):
            if getattr(self, name) not in TIGHTEN_MODES:
                raise ValueError(f"{name} must be one of {TIGHTEN_MODES}, got "
                                 f"{getattr(self, name)!r}")
        from sadnet_sfm.config import from_dict

        if isinstance(self.guided, dict):  # from JSON / from_dict
            object.__setattr__(self, "guided", from_dict(GuidedConfig, self.guided))
        if isinstance(self.fine, dict):
            object.__setattr__(self, "fine", from_dict(FineConfig, self.fine))
        if isinstance(self.dense, dict):
            object.__setattr__(self, "dense", from_dict(DenseConfig, self.dense))
        if isinstance(self.whole_image_remeasure, dict):
            object.__setattr__(self, "whole_image_remeasure",
                               from_dict(RemeasureConfig, self.whole_image_remeasure))


@dataclass
class RegistrationResult:
    """In-memory result of :func:`register_images` (all coordinates original pixels).

    Attributes:
        backward_map: float32 (H_vis, W_vis, 2): visible pixel -> infrared pixel.
        warped_ir: infrared warped into the visible frame (ir's dtype/channels).
        valid: bool (H_vis, W_vis): where the warped infrared is defined.
        pts_ir, pts_vis: float32 (K, 2) matched points (original px), inliers: bool (K,).
        transform: the transform actually used (``"tps"``, ``"homography"``, or
            ``"homography (tps fallback)"``).
        scales: working/original scales ``{"ir": (sx, sy), "vis": (sx, sy)}``.
        work_pts_ir, work_pts_vis: the matches in working px (for drawing; inliers after
            the fine level).
        timings_s: seconds per stage (both passes when the rescale pass ran).
        grid_pts_ir: float32 (K, 2) the infrared ends before the fine level (original px,
            on the sROI grid): with ``pts_vis`` the matches Table II counts.
        match_stats: counts of the guided matcher (``stage1``, ``consistent``, ``guided``).
        tps_reg: the TPS regularisation used (GCV's choice), None without a TPS.
        control_ir, control_vis: float32 (N, 2) the control points of the transform
            (original px): the dense matches when the dense stage ran, else the inliers.
        num_dense: number of dense matches used (0 = the dense stage was off or fell back).
        rescale: None when the rescale pass did not run, else ``ratio`` (infrared/visible
            working scale of the first pass), ``ir_factor`` / ``vis_factor`` (applied to
            the working scales), ``ratio_after``, ``inliers_before``, ``inliers_after``, ``kept``.
    """

    backward_map: np.ndarray
    warped_ir: np.ndarray
    valid: np.ndarray
    pts_ir: np.ndarray
    pts_vis: np.ndarray
    inliers: np.ndarray
    transform: str
    scales: dict[str, tuple[float, float]]
    work_pts_ir: np.ndarray
    work_pts_vis: np.ndarray
    work_ir: np.ndarray
    work_vis: np.ndarray
    timings_s: dict[str, float]
    grid_pts_ir: np.ndarray | None = None
    match_stats: dict[str, int] = field(default_factory=dict)
    tps_reg: float | None = None
    control_ir: np.ndarray | None = None
    control_vis: np.ndarray | None = None
    num_dense: int = 0
    rescale: dict[str, Any] | None = None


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


def _resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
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


def is_whole_image(ir_mask: np.ndarray, vis_mask: np.ndarray, conf: RegisterConfig) -> bool:
    """True when both sROIs (bool (H, W)) cover at least ``conf.guided.full_roi_fraction``
    of their images: the whole-image configuration (:class:`RegisterConfig`)."""
    frac = conf.guided.full_roi_fraction
    return sroi_coverage(ir_mask) >= frac and sroi_coverage(vis_mask) >= frac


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


def _to_original(pts: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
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


def _match_pass(ir: np.ndarray, vis: np.ndarray, ir_mask: np.ndarray, vis_mask: np.ndarray,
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
    m_ir = _resize_mask(ir_mask, size_ir)
    m_vis = _resize_mask(vis_mask, size_vis)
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


def _rescale_pass(run: MatchPass, ir: np.ndarray, vis: np.ndarray, ir_mask: np.ndarray,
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
    second = _match_pass(ir, vis, ir_mask, vis_mask, desc, conf, ir_f, vis_f)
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


def _checked_sroi(ir: np.ndarray, vis: np.ndarray, ir_mask: np.ndarray,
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


def _control_points(run: MatchPass, p_ir: np.ndarray, p_vis: np.ndarray, whole: bool,
                    conf: RegisterConfig) -> tuple[np.ndarray, np.ndarray, int, float]:
    """(visible controls, infrared controls in original px, the number of dense controls
    (0: the grid inliers are the controls), their noise std in original infrared px)."""
    inl, scales = run.inliers, run.scales
    s_ir = float(np.sqrt(np.prod(scales["ir"])))
    noise = conf.stride / np.sqrt(12.0) / s_ir  # quantisation noise of a grid end
    c_vis, c_ir, dense_used = dense_control_points(
        run.g_ir, run.g_vis, run.m_vis, run.w_vis[inl], run.w_ir[inl], conf.dense,
        conf.stride / np.sqrt(12.0), conf.tps_max_points,
        conf.whole_image_dense_max_dist_px if whole else 0.0,
        grow_rounds=conf.whole_image_grow_rounds if whole else 0,
        refine_radius=conf.whole_image_refine_radius if whole else 0,
        refine_half_patch=conf.whole_image_refine_half_patch,
        remeasure=conf.whole_image_remeasure if whole else None)
    if not dense_used:
        return p_vis[inl], p_ir[inl], 0, noise
    return (_to_original(c_vis, scales["vis"]), _to_original(c_ir, scales["ir"]), len(c_vis),
            conf.dense.noise_std_px / s_ir)


def register_images(
    ir: np.ndarray,
    vis: np.ndarray,
    ir_mask: np.ndarray,
    vis_mask: np.ndarray,
    conf: RegisterConfig = RegisterConfig(),
) -> RegistrationResult:
    """Register ``ir`` onto ``vis`` inside their sROIs (in memory; see :func:`register`).

    Args:
        ir: infrared image, uint8/float (H_ir, W_ir) or (H_ir, W_ir, 3) RGB.
        vis: visible image, uint8/float (H_vis, W_vis) or (H_vis, W_vis, 3) RGB.
        ir_mask: bool (H_ir, W_ir) infrared sROI; vis_mask: bool (H_vis, W_vis).
        conf: options.

    Returns:
        :class:`RegistrationResult`.

    Raises:
        ValueError: empty sROI, or fewer than ``conf.min_inliers`` inlier matches (the
            registration failed; the message says what to try).
    """
    import sadnet_sfm.features.crossmodal  # noqa: F401  (registers "dense_sift_folded")
    import sadnet_sfm.features.orient_ms  # noqa: F401  (registers "folded_orient_ms")
    from sadnet_sfm.features.base import get_descriptor

    t: dict[str, float] = {}
    t0 = time.perf_counter()
    ir_mask, vis_mask = _checked_sroi(ir, vis, ir_mask, vis_mask)
    opts = {} if conf.patch_size is None else {"patch_size": conf.patch_size}
    if conf.descriptor_weights is not None:
        opts["weights"] = conf.descriptor_weights
    desc = get_descriptor(conf.descriptor, **opts)
    t["prepare"] = time.perf_counter() - t0

    run, rescale = _rescale_pass(_match_pass(ir, vis, ir_mask, vis_mask, desc, conf), ir, vis,
                                 ir_mask, vis_mask, desc, conf)
    for k, v in run.timings.items():
        t[k] = t.get(k, 0.0) + v
    w_ir, w_vis, inl, scales = run.w_ir, run.w_vis, run.inliers, run.scales
    grid_ir = w_ir.copy()

    t0 = time.perf_counter()
    if conf.fine.radius > 0 and inl.any():
        w_ir[inl] = refine_matches(run.g_ir, run.g_vis, w_ir[inl], w_vis[inl], conf.fine, desc)
    t["fine"] = time.perf_counter() - t0
    n_in = int(inl.sum())
    if n_in < conf.min_inliers:
        raise ValueError(
            f"registration failed: {len(w_ir)} matches, {n_in} inliers < min_inliers="
            f"{conf.min_inliers}; check that both sROIs show the same object, try a larger "
            "sROI, or resize='roi' for different fields of view")
    p_ir = _to_original(w_ir, scales["ir"])
    p_vis = _to_original(w_vis, scales["vis"])

    whole = is_whole_image(ir_mask, vis_mask, conf)
    t0 = time.perf_counter()
    c_vis, c_ir, num_dense, noise = _control_points(run, p_ir, p_vis, whole, conf)
    t["dense"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    bmap, transform, tps_used, _info = fit_control_transform(
        c_vis, c_ir, vis.shape, conf.whole_image_transform if whole else conf.transform, noise,
        conf.tps_reg, conf.tps_step, conf.tps_max_points, conf.homography_threshold,
        conf.auto_gate_px, conf.tps_fallback, conf.auto_reject_k,
        conf.whole_image_fade_px if whole else 0.0, conf.whole_image_fade_model,
        conf.whole_image_fade_select)
    warped = warp_image(ir, bmap)
    valid = valid_region(bmap, ir.shape)
    t["transform"] = time.perf_counter() - t0
    return RegistrationResult(
        backward_map=bmap, warped_ir=warped, valid=valid, pts_ir=p_ir, pts_vis=p_vis,
        inliers=inl, transform=transform, scales=scales, work_pts_ir=w_ir, work_pts_vis=w_vis,
        work_ir=run.g_ir, work_vis=run.g_vis, timings_s=t,
        grid_pts_ir=_to_original(grid_ir, scales["ir"]), match_stats=run.stats,
        tps_reg=tps_used, control_ir=c_ir, control_vis=c_vis, num_dense=num_dense,
        rescale=rescale)


def draw_matches(ir: np.ndarray, vis: np.ndarray, pts_ir: np.ndarray, pts_vis: np.ndarray,
                 inliers: np.ndarray, ir_mask: np.ndarray | None = None,
                 vis_mask: np.ndarray | None = None, max_lines: int = 400) -> np.ndarray:
    """Side-by-side RGB uint8 picture (infrared left, visible right), inlier lines green,
    outliers red (paper Fig. 9); sROI outlines in yellow when masks are given.

    Args:
        ir, vis: grey float [0, 1] or uint8 images (any sizes); pts_*: float (K, 2) in
            those images' pixels; inliers: bool (K,).
        max_lines: draw at most this many matches (an evenly spaced subset, so that a
            dense match set stays readable); every match when K <= max_lines.
    """
    def rgb8(img):
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8) if img.dtype != np.uint8 else img
        return np.repeat(img[..., None], 3, 2) if img.ndim == 2 else img[..., :3].copy()

    a, b = rgb8(ir), rgb8(vis)
    for img, m in ((a, ir_mask), (b, vis_mask)):
        if m is not None:
            contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(img, contours, -1, (255, 255, 0), 1)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1]:] = b
    off = np.array([a.shape[1], 0], np.float32)
    idx = np.arange(len(inliers))
    if len(idx) > max_lines:
        idx = idx[np.linspace(0, len(idx) - 1, max_lines).round().astype(int)]
    order = idx[np.argsort(inliers[idx], kind="stable")]  # outliers first, inliers on top
    for i in order:
        p = tuple(int(round(v)) for v in pts_ir[i])
        q = tuple(int(round(v)) for v in pts_vis[i] + off)
        colour = (0, 255, 0) if inliers[i] else (255, 0, 0)
        cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, colour, -1)
        cv2.circle(canvas, q, 2, colour, -1)
    return canvas


def resolve_sroi(spec: SroiSpec | np.ndarray | str | Path | None, image: np.ndarray) -> np.ndarray:
    """sROI bool (H, W) of ``image`` from a spec: None -> whole image; bool array -> itself
    (resized nearest when its size differs); ``*.txt`` path -> YOLO person boxes; other
    path -> mask file; :class:`SroiSpec` -> that source."""
    from sadnet_sfm.sroi.sources import get_sroi

    if spec is None:
        return get_sroi("full", image)
    if isinstance(spec, np.ndarray):
        h, w = image.shape[:2]
        return _resize_mask(spec.astype(bool), (w, h))
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if path.suffix.lower() == ".txt":
            return get_sroi("boxes", image, path=path)
        return get_sroi("mask", image, path=path)
    return get_sroi(spec.source, image, **spec.options)


def _write_rgb(path: Path, img: np.ndarray) -> None:
    out = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), out):
        raise ValueError(f"could not write {path}")


def cli_sroi_specs(
    roi: str | None,
    ir_mask: str | Path | None = None,
    vis_mask: str | Path | None = None,
    ir_boxes: str | Path | None = None,
    vis_boxes: str | Path | None = None,
    classes: tuple[int, ...] | None = (0,),
    ir_tighten: str = "none",
    vis_tighten: str = "none",
    sam_weights: str | Path | None = None,
    sam_classes: tuple[str, ...] | None = None,
) -> tuple[SroiSpec, SroiSpec]:
    """The two sROI specs of the command line (``--roi``, ``--ir-mask`` ...).

    ``roi``: ``"masks"`` (both mask files required), ``"boxes"`` (both YOLO files
    required), ``"full"``, ``"hot"`` (infrared: its warmest objects, from its own pixels;
    visible: inferred as below), ``"sam"`` (both from the SAM network ``sam_weights`` run on
    each image alone, ``sam_classes`` = class names, None = all), or None = inferred per
    image: its mask if given, else its boxes, else the whole image (giving both a mask and
    boxes for one image is ambiguous).

    Raises:
        ValueError: a required file is missing, or the choice is ambiguous.
    """
    if roi not in (None, "masks", "boxes", "full", "hot", "sam"):
        raise ValueError(f"roi must be 'masks', 'boxes', 'full', 'hot', 'sam' or None, got "
                         f"{roi!r}")
    if roi == "sam":
        if sam_weights is None:
            raise ValueError("roi='sam' needs the SAM weights (--sam-weights W, trained with "
                             "`python pipelines/train_sam.py --out W`)")
        given = [n for n, v in (("--ir-mask", ir_mask), ("--vis-mask", vis_mask),
                                ("--ir-boxes", ir_boxes), ("--vis-boxes", vis_boxes))
                 if v is not None]
        if given:
            raise ValueError(f"roi='sam' predicts both sROIs; drop {', '.join(given)}")
        from sadnet_sfm.models.sam import load_sam

        load_sam(sam_weights)  # a missing or foreign file fails here, before any work
        spec = SroiSpec("sam", {"weights": str(sam_weights), "classes": sam_classes})
        return spec, spec
    if sam_weights is not None:
        raise ValueError("SAM weights are for roi='sam' (--roi sam)")

    def one(side: str, mask, boxes, tighten) -> SroiSpec:
        box_opts = {"path": boxes, "classes": classes, "tighten": tighten}
        if roi == "full":
            return SroiSpec("full")
        if roi == "masks":
            if mask is None:
                raise ValueError(f"roi='masks' needs the {side} mask (--{side}-mask)")
            return SroiSpec("mask", {"path": mask})
        if roi == "boxes":
            if boxes is None:
                raise ValueError(f"roi='boxes' needs the {side} boxes (--{side}-boxes)")
            return SroiSpec("boxes", box_opts)
        if mask is not None and boxes is not None:
            raise ValueError(f"both a mask and boxes were given for the {side} image; choose "
                             "one with roi='masks' or roi='boxes' (--roi)")
        if mask is not None:
            return SroiSpec("mask", {"path": mask})
        if boxes is not None:
            return SroiSpec("boxes", box_opts)
        return SroiSpec("full")

    if roi == "hot":
        if ir_mask is not None or ir_boxes is not None:
            raise ValueError("roi='hot' builds the infrared sROI from its own pixels; drop "
                             "--ir-mask / --ir-boxes, or use roi='masks' / 'boxes'")
        roi = None
        return SroiSpec("hot"), one("vis", vis_mask, vis_boxes, vis_tighten)
    return (one("ir", ir_mask, ir_boxes, ir_tighten),
            one("vis", vis_mask, vis_boxes, vis_tighten))


def _sroi_specs(ir_roi: Any, vis_roi: Any, conf: RegisterConfig, ir_mask: Any, vis_mask: Any,
                ir_boxes: Any, vis_boxes: Any, roi: str | None,
                classes: tuple[int, ...] | None, sam_weights: Any,
                sam_classes: tuple[str, ...] | None) -> tuple[Any, Any]:
    """The two sROI specifications: the Python ones, or those the command line's
    arguments name (:func:`cli_sroi_specs`); both kinds at once raise ValueError."""
    cli_args = (ir_mask, vis_mask, ir_boxes, vis_boxes, roi, sam_weights)
    if any(a is not None for a in cli_args):
        if ir_roi is not None or vis_roi is not None:
            raise ValueError("give the sROIs either as ir_roi/vis_roi or as ir_mask/vis_mask/"
                             "ir_boxes/vis_boxes/roi, not both")
    if ir_roi is None and vis_roi is None:
        return cli_sroi_specs(roi, ir_mask, vis_mask, ir_boxes, vis_boxes, classes,
                              conf.ir_box_tighten, conf.vis_box_tighten, sam_weights,
                              sam_classes)
    return ir_roi, vis_roi


def _write_images(out: Path, res: RegistrationResult, fused: np.ndarray,
                  ir_mask: np.ndarray, vis_mask: np.ndarray) -> None:
    """``warped_ir.png``, ``fused.png`` and ``matches.png`` (working images, sROIs drawn)."""
    _write_rgb(out / "warped_ir.png", res.warped_ir)
    _write_rgb(out / "fused.png", fused)
    m_ir = _resize_mask(ir_mask, (res.work_ir.shape[1], res.work_ir.shape[0]))
    m_vis = _resize_mask(vis_mask, (res.work_vis.shape[1], res.work_vis.shape[0]))
    _write_rgb(out / "matches.png", draw_matches(res.work_ir, res.work_vis, res.work_pts_ir,
                                                 res.work_pts_vis, res.inliers, m_ir, m_vis))


def _report(ir_path: str | Path, vis_path: str | Path, ir: np.ndarray, vis: np.ndarray,
            res: RegistrationResult, ir_mask: np.ndarray, vis_mask: np.ndarray, ir_roi: Any,
            vis_roi: Any, metrics: dict[str, Any], timings: dict[str, float],
            conf: RegisterConfig) -> dict[str, Any]:
    """The content of ``report.json`` (see :func:`register`)."""
    report = {
        "ir": str(ir_path),
        "vis": str(vis_path),
        "ir_size": [int(ir.shape[1]), int(ir.shape[0])],
        "vis_size": [int(vis.shape[1]), int(vis.shape[0])],
        "working_scales": {k: [float(v[0]), float(v[1])] for k, v in res.scales.items()},
        "sroi_pixels": {"ir": int(ir_mask.sum()), "vis": int(vis_mask.sum())},
        "sroi_sources": {k: (v.source if isinstance(v, SroiSpec) else type(v).__name__)
                         for k, v in (("ir", ir_roi), ("vis", vis_roi))},
        "num_matches": int(res.inliers.size),
        "num_inliers": int(res.inliers.sum()),
        "inlier_ratio": round(float(res.inliers.mean()), 4),
        "transform": res.transform,
        "tps_reg": res.tps_reg,
        "num_dense_matches": res.num_dense,
        "rescale": res.rescale,
        "match_stats": res.match_stats,
        "metrics": metrics,
        "metrics_region": f"{conf.metrics_region} of the visible sROI (inside the warp domain)",
        "timings_s": {k: round(float(v), 4) for k, v in timings.items()},
        "outputs": ["warped_ir.png", "fused.png", "matches.png", "report.json", "config.json"],
    }
    return report


def register(
    ir_path: str | Path,
    vis_path: str | Path,
    out_dir: str | Path,
    ir_roi: SroiSpec | np.ndarray | str | Path | None = None,
    vis_roi: SroiSpec | np.ndarray | str | Path | None = None,
    conf: RegisterConfig = RegisterConfig(),
    overwrite: bool = False,
    *,
    ir_mask: str | Path | None = None,
    vis_mask: str | Path | None = None,
    ir_boxes: str | Path | None = None,
    vis_boxes: str | Path | None = None,
    roi: str | None = None,
    classes: tuple[int, ...] | None = (0,),
    sam_weights: str | Path | None = None,
    sam_classes: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """Register the infrared image onto the visible one on the object, fuse, report.

    Args:
        ir_path, vis_path: image files (any sizes; grey or colour).
        out_dir: output folder (must be empty unless ``overwrite``).
        ir_roi, vis_roi: sROI of each image for Python callers (see :func:`resolve_sroi`:
            an :class:`SroiSpec`, a bool array, a mask / ``.txt`` box file); None = use
            the command-line style arguments below (or the whole image).
        conf: options.
        overwrite: replace this tool's previous products in ``out_dir``.
        ir_mask, vis_mask, ir_boxes, vis_boxes, roi, classes: the command line's sROI
            arguments (see :func:`cli_sroi_specs`); boxes are tightened per
            ``conf.ir_box_tighten`` / ``conf.vis_box_tighten``. Not combinable with
            ``ir_roi`` / ``vis_roi``.
        sam_weights, sam_classes: for ``roi="sam"``: the SAM checkpoint and class names.

    Returns:
        The report (also written to ``out_dir/report.json``): ``num_matches``,
        ``num_inliers``, ``inlier_ratio``, ``transform``, ``metrics`` (Table III on the
        visible sROI), ``timings_s``, sizes, scales and output names.

    Raises:
        FileNotFoundError: missing input; FileExistsError: non-empty ``out_dir``;
        ValueError: bad sROI arguments or registration failed (see :func:`register_images`).
    """
    ir_roi, vis_roi = _sroi_specs(ir_roi, vis_roi, conf, ir_mask, vis_mask, ir_boxes,
                                  vis_boxes, roi, classes, sam_weights, sam_classes)
    from sadnet_sfm.fusion import get_fuser
    from sadnet_sfm.io.images import read_image
    from sadnet_sfm.io.outputs import prepare_output_dir

    t_start = time.perf_counter()
    # the fuser first: a missing or foreign weights file fails before any work or output
    if conf.fusion_weights is not None and conf.fusion != "ifm":
        raise ValueError(f"fusion_weights is for fusion='ifm', not {conf.fusion!r}")
    fuser = get_fuser(conf.fusion, **({"weights": conf.fusion_weights}
                                      if conf.fusion_weights is not None else {}))
    ir = read_image(ir_path)
    vis = read_image(vis_path)
    out = prepare_output_dir(out_dir, overwrite=overwrite)
    logger.info("register %s -> %s with %s", ir_path, vis_path, to_dict(conf))
    write_config(conf, out / "config.json")
    t0 = time.perf_counter()
    ir_mask = resolve_sroi(ir_roi, ir)
    vis_mask = resolve_sroi(vis_roi, vis)
    t_sroi = time.perf_counter() - t0
    ir_grey_u8 = cv2.cvtColor(ir, cv2.COLOR_RGB2GRAY)  # infrared is one channel
    res = register_images(ir_grey_u8, vis, ir_mask, vis_mask, conf)
    if res.inliers.sum() < 10 or res.inliers.mean() < 0.5:
        logger.warning("weak registration: %d inliers of %d matches; check matches.png",
                       int(res.inliers.sum()), res.inliers.size)
    t0 = time.perf_counter()
    fused = fuse(res.warped_ir, vis, fuser, valid=res.valid)
    t_fuse = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics_mask = vis_mask & res.valid
    metrics = (fusion_metrics(fused, res.warped_ir, vis, metrics_mask, conf.metrics_region)
               if metrics_mask.any() else {})
    t_metrics = time.perf_counter() - t0
    _write_images(out, res, fused, ir_mask, vis_mask)
    timings = {"sroi": t_sroi, **res.timings_s, "fusion": t_fuse, "metrics": t_metrics}
    timings["total"] = time.perf_counter() - t_start
    report = _report(ir_path, vis_path, ir, vis, res, ir_mask, vis_mask, ir_roi, vis_roi,
                     metrics, timings, conf)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report

