"""Rough cameras for segmentation: a quick whole-image COLMAP SIFT reconstruction.

The images are matched at a reduced size with few features (pycolmap's SIFT extraction
and exhaustive matching; sequential matching for long sets) and mapped with fast mapper
settings. The cameras only need to be good enough to carve a voxel hull, not for SfM.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

logger = logging.getLogger("sadnet_sfm")


@dataclass(frozen=True)
class ViewCamera:
    """One calibrated view: ``x_cam = R @ x_world + t``; ``camera`` projects to pixels
    (COLMAP's +0.5 origin) of the original image."""

    R: np.ndarray  # float64 (3, 3)
    t: np.ndarray  # float64 (3,)
    camera: pycolmap.Camera

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit viewing direction (camera +z) in world coordinates."""
        return self.R[2].copy()

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) of world points (N, 3) (pixel centres at integers, our
        convention) and depths (N,); points behind the camera get NaN pixels."""
        cam = np.asarray(points, np.float64) @ self.R.T + self.t
        depth = cam[:, 2].copy()
        uv = np.full((len(cam), 2), np.nan)
        front = depth > 1e-9
        if front.any():
            uv[front] = np.asarray(self.camera.img_from_cam(cam[front]), np.float64) - 0.5
        return uv, depth


@dataclass(frozen=True)
class CameraConfig:
    """Options of :func:`quick_cameras`.

    Attributes:
        max_image_size: SIFT extraction size (px, long side).
        max_num_features: SIFT features per image.
        max_exhaustive: exhaustive matching up to this many images, else sequential
            matching with ``sequential_overlap`` neighbours (plus loop detection off).
        pairs_per_image: 0 = match every pair (up to ``max_exhaustive`` images); k > 0 =
            match each image with the k others that share the most mutual nearest
            neighbours among ``shortlist_features`` of its descriptors (largest scales)
            and their partners (:func:`shortlist_pairs`), when that is fewer pairs.
        shortlist_features: descriptors per image that rank the pairs.
        num_threads: -1 = all cores.
        min_pose_inliers: a view registers with at least this many 2D-3D inliers
            (COLMAP's ``abs_pose_min_num_inliers``).
    """

    max_image_size: int = 640
    max_num_features: int = 2048
    max_exhaustive: int = 80
    sequential_overlap: int = 15
    pairs_per_image: int = 12
    shortlist_features: int = 512
    num_threads: int = -1
    min_pose_inliers: int = 15


@dataclass
class QuickModel:
    """What the quick reconstruction gave: cameras of the registered views, the sparse
    points (P, 3), which points each view observes (indices into ``points``) and the
    seconds it took."""

    cameras: dict[str, ViewCamera]
    points: np.ndarray
    seconds: float
    error: str | None = None
    observed: dict[str, np.ndarray] = field(default_factory=dict)


def _mapper_options(num_threads: int, min_pose_inliers: int = 15
                    ) -> pycolmap.IncrementalPipelineOptions:
    o = pycolmap.IncrementalPipelineOptions()
    o.mapper.abs_pose_min_num_inliers = int(min_pose_inliers)
    o.num_threads = num_threads
    o.random_seed = 0
    o.extract_colors = False
    o.multiple_models = False
    o.ba_global_max_refinements = 1
    o.ba_global_function_tolerance = 1e-3
    o.ba_refine_principal_point = False
    o.mapper.num_threads = num_threads
    o.mapper.random_seed = 0
    return o


def model_cameras(rec: pycolmap.Reconstruction) -> dict[str, ViewCamera]:
    """Cameras of the registered images of a COLMAP model, by image name."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        M = np.asarray(im.cam_from_world().matrix(), np.float64)
        out[im.name] = ViewCamera(M[:, :3].copy(), M[:, 3].copy(), rec.cameras[im.camera_id])
    return out


def quick_cameras(images_dir: Path, names: list[str], conf: CameraConfig | None = None,
                  work_dir: Path | None = None) -> QuickModel:
    """Whole-image SIFT reconstruction of ``names`` at reduced size (COLMAP via pycolmap).

    Returns the largest model's cameras (in original-image pixels) and points; an empty
    :class:`QuickModel` with ``error`` set when no model could be built.
    """
    conf = conf or CameraConfig()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        database = Path(tmp) / "database.db"
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = int(conf.max_image_size)
        extraction.num_threads = conf.num_threads
        extraction.use_gpu = pycolmap.has_cuda
        extraction.sift.max_num_features = int(conf.max_num_features)
        sizes = set()
        from sadnet_sfm.io.images import image_size

        for n in names:
            sizes.add(image_size(Path(images_dir) / n))
        mode = pycolmap.CameraMode.SINGLE if len(sizes) == 1 else pycolmap.CameraMode.AUTO
        pycolmap.extract_features(database, images_dir, image_names=names, camera_mode=mode,
                                  extraction_options=extraction)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = conf.num_threads
        matching.use_gpu = pycolmap.has_cuda
        pairs = None
        if 0 < conf.pairs_per_image < len(names) - 1 and len(names) <= conf.max_exhaustive:
            pairs = shortlist_pairs(database, conf.pairs_per_image, conf.shortlist_features)
        if pairs is not None:
            listing = Path(tmp) / "pairs.txt"
            listing.write_text("".join(f"{a} {b}\n" for a, b in pairs))
            imported = pycolmap.ImportedPairingOptions()
            imported.match_list_path = str(listing)
            pycolmap.match_image_pairs(database, matching_options=matching,
                                       pairing_options=imported)
            logger.info("quick reconstruction: %d shortlisted pairs of %d", len(pairs),
                        len(names) * (len(names) - 1) // 2)
        elif len(names) <= conf.max_exhaustive:
            pycolmap.match_exhaustive(database, matching_options=matching)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = int(conf.sequential_overlap)
            pycolmap.match_sequential(database, matching_options=matching,
                                      pairing_options=pairing)
        t_match = time.perf_counter() - t0
        try:
            models = pycolmap.incremental_mapping(database, images_dir, tmp,
                                                  _mapper_options(conf.num_threads,
                                                                  conf.min_pose_inliers))
        except RuntimeError as exc:
            models = {}
            logger.info("quick reconstruction failed: %s", exc)
    recs = sorted((r for r in models.values() if r.num_reg_images() > 0),
                  key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
    seconds = time.perf_counter() - t0
    if not recs:
        return QuickModel({}, np.zeros((0, 3)), seconds,
                          "the whole-image SIFT reconstruction built no model")
    rec = recs[0]
    pts = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    observed = _observations(rec)
    logger.info("quick reconstruction: %d/%d views registered, %d points, %.1f s "
                "(features + matching %.1f s)", rec.num_reg_images(), len(names), len(pts),
                seconds, t_match)
    return QuickModel(model_cameras(rec), pts, seconds, observed=observed)


def _observations(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Per registered image name: int64 indices (into the points in ``rec.points3D``
    order) of the points it observes."""
    by_image: dict[int, list[int]] = {}
    for k, p in enumerate(rec.points3D.values()):
        for el in p.track.elements:
            by_image.setdefault(el.image_id, []).append(k)
    return {rec.images[i].name: np.unique(np.asarray(v, np.int64))
            for i, v in by_image.items() if i in rec.images}


def shortlist_pairs(database: Path, k: int, num_features: int = 512
                    ) -> list[tuple[str, str]]:
    """Image pairs worth matching, from the SIFT descriptors already in a COLMAP database.

    Each image keeps its ``k`` partners with the most mutual nearest neighbours between
    the ``num_features`` largest-scale descriptors of both (a cheap global ranking; every
    pair of the union is listed once, by image name).
    """
    db = pycolmap.Database.open(str(database))
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.name)
        descs = []
        for im in images:
            d = np.asarray(db.read_descriptors(im.image_id).data, np.float32)
            kp = np.asarray(db.read_keypoints(im.image_id), np.float64)
            if len(d) and kp.shape[1] >= 6:
                scale = np.abs(kp[:, 2] * kp[:, 5] - kp[:, 3] * kp[:, 4])
                d = d[np.argsort(-scale, kind="stable")[:num_features]]
            else:
                d = d[:num_features]
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            descs.append(d)
    finally:
        db.close()
    n = len(images)
    f = max((len(d) for d in descs), default=0)
    stack = np.zeros((n, max(f, 1), 128), np.float32)  # padded rows: never a nearest one
    for i, d in enumerate(descs):
        stack[i, :len(d)] = d
    score = np.zeros((n, n))
    for i in range(n - 1):
        if not len(descs[i]):
            continue
        rest = stack[i + 1:]
        sim = (stack[i] @ rest.reshape(-1, 128).T).reshape(f, n - i - 1, f)
        ab = sim.argmax(2)  # (f, m): nearest in view j of each of view i's descriptors
        ba = sim.argmax(0)  # (m, f): nearest in view i of each of view j's descriptors
        mutual = ba[np.arange(n - i - 1)[None, :], ab] == np.arange(f)[:, None]
        mutual[len(descs[i]):] = False
        score[i, i + 1:] = score[i + 1:, i] = mutual.sum(0)
    keep = set()
    for i in range(n):
        for j in np.argsort(-score[i], kind="stable")[:k]:
            if j != i:
                keep.add((min(i, int(j)), max(i, int(j))))
    return [(images[i].name, images[j].name) for i, j in sorted(keep)]

