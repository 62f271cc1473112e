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

:func:`remeasure_controls` (whole-image configuration, ``RemeasureConfig.half_patch`` > 0)
re-measures every dense control after the infrared image is warped onto the visible one by
the TPS of the grid inliers or of the dense matches, with a larger correlation window than
the dense stage's (after the warp the window holds little deformation) over a small search
radius, and drops the controls whose correlation peak is ambiguous (a second local maximum
nearly as high, or a peak barely above its ring at 2 px: flat, repetitive or edge-only
content) instead of moving them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from sadnet_sfm.matching.fine import orientation_field
from sadnet_sfm.matching.guided import DenseConfig, dense_rematch
from sadnet_sfm.registration.select import subsample_controls
from sadnet_sfm.registration.tps import fit_tps

logger = logging.getLogger("sadnet_sfm")

__all__ = ["dense_control_points", "refine_controls_warped", "RemeasureConfig",
           "warped_surfaces", "peak_stats", "remeasure_controls", "MIN_DENSE"]

#: fewer dense matches than this -> keep the grid control points
MIN_DENSE = 10


def dense_control_points(
    ir: np.ndarray, vis: np.ndarray, vis_mask: np.ndarray, vis_pts: np.ndarray,
    ir_pts: np.ndarray, conf: DenseConfig, grid_noise_std: float, max_points: int = 1000,
    max_dist_px: float = 0.0, refine_radius: int = 0, refine_min_score: float = 0.0,
    refine_half_patch: int = 0, grow_rounds: int = 0,
    remeasure: RemeasureConfig | None = None,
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
        remeasure: ``half_patch`` > 0: :func:`remeasure_controls` on the dense matches
            after the warp by the grid inliers' or the dense matches' TPS; None = off.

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
        if out[2] and remeasure is not None and remeasure.half_patch > 0:
            out = _remeasured(ir, vis, out, (vis_pts, ir_pts, grid_noise_std), remeasure,
                              conf, max_points)
    except ValueError as exc:  # degenerate fit: keep the grid points
        logger.info("dense stage skipped (%s)", exc)
        return keep
    return out


def _remeasured(ir: np.ndarray, vis: np.ndarray, out: tuple[np.ndarray, np.ndarray, bool],
                grid: tuple[np.ndarray, np.ndarray, float], remeasure: RemeasureConfig,
                conf: DenseConfig, max_points: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The dense matches ``out`` (vis, ir, True) after :func:`remeasure_controls`, warped by
    the TPS of the dense matches or of the grid inliers ``grid`` (vis, ir, noise std)."""
    if remeasure.warp == "dense":
        grid_tps = fit_tps(*subsample_controls(out[0], out[1], max_points), reg="ubre",
                           noise_std=conf.noise_std_px)
    else:
        grid_tps = fit_tps(*subsample_controls(grid[0], grid[1], max_points), reg="ubre",
                           noise_std=grid[2])
    bmap = grid_tps.grid(vis.shape[0], vis.shape[1], step=2).astype(np.float32)
    b, a, ok = remeasure_controls(ir, vis, out[0], bmap, remeasure, conf.smoothing,
                                  conf.norm_sigma)
    logger.debug("re-measured %d dense controls, %d pass", len(ok), int(ok.sum()))
    if not remeasure.drop:
        return out[0], np.where(ok[:, None], a, out[1]).astype(np.float32), True
    if int(ok.sum()) >= MIN_DENSE:
        return b[ok], a[ok], True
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


def _subpixel_peaks(surf: np.ndarray) -> tuple[np.ndarray, ...]:
    """(dx, dy, peak, inner, bx, by) of each surface of ``surf`` (K, m, m), m odd: the
    integer argmax (bx, by), its value, whether it lies inside the border, and its offset
    from the centre refined by a parabola per axis where it does."""
    k, m = surf.shape[0], surf.shape[1]
    radius = (m - 1) // 2
    best = surf.reshape(k, -1).argmax(1)
    by, bx = np.divmod(best, m)
    rows = np.arange(k)
    peak = surf[rows, by, bx]
    inner = (bx > 0) & (bx < m - 1) & (by > 0) & (by < m - 1)
    cx, cy = np.clip(bx, 1, m - 2), np.clip(by, 1, m - 2)
    dx = bx - radius + _quadratic_offset(surf[rows, cy, cx - 1], surf[rows, cy, cx],
                                         surf[rows, cy, cx + 1]) * inner
    dy = by - radius + _quadratic_offset(surf[rows, cy - 1, cx], surf[rows, cy, cx],
                                         surf[rows, cy + 1, cx]) * inner
    return dx, dy, peak, inner, bx, by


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
    dx, dy, peak, inner, _, _ = _subpixel_peaks(surf)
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


@dataclass(frozen=True)
class RemeasureConfig:
    """Options of :func:`remeasure_controls` (whole-image configuration).

    Attributes:
        half_patch: correlation window half side (working px); 0 = off.
        radius: search radius (px) of the residual shift around the warped position; a peak
            on the border of this window is dropped.
        ambiguity_radius: radius (px, >= ``radius`` + 3) of the correlation surface in which
            a second local maximum is looked for (at least 3 px from the peak).
        max_peak_ratio: drop a control whose second local maximum is more than this fraction
            of its peak correlation (1 = no test).
        min_sharpness: drop a control whose peak correlation exceeds the highest value on
            the ring at 2 px from the peak by less than this (0 = no test; an edge gives a
            ridge, a flat region a plateau).
        min_score: minimum peak correlation.
        warp: ``"grid"``: the TPS of the grid inliers (the dense stage's prediction);
            ``"dense"``: the TPS of the dense matches.
        drop: True: a control that fails a test is dropped; False: it keeps its dense-stage
            position (only the controls that pass are moved).
    """

    half_patch: int = 0
    radius: int = 3
    ambiguity_radius: int = 8
    max_peak_ratio: float = 1.0
    min_sharpness: float = 0.0
    min_score: float = 0.0
    warp: str = "dense"
    drop: bool = True

    def __post_init__(self) -> None:
        if self.half_patch < 0 or self.radius < 1 or self.ambiguity_radius < self.radius + 3:
            raise ValueError(f"RemeasureConfig: half_patch must be >= 0, radius >= 1 and "
                             f"ambiguity_radius >= radius + 3; got {self.half_patch}, "
                             f"{self.radius}, {self.ambiguity_radius}")
        if not (0 < self.max_peak_ratio <= 1.0) or self.min_sharpness < 0:
            raise ValueError(f"RemeasureConfig: max_peak_ratio must be in (0, 1] and "
                             f"min_sharpness >= 0; got {self.max_peak_ratio}, "
                             f"{self.min_sharpness}")
        if self.warp not in ("grid", "dense"):
            raise ValueError(f"RemeasureConfig: warp must be 'grid' or 'dense', got "
                             f"{self.warp!r}")


def warped_surfaces(
    ir: np.ndarray, vis: np.ndarray, vis_pts: np.ndarray, bmap: np.ndarray, half_patch: int,
    radius: int, smoothing: float = 1.0, norm_sigma: float = 4.0,
) -> np.ndarray:
    """Orientation-correlation surfaces of visible windows against the warped infrared image.

    Args:
        ir, vis: float32 grey working images (H0, W0), (H1, W1).
        vis_pts: float (K, 2) visible points (rounded to the pixel).
        bmap: float32 (H1, W1, 2) backward map visible -> infrared (working px).
        half_patch: window half side (px); radius: shift radius (px).
        smoothing, norm_sigma: orientation field options.

    Returns:
        float32 (K, 2 radius + 1, 2 radius + 1): entry [k, radius + dy, radius + dx] = the
        normalised correlation of the visible window at vis_pts[k] with the warped
        infrared window at vis_pts[k] + (dx, dy); -1 where a window is empty.
    """
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    k = len(vis_pts)
    h1, w1 = vis.shape[:2]
    if bmap.shape[:2] != (h1, w1):
        raise ValueError(f"warped_surfaces: bmap {bmap.shape[:2]} must match vis {(h1, w1)}")
    warped = cv2.remap(np.asarray(ir, np.float32), np.ascontiguousarray(bmap[..., 0]),
                       np.ascontiguousarray(bmap[..., 1]), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = cv2.remap(np.ones(ir.shape[:2], np.float32), np.ascontiguousarray(bmap[..., 0]),
                       np.ascontiguousarray(bmap[..., 1]), cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    fw = orientation_field(warped, smoothing, norm_sigma) * inside[..., None]
    f1 = orientation_field(vis, smoothing, norm_sigma)
    b = half_patch + radius + 1
    f1 = cv2.copyMakeBorder(f1, b, b, b, b, cv2.BORDER_REFLECT)
    fw = cv2.copyMakeBorder(fw, b, b, b, b, cv2.BORDER_CONSTANT, value=0)
    r1 = np.rint(vis_pts).astype(np.int64)
    r1[:, 0] = np.clip(r1[:, 0], 0, w1 - 1)
    r1[:, 1] = np.clip(r1[:, 1], 0, h1 - 1)
    n = 2 * radius + 1
    surf = np.full((k, n, n), -1.0, np.float32)
    hp, rr = half_patch, half_patch + radius
    for i in range(k):
        x, y = r1[i] + b
        tpl = f1[y - hp : y + hp + 1, x - hp : x + hp + 1]
        reg = fw[y - rr : y + rr + 1, x - rr : x + rr + 1]
        if np.any(tpl) and np.any(reg):
            surf[i] = cv2.matchTemplate(reg, tpl, cv2.TM_CCORR_NORMED)
    return surf


def peak_stats(surf: np.ndarray, radius: int) -> dict[str, np.ndarray]:
    """Peak of each surface within +-``radius`` of its centre and its ambiguity.

    Args:
        surf: float (K, n, n) correlation surfaces (:func:`warped_surfaces`), n odd.
        radius: search radius (<= (n - 1) / 2).

    Returns:
        dict of (K,) arrays: ``dx``, ``dy`` (sub-pixel shift of the peak), ``peak``
        (its correlation), ``inner`` (bool: not on the border of the search window),
        ``ratio`` (the highest other local maximum at least 3 px from the peak, over the
        whole surface, divided by the peak; 0 when there is none), ``sharpness`` (peak
        minus the highest value on the ring at 2 px).
    """
    surf = np.asarray(surf, np.float32)
    k, n, _ = surf.shape
    c = (n - 1) // 2
    if not 1 <= radius <= c:
        raise ValueError(f"peak_stats: radius must be in [1, {c}], got {radius}")
    sub = surf[:, c - radius : c + radius + 1, c - radius : c + radius + 1]
    dx, dy, peak, inner, bx, by = _subpixel_peaks(sub)
    # local maxima of the whole surface (3 x 3, borders padded low)
    pad = np.pad(surf, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    neigh = np.max(np.stack([pad[:, 1 + oy : 1 + oy + n, 1 + ox : 1 + ox + n]
                             for oy in (-1, 0, 1) for ox in (-1, 0, 1)
                             if (oy, ox) != (0, 0)]), axis=0)
    is_max = surf >= neigh
    py, px = by + c - radius, bx + c - radius  # peak in surface coordinates
    yy, xx = np.mgrid[0:n, 0:n]
    cheb = np.maximum(np.abs(yy[None] - py[:, None, None]), np.abs(xx[None] - px[:, None, None]))
    other = np.where(is_max & (cheb >= 3), surf, -np.inf).reshape(k, -1).max(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isfinite(other) & (peak > 0), other / np.maximum(peak, 1e-6), 0.0)
    ring = np.where(cheb == 2, surf, -np.inf).reshape(k, -1).max(1)
    sharp = np.where(np.isfinite(ring), peak - ring, 0.0)
    return {"dx": dx.astype(np.float64), "dy": dy.astype(np.float64), "peak": peak,
            "inner": inner, "ratio": np.maximum(ratio, 0.0), "sharpness": sharp}


def remeasure_controls(
    ir: np.ndarray, vis: np.ndarray, vis_pts: np.ndarray, bmap: np.ndarray,
    conf: RemeasureConfig, smoothing: float = 1.0, norm_sigma: float = 4.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-measure controls with a larger window after a warp (module docstring).

    Args:
        ir, vis: float32 grey working images.
        vis_pts: float (K, 2) visible control points (working px).
        bmap: float32 (H_vis, W_vis, 2) backward map visible -> infrared (the warp).
        conf: window, search radius and ambiguity tests (``conf.half_patch`` > 0).
        smoothing, norm_sigma: orientation field options (``DenseConfig``).

    Returns:
        (visible float32 (K, 2): vis_pts rounded to the pixel (the window centres),
        infrared float32 (K, 2): bmap at the peak, ok bool (K,): the peak is inside the
        search window, unambiguous, at least ``min_score``, and the point inside the map).

    Raises:
        ValueError: ``conf.half_patch`` is 0.
    """
    if conf.half_patch <= 0:
        raise ValueError("remeasure_controls: conf.half_patch must be > 0 (0 = off)")
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    h1, w1 = vis.shape[:2]
    surf = warped_surfaces(ir, vis, vis_pts, bmap, conf.half_patch, conf.ambiguity_radius,
                           smoothing, norm_sigma)
    st = peak_stats(surf, conf.radius)
    q = np.stack([np.rint(vis_pts[:, 0]) + st["dx"], np.rint(vis_pts[:, 1]) + st["dy"]], 1)
    ok = st["inner"] & (st["peak"] >= conf.min_score)
    if conf.max_peak_ratio < 1.0:
        ok &= st["ratio"] <= conf.max_peak_ratio
    if conf.min_sharpness > 0:
        ok &= st["sharpness"] >= conf.min_sharpness
    ok &= (q[:, 0] >= 0) & (q[:, 0] <= w1 - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h1 - 1)
    q = q.astype(np.float32)
    q[:, 0] = np.clip(q[:, 0], 0, w1 - 1)
    q[:, 1] = np.clip(q[:, 1], 0, h1 - 1)
    out = np.stack([cv2.remap(np.ascontiguousarray(bmap[..., c]), q[:, None, 0].copy(),
                              q[:, None, 1].copy(), cv2.INTER_LINEAR)[:, 0] for c in range(2)], 1)
    h0, w0 = ir.shape[:2]
    ok &= (out[:, 0] >= 0) & (out[:, 0] <= w0 - 1) & (out[:, 1] >= 0) & (out[:, 1] <= h0 - 1)
    return np.rint(vis_pts).astype(np.float32), out.astype(np.float32), ok
