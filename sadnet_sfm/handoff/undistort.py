"""Undistortion to PINHOLE with pycolmap, and the same pixel maps for the masks.

The images are undistorted by ``pycolmap.undistort_images`` (COLMAP's image undistorter:
``UndistortCamera`` + ``WarpImageBetweenCameras``, bilinear). The masks go through the
same camera mapping, computed here from the same pair of ``pycolmap.Camera`` objects:
target pixel (col, row) -> COLMAP point (col + 0.5, row + 0.5) -> ``cam_from_img`` of the
undistorted camera -> ``img_from_cam`` of the original camera -> the original pixel that
contains that point (nearest neighbour, no new label values). Outside the original image
the mask is False, as COLMAP fills such image pixels with black.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pycolmap

logger = logging.getLogger("sadnet_sfm")


def undistort_options() -> pycolmap.UndistortCameraOptions:
    """COLMAP's default undistortion options (no blank pixels, scale in [0.2, 2])."""
    return pycolmap.UndistortCameraOptions()


def source_coordinates(source: pycolmap.Camera, target: pycolmap.Camera) -> np.ndarray:
    """float64 (H_t, W_t, 2): the COLMAP image coordinates (x, y) in ``source`` seen by
    each pixel of ``target`` (pixel (col, row) covers [col, col + 1) x [row, row + 1))."""
    w, h = int(target.width), int(target.height)
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5,
                             np.arange(h, dtype=np.float64) + 0.5)
    pix = np.stack([cols.ravel(), rows.ravel()], axis=1)
    normalized = target.cam_from_img(pix)
    rays = np.concatenate([normalized, np.ones((len(normalized), 1))], axis=1)
    src = source.img_from_cam(rays, check_cheirality=False)
    return np.asarray(src, dtype=np.float64).reshape(h, w, 2)


def warp_mask(mask: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Nearest-neighbour warp of a bool (H, W) mask by ``coords`` (H_t, W_t, 2) (from
    :func:`source_coordinates`) -> bool (H_t, W_t); False outside the source image."""
    h, w = mask.shape
    x, y = coords[..., 0], coords[..., 1]
    ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    col = np.clip(np.floor(np.where(ok, x, 0)).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(np.where(ok, y, 0)).astype(np.int64), 0, h - 1)
    return mask[row, col] & ok


def warp_image_bilinear(image: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Bilinear warp of a uint8 (H, W[, C]) image by ``coords`` (as COLMAP's warper does;
    black outside). Used to check that the mask maps are the image maps."""
    import cv2

    mx = (coords[..., 0] - 0.5).astype(np.float32)
    my = (coords[..., 1] - 0.5).astype(np.float32)
    return cv2.remap(image, mx, my, interpolation=cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def undistort_workspace(
    model_dir: Path, images_dir: Path, workspace: Path, image_names: list[str] | None = None
) -> pycolmap.Reconstruction:
    """Run ``pycolmap.undistort_images`` (output type COLMAP) into ``workspace``.

    Writes ``workspace/images/<name>`` (undistorted), ``workspace/sparse/`` (PINHOLE cameras,
    undistorted 2D points), ``workspace/stereo/`` (patch-match.cfg, fusion.cfg) and the
    ``run-colmap-*.sh`` scripts. Returns the undistorted reconstruction.
    """
    workspace.mkdir(parents=True, exist_ok=True)
    pycolmap.undistort_images(
        str(workspace), str(model_dir), str(images_dir),
        image_names=list(image_names or []), output_type="COLMAP",
        undistort_options=undistort_options(),
    )
    sparse = workspace / "sparse"
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        raise RuntimeError(f"pycolmap.undistort_images wrote no model to {sparse}; check "
                           f"that the images of {model_dir} are in {images_dir}")
    return pycolmap.Reconstruction(str(sparse))
