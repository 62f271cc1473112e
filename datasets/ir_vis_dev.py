"""A development set for IR/visible registration that is NOT msrs_flow.

Synthetic smooth non-rigid warps of the registered TNO and LLVIP pairs
(``ir_vis/tno``, ``ir_vis/llvip``), written in the msrs_flow layout (``datasets/msrs.py``)
so that ``sadnet-sfm eval-matching`` scores it unchanged: settings are chosen here and
msrs_flow is kept as the test set.

Per pair (deterministic, seeded by the pair index):

- the images are resized (area) so that the longer side is at most ``max_side`` px
  (LLVIP's 1280 x 1024 -> 640 x 512, about MSRS's 640 x 480);
- object boxes: the warm objects of the registered infrared image (connected components
  of the pixels warmer than their surroundings: white top-hat (disc of 10 % of the longer
  side) of the image blurred with sigma 2, above the 96th percentile, Otsu's threshold and
  20 grey levels; 0.2 %-8 % of the image, at least 24 px high; the 3 largest), each box grown by
  3 px; pairs without one are skipped. ``boxes_ir`` holds them as found; ``boxes_vi`` is
  the same box with independent corner jitter of up to ``jitter_px`` px (two annotators
  never draw the same box: msrs_flow's independent vi / ir boxes differ by a few px);
- the warp: ``gt(p) = p + d(p)`` with d a random affine part (rotation <= 2 deg, scale
  <= 3 %, translation <= 8 px, about the image centre) plus 4 Gaussian bumps (sigma
  60-140 px, amplitude <= 12 px each), rescaled so that the mean |d| is ``mean_disp_px``
  (msrs_flow: about 14 px); ``ir_warp = ir(gt(p))`` (bilinear), so pixel p of ir_warp
  shows the scene point at vi pixel gt(p) exactly as in msrs_flow; ``flow/NAME.png.mat``
  holds the normalised grid (align_corners=False), key ``flow``, float32 (1, H, W, 2).

The TNO / LLVIP pairs are registered by their authors; whatever misalignment they have is
part of this set too (it is not measured here). The data is non-commercial (LLVIP); write
the set outside the repository (e.g. ``outputs/dev_ir_vis``), never commit it.

    python -m datasets.ir_vis_dev --out outputs/dev_ir_vis
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger("sadnet_sfm")

__all__ = ["DevConfig", "source_pairs", "hot_boxes", "random_warp", "write_dev_set"]

DEFAULT_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "ir_vis"


@dataclass(frozen=True)
class DevConfig:
    """Options of :func:`write_dev_set` (see the module docstring)."""

    max_side: int = 640
    mean_disp_px: float = 14.0
    jitter_px: float = 4.0
    max_boxes: int = 3
    seed: int = 0


def source_pairs(root: str | Path = DEFAULT_ROOT) -> list[tuple[str, Path, Path]]:
    """(name, ir path, vi path) of the registered TNO and LLVIP pairs under ``root``,
    names prefixed ``tno_`` / ``llvip_`` (sorted). Missing folders are skipped."""
    root = Path(root)
    out: list[tuple[str, Path, Path]] = []
    tno = root / "tno"
    if (tno / "ir").is_dir():
        for p in sorted((tno / "ir").iterdir()):
            if (tno / "vi" / p.name).is_file():
                out.append((f"tno_{p.stem}", p, tno / "vi" / p.name))
    llvip = root / "llvip"
    for split in ("Train", "Test"):
        d_ir, d_vi = llvip / f"{split}_LLVIP_ir", llvip / f"{split}_LLVIP_vi"
        if d_ir.is_dir():
            for p in sorted(d_ir.iterdir()):
                if (d_vi / p.name).is_file():
                    out.append((f"llvip_{p.stem}", p, d_vi / p.name))
    return out


def hot_boxes(ir: np.ndarray, max_boxes: int = 3) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1), inclusive pixel bounds, of the warm objects of a uint8
    infrared image (module docstring), largest first."""
    h, w = ir.shape
    g = cv2.GaussianBlur(ir, (0, 0), 2.0)
    # warmer than the surroundings: white top-hat with a disc wider than a person
    side = max(15, int(round(0.1 * max(h, w))) | 1)
    tophat = cv2.morphologyEx(g, cv2.MORPH_TOPHAT,
                              cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side)))
    otsu, _ = cv2.threshold(tophat, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    thr = max(float(otsu), float(np.percentile(tophat, 96)), 20.0)
    fg = (tophat > thr).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    boxes = []
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        if not 0.002 * h * w <= area <= 0.08 * h * w or bh < 24:
            continue
        boxes.append((int(area), (max(x - 3, 0), max(y - 3, 0), min(x + bw + 2, w - 1),
                                  min(y + bh + 2, h - 1))))
    boxes.sort(key=lambda t: -t[0])
    return [b for _, b in boxes[:max_boxes]]


def random_warp(shape: tuple[int, int], rng: np.random.Generator,
                mean_disp_px: float = 14.0) -> np.ndarray:
    """float32 (H, W, 2) map gt: gt[y, x] = (x, y) + d(x, y), a smooth random displacement
    (affine + 4 Gaussian bumps) with mean |d| = ``mean_disp_px``."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    ang = np.deg2rad(rng.uniform(-2, 2))
    s = 1.0 + rng.uniform(-0.03, 0.03)
    t = rng.uniform(-8, 8, 2)
    u, v = xs - cx, ys - cy
    dx = s * (np.cos(ang) * u - np.sin(ang) * v) - u + t[0]
    dy = s * (np.sin(ang) * u + np.cos(ang) * v) - v + t[1]
    for _ in range(4):
        bx, by = rng.uniform(0, w), rng.uniform(0, h)
        sig = rng.uniform(60, 140)
        amp = rng.uniform(-12, 12, 2)
        g = np.exp(-((xs - bx) ** 2 + (ys - by) ** 2) / (2 * sig**2))
        dx += amp[0] * g
        dy += amp[1] * g
    mag = float(np.mean(np.hypot(dx, dy)))
    k = mean_disp_px / max(mag, 1e-6)
    return np.stack([xs + k * dx, ys + k * dy], axis=-1).astype(np.float32)


def _yolo_line(box: tuple[float, float, float, float], w: int, h: int) -> str:
    x0, y0, x1, y1 = box  # inclusive pixel bounds -> normalised centre / size
    cx = ((x0 + x1) / 2.0 + 0.5) / w
    cy = ((y0 + y1) / 2.0 + 0.5) / h
    return f"0 {cx:.6f} {cy:.6f} {(x1 - x0 + 1) / w:.6f} {(y1 - y0 + 1) / h:.6f}"


def write_dev_set(out: str | Path, root: str | Path = DEFAULT_ROOT,
                  conf: DevConfig = DevConfig(), limit: int | None = None) -> list[str]:
    """Write the development set under ``out`` in the msrs_flow layout; returns the names.

    Raises:
        FileNotFoundError: no TNO / LLVIP pairs under ``root``.
    """
    import scipy.io

    pairs = source_pairs(root)
    if not pairs:
        raise FileNotFoundError(f"no TNO / LLVIP pairs under {root} (ir_vis/tno, ir_vis/llvip)")
    out = Path(out)
    for sub in ("vi", "ir", "ir_warp", "flow", "boxes_vi", "boxes_ir"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for idx, (name, p_ir, p_vi) in enumerate(pairs):
        if limit is not None and len(names) >= limit:
            break
        ir = cv2.imread(str(p_ir), cv2.IMREAD_GRAYSCALE)
        vi = cv2.imread(str(p_vi), cv2.IMREAD_COLOR)
        if ir is None or vi is None:
            raise ValueError(f"cannot read {p_ir} / {p_vi}")
        if vi.shape[:2] != ir.shape:
            vi = cv2.resize(vi, (ir.shape[1], ir.shape[0]), interpolation=cv2.INTER_AREA)
        s = min(1.0, conf.max_side / max(ir.shape))
        if s < 1.0:
            size = (round(ir.shape[1] * s), round(ir.shape[0] * s))
            ir = cv2.resize(ir, size, interpolation=cv2.INTER_AREA)
            vi = cv2.resize(vi, size, interpolation=cv2.INTER_AREA)
        h, w = ir.shape
        boxes = hot_boxes(ir, conf.max_boxes)
        if not boxes:
            logger.info("dev set: %s has no warm object; skipped", name)
            continue
        rng = np.random.default_rng([conf.seed, idx])
        gt = random_warp((h, w), rng, conf.mean_disp_px)
        ir_warp = cv2.remap(ir, gt[..., 0], gt[..., 1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
        flow = ((gt * 2.0 + 1.0) / np.array([w, h], np.float32) - 1.0)[None].astype(np.float32)
        fname = f"{name}.png"
        cv2.imwrite(str(out / "vi" / fname), vi)
        cv2.imwrite(str(out / "ir" / fname), ir)
        cv2.imwrite(str(out / "ir_warp" / fname), ir_warp)
        scipy.io.savemat(str(out / "flow" / f"{fname}.mat"), {"flow": flow})
        lines_ir, lines_vi = [], []
        for b in boxes:
            lines_ir.append(_yolo_line(b, w, h))
            j = rng.uniform(-conf.jitter_px, conf.jitter_px, 4)
            bj = (max(b[0] + j[0], 0), max(b[1] + j[1], 0), min(b[2] + j[2], w - 1),
                  min(b[3] + j[3], h - 1))
            lines_vi.append(_yolo_line(bj, w, h))
        (out / "boxes_ir" / f"{name}.txt").write_text("\n".join(lines_ir) + "\n")
        (out / "boxes_vi" / f"{name}.txt").write_text("\n".join(lines_vi) + "\n")
        (out / "classes.txt").write_text("person\nbicycle\ncar\n")
        names.append(fname)
    logger.info("dev set: %d pairs written to %s", len(names), out)
    return names


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m datasets.ir_vis_dev --out DIR [--root ir_vis] [--limit N]``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    p.add_argument("--limit", type=int, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    names = write_dev_set(args.out, args.root, limit=args.limit)
    print(f"{len(names)} pairs in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
