"""MSRS pairs with a known non-rigid deformation (layout of ``ir_vis/msrs_flow``).

Layout under ``root``: ``vi/NAME.png`` (RGB), ``ir/NAME.png`` (registered infrared),
``ir_warp/NAME.png`` (infrared after a known smooth distortion), ``flow/NAME.png.mat``
(scipy.io.loadmat key ``flow``, float32 (1, H, W, 2): the normalised ``grid_sample`` grid,
align_corners=False), ``boxes_vi/NAME.txt`` and ``boxes_ir/NAME.txt`` (YOLO boxes in
vi / ir coordinates).

Ground truth: pixel p of ir_warp shows the scene point at vi pixel
``q = ((flow[p] + 1) * (W, H) - 1) / 2`` (pixel centres at integers). A match (p in
ir_warp, q' in vi) is correct when |q' - gt(p)| < 8 px (paper Sec. IV-B).

sROI protocol of the evaluation (never built from the other image, never a mask shape
pushed through the flow, which would leak the ground truth):
- visible sROI: the union of the ``boxes_vi`` boxes;
- infrared (ir_warp) sROI: each ``boxes_ir`` box moved by the flow: the ir_warp pixels p
  whose gt(p) lies inside the box, and the axis-aligned bounding box of those pixels (what
  a detector would report on the distorted image); union over boxes.
Pairs without a box of the wanted classes on both sides are skipped and counted.

The evaluation itself (Table II counts and the registration EPE) lives in one place:
``sadnet_sfm.registration.eval_matching.eval_matching`` (``sadnet-sfm eval-matching``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sadnet_sfm.io.boxes import YoloBox, boxes_to_mask, boxes_to_xyxy, read_yolo_boxes

logger = logging.getLogger("sadnet_sfm")

__all__ = [
    "MsrsPair",
    "list_pairs",
    "load_flow",
    "flow_to_pixels",
    "load_pair",
    "sroi_masks",
    "evaluation_pairs",
    "lookup",
    "is_correct",
    "invert_map",
]

CORRECT_PX = 8.0


@dataclass
class MsrsPair:
    """One msrs_flow pair.

    Attributes:
        name: file name, e.g. ``"00004N.png"``.
        ir_warp: uint8 (H, W) distorted infrared image.
        vi: uint8 (H, W, 3) RGB visible image.
        gt: float32 (H, W, 2): gt[p_y, p_x] = vi pixel (x, y) shown at ir_warp pixel p.
        boxes_vi: boxes annotated on vi (all classes).
        boxes_ir: boxes annotated on the registered ir (vi coordinates; all classes).
    """

    name: str
    ir_warp: np.ndarray
    vi: np.ndarray
    gt: np.ndarray
    boxes_vi: list[YoloBox]
    boxes_ir: list[YoloBox]


def list_pairs(root: str | Path) -> list[str]:
    """Sorted pair names (files of ``root/vi``)."""
    vi = Path(root) / "vi"
    if not vi.is_dir():
        raise FileNotFoundError(f"{vi} does not exist; is {root} an msrs_flow-like folder?")
    return sorted(p.name for p in vi.iterdir() if p.suffix.lower() in (".png", ".jpg"))


def load_flow(path: str | Path) -> np.ndarray:
    """The normalised grid of a ``flow/NAME.png.mat`` file: float32 (H, W, 2)."""
    import scipy.io

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"flow file {path} does not exist")
    mat = scipy.io.loadmat(str(path))
    if "flow" not in mat:
        raise ValueError(f"{path} has no 'flow' key (keys: {sorted(mat)})")
    flow = np.asarray(mat["flow"], dtype=np.float32)
    if flow.ndim == 4:
        flow = flow[0]
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"{path}: flow has shape {flow.shape}, expected (1, H, W, 2)")
    return flow


def flow_to_pixels(flow: np.ndarray) -> np.ndarray:
    """Normalised grid (align_corners=False) -> pixel coordinates: ((g + 1) * (W, H) - 1) / 2."""
    h, w = flow.shape[:2]
    size = np.asarray([w, h], dtype=np.float32)
    return (((flow + 1.0) * size - 1.0) / 2.0).astype(np.float32)


def _read(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    return img


def load_pair(root: str | Path, name: str) -> MsrsPair:
    """Load pair ``name`` (e.g. ``"00004N.png"``) from ``root``; missing box files -> []."""
    root = Path(root)
    ir_warp = _read(root / "ir_warp" / name, cv2.IMREAD_GRAYSCALE)
    vi = cv2.cvtColor(_read(root / "vi" / name, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    gt = flow_to_pixels(load_flow(root / "flow" / f"{name}.mat"))
    if gt.shape[:2] != ir_warp.shape or vi.shape[:2] != ir_warp.shape:
        raise ValueError(f"pair {name}: sizes differ (ir_warp {ir_warp.shape}, vi "
                         f"{vi.shape[:2]}, flow {gt.shape[:2]})")
    stem = Path(name).stem
    boxes = []
    for sub in ("boxes_vi", "boxes_ir"):
        p = root / sub / f"{stem}.txt"
        boxes.append(read_yolo_boxes(p) if p.is_file() else [])
    return MsrsPair(name, ir_warp, vi, gt, boxes[0], boxes[1])


def _moved_box_mask(gt: np.ndarray, xyxy: np.ndarray) -> np.ndarray:
    """bbox (in ir_warp pixels) of the pixels whose gt lies in each box; union, bool (H, W)."""
    h, w = gt.shape[:2]
    out = np.zeros((h, w), dtype=bool)
    qx, qy = gt[..., 0], gt[..., 1]
    for x0, y0, x1, y1 in xyxy:
        inside = (qx >= x0) & (qx <= x1) & (qy >= y0) & (qy <= y1)
        if not inside.any():
            continue
        rows, cols = np.nonzero(inside)
        out[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1] = True
    return out


def sroi_masks(
    pair: MsrsPair, classes: Iterable[int] = (0,)
) -> tuple[np.ndarray, np.ndarray] | None:
    """Evaluation sROIs (ir_warp mask, vi mask), bool (H, W) each, or None when a side has
    no box of ``classes`` (see the module docstring for the protocol)."""
    keep = {int(c) for c in classes}
    bv = [b for b in pair.boxes_vi if b.cls in keep]
    bi = [b for b in pair.boxes_ir if b.cls in keep]
    if not bv or not bi:
        return None
    shape = pair.vi.shape[:2]
    vi_mask = boxes_to_mask(bv, shape)
    ir_mask = _moved_box_mask(pair.gt, boxes_to_xyxy(bi, shape))
    if not vi_mask.any() or not ir_mask.any():
        return None
    return ir_mask, vi_mask


def evaluation_pairs(
    root: str | Path, classes: Iterable[int] = (0,)
) -> tuple[list[str], list[str]]:
    """(names with a box of ``classes`` on both sides, skipped names)."""
    root = Path(root)
    keep = {int(c) for c in classes}
    used, skipped = [], []
    for name in list_pairs(root):
        stem = Path(name).stem
        ok = True
        for sub in ("boxes_vi", "boxes_ir"):
            p = root / sub / f"{stem}.txt"
            if not p.is_file() or not read_yolo_boxes(p, classes=keep):
                ok = False
        (used if ok else skipped).append(name)
    if skipped:
        logger.info("msrs: %d of %d pairs skipped (no box of classes %s on both sides)",
                    len(skipped), len(used) + len(skipped), sorted(keep))
    return used, skipped


def lookup(field: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear lookup of float (H, W, C) ``field`` at float (K, 2) points (x, y).

    Points outside [0, W-1] x [0, H-1] give NaN.
    """
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    h, w = field.shape[:2]
    x, y = pts[:, 0], pts[:, 1]
    out = np.full((pts.shape[0], field.shape[2]), np.nan)
    ok = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    if not ok.any():
        return out
    x, y = x[ok], y[ok]
    x0 = np.clip(np.floor(x).astype(int), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(y).astype(int), 0, max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    f = field.astype(np.float64)
    out[ok] = ((1 - fx) * (1 - fy) * f[y0, x0] + fx * (1 - fy) * f[y0, x1]
               + (1 - fx) * fy * f[y1, x0] + fx * fy * f[y1, x1])
    return out


def is_correct(
    p_irwarp: np.ndarray, q_vi: np.ndarray, gt: np.ndarray, threshold: float = CORRECT_PX
) -> np.ndarray:
    """bool (K,): |q_vi - gt(p_irwarp)| < ``threshold`` px, gt looked up bilinearly at p.

    Args:
        p_irwarp: float (K, 2) match points in ir_warp (x, y).
        q_vi: float (K, 2) the matched points in vi.
        gt: float (H, W, 2) ir_warp pixel -> vi pixel (:attr:`MsrsPair.gt`).
    """
    q_true = lookup(gt, p_irwarp)
    err = np.linalg.norm(np.asarray(q_vi, dtype=np.float64).reshape(-1, 2) - q_true, axis=1)
    return np.where(np.isfinite(err), err < threshold, False)


def invert_map(gt: np.ndarray, n_iter: int = 30) -> np.ndarray:
    """Invert a smooth dense map: ``gt`` ir_warp -> vi gives vi -> ir_warp, float32 (H, W, 2).

    Fixed-point iteration p <- p + (q - gt(p)) per vi pixel q (converges for the smooth,
    small-gradient distortions of msrs_flow). Pixels of vi that no ir_warp pixel reaches
    stay extrapolated; check them with ``lookup(gt, inv) ~ q`` if needed.
    """
    h, w = gt.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    q = np.stack([xs, ys], axis=-1)
    p = q.copy()
    gx = np.ascontiguousarray(gt[..., 0], dtype=np.float32)
    gy = np.ascontiguousarray(gt[..., 1], dtype=np.float32)
    for _ in range(n_iter):
        mx, my = np.ascontiguousarray(p[..., 0]), np.ascontiguousarray(p[..., 1])
        fq = np.stack([cv2.remap(gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
                       cv2.remap(gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)],
                      axis=-1)
        p = p + (q - fq)
    return p.astype(np.float32)
