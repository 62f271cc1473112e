"""The data of the canonical-frame stage (:mod:`sadnet_sfm.sroi.canonical`): its options,
each view's coarse features, a pair's similarity and a view's canonical frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CanonicalConfig:
    """Options of the canonical rotation / scale stage.

    Attributes:
        long_side: the mask's bounding box is resized to this long side (px) for the coarse
            SIFT pass.
        max_features: SIFT points per image in the coarse pass.
        ratio: Lowe ratio of the coarse matches.
        ransac_px: RANSAC threshold of the similarity, px of the ``long_side`` crop (loose:
            between views of a 3-D object a similarity is only an approximation).
        min_inliers: a pair's similarity enters the averaging with at least this many inliers.
        snap_deg: a canonical angle within this of a multiple of 90 deg is set to it (0 deg:
            no warp; 90, 180, 270: an exact pixel permutation). The upright grid matcher
            tolerates such a residual rotation.
        snap_scale: a canonical scale within this factor of 1 is set to 1. Canonical scales
            are never below 1 (a view is enlarged, never reduced).
        tolerance_deg, tolerance_scale: a pair's residual rotation / scale between the two
            canonical frames that the grid matcher tolerates; an image keeps the identity
            while that agrees with more of its pairs than its averaged similarity.
        upright_fraction: a set whose pairs disagree with the identity (beyond the
            tolerances) for less than this share of their inliers is taken as upright: no
            view is then turned, and only single views most of whose pairs disagree are
            rescaled. A set with fewer rotated views than that is thus left as it is.
        max_scale: canonical scales are clipped to [1, max_scale].
        orientation_vote: keep only the matches whose SIFT orientation difference agrees
            (within 20 deg) with the pair's most common one before the RANSAC similarity.
        margin_px: the warped canvas covers the mask's bounding box plus this margin (px of
            the warped image; the descriptor patch is 32 px).
        pair_frames: match the pairs whose canonical frames disagree beyond the tolerances
            once more in the frame their own similarity gives (:func:`canonical.pair_frames`).
        pair_step_deg, pair_step_scale: those frames' angles are rounded to multiples of
            ``pair_step_deg`` and their scales to powers of ``pair_step_scale``, so that
            the pairs of one view share its extra frames.
    """

    long_side: int = 256
    max_features: int = 300
    ratio: float = 0.85
    ransac_px: float = 20.0
    min_inliers: int = 12
    snap_deg: float = 20.0
    snap_scale: float = 1.3
    tolerance_deg: float = 20.0
    tolerance_scale: float = 1.3
    upright_fraction: float = 0.25
    max_scale: float = 3.0
    margin_px: int = 24
    orientation_vote: bool = True
    pair_frames: bool = True
    pair_step_deg: float = 15.0
    pair_step_scale: float = 2.0**0.25

    def __post_init__(self) -> None:
        if self.long_side < 64 or self.max_features < 8:
            raise ValueError(f"CanonicalConfig: long_side >= 64 and max_features >= 8, got "
                             f"{self.long_side}, {self.max_features}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"CanonicalConfig.ratio must be in (0, 1], got {self.ratio}")
        if not 0.0 <= self.snap_deg < 45.0:
            raise ValueError(f"CanonicalConfig.snap_deg must be in [0, 45), got {self.snap_deg}")
        if self.snap_scale < 1.0 or self.max_scale < 1.0:
            raise ValueError("CanonicalConfig: snap_scale and max_scale must be >= 1, got "
                             f"{self.snap_scale}, {self.max_scale}")
        if self.min_inliers < 3:
            raise ValueError(f"CanonicalConfig.min_inliers must be >= 3, got {self.min_inliers}")
        if not 0.0 < self.pair_step_deg <= 2.0 * self.tolerance_deg or self.pair_step_scale <= 1.0:
            raise ValueError("CanonicalConfig: pair_step_deg must be in (0, 2 tolerance_deg] and "
                             f"pair_step_scale > 1, got {self.pair_step_deg}, "
                             f"{self.pair_step_scale}")


@dataclass
class CoarseFeatures:
    """Coarse SIFT points of one image, in the pixels of the image given."""

    keypoints: np.ndarray  # float32 (N, 2)
    descriptors: np.ndarray  # float32 (N, 128), L2-normalised RootSIFT
    size: float  # long side (px) of the mask's bounding box
    angles: np.ndarray | None = None  # float32 (N,), SIFT orientation (deg, clockwise)


@dataclass(frozen=True)
class PairSimilarity:
    """x_j ~ scale * R(angle) x_i + t between images i and j (pixels of the images given)."""

    i: int
    j: int
    angle_deg: float
    scale: float
    num_inliers: int


@dataclass(frozen=True)
class Canonical:
    """Canonical similarity of one image: rotate by ``angle_deg``, scale by ``scale``."""

    angle_deg: float = 0.0
    scale: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.angle_deg == 0.0 and self.scale == 1.0


def wrap_deg(deg: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) in (-180, 180]."""
    return -((180.0 - np.asarray(deg, np.float64)) % 360.0 - 180.0)
