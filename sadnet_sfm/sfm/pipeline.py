"""Object-only SfM: sROI features -> pairs -> matches -> verification -> mapping -> export.

:func:`reconstruct` wires the stages, each a function of its own module, chained by what
they return (hloc's layout on disk):

1. inputs: images, masks (given, ``"auto"`` = :func:`sadnet_sfm.segment.segment_images`
   first, or none), one camera per image (:func:`sadnet_sfm.io.images.camera_for_image`);
2. features (``features.h5``): the matcher's backend (:mod:`sadnet_sfm.sfm.backends`):
   HDM's sROI grid + dense descriptor + HOL in canonical and pair frames, or SIFT;
3. pairs (``pairs.txt``) and matching (``matches.h5``) (:mod:`sadnet_sfm.sfm.stages`);
4. database + verification (``database.db``, ``database_verified.db``);
5. mapping with the silhouette model check, optional pose refinement, export
   (``sparse/0`` = largest model, others ``sparse/1..``; ``points.ply`` / ``points.glb``)
   and ``report.json``; ``config.json`` and ``stages.json`` (what ``resume`` reads,
   :mod:`sadnet_sfm.sfm.resume`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from sadnet_sfm.config import to_dict, write_config
from sadnet_sfm.io.images import camera_for_image, list_images
from sadnet_sfm.io.masks import load_masks
from sadnet_sfm.sfm.backends import backend_for, match_mutual_ratio
from sadnet_sfm.sfm.config import (
    MATCHERS,
    ORIENTATIONS,
    SFM_HDM,
    VERIFICATIONS,
    ReconstructConfig,
    mapping_options,
    reconstruct_config_from_dict,
)
from sadnet_sfm.sfm.guided import read_descriptors
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.report import ReconstructionError, Report
from sadnet_sfm.sfm.resume import (
    FeatureSet,
    MatchStore,
    finished_run,
    input_fingerprint,
    load_features,
    prepare_resume,
    save_features,
    stage_values,
    write_stage,
)
from sadnet_sfm.sfm.stages import (
    Expansion,
    database_stage,
    expansion_stage,
    finish_matches,
    map_stage,
    match_stage,
    pairs_stage,
    verify_stage,
)

__all__ = ["MATCHERS", "ORIENTATIONS", "SFM_HDM", "VERIFICATIONS", "MappingConfig",
           "ReconstructConfig", "ReconstructionError", "Report", "map_stage",
           "mapping_options", "match_mutual_ratio", "reconstruct",
           "reconstruct_config_from_dict", "verify_stage"]

logger = logging.getLogger("sadnet_sfm")


def _inputs(images_dir: Path, masks_dir: str | Path | None, out_dir: Path, overwrite: bool,
            resume: bool) -> tuple[list[str], Path | None, bool]:
    """(image names, masks folder, whether the masks are made here): checks the folders,
    prepares ``out_dir`` and runs ``segment`` into ``out_dir/masks`` for ``"auto"``."""
    auto = masks_dir is not None and str(masks_dir) == "auto"
    masks = Path(masks_dir) if masks_dir is not None and not auto else None
    if masks is not None and not masks.is_dir():
        raise FileNotFoundError(f"mask directory {masks} does not exist")
    names = list_images(images_dir)
    prepare_resume(out_dir, overwrite, resume)
    if auto:
        from sadnet_sfm.segment import segment_images

        masks = out_dir / "masks"
        if not (resume and (masks / "segment_report.json").is_file()):
            segment_images(images_dir, masks, overwrite=overwrite or resume)
    return names, masks, auto


def _cameras(images_dir: Path, names: list[str], sizes: dict[str, tuple[int, int]],
             conf: ReconstructConfig) -> tuple[dict[str, Any], bool]:
    """(one camera per image, whether they are shared: ``conf.shared_camera``, else when
    every image has the same size)."""
    cameras = {n: camera_for_image(images_dir / n, sizes[n][0], sizes[n][1], conf.intrinsics)
               for n in names}
    shared = len(set(sizes.values())) == 1 if conf.shared_camera is None else conf.shared_camera
    return cameras, bool(shared)


def _features(images_dir: Path, names: list[str], masks: dict[str, np.ndarray],
              sizes: dict[str, tuple[int, int]], out_dir: Path, stage: dict[str, Any],
              conf: ReconstructConfig, resume: bool,
              timings: dict[str, float]) -> tuple[FeatureSet, bool]:
    """(features of every image, whether read back from ``features.h5``)."""
    path = out_dir / "features.h5"
    fs = load_features(path, names, stage) if resume else None
    if fs is not None:
        return fs, True
    fs = backend_for(conf).extract(images_dir, names, masks, conf, timings)
    t = time.perf_counter()
    save_features(path, fs, names, sizes, stage)
    logger.info("features: %s written (%.2f s)", path, time.perf_counter() - t)
    return fs, False


def _match(fs: FeatureSet, names: list[str], pairs: list[tuple[str, str]],
           cameras: dict[str, Any], out_dir: Path, stage: dict[str, Any],
           conf: ReconstructConfig, resume: bool
           ) -> tuple[dict[tuple[str, str], np.ndarray], Expansion, int]:
    """(matches of every pair with any, the pair expansion, pairs read back when resuming):
    ``pairs`` matched, expanded (:func:`expansion_stage`), ``matches.h5`` written; the
    in-memory features are freed after."""
    store = MatchStore(out_dir / "matches.h5", stage, {n: len(k) for n, k in
                                                       fs.keypoints.items()}, pairs, resume)
    num_back = len(store.found)
    match_stage(fs, pairs, store, conf)
    expansion = expansion_stage(fs, names, pairs, store, cameras, out_dir, conf)
    matches = finish_matches(store, expansion.pairs)
    fs.feats.clear()
    fs.sift.clear()
    return matches, expansion, num_back


def _summary(conf: ReconstructConfig, images_dir: Path, masks_dir: Path | None, auto: bool,
             expansion: Expansion, num_candidates: int, matches: dict, num_verified: int,
             num_kps: dict[str, int], shared: bool, fs: FeatureSet) -> dict[str, Any]:
    """The run's ``report.json`` ``extra`` before mapping."""
    pairs = expansion.pairs
    extra: dict[str, Any] = {
        "matcher": conf.matcher,
        "images_dir": str(images_dir.resolve()),  # read by `export` / `mesh` / `viz`
        "masks_dir": str(masks_dir.resolve()) if masks_dir is not None else None,
        "masks_source": "auto" if auto else ("given" if masks_dir else "none"),
        "verification": conf.verification,
        "num_pairs": len(pairs),
        "num_candidate_pairs": num_candidates,
        "num_matched_pairs": len(matches),
        "num_verified_pairs": int(num_verified),
        "mean_num_keypoints": float(np.mean(list(num_kps.values()))),
        "mean_num_matches": float(np.mean([len(m) for m in matches.values()]))
        if matches else 0.0,
        "shared_camera": bool(shared),
    }
    if fs.canonical is not None:
        extra["canonical"] = fs.canonical
    if expansion.rounds:
        extra["pair_expansion"] = {"rounds": expansion.rounds, "added_pairs": expansion.added}
    return extra


