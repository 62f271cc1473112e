"""Contact sheet ``overlays.jpg``: every image with its mask drawn over it, named."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image


def overlay(rgb: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int] = (255, 0, 64),
            alpha: float = 0.45) -> np.ndarray:
    """uint8 (H, W, 3): the image with the background dimmed, the object tinted and the
    mask outline drawn."""
    out = rgb.astype(np.float32)
    bg = ~mask
    out[bg] *= 0.45
    tint = np.asarray(colour, np.float32)
    out[mask] = (1.0 - alpha * 0.4) * out[mask] + alpha * 0.4 * tint
    res = np.clip(out, 0, 255).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_NONE)
    thick = max(1, round(max(rgb.shape[:2]) / 300))
    cv2.drawContours(res, contours, -1, colour, thick)
    return res


def contact_sheet(items: list[tuple[str, np.ndarray, np.ndarray]], path: Path,
                  tile: int = 256, columns: int | None = None,
                  notes: dict[str, str] | None = None) -> Path:
    """Write a JPEG grid of ``(name, rgb uint8 (H, W, 3), mask bool (H, W))`` tiles, each
    fitted into ``tile`` x ``tile`` px and captioned with its name (and ``notes[name]``)."""
    if not items:
        raise ValueError("contact_sheet: no images")
    n = len(items)
    columns = columns or int(np.ceil(np.sqrt(n * 1.0)))
    rows = int(np.ceil(n / columns))
    cap = 18
    sheet = np.full((rows * (tile + cap), columns * tile, 3), 32, np.uint8)
    for k, (name, rgb, mask) in enumerate(items):
        h, w = rgb.shape[:2]
        s = tile / max(h, w)
        size = (max(1, round(w * s)), max(1, round(h * s)))
        small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        im = overlay(small, m)
        r, c = divmod(k, columns)
        y0, x0 = r * (tile + cap), c * tile
        oy, ox = (tile - size[1]) // 2, (tile - size[0]) // 2
        sheet[y0 + oy:y0 + oy + size[1], x0 + ox:x0 + ox + size[0]] = im
        text = name if notes is None or name not in notes else f"{name} {notes[name]}"
        cv2.putText(sheet, text[:40], (x0 + 3, y0 + tile + cap - 5), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (230, 230, 230), 1, cv2.LINE_AA)
    path = Path(path)
    Image.fromarray(sheet).save(path, quality=88)
    return path
