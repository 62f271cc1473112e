"""Pose refinement with precisely localised keypoints guided by the object-only model.

The sROI grid keypoints register every view but are localised less precisely than
scale-space extrema. After mapping, :func:`refine_with_sift` adds SIFT keypoints (DoG
extrema with sub-pixel localisation) inside each mask, matches them between the verified
image pairs (mutual nearest neighbours with a ratio test) and keeps those the epipolar
geometry of the model's own poses confirms, appends them to the
database with the grid keypoints, re-triangulates every track with the model's poses and
runs the final bundle adjustment on both kinds of observations. Registration stays the
HDM's: no image is added or removed here.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2  # noqa: F401  (before pycolmap: their bundled zlib builds clash otherwise)
import numpy as np
import pycolmap
import torch

from sadnet_sfm.features.sift import detect_rootsift
from sadnet_sfm.io.images import read_grey
from sadnet_sfm.io.masks import resize_mask
from sadnet_sfm.matching.kernels import resolve_kernel, shortlist_rows
from sadnet_sfm.sfm.database import read_database, write_database
from sadnet_sfm.sfm.mapping import MappingConfig, final_bundle_adjustment, incremental_options
from sadnet_sfm.utils import parallel_map

__all__ = ["POSE_REFINE_METHODS", "PoseRefineConfig", "guided_matches", "refine_with_sift"]

logger = logging.getLogger("sadnet_sfm")

POSE_REFINE_METHODS = ("none", "sift")
_CROP_MARGIN_PX = 64  # SIFT runs on the mask's bounding box grown by this (working px)


@dataclass(frozen=True)
class PoseRefineConfig:
    """Options of the pose refinement.

    Attributes:
        method: "sift" (pose-guided SIFT tracks added before the final adjustment) or
            "none" (the default: the stage costs about a third of a fox run, BENCHMARKS.md).
        max_features: SIFT keypoints per image (inside its mask).
        contrast: SIFT contrast threshold (OpenCV's ``contrastThreshold``; 0.02, about
            COLMAP's peak threshold, finds several times OpenCV's default 0.04 keypoints on
            low-contrast surfaces such as fur).
        max_image_size: SIFT runs on the image downscaled to this long side (px; None =
            full resolution).
        ratio: Lowe ratio of the SIFT matches.
        max_epipolar_px: a candidate lies within this distance (px) of the epipolar line
            of the model's poses.
        grid_tracks: which grid tracks stay in the last adjustment: "all"; "weak" (only
            those observed by a view with fewer than ``min_sift_observations`` SIFT
            observations: the grid's localisation no longer pulls the views SIFT holds
            well); "none" (the SIFT tracks alone: a view with few of them is weakly held).
        min_sift_observations: see ``grid_tracks``.
    """

    method: str = "none"
    max_features: int = 8192
    contrast: float = 0.02
    max_image_size: int | None = None
    ratio: float = 0.8
    max_epipolar_px: float = 1.5
    grid_tracks: str = "weak"
    min_sift_observations: int = 100

    def __post_init__(self) -> None:
        if self.method not in POSE_REFINE_METHODS:
            raise ValueError(f"pose_refine.method must be one of {POSE_REFINE_METHODS}, got "
                             f"{self.method!r}")
        if self.grid_tracks not in ("all", "weak", "none"):
            raise ValueError("pose_refine.grid_tracks must be 'all', 'weak' or 'none', got "
                             f"{self.grid_tracks!r}")
        if (self.max_features < 16 or not 0.0 < self.ratio <= 1.0 or self.max_epipolar_px <= 0
                or self.contrast <= 0):
            raise ValueError("PoseRefineConfig: max_features >= 16, ratio in (0, 1], "
                             f"max_epipolar_px > 0 and contrast > 0, got {self}")


def _normalised(cam: pycolmap.Camera, xy: np.ndarray) -> np.ndarray:
    """Ours (pixel centres at integers) -> homogeneous normalised coordinates (N, 3)."""
    x = np.asarray(cam.cam_from_img(np.asarray(xy, np.float64) + 0.5), np.float64)
    return np.c_[x.reshape(-1, 2), np.ones(len(xy))]


def guided_matches(x0: np.ndarray, d0: np.ndarray, x1: np.ndarray, d1: np.ndarray,
                   E: np.ndarray, focal: float, ratio: float, max_px: float) -> np.ndarray:
    """Mutual nearest neighbours with a ratio test, kept where they fit the epipolar line.

    Args:
        x0, x1: homogeneous normalised coordinates (N0, 3), (N1, 3); d0, d1: unit
            descriptors (N0, D), (N1, D); E: essential matrix with x1^T E x0 = 0;
            focal: px per normalised unit (for ``max_px``).

    Returns:
        int64 (K, 2) indices: each pair is the other's nearest neighbour, passes the ratio
        test over all candidates (a match ambiguous in the image stays out even when it
        fits the line) and lies within ``max_px`` of the other's epipolar line (both
        directions).
    """
    if len(x0) < 2 or len(x1) < 2:
        return np.zeros((0, 2), np.int64)
    d0 = np.ascontiguousarray(d0, np.float32)
    d1 = np.ascontiguousarray(d1, np.float32)
    sim = np.matmul(d0, d1.T)  # (N0, N1); squared distance = 2 - 2 sim for unit descriptors
    top_vals, top_idx = shortlist_rows(torch.from_numpy(sim), 2, resolve_kernel("auto"))
    vals, arg = top_vals.numpy(), top_idx.numpy()[:, 0]
    dist = np.maximum(2.0 - 2.0 * vals, 0.0)
    ok = dist[:, 0] < ratio**2 * dist[:, 1]
    ok &= vals[:, 0] >= sim.max(axis=0)[arg]  # mutual: the best of its column too
    # epipolar distances of each row's candidate only, both directions
    xa, xb = np.asarray(x0, np.float64), np.asarray(x1, np.float64)[arg]
    line1 = xa @ E.T  # epipolar lines in image 1
    line0 = xb @ E  # in image 0
    alg = np.abs(np.einsum("ij,ij->i", line1, xb))
    d_in1 = alg / np.maximum(np.linalg.norm(line1[:, :2], axis=1), 1e-12)
    d_in0 = alg / np.maximum(np.linalg.norm(line0[:, :2], axis=1), 1e-12)
    ok &= np.maximum(d_in0, d_in1) * focal < max_px
    rows = np.nonzero(ok)[0]
    return np.stack([rows, arg[rows]], 1).astype(np.int64)


def _essential(rec: pycolmap.Reconstruction, a: Any, b: Any) -> np.ndarray:
    """E with x_b^T E x_a = 0 from the model's poses of images a and b."""
    rel = b.cam_from_world() * a.cam_from_world().inverse()
    t = np.asarray(rel.translation, np.float64)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ np.asarray(rel.rotation.matrix(), np.float64)


