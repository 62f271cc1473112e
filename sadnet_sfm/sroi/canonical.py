"""Canonical in-plane rotation and scale of each view (rotation- / scale-invariant sROI grid).

The sROI grid, its RootSIFT descriptor (fixed patch, upright) and HOL (rings tied to the
image axes) are neither rotation- nor scale-invariant. This stage makes them so per image:

1. :func:`coarse_features`: OpenCV SIFT (scale space + orientation) on the mask's bounding
   box, resized to ``long_side`` px, a few hundred points per image;
2. :func:`pair_similarities`: mutual nearest neighbours + Lowe ratio for every image pair,
   the matches whose SIFT orientation difference agrees with the pair's mode, then a
   RANSAC similarity (``cv2.estimateAffinePartial2D``): relative in-plane angle
   ``theta_ij`` and scale ``s_ij`` (x_j ~ s_ij R(theta_ij) x_i + t) with its inlier count;
3. :func:`average_similarities`: rotation and log-scale averaging on the pair graph ->
   each image's canonical angle ``phi_i`` and scale ``sigma_i`` >= 1, the gauge chosen so
   that most images are at (0, 1), angles snapped to multiples of 90 deg within
   ``snap_deg``, and the identity kept wherever the pairs do not need a turn (views from
   above on a hemisphere have no globally consistent in-plane angle, so only local
   agreement is sought; an upright set with nothing to turn is left exactly as it is);
4. :func:`canonical_warp`: each image whose similarity is not the identity is warped
   (image and mask) into its canonical frame, where the grid, descriptors and HOL are
   computed; :func:`to_source` maps those keypoints back;
5. :func:`pair_frames`: a pair whose two canonical frames still differ by more than the
   matcher tolerates (a view turned among upright ones in a set left upright, views from
   above whose apparent angles disagree) is matched once more with one of its images
   described in the frame that pair's own similarity asks for; that image's keypoints
   in that frame are added to its keypoints, so every pair keeps today's matches.

Conventions: pixel centres at integer coordinates (OpenCV's, ours); angles in degrees,
positive = clockwise on screen (image y points down), as ``cv2.getRotationMatrix2D`` with a
negative angle.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from sadnet_sfm.features.sift import detect_rootsift
from sadnet_sfm.sroi.averaging import average_similarities
from sadnet_sfm.sroi.canonical_types import (
    Canonical,
    CanonicalConfig,
    CoarseFeatures,
    PairSimilarity,
    wrap_deg,
)
from sadnet_sfm.utils import torch_threads

__all__ = [
    "CanonicalConfig",
    "CoarseFeatures",
    "PairSimilarity",
    "Canonical",
    "coarse_features",
    "pair_similarities",
    "average_similarities",
    "canonical_warp",
    "to_source",
    "similarity_matrix",
    "PairFrame",
    "pair_frames",
]

logger = logging.getLogger("sadnet_sfm")


def coarse_features(grey: np.ndarray, mask: np.ndarray,
                    conf: CanonicalConfig = CanonicalConfig()) -> CoarseFeatures:
    """SIFT points with orientation inside the mask, on its bounding box at ``long_side`` px.

    Args:
        grey: float32 (H, W) in [0, 1] or uint8 (H, W); mask: bool (H, W).

    Returns:
        :class:`CoarseFeatures` in ``grey``'s pixels (empty for an empty mask).
    """
    if grey.shape != mask.shape or grey.ndim != 2:
        raise ValueError(f"grey {grey.shape} and mask {mask.shape} must be the same (H, W)")
    empty = CoarseFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), 0.0)
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return empty
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    long_side = float(max(r1 - r0, c1 - c0))
    f = conf.long_side / long_side
    img = grey[r0:r1, c0:c1]
    if img.dtype != np.uint8:
        img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    size = (max(1, round((c1 - c0) * f)), max(1, round((r1 - r0) * f)))
    interp = cv2.INTER_AREA if f < 1.0 else cv2.INTER_LINEAR
    img = cv2.resize(img, size, interpolation=interp)
    m = cv2.resize(mask[r0:r1, c0:c1].astype(np.uint8) * 255, size,
                   interpolation=cv2.INTER_NEAREST)
    found = detect_rootsift(img, m > 0, conf.max_features, min_keypoints=2)
    if len(found.keypoints) == 0:
        return empty
    xy = found.keypoints
    # crop pixel (centres at integers) -> image pixel
    fx, fy = size[0] / (c1 - c0), size[1] / (r1 - r0)
    xy = np.stack([(xy[:, 0] + 0.5) / fx - 0.5 + c0, (xy[:, 1] + 0.5) / fy - 0.5 + r0], 1)
    return CoarseFeatures(xy.astype(np.float32), found.descriptors, long_side, found.angles)


def _mutual_ratio_batch(d0: torch.Tensor, others: torch.Tensor, sizes: torch.Tensor,
                        ratio: float) -> torch.Tensor:
    """Matches of d0 (K0, D) against each of others (P, K, D) (zero rows beyond each set's
    size ``sizes`` (P,)): mutual NN + Lowe ratio on the L2 distance of the unit (RootSIFT,
    non-negative) descriptors; returns (P, K0) index into each other set, -1 where none."""
    p, k, dim = others.shape
    s = (d0 @ others.reshape(p * k, dim).T).view(d0.shape[0], p, k)  # (K0, P, K)
    top = torch.topk(s, 2, dim=2)
    best, arg = top.values[..., 0], top.indices[..., 0]  # (K0, P)
    # padding columns score 0, below any real RootSIFT pair (cosine of >= 0 vectors)
    second = top.values[..., 1]
    ok = (best > 0) & (arg < sizes[None, :])
    ok &= (2.0 - 2.0 * best) < ratio**2 * (2.0 - 2.0 * second)  # d1 < ratio * d2, squared
    back = s.argmax(dim=0)  # (P, K): best row of each column
    rows = torch.arange(d0.shape[0])[:, None]
    ok &= back.gather(1, arg.T).T == rows
    return torch.where(ok, arg, torch.full_like(arg, -1)).T


def pair_similarities(feats: list[CoarseFeatures],
                      conf: CanonicalConfig = CanonicalConfig()) -> list[PairSimilarity]:
    """RANSAC similarity of every pair of images with at least ``min_inliers`` inliers.

    Args:
        feats: coarse features of N images.

    Returns:
        one :class:`PairSimilarity` (i < j) per verified pair.
    """
    n = len(feats)
    k = max((len(f.keypoints) for f in feats), default=0)
    if n < 2 or k < 2:
        return []
    desc = torch.zeros((n, k, 128))
    sizes = torch.tensor([len(f.keypoints) for f in feats])
    for a, f in enumerate(feats):
        desc[a, : len(f.keypoints)] = torch.from_numpy(f.descriptors)
    out = []
    with torch.no_grad(), torch_threads(1):
        for i in range(n - 1):
            fi = feats[i]
            if len(fi.keypoints) < conf.min_inliers:
                continue
            nn = _mutual_ratio_batch(desc[i, : len(fi.keypoints)], desc[i + 1:], sizes[i + 1:],
                                     conf.ratio).numpy()
            for p, j in enumerate(range(i + 1, n)):
                sel = np.flatnonzero(nn[p] >= 0)
                if len(sel) < conf.min_inliers:
                    continue
                fj = feats[j]
                if conf.orientation_vote and fi.angles is not None and fj.angles is not None:
                    sel = _orientation_consistent(fi.angles[sel], fj.angles[nn[p][sel]], sel)
                    if len(sel) < conf.min_inliers:
                        continue
                sim = _fit_similarity(fi.keypoints[sel], fj.keypoints[nn[p][sel]],
                                      conf.ransac_px * fi.size / conf.long_side)
                if sim is not None and sim[2] >= conf.min_inliers:
                    out.append(PairSimilarity(i, j, sim[0], sim[1], sim[2]))
    return out


def _orientation_consistent(a0: np.ndarray, a1: np.ndarray, sel: np.ndarray,
                            window_deg: float = 20.0) -> np.ndarray:
    """The matches (``sel``) whose SIFT orientation difference a1 - a0 lies within
    ``window_deg`` of the mode (the 10-deg bin with the most matches within the window)."""
    d = np.asarray(a1, np.float64) - np.asarray(a0, np.float64)
    centres = np.arange(0.0, 360.0, 10.0)
    close = np.abs(wrap_deg(d[None, :] - centres[:, None])) < window_deg
    best = int(np.argmax(close.sum(1)))
    keep = close[best]
    return sel[keep]


def _fit_similarity(src: np.ndarray, dst: np.ndarray,
                    threshold: float) -> tuple[float, float, int] | None:
    """(angle deg, scale, inliers) of the RANSAC similarity dst ~ s R src + t, or None."""
    M, inl = cv2.estimateAffinePartial2D(src.astype(np.float32), dst.astype(np.float32),
                                         method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                         maxIters=1000, confidence=0.99, refineIters=5)
    if M is None or inl is None:
        return None
    scale = math.hypot(M[0, 0], M[1, 0])
    if not scale > 0:
        return None
    return math.degrees(math.atan2(M[1, 0], M[0, 0])), scale, int(inl.sum())


def similarity_matrix(angle_deg: float, scale: float) -> np.ndarray:
    """2 x 2 linear part s R(angle) (image axes, y down: positive = clockwise on screen)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    if angle_deg % 90.0 == 0.0:  # exact for the pixel permutations
        c, s = round(c), round(s)
    return scale * np.array([[c, -s], [s, c]])


