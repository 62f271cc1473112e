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


@dataclass(frozen=True)
class CanonicalConfig:
    """Options of the canonical rotation / scale stage.

    Attributes:
        long_side: the mask's bounding box is resized to this long side (px) for the coarse
            SIFT pass.
        max_features: SIFT points per image in the coarse pass.
        ratio: Lowe ratio of the coarse matches.
        ransac_px: RANSAC threshold of the similarity, px of the ``long_side`` crop (loose:
            between views of a 3-D object a similarity is only an approximation).
        min_inliers: a pair's similarity enters the averaging with at least this many inliers.
        snap_deg: a canonical angle within this of a multiple of 90 deg is set to it (0 deg:
            no warp; 90, 180, 270: an exact pixel permutation). The upright grid matcher
            tolerates such a residual rotation.
        snap_scale: a canonical scale within this factor of 1 is set to 1. Canonical scales
            are never below 1 (a view is enlarged, never reduced).
        tolerance_deg, tolerance_scale: a pair's residual rotation / scale between the two
            canonical frames that the grid matcher tolerates; an image keeps the identity
            while that agrees with more of its pairs than its averaged similarity.
        upright_fraction: a set whose pairs disagree with the identity (beyond the
            tolerances) for less than this share of their inliers is taken as upright: no
            view is then turned, and only single views most of whose pairs disagree are
            rescaled. A set with fewer rotated views than that is thus left as it is.
        max_scale: canonical scales are clipped to [1, max_scale].
        orientation_vote: keep only the matches whose SIFT orientation difference agrees
            (within 20 deg) with the pair's most common one before the RANSAC similarity.
        margin_px: the warped canvas covers the mask's bounding box plus this margin (px of
            the warped image; the descriptor patch is 32 px).
        pair_frames: match the pairs whose canonical frames disagree beyond the tolerances
            once more in the frame their own similarity gives (:func:`pair_frames`).
        pair_step_deg, pair_step_scale: those frames' angles are rounded to multiples of
            ``pair_step_deg`` and their scales to powers of ``pair_step_scale``, so that
            the pairs of one view share its extra frames.
    """

    long_side: int = 256
    max_features: int = 300
    ratio: float = 0.85
    ransac_px: float = 20.0
    min_inliers: int = 12
    snap_deg: float = 20.0
    snap_scale: float = 1.3
    tolerance_deg: float = 20.0
    tolerance_scale: float = 1.3
    upright_fraction: float = 0.25
    max_scale: float = 3.0
    margin_px: int = 24
    orientation_vote: bool = True
    pair_frames: bool = True
    pair_step_deg: float = 15.0
    pair_step_scale: float = 2.0**0.25

    def __post_init__(self) -> None:
        if self.long_side < 64 or self.max_features < 8:
            raise ValueError(f"CanonicalConfig: long_side >= 64 and max_features >= 8, got "
                             f"{self.long_side}, {self.max_features}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"CanonicalConfig.ratio must be in (0, 1], got {self.ratio}")
        if not 0.0 <= self.snap_deg < 45.0:
            raise ValueError(f"CanonicalConfig.snap_deg must be in [0, 45), got {self.snap_deg}")
        if self.snap_scale < 1.0 or self.max_scale < 1.0:
            raise ValueError("CanonicalConfig: snap_scale and max_scale must be >= 1, got "
                             f"{self.snap_scale}, {self.max_scale}")
        if self.min_inliers < 3:
            raise ValueError(f"CanonicalConfig.min_inliers must be >= 3, got {self.min_inliers}")
        if not 0.0 < self.pair_step_deg <= 2.0 * self.tolerance_deg or self.pair_step_scale <= 1.0:
            raise ValueError("CanonicalConfig: pair_step_deg must be in (0, 2 tolerance_deg] and "
                             f"pair_step_scale > 1, got {self.pair_step_deg}, "
                             f"{self.pair_step_scale}")


@dataclass
class CoarseFeatures:
    """Coarse SIFT points of one image, in the pixels of the image given."""

    keypoints: np.ndarray  # float32 (N, 2)
    descriptors: np.ndarray  # float32 (N, 128), L2-normalised RootSIFT
    size: float  # long side (px) of the mask's bounding box
    angles: np.ndarray | None = None  # float32 (N,), SIFT orientation (deg, clockwise)


@dataclass(frozen=True)
class PairSimilarity:
    """x_j ~ scale * R(angle) x_i + t between images i and j (pixels of the images given)."""

    i: int
    j: int
    angle_deg: float
    scale: float
    num_inliers: int


@dataclass(frozen=True)
class Canonical:
    """Canonical similarity of one image: rotate by ``angle_deg``, scale by ``scale``."""

    angle_deg: float = 0.0
    scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.angle_deg == 0.0 and self.scale == 1.0


def _wrap(deg: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) in (-180, 180]."""
    return -((180.0 - np.asarray(deg, np.float64)) % 360.0 - 180.0)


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
    close = np.abs(_wrap(d[None, :] - centres[:, None])) < window_deg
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


def _union_find(n: int):
    """(parent list, find) of a disjoint-set forest over n nodes (path halving)."""
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    return parent, find


def _components(n: int, edges: list[PairSimilarity]) -> np.ndarray:
    """Connected-component label (the smallest member) of each of n nodes."""
    parent, find = _union_find(n)

    for e in edges:
        ri, rj = find(e.i), find(e.j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return np.array([find(a) for a in range(n)])


def _tree_angles(n: int, edges: list[PairSimilarity]) -> np.ndarray:
    """Angles propagated along the maximum spanning forest by inliers (Kruskal)."""
    parent, find = _union_find(n)

    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for e in sorted(edges, key=lambda e: -e.num_inliers):
        ri, rj = find(e.i), find(e.j)
        if ri != rj:
            parent[ri] = rj
            adj[e.i].append((e.j, -e.angle_deg))  # phi_j = phi_i - theta_ij
            adj[e.j].append((e.i, e.angle_deg))  # phi_i = phi_j + theta_ij
    phi = np.zeros(n)
    seen = np.zeros(n, bool)
    for root in range(n):
        if seen[root]:
            continue
        seen[root] = True
        stack = [root]
        while stack:
            a = stack.pop()
            for b, d in adj[a]:
                if not seen[b]:
                    seen[b] = True
                    phi[b] = phi[a] + d
                    stack.append(b)
    return phi


def _greedy_angles(n: int, nbrs: list, comp: np.ndarray, window_deg: float = 15.0
                   ) -> np.ndarray:
    """Angles grown like an incremental reconstruction: from the node with the most pair
    weight, repeatedly place the node whose pairs to the placed ones agree the most (the
    largest inlier weight within ``window_deg`` of a common prediction phi_b + theta), at
    the weighted circular mean of the agreeing predictions. One wrong pair cannot place a
    node on its own."""
    phi = np.zeros(n)
    placed = np.zeros(n, bool)
    total = np.array([sum(e[3] for e in nbrs[a]) for a in range(n)])
    for root in np.unique(comp):
        members = np.flatnonzero(comp == root)
        start = int(members[np.argmax(total[members])])
        placed[start] = True
        while True:
            best = None
            for a in members[~placed[members]]:
                preds = [(phi[b] + th, w) for b, th, _, w in nbrs[a] if placed[b]]
                if not preds:
                    continue
                p = np.array([x for x, _ in preds])
                w = np.array([x for _, x in preds])
                close = np.abs(_wrap(p[:, None] - p[None, :])) < window_deg  # (k, k)
                support = close @ w
                k = int(np.argmax(support))
                if best is None or support[k] > best[0]:
                    sel = close[k]
                    rad = np.radians(_wrap(p[sel] - p[k]))
                    mean = p[k] + math.degrees(math.atan2((w[sel] * np.sin(rad)).sum(),
                                                          (w[sel] * np.cos(rad)).sum()))
                    best = (support[k], int(a), mean)
            if best is None:
                break
            phi[best[1]] = best[2]
            placed[best[1]] = True
    return phi


def _spectral_angles(n: int, edges: list[PairSimilarity], comp: np.ndarray) -> np.ndarray:
    """Leading eigenvector of the normalised Hermitian matrix w_ij exp(i theta_ij) of each
    connected component (spectral synchronisation)."""
    phi = np.zeros(n)
    for root in np.unique(comp):
        idx = np.flatnonzero(comp == root)
        if len(idx) < 2:
            continue
        pos = {int(a): k for k, a in enumerate(idx)}
        H = np.zeros((len(idx), len(idx)), np.complex128)
        for e in edges:
            if e.i in pos:
                z = e.num_inliers * np.exp(1j * math.radians(e.angle_deg))
                H[pos[e.i], pos[e.j]] += z
                H[pos[e.j], pos[e.i]] += np.conj(z)
        d = np.abs(H).sum(1)
        _, vecs = np.linalg.eigh(H / np.sqrt(np.outer(d, d)))
        phi[idx] = np.degrees(np.angle(vecs[:, -1]))
    return phi


def average_similarities(n: int, edges: list[PairSimilarity],
                         conf: CanonicalConfig = CanonicalConfig(),
                         iterations: int = 10) -> list[Canonical]:
    """Canonical (angle, scale) of each of ``n`` images from the pair similarities.

    Warping image i by its canonical similarity A_i = sigma_i R(phi_i) brings every pair to
    A_j M_ij A_i^-1 ~ identity, i.e. phi_i = phi_j + theta_ij and log sigma_i = log sigma_j
    + log s_ij. Angles: three initialisations (greedy growth, maximum spanning tree,
    spectral synchronisation), each refined by inlier-weighted Gauss-Seidel updates that
    ignore pairs whose residual exceeds 45, 30, then 15 deg; the one most pair weight
    agrees with (residual < ``tolerance_deg``) is kept. Log scales: weighted least squares,
    refined the same way. Per connected component the gauge puts the most images within
    ``snap_deg`` of 0 and ``snap_scale`` of 1; angles within ``snap_deg`` of a multiple of
    90 deg are snapped, scales below ``snap_scale`` set to 1 (never below 1); then
    :func:`_keep_identity` decides which views stay unturned. Images without a pair keep
    the identity.

    Returns:
        n :class:`Canonical`.
    """
    comp = _components(n, edges)
    nbrs: list[list[tuple[int, float, float, float]]] = [[] for _ in range(n)]
    for e in edges:
        ls = math.log(e.scale)
        nbrs[e.i].append((e.j, e.angle_deg, ls, float(e.num_inliers)))
        nbrs[e.j].append((e.i, -e.angle_deg, -ls, float(e.num_inliers)))
    # both initialisations, each refined; keep the one more pairs agree with (the tree
    # follows the strongest pairs, the spectral one is not led astray by one wrong pair)
    best = None
    for init in (_greedy_angles(n, nbrs, comp), _tree_angles(n, edges),
                 _spectral_angles(n, edges, comp)):
        cand = _refine(init, nbrs, 1, ((45.0, True), (30.0, True), (15.0, True)), iterations)
        score = _agreeing_weight(cand, edges, conf.tolerance_deg)
        if best is None or score > best[0]:
            best = (score, cand)
    phi = best[1] if best is not None else np.zeros(n)
    logs = _refine(_least_squares_logs(n, edges, comp), nbrs, 2,
                   ((0.5, False), (0.3, False), (0.2, False)), iterations)
    snap_l = math.log(conf.snap_scale)
    for root in np.unique(comp):
        idx = np.flatnonzero(comp == root)
        phi[idx] = _wrap(phi[idx] + _gauge(-phi[idx], phi[idx], conf.snap_deg, True))
        logs[idx] = logs[idx] + _gauge(-logs[idx], logs[idx], snap_l, False)
    max_l = math.log(conf.max_scale)
    ang_b = np.zeros(n)
    log_b = np.zeros(n)
    for a in range(n):
        ang = float(_wrap(phi[a]))
        q = 90.0 * round(ang / 90.0)
        ang_b[a] = float(_wrap(q)) % 360.0 if abs(ang - q) < conf.snap_deg else ang
        # only ever enlarged: a view showing the object larger than its neighbours keeps
        # its detail (and its neighbours are enlarged towards it where they need it)
        la = float(np.clip(logs[a], 0.0, max_l))
        log_b[a] = 0.0 if la < snap_l else la
    ang_out = _keep_identity(ang_b, nbrs, edges, 1, conf.tolerance_deg, True,
                             conf.upright_fraction)
    log_out = _keep_identity(log_b, nbrs, edges, 2, math.log(conf.tolerance_scale), False,
                             conf.upright_fraction)
    return [Canonical(float(_wrap(a)) if a % 360.0 else 0.0, math.exp(la) if la else 1.0)
            for a, la in zip(ang_out, log_out, strict=True)]


def _refine(values: np.ndarray, nbrs: list, col: int, windows: tuple, iterations: int
            ) -> np.ndarray:
    """Inlier-weighted Gauss-Seidel updates of angles (circular) or log scales: each node
    moves to the weighted mean of its neighbours' predictions whose residual is inside
    the window, for each window in turn."""
    x = np.array(values, np.float64)
    arrays = [(np.array([e[0] for e in lst], int), np.array([e[col] for e in lst]),
               np.array([e[3] for e in lst])) if lst else None for lst in nbrs]
    for window, circular in windows:
        for _ in range(iterations):
            for a in range(len(x)):
                if arrays[a] is None:
                    continue
                b, rel, w = arrays[a]
                r = x[b] + rel - x[a]
                if circular:
                    r = _wrap(r)
                ok = np.abs(r) < window
                if not ok.any():
                    continue
                if circular:
                    rad = np.radians(r[ok])
                    x[a] += math.degrees(math.atan2((w[ok] * np.sin(rad)).sum(),
                                                    (w[ok] * np.cos(rad)).sum()))
                else:
                    x[a] += float((w[ok] * r[ok]).sum() / w[ok].sum())
    return x


def _agreeing_weight(phi: np.ndarray, edges: list[PairSimilarity], tol: float) -> float:
    """Inliers of the pairs whose residual phi_j + theta_ij - phi_i is below ``tol``."""
    return float(sum(e.num_inliers for e in edges
                     if abs(_wrap(phi[e.j] + e.angle_deg - phi[e.i])) < tol))


def _least_squares_logs(n: int, edges: list[PairSimilarity], comp: np.ndarray) -> np.ndarray:
    """Weighted least-squares log scales (l_i - l_j = log s_ij), 0 at each component's
    first node."""
    logs = np.zeros(n)
    if not edges:
        return logs
    rows = len(edges) + len(np.unique(comp))
    A = np.zeros((rows, n))
    y = np.zeros(rows)
    for k, e in enumerate(edges):
        w = math.sqrt(e.num_inliers)
        A[k, e.i], A[k, e.j], y[k] = w, -w, w * math.log(e.scale)
    for k, root in enumerate(np.unique(comp)):
        A[len(edges) + k, root] = 1.0
    logs[:] = np.linalg.lstsq(A, y, rcond=None)[0]
    return logs


def _keep_identity(values: np.ndarray, nbrs: list, edges: list[PairSimilarity], col: int,
                   tol: float, circular: bool, upright_fraction: float) -> np.ndarray:
    """Which views keep the identity. When the identity already satisfies all but
    ``upright_fraction`` of the pair weight, the set is upright: no view is turned (views
    from above on a hemisphere, whose apparent angles disagree, keep the features of
    ``orientation="upright"``), and only single views most of whose pairs disagree with
    the identity are rescaled (:func:`_keep_identity_images`); otherwise groups of views
    are turned / rescaled (:func:`_keep_identity_groups`)."""
    if not edges:
        return np.zeros_like(values)
    rel = np.array([e.angle_deg if col == 1 else math.log(e.scale) for e in edges])
    w = np.array([e.num_inliers for e in edges], np.float64)
    r = np.abs(_wrap(rel)) if circular else np.abs(rel)
    if w[r >= tol].sum() < upright_fraction * w.sum():
        if circular:  # an upright set: no view is turned (features as with "upright")
            return np.zeros_like(values)
        return _keep_identity_images(values, nbrs, col, tol, circular)
    return _keep_identity_groups(values, nbrs, col, tol, circular)


def _keep_identity_images(values: np.ndarray, nbrs: list, col: int, tol: float,
                          circular: bool, sweeps: int = 50) -> np.ndarray:
    """Per view, the identity (0) or its averaged value: the identity unless most of its
    pair weight (inliers) disagrees with it (residual >= ``tol``) and the averaged value
    agrees with more, given the neighbours' current choices (iterated conditional modes
    from all-identity)."""
    cur = np.zeros_like(values)
    for _ in range(sweeps):
        changed = False
        for a in range(len(values)):
            if values[a] == 0.0 or not nbrs[a]:
                continue
            b = np.array([e[0] for e in nbrs[a]], int)
            rel = np.array([e[col] for e in nbrs[a]])
            w = np.array([e[3] for e in nbrs[a]])

            def agree(c: float, b=b, rel=rel, w=w) -> float:
                r = cur[b] + rel - c
                r = np.abs(_wrap(r)) if circular else np.abs(r)
                return float(w[r < tol].sum())

            keep = agree(0.0)
            choice = values[a] if keep < 0.5 * w.sum() and agree(values[a]) > keep else 0.0
            if choice != cur[a]:
                cur[a], changed = choice, True
        if not changed:
            break
    return cur


def _keep_identity_groups(values: np.ndarray, nbrs: list, col: int, tol: float,
                          circular: bool, rounds: int = 2) -> np.ndarray:
    """The averaged values, with groups of views set back to the identity (0) where that
    does not cost the majority of their pairs to the other views.

    A group is a connected set of non-identity views (through pairs consistent at their
    averaged values). It keeps its averaged values only if that makes more than half the
    inlier weight of its pairs to views outside the group agree (residual < ``tol``) that
    the identity does not already satisfy. An upright set thus stays unwarped where
    angles drift along chains of views or a wide-baseline pair shows a large apparent
    rotation, while a group of views rotated together (even one linked to the rest by a
    single pair) is turned."""
    n = len(values)
    cur = np.array(values, np.float64)

    def residual(x: np.ndarray, a: int, b: int, rel: float) -> float:
        r = x[b] + rel - x[a]
        return float(abs(_wrap(r)) if circular else abs(r))

    for _ in range(rounds):
        moved = [a for a in range(n) if cur[a] != 0.0]
        group = {a: a for a in moved}

        def find(a: int, group: dict[int, int] = group) -> int:
            while group[a] != a:
                group[a] = group[group[a]]
                a = group[a]
            return a

        for a in moved:
            for b, *rest in nbrs[a]:
                if b in group and residual(cur, a, b, rest[col - 1]) < tol:
                    group[find(a)] = find(b)
        members: dict[int, list[int]] = {}
        for a in moved:
            members.setdefault(find(a), []).append(a)
        changed = False
        for g in members.values():
            inside = set(g)
            ident = cur.copy()
            ident[g] = 0.0
            gain = boundary = 0.0
            for a in g:
                for b, *rest in nbrs[a]:
                    rel, w = rest[col - 1], rest[2]
                    if b in inside:
                        if b > a:  # internal pairs, once
                            gain += w * ((residual(cur, a, b, rel) < tol)
                                         - (residual(ident, a, b, rel) < tol))
                        continue
                    boundary += w
                    gain += w * ((residual(cur, a, b, rel) < tol)
                                 - (residual(ident, a, b, rel) < tol))
            if gain <= 0.5 * boundary:
                cur[g] = 0.0
                changed = True
        if not changed:
            break
    return cur


def _gauge(candidates: np.ndarray, values: np.ndarray, tol: float, circular: bool) -> float:
    """The offset g among ``candidates`` that puts the most ``values + g`` within ``tol`` of
    0 (ties: the smallest sum of |values + g| over those)."""
    best, best_key = 0.0, None
    for g in candidates:
        r = values + g
        r = np.abs(_wrap(r)) if circular else np.abs(r)
        close = r < tol
        key = (int(close.sum()), -float(r[close].sum()))
        if best_key is None or key > best_key:
            best, best_key = float(g), key
    if best_key is not None:  # refine: centre the close ones on 0
        r = values + best
        r = _wrap(r) if circular else r
        close = np.abs(r) < tol
        best -= float(np.median(r[close]))
    return best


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
        r = float(_wrap(cj.angle_deg + e.angle_deg - ci.angle_deg))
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
        ang = float(_wrap(conf.pair_step_deg * round(ang / conf.pair_step_deg)))
        la = step_l * round(min(max(la, -max_l), max_l) / step_l)
        if abs(la) < math.log(conf.snap_scale):
            la = 0.0
        frame = Canonical(ang if ang % 360.0 else 0.0, math.exp(la) if la else 1.0)
        own = canon[image]
        if (abs(_wrap(frame.angle_deg - own.angle_deg)) < 0.5 * conf.pair_step_deg
                and abs(la - math.log(own.scale)) < 0.5 * step_l):
            continue  # its own frame is as close as a new one would be
        out.append(PairFrame(e.i, e.j, image, frame))
    return out
