"""The stages :func:`sadnet_sfm.sfm.pipeline.reconstruct` chains after the features:
pairs -> matching (``matches.h5``) -> database + verification (``database_verified.db``) ->
mapping + model check -> optional pose refinement -> export + ``report.json``. Each stage
reads what the one before returned; matching and verification skip what an earlier run
with the same stage hash left on disk (:mod:`sadnet_sfm.sfm.resume`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sadnet_sfm.matching.pairs import (
    select_pairs,
    transitive_pairs,
    vlad_descriptors,
    write_pairs_txt,
)
from sadnet_sfm.sfm.backends import backend_for
from sadnet_sfm.sfm.check import map_with_silhouette_check
from sadnet_sfm.sfm.config import ReconstructConfig, mapping_options
from sadnet_sfm.sfm.database import (
    estimate_two_view_geometries,
    read_database,
    verify_matches,
    write_database,
    write_two_view_geometries,
)
from sadnet_sfm.sfm.export import export_points
from sadnet_sfm.sfm.guided import map_with_guided_fallback
from sadnet_sfm.sfm.mapping import run_mapping_models, write_models
from sadnet_sfm.sfm.pose_refine import refine_with_sift
from sadnet_sfm.sfm.report import (
    ReconstructionError,
    Report,
    dropped_views,
    no_model_message,
    write_run_report,
)
from sadnet_sfm.sfm.resume import (
    FeatureSet,
    MatchStore,
    copy_database,
    read_stage,
    write_stage,
)
from sadnet_sfm.utils import parallel_map

logger = logging.getLogger("sadnet_sfm")

Pair = tuple[str, str]


def pairs_stage(fs: FeatureSet, names: list[str], cameras: dict[str, Any], out_dir: Path,
                conf: ReconstructConfig, timings: dict[str, float]) -> tuple[list[Pair], int]:
    """(pairs to match, written to ``out_dir/pairs.txt``; the number selected before the
    screening): exhaustive or retrieval, screened when asked, plus every pair that asked for
    a frame of its own (those overlap even if the retrieval or the screening left them out)."""
    t = time.perf_counter()
    pairs = select_pairs(names, lambda: vlad_descriptors(fs.local_descs), conf.pairs.max_exhaustive,
                         conf.pairs.num_neighbors, mode=conf.pairs.selection)
    fs.local_descs.clear()
    num_candidates = len(pairs)
    screened = backend_for(conf).screen(pairs, fs, cameras, conf)
    if screened is not None:
        timings["screen"] = time.perf_counter() - t
    pairs = list(pairs if screened is None else screened)
    selected = set(pairs)
    pairs += [p for p in fs.pair_frames if p not in selected and p[::-1] not in selected]
    write_pairs_txt(pairs, out_dir / "pairs.txt")
    return pairs, num_candidates


def match_stage(fs: FeatureSet, pairs: list[Pair], store: MatchStore,
                conf: ReconstructConfig) -> None:
    """The pairs not yet in ``store`` matched and added to it as they come
    (:func:`finish_matches` writes ``matches.h5``)."""
    backend = backend_for(conf)
    todo = [p for p in pairs if p not in store]
    parallel_map(lambda pair: backend.match(fs, pair, conf), todo, conf.num_workers,
                 "matching", on_result=lambda pair, r: store.add(pair, *r))
    logger.info("matching: %d pairs matched, %d read back", len(todo), len(pairs) - len(todo))


def finish_matches(store: MatchStore, pairs: list[Pair]) -> dict[Pair, np.ndarray]:
    """``matches.h5`` written with every pair of ``pairs``; their matches int64 (K, 2) (the
    pairs with any, in ``pairs`` order)."""
    store.finish(pairs)
    logger.info("matching: %s written (%.2f s)", store.path, store.write_s)
    return {p: store.found[p][0] for p in pairs if len(store.found[p][0])}


@dataclass
class Expansion:
    """What :func:`expansion_stage` found: every pair matched (selected + added), the
    geometries of the pairs it verified that passed, which pairs it verified, the rounds."""

    pairs: list[Pair]
    geometries: dict[Pair, Any] = field(default_factory=dict)
    checked: set[Pair] = field(default_factory=set)
    rounds: int = 0
    added: int = 0


def expansion_stage(fs: FeatureSet, names: list[str], pairs: list[Pair], store: MatchStore,
                    cameras: dict[str, Any], out_dir: Path, conf: ReconstructConfig
                    ) -> Expansion:
    """Transitive pair expansion (``conf.expansion_*``) after ``pairs`` were matched: verify
    the new pairs (our verification), match the pairs :func:`transitive_pairs` proposes,
    repeat; ``pairs.txt`` lists every pair matched. Nothing to do when ``pairs`` is every
    pair of ``names`` or the expansion is off."""
    out = Expansion(list(pairs))
    complete = len(pairs) == len(names) * (len(names) - 1) // 2
    if complete or not (conf.pairs.expansion_min_inliers and conf.pairs.expansion_rounds):
        return out
    tried = {frozenset(p) for p in pairs}
    new = list(pairs)
    for _ in range(conf.pairs.expansion_rounds):
        found = {p: store.found[p][0] for p in new if len(store.found[p][0])}
        out.geometries.update(estimate_two_view_geometries(
            cameras, fs.keypoints, found, conf.verify, False, conf.num_workers))
        out.checked.update(new)
        inliers = {p: len(g.inlier_matches) for p, g in out.geometries.items()}
        new = transitive_pairs(names, inliers, tried, conf.pairs.expansion_min_inliers)
        if not new:
            break
        out.rounds += 1
        out.added += len(new)
        logger.info("pairs: expansion round %d: %d pairs (images verified with a common "
                    "third by >= %d inliers)", out.rounds, len(new),
                    conf.pairs.expansion_min_inliers)
        tried.update(frozenset(p) for p in new)
        out.pairs += new
        store.load(new)
        match_stage(fs, new, store, conf)
    write_pairs_txt(out.pairs, out_dir / "pairs.txt")
    return out


def database_stage(out_dir: Path, cameras: dict[str, Any], keypoints: dict[str, np.ndarray],
                   matches: dict[Pair, np.ndarray], shared: bool, conf: ReconstructConfig,
                   stage: dict[str, Any] | None, resume: bool, known: Expansion | None = None
                   ) -> tuple[Path, int, dict[Pair, int], bool]:
    """(``out_dir/database.db``, verified pairs, inliers per pair, whether it was read
    back): the verified database of an earlier run with the same stage hash ``stage`` is
    copied back when resuming, else the database is written and verified afresh (``known``:
    the pairs the expansion verified already)."""
    database, verified_db = out_dir / "database.db", out_dir / "database_verified.db"
    record = read_stage(out_dir, "database", stage) if resume else None
    if record is not None and verified_db.is_file():
        copy_database(verified_db, database)
        logger.info("verification: %s read back (same stage hash)", verified_db)
        return (database, int(record["num_verified"]),
                {(a, b): int(k) for a, b, k in record["verified"]}, True)
    for suffix in ("", "-wal", "-shm", "-journal"):  # a killed run's
        database.with_name(database.name + suffix).unlink(missing_ok=True)
    num_verified, verified = verify_stage(database, out_dir / "pairs.txt", cameras, keypoints,
                                          matches, shared, conf, known)
    copy_database(database, verified_db)
    write_stage(out_dir, "database", stage, num_verified=int(num_verified),
                verified=[[a, b, k] for (a, b), k in verified.items()])
    return database, num_verified, verified, False


def verify_stage(database: Path, pairs_txt: Path, cameras: dict[str, Any],
                  keypoints: dict[str, np.ndarray], matches: dict[tuple[str, str], np.ndarray],
                  shared: bool, conf: ReconstructConfig, known: Expansion | None = None
                  ) -> tuple[int, dict[tuple[str, str], int]]:
    """Write the database and verify its pairs (our verification: not those ``known``
    already verified); (verified pairs, inliers per pair)."""
    names = list(cameras)
    write_database(database, [(n, cameras[n]) for n in names], keypoints, matches, shared)
    if conf.verification == "ours":
        checked = known.checked if known is not None else set()
        tvgs = estimate_two_view_geometries(
            cameras, keypoints, {p: m for p, m in matches.items() if p not in checked},
            conf.verify, True, conf.num_workers)
        if known is not None:
            tvgs = {p: known.geometries[p] if p in known.geometries else tvgs[p]
                    for p in matches if p in known.geometries or p in tvgs}
        write_two_view_geometries(database, tvgs)
        return len(tvgs), {pair: len(g.inlier_matches) for pair, g in tvgs.items()}
    import pycolmap

    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = conf.verify.max_error_px
    opts.min_num_inliers = conf.verify.min_num_inliers
    num_verified = verify_matches(database, pairs_txt, opts)
    return num_verified, {pair: len(g.inlier_matches)
                          for pair, g in read_database(database).two_view_geometries.items()}


def map_stage(database: Path, images_dir: Path, out_dir: Path, names: list[str],
              masks: dict[str, np.ndarray], masks_dir: Path | None, num_kps: dict[str, int],
              verified: dict[tuple[str, str], int], extra: dict[str, Any],
              timings: dict[str, float], t_start: float, conf: ReconstructConfig,
              method: str | None = None,
              descriptors: Callable[[], dict[str, np.ndarray]] | None = None) -> Report:
    """Mapping (with the silhouette model check when there are masks), optional pose
    refinement, export and ``report.json`` from a verified ``database``; ``verified`` =
    inliers per pair; ``method`` names the run in the report (None: from ``conf``);
    ``descriptors``: the database keypoints' descriptors per image, for the guided
    re-matching fallback of a model that leaves views out (``conf.check.guided_fallback``,
    :func:`sadnet_sfm.sfm.guided.map_with_guided_fallback`; None = no fallback).
    Raises ReconstructionError when no model was produced."""
    best_inliers: dict[str, int] = {}
    for (a, b), k in verified.items():
        for n in (a, b):
            best_inliers[n] = max(best_inliers.get(n, 0), k)
    t = time.perf_counter()
    recs = []
    mapping = mapping_options(conf)
    logger.info("mapping (%s) from %s", conf.mapper, database)
    try:
        if conf.check.silhouette and masks_dir is not None and descriptors is not None:
            recs, extra["silhouette_check"] = map_with_guided_fallback(
                database, images_dir, out_dir, masks, descriptors, conf.mapper, mapping,
                conf.check.guided_fallback, conf.num_workers)
        elif conf.check.silhouette and masks_dir is not None:
            recs, extra["silhouette_check"] = map_with_silhouette_check(
                database, images_dir, out_dir, masks, conf.mapper, mapping
            )
        else:
            recs = run_mapping_models(database, images_dir, out_dir, conf.mapper, mapping)
    except RuntimeError as exc:
        logger.error("%s", exc)
        extra["error"] = str(exc)
    timings["mapping"] = time.perf_counter() - t

    if recs and conf.pose_refine.method == "sift" and conf.matcher == "hdm":
        t = time.perf_counter()
        recs[0], extra["pose_refine"] = refine_with_sift(
            recs[0], database, images_dir, masks, conf.pose_refine, mapping, conf.num_workers)
        write_models(recs, out_dir)
        timings["pose_refine"] = time.perf_counter() - t

    if recs:
        t = time.perf_counter()
        info = export_points(
            recs[0],
            out_dir,
            conf.export.remove_outliers,
            conf.export.outlier_nb_neighbors,
            conf.export.outlier_std_ratio,
        )
        extra["num_exported_points"] = info["num_points"]
        timings["export"] = time.perf_counter() - t
    extra["dropped_views"] = dropped_views(names, recs, num_kps, best_inliers,
                                           mapping.abs_pose_min_num_inliers,
                                           conf.verify.min_num_inliers)
    for n, why in extra["dropped_views"].items():
        logger.warning("view %s not registered: %s", n, why)
    timings["total"] = time.perf_counter() - t_start
    report = write_run_report(out_dir, recs, len(names), timings,
                              masks if masks_dir is not None else None,
                              method or f"{conf.matcher}_{conf.verification}_{conf.mapper}",
                              extra)
    logger.info(
        "reconstruct: %d/%d images registered, %d points, object fraction %s, %.1f s (%s)",
        report.num_registered,
        report.num_images,
        report.num_points3d,
        report.object_fraction,
        timings["total"],
        ", ".join(f"{k} {v:.1f}" for k, v in timings.items()),
    )
    if not recs:
        raise ReconstructionError(
            no_model_message(report, out_dir, conf.verify.min_num_inliers), report)
    return report
