"""Refinement of a mask against its image: GrabCut (OpenCV) with the prior as trimap.

The prior (a first guess, or the re-projected hull) fixes where the object surely is
(the prior eroded by ``band``) and surely is not (outside the hull grown by
``2 * band``); GrabCut's colour models decide the band in between. The colour models
can be learned once over all views (:func:`colour_models`: the object's colours where the
hull and the first guesses agree, the background's around them) and used frozen in every
view, so that a view whose own undecided region holds much background, or whose guess
misses a part of the object, is cut by the colours the other views agree on.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class RefineConfig:
    """Options of :func:`grabcut_refine`.

    Attributes:
        band: width of the undecided band as a share of the prior's equivalent diameter
            (sqrt of its area), at least ``min_band_px``.
        iterations: GrabCut iterations.
        max_side: GrabCut runs on the region's crop scaled to at most this long side
            (px); the result is scaled back.
        min_component: connected components smaller than this share of the largest
            are dropped.
        undecided: what starts as probable object: "hull" (all of the hull, GrabCut's
            colour models carve it; the prior only anchors the sure object) or "prior"
            (the prior; the rest of the hull starts as probable background).
    """

    band: float = 0.04
    min_band_px: int = 3
    iterations: int = 3
    max_side: int = 480
    min_component: float = 0.02
    undecided: str = "hull"

    def __post_init__(self) -> None:
        if self.undecided not in ("hull", "prior"):
            raise ValueError(f"RefineConfig.undecided must be 'hull' or 'prior', got "
                             f"{self.undecided!r}")


def disk(r: int) -> np.ndarray:
    """Elliptic structuring element of radius ``r`` (at least 1)."""
    r = max(int(r), 1)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def grow(mask: np.ndarray, r: int) -> np.ndarray:
    """bool ``mask`` dilated by a disc of radius ``r`` (px; a distance transform for large
    ``r``, whose cost does not grow with the radius)."""
    r = max(int(r), 0)
    if r == 0 or not mask.any():
        return mask.astype(bool)
    if r < 8:
        return cv2.dilate(mask.astype(np.uint8), disk(r)).astype(bool)
    dist = cv2.distanceTransform((~mask.astype(bool)).astype(np.uint8), cv2.DIST_L2,
                                 cv2.DIST_MASK_PRECISE)
    return dist <= r


def shrink(mask: np.ndarray, r: int) -> np.ndarray:
    """bool ``mask`` eroded by a disc of radius ``r`` (the image border does not erode,
    as ``cv2.erode``'s default: a mask that touches the border keeps touching it)."""
    r = max(int(r), 0)
    if r == 0 or not mask.any():
        return mask.astype(bool)
    if r < 8:
        return cv2.erode(mask.astype(np.uint8), disk(r)).astype(bool)
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return dist > r


def keep_components(mask: np.ndarray, min_share: float) -> np.ndarray:
    """``mask`` without components under ``min_share`` of the largest one's area, holes
    filled."""
    labels, num = ndimage.label(mask)
    if num > 1:
        sizes = ndimage.sum(mask, labels, range(1, num + 1))
        keep = np.flatnonzero(sizes >= min_share * sizes.max()) + 1
        mask = np.isin(labels, keep)
    return ndimage.binary_fill_holes(mask)


def band_px(mask: np.ndarray, conf: RefineConfig) -> int:
    return max(conf.min_band_px, int(round(conf.band * np.sqrt(max(mask.sum(), 1)))))


ColourModels = tuple[np.ndarray, np.ndarray]


def colour_models(samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  max_pixels: int = 200_000, seed: int = 0) -> ColourModels | None:
    """GrabCut's two colour GMMs (OpenCV's (1, 65) background and object models) learned
    from labelled pixels of many views at once.

    Args:
        samples: per view (uint8 (H, W, 3) RGB, bool (H, W) sure object, bool (H, W) sure
            background).
        max_pixels: at most this many pixels per class (drawn evenly over the views).

    Returns:
        (background model, object model), or None when a class has too few pixels.
    """
    rng = np.random.default_rng(seed)
    per_class: list[list[np.ndarray]] = [[], []]
    for rgb, fg, bg in samples:
        for k, m in enumerate((bg, fg)):
            px = rgb[m]
            take = max_pixels // max(len(samples), 1)
            if len(px) > take:
                px = px[rng.choice(len(px), take, replace=False)]
            per_class[k].append(px)
    bg_px, fg_px = (np.concatenate(c) if c else np.zeros((0, 3), np.uint8) for c in per_class)
    if min(len(bg_px), len(fg_px)) < 50:
        return None
    # one image holding both classes, labelled for sure: GrabCut only fits the models
    n = len(bg_px) + len(fg_px)
    w = 512
    h = -(-n // w)
    img = np.zeros((h * w, 3), np.uint8)
    lab = np.full(h * w, cv2.GC_BGD, np.uint8)
    img[:len(bg_px)] = bg_px
    img[len(bg_px):n] = fg_px
    lab[len(bg_px):n] = cv2.GC_FGD
    img[n:] = bg_px[rng.integers(0, len(bg_px), h * w - n)]
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(cv2.cvtColor(img.reshape(h, w, 3), cv2.COLOR_RGB2BGR)),
                    lab.reshape(h, w), None, bgd, fgd, 1, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return None
    return bgd, fgd


def grabcut_refine(rgb: np.ndarray, prior: np.ndarray, hull: np.ndarray | None = None,
                   conf: RefineConfig | None = None,
                   models: ColourModels | None = None,
                   sure: np.ndarray | None = None) -> np.ndarray:
    """Refine ``prior`` against the image.

    Args:
        rgb: uint8 (H, W, 3) RGB.
        prior: bool (H, W), the mask to refine.
        hull: bool (H, W), where the object may be at most (default: the prior); pixels
            farther than ``2 * band`` from it are background.
        models: colour models learned over all views (:func:`colour_models`): used as
            they are (one graph cut) instead of GrabCut's per-view models.
        sure: bool (H, W), where the object surely is before the erosion by the band
            (default: prior and hull).

    Returns:
        bool (H, W). An empty prior gives an empty mask.
    """
    conf = conf or RefineConfig()
    if rgb.shape[:2] != prior.shape:
        raise ValueError(f"image {rgb.shape} and prior {prior.shape} differ in size")
    if not prior.any():
        return np.zeros_like(prior, bool)
    hull = prior if hull is None else hull
    b = band_px(prior, conf)
    region = prior | hull
    sure = prior & hull if sure is None else sure & hull
    sure_fg = shrink(sure, b)
    if conf.undecided == "hull":
        maybe_fg = hull | grow(prior, b // 2)
    else:
        maybe_fg = grow(prior, b // 2) & grow(hull, b)
    maybe_bg = grow(region, 2 * b)
    trimap = np.full(prior.shape, cv2.GC_BGD, np.uint8)
    trimap[maybe_bg] = cv2.GC_PR_BGD
    trimap[maybe_fg] = cv2.GC_PR_FGD
    trimap[sure_fg] = cv2.GC_FGD
    if not sure_fg.any():
        trimap[prior] = cv2.GC_PR_FGD
    # crop to the undecided region plus a background margin for the colour model
    rows, cols = np.nonzero(maybe_bg)
    m = 4 * b
    r0, r1 = max(rows.min() - m, 0), min(rows.max() + m + 1, prior.shape[0])
    c0, c1 = max(cols.min() - m, 0), min(cols.max() + m + 1, prior.shape[1])
    crop = np.ascontiguousarray(trimap[r0:r1, c0:c1])
    if not (crop == cv2.GC_BGD).any() and not (crop == cv2.GC_PR_BGD).any():
        return prior.copy()  # the object fills the image: nothing to learn the background from
    img = np.ascontiguousarray(cv2.cvtColor(rgb[r0:r1, c0:c1], cv2.COLOR_RGB2BGR))
    ch, cw = crop.shape
    s = min(1.0, conf.max_side / max(ch, cw))
    if s < 1.0:  # GrabCut's cost grows with the pixels: run it on a smaller crop
        size = (max(1, round(cw * s)), max(1, round(ch * s)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_NEAREST)
    if models is not None:
        bgd, fgd = models[0].copy(), models[1].copy()
        mode, iters = cv2.GC_EVAL_FREEZE_MODEL, 1
    else:
        bgd = np.zeros((1, 65), np.float64)
        fgd = np.zeros((1, 65), np.float64)
        mode, iters = cv2.GC_INIT_WITH_MASK, conf.iterations
    try:
        cv2.grabCut(img, crop, None, bgd, fgd, iters, mode)
    except cv2.error:
        return prior.copy()  # a degenerate colour model (e.g. one colour): keep the prior
    fg = ((crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)).astype(np.float32)
    if s < 1.0:
        fg = cv2.resize(fg, (cw, ch), interpolation=cv2.INTER_LINEAR)
    out = np.zeros(prior.shape, bool)
    out[r0:r1, c0:c1] = fg > 0.5
    return keep_components(out, conf.min_component)


def hull_support(rgb: np.ndarray, silhouette: np.ndarray,
                 conf: RefineConfig | None = None) -> float:
    """Share of a re-projected silhouette that GrabCut keeps as object when it starts from
    the silhouette alone (all of it probable object, a ring of probable background): a
    silhouette projected with a wrong camera lies partly on the background, which the
    colour models give away."""
    conf = conf or RefineConfig()
    if not silhouette.any():
        return 0.0
    b = band_px(silhouette, conf)
    trimap = np.full(silhouette.shape, cv2.GC_BGD, np.uint8)
    trimap[grow(silhouette, 2 * b)] = cv2.GC_PR_BGD
    trimap[silhouette] = cv2.GC_PR_FGD
    rows, cols = np.nonzero(trimap != cv2.GC_BGD)
    m = 4 * b
    r0, r1 = max(rows.min() - m, 0), min(rows.max() + m + 1, trimap.shape[0])
    c0, c1 = max(cols.min() - m, 0), min(cols.max() + m + 1, trimap.shape[1])
    crop = trimap[r0:r1, c0:c1]
    img = cv2.cvtColor(rgb[r0:r1, c0:c1], cv2.COLOR_RGB2BGR)
    s = min(1.0, conf.max_side / max(crop.shape))
    if s < 1.0:
        size = (max(1, round(crop.shape[1] * s)), max(1, round(crop.shape[0] * s)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_NEAREST)
    crop = np.ascontiguousarray(crop)
    sil = crop == cv2.GC_PR_FGD
    if not (crop != cv2.GC_PR_FGD).any():
        return 1.0
    try:
        cv2.grabCut(np.ascontiguousarray(img), crop, None, np.zeros((1, 65)),
                    np.zeros((1, 65)), conf.iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return 1.0
    kept = (crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)
    return float((kept & sil).sum() / max(sil.sum(), 1))
