"""Whole-image registration helpers: sROI coverage, control-point caps, transform choice.

With the whole image as sROI the fitted transform must cover regions without control points
(sky, flat ground), where a thin-plate spline extrapolates its local bends and a homography
its global fit. :func:`select_transform` chooses between them by spatially blocked
cross-validation of the control points: the points are split into square blocks, each fold
holds out whole blocks, each candidate is fitted on the other folds and scored by the median
error at the held-out points; the candidate with the lower score is fitted on all points.
No ground truth is used.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from sadnet_sfm.registration.tps import fit_tps

logger = logging.getLogger("sadnet_sfm")

__all__ = ["sroi_coverage", "subsample_controls", "block_folds", "cv_errors",
           "select_transform", "reject_by_tps", "fit_control_transform", "CANDIDATES"]

#: transforms :func:`select_transform` chooses from
CANDIDATES = ("tps", "homography")


def sroi_coverage(mask: np.ndarray) -> float:
    """Fraction of the image (bool (H, W) or cell mask) inside the sROI."""
    mask = np.asarray(mask, bool)
    return float(mask.mean()) if mask.size else 0.0


def subsample_controls(src: np.ndarray, dst: np.ndarray, max_points: int,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` of the pairs src[k] <-> dst[k] (a fixed-seed random subset,
    order kept; the TPS solve is O(N^3)). float (N, 2) each."""
    n = len(src)
    if n <= max_points:
        return src, dst
    sel = np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False))
    return src[sel], dst[sel]


