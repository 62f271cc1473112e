"""The matchers of the Table II evaluation (:mod:`sadnet_sfm.registration.eval_matching`):
HDM (two-stage and plain), identity, folded dense SIFT and the OpenCV keypoint baselines,
each as a function returning its matched points."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.matching.guided import guided_hdm_match
from sadnet_sfm.matching.hdm import hdm_match

__all__ = ["METHODS", "available_methods", "in_mask", "runners"]

#: every method, in report order
METHODS = (
    "hdm", "hdm_plain", "identity", "dense_sift",
    "sift_roi", "orb_roi", "akaze_roi", "sift_full", "orb_full", "akaze_full",
)


def available_methods() -> tuple[str, ...]:
    """The methods of :data:`METHODS` this OpenCV build can run (OpenCV 5 moved AKAZE out of
    the main modules)."""
    return tuple(m for m in METHODS if not m.startswith("akaze") or hasattr(cv2, "AKAZE_create"))


def _mutual_bf(d0: np.ndarray, d1: np.ndarray, norm: int) -> np.ndarray:
    if d0 is None or d1 is None or len(d0) == 0 or len(d1) == 0:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(norm, crossCheck=True)
    ms = bf.match(d0, d1)
    return np.asarray([(m.queryIdx, m.trainIdx) for m in ms], np.int64).reshape(-1, 2)


def _opencv_detector(name: str):
    if name == "sift":
        return cv2.SIFT_create(), cv2.NORM_L2
    if name == "orb":
        return cv2.ORB_create(nfeatures=5000), cv2.NORM_HAMMING
    if name == "akaze" and hasattr(cv2, "AKAZE_create"):
        return cv2.AKAZE_create(threshold=1e-4), cv2.NORM_HAMMING
    raise ValueError(f"unknown OpenCV method {name!r}")


def _opencv_match(name: str, ir: np.ndarray, vi: np.ndarray, mask0: np.ndarray,
                  mask1: np.ndarray, restrict: bool) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV keypoints + mutual NN; (pts0 (K, 2), pts1 (K, 2)) inside the sROIs."""
    det, norm = _opencv_detector(name)
    u0 = np.ascontiguousarray(np.clip(ir * 255.0 + 0.5, 0, 255).astype(np.uint8))
    u1 = np.ascontiguousarray(np.clip(vi * 255.0 + 0.5, 0, 255).astype(np.uint8))
    mk0 = mask0.astype(np.uint8) * 255 if restrict else None
    mk1 = mask1.astype(np.uint8) * 255 if restrict else None
    k0, d0 = det.detectAndCompute(u0, mk0)
    k1, d1 = det.detectAndCompute(u1, mk1)
    m = _mutual_bf(d0, d1, norm)
    if len(m) == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    p0 = np.asarray([k0[i].pt for i in m[:, 0]], np.float32)
    p1 = np.asarray([k1[j].pt for j in m[:, 1]], np.float32)
    inside = in_mask(mask0, p0) & in_mask(mask1, p1)
    return p0[inside], p1[inside]


def in_mask(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    xi = np.floor(pts[:, 0] + 0.5).astype(np.int64)
    yi = np.floor(pts[:, 1] + 0.5).astype(np.int64)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(pts), dtype=bool)
    out[ok] = mask[yi[ok], xi[ok]]
    return out



def runners(base0: Any, base1: Any, ir: np.ndarray, vi: np.ndarray, mask0: np.ndarray,
             mask1: np.ndarray, confs: Any
             ) -> dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]]:
    """Per method: a function returning its matched points (infrared, visible)."""

    def pts(m: np.ndarray, f0=base0, f1=base1) -> tuple[np.ndarray, np.ndarray]:
        return f0.keypoints[m[:, 0]], f1.keypoints[m[:, 1]]

    def identity() -> tuple[np.ndarray, np.ndarray]:
        p = base0.keypoints[in_mask(mask1, base0.keypoints)]
        return p, p.copy()

    def dense_sift() -> tuple[np.ndarray, np.ndarray]:
        a = replace(base0, descriptors=confs.sift_desc(ir, base0.keypoints))
        b = replace(base1, descriptors=confs.sift_desc(vi, base1.keypoints))
        return pts(hdm_match(a, b, confs.sift)[0], a, b)

    runners: dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]] = {
        "hdm": lambda: pts(guided_hdm_match(base0, base1, confs.guided)[0]),
        "hdm_plain": lambda: pts(hdm_match(base0, base1, confs.plain)[0]),
        "identity": identity,
        "dense_sift": dense_sift,
    }
    for det in ("sift", "orb", "akaze"):
        for restrict, tag in ((True, "roi"), (False, "full")):
            runners[f"{det}_{tag}"] = (lambda det=det, restrict=restrict:
                                       _opencv_match(det, ir, vi, mask0, mask1, restrict))
    return runners

