"""Sparse mapping with pycolmap (incremental COLMAP or global GLOMAP).

Output layout: ``output_dir/sparse/<k>`` for every model pycolmap returns, renumbered so
that ``sparse/0`` is the largest (most registered images, then most 3D points),
``sparse/1`` the next, and so on. pycolmap's own per-model folders are written to a
temporary ``output_dir/.mapping_tmp`` that is removed afterwards.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pycolmap

logger = logging.getLogger("sadnet_sfm")


@dataclass(frozen=True)
class MappingConfig:
    """Options of the mapper (mapped onto pycolmap's option objects)."""

    min_num_matches: int = 15  # min verified inliers for a pair to be used
    min_model_size: int = 3  # min registered images for a model to be kept
    multiple_models: bool = True
    max_num_models: int = 50
    init_min_num_inliers: int = 100  # incremental: inliers of the initial pair
    init_min_tri_angle: float = 16.0  # incremental: degrees
    abs_pose_min_num_inliers: int = 30  # incremental: registration of a new image
    filter_max_reproj_error: float = 4.0  # incremental: px
    ba_refine_focal_length: bool = True
    ba_refine_principal_point: bool = False
    ba_refine_extra_params: bool = True
    num_threads: int = -1  # -1 = all cores
    random_seed: int = 0  # >= 0 makes runs repeatable (-1 = random)
    extract_colors: bool = True
    # global: when < half the cameras have a focal prior, first run COLMAP's view-graph
    # calibration (focal lengths from the fundamental matrices; updates the database)
    calibrate_view_graph: bool = True


def incremental_options(
    conf: MappingConfig, image_dir: Path
) -> pycolmap.IncrementalPipelineOptions:
    """``pycolmap.IncrementalPipelineOptions`` from ``conf``."""
    o = pycolmap.IncrementalPipelineOptions()
    o.min_num_matches = conf.min_num_matches
    o.min_model_size = conf.min_model_size
    o.multiple_models = conf.multiple_models
    o.max_num_models = conf.max_num_models
    o.ba_refine_focal_length = conf.ba_refine_focal_length
    o.ba_refine_principal_point = conf.ba_refine_principal_point
    o.ba_refine_extra_params = conf.ba_refine_extra_params
    o.num_threads = conf.num_threads
    o.random_seed = conf.random_seed
    o.extract_colors = conf.extract_colors
    o.image_path = str(image_dir)
    o.mapper.init_min_num_inliers = conf.init_min_num_inliers
    o.mapper.init_min_tri_angle = conf.init_min_tri_angle
    o.mapper.abs_pose_min_num_inliers = conf.abs_pose_min_num_inliers
    o.mapper.filter_max_reproj_error = conf.filter_max_reproj_error
    o.mapper.num_threads = conf.num_threads
    o.mapper.random_seed = conf.random_seed
    o.triangulation.random_seed = conf.random_seed
    return o


def global_options(conf: MappingConfig, image_dir: Path) -> pycolmap.GlobalPipelineOptions:
    """``pycolmap.GlobalPipelineOptions`` (GLOMAP) from ``conf``."""
    o = pycolmap.GlobalPipelineOptions()
    o.min_num_matches = conf.min_num_matches
    o.min_model_size = conf.min_model_size
    o.multiple_models = conf.multiple_models
    o.num_threads = conf.num_threads
    o.random_seed = conf.random_seed
    o.image_path = str(image_dir)
    o.mapper.num_threads = conf.num_threads
    o.mapper.random_seed = conf.random_seed
    o.mapper.image_path = str(image_dir)
    ba = o.mapper.bundle_adjustment
    ba.refine_focal_length = conf.ba_refine_focal_length
    ba.refine_principal_point = conf.ba_refine_principal_point
    ba.refine_extra_params = conf.ba_refine_extra_params
    # CPU-only machines: GPU solvers would only log fall-back warnings
    o.mapper.global_positioning.use_gpu = pycolmap.has_cuda
    ba.ceres.use_gpu = pycolmap.has_cuda
    return o


def maybe_calibrate_view_graph(database_path: Path, random_seed: int = 0) -> bool:
    """Run ``pycolmap.calibrate_view_graph`` when < 50 % of the cameras have a focal prior.

    GLOMAP needs reasonable focal lengths; this estimates them from the verified
    fundamental matrices and upgrades the two-view geometries to CALIBRATED in place.
    Returns True when it ran and succeeded.
    """
    with pycolmap.Database.open(database_path) as db:
        cams = db.read_all_cameras()
    if not cams or sum(c.has_prior_focal_length for c in cams) >= 0.5 * len(cams):
        return False
    opts = pycolmap.ViewGraphCalibrationOptions()
    opts.random_seed = random_seed
    ok = bool(pycolmap.calibrate_view_graph(database_path, opts))
    logger.info("view-graph calibration of %d camera(s): %s", len(cams), "ok" if ok else "failed")
    return ok


def _model_key(rec: pycolmap.Reconstruction) -> tuple[int, int]:
    return (rec.num_reg_images(), rec.num_points3D())


def run_mapping(
    database_path: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    mapper: Literal["incremental", "global"] = "incremental",
    options: MappingConfig = MappingConfig(),
) -> pycolmap.Reconstruction:
    """Like :func:`run_mapping_models` but returns only the largest model (``sparse/0``)."""
    return run_mapping_models(database_path, image_dir, output_dir, mapper, options)[0]


def run_mapping_models(
    database_path: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    mapper: Literal["incremental", "global"] = "incremental",
    options: MappingConfig = MappingConfig(),
) -> list[pycolmap.Reconstruction]:
    """Run the mapper on a database with verified two-view geometries.

    Args:
        database_path: COLMAP database (cameras, rigs, frames, images, keypoints,
            two_view_geometries).
        image_dir: the image folder (for point colours).
        output_dir: models go to ``output_dir/sparse/<k>``, largest first.
        mapper: "incremental" (COLMAP) or "global" (GLOMAP).

    Returns:
        all non-empty models, largest first (``sparse/0``, ``sparse/1``, ...).

    Raises:
        RuntimeError: no model could be built (the message gives likely causes).
    """
    database_path, image_dir, output_dir = Path(database_path), Path(image_dir), Path(output_dir)
    if not database_path.is_file():
        raise FileNotFoundError(f"database {database_path} does not exist")
    if mapper not in ("incremental", "global"):
        raise ValueError(f"mapper must be 'incremental' or 'global', got {mapper!r}")
    tmp = output_dir / ".mapping_tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    logger.info("mapping (%s): %s", mapper, options)
    if mapper == "incremental":
        models = pycolmap.incremental_mapping(
            database_path, image_dir, tmp, incremental_options(options, image_dir)
        )
    else:
        if options.calibrate_view_graph:
            maybe_calibrate_view_graph(database_path, options.random_seed)
        models = pycolmap.global_mapping(
            database_path, image_dir, tmp, global_options(options, image_dir)
        )
    shutil.rmtree(tmp, ignore_errors=True)
    recs = sorted(models.values(), key=_model_key, reverse=True)
    recs = [r for r in recs if r.num_reg_images() > 0]
    if not recs:
        with pycolmap.Database.open(database_path) as db:
            n_img, n_ver = db.num_images(), db.num_verified_image_pairs()
        raise RuntimeError(
            f"{mapper} mapping produced no model from {database_path} ({n_img} images, "
            f"{n_ver} verified pairs). Likely causes: too few verified matches "
            f"(min_num_matches={options.min_num_matches}, "
            f"init_min_num_inliers={options.init_min_num_inliers}), too little baseline "
            "(init_min_tri_angle), or wrong intrinsics; try lowering those thresholds."
        )
    sparse = output_dir / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    for k, rec in enumerate(recs):
        d = sparse / str(k)
        d.mkdir(parents=True)
        rec.write(d)
    best = recs[0]
    logger.info(
        "mapping: %d model(s); largest has %d registered images, %d points",
        len(recs),
        best.num_reg_images(),
        best.num_points3D(),
    )
    return recs