def reconstruct(
    images_dir: str | Path,
    masks_dir: str | Path | None,
    out_dir: str | Path,
    conf: ReconstructConfig | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> Report:
    """Object-only SfM of the images in ``images_dir`` restricted to their masks.

    Args:
        images_dir: folder of images (listed recursively).
        masks_dir: masks (``<image name>.png`` or ``<stem>.png``, nonzero = object);
            None = whole images; "auto" = made first by :func:`sadnet_sfm.segment.
            segment_images` into ``out_dir/masks``.
        out_dir: output folder; a non-empty one is refused unless ``overwrite`` or
            ``resume``.
        conf: options (defaults when None).
        overwrite: start afresh in a non-empty ``out_dir`` (removes this tool's products).
        resume: continue the run in ``out_dir`` (:mod:`sadnet_sfm.sfm.resume`): features
            and verified database with the same stage hash are reused, matching keeps the
            pairs already written, mapping starts again from the verified database; an
            output made with other options or inputs raises StageMismatchError.

    Returns the :class:`Report` (also written to ``out_dir/report.json``).

    Raises:
        ReconstructionError: no model was produced; the message says why (pair counts,
            the mapper's error), raised after ``report.json`` and ``database.db`` are written
            (``exc.report`` is the report).
    """
    conf = conf if conf is not None else ReconstructConfig()
    t_start = time.perf_counter()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    names, masks_dir, auto = _inputs(images_dir, masks_dir, out_dir, overwrite, resume)
    values = stage_values(to_dict(conf), input_fingerprint(images_dir, names, masks_dir))
    finished = finished_run(out_dir, values) if resume else None
    if finished is not None:
        return finished
    write_config(conf, out_dir / "config.json")
    logger.info("reconstruct %d images from %s: %s", len(names), images_dir, to_dict(conf))
    timings: dict[str, float] = {}

    t = time.perf_counter()
    masks, sizes = load_masks(images_dir, masks_dir, names)
    cameras, shared = _cameras(images_dir, names, sizes, conf)
    timings["load"] = time.perf_counter() - t

    t = time.perf_counter()
    fs, features_back = _features(images_dir, names, masks, sizes, out_dir,
                                  values["features"], conf, resume, timings)
    timings["features"] = time.perf_counter() - t
    num_kps = {n: len(k) for n, k in fs.keypoints.items()}
    logger.info("features: mean %.0f keypoints per image", np.mean(list(num_kps.values())))

    t = time.perf_counter()
    pairs, num_candidates = pairs_stage(fs, names, cameras, out_dir, conf, timings)
    matches, expansion, num_matched_before = _match(fs, names, pairs, cameras, out_dir,
                                                    values["matches"], conf, resume)
    timings["matching"] = time.perf_counter() - t

    t = time.perf_counter()
    database, num_verified, verified, database_back = database_stage(
        out_dir, cameras, fs.keypoints, matches, shared, conf, values["database"], resume,
        expansion if expansion.checked else None)
    timings["verification"] = time.perf_counter() - t
    extra = _summary(conf, images_dir, masks_dir, auto, expansion, num_candidates, matches,
                     num_verified, num_kps, shared, fs)
    if resume:
        extra["resumed"] = {"features": features_back, "matched_pairs": num_matched_before,
                            "database": database_back}
    try:
        report = map_stage(database, images_dir, out_dir, names, masks, masks_dir, num_kps,
                           verified, extra, timings, t_start, conf,
                           descriptors=lambda: read_descriptors(out_dir / "features.h5", names))
    except ReconstructionError:
        write_stage(out_dir, "mapping", None)
        raise
    write_stage(out_dir, "mapping", values["mapping"])
    return report
