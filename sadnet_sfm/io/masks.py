"""Object masks of an image set: read, resize, and which keypoints fall inside."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from sadnet_sfm.io.images import image_size, mask_path_for, read_mask

logger = logging.getLogger("sadnet_sfm")


def resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """bool ``shape``: ``mask`` (bool (H, W)) resized by nearest neighbour."""
    if mask.shape == shape:
        return mask
    out = cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return out.astype(bool)


def inside_mask(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """bool (N,): keypoints float (N, 2) (pixel centres at integers) on a True pixel of
    ``mask`` bool (H, W); points beyond the border take the nearest border pixel."""
    h, w = mask.shape
    col = np.clip(np.floor(xy[:, 0] + 0.5).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(xy[:, 1] + 0.5).astype(np.int64), 0, h - 1)
    return mask[row, col]


def load_masks(
    images_dir: Path, masks_dir: Path | None, names: list[str]
) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, int]]]:
    """(mask bool (H, W) per image name, its image's (W, H)); ``masks_dir`` None = whole
    images. A mask with no object pixel is logged (that image cannot be registered)."""
    sizes, masks = {}, {}
    for n in names:
        w, h = image_size(images_dir / n)
        sizes[n] = (w, h)
        if masks_dir is None:
            masks[n] = np.ones((h, w), bool)
        else:
            path = mask_path_for(masks_dir, n)
            masks[n] = read_mask(path, (h, w))
            if not masks[n].any():
                logger.warning("mask %s is empty (no nonzero pixel): image %s gets no "
                               "keypoints and cannot be registered", path, n)
    return masks, sizes
