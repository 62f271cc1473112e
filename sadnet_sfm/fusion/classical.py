"""Classical infrared/visible fusion needing no weights, behind a ``Fuser`` registry.

The paper's IFM (Sec. III-C) is an auto-encoder; until its weights exist the default is a
Laplacian-pyramid fusion (Burt & Adelson 1985): detail levels take the coefficient of
larger magnitude (max-abs), the base (coarsest Gaussian level) is averaged. ``"average"``
is the trivial baseline. A learned fuser plugs in with :func:`register_fuser`.

A fuser works on grey float32 (H, W) images in [0, 1]. :func:`fuse` handles colour: the
visible image's Y channel (YCrCb) is fused with the infrared, and Cr, Cb are kept from the
visible image, so colour is preserved.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

__all__ = [
    "Fuser",
    "LaplacianFuser",
    "AverageFuser",
    "register_fuser",
    "get_fuser",
    "list_fusers",
    "fuse",
]


@runtime_checkable
class Fuser(Protocol):
    """Fuses a grey infrared and a grey visible image of the same size.

    ``__call__(ir, vis) -> fused``: float32 (H, W) in [0, 1] each, returns float32 (H, W)
    in [0, 1].
    """

    name: str

    def __call__(self, ir: np.ndarray, vis: np.ndarray) -> np.ndarray: ...


_FUSERS: dict[str, Callable[..., Fuser]] = {}


def register_fuser(name: str) -> Callable[[Callable[..., Fuser]], Callable[..., Fuser]]:
    """Decorator registering a fuser factory (class or function) under ``name``."""

    def decorator(factory: Callable[..., Fuser]) -> Callable[..., Fuser]:
        _FUSERS[name] = factory
        return factory

    return decorator


def list_fusers() -> list[str]:
    """Sorted names of the registered fusers."""
    return sorted(_FUSERS)


def get_fuser(name: str, **options: object) -> Fuser:
    """Build fuser ``name`` with ``options``; unknown names raise ValueError listing them."""
    if name not in _FUSERS:
        raise ValueError(f"unknown fusion method {name!r}; registered: {list_fusers()}")
    return _FUSERS[name](**options)


def _levels_for(shape: tuple[int, int], levels: int) -> int:
    n = 0
    h, w = shape
    while n < levels and min(h, w) >= 16:
        h, w = (h + 1) // 2, (w + 1) // 2
        n += 1
    return n


def _laplacian_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    pyr: list[np.ndarray] = []
    cur = img
    for _ in range(levels):
        down = cv2.pyrDown(cur)
        up = cv2.pyrUp(down, dstsize=(cur.shape[1], cur.shape[0]))
        pyr.append(cur - up)
        cur = down
    pyr.append(cur)  # base
    return pyr


def _collapse(pyr: list[np.ndarray]) -> np.ndarray:
    cur = pyr[-1]
    for lap in reversed(pyr[:-1]):
        cur = cv2.pyrUp(cur, dstsize=(lap.shape[1], lap.shape[0])) + lap
    return cur


@register_fuser("laplacian")
class LaplacianFuser:
    """Laplacian-pyramid fusion: max-abs detail selection, averaged base.

    Args:
        levels: maximum pyramid levels (fewer for small images: coarsest level >= 8 px).
    """

    name = "laplacian"

    def __init__(self, levels: int = 5) -> None:
        if levels < 0:
            raise ValueError(f"levels must be >= 0, got {levels}")
        self.levels = int(levels)

    def __call__(self, ir: np.ndarray, vis: np.ndarray) -> np.ndarray:
        ir, vis = _check_pair(ir, vis)
        n = _levels_for(ir.shape, self.levels)
        pa, pb = _laplacian_pyramid(ir, n), _laplacian_pyramid(vis, n)
        fused = [np.where(np.abs(a) >= np.abs(b), a, b)
                 for a, b in zip(pa[:-1], pb[:-1], strict=True)]
        fused.append(0.5 * (pa[-1] + pb[-1]))
        return np.clip(_collapse(fused), 0.0, 1.0).astype(np.float32)


@register_fuser("average")
class AverageFuser:
    """Pixel-wise mean (baseline)."""

    name = "average"

    def __call__(self, ir: np.ndarray, vis: np.ndarray) -> np.ndarray:
        ir, vis = _check_pair(ir, vis)
        return (0.5 * (ir + vis)).astype(np.float32)


def _check_pair(ir: np.ndarray, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if ir.ndim != 2 or ir.shape != vis.shape:
        raise ValueError(f"fuser needs two grey images of equal shape (H, W); got {ir.shape} "
                         f"and {vis.shape}")
    return ir.astype(np.float32, copy=False), vis.astype(np.float32, copy=False)


def _to_unit(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return img.astype(np.float32)


def _from_unit(img: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype == np.uint8:
        return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    return img.astype(dtype)


def fuse(
    ir: np.ndarray,
    vis: np.ndarray,
    method: str | Fuser = "laplacian",
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Fuse a (warped) infrared image with the visible image, keeping the visible colour.

    Args:
        ir: (H, W) or (H, W, 3) RGB infrared, uint8 or float in [0, 1]; colour is turned
            grey.
        vis: (H, W) grey or (H, W, 3) RGB visible image, uint8 or float in [0, 1].
        method: a registered fuser name or a :class:`Fuser`.
        valid: optional bool (H, W): where the infrared is defined (inside the warp's
            domain); elsewhere the visible luminance is used as infrared so that the
            output equals the visible image there.

    Returns:
        The fused image with ``vis``'s shape and dtype (colour: Y fused, CrCb of ``vis``).
    """
    fuser = get_fuser(method) if isinstance(method, str) else method
    ir_u = _to_unit(ir)
    if ir_u.ndim == 3:
        ir_u = cv2.cvtColor(ir_u[..., :3], cv2.COLOR_RGB2GRAY)
    vis_u = _to_unit(vis)
    if vis_u.ndim == 3:
        ycrcb = cv2.cvtColor(vis_u[..., :3], cv2.COLOR_RGB2YCrCb)
        y = ycrcb[..., 0]
    else:
        ycrcb, y = None, vis_u
    if ir_u.shape != y.shape:
        raise ValueError(f"fuse: infrared {ir_u.shape} and visible {y.shape} differ in size; "
                         "warp the infrared onto the visible image first")
    if valid is not None:
        ir_u = np.where(valid, ir_u, y)
    fused_y = fuser(ir_u, y)
    if ycrcb is None:
        return _from_unit(fused_y, vis.dtype)
    ycrcb = ycrcb.copy()
    ycrcb[..., 0] = fused_y
    rgb = np.clip(cv2.cvtColor(ycrcb, cv2.COLOR_YCrCb2RGB), 0.0, 1.0)
    return _from_unit(rgb, vis.dtype)
