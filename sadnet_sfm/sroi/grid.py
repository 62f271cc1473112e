"""sROI grid keypoints: one keypoint per 1/stride cell of the semantic region (Sec. III-B).

SA-DNet matches on the 1/8 coarse grid (LoFTR-style), so every sROI cell carries exactly one
feature point. For multi-view SfM the point of a cell must be *repeatable* (the same surface
point in every view) so that pairwise matches chain into long COLMAP tracks; the default
``refine="dog"`` therefore moves each cell's point to the strongest fixed-scale
Difference-of-Gaussians extremum inside the cell, refined to sub-pixel accuracy.
"""

from __future__ import annotations

import numpy as np

from sadnet_sfm.types import ImageFeatures

__all__ = ["cell_mask_from_mask", "sroi_grid_keypoints", "cell_centers"]


def cell_mask_from_mask(mask: np.ndarray, stride: int = 8, min_coverage: float = 0.5) -> np.ndarray:
    """sROI at 1/stride: a cell belongs to the sROI when >= ``min_coverage`` of it is in the mask.

    Args:
        mask: bool (H, W), True = object (sROI).
        stride: cell side in px.
        min_coverage: fraction in (0, 1] of the cell's stride*stride pixels that must be True.

    Returns:
        bool (Hc, Wc) with Hc = H // stride, Wc = W // stride (partial border cells dropped).
    """
    raise NotImplementedError


def cell_centers(cells: np.ndarray, stride: int) -> np.ndarray:
    """Pixel centre (x, y) of grid cells.

    Args:
        cells: int (N, 2) (col, row).
        stride: cell side in px.

    Returns:
        float32 (N, 2): ``cells * stride + (stride - 1) / 2``.
    """
    return (np.asarray(cells, np.float32) * stride + (stride - 1) / 2.0).astype(np.float32)


def sroi_grid_keypoints(
    image: np.ndarray,
    mask: np.ndarray,
    stride: int = 8,
    refine: str = "dog",
    min_coverage: float = 0.5,
) -> ImageFeatures:
    """One keypoint per sROI cell, refined inside its cell.

    Args:
        image: float32 (H, W) grey image in [0, 1].
        mask: bool (H, W) sROI.
        stride: grid cell side in px (8 = the paper's 1/8 coarse level).
        refine: ``"dog"`` (strongest fixed-scale DoG extremum inside the cell, sub-pixel) or
            ``"center"`` (cell centre).
        min_coverage: see :func:`cell_mask_from_mask`.

    Returns:
        ImageFeatures with keypoints float32 (N, 2), cells int32 (N, 2) (col, row) in row-major
        cell order, cell_mask bool (Hc, Wc), ``descriptors`` and ``hol`` None.
    """
    raise NotImplementedError
