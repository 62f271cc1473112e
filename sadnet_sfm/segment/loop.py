"""The multi-view loop of ``--method auto`` / ``carve`` on the registered views.

Per round: a voxel hull of the current masks (round 1: the tolerance whose silhouettes
agree best with the first guesses; then the views whose guess disagrees with it are
guessed again on the crop around their silhouette and the hull carved again), re-projected
into every view; a view whose first guess still disagrees with it gets the silhouette as
its prior; colour models learned over all views;
every view refined against its image (:mod:`.refine`). After round 1, a view whose
re-projection does not fit its image (a suspect camera) keeps its own refined guess and
leaves the hull.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from sadnet_sfm.segment.cameras import QuickModel, ViewCamera
from sadnet_sfm.segment.config import SegmentConfig
from sadnet_sfm.segment.multiview import (
    Fixation,
    VoxelHull,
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
    shrink,
)
from sadnet_sfm.segment.salient import SalientNet

logger = logging.getLogger("sadnet_sfm")

Masks = dict[str, np.ndarray]


@dataclass
class ViewResult:
    """Per image: the mask (work size) and how it was obtained."""

    mask: np.ndarray
    source: str
    first_guess_coverage: float | None = None  # of the hull silhouette
    first_guess_outside: float | None = None  # share of the first guess outside it
    replaced: bool = False
    hull_iou: float | None = None  # final mask vs. the last re-projected hull


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def refine_all(rgbs: Masks, priors: Masks, hulls: Masks, conf: RefineConfig,
               models: ColourModels | None = None,
               sure: Masks | None = None) -> Masks:
    """:func:`grabcut_refine` of every prior against its image."""
    sure = sure or {}
    return {n: grabcut_refine(rgbs[n], priors[n], hulls[n], conf, models, sure.get(n))
            for n in tqdm(priors, desc="refine", unit="img")}


def shared_models(rgbs: Masks, guesses: Masks, silhouettes: Masks,
                  conf: RefineConfig) -> ColourModels | None:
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


def per_image(rgbs: Masks, guesses: Masks, conf: SegmentConfig, source: str,
              models: ColourModels | None = None) -> dict[str, ViewResult]:
    """Each first guess refined against its image alone (no multi-view check; with
    ``models``, the colour models of the other views)."""
    hulls = {n: grow(g, max(3, round(0.03 * max(g.shape)))) for n, g in guesses.items()}
    refined = refine_all(rgbs, guesses, hulls, conf.refine, models)
    return {n: ViewResult(refined[n], source) for n in guesses}


def _hulls(cams: dict[str, ViewCamera], small: Masks, model: QuickModel, fix: Fixation,
           sizes: dict[str, tuple[int, int]], tols: tuple[float, ...],
           conf: SegmentConfig) -> dict[float, VoxelHull]:
    if conf.shared_hull_grid:
        return visual_hulls(cams, small, fix, tuple(tols), conf.hull, sizes,
                            points=model.points, observed=model.observed)
    return {tol: visual_hull(cams, small, fix, dataclasses.replace(conf.hull, tolerance=tol),
                             sizes, points=model.points, observed=model.observed)
            for tol in tols}


def _best_hull(rgbs: Masks, sizes: dict[str, tuple[int, int]], model: QuickModel,
               fix: Fixation, current: Masks, active: list[str], conf: SegmentConfig,
               info: dict[str, Any], rnd: int) -> tuple[float, VoxelHull, Masks]:
    """(tolerance, hull, silhouettes) of round ``rnd``: of the candidate tolerances, the
    hull whose silhouettes agree best (median IoU) with the current masks."""
    cams = model.cameras
    small = {}
    for n in active:
        h, w = current[n].shape
        s = conf.hull_size / max(h, w)
        small[n] = cv2.resize(current[n].astype(np.uint8),
                              (max(1, round(w * s)), max(1, round(h * s))),
                              interpolation=cv2.INTER_AREA) > 0
    tols = conf.tolerance_candidates if rnd == 0 else \
        (conf.hull_tolerance[min(rnd - 1, len(conf.hull_tolerance) - 1)],)
    hulls = _hulls({n: cams[n] for n in active}, small, model, fix, sizes, tols, conf)
    best = None
    for tol in tols:
        hull = hulls[tol]
        if hull.num_occupied == 0:
            continue
        sils = {}
        for n in active:
            h, w = rgbs[n].shape[:2]
            sils[n] = project_hull(hull, cams[n], (h, w), w / float(sizes[n][0]))
        agree = [iou(current[n], sils[n]) for n in active if current[n].any()]
        score = float(np.median(agree)) if agree else 0.0
        info.setdefault("tolerance_agreement", {})[f"{rnd}:{tol}"] = score
        if best is None or score > best[0]:
            best = (score, tol, hull, sils)
    if best is None:
        raise ValueError("no object found: the masks of the views have no common 3D "
                         "region around the point the cameras look at")
    return best[1], best[2], best[3]


def _priors(silhouettes: Masks, current: Masks, active: list[str], conf: SegmentConfig,
            results: dict[str, ViewResult], rnd: int) -> tuple[Masks, Masks]:
    """(prior, sure object) per view: the current mask where the hull agrees with it, the
    silhouette where it does not (``results`` records which)."""
    priors, sure = {}, {}
    for n in active:
        sil, g = silhouettes[n], current[n]
        grown = grow(sil, max(2, round(0.01 * max(sil.shape))))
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
    return priors, sure


def _disagrees(guess: np.ndarray, sil: np.ndarray, conf: SegmentConfig) -> bool:
    """The first guess covers too little of the hull's silhouette or lies outside it (the
    test of :func:`_priors`)."""
    grown = grow(sil, max(2, round(0.01 * max(sil.shape))))
    cov = float((guess & sil).sum() / max(sil.sum(), 1))
    outside = float((guess & ~grown).sum() / max(guess.sum(), 1))
    return cov < conf.replace_below or outside > conf.outside_above


def recropped_guesses(rgbs: Masks, silhouettes: Masks, current: Masks, active: list[str],
                      conf: SegmentConfig) -> Masks:
    """New first guesses for the views whose guess disagrees with the hull: the salient
    net on the crop around the hull's silhouette (its box grown by ``conf.recrop_margin``
    of its size per side), where the object fills the input and a salient background
    object elsewhere in the frame no longer wins. A new guess is kept only when it agrees
    better (IoU) with the silhouette than the old one."""
    todo = [n for n in active if silhouettes[n].any() and
            _disagrees(current[n], silhouettes[n], conf)]
    if not todo:
        return {}
    net = SalientNet(num_threads=conf.num_threads)
    out = {}
    for n in todo:
        sil = silhouettes[n]
        h, w = sil.shape
        rows, cols = np.nonzero(sil)
        py = int(conf.recrop_margin * (rows.max() - rows.min()))
        px = int(conf.recrop_margin * (cols.max() - cols.min()))
        r0, r1 = max(0, rows.min() - py), min(h, rows.max() + py + 1)
        c0, c1 = max(0, cols.min() - px), min(w, cols.max() + px + 1)
        raw = net.predict(rgbs[n][r0:r1, c0:c1], normalise=False)
        if float(raw.max()) < conf.min_saliency:
            continue
        guess = np.zeros((h, w), bool)
        guess[r0:r1, c0:c1] = raw > conf.salient_threshold * float(raw.max())
        if iou(guess, sil) > iou(current[n], sil):
            out[n] = guess
    return out


def _check_cameras(rgbs: Masks, silhouettes: Masks, guesses: Masks, current: Masks,
                   active: list[str], refined: Masks, results: dict[str, ViewResult],
                   models: ColourModels | None, conf: SegmentConfig, info: dict[str, Any],
                   salient: bool) -> None:
    """Is the re-projection on the object, or partly on the background (a wrong camera,
    e.g. mirrored)? Such a view keeps its own refined guess and leaves ``active``."""
    t = time.perf_counter()
    support_conf = dataclasses.replace(conf.refine, max_side=min(conf.support_side,
                                                                 conf.refine.max_side))
    support = {n: hull_support(rgbs[n], silhouettes[n], support_conf) for n in active}
    suspect = [n for n in active if support[n] < conf.min_hull_support and guesses[n].any()]
    if suspect and conf.colour_model == "view":
        models = None  # the per-view models of the guess alone
    elif suspect and models is None:
        models = shared_models(rgbs, {n: current[n] for n in active if n not in suspect},
                               {n: silhouettes[n] for n in active if n not in suspect},
                               conf.refine)
    alone = per_image(rgbs, {n: guesses[n] for n in suspect}, conf, "", models)
    for n in suspect:
        refined[n] = alone[n].mask
        results[n].replaced = False
        results[n].source = ("salient" if salient else "carve") + " (camera disagrees)"
        active.remove(n)
    info["hull_support"] = support
    info["camera_suspect"] = suspect
    info["support_s"] = time.perf_counter() - t


def _keep_confirmed(guesses: Masks, active: list[str], results: dict[str, ViewResult],
                    threshold: float) -> None:
    """The hull confirms the first guess: keep the guess, sharper than the hull's
    refinement (the hull is loose in concavities and where few views see it)."""
    for n in active:
        if guesses[n].any() and iou(guesses[n], results[n].mask) >= threshold:
            results[n].mask = guesses[n]
            results[n].replaced = False
            results[n].source = "salient (confirmed by the hull)"


def multiview_masks(rgbs: Masks, sizes: dict[str, tuple[int, int]], model: QuickModel,
                    fix: Fixation, guesses: Masks, conf: SegmentConfig, info: dict[str, Any],
                    salient: bool = True) -> dict[str, ViewResult]:
    """The hull + refinement loop on the registered views (``guesses``: first guesses at
    work size; ``info`` receives the loop's figures for the report)."""
    names = [n for n in rgbs if n in model.cameras]
    active = list(names)
    current = {n: guesses[n] for n in names}
    results: dict[str, ViewResult] = {}
    for rnd in range(conf.rounds):
        t = time.perf_counter()
        tol, hull, silhouettes = _best_hull(rgbs, sizes, model, fix, current, active, conf,
                                            info, rnd)
        if rnd == 0 and salient and conf.recrop_margin > 0:
            recropped = recropped_guesses(rgbs, silhouettes, current, active, conf)
            info["recropped"] = sorted(recropped)
            if recropped:  # the hull again at the chosen tolerance, the new guesses voting
                current.update(recropped)
                tol, hull, silhouettes = _best_hull(
                    rgbs, sizes, model, fix, current, active,
                    dataclasses.replace(conf, tolerance_candidates=(tol,)), info, rnd)
        info.setdefault("hull_tolerance", []).append(tol)
        info.setdefault("hull_voxels", []).append(hull.num_occupied)
        info.setdefault("hull_s", []).append(time.perf_counter() - t)
        logger.info("hull round %d: tolerance %.2f, %d voxels", rnd + 1, tol,
                    hull.num_occupied)
        priors, sure = _priors(silhouettes, current, active, conf, results, rnd)
        models = None
        t = time.perf_counter()
        if conf.colour_model == "shared":
            models = shared_models(rgbs, {n: current[n] for n in active}, silhouettes,
                                   conf.refine)
        info.setdefault("colour_models_s", []).append(time.perf_counter() - t)
        t = time.perf_counter()
        refined = refine_all(rgbs, priors, silhouettes, conf.refine, models, sure)
        info.setdefault("refine_s", []).append(time.perf_counter() - t)
        if rnd == 0:
            _check_cameras(rgbs, silhouettes, guesses, current, active, refined, results,
                           models, conf, info, salient)
        for n in active:
            current[n] = refined[n]
            results[n].mask = refined[n]
            results[n].hull_iou = iou(refined[n], silhouettes[n])
        for n in names:
            if n not in active and rnd == 0:
                results[n].mask = refined[n]
    if salient and conf.keep_guess_above < 1.0:
        _keep_confirmed(guesses, active, results, conf.keep_guess_above)
    return results
