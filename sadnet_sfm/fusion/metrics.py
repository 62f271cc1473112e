"""Fusion / registration quality metrics of the paper's Table III, and the end-point error.

All image metrics work on grey levels in [0, 255] (float or uint8 input; RGB is turned
grey with cv2's RGB2GRAY weights; float input with max <= 1 is taken as [0, 1] and scaled
by 255), the scale of the paper's numbers. Definitions:

- AG, average gradient (Cui et al. 2015): mean of sqrt((dx^2 + dy^2) / 2) with forward
  differences dx = I[y, x+1] - I[y, x], dy = I[y+1, x] - I[y, x] over the (H-1, W-1)
  pixels where both exist. Higher = sharper.
- EI, edge intensity (Rajalingam & Priya 2018): mean Sobel magnitude sqrt(Sx^2 + Sy^2),
  3x3 Sobel kernels, over the interior (H-2, W-2) pixels (no border padding).
- CE, cross entropy of the grey-level histograms (256 bins) of a source A and a reference
  B: sum_i p_A(i) log2(p_A(i) / p_B(i)), summed over bins where both are nonzero (the
  VIFB toolbox's convention), in bits; 0 for identical histograms. Lower = closer.
- MI, mutual information from the joint 256 x 256 histogram:
  sum p(a, b) log2(p(a, b) / (p(a) p(b))), in bits (log base 2). Higher = more shared.
- SSIM (Wang et al. 2004): Gaussian window sigma 1.5 (11 x 11), K1 = 0.01, K2 = 0.03,
  L = 255; mean of the SSIM map over pixels at least 5 px from the border (the map's
  valid part; no padding effects).
- CT, contrast: Tamura's contrast (Tamura et al. 1978, the reference the paper cites for
  CT): sigma / kurtosis^(1/4) with sigma the standard deviation of the grey levels and
  kurtosis mu4 / sigma^4. Bounded by 127.5 on [0, 255] images; the paper's Table III
  values (~160-170) exceed that bound, so its implementation differs in scale: compare
  methods relatively, not with the paper's absolute numbers.

As in the paper, CE, MI and SSIM compare the warped infrared image (source) with the
visible image (reference); AG, EI and CT are no-reference metrics of the fused image.

sROI restriction (``mask``, bool (H, W)), ``region=``:
- ``"bbox"`` (default): every image is cropped to the bounding box of the mask and the
  metric computed on the crop (a rectangle keeps the neighbourhood operators defined);
- ``"pixels"``: the per-pixel maps (gradient, Sobel, SSIM) are averaged over the mask's
  pixels only and the histograms / statistics use only the mask's pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "average_gradient",
    "edge_intensity",
    "cross_entropy",
    "mutual_information",
    "ssim",
    "contrast",
    "fusion_metrics",
    "epe",
]

REGIONS = ("bbox", "pixels")


def _grey255(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 3:
        src = img[..., :3]
        if src.dtype not in (np.uint8, np.float32):
            src = src.astype(np.float32)
        img = cv2.cvtColor(np.ascontiguousarray(src), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise ValueError(f"expected a (H, W) or (H, W, 3) image, got shape {img.shape}")
    out = img.astype(np.float64)
    if img.dtype != np.uint8 and out.size and float(np.nanmax(out)) <= 1.0:
        out = out * 255.0
    return out


def _prepare(
    images: list[np.ndarray], mask: np.ndarray | None, region: str
) -> tuple[list[np.ndarray], np.ndarray | None]:
    """Grey [0, 255] float64 images, cropped to the mask's bbox; the (cropped) mask for
    ``region="pixels"``, else None."""
    if region not in REGIONS:
        raise ValueError(f"unknown region {region!r}; choose one of {REGIONS}")
    greys = [_grey255(im) for im in images]
    shape = greys[0].shape
    for g in greys[1:]:
        if g.shape != shape:
            raise ValueError(f"metric inputs differ in size: {shape} vs {g.shape}")
    if mask is None:
        return greys, None
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != shape:
        raise ValueError(f"sROI mask {mask.shape} differs from the image size {shape}")
    if not mask.any():
        raise ValueError("sROI mask is empty: no pixel to evaluate")
    rows, cols = np.nonzero(mask)
    sl = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
    greys = [g[sl] for g in greys]
    return greys, (mask[sl] if region == "pixels" else None)


def _mean(values: np.ndarray, mask: np.ndarray | None) -> float:
    if mask is None:
        return float(values.mean()) if values.size else float("nan")
    sel = values[mask]
    return float(sel.mean()) if sel.size else float("nan")


def average_gradient(img: np.ndarray, mask: np.ndarray | None = None,
                     region: str = "bbox") -> float:
    """AG: mean sqrt((dx^2 + dy^2) / 2), forward differences (module docstring)."""
    (g,), m = _prepare([img], mask, region)
    dx = g[:-1, 1:] - g[:-1, :-1]
    dy = g[1:, :-1] - g[:-1, :-1]
    ag = np.sqrt(0.5 * (dx**2 + dy**2))
    return _mean(ag, None if m is None else m[:-1, :-1])


def edge_intensity(img: np.ndarray, mask: np.ndarray | None = None,
                   region: str = "bbox") -> float:
    """EI: mean 3x3 Sobel gradient magnitude over interior pixels."""
    (g,), m = _prepare([img], mask, region)
    if min(g.shape) < 3:
        return float("nan")
    sx = (g[:-2, 2:] + 2 * g[1:-1, 2:] + g[2:, 2:]) - (g[:-2, :-2] + 2 * g[1:-1, :-2] + g[2:, :-2])
    sy = (g[2:, :-2] + 2 * g[2:, 1:-1] + g[2:, 2:]) - (g[:-2, :-2] + 2 * g[:-2, 1:-1] + g[:-2, 2:])
    return _mean(np.sqrt(sx**2 + sy**2), None if m is None else m[1:-1, 1:-1])


def _values(g: np.ndarray, m: np.ndarray | None) -> np.ndarray:
    v = g if m is None else g[m]
    return np.clip(np.rint(v.ravel()), 0, 255).astype(np.int64)


def cross_entropy(src: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None,
                  region: str = "bbox") -> float:
    """CE (bits) of the 256-bin grey histograms, source ``src`` vs reference ``ref``."""
    (a, b), m = _prepare([src, ref], mask, region)
    pa = np.bincount(_values(a, m), minlength=256).astype(np.float64)
    pb = np.bincount(_values(b, m), minlength=256).astype(np.float64)
    pa /= pa.sum()
    pb /= pb.sum()
    both = (pa > 0) & (pb > 0)
    return float(np.sum(pa[both] * np.log2(pa[both] / pb[both])))


def mutual_information(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None,
                       region: str = "bbox") -> float:
    """MI (bits, log base 2) from the joint 256 x 256 grey-level histogram."""
    (ga, gb), m = _prepare([a, b], mask, region)
    va, vb = _values(ga, m), _values(gb, m)
    joint = np.bincount(va * 256 + vb, minlength=256 * 256).reshape(256, 256).astype(np.float64)
    joint /= joint.sum()
    pa, pb = joint.sum(axis=1), joint.sum(axis=0)
    nz = joint > 0
    outer = np.outer(pa, pb)
    return float(np.sum(joint[nz] * np.log2(joint[nz] / outer[nz])))


def _ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(x: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(x, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a**2
    sbb = blur(b * b) - mu_b**2
    sab = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * sab + c2)
    den = (mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2)
    return num / den


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None,
         region: str = "bbox") -> float:
    """SSIM (Wang et al. 2004), Gaussian window sigma 1.5; valid part of the map (5 px
    border dropped) when the image is at least 11 px in each direction."""
    (ga, gb), m = _prepare([a, b], mask, region)
    smap = _ssim_map(ga, gb)
    if min(smap.shape) >= 11:
        smap = smap[5:-5, 5:-5]
        m = None if m is None else m[5:-5, 5:-5]
    return _mean(smap, m)


def contrast(img: np.ndarray, mask: np.ndarray | None = None, region: str = "bbox") -> float:
    """CT: Tamura contrast sigma / kurtosis^(1/4) of the grey levels (module docstring)."""
    (g,), m = _prepare([img], mask, region)
    v = g.ravel() if m is None else g[m]
    mu = v.mean()
    var = float(np.mean((v - mu) ** 2))
    if var <= 0:
        return 0.0
    kurt = float(np.mean((v - mu) ** 4)) / var**2
    return float(np.sqrt(var) / kurt**0.25)


def fusion_metrics(
    fused: np.ndarray,
    warped_ir: np.ndarray,
    vis: np.ndarray,
    mask: np.ndarray | None = None,
    region: str = "bbox",
) -> dict[str, float]:
    """Table III metrics: AG, EI, CT of ``fused``; CE, MI, SSIM of ``warped_ir`` vs ``vis``.

    Returns:
        dict with keys ``AG, CE, EI, MI, SSIM, CT``.
    """
    kw = {"mask": mask, "region": region}
    return {
        "AG": average_gradient(fused, **kw),
        "CE": cross_entropy(warped_ir, vis, **kw),
        "EI": edge_intensity(fused, **kw),
        "MI": mutual_information(warped_ir, vis, **kw),
        "SSIM": ssim(warped_ir, vis, **kw),
        "CT": contrast(fused, **kw),
    }


def epe(
    estimated_map: np.ndarray, gt_map: np.ndarray, mask: np.ndarray | None = None
) -> dict[str, float]:
    """End-point error |estimated - gt| of two dense maps inside the sROI.

    Args:
        estimated_map: float (H, W, 2) estimated map (e.g. visible pixel -> infrared pixel).
        gt_map: float (H, W, 2) ground-truth map in the same direction and frames.
        mask: bool (H, W) sROI; None = all pixels. Pixels where either map is non-finite
            are ignored.

    Returns:
        dict ``median``, ``mean`` (pixels; NaN when no pixel is left) and ``count``.
    """
    est = np.asarray(estimated_map, dtype=np.float64)
    gt = np.asarray(gt_map, dtype=np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[2] != 2:
        raise ValueError(f"epe needs two (H, W, 2) maps of equal shape; got {est.shape} and "
                         f"{gt.shape}")
    err = np.linalg.norm(est - gt, axis=-1)
    ok = np.isfinite(err)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != err.shape:
            raise ValueError(f"epe mask {mask.shape} differs from the map size {err.shape}")
        ok &= mask
    vals = err[ok]
    if vals.size == 0:
        return {"median": float("nan"), "mean": float("nan"), "count": 0}
    return {"median": float(np.median(vals)), "mean": float(vals.mean()),
            "count": int(vals.size)}
