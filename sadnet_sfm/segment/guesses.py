"""First guesses of the object in each view and the rough cameras.

- :func:`salient_guesses`: U²-Net-p (:mod:`.salient`) thresholded per image;
- :func:`carve_seeds`: without a network, GrabCut seeded by the quick model's sparse points;
- :func:`quick_model` / :func:`usable_cameras`: the quick whole-image reconstruction
  (:mod:`.cameras`, through :mod:`.cache`) and whether it supports the multi-view loop;
- :func:`learned_masks`: ``sam`` / ``examples``, the SA-DNet network (:mod:`.learned`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from sadnet_sfm.config import to_dict
from sadnet_sfm.io.images import read_image, read_mask
from sadnet_sfm.segment import cache as cache_mod
from sadnet_sfm.segment.cameras import QuickModel, quick_cameras
from sadnet_sfm.segment.config import SegmentConfig
from sadnet_sfm.segment.loop import ViewResult
from sadnet_sfm.segment.multiview import Fixation, fixation_point
from sadnet_sfm.segment.refine import keep_components
from sadnet_sfm.segment.salient import SalientNet

logger = logging.getLogger("sadnet_sfm")


def salient_guesses(rgbs: dict[str, np.ndarray], conf: SegmentConfig,
                    cache: Path | None = None) -> dict[str, np.ndarray]:
    """bool first guess per work image: saliency above ``conf.salient_threshold`` x the
    image's peak (empty when the peak stays below ``conf.min_saliency``)."""
    maps = cache_mod.load_salient(cache, list(rgbs)) if cache is not None else None
    if maps is None:
        net = SalientNet(num_threads=conf.num_threads)
        maps = {name: net.predict(rgbs[name], normalise=False)
                for name in tqdm(rgbs, desc="salient", unit="img")}
        if cache is not None:
            cache_mod.save_salient(cache, maps)
    else:
        logger.info("salient maps from the cache %s", cache)
    out = {}
    for name in rgbs:
        raw = maps[name]
        peak = float(raw.max())
        if peak < conf.min_saliency:
            out[name] = np.zeros(raw.shape, bool)  # nothing stands out in this image
        else:
            out[name] = raw > conf.salient_threshold * peak
    return out


def cache_file(conf: SegmentConfig, images_dir: Path, names: list[str], kind: str,
               options: dict[str, Any]) -> Path | None:
    """Where the cache keeps ``kind`` for these images and options (None: no cache)."""
    if not conf.cache_dir:
        return None
    return Path(conf.cache_dir) / f"{kind}_{cache_mod.cache_key(images_dir, names, options)}.npz"


def quick_model(images_dir: Path, names: list[str], conf: SegmentConfig,
                out_dir: Path) -> QuickModel:
    """:func:`quick_cameras`, through the cache when ``conf.cache_dir`` is set."""
    path = cache_file(conf, images_dir, names, "cameras", to_dict(conf.cameras))
    model = cache_mod.load_model(path) if path is not None else None
    if model is not None:
        logger.info("quick cameras from the cache %s", path)
        return model
    model = quick_cameras(images_dir, names, conf.cameras,
                          work_dir=out_dir.parent if out_dir.parent.is_dir() else None)
    if path is not None:
        cache_mod.save_model(path, model)
    return model


def usable_cameras(model: QuickModel, names: list[str],
                    conf: SegmentConfig) -> tuple[Fixation | None, str | None]:
    """(fixation point, None) when the quick model supports the multi-view loop, else
    (None, why not)."""
    if model.error:
        return None, model.error
    n = len(model.cameras)
    if n < max(3, conf.min_registered * len(names)):
        return None, (f"the whole-image reconstruction registered only {n} of {len(names)} "
                      "views")
    fix = fixation_point(model.cameras)
    if fix.conditioning < conf.min_conditioning or fix.spread < 0.05:
        return None, ("the cameras of the whole-image reconstruction do not converge on a "
                      "point (static camera or a turntable reconstructed on its background: "
                      f"conditioning {fix.conditioning:.3f}, spread {fix.spread:.3f})")
    if fix.in_front < 0.8:
        return None, (f"the point nearest all optical axes is in front of only "
                      f"{fix.in_front:.0%} of the cameras")
    return fix, None



def carve_seeds(model: QuickModel, fix: Fixation, rgbs: dict[str, np.ndarray],
                 sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """First guesses without a network: GrabCut from the sparse points near the fixation
    point (object) and those far from it (background), per registered view."""
    radius = 0.5 * fix.min_distance
    pts = model.points
    d = np.linalg.norm(pts - fix.point, axis=1) if len(pts) else np.zeros(0)
    near, far = pts[d <= radius], pts[d > radius]
    out = {}
    for name, cam in model.cameras.items():
        rgb = rgbs[name]
        h, w = rgb.shape[:2]
        s = w / float(sizes[name][0])
        trimap = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
        uv_n, _ = cam.project(near)
        uv_n = uv_n[np.isfinite(uv_n).all(1)] * s
        uv_n = uv_n[(uv_n[:, 0] >= 0) & (uv_n[:, 0] < w) & (uv_n[:, 1] >= 0)
                    & (uv_n[:, 1] < h)]
        if len(uv_n) < 8:
            out[name] = np.zeros((h, w), bool)
            continue
        hull_poly = cv2.convexHull(uv_n.astype(np.float32)).astype(np.int32)
        region = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(region, hull_poly, 1)
        trimap[region > 0] = cv2.GC_PR_FGD
        r = max(2, round(0.01 * max(h, w)))
        uv_f, _ = cam.project(far)
        uv_f = uv_f[np.isfinite(uv_f).all(1)] * s
        for u, v in uv_f.astype(np.int64):
            if 0 <= u < w and 0 <= v < h and not region[v, u]:
                cv2.circle(trimap, (int(u), int(v)), r, cv2.GC_BGD, -1)
        trimap[:2], trimap[-2:], trimap[:, :2], trimap[:, -2:] = (cv2.GC_BGD,) * 4
        bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
        try:
            cv2.grabCut(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), trimap, None, bgd, fgd, 4,
                        cv2.GC_INIT_WITH_MASK)
            m = (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)
        except cv2.error:
            m = region > 0
        out[name] = keep_components(m, 0.05)
    return out



def learned_masks(method: str, images_dir: Path, names: list[str],
                  rgbs: dict[str, np.ndarray], conf: SegmentConfig,
                  examples: dict[str, Path]) -> dict[str, ViewResult]:
    """``sam`` / ``examples`` masks at work size (the network runs on the full images)."""
    from sadnet_sfm.segment import learned  # torch: only for these methods

    full = {n: read_image(images_dir / n) for n in names}
    if method == "sam":
        masks = learned.segment_sam(full, Path(conf.sam_weights),
                                    list(conf.classes) if conf.classes else None, conf.device)
    else:
        ex = {}
        for n, p in examples.items():
            h, w = full[n].shape[:2]
            ex[n] = read_mask(p, (h, w))
        masks = learned.segment_from_examples(full, ex)
    out = {}
    for n in names:
        h, w = rgbs[n].shape[:2]
        m = cv2.resize(np.asarray(masks[n], np.uint8), (w, h),
                       interpolation=cv2.INTER_NEAREST) > 0
        out[n] = ViewResult(m, "example" if n in examples else method)
    return out

