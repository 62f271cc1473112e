"""sROI sources by name: where the semantic region of interest R of an image comes from.

The paper's SAM network (Sec. III-A) predicts R; until a learned one is plugged in the
user supplies it. Every source is a function ``source(image, **options) -> bool (H, W)``
registered under a name:

- ``"mask"``: a mask file (``path=``); any size, resized nearest-neighbour to the image;
  nonzero = object.
- ``"boxes"``: a YOLO box file (``path=``, ``classes=`` default ``(0,)`` = person), or
  boxes given directly (``boxes=`` list of :class:`~sadnet_sfm.io.boxes.YoloBox` or float
  (K, 4) pixel corners). ``tighten=`` picks how each box becomes a region:

  * ``"none"`` (default): the filled box;
  * ``"hot"``: for infrared (white-hot) images, the hot region inside each box: Otsu
    threshold of the box's grey levels, largest connected component, holes filled;
  * ``"cold"``: the same for black-hot infrared (the dark region);
  * ``"grabcut"``: for visible images, GrabCut (``grabcut_iters=`` 3) seeded by the box.

  A tightening that finds nothing (flat box, GrabCut failure) falls back to the box.
- ``"full"``: the whole image.
- ``"sam"``: the learned SAM network (``sadnet_sfm.models.sam``, paper Sec. III-A) run on
  this image alone (``weights=`` a ``pipelines/train_sam.py`` checkpoint, ``classes=``
  class names, default every class of the weights, ``grow_px=`` 8: one sROI grid cell, so
  that the grid cells on the object's boundary stay in, ``device=``); the loaded network is
  kept per weights file.

Use :func:`get_sroi` to build a mask by name; :func:`register_sroi_source` adds a source.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from sadnet_sfm.io.boxes import YoloBox, boxes_to_mask, boxes_to_xyxy, read_yolo_boxes

logger = logging.getLogger("sadnet_sfm")

__all__ = ["register_sroi_source", "get_sroi", "list_sroi_sources", "tighten_box"]

SroiSource = Callable[..., np.ndarray]
_SOURCES: dict[str, SroiSource] = {}

TIGHTEN_MODES = ("none", "hot", "cold", "grabcut")


def register_sroi_source(name: str) -> Callable[[SroiSource], SroiSource]:
    """Decorator registering ``fn(image, **options) -> bool (H, W)`` as sROI source ``name``."""

    def decorator(fn: SroiSource) -> SroiSource:
        _SOURCES[name] = fn
        return fn

    return decorator


def list_sroi_sources() -> list[str]:
    """Sorted names of the registered sROI sources."""
    return sorted(_SOURCES)


def get_sroi(name: str, image: np.ndarray, **options: Any) -> np.ndarray:
    """sROI of ``image`` from source ``name``.

    Args:
        name: a registered source (``"mask"``, ``"boxes"``, ``"full"``, ...).
        image: uint8 or float (H, W) grey or (H, W, 3) RGB image the sROI belongs to.
        **options: the source's options (see the module docstring).

    Returns:
        bool (H, W) mask, True = object.

    Raises:
        ValueError: unknown source name or bad option.
    """
    if name not in _SOURCES:
        raise ValueError(f"unknown sROI source {name!r}; registered sources: {list_sroi_sources()}")
    mask = _SOURCES[name](image, **options)
    if mask.dtype != bool or mask.shape != image.shape[:2]:
        raise ValueError(f"sROI source {name!r} returned {mask.dtype} {mask.shape}, "
                         f"expected bool {image.shape[:2]}")
    if not mask.any():
        logger.warning("sROI source %r gave an empty region", name)
    return mask


def _grey_u8(image: np.ndarray) -> np.ndarray:
    img = image
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        scale = 255.0 if float(np.nanmax(img)) <= 1.0 else 1.0
        img = np.clip(np.rint(img.astype(np.float32) * scale), 0, 255).astype(np.uint8)
    return img


def _rgb_u8(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return np.repeat(_grey_u8(image)[..., None], 3, axis=2)
    img = image[..., :3]
    if img.dtype != np.uint8:
        scale = 255.0 if float(np.nanmax(img)) <= 1.0 else 1.0
        img = np.clip(np.rint(img.astype(np.float32) * scale), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


_SAM_CACHE: dict[tuple[str, float, str], Any] = {}


@register_sroi_source("sam")
def sam_sroi(image: np.ndarray, weights: str | Path | None = None,
             classes: Sequence[str] | None = None, grow_px: int = 8,
             device: str = "cpu") -> np.ndarray:
    """sROI predicted by a trained SAM network from ``image`` alone, grown by ``grow_px``."""
    if weights is None:
        raise ValueError("sROI source 'sam' needs weights=<checkpoint of pipelines/train_sam.py>")
    from sadnet_sfm.models.sam import load_sam
    from sadnet_sfm.segment.learned import sam_masks

    path = Path(weights)
    key = (str(path.resolve()), path.stat().st_mtime if path.is_file() else 0.0, device)
    if key not in _SAM_CACHE:
        _SAM_CACHE.clear()
        _SAM_CACHE[key] = load_sam(path).to(device)
    model = _SAM_CACHE[key]
    known = model.conf.classes
    wanted = tuple(known if classes is None else classes)
    bad = [c for c in wanted if c not in known]
    if bad:
        raise ValueError(f"SAM weights {path} know the classes {list(known)}, not {bad}")
    masks = sam_masks(model, _rgb_u8(image) if model.conf.in_channels == 3
                      else _grey_u8(image), device)
    mask = masks[[known.index(c) for c in wanted]].any(axis=0)
    if grow_px > 0 and mask.any():
        size = 2 * int(grow_px) + 1
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((size, size), np.uint8)) > 0
    return mask


@register_sroi_source("full")
def full_sroi(image: np.ndarray) -> np.ndarray:
    """The whole image as sROI."""
    return np.ones(image.shape[:2], dtype=bool)


@register_sroi_source("mask")
def mask_sroi(image: np.ndarray, path: str | Path | None = None) -> np.ndarray:
    """sROI from a mask file of any size (nearest-neighbour resize to the image; >0 = object)."""
    if path is None:
        raise ValueError("sROI source 'mask' needs path=<mask file>")
    from sadnet_sfm.io.images import read_mask

    mask = read_mask(path)
    h, w = image.shape[:2]
    if mask.shape != (h, w):
        mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return mask


@register_sroi_source("hot")
def hot_sroi(image: np.ndarray, fraction: float = 0.08, min_area: float = 0.001,
             grow_px: int = 4) -> np.ndarray:
    """sROI of an infrared image from its own pixels: the warmest objects.

    Pixels above the ``1 - fraction`` intensity quantile, opened and closed with a 3x3
    kernel, holes filled, components smaller than ``min_area`` of the image dropped, then
    grown by ``grow_px``. For white-hot infrared (people, engines and tyres are bright);
    invert a black-hot image first. Falls back to the whole image when nothing remains.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"hot sROI: fraction must be in (0, 1), got {fraction}")
    grey = _grey_u8(image)
    fg = grey > np.quantile(grey, 1.0 - fraction)
    kernel = np.ones((3, 3), np.uint8)
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    fg = ndimage.binary_fill_holes(cv2.morphologyEx(fg, cv2.MORPH_CLOSE, kernel) > 0)
    labels, n = ndimage.label(fg)
    if n:
        sizes = np.bincount(labels.ravel())
        keep = sizes >= min_area * fg.size
        keep[0] = False
        fg = keep[labels]
    if not fg.any():
        return np.ones(grey.shape, dtype=bool)
    if grow_px > 0:
        size = 2 * int(grow_px) + 1
        fg = cv2.dilate(fg.astype(np.uint8), np.ones((size, size), np.uint8)) > 0
    return fg


