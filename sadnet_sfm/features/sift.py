"""OpenCV SIFT keypoints (DoG scale space, dominant orientation) with RootSIFT descriptors.

The one place that runs ``cv2.SIFT_create().detectAndCompute``: the SIFT matcher of
``reconstruct`` (sfm/pipeline.py), the pose refinement (sfm/pose_refine.py) and the coarse
features of the canonical frames (sroi/canonical.py). RootSIFT: Arandjelovic & Zisserman
2012 (L1-normalise, element-wise square root), then L2-normalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["SiftFeatures", "detect_rootsift", "rootsift_normalise"]


@dataclass(frozen=True)
class SiftFeatures:
    """SIFT keypoints of one image.

    Attributes:
        keypoints: float32 (N, 2) (x, y), pixel centres at integers (OpenCV's and ours).
        descriptors: float32 (N, 128), L2-normalised RootSIFT.
        angles: float32 (N,), OpenCV's keypoint orientation (degrees).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    angles: np.ndarray

    @staticmethod
    def empty() -> SiftFeatures:
        return SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32),
                            np.zeros(0, np.float32))


def rootsift_normalise(desc: np.ndarray) -> np.ndarray:
    """SIFT (N, 128) (non-negative) -> RootSIFT float32 (N, 128) with unit L2 rows."""
    desc = np.asarray(desc, np.float32)
    desc = desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
    desc = np.sqrt(desc)
    desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    return desc.astype(np.float32, copy=False)


def detect_rootsift(image: np.ndarray, mask: np.ndarray | None, max_features: int = 4096,
                    min_keypoints: int = 1, contrast: float = 0.04) -> SiftFeatures:
    """OpenCV SIFT keypoints inside ``mask`` with RootSIFT descriptors.

    Args:
        image: grey (H, W), float32 in [0, 1] (rounded to uint8) or uint8.
        mask: bool (H, W), True = where keypoints may lie; None = the whole image.
        max_features: OpenCV's ``nfeatures`` (the strongest kept; 0 = all).
        min_keypoints: fewer keypoints than this give an empty result.
        contrast: OpenCV's ``contrastThreshold`` (its default 0.04; COLMAP's SIFT peak
            threshold corresponds to about 0.02).

    Returns:
        :class:`SiftFeatures` (empty when fewer than ``min_keypoints`` were found).
    """
    image = np.asarray(image)
    if image.ndim != 2 or (mask is not None and np.shape(mask) != image.shape):
        raise ValueError(f"image {image.shape} must be grey (H, W) and the mask "
                         f"{None if mask is None else np.shape(mask)} the same size")
    img8 = image if image.dtype == np.uint8 else (
        np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8))
    m8 = None if mask is None else np.asarray(mask, bool).astype(np.uint8) * 255
    sift = cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=float(contrast))
    kps, desc = sift.detectAndCompute(img8, m8)
    if desc is None or len(kps) == 0 or len(kps) < min_keypoints:
        return SiftFeatures.empty()
    xy = np.array([k.pt for k in kps], np.float32)
    angles = np.array([k.angle for k in kps], np.float32)
    return SiftFeatures(xy, rootsift_normalise(desc), angles)
