"""The control points of the transform and its fit, shared by ``register`` and
``eval-matching``: the dense coarse-to-fine stage (:mod:`sadnet_sfm.registration.dense`)
with, in the whole-image configuration (:func:`is_whole_image`), its sampling limit, the
optional warped re-measurement and seed-and-grow (:mod:`sadnet_sfm.registration.grow`),
then the transform of :class:`~sadnet_sfm.registration.config.RegisterConfig`
(:func:`fit_transform`: TPS, homography, or the whole-image ``"auto"`` choice)."""

from __future__ import annotations

import logging

import numpy as np

from sadnet_sfm.matching.guided import DenseConfig
from sadnet_sfm.registration.config import RegisterConfig
from sadnet_sfm.registration.dense import dense_control_points
from sadnet_sfm.registration.grow import grow_controls
from sadnet_sfm.registration.select import fit_control_transform, sroi_coverage

logger = logging.getLogger("sadnet_sfm")

__all__ = ["is_whole_image", "dense_controls", "fit_transform"]


def is_whole_image(ir_mask: np.ndarray, vis_mask: np.ndarray, conf: RegisterConfig) -> bool:
    """True when both sROIs (bool (H, W)) cover at least ``conf.guided.full_roi_fraction``
    of their images: the whole-image configuration (:class:`RegisterConfig`)."""
    frac = conf.guided.full_roi_fraction
    return sroi_coverage(ir_mask) >= frac and sroi_coverage(vis_mask) >= frac


def dense_controls(
    ir: np.ndarray, vis: np.ndarray, vis_mask: np.ndarray, vis_pts: np.ndarray,
    ir_pts: np.ndarray, conf: RegisterConfig, whole: bool, grid_noise_std: float,
    dense: DenseConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray | None]:
    """Dense control points (working px) from the grid inliers with ``conf``'s options.

    Args:
        ir, vis: float32 grey working images; vis_mask: bool visible sROI (working size).
        vis_pts, ir_pts: float (N, 2) (fine-level) grid inliers, visible / infrared.
        conf: the registration options (``dense`` and the ``whole_image_*`` dense options).
        whole: the whole-image configuration (its options apply only then).
        grid_noise_std: per-axis noise of the grid ends (working px).
        dense: the dense stage options; None = ``conf.dense``.

    Returns:
        (vis float32 (K, 2), ir float32 (K, 2), used, trusted) as
        :func:`~sadnet_sfm.registration.dense.dense_control_points`, the grown controls
        appended when ``conf.whole_image_grow.rounds`` > 0; trusted: bool (K,) True for
        the grown controls when ``conf.whole_image_grow.trust_grown`` (for
        :func:`fit_transform`), else None.
    """
    dense = conf.dense if dense is None else dense
    c_vis, c_ir, used = dense_control_points(
        ir, vis, vis_mask, vis_pts, ir_pts, dense, grid_noise_std, conf.tps_max_points,
        conf.whole_image_dense_max_dist_px if whole else 0.0,
        grow_rounds=conf.whole_image_grow_rounds if whole else 0,
        refine_radius=conf.whole_image_refine_radius if whole else 0,
        refine_half_patch=conf.whole_image_refine_half_patch,
        remeasure=conf.whole_image_remeasure if whole else None)
    trusted = None
    if used and whole and conf.whole_image_grow.rounds > 0:
        n_dense = len(c_vis)
        try:
            c_vis, c_ir, info = grow_controls(ir, vis, vis_mask, c_vis, c_ir,
                                              conf.whole_image_grow, dense.smoothing,
                                              dense.norm_sigma)
            logger.info("seed and grow: %d controls added in %d rounds; share of the image "
                        "> %.0f px from a control %.2f -> %.2f", info["grown"],
                        info["rounds"], conf.whole_image_grow.far_px, info["far_before"],
                        info["far_after"])
        except ValueError as exc:  # degenerate TPS: keep the dense controls
            logger.info("seed and grow skipped (%s)", exc)
        if conf.whole_image_grow.trust_grown:
            trusted = np.arange(len(c_vis)) >= n_dense
    return c_vis, c_ir, used, trusted


def fit_transform(
    vis_pts: np.ndarray, ir_pts: np.ndarray, vis_shape: tuple[int, ...],
    conf: RegisterConfig, whole: bool, noise_std: float, trusted: np.ndarray | None = None,
) -> tuple[np.ndarray, str, float | None, dict]:
    """The transform ``conf`` asks for on the control points (original px):
    :func:`~sadnet_sfm.registration.select.fit_control_transform` with
    ``conf.whole_image_transform`` and the fade options when ``whole``, else
    ``conf.transform`` (``trusted``: from :func:`dense_controls`). Returns what that
    function returns."""
    return fit_control_transform(
        vis_pts, ir_pts, vis_shape, conf.whole_image_transform if whole else conf.transform,
        noise_std, conf.tps_reg, conf.tps_step, conf.tps_max_points,
        conf.homography_threshold, conf.auto_gate_px, conf.tps_fallback, conf.auto_reject_k,
        conf.whole_image_fade_px if whole else 0.0, conf.whole_image_fade_model,
        conf.whole_image_fade_select, trusted if whole else None)
