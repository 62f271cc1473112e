"""In-memory conventions shared by every stage.

- keypoints: float32 (N, 2), (x, y) in pixels of the image they were detected in,
  pixel centres at integer coordinates (COLMAP's +0.5 is added only in sfm/database.py);
- cells: int32 (N, 2), (col, row) of the sROI grid cell (stride ``stride`` px) holding
  each keypoint;
- cell_mask: bool (Hc, Wc), the sROI at 1/stride (the paper's R at 1/8);
- matches: int64 (K, 2), indices into keypoints0 / keypoints1;
- masks: bool (H, W), True = object (sROI).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ImageFeatures:
    """sROI grid features of one image (paper Sec. III-B)."""

    keypoints: np.ndarray  # float32 (N, 2), working-resolution pixels
    cells: np.ndarray  # int32 (N, 2), (col, row) grid cell of each keypoint
    cell_mask: np.ndarray  # bool (Hc, Wc), sROI at 1/stride
    stride: int
    descriptors: np.ndarray | None = None  # float32 (N, D), L2-normalised deep/dense descriptor
    hol: np.ndarray | None = None  # float32 (N, 116), HOL histograms (eqs. 9-10)
    scale: float = 1.0  # working-resolution pixel = scale * original pixel; divide to go back
    scores: np.ndarray | None = None  # float32 (N,), keypoint strength (|DoG| peak), or None

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def subset(self, keep: np.ndarray) -> ImageFeatures:
        """The features of the points selected by ``keep`` (bool (N,) or indices); the
        sROI (``cell_mask``) is unchanged, so HOL histograms stay valid."""
        return ImageFeatures(
            keypoints=self.keypoints[keep],
            cells=self.cells[keep],
            cell_mask=self.cell_mask,
            stride=self.stride,
            descriptors=None if self.descriptors is None else self.descriptors[keep],
            hol=None if self.hol is None else self.hol[keep],
            scale=self.scale,
            scores=None if self.scores is None else self.scores[keep],
        )

    def keypoints_original(self) -> np.ndarray:
        """Keypoints in original-image pixels (pixel centres at integers)."""
        return (self.keypoints + 0.5) / self.scale - 0.5
