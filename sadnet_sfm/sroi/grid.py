"""sROI grid keypoints: one keypoint per 1/stride cell of the semantic region (Sec. III-B).

SA-DNet matches on the 1/8 coarse grid (LoFTR-style), so every sROI cell carries exactly one
feature point. For multi-view SfM the point of a cell must be *repeatable* (the same surface
point in every view) so that pairwise matches chain into long COLMAP tracks; the default
``refine="dog"`` therefore moves each cell's point to the strongest fixed-scale
Difference-of-Gaussians extremum inside the cell, refined to sub-pixel accuracy.
"""

from __future__ import annotations

import cv2
import numpy as np

from sadnet_sfm.types import ImageFeatures

__all__ = ["cell_mask_from_mask", "sroi_grid_keypoints", "cell_centers", "refine_keypoints"]


def _check_mask(mask: np.ndarray, stride: int) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be bool (H, W), got shape {mask.shape}")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    return mask.astype(bool, copy=False)


def _cell_blocks(a: np.ndarray, stride: int) -> np.ndarray:
    """(Hc, Wc, stride * stride) view-copy of the full cells of a (H, W) array (row-major)."""
    hc, wc = a.shape[0] // stride, a.shape[1] // stride
    a = a[: hc * stride, : wc * stride]
    return a.reshape(hc, stride, wc, stride).transpose(0, 2, 1, 3).reshape(hc, wc, stride * stride)


def cell_mask_from_mask(mask: np.ndarray, stride: int = 8, min_coverage: float = 0.5) -> np.ndarray:
    """sROI at 1/stride: a cell belongs to the sROI when >= ``min_coverage`` of it is in the mask.

    Args:
        mask: bool (H, W), True = object (sROI).
        stride: cell side in px.
        min_coverage: fraction in (0, 1] of the cell's stride*stride pixels that must be True.

    Returns:
        bool (Hc, Wc) with Hc = H // stride, Wc = W // stride (partial border cells dropped).
    """
    mask = _check_mask(mask, stride)
    if not 0.0 < min_coverage <= 1.0:
        raise ValueError(f"min_coverage must be in (0, 1], got {min_coverage}")
    counts = _cell_blocks(mask, stride).sum(axis=2)
    # Integer comparison avoids float round-off at exactly min_coverage.
    need = int(np.ceil(min_coverage * stride * stride - 1e-9))
    return counts >= max(need, 1)


def cell_centers(cells: np.ndarray, stride: int) -> np.ndarray:
    """Pixel centre (x, y) of grid cells.

    Args:
        cells: int (N, 2) (col, row).
        stride: cell side in px.

    Returns:
        float32 (N, 2): ``cells * stride + (stride - 1) / 2``.
    """
    return (np.asarray(cells, np.float32) * stride + (stride - 1) / 2.0).astype(np.float32)


def dog_response(image: np.ndarray, stride: int = 8) -> np.ndarray:
    """Fixed-scale |DoG| blob response used to place the grid keypoints.

    The scale follows the cell size: sigma = stride / 4 (2 px for stride 8) against
    1.6 * sigma (SIFT's ratio), so that a cell holds about one blob.

    Args:
        image: float32 (H, W) in [0, 1].
        stride: grid cell side in px.

    Returns:
        float32 (H, W) >= 0.
    """
    return _abs_dog(np.asarray(image, np.float32), stride / 4.0)


def _abs_dog(img: np.ndarray, sigma: float) -> np.ndarray:
    """|G(sigma) - G(1.6 sigma)| * img, float32 (H, W)."""
    g1 = cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    g2 = cv2.GaussianBlur(img, (0, 0), 1.6 * sigma, borderType=cv2.BORDER_REFLECT)
    return np.abs(g1 - g2)