def canonical_warp(grey: np.ndarray, mask: np.ndarray, canon: Canonical,
                   conf: CanonicalConfig = CanonicalConfig(),
                   max_side: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp an image and its mask into the canonical frame of ``canon``.

    The canvas covers the (transformed) bounding box of the mask plus ``margin_px``; a
    rotation by a multiple of 90 deg at scale 1 is an exact pixel permutation (nearest
    sampling), any other similarity samples the image bilinearly and the mask by nearest
    neighbour.

    Args:
        grey: float32 (H, W); mask: bool (H, W).
        max_side: the canvas's long side is kept <= this (the scale is reduced to fit).

    Returns:
        (grey float32 (H', W'), mask bool (H', W'), M float64 (2, 3)) with M mapping source
        pixels (centres at integers) to canvas pixels.
    """
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        rows, cols = np.array([0, grey.shape[0] - 1]), np.array([0, grey.shape[1] - 1])
    scale = canon.scale
    lin = similarity_matrix(canon.angle_deg, scale)
    corners = np.array([[cols.min(), rows.min()], [cols.max(), rows.min()],
                        [cols.min(), rows.max()], [cols.max(), rows.max()]], np.float64)
    t = corners @ lin.T
    lo, hi = t.min(0) - conf.margin_px, t.max(0) + conf.margin_px
    if max_side is not None and (hi - lo).max() + 1 > max_side:
        scale *= (max_side - 1) / ((hi - lo).max())
        lin = similarity_matrix(canon.angle_deg, scale)
        t = corners @ lin.T
        lo, hi = t.min(0) - conf.margin_px, t.max(0) + conf.margin_px
    exact = scale == 1.0 and canon.angle_deg % 90.0 == 0.0
    lo = np.floor(lo)
    size = (int(np.ceil(hi[0] - lo[0])) + 1, int(np.ceil(hi[1] - lo[1])) + 1)
    M = np.concatenate([lin, -lo[:, None]], axis=1)
    interp = cv2.INTER_NEAREST if exact else cv2.INTER_LINEAR
    out = cv2.warpAffine(np.asarray(grey, np.float32), M, size, flags=interp,
                         borderMode=cv2.BORDER_REPLICATE)
    m = cv2.warpAffine(mask.astype(np.uint8), M, size, flags=cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, m.astype(bool), M


def to_source(keypoints: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Canvas keypoints (N, 2) -> source pixels through the inverse of M (2, 3); float32."""
    lin, t = M[:, :2], M[:, 2]
    src = (np.asarray(keypoints, np.float64) - t) @ np.linalg.inv(lin).T
    return src.astype(np.float32)


@dataclass(frozen=True)
class PairFrame:
    """Pair (i, j) is matched once more with image ``image`` (i or j) in ``frame``."""

    i: int
    j: int
    image: int
    frame: Canonical


def pair_frames(edges: list[PairSimilarity], canon: list[Canonical],
                conf: CanonicalConfig = CanonicalConfig()) -> list[PairFrame]:
    """Extra frames for the pairs the canonical frames leave apart.

    For a pair whose residual between the two canonical frames (angle
    ``phi_j + theta_ij - phi_i``, log scale likewise) exceeds ``tolerance_deg`` or
    ``tolerance_scale``, one image is described again in the frame that makes the pair
    consistent with the other's canonical frame: the image more of whose pair weight
    (inliers) disagrees with its canonical frame (ties: j). So a view turned among upright
    neighbours is the one described again, and its extra keypoints meet the neighbours'
    own, which the tracks of the model are made of. Angles are rounded to
    ``pair_step_deg``, scales to powers of ``pair_step_scale`` in [1 / ``max_scale``,
    ``max_scale``] (an extra frame may reduce: the view keeps its own keypoints).

    Args:
        edges: pair similarities of the images; canon: their canonical frames.

    Returns:
        one :class:`PairFrame` per pair that needs one (none when ``conf.pair_frames`` is off).
    """
    if not conf.pair_frames or not edges:
        return []
    n = len(canon)
    step_l = math.log(conf.pair_step_scale)
    max_l = math.log(conf.max_scale)
    tol_l = math.log(conf.tolerance_scale)
    apart = []
    total = np.zeros(n)
    odd = np.zeros(n)
    for e in edges:
        ci, cj = canon[e.i], canon[e.j]
        r = float(wrap_deg(cj.angle_deg + e.angle_deg - ci.angle_deg))
        rl = math.log(cj.scale) + math.log(e.scale) - math.log(ci.scale)
        total[[e.i, e.j]] += e.num_inliers
        if abs(r) >= conf.tolerance_deg or abs(rl) >= tol_l:
            odd[[e.i, e.j]] += e.num_inliers
            apart.append(e)
    share = odd / np.maximum(total, 1.0)
    out = []
    for e in apart:
        ci, cj = canon[e.i], canon[e.j]
        ls = math.log(e.scale)
        if share[e.i] > share[e.j]:  # image i in the frame consistent with j's
            image, ang, la = e.i, cj.angle_deg + e.angle_deg, math.log(cj.scale) + ls
        else:  # image j in the frame consistent with i's
            image, ang, la = e.j, ci.angle_deg - e.angle_deg, math.log(ci.scale) - ls
        ang = float(wrap_deg(conf.pair_step_deg * round(ang / conf.pair_step_deg)))
        la = step_l * round(min(max(la, -max_l), max_l) / step_l)
        if abs(la) < math.log(conf.snap_scale):
            la = 0.0
        frame = Canonical(ang if ang % 360.0 else 0.0, math.exp(la) if la else 1.0)
        own = canon[image]
        if (abs(wrap_deg(frame.angle_deg - own.angle_deg)) < 0.5 * conf.pair_step_deg
                and abs(la - math.log(own.scale)) < 0.5 * step_l):
            continue  # its own frame is as close as a new one would be
        out.append(PairFrame(e.i, e.j, image, frame))
    return out