def _largest_component_filled(fg: np.ndarray) -> np.ndarray:
    labels, n = ndimage.label(fg)
    if n == 0:
        return fg
    sizes = np.bincount(labels.ravel())[1:]
    comp = labels == (1 + int(np.argmax(sizes)))
    return ndimage.binary_fill_holes(comp)


def tighten_box(
    image: np.ndarray, box_xyxy: Sequence[float], mode: str, grabcut_iters: int = 3
) -> np.ndarray:
    """Region of one box (x0, y0, x1, y1 pixels) after tightening ``mode`` (bool (H, W)).

    See the module docstring for the modes; an empty result falls back to the box.
    """
    if mode not in TIGHTEN_MODES:
        raise ValueError(f"unknown box tightening {mode!r}; choose one of {TIGHTEN_MODES}")
    shape = image.shape[:2]
    box_mask = boxes_to_mask(np.asarray([box_xyxy], dtype=np.float32), shape)
    if mode == "none" or not box_mask.any():
        return box_mask
    rows, cols = np.nonzero(box_mask)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    out = np.zeros(shape, dtype=bool)
    if mode in ("hot", "cold"):
        crop = _grey_u8(image)[r0:r1, c0:c1]
        if crop.size < 4 or int(crop.max()) == int(crop.min()):
            return box_mask
        thr, _ = cv2.threshold(np.ascontiguousarray(crop), 0, 255,
                               cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        fg = crop > thr if mode == "hot" else crop <= thr
        region = _largest_component_filled(fg)
        if not region.any():
            return box_mask
        out[r0:r1, c0:c1] = region
        return out
    # grabcut: needs background samples around the box and a box of a few pixels
    rgb = _rgb_u8(image)
    h, w = shape
    if (r1 - r0) < 4 or (c1 - c0) < 4 or ((r1 - r0) >= h - 1 and (c1 - c0) >= w - 1):
        return box_mask
    gc_mask = np.zeros(shape, dtype=np.uint8)
    rect = (int(c0), int(r0), int(c1 - c0), int(r1 - r0))
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), gc_mask, rect, bgd, fgd,
                    int(grabcut_iters), cv2.GC_INIT_WITH_RECT)
    except cv2.error as exc:
        logger.warning("GrabCut failed on box %s (%s); using the box", rect, exc)
        return box_mask
    fg = (gc_mask == cv2.GC_FGD) | (gc_mask == cv2.GC_PR_FGD)
    fg &= box_mask
    region = _largest_component_filled(fg)
    return region if region.any() else box_mask


@register_sroi_source("boxes")
def boxes_sroi(
    image: np.ndarray,
    path: str | Path | None = None,
    boxes: Sequence[YoloBox] | np.ndarray | None = None,
    classes: Iterable[int] | None = (0,),
    tighten: str = "none",
    grabcut_iters: int = 3,
) -> np.ndarray:
    """sROI = union of the (optionally tightened) boxes of a YOLO file or of ``boxes``."""
    if tighten not in TIGHTEN_MODES:
        raise ValueError(f"unknown box tightening {tighten!r}; choose one of {TIGHTEN_MODES}")
    if (path is None) == (boxes is None):
        raise ValueError("sROI source 'boxes' needs exactly one of path=<YOLO .txt> or boxes=")
    if path is not None:
        boxes = read_yolo_boxes(path, classes=classes)
        if not boxes:
            logger.warning("box file %s holds no box of classes %s", path, classes)
    xyxy = boxes_to_xyxy(boxes, image.shape)  # type: ignore[arg-type]
    out = np.zeros(image.shape[:2], dtype=bool)
    for box in xyxy:
        out |= tighten_box(image, box, tighten, grabcut_iters=grabcut_iters)
    return out
