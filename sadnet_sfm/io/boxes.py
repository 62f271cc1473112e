"""YOLO box files (``class cx cy w h``, normalised to [0, 1]) and box masks.

Pixel convention (``sadnet_sfm/types.py``): pixel centres at integer coordinates, so the
normalised coordinate u in [0, 1] is the pixel coordinate ``u * W - 0.5``; a box covers the
pixels whose centres lie inside it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["YoloBox", "read_yolo_boxes", "boxes_to_xyxy", "boxes_to_mask"]


@dataclass(frozen=True)
class YoloBox:
    """One YOLO box: class id and normalised centre/size (cx, cy, w, h) in [0, 1]."""

    cls: int
    cx: float
    cy: float
    w: float
    h: float

    def xyxy(self, width: int, height: int) -> tuple[float, float, float, float]:
        """Box corners (x0, y0, x1, y1) in pixels of a ``width`` x ``height`` image
        (pixel centres at integers, so the full image is [-0.5, W - 0.5])."""
        x0 = (self.cx - 0.5 * self.w) * width - 0.5
        x1 = (self.cx + 0.5 * self.w) * width - 0.5
        y0 = (self.cy - 0.5 * self.h) * height - 0.5
        y1 = (self.cy + 0.5 * self.h) * height - 0.5
        return x0, y0, x1, y1


def read_yolo_boxes(path: str | Path, classes: Iterable[int] | None = None) -> list[YoloBox]:
    """Read a YOLO box file, one box ``class cx cy w h`` (normalised) per line.

    Empty lines and lines starting with ``#`` are ignored; a sixth column (a detector's
    confidence) is accepted and ignored.

    Args:
        path: the ``.txt`` file.
        classes: keep only these class ids (e.g. ``(0,)`` for person); None keeps all.

    Returns:
        The boxes in file order (possibly empty).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: a malformed line (the message names the file and the line number).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"box file {path} does not exist")
    keep = None if classes is None else {int(c) for c in classes}
    boxes: list[YoloBox] = []
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path}:{lineno}: {raw!r}"
        if len(parts) not in (5, 6):
            raise ValueError(f"{where}: expected 'class cx cy w h' (5 columns), got {len(parts)}")
        try:
            cls_f = float(parts[0])
            cx, cy, w, h = (float(v) for v in parts[1:5])
        except ValueError as exc:
            raise ValueError(f"{where}: non-numeric value ({exc})") from exc
        if cls_f != int(cls_f) or cls_f < 0:
            raise ValueError(f"{where}: class id must be a non-negative integer")
        vals = (cx, cy, w, h)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"{where}: non-finite value")
        if not (0.0 <= cx <= 1.0 and 0.0 <= cy <= 1.0 and 0.0 < w <= 1.0 and 0.0 < h <= 1.0):
            raise ValueError(
                f"{where}: cx, cy must lie in [0, 1] and w, h in (0, 1]; are the boxes "
                "normalised by the image size (YOLO format)?"
            )
        box = YoloBox(int(cls_f), cx, cy, w, h)
        if keep is None or box.cls in keep:
            boxes.append(box)
    return boxes


def boxes_to_xyxy(
    boxes: Sequence[YoloBox] | np.ndarray, shape: tuple[int, ...]
) -> np.ndarray:
    """Boxes as float32 (K, 4) pixel corners (x0, y0, x1, y1) of an image of ``shape``.

    ``boxes`` is a list of :class:`YoloBox` (normalised) or already an array (K, 4) of pixel
    corners, returned as float32.
    """
    if isinstance(boxes, np.ndarray):
        arr = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
        return arr
    height, width = int(shape[0]), int(shape[1])
    return np.asarray([b.xyxy(width, height) for b in boxes], dtype=np.float32).reshape(-1, 4)


def boxes_to_mask(boxes: Sequence[YoloBox] | np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Union of the boxes as a bool (H, W) mask (pixels whose centre lies in a box).

    A box too thin to contain a pixel centre still marks the pixel holding its centre.

    Args:
        boxes: list of :class:`YoloBox` or float (K, 4) pixel corners (x0, y0, x1, y1).
        shape: (H, W, ...) of the image.
    """
    height, width = int(shape[0]), int(shape[1])
    mask = np.zeros((height, width), dtype=bool)
    for x0, y0, x1, y1 in boxes_to_xyxy(boxes, shape):
        c0, c1 = max(math.ceil(x0), 0), min(math.floor(x1), width - 1)
        r0, r1 = max(math.ceil(y0), 0), min(math.floor(y1), height - 1)
        if c1 < c0:
            c0 = c1 = int(np.clip(round(0.5 * (x0 + x1)), 0, width - 1))
        if r1 < r0:
            r0 = r1 = int(np.clip(round(0.5 * (y0 + y1)), 0, height - 1))
        if x1 < -0.5 or x0 > width - 0.5 or y1 < -0.5 or y0 > height - 0.5:
            continue  # entirely outside the image
        mask[r0 : r1 + 1, c0 : c1 + 1] = True
    return mask
