"""Backward warping of the infrared image onto the visible one.

A backward map ``map`` of float32 (H_vis, W_vis, 2) gives for every visible pixel (x, y)
the infrared pixel ``map[y, x] = (x_ir, y_ir)`` it shows, so ``cv2.remap`` samples the
infrared image directly (no holes). Hence the TPS is fitted in that direction, from
visible coordinates to infrared coordinates (eq. 24 with X' = visible, X = infrared).
Pixel centres are at integers in both images (``sadnet_sfm/types.py``), which is
cv2.remap's convention.

:class:`FadedTPS` (whole-image fits) is a robust global model (homography or affine) plus a
TPS of the controls' residuals over it whose weight fades to zero with the distance to the
nearest control, ``f(x) = G(x) + exp(-d(x)^2 / (2 fade^2)) R(x)``: near the controls it
follows their local bends, far from them (sky, flat ground) it is the global model instead
of the TPS's extrapolated bend.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sadnet_sfm.registration.tps import TPS, fit_tps

__all__ = [
    "tps_backward_map",
    "homography_backward_map",
    "FadedTPS",
    "fit_faded_tps",
    "FADE_MODELS",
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


#: global models of :func:`fit_faded_tps`
FADE_MODELS = ("homography", "affine")


def _apply_h(hom: np.ndarray, pts: np.ndarray) -> np.ndarray:
    q = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.asarray(hom, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


@dataclass(frozen=True)
class FadedTPS:
    """Global model plus a faded residual TPS, visible -> infrared (module docstring).

    Attributes:
        hom: float64 (3, 3) global model (an affine one has last row (0, 0, 1)).
        residual: TPS of the controls' residuals ``ir - G(vis)``.
        controls: float64 (N, 2) visible control points (px), for the distances.
        fade_px: Gaussian fade length (px); inf = no fade (G + R everywhere).
    """

    hom: np.ndarray
    residual: TPS
    controls: np.ndarray
    fade_px: float

    def weight(self, dist: np.ndarray) -> np.ndarray:
        """Residual weight of the distance (px) to the nearest control, same shape."""
        if not np.isfinite(self.fade_px):
            return np.ones_like(dist, np.float64)
        return np.exp(-0.5 * (np.asarray(dist, np.float64) / self.fade_px) ** 2)

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        """Map float (M, 2) visible points to (M, 2) float64 infrared points."""
        from scipy.spatial import cKDTree

        pts = np.asarray(pts, np.float64).reshape(-1, 2)
        dist = cKDTree(self.controls).query(pts)[0]
        return _apply_h(self.hom, pts) + self.weight(dist)[:, None] * self.residual(pts)

    def grid(self, height: int, width: int, step: int = 4) -> np.ndarray:
        """Dense map float32 (height, width, 2) (the residual TPS every ``step`` px)."""
        from scipy.ndimage import distance_transform_edt

        glob = homography_backward_map(self.hom, (height, width)).astype(np.float64)
        seed = np.ones((height, width), bool)
        c = np.rint(self.controls).astype(np.int64)
        ok = (c[:, 0] >= 0) & (c[:, 0] < width) & (c[:, 1] >= 0) & (c[:, 1] < height)
        seed[c[ok, 1], c[ok, 0]] = False
        wgt = self.weight(distance_transform_edt(seed)) if (~seed).any() else \
            np.zeros((height, width))
        res = self.residual.grid(height, width, step=step).astype(np.float64)
        return (glob + wgt[..., None] * res).astype(np.float32)


def fit_faded_tps(
    vis_pts: np.ndarray, ir_pts: np.ndarray, fade_px: float, noise_std: float,
    model: str = "homography", threshold: float = 3.0, reg: float | str = "ubre",
    controls: np.ndarray | None = None,
) -> FadedTPS:
    """Fit :class:`FadedTPS` to controls vis -> ir.

    Args:
        vis_pts, ir_pts: float (N, 2) controls (px).
        fade_px: fade length (px, > 0; inf = no fade).
        noise_std: per-axis noise of ``ir_pts`` (px) for the UBRE choice of the TPS.
        model: ``"homography"`` (MAGSAC, ``threshold`` px) or ``"affine"`` (LMedS).
        reg: TPS regularisation (:func:`fit_tps`).
        controls: float (M, 2) visible points the fade distance is measured to (e.g. all
            controls when the fit uses a subset); None = ``vis_pts``.

    Raises:
        ValueError: unknown model, fade_px <= 0, no global model, or a degenerate TPS.
    """
    if model not in FADE_MODELS:
        raise ValueError(f"fit_faded_tps: model must be one of {FADE_MODELS}, got {model!r}")
    if not fade_px > 0:
        raise ValueError(f"fit_faded_tps: fade_px must be > 0 (inf = no fade), got {fade_px}")
    vis_pts = np.asarray(vis_pts, np.float64).reshape(-1, 2)
    ir_pts = np.asarray(ir_pts, np.float64).reshape(-1, 2)
    if model == "homography":
        hom, _ = fit_homography(vis_pts, ir_pts, threshold)
    else:
        if len(vis_pts) < 3:
            raise ValueError(f"an affine model needs >= 3 controls, got {len(vis_pts)}")
        aff, _ = cv2.estimateAffine2D(vis_pts, ir_pts, method=cv2.LMEDS)
        if aff is None:
            raise ValueError(f"no affine model found from {len(vis_pts)} controls")
        hom = np.vstack([aff, [0.0, 0.0, 1.0]])
    res = ir_pts - _apply_h(hom, vis_pts)
    if not np.isfinite(res).all():
        raise ValueError("fit_faded_tps: the global model maps a control to infinity")
    tps = fit_tps(vis_pts, res, reg=reg, noise_std=noise_std)
    ctrl = vis_pts if controls is None else np.asarray(controls, np.float64).reshape(-1, 2)
    return FadedTPS(hom=np.asarray(hom, np.float64), residual=tps, controls=ctrl,
                    fade_px=float(fade_px))
