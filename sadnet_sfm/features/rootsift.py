"""RootSIFT dense descriptor (weight-free stand-in for the deep feature of eq. 12).

SIFT descriptors are computed with OpenCV at the given keypoints, at one fixed patch size and
(by default) upright orientation, then mapped to RootSIFT (Arandjelovic & Zisserman 2012:
L1-normalise, element-wise square root) and L2-normalised, so that the inner product of two
descriptors is the cosine score S_deep of eq. 12.
"""

from __future__ import annotations

import cv2
import numpy as np

from sadnet_sfm.features.base import register_descriptor
from sadnet_sfm.features.sift import rootsift_normalise

__all__ = ["RootSIFT"]

# OpenCV's SIFT descriptor window spans 4 x 4 bins of 3 * (size / 2) px each = 6 * size px.
_CV_WINDOW_PER_SIZE = 6.0


@register_descriptor("rootsift")
class RootSIFT:
    """RootSIFT at fixed scale.

    Args:
        patch_size: side in px of the square window the 4 x 4 x 8 histogram covers (OpenCV
            ``KeyPoint.size = patch_size / 6``). Default 32 px = four 8-px grid cells.
        upright: True (default) describes every keypoint at angle 0 (no rotation invariance,
            more discriminative for roughly upright views); False uses OpenCV's dominant
            gradient orientation of each keypoint.
    """

    name = "rootsift"
    dim = 128

    def __init__(self, patch_size: float = 32.0, upright: bool = True) -> None:
        if not patch_size > 0:
            raise ValueError(f"RootSIFT patch_size must be > 0 px, got {patch_size}")
        self.patch_size = float(patch_size)
        self.upright = bool(upright)

    def __repr__(self) -> str:
        return f"RootSIFT(patch_size={self.patch_size}, upright={self.upright})"

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """RootSIFT descriptors at ``keypoints``.

        Args:
            image: float32 (H, W) grey image in [0, 1].
            keypoints: float32 (N, 2) (x, y), pixel centres at integers.

        Returns:
            float32 (N, 128), L2-normalised rows.
        """
        image = np.asarray(image)
        if image.ndim != 2:
            raise ValueError(f"RootSIFT expects a grey (H, W) image, got shape {image.shape}")
        kps = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
        n = kps.shape[0]
        if n == 0:
            return np.zeros((0, self.dim), np.float32)
        img8 = np.clip(np.rint(image.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
        size = self.patch_size / _CV_WINDOW_PER_SIZE
        angle = 0.0 if self.upright else -1.0
        cv_kps = [cv2.KeyPoint(float(x), float(y), size, angle) for x, y in kps]
        if not self.upright:
            cv_kps = self._orient(img8, cv_kps)
        # one extractor per call: the descriptor may be called from several threads
        out_kps, desc = cv2.SIFT_create().compute(img8, cv_kps)
        if desc is None or len(out_kps) != n:
            raise ValueError(
                f"OpenCV SIFT returned {0 if desc is None else len(out_kps)} descriptors for "
                f"{n} keypoints; check that the keypoints lie inside the {image.shape} image"
            )
        return rootsift_normalise(desc)

    @staticmethod
    def _orient(img8: np.ndarray, kps: list) -> list:
        """Keypoints re-built with the Gaussian-weighted mean gradient direction (degrees)."""
        img = img8.astype(np.float32)
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
        sigma = max(kps[0].size * 1.5, 1.0)
        k = int(2 * round(3 * sigma) + 1)
        mx = cv2.GaussianBlur(gx, (k, k), sigma)
        my = cv2.GaussianBlur(gy, (k, k), sigma)
        h, w = img8.shape
        pts = np.array([kp.pt for kp in kps], np.float32)
        xi = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
        ang = np.degrees(np.arctan2(my[yi, xi], mx[yi, xi])) % 360.0
        # OpenCV's descriptor rotates by (360 - kp.angle); image y points down.
        return [
            cv2.KeyPoint(float(x), float(y), kps[0].size, float((360.0 - a) % 360.0))
            for (x, y), a in zip(pts, ang, strict=True)
        ]
