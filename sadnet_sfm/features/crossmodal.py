"""Cross-modal dense descriptor for infrared vs visible images: SIFT on folded orientations.

Infrared and visible intensities differ non-linearly and often invert (a warm person is
bright in infrared, dark clothes in visible), which flips the gradient direction by 180
degrees. Folding the gradient orientation to [0, 180) makes the histogram invariant to
such contrast inversion (as in MI-based / phase-based multimodal descriptors). Layout as
SIFT (Lowe 2004): 4 x 4 spatial cells x 8 orientation bins = 128 values, Gaussian window,
trilinear-style (orientation-linear, spatial via box-filtered cells sampled bilinearly)
binning, normalise - clip 0.2 - renormalise, then optionally RootSIFT.

Vectorised: the 8 magnitude-weighted orientation planes of the whole image are built once
and box-filtered over a cell; each descriptor samples the 16 cell centres of every plane
(cv2.remap, bilinear), so describing many points (e.g. for a fine search) is cheap.
Registered as ``"dense_sift_folded"``. Upright (no rotation invariance): IR/visible rigs
are mounted side by side.
"""

from __future__ import annotations

import cv2
import numpy as np

from sadnet_sfm.features.base import register_descriptor

__all__ = ["FoldedDenseSIFT"]

_BINS = 8
_CELLS = 4


@register_descriptor("dense_sift_folded")
class FoldedDenseSIFT:
    """SIFT-like descriptor on gradient orientations folded to [0, pi) (contrast-invariant).

    Args:
        patch_size: side in px of the 4 x 4-cell window (cell = patch_size / 4). Default 32.
        smoothing: Gaussian sigma (px) applied before the gradients (0 = none).
        root: apply RootSIFT (L1 normalise, square root) before the final L2 normalisation.
        clip: SIFT's clipping of the normalised histogram (0.2); None = no clipping.
    """

    name = "dense_sift_folded"
    dim = _CELLS * _CELLS * _BINS

    def __init__(self, patch_size: float = 32.0, smoothing: float = 1.0, root: bool = True,
                 clip: float | None = 0.2) -> None:
        if not patch_size >= 4:
            raise ValueError(f"patch_size must be >= 4 px, got {patch_size}")
        self.patch_size = float(patch_size)
        self.smoothing = float(smoothing)
        self.root = bool(root)
        self.clip = clip

    def __repr__(self) -> str:
        return (f"FoldedDenseSIFT(patch_size={self.patch_size}, smoothing={self.smoothing}, "
                f"root={self.root}, clip={self.clip})")

    def orientation_planes(self, image: np.ndarray) -> np.ndarray:
        """float32 (8, H, W): gradient magnitude split linearly over 8 folded-orientation
        bins of pi/8 and box-filtered over one cell (cell = patch_size / 4)."""
        img = np.asarray(image, dtype=np.float32)
        if img.ndim != 2:
            raise ValueError(f"{self.name} expects a grey (H, W) image, got shape {img.shape}")
        if self.smoothing > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.smoothing)
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1)
        mag = np.sqrt(gx * gx + gy * gy)
        theta = np.mod(np.arctan2(gy, gx), np.pi)  # folded to [0, pi)
        pos = theta / (np.pi / _BINS)
        b0 = np.floor(pos).astype(np.int64) % _BINS
        frac = (pos - np.floor(pos)).astype(np.float32)
        b1 = (b0 + 1) % _BINS
        cell = max(1, int(round(self.patch_size / _CELLS)))
        planes = np.zeros((_BINS,) + img.shape, np.float32)
        for b in range(_BINS):
            w = np.where(b0 == b, 1.0 - frac, 0.0) + np.where(b1 == b, frac, 0.0)
            planes[b] = cv2.boxFilter((mag * w).astype(np.float32), -1, (cell, cell),
                                      normalize=True, borderType=cv2.BORDER_CONSTANT)
        return planes

    def describe_planes(self, planes: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """Descriptors float32 (N, 128) at ``keypoints`` (N, 2) from :meth:`orientation_planes`."""
        kps = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
        n = kps.shape[0]
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        cell = self.patch_size / _CELLS
        offs = (np.arange(_CELLS, dtype=np.float32) - (_CELLS - 1) / 2.0) * cell
        ox, oy = np.meshgrid(offs, offs)  # (4, 4), row = y cell, col = x cell
        mx = (kps[:, 0, None] + ox.ravel()[None, :]).astype(np.float32)  # (N, 16)
        my = (kps[:, 1, None] + oy.ravel()[None, :]).astype(np.float32)
        # SIFT's Gaussian window, sigma = half the window
        sig = 0.5 * self.patch_size
        gw = np.exp(-(ox.ravel() ** 2 + oy.ravel() ** 2) / (2 * sig * sig)).astype(np.float32)
        desc = np.empty((n, _CELLS * _CELLS, _BINS), np.float32)
        step = 16384  # cv2.remap needs maps with fewer than SHRT_MAX rows
        for s in range(0, n, step):
            for b in range(_BINS):
                desc[s : s + step, :, b] = cv2.remap(
                    planes[b], mx[s : s + step], my[s : s + step], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0) * gw
        desc = np.maximum(desc.reshape(n, self.dim), 0.0)  # box-filter round-off
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        if self.clip is not None:
            np.minimum(desc, float(self.clip), out=desc)
            desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        if self.root:
            desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
            np.sqrt(desc, out=desc)
            desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return desc

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """Descriptors at ``keypoints``.

        Args:
            image: float32 (H, W) grey image in [0, 1].
            keypoints: float32 (N, 2) (x, y), pixel centres at integers.

        Returns:
            float32 (N, 128), L2-normalised rows (all-zero patches give zero rows).
        """
        return self.describe_planes(self.orientation_planes(image), keypoints)
