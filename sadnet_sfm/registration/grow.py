"""Seed and grow: whole-image control points grown outward from the accepted ones.

The dense stage (:mod:`sadnet_sfm.registration.dense`) samples only near the grid inliers,
so on a whole image much of the visible frame lies far from any control point and the fit
extrapolates there. :func:`grow_controls` extends the accepted controls ring by ring: each
round fits a TPS of the current controls, warps the infrared image onto the visible one
with it, and re-measures visible sample points within ``step_px`` of an accepted control
(a short extrapolation of the current warp, so a small search window suffices) by
orientation correlation with a large window. A grown control is accepted only when its
peak is inside the search window, unambiguous (no second local maximum nearly as high,
clearly above its ring at 2 px: :func:`sadnet_sfm.registration.dense.peak_stats`) and
forward / backward consistent (the warped infrared window, correlated back against the
visible image, lands within ``backward_tol_px`` of the visible point). Rounds stop when no
candidate is accepted, after ``rounds``, or when the pixels farther than ``far_px`` from
any control are fewer than ``stop_far_fraction`` of the visible sROI.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from sadnet_sfm.matching.fine import orientation_field
from sadnet_sfm.registration.dense import _subpixel_peaks, peak_stats
from sadnet_sfm.registration.select import subsample_controls
from sadnet_sfm.registration.tps import fit_tps

logger = logging.getLogger("sadnet_sfm")

__all__ = ["GrowConfig", "grow_controls", "far_fraction"]


@dataclass(frozen=True)
class GrowConfig:
    """Options of :func:`grow_controls` (whole-image configuration).

    Attributes:
        rounds: at most this many growth rounds; 0 = off.
        step_px: candidates lie within this distance (working px) of an accepted control.
        stride: candidate spacing on the visible grid (working px).
        half_patch: correlation window half side (working px).
        radius: search radius (px) around the warped position; a peak on its border fails.
        ambiguity_radius: radius (px, >= ``radius`` + 3) of the surface searched for a
            second local maximum.
        max_peak_ratio: a candidate fails when its second local maximum exceeds this
            fraction of the peak.
        min_sharpness: a candidate fails when its peak exceeds the highest value on the
            ring at 2 px by less than this.
        min_score: minimum peak correlation.
        backward_tol_px: the backward correlation must land within this distance (px) of
            the visible point (0 = no backward test).
        max_tries: a candidate that fails is measured again in up to this many later
            rounds (its prediction improves as neighbours are accepted); 1 = once.
        trust_grown: the whole-image ``"auto"`` transform fits its homography gate on the
            dense-stage controls only and keeps every grown control (they passed the
            acceptance test; a gate fitted on controls spread over a bent warp can lock onto
            a wrong plane); False = the gate applies to all controls.
        far_px, stop_far_fraction: stop when the share of the visible sROI farther than
            ``far_px`` from any control is below ``stop_far_fraction``.
        noise_std_px: per-axis noise (working px) of a control end for the UBRE choice of
            each round's TPS.
        max_points: each round's TPS is fitted on at most this many controls.
        grid_step: the TPS is evaluated every this many px (bilinear in between).
    """

    rounds: int = 0
    step_px: float = 12.0
    stride: int = 4
    half_patch: int = 32
    radius: int = 3
    ambiguity_radius: int = 8
    max_peak_ratio: float = 0.8
    min_sharpness: float = 0.02
    min_score: float = 0.0
    backward_tol_px: float = 1.0
    max_tries: int = 3
    trust_grown: bool = False
    far_px: float = 40.0
    stop_far_fraction: float = 0.02
    noise_std_px: float = 4.0
    max_points: int = 400
    grid_step: int = 4

    def __post_init__(self) -> None:
        if (self.rounds < 0 or self.stride < 1 or self.half_patch < 2 or self.radius < 1
                or self.max_tries < 1):
            raise ValueError(f"GrowConfig: rounds must be >= 0, stride >= 1, half_patch >= 2, "
                             f"radius >= 1 and max_tries >= 1; got {self.rounds}, "
                             f"{self.stride}, {self.half_patch}, {self.radius}, "
                             f"{self.max_tries}")
        if self.ambiguity_radius < self.radius + 3:
            raise ValueError(f"GrowConfig: ambiguity_radius must be >= radius + 3, got "
                             f"{self.ambiguity_radius} with radius {self.radius}")
        if not (self.step_px > 0 and 0 < self.max_peak_ratio <= 1.0 and self.min_sharpness >= 0
                and self.backward_tol_px >= 0 and self.far_px > 0
                and 0 <= self.stop_far_fraction < 1 and self.noise_std_px > 0
                and self.max_points >= 3 and self.grid_step >= 1):
            raise ValueError(f"GrowConfig: bad values (step_px > 0, max_peak_ratio in (0, 1], "
                             f"min_sharpness >= 0, backward_tol_px >= 0, far_px > 0, "
                             f"stop_far_fraction in [0, 1), noise_std_px > 0, max_points "
                             f">= 3, grid_step >= 1): {self}")


def _distance_to(pts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """float (H, W) distance (px) of every pixel to the nearest of the float (N, 2) points."""
    from scipy.ndimage import distance_transform_edt

    h, w = shape
    seed = np.ones((h, w), bool)
    xi = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
    yi = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
    seed[yi, xi] = False
    return distance_transform_edt(seed)


def far_fraction(pts: np.ndarray, mask: np.ndarray, far_px: float) -> float:
    """Share of the bool (H, W) ``mask`` farther than ``far_px`` from every float (N, 2)
    point (1.0 without points)."""
    if len(pts) == 0 or not mask.any():
        return 1.0
    return float((_distance_to(np.asarray(pts, np.float64), mask.shape)[mask] > far_px).mean())


def _surfaces(f_tpl: np.ndarray, f_reg: np.ndarray, pts: np.ndarray, half_patch: int,
              radius: int) -> np.ndarray:
    """float32 (K, 2 radius + 1, 2 radius + 1) normalised correlation of the windows of
    field ``f_tpl`` at the integer points ``pts`` (K, 2) with ``f_reg`` shifted by up to
    +-radius; both (H, W, 2) float32 fields of the same size, ``f_tpl`` reflected and
    ``f_reg`` zero outside; -1 where a window is empty."""
    h, w = f_tpl.shape[:2]
    b = half_patch + radius + 1
    ft = cv2.copyMakeBorder(f_tpl, b, b, b, b, cv2.BORDER_REFLECT)
    fr = cv2.copyMakeBorder(f_reg, b, b, b, b, cv2.BORDER_CONSTANT, value=0)
    r = np.asarray(pts, np.int64)
    r = np.stack([np.clip(r[:, 0], 0, w - 1), np.clip(r[:, 1], 0, h - 1)], 1)
    n = 2 * radius + 1
    surf = np.full((len(r), n, n), -1.0, np.float32)
    hp, rr = half_patch, half_patch + radius
    for i in range(len(r)):
        x, y = r[i] + b
        tpl = ft[y - hp : y + hp + 1, x - hp : x + hp + 1]
        reg = fr[y - rr : y + rr + 1, x - rr : x + rr + 1]
        if np.any(tpl) and np.any(reg):
            surf[i] = cv2.matchTemplate(reg, tpl, cv2.TM_CCORR_NORMED)
    return surf


def _sample(bmap: np.ndarray, q: np.ndarray) -> np.ndarray:
    """float32 (K, 2): the (H, W, 2) map bilinearly at the float points q (K, 2)."""
    q = q.astype(np.float32)
    return np.stack([cv2.remap(np.ascontiguousarray(bmap[..., c]), q[:, None, 0].copy(),
                               q[:, None, 1].copy(), cv2.INTER_LINEAR)[:, 0]
                     for c in range(2)], 1)


def _candidates(vis_pts: np.ndarray, mask: np.ndarray, tries: np.ndarray,
                conf: GrowConfig) -> np.ndarray:
    """int (M, 2) grid points of ``mask`` tried fewer than ``max_tries`` times, within
    ``step_px`` of a control and not within stride / 2 of one."""
    h, w = mask.shape
    off = conf.stride // 2
    ys, xs = np.mgrid[off:h:conf.stride, off:w:conf.stride]
    dist = _distance_to(vis_pts, (h, w))[ys, xs]
    ok = mask[ys, xs] & (tries[ys, xs] < conf.max_tries)
    ok &= (dist <= conf.step_px) & (dist > conf.stride / 2)
    return np.stack([xs[ok], ys[ok]], 1)


def _measure(f_vis: np.ndarray, ir: np.ndarray, cand: np.ndarray, bmap: np.ndarray,
             conf: GrowConfig, smoothing: float, norm_sigma: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """(infrared float32 (M, 2), accepted bool (M,)) of the candidates after the warp."""
    h1, w1 = f_vis.shape[:2]
    warped = cv2.remap(np.asarray(ir, np.float32), np.ascontiguousarray(bmap[..., 0]),
                       np.ascontiguousarray(bmap[..., 1]), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = cv2.remap(np.ones(ir.shape[:2], np.float32), np.ascontiguousarray(bmap[..., 0]),
                       np.ascontiguousarray(bmap[..., 1]), cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    f_w = orientation_field(warped, smoothing, norm_sigma) * inside[..., None]
    st = peak_stats(_surfaces(f_vis, f_w, cand, conf.half_patch, conf.ambiguity_radius),
                    conf.radius)
    q = cand + np.stack([st["dx"], st["dy"]], 1)
    ok = st["inner"] & (st["peak"] >= conf.min_score)
    ok &= (st["ratio"] <= conf.max_peak_ratio) & (st["sharpness"] >= conf.min_sharpness)
    ok &= (q[:, 0] >= 0) & (q[:, 0] <= w1 - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h1 - 1)
    if conf.backward_tol_px > 0 and ok.any():
        idx = np.flatnonzero(ok)
        back_at = np.rint(q[idx])
        # the warped window at the match, searched in the visible field (borders swapped)
        sb = _surfaces(f_w, f_vis, back_at, conf.half_patch, conf.radius)
        bdx, bdy, _, b_inner, _, _ = _subpixel_peaks(sb)
        back = back_at + np.stack([bdx, bdy], 1)
        bad = ~b_inner | (np.linalg.norm(back - cand[idx], axis=1) > conf.backward_tol_px)
        ok[idx[bad]] = False
    q = np.stack([np.clip(q[:, 0], 0, w1 - 1), np.clip(q[:, 1], 0, h1 - 1)], 1)
    out = _sample(bmap, q)
    h0, w0 = ir.shape[:2]
    ok &= (out[:, 0] >= 0) & (out[:, 0] <= w0 - 1) & (out[:, 1] >= 0) & (out[:, 1] <= h0 - 1)
    return out.astype(np.float32), ok


def grow_controls(
    ir: np.ndarray, vis: np.ndarray, vis_mask: np.ndarray, vis_pts: np.ndarray,
    ir_pts: np.ndarray, conf: GrowConfig, smoothing: float = 1.0, norm_sigma: float = 4.0,
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Grow the control points outward from the accepted ones (module docstring).

    Args:
        ir, vis: float32 grey working images (H0, W0), (H1, W1).
        vis_mask: bool (H1, W1) visible sROI (candidates only inside it).
        vis_pts, ir_pts: float (N, 2) accepted controls (visible, infrared), working px.
        conf: options (``conf.rounds`` == 0: the input is returned).
        smoothing, norm_sigma: orientation field options (``DenseConfig``).

    Returns:
        (vis float32 (N + G, 2), ir float32 (N + G, 2), info): the input controls followed
        by the G grown ones; info: ``rounds`` run, ``grown`` (G), ``tried`` candidates,
        ``far_before`` / ``far_after`` (share of the sROI farther than ``far_px`` from any
        control).

    Raises:
        ValueError: a degenerate TPS (e.g. fewer than 3 or collinear controls).
    """
    cv = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    ci = np.asarray(ir_pts, np.float64).reshape(-1, 2)
    info = {"rounds": 0, "grown": 0, "tried": 0,
            "far_before": far_fraction(cv, vis_mask, conf.far_px)}
    info["far_after"] = info["far_before"]
    if conf.rounds == 0 or len(cv) < 3:
        return cv.astype(np.float32), ci.astype(np.float32), info
    h1, w1 = vis.shape[:2]
    f_vis = orientation_field(vis, smoothing, norm_sigma)
    tries = np.zeros((h1, w1), np.int32)
    n0 = len(cv)
    for _ in range(conf.rounds):
        if info["far_after"] < conf.stop_far_fraction:
            break
        cand = _candidates(cv, vis_mask, tries, conf)
        if len(cand) == 0:
            break
        tries[cand[:, 1], cand[:, 0]] += 1
        tps = fit_tps(*subsample_controls(cv, ci, conf.max_points), reg="ubre",
                      noise_std=conf.noise_std_px)
        bmap = tps.grid(h1, w1, step=conf.grid_step).astype(np.float32)
        new_ir, ok = _measure(f_vis, ir, cand.astype(np.float64), bmap, conf, smoothing,
                              norm_sigma)
        info["rounds"] += 1
        info["tried"] += len(cand)
        if not ok.any():
            break
        cv = np.concatenate([cv, cand[ok].astype(np.float64)])
        ci = np.concatenate([ci, new_ir[ok].astype(np.float64)])
        info["far_after"] = far_fraction(cv, vis_mask, conf.far_px)
    info["grown"] = len(cv) - n0
    logger.debug("grew %d controls in %d rounds (%d tried); far share %.2f -> %.2f",
                 info["grown"], info["rounds"], info["tried"], info["far_before"],
                 info["far_after"])
    return cv.astype(np.float32), ci.astype(np.float32), info
