"""Multi-scale, contrast-normalised folded-orientation descriptor for infrared vs visible.

The cross-modal "deep feature" F^{1/8} of eq. 12 for the HDM matcher when no learned backbone
is available. Measured on the 13 msrs_flow pairs with people on both sides (see
``sadnet_sfm/registration/eval_matching.py``), it beat single-scale folded dense SIFT,
log-Gabor orientation energy (phase-congruency style) and local self-similarity.

Construction, per image:

1. Gradients of the Gaussian-smoothed image (sigma ``smoothing``), orientation folded to
   [0, pi) so that the contrast inversion between modalities (a warm person is bright in
   infrared, often dark in visible) does not flip the histogram.
2. Gradient magnitude divided by its local mean (Gaussian, sigma ``norm_sigma``): the night
   visible images are very dark, the infrared ones bright; this local contrast normalisation
   makes faint and strong edges count alike (the descriptor sees edge *layout*, not edge
   strength, which differs non-linearly between the sensors).
3. 8 orientation planes (linear binning), each smoothed by a Gaussian of sigma cell / 2;
   a SIFT-like 4 x 4 grid of cells of side ``cell`` sampled bilinearly around the keypoint.
4. Per scale: L2 normalise, clip 0.2, L2 normalise, RootSIFT; scales (default cells of 8, 16
   and 24 px, i.e. 32, 64 and 96 px windows) concatenated and L2 normalised. The large
   windows see the silhouette of the whole person, which is what both sensors share; the
   small one localises.

Registered as ``"folded_orient_ms"``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sadnet_sfm.features.base import register_descriptor

__all__ = ["FoldedOrientMS"]

_BINS = 8
_GRID = 4
_REMAP_COLS = 256  # cv2.remap maps must stay below SHRT_MAX on each side


def _l2(d: np.ndarray) -> np.ndarray:
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _sample(plane: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``plane`` at float (n,) x, y (reflected borders) -> (n,)."""
    n = x.shape[0]
    pad = (-n) % _REMAP_COLS
    mx = np.pad(x.astype(np.float32), (0, pad)).reshape(-1, _REMAP_COLS)
    my = np.pad(y.astype(np.float32), (0, pad)).reshape(-1, _REMAP_COLS)
    return cv2.remap(plane, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).ravel()[:n]


@register_descriptor("folded_orient_ms")
class FoldedOrientMS:
    """Multi-scale folded-orientation histograms with local contrast normalisation.

    Args:
        cells: cell sides in px, one 4 x 4-cell histogram per entry (window = 4 * cell).
        smoothing: Gaussian sigma (px) before the gradients.
        norm_sigma: sigma (px) of the local mean of the gradient magnitude that divides it;
            0 = no normalisation.
        clip: SIFT clipping of each normalised histogram; None = off.
    """

    name = "folded_orient_ms"

    def __init__(self, cells: Sequence[float] = (8.0, 16.0, 24.0), smoothing: float = 1.0,
                 norm_sigma: float = 4.0, clip: float | None = 0.2) -> None:
        cells = tuple(float(c) for c in cells)
        if not cells or min(cells) < 1:
            raise ValueError(f"cells must be a non-empty list of sides >= 1 px, got {cells}")
        if smoothing < 0 or norm_sigma < 0:
            raise ValueError(f"smoothing ({smoothing}) and norm_sigma ({norm_sigma}) must be >= 0")
        self.cells = cells
        self.smoothing = float(smoothing)
        self.norm_sigma = float(norm_sigma)
        self.clip = clip
        self.dim = len(cells) * _GRID * _GRID * _BINS

    def __repr__(self) -> str:
        return (f"FoldedOrientMS(cells={self.cells}, smoothing={self.smoothing}, "
                f"norm_sigma={self.norm_sigma}, clip={self.clip})")

    def orientation_planes(self, image: np.ndarray) -> np.ndarray:
        """float32 (8, H, W): normalised gradient magnitude split over 8 folded orientations."""
        img = np.asarray(image, dtype=np.float32)
        if img.ndim != 2:
            raise ValueError(f"{self.name} expects a grey (H, W) image, got shape {img.shape}")
        if self.smoothing > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.smoothing)
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        mag = np.sqrt(gx * gx + gy * gy)
        if self.norm_sigma > 0:
            mag = mag / (cv2.GaussianBlur(mag, (0, 0), self.norm_sigma) + 1e-3)
        pos = np.mod(np.arctan2(gy, gx), np.pi) / np.pi * _BINS
        b0 = np.floor(pos).astype(np.int64) % _BINS
        frac = (pos - np.floor(pos)).astype(np.float32)
        b1 = (b0 + 1) % _BINS
        planes = np.zeros((_BINS,) + img.shape, np.float32)
        for b in range(_BINS):
            planes[b] = mag * (np.where(b0 == b, 1.0 - frac, 0.0) + np.where(b1 == b, frac, 0.0))
        return planes

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """Descriptors at ``keypoints``.

        Args:
            image: float32 (H, W) grey image in [0, 1].
            keypoints: float32 (N, 2) (x, y), pixel centres at integers.

        Returns:
            float32 (N, dim) with L2-normalised rows, dim = 128 * len(cells).
        """
        kps = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
        n = kps.shape[0]
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        planes = self.orientation_planes(image)
        parts = []
        for cell in self.cells:
            smooth = [cv2.GaussianBlur(p, (0, 0), cell / 2.0) for p in planes]
            offs = (np.arange(_GRID, dtype=np.float32) - (_GRID - 1) / 2.0) * cell
            d = np.empty((n, _GRID, _GRID, _BINS), np.float32)
            for iy, dy in enumerate(offs):
                for ix, dx in enumerate(offs):
                    x, y = kps[:, 0] + dx, kps[:, 1] + dy
                    for b in range(_BINS):
                        d[:, iy, ix, b] = _sample(smooth[b], x, y)
            d = _l2(d.reshape(n, -1))
            if self.clip is not None:
                d = _l2(np.minimum(d, float(self.clip)))
            d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)  # RootSIFT
            parts.append(_l2(np.sqrt(np.maximum(d, 0.0))))
        return _l2(np.concatenate(parts, axis=1)).astype(np.float32)
