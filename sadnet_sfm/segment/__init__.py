"""Automatic object masks for multi-view captures (``sadnet-sfm segment``).

:func:`segment_images` writes ``OUT/<image name>.png`` (255 = object, COLMAP's naming),
``OUT/overlays.jpg`` (contact sheet) and ``OUT/segment_report.json``. Methods:

- ``salient``: the U²-Net-p first guess of each image alone (:mod:`.salient`), refined
  against the image (:mod:`.refine`);
- ``auto`` (default): rough cameras from a quick whole-image reconstruction
  (:mod:`.cameras`), the fixation point and a voxel hull of the first guesses with a vote
  (:mod:`.multiview`), re-projected into every view and refined with colour models
  learned over all views (:mod:`.refine`); a view whose first guess disagrees with the
  hull gets the re-projected hull as its prior, a view whose camera disagrees with the
  hull keeps its own guess, cut by the same colour models. Without
  onnxruntime it runs as ``carve``; without usable cameras it falls back to ``salient``
  and the report says so;
- ``carve``: the same loop seeded from the fixation point and the sparse points alone;
- ``sam`` / ``examples``: the SA-DNet semantic-aware network (:mod:`.learned`).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from sadnet_sfm.config import to_dict
from sadnet_sfm.io.images import list_images, mask_path_for, read_image, read_mask
from sadnet_sfm.segment.cameras import CameraConfig, QuickModel, ViewCamera, quick_cameras
from sadnet_sfm.segment.multiview import (
    Fixation,
    HullConfig,
    fixation_point,
    project_hull,
    visual_hull,
    visual_hulls,
)
from sadnet_sfm.segment.refine import (
    ColourModels,
    RefineConfig,
    band_px,
    colour_models,
    grabcut_refine,
    grow,
    hull_support,
    keep_components,
    shrink,
)

logger = logging.getLogger("sadnet_sfm")

METHODS = ("auto", "salient", "carve", "examples", "sam")
#: everything :func:`segment_images` writes besides the masks
PRODUCTS = ("overlays.jpg", "segment_report.json")


@dataclass(frozen=True)
class SegmentConfig:
    """Options of :func:`segment_images`.

    Attributes:
        method: one of :data:`METHODS`.
        work_size: long side (px) at which masks are refined (the masks are written at
            the images' own size).
        hull_size: long side (px) of the masks that carve the hull.
        salient_threshold: saliency above which a pixel is object, as a share of the
            image's peak saliency (rembg's min-max normalisation).
        min_saliency: an image whose peak saliency (the network's sigmoid) stays below
            this has no salient object: its first guess is empty.
        replace_below: a view's first guess is replaced by the re-projected hull when it
            covers less than this share of the hull's silhouette, or when more than
            ``outside_above`` of it lies outside the (slightly grown) silhouette.
        rounds: hull + refinement rounds.
        tolerance_candidates: round 1 carves one hull per candidate tolerance (the share
            of the views whose masks may leave a voxel out) and keeps the one whose
            silhouettes agree best with the first guesses (median IoU over the views):
            a small tolerance when most guesses are right, a larger one when many miss a
            part of the object (the free-space carving of :mod:`.multiview` removes the
            background a larger tolerance lets in).
        shared_hull_grid: the candidates' hulls are carved on one fine grid (covering
            every candidate's coarse hull; the votes counted once,
            :func:`sadnet_sfm.segment.multiview.visual_hulls`) instead of one grid each.
        hull_tolerance: the tolerance of rounds 2, 3, ... (the last entry repeats).
        min_registered: the multi-view loop needs at least this share of the views
            registered by the quick reconstruction (else: per-image fallback).
        min_conditioning: the optical axes must pin the fixation point down (smallest
            eigenvalue of mean(I - d d^T)); all-parallel axes (a static camera, a
            turntable reconstructed on its background) give 0.
        min_coverage: a mask covering less of its image than this is reported empty.
        min_hull_support: a view keeps its own refined first guess (and leaves the
            hull: its camera is suspect) when GrabCut keeps less than this share of the
            re-projected hull
            (:func:`sadnet_sfm.segment.refine.hull_support`).
        support_side: that check runs GrabCut on the silhouette's crop scaled to at most
            this long side (px; it only needs the share kept, not a sharp outline).
        sam_weights, classes, device: ``method="sam"``.
        examples_dir: ``method="examples"``: masks the user drew for some of the images.
        keep_guess_above: a view keeps its salient first guess as its mask when the
            multi-view result agrees with it at least this much (IoU); 1 = never (the
            default: the refined mask is the sharper one on the synthetic scene, the guess
            on lego).
        cache_dir: keep the salient maps and the quick cameras here and reuse them on
            the same images and options (:mod:`.cache`); None = no cache.
        colour_model: the colours the refinement separates object and background by:
            "shared" (one pair of models learned over all registered views, from where
            the first guess and the hull agree and a ring around them,
            :func:`sadnet_sfm.segment.refine.colour_models`), "view" (GrabCut's own models
            per view), "suspect" (per view, shared for the views whose camera is suspect).
        replaced_sure: for a view whose first guess the hull replaces, where the
            object is sure before the band's erosion: "guess" (the hull's silhouette
            where the guess agrees with it) or "hull" (all of the silhouette).
    """

    method: str = "auto"
    work_size: int = 800
    hull_size: int = 320
    salient_threshold: float = 0.5
    min_saliency: float = 0.3
    replace_below: float = 0.5
    outside_above: float = 0.25
    rounds: int = 1
    tolerance_candidates: tuple[float, ...] = (0.2, 0.3, 0.4)
    hull_tolerance: tuple[float, ...] = (0.1,)
    shared_hull_grid: bool = True
    min_registered: float = 0.5
    min_conditioning: float = 0.02
    min_coverage: float = 0.002
    min_hull_support: float = 0.65
    support_side: int = 240
    cameras: CameraConfig = field(default_factory=CameraConfig)
    hull: HullConfig = field(default_factory=lambda: HullConfig(resolution=96,
                                                                coarse_resolution=32))
    refine: RefineConfig = field(default_factory=RefineConfig)
    sam_weights: str | None = None
    classes: tuple[str, ...] | None = None
    device: str = "cpu"
    examples_dir: str | None = None
    num_threads: int = 0
    keep_guess_above: float = 1.0
    cache_dir: str | None = None
    colour_model: str = "shared"
    replaced_sure: str = "guess"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.rounds < 1 or len(self.hull_tolerance) < 1 or \
                len(self.tolerance_candidates) < 1:
            raise ValueError(f"rounds must be >= 1, hull_tolerance and tolerance_candidates "
                             f"non-empty: {self}")
        if not all(0.0 <= t < 1.0 for t in self.tolerance_candidates + self.hull_tolerance):
            raise ValueError(f"tolerances must be in [0, 1): {self}")
        if self.colour_model not in ("view", "suspect", "shared"):
            raise ValueError(f"colour_model must be 'view', 'suspect' or 'shared', got "
                             f"{self.colour_model!r}")
        if self.replaced_sure not in ("guess", "hull"):
            raise ValueError(f"replaced_sure must be 'guess' or 'hull', got "
                             f"{self.replaced_sure!r}")
        if self.work_size < 32 or self.hull_size < 32 or self.support_side < 32:
            raise ValueError(f"work_size, hull_size and support_side must be >= 32, got "
                             f"{self}")
        if self.method == "sam" and not self.sam_weights:
            raise ValueError("--method sam needs --sam-weights W (train W with "
                             "`python pipelines/train_sam.py --data DIR --out W`)")
        if self.method == "examples" and not self.examples_dir:
            raise ValueError("--method examples needs --examples DIR (masks you drew for "
                             "some of the images, named DIR/<image name>.png)")


@dataclass
class ViewResult:
    """Per image: the mask (work size) and how it was obtained."""

    mask: np.ndarray
    source: str
    first_guess_coverage: float | None = None  # of the hull silhouette
    first_guess_outside: float | None = None  # share of the first guess outside it
    replaced: bool = False
    hull_iou: float | None = None  # final mask vs. the last re-projected hull


def _cpu_seconds() -> float:
    """User + system CPU time of this process, all threads (pycolmap, onnxruntime)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _StageClock:
    """Wall and CPU seconds per stage of :func:`segment_images`."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t = (time.perf_counter(), _cpu_seconds())

    def start(self) -> None:
        self._t = (time.perf_counter(), _cpu_seconds())

    def stop(self, name: str) -> None:
        self.wall[name] = time.perf_counter() - self._t[0]
        self.cpu[name] = _cpu_seconds() - self._t[1]


def _work_image(path: Path, size: int) -> tuple[np.ndarray, tuple[int, int]]:
    rgb = read_image(path)
    h, w = rgb.shape[:2]
    s = min(1.0, size / max(h, w))
    if s < 1.0:
        rgb = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))),
                         interpolation=cv2.INTER_AREA)
    return rgb, (w, h)


def _resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """bool mask resized to (W, H) (smooth boundary: bilinear, then > 0.5)."""
    if mask.shape[::-1] == tuple(size):
        return mask
    up = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    return up > 0.5


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def _grow(mask: np.ndarray, r: int) -> np.ndarray:
    return grow(mask, r)


def _salient_guesses(rgbs: dict[str, np.ndarray], conf: SegmentConfig,
                     cache: Path | None = None) -> dict[str, np.ndarray]:
    from tqdm import tqdm

    from sadnet_sfm.segment import cache as cache_mod
    from sadnet_sfm.segment.salient import SalientNet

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


def _cache_file(conf: SegmentConfig, images_dir: Path, names: list[str], kind: str,
                options: dict[str, Any]) -> Path | None:
    if not conf.cache_dir:
        return None
    from sadnet_sfm.segment.cache import cache_key

    return Path(conf.cache_dir) / f"{kind}_{cache_key(images_dir, names, options)}.npz"


def _quick_model(images_dir: Path, names: list[str], conf: SegmentConfig,
                 out_dir: Path) -> QuickModel:
    """:func:`quick_cameras`, through the cache when ``conf.cache_dir`` is set."""
    from sadnet_sfm.segment import cache as cache_mod

    path = _cache_file(conf, images_dir, names, "cameras", to_dict(conf.cameras))
    model = cache_mod.load_model(path) if path is not None else None
    if model is not None:
        logger.info("quick cameras from the cache %s", path)
        return model
    model = quick_cameras(images_dir, names, conf.cameras,
                          work_dir=out_dir.parent if out_dir.parent.is_dir() else None)
    if path is not None:
        cache_mod.save_model(path, model)
    return model


def _usable_cameras(model: QuickModel, names: list[str],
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


def _refine_all(rgbs: dict[str, np.ndarray], priors: dict[str, np.ndarray],
                hulls: dict[str, np.ndarray], conf: RefineConfig,
                models: ColourModels | None = None,
                sure: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    from tqdm import tqdm

    sure = sure or {}
    return {n: grabcut_refine(rgbs[n], priors[n], hulls[n], conf, models, sure.get(n))
            for n in tqdm(priors, desc="refine", unit="img")}


def _shared_models(rgbs: dict[str, np.ndarray], guesses: dict[str, np.ndarray],
                   silhouettes: dict[str, np.ndarray], conf: RefineConfig
                   ) -> ColourModels | None:
    """Colour models of the object and of the background around it, learned over all
    views: object = where the first guess and the hull's silhouette agree (eroded by the
    band), background = a ring around both (beyond twice the band)."""
    samples = []
    for n, sil in silhouettes.items():
        g = guesses[n]
        if not (sil.any() and g.any()):
            continue
        b = band_px(sil, conf)
        fg = shrink(sil & g, b)
        near = grow(sil | g, 2 * b)
        ring = grow(near, 4 * b) & ~near
        samples.append((rgbs[n], fg, ring))
    return colour_models(samples)


def _carve_seeds(model: QuickModel, fix: Fixation, rgbs: dict[str, np.ndarray],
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


def _multiview(rgbs: dict[str, np.ndarray], sizes: dict[str, tuple[int, int]],
               model: QuickModel, fix: Fixation, guesses: dict[str, np.ndarray],
               conf: SegmentConfig, info: dict[str, Any],
               salient: bool = True) -> dict[str, ViewResult]:
    """The hull + refinement loop on the registered views (``guesses``: first guesses
    at work size). A view whose first guess disagrees with the hull gets the refined
    re-projection; a view whose re-projection does not fit the image (a suspect camera)
    keeps its own refined first guess and leaves the hull."""
    cams: dict[str, ViewCamera] = model.cameras
    names = [n for n in rgbs if n in cams]
    active = list(names)
    current = {n: guesses[n] for n in names}
    results: dict[str, ViewResult] = {}
    for rnd in range(conf.rounds):
        t = time.perf_counter()
        small = {}
        for n in active:
            h, w = current[n].shape
            s = conf.hull_size / max(h, w)
            small[n] = cv2.resize(current[n].astype(np.uint8),
                                  (max(1, round(w * s)), max(1, round(h * s))),
                                  interpolation=cv2.INTER_AREA) > 0
        tols = conf.tolerance_candidates if rnd == 0 else \
            (conf.hull_tolerance[min(rnd - 1, len(conf.hull_tolerance) - 1)],)
        best = None
        if conf.shared_hull_grid:
            hulls = visual_hulls({n: cams[n] for n in active}, small, fix, tuple(tols),
                                 conf.hull, sizes, points=model.points,
                                 observed=model.observed)
        else:
            hulls = {tol: visual_hull({n: cams[n] for n in active}, small, fix,
                                      _replace(conf.hull, tolerance=tol), sizes,
                                      points=model.points, observed=model.observed)
                     for tol in tols}
        for tol in tols:
            hull = hulls[tol]
            if hull.num_occupied == 0:
                continue
            sils = {}
            for n in active:
                h, w = rgbs[n].shape[:2]
                sils[n] = project_hull(hull, cams[n], (h, w), w / float(sizes[n][0]))
            agree = [_iou(current[n], sils[n]) for n in active if current[n].any()]
            score = float(np.median(agree)) if agree else 0.0
            info.setdefault("tolerance_agreement", {})[f"{rnd}:{tol}"] = score
            if best is None or score > best[0]:
                best = (score, tol, hull, sils)
        if best is None:
            raise ValueError("no object found: the masks of the views have no common 3D "
                             "region around the point the cameras look at")
        _, tol, hull, silhouettes = best
        info.setdefault("hull_tolerance", []).append(tol)
        info.setdefault("hull_voxels", []).append(hull.num_occupied)
        info.setdefault("hull_s", []).append(time.perf_counter() - t)
        logger.info("hull round %d: tolerance %.2f, %d voxels", rnd + 1, tol,
                    hull.num_occupied)
        priors, sure = {}, {}
        for n in active:
            sil, g = silhouettes[n], current[n]
            grown = _grow(sil, max(2, round(0.01 * max(sil.shape))))
            cov = float((g & sil).sum() / max(sil.sum(), 1))
            outside = float((g & ~grown).sum() / max(g.sum(), 1))
            replaced = cov < conf.replace_below or outside > conf.outside_above
            priors[n] = sil if replaced else g & grown
            if replaced and conf.replaced_sure == "guess":
                # the hull is loose (concavities, the unseen underside): only where the
                # guess agrees with it is the object sure
                sure[n] = sil & g
            if rnd == 0:
                results[n] = ViewResult(g, "", cov, outside, replaced)
            elif replaced:
                results[n].replaced = True
        models = None
        t = time.perf_counter()
        if conf.colour_model == "shared":
            models = _shared_models(rgbs, {n: current[n] for n in active}, silhouettes,
                                    conf.refine)
        info.setdefault("colour_models_s", []).append(time.perf_counter() - t)
        t = time.perf_counter()
        refined = _refine_all(rgbs, priors, silhouettes, conf.refine, models, sure)
        info.setdefault("refine_s", []).append(time.perf_counter() - t)
        if rnd == 0:
            t = time.perf_counter()
            # is the re-projection on the object, or partly on the background (a wrong
            # camera, e.g. mirrored)? Such a view keeps its own guess and leaves the hull
            support_conf = _replace(conf.refine, max_side=min(conf.support_side,
                                                              conf.refine.max_side))
            support = {n: hull_support(rgbs[n], silhouettes[n], support_conf)
                       for n in active}
            suspect = [n for n in active if support[n] < conf.min_hull_support
                       and guesses[n].any()]
            if suspect and conf.colour_model == "view":
                models = None  # the per-view models of the guess alone
            elif suspect and models is None:
                models = _shared_models(rgbs, {n: current[n] for n in active
                                               if n not in suspect},
                                        {n: silhouettes[n] for n in active
                                         if n not in suspect}, conf.refine)
            alone = _per_image(rgbs, {n: guesses[n] for n in suspect}, conf, "", models)
            for n in suspect:
                refined[n] = alone[n].mask
                results[n].replaced = False
                results[n].source = ("salient" if salient else "carve") + \
                    " (camera disagrees)"
                active.remove(n)
            info["hull_support"] = support
            info["camera_suspect"] = suspect
            info["support_s"] = time.perf_counter() - t
        for n in active:
            current[n] = refined[n]
            results[n].mask = refined[n]
            results[n].hull_iou = _iou(refined[n], silhouettes[n])
        for n in names:
            if n not in active and rnd == 0:
                results[n].mask = refined[n]
    if salient and conf.keep_guess_above < 1.0:
        # the hull confirms the first guess: keep the guess, sharper than the hull's
        # refinement (the hull is loose in concavities and where few views see it)
        for n in active:
            if guesses[n].any() and _iou(guesses[n], results[n].mask) >= conf.keep_guess_above:
                results[n].mask = guesses[n]
                results[n].replaced = False
                results[n].source = "salient (confirmed by the hull)"
    return results


def _replace(conf: Any, **kw: Any) -> Any:
    import dataclasses

    return dataclasses.replace(conf, **kw)


def _per_image(rgbs: dict[str, np.ndarray], guesses: dict[str, np.ndarray],
               conf: SegmentConfig, source: str,
               models: ColourModels | None = None) -> dict[str, ViewResult]:
    """Each first guess refined against its image alone (no multi-view check; with
    ``models``, the colour models of the other views)."""
    hulls = {n: _grow(g, max(3, round(0.03 * max(g.shape)))) for n, g in guesses.items()}
    refined = _refine_all(rgbs, guesses, hulls, conf.refine, models)
    return {n: ViewResult(refined[n], source) for n in guesses}


def check_examples(examples_dir: Path, names: list[str]) -> dict[str, Path]:
    """Example masks named after images: ``{image name: mask path}``.

    Raises:
        FileNotFoundError: the folder does not exist.
        ValueError: it holds no mask, or masks naming images that are not in the image
            folder (all such files are named).
    """
    examples_dir = Path(examples_dir)
    if not examples_dir.is_dir():
        raise FileNotFoundError(f"examples folder {examples_dir} does not exist")
    files = sorted(p for p in examples_dir.rglob("*") if p.is_file()
                   and p.suffix.lower() == ".png")
    if not files:
        raise ValueError(f"examples folder {examples_dir} holds no mask (.png named "
                         "<image name>.png, e.g. IMG_0001.jpg.png)")
    by_colmap = {f"{n}.png": n for n in names}
    by_stem = {str(Path(n).with_suffix(".png")): n for n in names}
    found, unknown = {}, []
    for f in files:
        rel = f.relative_to(examples_dir).as_posix()
        name = by_colmap.get(rel) or by_stem.get(rel)
        if name is None:
            unknown.append(str(f))
        else:
            found[name] = f
    if unknown:
        raise ValueError(f"example masks name images that are not in the image folder: "
                         f"{', '.join(unknown)}; name each mask <image name>.png after an "
                         "image of the folder")
    return found


def _learned(method: str, images_dir: Path, names: list[str], rgbs: dict[str, np.ndarray],
             conf: SegmentConfig, examples: dict[str, Path]) -> dict[str, ViewResult]:
    from sadnet_sfm.segment import learned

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


def segment_images(images_dir: str | Path, out_dir: str | Path,
                   conf: SegmentConfig | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Object masks for every image of ``images_dir``, written to ``out_dir``.

    Returns the report (also ``out_dir/segment_report.json``): per image the mask's
    coverage, its ``source`` and whether the multi-view check replaced the first guess.

    Raises:
        FileExistsError: ``out_dir`` already holds masks or products (without
            ``overwrite``); nothing is written then.
        ValueError: no object found in any image; bad examples; unknown method.
        RuntimeError: ``method="salient"`` without onnxruntime (the message says how to
            install the extra).
    """
    conf = conf or SegmentConfig()
    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    names = list_images(images_dir)
    examples = check_examples(Path(conf.examples_dir), names) if conf.method == "examples" \
        else {}
    _check_output(out_dir, names, overwrite)
    from sadnet_sfm.segment.salient import salient_available

    method = conf.method
    notes: list[str] = []
    unavailable = salient_available()
    if method == "salient" and unavailable:
        raise RuntimeError(f"--method salient needs the U2-Net-p network: {unavailable}")
    if method == "auto" and unavailable:
        msg = (f"the salient first guess is unavailable ({unavailable}); segmenting with "
               "--method carve (fixation point and sparse points only)")
        logger.warning("%s", msg)
        notes.append(msg)
        method = "carve"
    logger.info("segment %d images of %s (method %s)", len(names), images_dir, method)
    clock = _StageClock()
    timings, cpu = clock.wall, clock.cpu
    clock.start()
    rgbs, sizes = {}, {}
    for n in names:
        rgbs[n], sizes[n] = _work_image(images_dir / n, conf.work_size)
    clock.stop("load")

    info: dict[str, Any] = {}
    if method in ("sam", "examples"):
        clock.start()
        results = _learned(method, images_dir, names, rgbs, conf, examples)
        clock.stop(method)
    else:
        guesses: dict[str, np.ndarray] = {}
        if method in ("auto", "salient"):
            clock.start()
            guesses = _salient_guesses(rgbs, conf, _cache_file(
                conf, images_dir, names, "salient", {"work_size": conf.work_size}))
            clock.stop("salient")
        results = {}
        fix = None
        if method in ("auto", "carve"):
            clock.start()
            model = _quick_model(images_dir, names, conf, out_dir)
            clock.stop("cameras")
            fix, why = _usable_cameras(model, names, conf)
            info["registered"] = len(model.cameras)
            if fix is None:
                msg = f"multi-view check skipped: {why}; each image is segmented alone"
                logger.warning("%s", msg)
                notes.append(msg)
            else:
                info["fixation_point"] = fix.point.tolist()
                clock.start()
                if method == "carve":
                    guesses.update(_carve_seeds(model, fix, rgbs, sizes))
                results = _multiview(rgbs, sizes, model, fix, guesses, conf, info,
                                     salient=method == "auto")
                for r in results.values():
                    if not r.source:
                        r.source = "hull" if r.replaced else (
                            "salient+hull" if method == "auto" else "carve")
                clock.stop("multiview")
        rest = [n for n in names if n not in results]
        if rest:
            if not guesses:
                raise ValueError(
                    "no object found: without the salient network (onnxruntime) the masks "
                    "come from the cameras alone, and the whole-image reconstruction gave "
                    f"none usable for {len(rest)} images ({notes[-1] if notes else ''}); "
                    'install the extra: pip install "sadnet_sfm[segment]"')
            clock.start()
            source = "salient" if method == "salient" or fix is None else "salient (unregistered)"
            results.update(_per_image(rgbs, {n: guesses[n] for n in rest}, conf, source))
            clock.stop("per_image")

    coverage = {n: float(results[n].mask.mean()) for n in names}
    empty = [n for n in names if coverage[n] < conf.min_coverage]
    if len(empty) == len(names):
        raise ValueError(f"no object found in any of the {len(names)} images of {images_dir} "
                         "(every mask is empty); give masks with --masks, or try "
                         "--method examples with a few masks you draw")
    clock.start()
    out_dir.mkdir(parents=True, exist_ok=True)
    full_masks = {}
    for n in names:
        m = _resize_mask(results[n].mask, sizes[n])
        if n in examples:
            m = read_mask(examples[n], sizes[n][::-1])
        full_masks[n] = m
        dst = out_dir / f"{n}.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(m.astype(np.uint8) * 255).save(dst)
    from sadnet_sfm.segment.overlays import contact_sheet

    contact_sheet([(n, rgbs[n], results[n].mask) for n in names], out_dir / "overlays.jpg",
                  notes={n: _note(results[n]) for n in names})
    clock.stop("write")
    timings["total"] = time.perf_counter() - t0
    cpu["total"] = _cpu_seconds() - cpu0
    report = {
        "images_dir": str(images_dir),
        "method": method,
        "requested_method": conf.method,
        "notes": notes,
        "num_images": len(names),
        "num_replaced": sum(r.replaced for r in results.values()),
        "empty": empty,
        "images": {n: {"coverage": coverage[n], "source": results[n].source,
                       "replaced_by_hull": results[n].replaced,
                       "first_guess_hull_coverage": results[n].first_guess_coverage,
                       "first_guess_outside_hull": results[n].first_guess_outside,
                       "hull_iou": results[n].hull_iou} for n in names},
        "multiview": info,
        "timings_s": timings,
        "cpu_s": cpu,
        "config": to_dict(conf),
    }
    (out_dir / "segment_report.json").write_text(json.dumps(report, indent=2) + "\n")
    for n in empty:
        logger.warning("no object found in %s: its mask is empty", n)
    logger.info("segment: %d masks in %s (%d replaced by the hull), %.1f s (%s)", len(names),
                out_dir, report["num_replaced"], timings["total"],
                ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    return report


def _note(r: ViewResult) -> str:
    return "hull" if r.replaced else ""


def _check_output(out_dir: Path, names: list[str], overwrite: bool) -> None:
    """Refuse to overwrite earlier masks or products unless ``overwrite``."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"output path {out_dir} exists and is not a folder; choose "
                              "another --out")
    if overwrite or not out_dir.is_dir():
        return
    clash = [p for p in PRODUCTS if (out_dir / p).exists()]
    for n in names:
        try:
            clash.append(mask_path_for(out_dir, n).name)
        except FileNotFoundError:
            pass
        if len(clash) > 3:
            break
    if clash:
        raise FileExistsError(f"output folder {out_dir} already holds masks or products "
                              f"({', '.join(clash[:4])}); pass --overwrite to replace them, "
                              "or choose another --out")