def _sift_in_mask(path: Path, mask: np.ndarray, conf: PoseRefineConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints float32 (N, 2) in original pixels, RootSIFT (N, 128)) of one image, inside
    its original-resolution ``mask``."""
    grey, scale = read_grey(path, conf.max_image_size)
    work = resize_mask(mask, grey.shape)
    rows, cols = np.nonzero(work.any(axis=1))[0], np.nonzero(work.any(axis=0))[0]
    if not len(rows):
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    # the pyramid of the mask's box only (with a margin for the descriptor windows)
    m = _CROP_MARGIN_PX
    r0, r1 = max(0, rows[0] - m), min(grey.shape[0], rows[-1] + 1 + m)
    c0, c1 = max(0, cols[0] - m), min(grey.shape[1], cols[-1] + 1 + m)
    found = detect_rootsift(grey[r0:r1, c0:c1], work[r0:r1, c0:c1], conf.max_features,
                            min_keypoints=2, contrast=conf.contrast)
    xy, desc = found.keypoints + np.array([c0, r0], np.float32), found.descriptors
    xy = ((xy + 0.5) / scale - 0.5).astype(np.float32)  # original pixels
    h, w = mask.shape
    r = np.clip(np.rint(xy[:, 1]).astype(int), 0, h - 1)
    c = np.clip(np.rint(xy[:, 0]).astype(int), 0, w - 1)
    inside = mask[r, c]
    return xy[inside], desc[inside]


def _rewrite_database(database_path: Path, dbc: Any, names: list[str],
                      sift: dict[str, tuple[np.ndarray, np.ndarray]],
                      found: dict[tuple[str, str], np.ndarray], keep_grid: bool
                      ) -> dict[str, int]:
    """Rewrite the database with each image's keypoints followed by its SIFT keypoints and
    each verified pair's inliers followed by its guided SIFT matches (the grid's dropped
    when not ``keep_grid``); returns where each image's SIFT keypoints start."""
    offset = {n: len(dbc.keypoints[n]) if keep_grid else 0 for n in names}
    keypoints = {n: np.concatenate([dbc.keypoints[n], sift[n][0]]) if keep_grid
                 else sift[n][0] for n in names}
    tvgs = {}
    for pair, g in dbc.two_view_geometries.items():
        parts = [np.asarray(g.inlier_matches, np.int64)] if keep_grid else []
        if pair in found and len(found[pair]):
            parts.append(found[pair] + np.array([offset[pair[0]], offset[pair[1]]]))
        if not parts or not sum(len(p) for p in parts):
            continue
        new = pycolmap.TwoViewGeometry()
        new.config, new.F, new.E, new.H = g.config, g.F, g.E, g.H
        new.inlier_matches = np.concatenate(parts).astype(np.uint32)
        tvgs[pair] = new
    shared = len({c.camera_id for c in dbc.cameras.values()}) == 1
    raw = dbc.matches if keep_grid else {}
    write_database(database_path, [(n, dbc.cameras[n]) for n in names], keypoints, raw,
                   shared, tvgs, overwrite=True)
    return offset


