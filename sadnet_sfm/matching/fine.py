"""Sub-cell fine level of the grid matches (paper Sec. III-B, after the HDM of eqs. 12-16).

Used by the registration pipeline (``sadnet-sfm register``) and the Table II protocol
(``sadnet-sfm eval-matching``) on the (inlier) matches of
:func:`sadnet_sfm.matching.guided.guided_hdm_match`, and by the dense stage
(:func:`sadnet_sfm.matching.guided.dense_rematch`).

Fine level (:func:`refine_matches`): for each (inlier) grid match, the end point in image 0
is moved within +-``radius`` px (1 px steps) to the position that best matches its partner in
image 1, with a separable quadratic fit for the sub-pixel offset. It only moves control
points for the transform fit; it never adds or removes matches (Table II counts the grid
matches). Two similarity measures:

- ``"orientation"`` (default, :func:`refine_points_orientation`): normalised correlation of
  doubled-angle gradient orientation fields (orientation correlation, Fitch, Marshall &
  Lewis 2002) over a square patch: each pixel carries m (cos 2 theta, sin 2 theta), m the
  gradient magnitude divided by its local mean (as in ``features/orient_ms.py``;
  :func:`orientation_field`); doubling the angle makes it invariant to the contrast
  inversion between infrared and visible; the score of an offset is the cosine of the two
  patches' fields (``cv2.matchTemplate``, TM_CCORR_NORMED on 2 channels);
- ``"descriptor"``: cosine of a dense descriptor (:func:`refine_points`).

The patch size (33 px) and radius (+-6 px, the quantisation error of a correct grid match)
were chosen on the TNO / LLVIP development set (``datasets/ir_vis_dev.py``), not on msrs_flow,
which is kept for scoring. The fine level did not lower the control-point error there but
lowered the registration EPE on msrs_flow person boxes: check both when changing it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "FINE_METHODS",
    "FineConfig",
    "refine_points",
    "orientation_field",
    "refine_points_orientation",
    "refine_matches",
]


FINE_METHODS = ("orientation", "descriptor")


@dataclass(frozen=True)
class FineConfig:
    """Sub-cell fine level (:func:`refine_matches`).

    Attributes:
        radius: search radius in px (1 px steps, a (2 radius + 1)^2 window); 0 = off.
        method: ``"orientation"`` (orientation correlation) or ``"descriptor"``.
        half_patch: orientation correlation patch half side (px); patch = 2 half + 1.
        smoothing, norm_sigma: Gaussian sigma before the gradients and of the local mean
            magnitude that divides the magnitude (0 = off).
        aggregate_sigma: pool the correlation surfaces of neighbouring matches (Gaussian
            weights, px; :func:`refine_points_orientation`); 0 = each match alone.
        descriptor: ``method="descriptor"``: dense descriptor name
            (``features.get_descriptor``); None = the matching descriptor.
        cells: for ``folded_orient_ms`` in ``method="descriptor"``, the cell sides.
    """

    radius: int = 6
    method: str = "orientation"
    half_patch: int = 16
    smoothing: float = 1.0
    norm_sigma: float = 4.0
    aggregate_sigma: float = 0.0
    descriptor: str | None = "folded_orient_ms"
    cells: tuple[float, ...] = (4.0, 8.0)

    def __post_init__(self) -> None:
        if self.radius < 0:
            raise ValueError(f"FineConfig.radius must be >= 0, got {self.radius}")
        if self.method not in FINE_METHODS:
            raise ValueError(f"FineConfig.method must be one of {FINE_METHODS}, got "
                             f"{self.method!r}")
        if self.half_patch < 2:
            raise ValueError(f"FineConfig.half_patch must be >= 2 px, got {self.half_patch}")
        object.__setattr__(self, "cells", tuple(float(c) for c in self.cells))

    def make_descriptor(self, default=None):
        """The descriptor callable of the fine level (``default`` when ``descriptor`` is
        None)."""
        if self.descriptor is None:
            if default is None:
                raise ValueError("FineConfig.descriptor is None and no default was given")
            return default
        from sadnet_sfm.features import get_descriptor
        from sadnet_sfm.features import orient_ms as _orient_ms  # noqa: F401  (registers)

        if self.descriptor == "folded_orient_ms":
            return get_descriptor(self.descriptor, cells=self.cells)
        return get_descriptor(self.descriptor)


def refine_points(
    descriptor, image0: np.ndarray, pts0: np.ndarray, desc1: np.ndarray, radius: int
) -> tuple[np.ndarray, np.ndarray]:
    """Fine level: move each point of image 0 to the best descriptor match of its partner.

    For point k, the candidates pts0[k] + (dx, dy), dx, dy in {-radius, ..., radius}, are
    described with ``descriptor`` on ``image0`` and scored by the cosine with ``desc1[k]``
    (the partner's descriptor in image 1, computed with the same descriptor); the best
    candidate gets a sub-pixel offset from a separable quadratic fit of the scores
    (clipped to +-0.5 px; none at the window border).

    Args:
        descriptor: dense descriptor callable ``(image, keypoints (N, 2)) -> (N, D)``.
        image0: float32 (H, W) grey image 0.
        pts0: float (K, 2) points (x, y) in image 0.
        desc1: float32 (K, D) L2-normalised descriptors of the partners in image 1.
        radius: search radius (px); 0 returns the points unchanged.

    Returns:
        (refined float32 (K, 2), best cosine float32 (K,)).
    """
    pts0 = np.asarray(pts0, np.float32).reshape(-1, 2)
    k = pts0.shape[0]
    if k == 0 or radius <= 0:
        return pts0.copy(), np.full(k, np.nan, np.float32)
    offs = np.arange(-radius, radius + 1, dtype=np.float32)
    oy, ox = np.meshgrid(offs, offs, indexing="ij")
    n = offs.size
    cand = pts0[:, None, :] + np.stack([ox.ravel(), oy.ravel()], 1)[None]  # (K, n*n, 2)
    h, w = image0.shape[:2]
    cand[..., 0] = np.clip(cand[..., 0], 0, w - 1)
    cand[..., 1] = np.clip(cand[..., 1], 0, h - 1)
    d = np.asarray(descriptor(image0, cand.reshape(-1, 2).astype(np.float32)), np.float32)
    d = d.reshape(k, n * n, -1)
    score = np.einsum("knd,kd->kn", d, np.asarray(desc1, np.float32)).reshape(k, n, n)
    best = score.reshape(k, -1).argmax(1)
    by, bx = np.divmod(best, n)
    rows = np.arange(k)
    sub = np.zeros((k, 2), np.float32)
    for axis, b in ((0, bx), (1, by)):
        def at(delta: int, b=b, axis=axis) -> np.ndarray:
            j = np.clip(b + delta, 0, n - 1)
            return score[rows, by, j] if axis == 0 else score[rows, j, bx]

        sm, s0, sp = at(-1), at(0), at(1)
        den = sm - 2 * s0 + sp
        inner = (b > 0) & (b < n - 1) & (den < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            dlt = np.where(inner, 0.5 * (sm - sp) / den, 0.0)
        sub[:, axis] = offs[b] + np.clip(dlt, -0.5, 0.5)
    out = pts0 + sub
    out[:, 0] = np.clip(out[:, 0], 0, w - 1)
    out[:, 1] = np.clip(out[:, 1], 0, h - 1)
    return out.astype(np.float32), score[rows, by, bx].astype(np.float32)


def orientation_field(image: np.ndarray, smoothing: float = 1.0,
                      norm_sigma: float = 4.0) -> np.ndarray:
    """Doubled-angle gradient field float32 (H, W, 2): m (cos 2 theta, sin 2 theta), m the
    gradient magnitude (Sobel after a Gaussian of sigma ``smoothing``) divided by its local
    mean (Gaussian, sigma ``norm_sigma``; 0 = raw magnitude). Invariant to contrast
    inversion (theta -> theta + pi)."""
    img = np.asarray(image, np.float32)
    if img.ndim != 2:
        raise ValueError(f"orientation_field expects a grey (H, W) image, got {img.shape}")
    if smoothing > 0:
        img = cv2.GaussianBlur(img, (0, 0), smoothing)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    m = np.sqrt(gx * gx + gy * gy)
    if norm_sigma > 0:
        m = m / (cv2.GaussianBlur(m, (0, 0), norm_sigma) + 1e-3)
    th2 = 2.0 * np.arctan2(gy, gx)
    return np.dstack([m * np.cos(th2), m * np.sin(th2)]).astype(np.float32)


def _subpixel(score: np.ndarray, by: int, bx: int) -> tuple[float, float]:
    """Separable quadratic peak offset (dx, dy) in [-0.5, 0.5] around (by, bx)."""
    n_y, n_x = score.shape
    out = [0.0, 0.0]
    for axis, (b, n) in enumerate(((bx, n_x), (by, n_y))):
        if not 0 < b < n - 1:
            continue
        if axis == 0:
            sm, s0, sp = score[by, b - 1], score[by, b], score[by, b + 1]
        else:
            sm, s0, sp = score[b - 1, bx], score[b, bx], score[b + 1, bx]
        den = sm - 2.0 * s0 + sp
        if den < 0:
            out[axis] = float(np.clip(0.5 * (sm - sp) / den, -0.5, 0.5))
    return out[0], out[1]


def _rounded(pts: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Points float (K, 2) rounded to int64 pixels inside an image of ``shape`` (H, W)."""
    h, w = shape[:2]
    r = np.rint(pts).astype(np.int64)
    r[:, 0] = np.clip(r[:, 0], 0, w - 1)
    r[:, 1] = np.clip(r[:, 1], 0, h - 1)
    return r


def _correlation_surfaces(f0: np.ndarray, f1: np.ndarray, r0: np.ndarray, r1: np.ndarray,
                          half_patch: int, big: int) -> np.ndarray:
    """float32 (K, 2 big + 1, 2 big + 1): image 1's field patch around r1[k] correlated
    (normalised) with image 0's field at the offsets within +-big of r0[k]."""
    b0, b1 = half_patch + big + 1, half_patch + 1
    f0 = cv2.copyMakeBorder(f0, b0, b0, b0, b0, cv2.BORDER_REFLECT)
    f1 = cv2.copyMakeBorder(f1, b1, b1, b1, b1, cv2.BORDER_REFLECT)
    hp, rr = half_patch, half_patch + big
    n_big = 2 * big + 1
    surf = np.empty((len(r0), n_big, n_big), np.float32)
    for i in range(len(r0)):
        x1, y1 = r1[i] + b1
        tpl = f1[y1 - hp : y1 + hp + 1, x1 - hp : x1 + hp + 1]
        x0, y0 = r0[i] + b0
        reg = f0[y0 - rr : y0 + rr + 1, x0 - rr : x0 + rr + 1]
        surf[i] = cv2.matchTemplate(reg, tpl, cv2.TM_CCORR_NORMED)
    return surf


def _aggregation_weights(pts1: np.ndarray, sigma: float) -> np.ndarray:
    """float64 (K, K) Gaussian weights of the points' distances (sigma px), 0 under 1e-3."""
    dist2 = np.sum((pts1[:, None] - pts1[None]) ** 2, axis=2)
    wts = np.exp(-dist2 / (2.0 * sigma**2))
    wts[wts < 1e-3] = 0.0
    return wts


def _aggregated_surface(i: int, surf: np.ndarray, start: np.ndarray, wts: np.ndarray,
                        radius: int, extra: int) -> np.ndarray:
    """float32 (2 radius + 1, 2 radius + 1): match i's weighted mean of its neighbours'
    surfaces, each shifted by the difference of the start displacements ``start`` (K, 2)."""
    big = radius + extra
    n = 2 * radius + 1
    acc = np.zeros((n, n), np.float64)
    wsum = 0.0
    for j in np.flatnonzero(wts[i]):
        sx, sy = start[j] - start[i]  # delta_k = delta_j + s
        if abs(sx) > extra or abs(sy) > extra:
            continue
        # offset delta (for k) reads surf_j at delta - s  (+ big to index)
        ys0, xs0 = big - radius - sy, big - radius - sx
        acc += wts[i, j] * surf[j, ys0 : ys0 + n, xs0 : xs0 + n]
        wsum += wts[i, j]
    return (acc / max(wsum, 1e-12)).astype(np.float32)


def refine_points_orientation(
    image0: np.ndarray, image1: np.ndarray, pts0: np.ndarray, pts1: np.ndarray,
    radius: int = 6, half_patch: int = 16, smoothing: float = 1.0, norm_sigma: float = 4.0,
    aggregate_sigma: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fine level by orientation correlation (module docstring).

    The (2 half + 1)^2 patch of image 1's orientation field around pts1[k] (rounded) is
    correlated (normalised) with image 0's field at the integer offsets within +-radius of
    pts0[k] (rounded); the best offset gets a quadratic sub-pixel fit. Borders reflect.

    With ``aggregate_sigma > 0`` the correlation surfaces of neighbouring matches are summed
    before the peak is taken (Gaussian weights of the distance between the image-1 points,
    sigma ``aggregate_sigma`` px): the displacement field is smooth, so match j's surface,
    shifted by the difference of the two matches' start displacements
    (pts0_j - pts1_j) - (pts0_k - pts1_k), votes for match k's correction. This pools the
    evidence of weakly textured patches and the shared (quantisation) bias of neighbouring
    grid matches.

    Args:
        image0, image1: float32 grey images (any sizes).
        pts0: float (K, 2) points in image 0 to refine; pts1: float (K, 2) their partners.
        radius, half_patch, smoothing, norm_sigma, aggregate_sigma: see :class:`FineConfig`.

    Returns:
        (refined float32 (K, 2), peak score float32 (K,): the (aggregated, normalised)
        correlation at the chosen offset, in [-1, 1]).
    """
    pts0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    pts1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    k = pts0.shape[0]
    if k == 0 or radius <= 0:
        return pts0.astype(np.float32), np.full(k, np.nan, np.float32)
    extra = int(np.ceil(2.0 * radius)) if aggregate_sigma > 0 else 0
    f0 = orientation_field(image0, smoothing, norm_sigma)
    f1 = orientation_field(image1, smoothing, norm_sigma)
    r0, r1 = _rounded(pts0, image0.shape), _rounded(pts1, image1.shape)
    surf = _correlation_surfaces(f0, f1, r0, r1, half_patch, radius + extra)
    if extra:
        start = (r0 - r1).astype(np.int64)  # start displacement of each match
        wts = _aggregation_weights(pts1, aggregate_sigma)
    out = np.empty((k, 2), np.float32)
    peak = np.empty(k, np.float32)
    for i in range(k):
        s = _aggregated_surface(i, surf, start, wts, radius, extra) if extra else surf[i]
        by, bx = np.unravel_index(int(np.argmax(s)), s.shape)
        dx, dy = _subpixel(s, by, bx)
        out[i] = (r0[i, 0] + bx - radius + dx, r0[i, 1] + by - radius + dy)
        peak[i] = s[by, bx]
    h0, w0 = image0.shape[:2]
    out[:, 0] = np.clip(out[:, 0], 0, w0 - 1)
    out[:, 1] = np.clip(out[:, 1], 0, h0 - 1)
    return out, peak


def refine_matches(
    image0: np.ndarray, image1: np.ndarray, pts0: np.ndarray, pts1: np.ndarray,
    conf: FineConfig = FineConfig(), descriptor=None,
) -> np.ndarray:
    """The fine level: refined float32 (K, 2) positions in image 0 of the matches
    pts0[k] <-> pts1[k] (pts1 unchanged); ``conf.radius == 0`` returns pts0.

    Args:
        image0, image1: float32 grey images of the matching (working resolution).
        pts0, pts1: float (K, 2) matched points (e.g. the RANSAC inliers of the grid matches).
        conf: options.
        descriptor: the matching descriptor, used when ``conf.method == "descriptor"`` and
            ``conf.descriptor`` is None.
    """
    pts0 = np.asarray(pts0, np.float32).reshape(-1, 2)
    if conf.radius == 0 or len(pts0) == 0:
        return pts0.copy()
    if conf.method == "orientation":
        return refine_points_orientation(image0, image1, pts0, pts1, conf.radius,
                                         conf.half_patch, conf.smoothing, conf.norm_sigma,
                                         conf.aggregate_sigma)[0]
    desc = conf.make_descriptor(descriptor)
    d1 = np.asarray(desc(np.asarray(image1, np.float32), np.asarray(pts1, np.float32)))
    return refine_points(desc, np.asarray(image0, np.float32), pts0, d1, conf.radius)[0]
