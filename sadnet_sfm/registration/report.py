"""Products of :func:`~sadnet_sfm.registration.pipeline.register`: the matches picture
(:func:`draw_matches`, paper Fig. 9), the written images and the content of ``report.json``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from sadnet_sfm.registration.config import RegisterConfig, SroiSpec
from sadnet_sfm.registration.working import resize_mask

if TYPE_CHECKING:
    from sadnet_sfm.registration.pipeline import RegistrationResult

__all__ = ["draw_matches", "write_images", "report_dict"]


def draw_matches(ir: np.ndarray, vis: np.ndarray, pts_ir: np.ndarray, pts_vis: np.ndarray,
                 inliers: np.ndarray, ir_mask: np.ndarray | None = None,
                 vis_mask: np.ndarray | None = None, max_lines: int = 400) -> np.ndarray:
    """Side-by-side RGB uint8 picture (infrared left, visible right), inlier lines green,
    outliers red (paper Fig. 9); sROI outlines in yellow when masks are given.

    Args:
        ir, vis: grey float [0, 1] or uint8 images (any sizes); pts_*: float (K, 2) in
            those images' pixels; inliers: bool (K,).
        max_lines: draw at most this many matches (an evenly spaced subset, so that a
            dense match set stays readable); every match when K <= max_lines.
    """
    def rgb8(img):
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8) if img.dtype != np.uint8 else img
        return np.repeat(img[..., None], 3, 2) if img.ndim == 2 else img[..., :3].copy()

    a, b = rgb8(ir), rgb8(vis)
    for img, m in ((a, ir_mask), (b, vis_mask)):
        if m is not None:
            contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(img, contours, -1, (255, 255, 0), 1)
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1]:] = b
    off = np.array([a.shape[1], 0], np.float32)
    idx = np.arange(len(inliers))
    if len(idx) > max_lines:
        idx = idx[np.linspace(0, len(idx) - 1, max_lines).round().astype(int)]
    order = idx[np.argsort(inliers[idx], kind="stable")]  # outliers first, inliers on top
    for i in order:
        p = tuple(int(round(v)) for v in pts_ir[i])
        q = tuple(int(round(v)) for v in pts_vis[i] + off)
        colour = (0, 255, 0) if inliers[i] else (255, 0, 0)
        cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, colour, -1)
        cv2.circle(canvas, q, 2, colour, -1)
    return canvas



def _write_rgb(path: Path, img: np.ndarray) -> None:
    out = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), out):
        raise ValueError(f"could not write {path}")



def write_images(out: Path, res: RegistrationResult, fused: np.ndarray,
                  ir_mask: np.ndarray, vis_mask: np.ndarray) -> None:
    """``warped_ir.png``, ``fused.png`` and ``matches.png`` (working images, sROIs drawn)."""
    _write_rgb(out / "warped_ir.png", res.warped_ir)
    _write_rgb(out / "fused.png", fused)
    m_ir = resize_mask(ir_mask, (res.work_ir.shape[1], res.work_ir.shape[0]))
    m_vis = resize_mask(vis_mask, (res.work_vis.shape[1], res.work_vis.shape[0]))
    _write_rgb(out / "matches.png", draw_matches(res.work_ir, res.work_vis, res.work_pts_ir,
                                                 res.work_pts_vis, res.inliers, m_ir, m_vis))


def report_dict(ir_path: str | Path, vis_path: str | Path, ir: np.ndarray, vis: np.ndarray,
            res: RegistrationResult, ir_mask: np.ndarray, vis_mask: np.ndarray, ir_roi: Any,
            vis_roi: Any, metrics: dict[str, Any], timings: dict[str, float],
            conf: RegisterConfig) -> dict[str, Any]:
    """The content of ``report.json`` (see :func:`register`)."""
    report = {
        "ir": str(ir_path),
        "vis": str(vis_path),
        "ir_size": [int(ir.shape[1]), int(ir.shape[0])],
        "vis_size": [int(vis.shape[1]), int(vis.shape[0])],
        "working_scales": {k: [float(v[0]), float(v[1])] for k, v in res.scales.items()},
        "sroi_pixels": {"ir": int(ir_mask.sum()), "vis": int(vis_mask.sum())},
        "sroi_sources": {k: (v.source if isinstance(v, SroiSpec) else type(v).__name__)
                         for k, v in (("ir", ir_roi), ("vis", vis_roi))},
        "num_matches": int(res.inliers.size),
        "num_inliers": int(res.inliers.sum()),
        "inlier_ratio": round(float(res.inliers.mean()), 4),
        "transform": res.transform,
        "tps_reg": res.tps_reg,
        "num_dense_matches": res.num_dense,
        "rescale": res.rescale,
        "match_stats": res.match_stats,
        "metrics": metrics,
        "metrics_region": f"{conf.metrics_region} of the visible sROI (inside the warp domain)",
        "timings_s": {k: round(float(v), 4) for k, v in timings.items()},
        "outputs": ["warped_ir.png", "fused.png", "matches.png", "report.json", "config.json"],
    }
    return report