def refine_with_sift(rec: pycolmap.Reconstruction, database_path: Path, images_dir: Path,
                     masks: dict[str, np.ndarray], conf: PoseRefineConfig,
                     mapping: MappingConfig, num_workers: int | None = None
                     ) -> tuple[pycolmap.Reconstruction, dict[str, Any]]:
    """Add pose-guided SIFT tracks to a finished model and adjust it again.

    The database at ``database_path`` is rewritten with every image's keypoints followed
    by its SIFT keypoints and every verified pair's inliers followed by its guided SIFT
    matches, so that it stays consistent with the returned model.

    Args:
        rec: the model (registered images' poses are the guide); database_path: its
            database; masks: original-resolution bool masks by image name.

    Returns:
        (the re-triangulated, adjusted model, a summary for the report).
    """
    dbc = read_database(database_path, ours=True)
    posed = {im.name: im for im in rec.images.values() if im.has_pose}
    names = sorted(dbc.image_ids, key=lambda n: dbc.image_ids[n])

    def extract(n: str) -> tuple[np.ndarray, np.ndarray]:
        if n not in posed:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
        return _sift_in_mask(images_dir / n, masks[n], conf)

    sift = dict(zip(names, parallel_map(extract, names, num_workers, "sift", "img"),
                    strict=True))
    pairs = [p for p in dbc.two_view_geometries if p[0] in posed and p[1] in posed]

    def match(pair: tuple[str, str]) -> np.ndarray:
        a, b = pair
        ia, ib = posed[a], posed[b]
        ca, cb = rec.cameras[ia.camera_id], rec.cameras[ib.camera_id]
        focal = 0.5 * (ca.mean_focal_length() + cb.mean_focal_length())
        return guided_matches(_normalised(ca, sift[a][0]), sift[a][1],
                              _normalised(cb, sift[b][0]), sift[b][1],
                              _essential(rec, ia, ib), focal, conf.ratio,
                              conf.max_epipolar_px)

    found = dict(zip(pairs, parallel_map(match, pairs, num_workers, "sift matching"),
                     strict=True))
    keep_grid = conf.grid_tracks != "none"
    offset = _rewrite_database(database_path, dbc, names, sift, found, keep_grid)
    options = incremental_options(mapping, images_dir)
    before = rec.num_points3D()
    with tempfile.TemporaryDirectory() as tmp:
        new_rec = pycolmap.triangulate_points(rec, database_path, images_dir, tmp,
                                              clear_points=True, options=options,
                                              refine_intrinsics=False)
    final_bundle_adjustment(new_rec, mapping, images_dir)
    pruned = 0
    if conf.grid_tracks == "weak":
        pruned = _prune_grid_tracks(new_rec, offset, conf.min_sift_observations)
        if pruned:
            final_bundle_adjustment(new_rec, mapping, images_dir)
    num = int(sum(len(m) for m in found.values()))
    logger.info("pose refinement (sift): %.0f keypoints per image, %d guided matches over "
                "%d pairs; %d -> %d points", np.mean([len(s[0]) for s in sift.values()]),
                num, len(pairs), before, new_rec.num_points3D())
    summary = {"method": conf.method, "num_sift_matches": num, "num_pairs": len(pairs),
               "mean_sift_keypoints": float(np.mean([len(s[0]) for s in sift.values()])),
               "num_points_before": before, "num_grid_tracks_removed": pruned}
    return new_rec, summary


def _prune_grid_tracks(rec: pycolmap.Reconstruction, offset: dict[str, int],
                       min_sift_obs: int) -> int:
    """Delete the grid tracks (all observations below each image's SIFT offset) that no
    weak view (fewer than ``min_sift_obs`` SIFT observations) observes; returns how many."""
    sift_obs = {}
    for im in rec.images.values():
        if im.has_pose:
            start = offset[im.name]
            sift_obs[im.image_id] = sum(1 for k, p in enumerate(im.points2D)
                                        if k >= start and p.has_point3D())
    weak = {i for i, k in sift_obs.items() if k < min_sift_obs}
    names = {im.image_id: im.name for im in rec.images.values()}
    doomed = []
    for pid, pt in rec.points3D.items():
        els = pt.track.elements
        if all(e.point2D_idx < offset[names[e.image_id]] for e in els) and not any(
                e.image_id in weak for e in els):
            doomed.append(pid)
    for pid in doomed:
        rec.delete_point3D(pid)
    logger.info("pose refinement: %d grid tracks removed (%d weak views keep theirs)",
                len(doomed), len(weak))
    return len(doomed)
