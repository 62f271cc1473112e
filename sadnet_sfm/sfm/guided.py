"""Guided re-matching of verified pairs inside their epipolar band (track densification).

With the grid keypoints, each pair's mutual nearest neighbours are a small subset of the
keypoints at wide baselines, chosen independently per pair, so few keypoints of a view are
matched in both of its neighbouring pairs: the incremental mapper then finds too few 2D-3D
correspondences to register the next view and the model falls apart. Re-matching each
verified pair with the nearest neighbour searched only among the keypoints within
``max_epipolar_px`` of the pair's epipolar line (the ratio test among those candidates
too) gives each pair more matches and the views longer tracks. It is a fallback (less
accurate than the first matches where those suffice: BENCHMARKS.md, *Guided re-matching*).
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
import pycolmap

from sadnet_sfm.sfm.check import map_with_silhouette_check
from sadnet_sfm.sfm.database import (
    COLMAP_PIXEL_OFFSET,
    _pinhole_pixels,
    read_database,
    write_database,
)
from sadnet_sfm.sfm.mapping import MappingConfig, write_models
from sadnet_sfm.utils import parallel_map

logger = logging.getLogger("sadnet_sfm")


@dataclass(frozen=True)
class GuidedConfig:
    """Options of :func:`guided_rematch_database`."""

    max_epipolar_px: float = 2.0  # candidates within this distance of both epipolar lines
    ratio: float = 0.95  # ratio test among those candidates (descriptor distances)
    # :func:`map_with_guided_fallback`: re-match when the largest model has fewer than this
    # share of the images (0 = never)
    min_model_fraction: float = 0.75

    def __post_init__(self) -> None:
        if not self.max_epipolar_px > 0 or not 0 < self.ratio <= 1:
            raise ValueError("GuidedConfig: need max_epipolar_px > 0 and 0 < ratio <= 1, got "
                             f"{self.max_epipolar_px}, {self.ratio}")
        if not 0 <= self.min_model_fraction <= 1:
            raise ValueError("GuidedConfig: min_model_fraction must be in [0, 1], got "
                             f"{self.min_model_fraction}")


def guided_pair_matches(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray,
                        F: np.ndarray, conf: GuidedConfig = GuidedConfig()) -> np.ndarray:
    """Mutual nearest neighbours among the keypoints near each other's epipolar line.

    Args:
        p0, p1: pixel coordinates (N0, 2), (N1, 2) in the frame of ``F``
            (x1^T F x0 = 0); d0, d1: descriptors (N0, D), (N1, D) (compared after
            L2 normalisation).

    Returns:
        int64 (K, 2) indices: within ``conf.max_epipolar_px`` of both epipolar lines, each
        the other's nearest neighbour among such candidates, passing the ratio test
        among them.
    """
    if len(p0) < 2 or len(p1) < 2:
        return np.zeros((0, 2), np.int64)
    h0 = np.c_[p0, np.ones(len(p0))]
    h1 = np.c_[p1, np.ones(len(p1))]
    line1, line0 = h0 @ F.T, h1 @ F  # (N0, 3) lines in image 1, (N1, 3) in image 0
    alg = np.abs(line1 @ h1.T)  # (N0, N1)
    far = np.maximum(alg / np.maximum(np.linalg.norm(line1[:, :2], axis=1), 1e-12)[:, None],
                     alg / np.maximum(np.linalg.norm(line0[:, :2], axis=1), 1e-12)[None, :])
    u0, u1 = (d.astype(np.float32) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
              for d in (d0, d1))
    dist = np.clip(2.0 - 2.0 * (u0 @ u1.T), 0.0, None)
    dist[far > conf.max_epipolar_px] = np.inf
    rows = np.arange(len(p0))
    best2 = np.argpartition(dist, 1, axis=1)[:, :2]
    v = dist[rows[:, None], best2]
    order = np.argsort(v, axis=1)
    first = best2[rows, order[:, 0]]
    b0, b1 = v[rows, order[:, 0]], v[rows, order[:, 1]]
    ok = np.isfinite(b0) & (b0 < conf.ratio**2 * b1)  # squared distances
    ok &= dist.argmin(axis=0)[first] == rows
    keep = np.flatnonzero(ok)
    return np.stack([keep, first[keep]], 1).astype(np.int64)


def read_descriptors(features_path: str | Path, names: list[str]) -> dict[str, np.ndarray]:
    """name -> float32 (N, D) descriptors of ``OUT/features.h5`` (its rows are the
    database's keypoints, every frame included)."""
    features_path = Path(features_path)
    if not features_path.is_file():
        raise FileNotFoundError(f"features file {features_path} does not exist (run the "
                                "features stage of reconstruct first)")
    with h5py.File(features_path, "r") as f:
        missing = [n for n in names if n not in f]
        if missing:
            raise ValueError(f"{features_path} has no features for {missing[:3]}; it belongs "
                             "to another image set")
        return {n: np.asarray(f[n]["descriptors"], np.float32).T for n in names}


def _union(guided: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """The guided matches plus the first inliers neither of whose keypoints they use."""
    used0, used1 = set(guided[:, 0].tolist()), set(guided[:, 1].tolist())
    extra = [m for m in inliers.tolist() if m[0] not in used0 and m[1] not in used1]
    return np.concatenate([guided, np.asarray(extra, np.int64).reshape(-1, 2)])


def guided_rematch_database(database_path: str | Path, output_path: str | Path,
                            descriptors: dict[str, np.ndarray],
                            conf: GuidedConfig = GuidedConfig(),
                            num_workers: int | None = None) -> dict[str, int]:
    """Write ``output_path``: ``database_path`` with every verified pair's inliers replaced
    by its guided matches (:func:`guided_pair_matches` with the pair's F) united with the
    first inliers; the geometries (F / E, configuration) are kept.

    Args:
        descriptors: image name -> descriptors (N, D), rows as the database's
            keypoints (the features stage's: :func:`read_descriptors`).
        num_workers: threads for the pairs (None: every core).

    Returns:
        {"pairs", "inliers_before", "inliers_after"}.
    """
    db = read_database(database_path, ours=True)
    for name, kps in db.keypoints.items():
        if name not in descriptors or len(descriptors[name]) != len(kps):
            raise ValueError(f"guided re-matching: descriptors of {name} do not match the "
                             f"{len(kps)} keypoints of {database_path}; pass the features "
                             "stage's descriptors of this database")
    verified = [(pair, g) for pair, g in db.two_view_geometries.items()
                if len(g.inlier_matches) and g.F is not None]

    def rematch(item: tuple) -> np.ndarray:
        (a, b), g = item
        p0 = db.keypoints[a].astype(np.float64) + COLMAP_PIXEL_OFFSET
        p1 = db.keypoints[b].astype(np.float64) + COLMAP_PIXEL_OFFSET
        if g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED:  # F on pinhole px
            p0, p1 = _pinhole_pixels(db.cameras[a], p0), _pinhole_pixels(db.cameras[b], p1)
        inliers = np.asarray(g.inlier_matches, np.int64).reshape(-1, 2)
        return _union(guided_pair_matches(p0, descriptors[a], p1, descriptors[b],
                                          np.asarray(g.F, np.float64), conf), inliers)

    matches = dict(db.matches)
    tvgs: dict = {}
    before = after = 0
    for ((a, b), g), u in zip(verified, parallel_map(rematch, verified, num_workers),
                              strict=True):
        before += len(g.inlier_matches)
        after += len(u)
        new = pycolmap.TwoViewGeometry(config=g.config, F=g.F,
                                       inlier_matches=u.astype(np.uint32))
        if g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED:
            new.E = g.E
        tvgs[(a, b)] = new
        matches[(a, b)] = u
    names = sorted(db.image_ids, key=db.image_ids.__getitem__)
    shared = len({int(c.camera_id) for c in db.cameras.values()}) == 1
    write_database(output_path, [(n, db.cameras[n]) for n in names], db.keypoints, matches,
                   shared, tvgs, overwrite=True)
    logger.info("guided re-matching: %d verified pairs, %d -> %d inlier matches",
                len(tvgs), before, after)
    return {"pairs": len(tvgs), "inliers_before": before, "inliers_after": after}


def map_with_guided_fallback(
    database_path: str | Path, image_dir: str | Path, output_dir: str | Path,
    masks: dict[str, np.ndarray],
    descriptors: dict[str, np.ndarray] | Callable[[], dict[str, np.ndarray]],
    mapper: Literal["incremental", "global"] = "incremental",
    options: MappingConfig | None = None, conf: GuidedConfig = GuidedConfig(),
    num_workers: int | None = None,
) -> tuple[list[pycolmap.Reconstruction], dict[str, Any]]:
    """:func:`~sadnet_sfm.sfm.check.map_with_silhouette_check`; when its largest model
    has fewer than ``conf.min_model_fraction`` of the images (or there is none), the
    verified pairs are re-matched (:func:`guided_rematch_database`, into
    ``output_dir/database_guided.db``) and mapped again, and that result replaces the
    first when its largest model registers more images and the check leaves no camera
    misplaced (``descriptors``: per image, rows = its database keypoints; a callable is
    called only then). Returns (models, largest first, written to ``output_dir/sparse``; the
    check's info with ``info["guided"]``: what the fallback did). Raises the first
    mapping's RuntimeError when neither mapping makes a model."""
    database_path, output_dir = Path(database_path), Path(output_dir)
    try:
        recs, info = map_with_silhouette_check(database_path, image_dir, output_dir, masks,
                                               mapper, options)
    except RuntimeError as exc:
        logger.info("mapping produced no model (%s); trying guided re-matching", exc)
        recs, info, failure = [], {}, exc
    else:
        failure = None
    with pycolmap.Database.open(database_path) as db:
        n_images = db.num_images()
    before = recs[0].num_reg_images() if recs else 0
    info["guided"] = {"used": False, "registered_before": before}
    if before >= conf.min_model_fraction * n_images:
        return recs, info
    output_dir.mkdir(parents=True, exist_ok=True)
    guided_db = output_dir / "database_guided.db"
    if callable(descriptors):
        descriptors = descriptors()
    info["guided"].update(guided_rematch_database(database_path, guided_db, descriptors,
                                                  conf, num_workers))
    with tempfile.TemporaryDirectory(dir=output_dir) as tmp:
        try:
            recs2, info2 = map_with_silhouette_check(guided_db, image_dir, tmp, masks,
                                                     mapper, options)
        except RuntimeError as exc:
            logger.info("guided re-matching: mapping produced no model: %s", exc)
            recs2, info2 = [], {}
    after = recs2[0].num_reg_images() if recs2 else 0
    info["guided"]["registered_after"] = after
    if after > before and not info2.get("misplaced"):
        logger.info("guided re-matching: largest model %d -> %d of %d images (kept)",
                    before, after, n_images)
        info2["guided"] = {**info["guided"], "used": True}
        write_models(recs2, output_dir)
        return recs2, info2
    logger.info("guided re-matching: largest model %d -> %d of %d images (not kept)",
                before, after, n_images)
    if failure is not None:
        raise failure
    return recs, info
