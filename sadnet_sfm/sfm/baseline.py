"""Baseline: COLMAP's own SIFT pipeline (extraction, exhaustive matching, mapping).

Writes the same outputs as our pipeline (``sfm/pipeline.py``) so that both can be
compared with the same tools: ``database.db``, ``sparse/0`` (largest model; others in
``sparse/1..``), ``points.ply``, ``points.glb``, ``report.json``, ``config.json``.

Masks: COLMAP reads ``<mask_path>/<image name>.png`` (e.g. ``masks/img.jpg.png``) and
ignores features where the mask is 0. To accept both naming styles of
:func:`sadnet_sfm.io.images.mask_path_for` (and RGBA / grey masks), the masks are
re-written as 0/255 PNGs in COLMAP's naming under ``out_dir/colmap_masks``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap
from PIL import Image

from sadnet_sfm.config import write_config
from sadnet_sfm.io.images import image_size, list_images, mask_path_for, read_mask
from sadnet_sfm.io.outputs import prepare_output_dir
from sadnet_sfm.sfm.export import export_points
from sadnet_sfm.sfm.mapping import MappingConfig, run_mapping_models
from sadnet_sfm.sfm.report import Report, write_run_report

logger = logging.getLogger("sadnet_sfm")

#: COLMAP's stock mapper settings for the baseline (global BAs to their iteration limit, no
#: extra final BA), so that the comparison is with COLMAP as users run it.
COLMAP_MAPPING = MappingConfig(ba_global_function_tolerance=0.0, final_ba=False)


@dataclass(frozen=True)
class SiftBaselineConfig:
    """The resolved configuration of one baseline run (written to ``config.json``)."""

    images_dir: str
    masks_dir: str | None
    max_image_size: int | None
    mapper: str
    camera_mode: str
    max_num_features: int = 8192
    num_threads: int = -1
    mapping: MappingConfig = COLMAP_MAPPING
    camera_model: str | None = None
    camera_params: list[float] | None = None


def _stage_masks(
    images_dir: Path, masks_dir: Path, names: list[str], out: Path
) -> dict[str, np.ndarray]:
    masks = {}
    for name in names:
        w, h = image_size(images_dir / name)
        mask = read_mask(mask_path_for(masks_dir, name), (h, w))
        dst = out / f"{name}.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(mask.astype(np.uint8) * 255).save(dst)
        masks[name] = mask
    return masks


def _extract_and_match(conf: SiftBaselineConfig, images_dir: Path, names: list[str],
                       camera_mode: pycolmap.CameraMode, database: Path, out_dir: Path,
                       timings: dict[str, float]) -> dict[str, np.ndarray] | None:
    """COLMAP's SIFT extraction (inside the masks, staged in ``out_dir/colmap_masks``) and
    exhaustive matching + verification into ``database``; the masks read (None without)."""
    camera_model, camera_params = conf.camera_model, conf.camera_params
    max_image_size, num_threads = conf.max_image_size, conf.num_threads
    masks_dir = conf.masks_dir
    reader = pycolmap.ImageReaderOptions()
    if camera_model is not None:
        reader.camera_model = camera_model
    if camera_params:
        reader.camera_params = ",".join(f"{p:.10g}" for p in camera_params)
    masks = None
    if masks_dir is not None:
        t = time.perf_counter()
        staged = out_dir / "colmap_masks"
        masks = _stage_masks(images_dir, Path(masks_dir), names, staged)
        reader.mask_path = str(staged)
        timings["masks"] = time.perf_counter() - t

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size) if max_image_size else -1
    extraction.num_threads = num_threads
    extraction.use_gpu = pycolmap.has_cuda
    extraction.sift.max_num_features = conf.max_num_features
    t = time.perf_counter()
    pycolmap.extract_features(
        database,
        images_dir,
        image_names=names,
        camera_mode=camera_mode,
        reader_options=reader,
        extraction_options=extraction,
    )
    timings["extract"] = time.perf_counter() - t

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = pycolmap.has_cuda
    t = time.perf_counter()
    pycolmap.match_exhaustive(database, matching_options=matching)
    timings["match"] = time.perf_counter() - t
    return masks


def _map_and_export(database: Path, images_dir: Path, out_dir: Path, conf: SiftBaselineConfig,
                    num_images: int, timings: dict[str, float]
                    ) -> tuple[list[pycolmap.Reconstruction], dict[str, Any]]:
    """(models, largest first; the report's ``extra``): mapping (a failure is logged and
    recorded in ``extra["error"]``) and the export of the largest model."""
    max_image_size, mapper, mapping = conf.max_image_size, conf.mapper, conf.mapping
    t = time.perf_counter()
    extra: dict[str, Any] = {"max_image_size": max_image_size}
    with pycolmap.Database.open(database) as db:
        extra["num_verified_pairs"] = int(db.num_verified_image_pairs())
        extra["mean_num_features"] = float(db.num_keypoints()) / max(num_images, 1)
    recs: list[pycolmap.Reconstruction] = []
    try:
        recs = run_mapping_models(database, images_dir, out_dir, mapper, mapping)
    except RuntimeError as exc:
        logger.error("%s", exc)
        extra["error"] = str(exc)
    timings["mapping"] = time.perf_counter() - t

    if recs:
        t = time.perf_counter()
        info = export_points(recs[0], out_dir)
        extra["num_exported_points"] = info["num_points"]
        timings["export"] = time.perf_counter() - t
    return recs, extra


def run_colmap_sift(
    images_dir: str | Path,
    out_dir: str | Path,
    masks_dir: str | Path | None = None,
    max_image_size: int | None = None,
    mapper: Literal["incremental", "global"] = "incremental",
    overwrite: bool = False,
    mapping: MappingConfig | None = None,
    num_threads: int = -1,
    camera_model: str | None = None,
    camera_params: list[float] | None = None,
) -> Report:
    """COLMAP SIFT baseline on ``images_dir`` (optionally restricted to masks).

    Args:
        images_dir: folder of images (recursively listed).
        out_dir: output folder; must be empty unless ``overwrite``.
        masks_dir: optional object masks (``<image name>.png`` or ``<stem>.png``,
            nonzero = object); SIFT features outside are dropped by COLMAP.
        max_image_size: SIFT extraction resizes so max(W, H) <= this (None = full size).
        mapper: "incremental" (COLMAP) or "global" (GLOMAP).
        mapping: mapper options (when None: ``COLMAP_MAPPING``, COLMAP's stock incremental
            mapper, without our faster global-BA tolerance and final BA).
        camera_model, camera_params: known intrinsics for every image in COLMAP's model
            and parameter order (``ImageReaderOptions.camera_model/camera_params``), as
            ``reconstruct``'s ``intrinsics``; None = COLMAP's defaults (EXIF or 1.2 max(W, H)).

    Returns:
        the :class:`Report` (also in ``out_dir/report.json``); a run where no model could
        be built returns a report with ``num_registered == 0`` and the error in
        ``extra["error"]``.
    """
    t_start = time.perf_counter()
    mapping = mapping if mapping is not None else COLMAP_MAPPING
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    names = list_images(images_dir)
    prepare_output_dir(out_dir, overwrite)
    timings: dict[str, float] = {}

    sizes = {image_size(images_dir / n) for n in names}
    camera_mode = pycolmap.CameraMode.SINGLE if len(sizes) == 1 else pycolmap.CameraMode.AUTO
    conf = SiftBaselineConfig(
        images_dir=str(images_dir),
        masks_dir=str(masks_dir) if masks_dir else None,
        max_image_size=max_image_size,
        mapper=mapper,
        camera_mode=camera_mode.name,
        num_threads=num_threads,
        mapping=mapping,
        camera_model=camera_model,
        camera_params=list(camera_params) if camera_params else None,
    )
    write_config(conf, out_dir / "config.json")
    logger.info("COLMAP SIFT baseline: %s", conf)

    database = out_dir / "database.db"
    masks = _extract_and_match(conf, images_dir, names, camera_mode, database, out_dir,
                               timings)

    recs, extra = _map_and_export(database, images_dir, out_dir, conf, len(names), timings)
    timings["total"] = time.perf_counter() - t_start
    report = write_run_report(out_dir, recs, len(names), timings, masks,
                              f"colmap_sift_{mapper}", extra)
    logger.info("COLMAP SIFT: %d/%d images registered, %d points, %.1f s",
                report.num_registered, report.num_images, report.num_points3d,
                timings["total"])
    return report
