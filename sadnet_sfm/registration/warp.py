"""Backward warping of the infrared image onto the visible one.

A backward map ``map`` of float32 (H_vis, W_vis, 2) gives for every visible pixel (x, y)
the infrared pixel ``map[y, x] = (x_ir, y_ir)`` it shows, so ``cv2.remap`` samples the
infrared image directly (no holes). Hence the TPS is fitted in that direction, from
visible coordinates to infrared coordinates (eq. 24 with X' = visible, X = infrared).
Pixel centres are at integers in both images (``sadnet_sfm/types.py``), which is
cv2.remap's convention.
"""

from __future__ import annotations

import cv2
import numpy as np

from sadnet_sfm.registration.tps import TPS, fit_tps

__all__ = [
    "tps_backward_map",
    "homography_backward_map",
    "fit_homography",
    "warp_image",
    "valid_region",
]


def tps_backward_map(
    vis_pts: np.ndarray,
    ir_pts: np.ndarray,
    vis_shape: tuple[int, ...],
    reg: float | str = 0.0,
    step: int = 4,
    noise_std: float | None = None,
) -> tuple[np.ndarray, TPS]:
    """Backward map visible -> infrared from a TPS fitted on matched points (eq. 24).

    Args:
        vis_pts: float (N, 2) matched points in the visible image, pixels.
        ir_pts: float (N, 2) the same points in the infrared image, pixels.
        vis_shape: (H, W, ...) of the visible image (= the output size).
        reg: TPS regularisation (see :func:`fit_tps`; a number, ``"gcv"`` or ``"ubre"``).
        noise_std: per-axis noise of ``ir_pts`` in pixels, for ``reg="ubre"``.
        step: evaluate the TPS every ``step`` pixels, bilinear in between.

    Returns:
        (map float32 (H, W, 2), the TPS).

    Raises:
        ValueError: from :func:`fit_tps` (too few / collinear points).
    """
    tps = fit_tps(vis_pts, ir_pts, reg=reg, noise_std=noise_std)
    return tps.grid(int(vis_shape[0]), int(vis_shape[1]), step=step), tps


def fit_homography(
    vis_pts: np.ndarray, ir_pts: np.ndarray, threshold: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """Homography H (3, 3) with ir ~ H @ vis, by cv2.findHomography with USAC_MAGSAC.

    Returns:
        (H float64 (3, 3), inlier mask bool (N,)).

    Raises:
        ValueError: fewer than 4 points, or no homography found.
    """
    vis_pts = np.asarray(vis_pts, dtype=np.float64).reshape(-1, 2)
    ir_pts = np.asarray(ir_pts, dtype=np.float64).reshape(-1, 2)
    if vis_pts.shape[0] < 4:
        raise ValueError(f"a homography needs >= 4 matches, got {vis_pts.shape[0]}")
    try:
        hom, inl = cv2.findHomography(vis_pts, ir_pts, cv2.USAC_MAGSAC, float(threshold))
    except cv2.error as exc:  # USAC asserts on some degenerate sets instead of no model
        raise ValueError(f"no homography found from {vis_pts.shape[0]} matches "
                         f"(OpenCV: {str(exc).strip().splitlines()[-1]})") from exc
    if hom is None or inl is None:
        raise ValueError(f"no homography found from {vis_pts.shape[0]} matches")
    return hom, inl.reshape(-1).astype(bool)


def homography_backward_map(hom: np.ndarray, vis_shape: tuple[int, ...]) -> np.ndarray:
    """Backward map visible -> infrared of the homography ``hom`` (ir ~ hom @ vis):
    float32 (H, W, 2) (the ablation of the paper's Sec. IV-A (ii))."""
    h, w = int(vis_shape[0]), int(vis_shape[1])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)], axis=0)
    q = np.asarray(hom, dtype=np.float64) @ pts
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (q[:2] / q[2:3]).T.reshape(h, w, 2)
    out[~np.isfinite(out)] = -1e6
    return out.astype(np.float32)


def warp_image(
    ir: np.ndarray, backward_map: np.ndarray, interpolation: int = cv2.INTER_LINEAR
) -> np.ndarray:
    """Warp ``ir`` (H_ir, W_ir[, C]) into the map's frame: out[y, x] = ir(map[y, x]).

    Samples outside the infrared image are 0. Output has the map's (H, W), ir's dtype and
    channels.
    """
    if backward_map.ndim != 3 or backward_map.shape[2] != 2:
        raise ValueError(f"backward map must be (H, W, 2), got {backward_map.shape}")
    mx = np.ascontiguousarray(backward_map[..., 0], dtype=np.float32)
    my = np.ascontiguousarray(backward_map[..., 1], dtype=np.float32)
    return cv2.remap(np.ascontiguousarray(ir), mx, my, interpolation,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def valid_region(backward_map: np.ndarray, ir_shape: tuple[int, ...]) -> np.ndarray:
    """bool (H, W): pixels whose infrared sample lies inside the infrared image."""
    h, w = int(ir_shape[0]), int(ir_shape[1])
    x, y = backward_map[..., 0], backward_map[..., 1]
    return (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
