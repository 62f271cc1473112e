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

Modules: ``config.py`` (the options), ``working.py`` (working images, grid matching pass,
rescale pass), ``controls.py`` (dense stage, whole-image options, the transform fit; shared
with ``eval-matching``), ``sroi_args.py`` (sROIs), ``report.py`` (the products); this module
runs them in order.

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
from sadnet_sfm.matching.fine import refine_matches
from sadnet_sfm.registration.config import RegisterConfig, SroiSpec
from sadnet_sfm.registration.controls import dense_controls, fit_transform, is_whole_image
from sadnet_sfm.registration.report import draw_matches, report_dict, write_images
from sadnet_sfm.registration.sroi_args import cli_sroi_specs, resolve_sroi, sroi_specs
from sadnet_sfm.registration.warp import valid_region, warp_image
from sadnet_sfm.registration.working import (
    MatchPass,
    checked_sroi,
    inlier_scale_ratio,
    match_pass,
    rescale_pass,
    to_original,
)

logger = logging.getLogger("sadnet_sfm")

__all__ = ["RegisterConfig", "SroiSpec", "RegistrationResult", "register_images", "register",
           "resolve_sroi", "cli_sroi_specs", "draw_matches", "inlier_scale_ratio",
           "is_whole_image"]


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


def _control_points(run: MatchPass, p_ir: np.ndarray, p_vis: np.ndarray, whole: bool,
                    conf: RegisterConfig
                    ) -> tuple[np.ndarray, np.ndarray, int, float, np.ndarray | None]:
    """(visible controls, infrared controls in original px, the number of dense controls
    (0: the grid inliers are the controls), their noise std in original infrared px, the
    controls exempt from the gate of ``"auto"`` or None: ``controls.dense_controls``)."""
    inl, scales = run.inliers, run.scales
    s_ir = float(np.sqrt(np.prod(scales["ir"])))
    noise = conf.stride / np.sqrt(12.0) / s_ir  # quantisation noise of a grid end
    c_vis, c_ir, dense_used, trusted = dense_controls(
        run.g_ir, run.g_vis, run.m_vis, run.w_vis[inl], run.w_ir[inl], conf, whole,
        conf.stride / np.sqrt(12.0))
    if not dense_used:
        return p_vis[inl], p_ir[inl], 0, noise, None
    return (to_original(c_vis, scales["vis"]), to_original(c_ir, scales["ir"]), len(c_vis),
            conf.dense.noise_std_px / s_ir, trusted)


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
    ir_mask, vis_mask = checked_sroi(ir, vis, ir_mask, vis_mask)
    opts = {} if conf.patch_size is None else {"patch_size": conf.patch_size}
    if conf.descriptor_weights is not None:
        opts["weights"] = conf.descriptor_weights
    desc = get_descriptor(conf.descriptor, **opts)
    t["prepare"] = time.perf_counter() - t0

    run, rescale = rescale_pass(match_pass(ir, vis, ir_mask, vis_mask, desc, conf), ir, vis,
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
    p_ir = to_original(w_ir, scales["ir"])
    p_vis = to_original(w_vis, scales["vis"])

    whole = is_whole_image(ir_mask, vis_mask, conf)
    t0 = time.perf_counter()
    c_vis, c_ir, num_dense, noise, trusted = _control_points(run, p_ir, p_vis, whole, conf)
    t["dense"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    bmap, transform, tps_used, _info = fit_transform(c_vis, c_ir, vis.shape, conf, whole, noise,
                                                     trusted)
    warped = warp_image(ir, bmap)
    valid = valid_region(bmap, ir.shape)
    t["transform"] = time.perf_counter() - t0
    return RegistrationResult(
        backward_map=bmap, warped_ir=warped, valid=valid, pts_ir=p_ir, pts_vis=p_vis,
        inliers=inl, transform=transform, scales=scales, work_pts_ir=w_ir, work_pts_vis=w_vis,
        work_ir=run.g_ir, work_vis=run.g_vis, timings_s=t,
        grid_pts_ir=to_original(grid_ir, scales["ir"]), match_stats=run.stats,
        tps_reg=tps_used, control_ir=c_ir, control_vis=c_vis, num_dense=num_dense,
        rescale=rescale)


def _fuser(conf: RegisterConfig) -> Any:
    """The fuser ``conf`` names (a missing or foreign weights file raises here)."""
    from sadnet_sfm.fusion import get_fuser

    if conf.fusion_weights is not None and conf.fusion != "ifm":
        raise ValueError(f"fusion_weights is for fusion='ifm', not {conf.fusion!r}")
    return get_fuser(conf.fusion, **({"weights": conf.fusion_weights}
                                     if conf.fusion_weights is not None else {}))


def _fuse_and_score(res: RegistrationResult, vis: np.ndarray, vis_mask: np.ndarray,
                    fuser: Any, conf: RegisterConfig
                    ) -> tuple[np.ndarray, dict[str, Any], dict[str, float]]:
    """(fused image, Table III metrics on the visible sROI inside the warp domain, the
    seconds of ``fusion`` and ``metrics``)."""
    t0 = time.perf_counter()
    fused = fuse(res.warped_ir, vis, fuser, valid=res.valid)
    t_fuse = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics_mask = vis_mask & res.valid
    metrics = (fusion_metrics(fused, res.warped_ir, vis, metrics_mask, conf.metrics_region)
               if metrics_mask.any() else {})
    return fused, metrics, {"fusion": t_fuse, "metrics": time.perf_counter() - t0}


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
    ir_roi, vis_roi = sroi_specs(ir_roi, vis_roi, conf, ir_mask, vis_mask, ir_boxes,
                                 vis_boxes, roi, classes, sam_weights, sam_classes)
    from sadnet_sfm.io.images import read_image
    from sadnet_sfm.io.outputs import prepare_output_dir

    t_start = time.perf_counter()
    fuser = _fuser(conf)  # first: a bad weights file fails before any work or output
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
    fused, metrics, t_fm = _fuse_and_score(res, vis, vis_mask, fuser, conf)
    write_images(out, res, fused, ir_mask, vis_mask)
    timings = {"sroi": t_sroi, **res.timings_s, **t_fm}
    timings["total"] = time.perf_counter() - t_start
    report = report_dict(ir_path, vis_path, ir, vis, res, ir_mask, vis_mask, ir_roi,
                         vis_roi, metrics, timings, conf)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report