def _centre_keypoints(cells: np.ndarray, mblk: np.ndarray, stride: int, oy: np.ndarray,
                      ox: np.ndarray) -> np.ndarray:
    """float (N, 2): each cell's centre, or its in-mask pixel nearest the centre when the
    centre pixel is outside the mask (``mblk`` bool (N, stride^2): in-mask pixels)."""
    rows, cols = cells[:, 1], cells[:, 0]
    centre = cell_centers(cells, stride)
    cidx = (stride // 2) * stride + stride // 2
    d2 = (oy - (stride - 1) / 2.0) ** 2 + (ox - (stride - 1) / 2.0) ** 2
    near = np.argmin(np.where(mblk, d2[None], np.inf), axis=1)  # in-mask pixel nearest centre
    off_centre = ~mblk[:, cidx]
    centre[off_centre, 0] = cols[off_centre] * stride + ox[near[off_centre]]
    centre[off_centre, 1] = rows[off_centre] * stride + oy[near[off_centre]]
    return centre


def _dog_keypoints(image: np.ndarray, mblk: np.ndarray, cells: np.ndarray, stride: int,
                   oy: np.ndarray, ox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints float32 (N, 2), |DoG| peak (N,)): each cell's strongest in-mask local
    maximum of the |DoG| (else its strongest in-mask pixel), refined to sub-pixel."""
    rows, cols = cells[:, 1], cells[:, 0]
    n = len(cells)
    resp = dog_response(image, stride)
    local_max = resp >= cv2.dilate(resp, np.ones((3, 3), np.uint8))
    rblk = _cell_blocks(resp, stride)[rows, cols]
    lblk = _cell_blocks(local_max, stride)[rows, cols] & mblk
    score = np.where(mblk, rblk, -np.inf)
    best_any = np.argmax(score, axis=1)
    best_lm = np.argmax(np.where(lblk, rblk, -np.inf), axis=1)
    has_lm = lblk.any(axis=1)
    best = np.where(has_lm, best_lm, best_any)
    peak = rblk[np.arange(n), best]
    px = cols * stride + ox[best]
    py = rows * stride + oy[best]
    # 2-D quadratic (Newton) step on the 3 x 3 neighbourhood, as in SIFT: H d = -g
    # (separable 1-D fits where the 2-D fit is degenerate or leaves the pixel).
    dx, dy = _quadratic_offsets(resp, px, py)
    return np.stack([px + dx, py + dy], axis=1).astype(np.float32), peak


def sroi_grid_keypoints(
    image: np.ndarray,
    mask: np.ndarray,
    stride: int = 8,
    refine: str = "dog",
    min_coverage: float = 0.5,
    contrast_threshold: float = 1e-4,
) -> ImageFeatures:
    """One keypoint per sROI cell, refined inside its cell.

    ``refine="dog"``: the keypoint of a cell is the strongest 3 x 3 local maximum of the
    fixed-scale |DoG| response (:func:`dog_response`) among the cell's in-mask pixels; when the
    cell holds no local maximum (the blob peak lies in a neighbouring cell) the cell's strongest
    in-mask pixel is used. The integer peak is refined by a 2-D quadratic (Newton) step on its
    3 x 3 neighbourhood (separable 1-D fits where that is degenerate); the offset is clipped
    to +-0.49 px so that the keypoint's nearest pixel stays the (in-cell, in-mask) peak pixel.
    Cells whose peak response is below ``contrast_threshold`` (no texture) fall back to the
    cell centre (see ``"center"``). Every sROI cell keeps exactly one keypoint, so the number
    of points equals the sROI area of eq. 15.

    ``refine="center"``: the cell centre ``cell * stride + (stride - 1) / 2``; when the centre
    pixel ``cell * stride + stride // 2`` is outside the mask, the in-mask pixel of the cell
    nearest to the centre is used instead.

    "Inside the mask" means ``mask[floor(y + 0.5), floor(x + 0.5)]`` (nearest pixel).

    Args:
        image: float32 (H, W) grey image in [0, 1].
        mask: bool (H, W) sROI.
        stride: grid cell side in px (8 = the paper's 1/8 coarse level).
        refine: ``"dog"`` or ``"center"``.
        min_coverage: see :func:`cell_mask_from_mask`.
        contrast_threshold: minimum |DoG| peak for ``"dog"`` (image in [0, 1]).

    Returns:
        ImageFeatures with keypoints float32 (N, 2), cells int32 (N, 2) (col, row) in row-major
        cell order, cell_mask bool (Hc, Wc), stride, ``scores`` float32 (N,) the |DoG| peak
        of each cell (``"dog"``; None for ``"center"``), ``descriptors`` and ``hol`` None.
    """
    image = np.asarray(image)
    mask = _check_mask(mask, stride)
    if image.ndim != 2 or image.shape != mask.shape:
        raise ValueError(
            f"image must be grey (H, W) with the mask's shape {mask.shape}, got {image.shape}"
        )
    if refine not in ("dog", "center"):
        raise ValueError(f"refine must be 'dog' or 'center', got {refine!r}")
    cell_mask = cell_mask_from_mask(mask, stride, min_coverage)
    rows, cols = np.nonzero(cell_mask)  # row-major order
    cells = np.stack([cols, rows], axis=1).astype(np.int32)
    n = cells.shape[0]
    if n == 0:
        return ImageFeatures(
            keypoints=np.zeros((0, 2), np.float32),
            cells=cells.reshape(0, 2),
            cell_mask=cell_mask,
            stride=stride,
        )
    s2 = stride * stride
    # In-cell pixel offsets (dy, dx) of the flattened stride*stride block.
    oy, ox = np.divmod(np.arange(s2), stride)
    mblk = _cell_blocks(mask, stride)[rows, cols]  # (N, s2) bool
    centre = _centre_keypoints(cells, mblk, stride, oy, ox)
    peak = None
    if refine == "center":
        kps = centre
    else:
        kps, peak = _dog_keypoints(image, mblk, cells, stride, oy, ox)
        flat = peak < contrast_threshold
        kps[flat] = centre[flat]
    return ImageFeatures(
        keypoints=kps.astype(np.float32),
        cells=cells,
        cell_mask=cell_mask,
        stride=stride,
        scores=peak.astype(np.float32) if peak is not None else None,
    )


def _quadratic_offsets(
    resp: np.ndarray, px: np.ndarray, py: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel (dx, dy) in [-0.49, 0.49] of maxima at integer (px, py) of ``resp`` (H, W):
    a 2-D Newton step on the 3 x 3 neighbourhood, separable 1-D fits where it is degenerate
    or leaves the pixel; 0 on the image border (the neighbour would be replicated)."""
    h, w = resp.shape
    rp = np.pad(resp, 1, mode="edge")
    c = rp[py + 1, px + 1].astype(np.float64)
    xm, xp = rp[py + 1, px], rp[py + 1, px + 2]
    ym, yp = rp[py, px + 1], rp[py + 2, px + 1]
    gx, gy = 0.5 * (xp - xm), 0.5 * (yp - ym)
    hxx, hyy = xp - 2.0 * c + xm, yp - 2.0 * c + ym
    hxy = 0.25 * (rp[py + 2, px + 2] - rp[py + 2, px] - rp[py, px + 2] + rp[py, px])
    det = hxx * hyy - hxy * hxy
    ok = (det > 1e-12) & (hxx < 0)
    safe = np.where(ok, det, 1.0)
    dx = np.where(ok, -(hyy * gx - hxy * gy) / safe, 0.0)
    dy = np.where(ok, -(hxx * gy - hxy * gx) / safe, 0.0)
    far = ~ok | (np.abs(dx) > 0.6) | (np.abs(dy) > 0.6)
    dx1 = np.divide(-gx, hxx, out=np.zeros_like(c), where=hxx < -1e-12)
    dy1 = np.divide(-gy, hyy, out=np.zeros_like(c), where=hyy < -1e-12)
    dx = np.clip(np.where(far, dx1, dx), -0.49, 0.49)
    dy = np.clip(np.where(far, dy1, dy), -0.49, 0.49)
    dx[(px == 0) | (px == w - 1)] = 0.0
    dy[(py == 0) | (py == h - 1)] = 0.0
    return dx, dy


def refine_keypoints(
    image: np.ndarray, keypoints: np.ndarray, sigma: float, radius: int = 1
) -> np.ndarray:
    """Move keypoints to the nearest fixed-scale |DoG| maximum of a (finer) image.

    Used to place the grid keypoints found at the working resolution on the original
    image: the |DoG| of ``image`` at ``sigma`` (vs 1.6 sigma) is searched in the
    (2 radius + 1)^2 window around each keypoint's nearest pixel, and the best pixel is
    refined by the quadratic step of :func:`sroi_grid_keypoints`.

    Args:
        image: float32 (H, W) grey in [0, 1] (e.g. the original-resolution image).
        keypoints: float (N, 2) (x, y) in ``image`` pixels (pixel centres at integers).
        sigma: DoG scale in ``image`` pixels (``stride / 4`` divided by the working scale).
        radius: search radius in pixels.

    Returns:
        float32 (N, 2): refined keypoints, within ``radius + 0.49`` px of the input.
    """
    img = np.asarray(image, np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be grey (H, W), got shape {img.shape}")
    kps = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if len(kps) == 0:
        return kps.astype(np.float32)
    resp = _abs_dog(img, sigma)
    h, w = resp.shape
    x0 = np.clip(np.floor(kps[:, 0] + 0.5).astype(int), 0, w - 1)
    y0 = np.clip(np.floor(kps[:, 1] + 0.5).astype(int), 0, h - 1)
    best_v = np.full(len(kps), -np.inf)
    bx, by = x0.copy(), y0.copy()
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            xs, ys = np.clip(x0 + dx, 0, w - 1), np.clip(y0 + dy, 0, h - 1)
            v = resp[ys, xs]
            better = v > best_v
            best_v[better], bx[better], by[better] = v[better], xs[better], ys[better]
    ddx, ddy = _quadratic_offsets(resp, bx, by)
    return np.stack([bx + ddx, by + ddy], axis=1).astype(np.float32)
