"""Guided two-stage HOL-Deep matching and a sub-cell fine level (paper Sec. III-B).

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

Fine level (:func:`refine_matches`): for each (inlier) grid match, the end point in image 0
is moved within +-``radius`` px (1 px steps) to the position that best matches its partner in
image 1, with a separable quadratic fit for the sub-pixel offset. It only moves control
points for the transform fit; it never adds or removes matches (Table II counts the grid
matches). Two similarity measures:

- ``"orientation"`` (default): normalised correlation of doubled-angle gradient orientation
  fields (orientation correlation, Fitch, Marshall & Lewis 2002) over a square patch:
  each pixel carries m (cos 2 theta, sin 2 theta), m the gradient magnitude divided by its
  local mean (as in ``features/orient_ms.py``); doubling the angle makes it invariant to the
  contrast inversion between infrared and visible; the score of an offset is the cosine of
  the two patches' fields (``cv2.matchTemplate``, TM_CCORR_NORMED on 2 channels);
- ``"descriptor"``: cosine of a dense descriptor (:func:`refine_points`).

The patch size (33 px) and radius (+-6 px, the quantisation error of a correct grid match)
were chosen on the TNO / LLVIP development set (``datasets/ir_vis_dev.py``), not on msrs_flow,
which is kept for scoring. The fine level did not lower the control-point error there but
lowered the registration EPE on msrs_flow person boxes: check both when changing it.

Dense re-matching (:func:`dense_rematch`, used by ``registration/dense.py``): visible points
every 4 px inside the visible sROI are matched by the same orientation correlation in a
+-6 px window around the infrared position predicted by a TPS of the (fine) grid inliers,
with a sub-pixel peak, a backward check (1.5 px) and a local-consistency check (1 px from
the median correction within 24 px). It uses neither HOL nor the sROI shapes, and its
matches are not quantised to the 8-px grid; the kept matches are the control points of the
final TPS.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from sadnet_sfm.matching.hdm import HDMConfig, hdm_match
from sadnet_sfm.types import ImageFeatures

__all__ = [
    "GuidedConfig",
    "FineConfig",
    "local_consistency",
    "whole_image_sroi",
    "interpolate_displacement",
    "guided_hdm_match",
    "refine_points",
    "orientation_field",
    "refine_points_orientation",
    "refine_matches",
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
        smoothing, norm_sigma: orientation field options (see :func:`orientation_field`).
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
