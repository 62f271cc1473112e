"""RANSAC outlier gate before the TPS fit (paper Sec. III-B, last paragraph).

The paper removes mismatches with RANSAC and fits the TPS to the rest. A TPS itself has
no minimal sample, so the gate uses a looser global model with OpenCV's USAC_MAGSAC
(MAGSAC++: the threshold is the *maximum* residual, it marginalises over noise scales):

- ``"homography"`` (default): an object at a distance seen by two nearby cameras is close
  to a homography; the non-rigid residual of the objects in msrs_flow / IR-VIS rigs is a
  few pixels, so a loose threshold (default 10 px at working resolution, i.e. above the
  paper's 8 px correctness radius) keeps good matches and drops the gross errors;
- ``"affine"``: cv2.estimateAffine2D (6 dof), for very few matches (>= 3);
- ``"fundamental"``: cv2.findFundamentalMat, the loosest (a point-to-line distance, only a
  1-D constraint), for views with real parallax;
- ``"none"``: keep everything.

Too few matches for the model (``MIN_MATCHES``) -> all True plus a warning: there is no
evidence to reject anything and the caller decides (e.g. the TPS fit then refuses or a
fallback is used). A model estimation that fails on enough matches (no consensus) -> all
False plus a warning.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

logger = logging.getLogger("sadnet_sfm")

__all__ = ["ransac_inliers", "MIN_MATCHES", "MODELS"]

MODELS = ("homography", "affine", "fundamental", "none")
#: minimum number of matches each model needs (fundamental: 8 for a stable 8-point sample)
MIN_MATCHES = {"homography": 4, "affine": 3, "fundamental": 8, "none": 0}


def ransac_inliers(
    pts0: np.ndarray,
    pts1: np.ndarray,
    model: str = "homography",
    threshold: float = 10.0,
    confidence: float = 0.999,
    max_iters: int = 10000,
    seed: int | None = 0,
) -> np.ndarray:
    """Inlier mask of the matches ``pts0[k] <-> pts1[k]`` under a global ``model``.

    Args:
        pts0: float (K, 2) points (x, y) in image 0, pixels.
        pts1: float (K, 2) matching points in image 1.
        model: one of ``MODELS`` (see the module docstring).
        threshold: maximum residual in pixels (reprojection error for homography/affine,
            point-to-epipolar-line distance for the fundamental matrix).
        confidence: RANSAC confidence.
        max_iters: maximum RANSAC iterations.
        seed: seeds OpenCV's RNG (cv2.setRNGSeed) for reproducible masks; None = don't.

    Returns:
        bool (K,) inlier mask.

    Raises:
        ValueError: unknown model or mismatched shapes.
    """
    if model not in MODELS:
        raise ValueError(f"unknown RANSAC model {model!r}; choose one of {MODELS}")
    pts0 = np.asarray(pts0, dtype=np.float64).reshape(-1, 2)
    pts1 = np.asarray(pts1, dtype=np.float64).reshape(-1, 2)
    if pts0.shape != pts1.shape:
        raise ValueError(f"ransac_inliers: {pts0.shape} points in image 0 vs {pts1.shape} in 1")
    k = pts0.shape[0]
    if model == "none":
        return np.ones(k, dtype=bool)
    if k < MIN_MATCHES[model]:
        logger.warning("RANSAC %s gate skipped: %d matches < %d needed; keeping all",
                       model, k, MIN_MATCHES[model])
        return np.ones(k, dtype=bool)
    if seed is not None:
        cv2.setRNGSeed(int(seed))
    try:
        if model == "homography":
            _, inl = cv2.findHomography(pts0, pts1, cv2.USAC_MAGSAC, float(threshold),
                                        maxIters=int(max_iters), confidence=float(confidence))
        elif model == "affine":
            _, inl = cv2.estimateAffine2D(pts0, pts1, method=cv2.USAC_MAGSAC,
                                          ransacReprojThreshold=float(threshold),
                                          maxIters=int(max_iters), confidence=float(confidence))
        else:
            _, inl = cv2.findFundamentalMat(pts0, pts1, cv2.USAC_MAGSAC, float(threshold),
                                            float(confidence), int(max_iters))
    except cv2.error as exc:
        logger.warning("RANSAC %s failed on %d matches (%s); rejecting all", model, k, exc)
        return np.zeros(k, dtype=bool)
    if inl is None:
        logger.warning("RANSAC %s found no consistent model on %d matches; rejecting all",
                       model, k)
        return np.zeros(k, dtype=bool)
    return inl.reshape(-1).astype(bool)