def block_folds(pts: np.ndarray, folds: int = 5, blocks: int = 4, seed: int = 0) -> np.ndarray:
    """int (N,) fold of each point: the points' bounding box cut into ``blocks`` x ``blocks``
    cells, the occupied cells dealt to ``folds`` folds in a fixed-seed random order."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    lo, hi = pts.min(0), pts.max(0)
    cell = np.floor((pts - lo) / np.maximum(hi - lo, 1e-9) * blocks).clip(0, blocks - 1)
    ids = (cell[:, 1] * blocks + cell[:, 0]).astype(np.int64)
    uniq = np.unique(ids)
    order = np.random.default_rng(seed).permutation(len(uniq))
    fold_of = dict(zip(uniq.tolist(), (order % folds).tolist(), strict=True))
    return np.asarray([fold_of[i] for i in ids.tolist()], np.int64)


def _fit_predict(name: str, src: np.ndarray, dst: np.ndarray, query: np.ndarray,
                 noise_std: float, hom_threshold: float, fade_px: float = 0.0,
                 fade_model: str = "homography") -> np.ndarray:
    if name == "tps":
        return fit_tps(src, dst, reg="ubre", noise_std=noise_std)(query)
    if name == "fade":
        from sadnet_sfm.registration.warp import fit_faded_tps

        cv2.setRNGSeed(0)
        return fit_faded_tps(src, dst, fade_px, noise_std, fade_model, hom_threshold)(query)
    cv2.setRNGSeed(0)
    hom, _ = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, float(hom_threshold))
    if hom is None:
        raise ValueError("no homography")
    q = np.concatenate([query, np.ones((len(query), 1))], 1) @ hom.T
    return q[:, :2] / q[:, 2:3]


def cv_errors(src: np.ndarray, dst: np.ndarray, noise_std: float, hom_threshold: float = 3.0,
              folds: int = 5, blocks: int = 4, max_points: int = 600,
              candidates: tuple[str, ...] = CANDIDATES, fade_px: float = 0.0,
              fade_model: str = "homography") -> dict[str, float]:
    """Median held-out error (px, in ``dst`` units) of each candidate under spatially
    blocked cross-validation (:func:`block_folds`) on at most ``max_points`` controls;
    inf where a fit fails. src, dst: float (N, 2). Candidate ``"fade"``: the faded TPS
    (``fade_px``, ``fade_model``; its fade distances are to the training folds' controls)."""
    src, dst = subsample_controls(np.asarray(src, np.float64), np.asarray(dst, np.float64),
                                  max_points)
    fold = block_folds(src, folds, blocks)
    out: dict[str, float] = {}
    for name in candidates:
        errs = []
        for f in np.unique(fold):
            test = fold == f
            if (~test).sum() < 8 or not test.any():
                continue
            try:
                pred = _fit_predict(name, src[~test], dst[~test], src[test], noise_std,
                                    hom_threshold, fade_px, fade_model)
            except (ValueError, cv2.error):
                errs = []
                break
            errs.append(np.linalg.norm(pred - dst[test], axis=1))
        out[name] = float(np.median(np.concatenate(errs))) if errs else float("inf")
    return out


def reject_by_tps(src: np.ndarray, dst: np.ndarray, noise_std: float, k: float = 2.0,
                  rounds: int = 3, max_points: int = 1000,
                  floor_px: float = 1.0) -> np.ndarray:
    """bool (N,) controls kept by iterated TPS residual rejection: fit the TPS (UBRE) on the
    kept controls, keep those whose residual is below ``k`` robust standard deviations
    (1.4826 x the median residual of all controls, at least ``floor_px``), ``rounds``
    times. Unlike a homography gate it keeps the controls of a non-rigid deformation.
    src, dst: float (N, 2)."""
    src = np.asarray(src, np.float64).reshape(-1, 2)
    dst = np.asarray(dst, np.float64).reshape(-1, 2)
    keep = np.ones(len(src), bool)
    for _ in range(rounds):
        if keep.sum() < 8:
            break
        tps = fit_tps(*subsample_controls(src[keep], dst[keep], max_points), reg="ubre",
                      noise_std=noise_std)
        res = np.linalg.norm(tps(src) - dst, axis=1)
        new = res < max(k * 1.4826 * float(np.median(res)), floor_px)
        if new.sum() < 8 or np.array_equal(new, keep):
            keep = keep if new.sum() < 8 else new
            break
        keep = new
    return keep


def select_transform(src: np.ndarray, dst: np.ndarray, noise_std: float,
                     hom_threshold: float = 3.0, margin: float = 0.0, fade_px: float = 0.0,
                     fade_model: str = "homography") -> tuple[str, dict]:
    """The candidate (``"tps"`` or ``"homography"``, and ``"fade"`` when ``fade_px`` > 0)
    with the lowest blocked-CV error (:func:`cv_errors`); TPS must beat the homography by
    ``margin`` px. Returns (name, errors per candidate)."""
    cands = CANDIDATES + (("fade",) if fade_px > 0 else ())
    errs = cv_errors(src, dst, noise_std, hom_threshold, candidates=cands, fade_px=fade_px,
                     fade_model=fade_model)
    name = "tps" if errs["tps"] + margin < errs["homography"] else "homography"
    if not np.isfinite(errs[name]):
        name = "tps" if np.isfinite(errs["tps"]) else "homography"
    if fade_px > 0 and errs["fade"] < errs[name]:
        name = "fade"
    logger.info("transform choice by blocked cross-validation: %s (%s)", name,
                {k: round(v, 3) for k, v in errs.items()})
    return name, errs


def _auto_choice(vis_pts: np.ndarray, ir_pts: np.ndarray, noise_std: float,
                 tps_max_points: int, homography_threshold: float, gate_px: float,
                 reject_k: float, fade_px: float, fade_model: str, info: dict,
                 trusted: np.ndarray | None = None) -> tuple[str, np.ndarray, np.ndarray]:
    """``"auto"`` of :func:`fit_control_transform`: (the chosen candidate, the kept visible
    and infrared controls) after the homography gate and the TPS rejection; writes
    ``gated`` and ``cv_px`` into ``info``. ``fade_px`` > 0: the faded TPS is a candidate.
    ``trusted``: bool (N,) controls the gate neither fits nor drops."""
    from sadnet_sfm.registration.warp import fit_homography

    name, t_vis, t_ir = "tps", vis_pts, ir_pts
    if len(vis_pts) < 8:
        return name, t_vis, t_ir
    try:
        if gate_px > 0 and trusted is not None and (~trusted).sum() >= 8:
            cv2.setRNGSeed(0)
            _, g = fit_homography(vis_pts[~trusted], ir_pts[~trusted], gate_px)
            gate = trusted.copy()
            gate[~trusted] = g
            t_vis, t_ir = vis_pts[gate], ir_pts[gate]
        elif gate_px > 0:
            cv2.setRNGSeed(0)
            _, gate = fit_homography(vis_pts, ir_pts, gate_px)
            if gate.sum() >= 8:
                t_vis, t_ir = vis_pts[gate], ir_pts[gate]
        if reject_k > 0:
            keep = reject_by_tps(t_vis, t_ir, noise_std, reject_k,
                                 max_points=tps_max_points)
            t_vis, t_ir = t_vis[keep], t_ir[keep]
        info["gated"] = int(len(vis_pts) - len(t_vis))
        name, errs = select_transform(t_vis, t_ir, noise_std, homography_threshold,
                                      fade_px=fade_px, fade_model=fade_model)
        info["cv_px"] = errs
    except ValueError as exc:
        logger.info("transform choice skipped (%s); TPS", exc)
    return name, t_vis, t_ir


def _faded_map(t_vis: np.ndarray, t_ir: np.ndarray, vis_shape: tuple[int, ...],
               fade_px: float, noise_std: float, fade_model: str, homography_threshold: float,
               tps_reg: float | str, tps_step: int, tps_max_points: int
               ) -> tuple[np.ndarray, float | None] | None:
    """(map float32 (H, W, 2), residual TPS regularisation) of the faded TPS of
    :func:`fit_control_transform`, or None when its fit fails."""
    from sadnet_sfm.registration.warp import fit_faded_tps

    try:
        a, b = subsample_controls(t_vis, t_ir, tps_max_points)
        cv2.setRNGSeed(0)
        faded = fit_faded_tps(a, b, fade_px, noise_std, fade_model, homography_threshold,
                              tps_reg, controls=t_vis)
        return faded.grid(int(vis_shape[0]), int(vis_shape[1]), tps_step), faded.residual.reg
    except ValueError as exc:
        logger.info("faded TPS failed (%s); plain TPS", exc)
        return None


def fit_control_transform(
    vis_pts: np.ndarray, ir_pts: np.ndarray, vis_shape: tuple[int, ...], transform: str,
    noise_std: float, tps_reg: float | str = "ubre", tps_step: int = 4,
    tps_max_points: int = 1000, homography_threshold: float = 3.0, gate_px: float = 5.0,
    tps_fallback: bool = True, reject_k: float = 0.0, fade_px: float = 0.0,
    fade_model: str = "homography", fade_select: bool = False,
    trusted: np.ndarray | None = None,
) -> tuple[np.ndarray, str, float | None, dict]:
    """Backward map visible -> infrared from control points by ``transform``.

    ``"tps"``: TPS (eq. 24) on at most ``tps_max_points`` controls; ``"homography"``:
    MAGSAC homography (``homography_threshold`` px); ``"auto"``: the wrong dense controls a
    TPS would follow are dropped first (``gate_px`` > 0: a MAGSAC homography gate, which drops
    a coherent cluster of wrong matches but also the right controls of a strong non-rigid
    bend; then ``reject_k`` > 0: :func:`reject_by_tps`, which keeps the bend but follows a
    coherent cluster), then the TPS on the kept controls and the homography are compared by
    blocked cross-validation on them (:func:`cv_errors`) and the lower wins; with
    ``fade_px`` > 0 a TPS chosen by ``"auto"`` becomes a :class:`~sadnet_sfm.registration.warp.
    FadedTPS` of the kept controls over a ``fade_model`` global model (``"tps+fade"``), or,
    with ``fade_select``, the faded TPS is a third candidate of the cross-validation.

    Args:
        vis_pts, ir_pts: float (N, 2) control points (visible, infrared), pixels.
        vis_shape: (H, W, ...) of the output map.
        noise_std: per-axis noise of ``ir_pts`` (px) for the UBRE choice of the TPS.
        trusted: bool (N,) or None: ``"auto"``'s homography gate is fitted on the other
            controls only and keeps these (e.g. controls grown with an acceptance test,
            ``registration.grow``: a gate fitted on controls spread over a bent warp locks
            onto a wrong plane).

    Returns:
        (map float32 (H, W, 2), the transform used (``"tps"``, ``"tps+fade"``,
        ``"homography"``, ``"homography (tps fallback)"``), the TPS regularisation or None,
        info dict with
        ``cv_px`` and ``gated`` for ``"auto"``).

    Raises:
        ValueError: unknown ``transform``; the fit failed (without ``tps_fallback``).
    """
    from sadnet_sfm.registration.warp import (
        fit_homography,
        homography_backward_map,
        tps_backward_map,
    )

    if transform not in ("tps", "homography", "auto"):
        raise ValueError(f"transform must be 'tps', 'homography' or 'auto', got {transform!r}")
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    ir_pts = np.asarray(ir_pts, np.float64).reshape(-1, 2)
    info: dict = {}
    name = transform
    t_vis, t_ir = vis_pts, ir_pts
    if transform == "auto":
        name, t_vis, t_ir = _auto_choice(vis_pts, ir_pts, noise_std, tps_max_points,
                                         homography_threshold, gate_px, reject_k,
                                         fade_px if fade_select else 0.0, fade_model, info,
                                         trusted)
    if transform == "auto" and fade_px > 0 and (name == "fade" or
                                                (name == "tps" and not fade_select)):
        name = "tps"
        faded = _faded_map(t_vis, t_ir, vis_shape, fade_px, noise_std, fade_model,
                           homography_threshold, tps_reg, tps_step, tps_max_points)
        if faded is not None:
            return faded[0], "tps+fade", faded[1], info
    if name == "tps":
        try:
            a, b = subsample_controls(t_vis, t_ir, tps_max_points)
            bmap, tps = tps_backward_map(a, b, vis_shape, reg=tps_reg, step=tps_step,
                                         noise_std=noise_std)
            return bmap, "tps", tps.reg, info
        except ValueError as exc:
            if not tps_fallback:
                raise
            logger.warning("TPS fit failed (%s); falling back to a homography", exc)
            name = "homography (tps fallback)"
    cv2.setRNGSeed(0)
    hom, _ = fit_homography(vis_pts, ir_pts, homography_threshold)
    return homography_backward_map(hom, vis_shape), name, None, info
