"""Sparse mapping with pycolmap (incremental COLMAP or global GLOMAP).

Output layout: ``output_dir/sparse/<k>`` for every model pycolmap returns, renumbered so
that ``sparse/0`` is the largest (most registered images, then most 3D points),
``sparse/1`` the next, and so on. pycolmap's own per-model folders are written to a
temporary ``output_dir/.mapping_tmp`` that is removed afterwards.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pycolmap

logger = logging.getLogger("sadnet_sfm")


#: final-BA losses by name
_LOSSES = {
    "trivial": pycolmap.LossFunctionType.TRIVIAL,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "huber": pycolmap.LossFunctionType.HUBER,
}


@dataclass(frozen=True)
class MappingConfig:
    """Options of the mapper (mapped onto pycolmap's option objects).

    Incremental mapper: ``ba_global_function_tolerance`` (0 = pycolmap's default, each
    global BA to its iteration limit) and ``ba_global_max_refinements`` (BA + filter passes
    per intermediate global BA: 1, since every model gets the final stage below) trade
    time for polish of the growing model. The final stage of every incremental model:
    ``final_ba`` (one more global BA, to ``final_ba_function_tolerance``, with a robust
    ``final_ba_loss`` so that the ghost matches of a symmetric object pull less),
    ``final_retriangulate`` (the tracks re-built from every verified match with the final
    poses, :func:`retriangulate`), and
    ``final_filter_rel`` (observations over this multiple of the median reprojection error
    removed, each image keeping ``final_filter_min_obs``, the BA run again,
    ``final_filter_rounds`` times; 0 = off). With the silhouette model check the filter
    runs once, on the model the check returns (:func:`filter_and_adjust`).
    Global mapper (GLOMAP): ``calibrate_view_graph`` runs on a copy of the database (it
    rewrites the geometries; the database keeps them as verified) and
    ``global_retriangulate`` re-builds each model's tracks from the verified matches.
    How each default was chosen (fox, lego, the synthetic scenes): BENCHMARKS.md, *Mapping
    options*.
    """

    min_num_matches: int = 15  # min verified inliers for a pair to be used
    min_model_size: int = 3  # min registered images for a model to be kept
    multiple_models: bool = True
    max_num_models: int = 50
    init_min_num_inliers: int = 100  # incremental: inliers of the initial pair
    init_min_tri_angle: float = 16.0  # incremental: degrees
    abs_pose_min_num_inliers: int = 30  # incremental: registration of a new image
    filter_max_reproj_error: float = 4.0  # incremental: px
    ba_global_function_tolerance: float = 0.0  # incremental: relative cost change (above)
    ba_global_max_refinements: int = 1  # incremental: BA + filter passes per global BA (above)
    # incremental: the mapper's global BAs leave out points redundant for the image coverage
    # (COLMAP's ba_global_ignore_redundant_points3D); off (less accurate on fox, BENCHMARKS.md)
    ba_global_ignore_redundant_points: bool = False
    final_ba: bool = True  # incremental: a last global BA to convergence (above)
    # loss of that final BA: "cauchy" (robust, scale in px), "soft_l1", "huber" or "trivial"
    final_ba_loss: str = "cauchy"
    final_ba_loss_scale: float = 1.5
    # the final stage's BAs stop when the cost changes by less than this fraction in an
    # iteration (Ceres' own default; 0 = every BA to its iteration limit)
    final_ba_function_tolerance: float = 1e-6
    # incremental: re-build the tracks of the finished model from all verified matches
    # with its final poses (COLMAP's point triangulator) before the final BA (above)
    final_retriangulate: bool = True
    final_filter_rel: float = 2.0  # x the median reprojection error; 0 = off (above)
    final_filter_rounds: int = 1
    final_filter_min_obs: int = 30
    ba_refine_focal_length: bool = True
    ba_refine_principal_point: bool = False
    ba_refine_extra_params: bool = True
    num_threads: int = -1  # -1 = all cores
    random_seed: int = 0  # >= 0 makes runs repeatable (-1 = random)
    extract_colors: bool = True
    # global: when < half the cameras have a focal prior, first run COLMAP's view-graph
    # calibration (focal lengths from the fundamental matrices) on a copy of the database
    # that only GLOMAP reads (above)
    calibrate_view_graph: bool = True
    # global: re-triangulate each GLOMAP model from the database's verified matches and
    # adjust it (:func:`retriangulate`), in every round of the silhouette check (above)
    global_retriangulate: bool = True

    def __post_init__(self) -> None:
        if self.final_ba_loss not in _LOSSES:
            raise ValueError(f"final_ba_loss must be one of {sorted(_LOSSES)}, "
                             f"got {self.final_ba_loss!r}")
        if not self.final_ba_loss_scale > 0:
            raise ValueError(f"final_ba_loss_scale must be > 0 px, got {self.final_ba_loss_scale}")
        if not self.final_ba_function_tolerance >= 0:
            raise ValueError("final_ba_function_tolerance must be >= 0 (0 = to the iteration "
                             f"limit), got {self.final_ba_function_tolerance}")
        if not self.final_filter_rel >= 0:
            raise ValueError(f"final_filter_rel must be >= 0 (0 = off), got "
                             f"{self.final_filter_rel}")
        if self.final_filter_rounds < 0 or self.final_filter_min_obs < 0:
            raise ValueError("final_filter_rounds and final_filter_min_obs must be >= 0, got "
                             f"{self.final_filter_rounds}, {self.final_filter_min_obs}")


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
    o.ba_global_function_tolerance = conf.ba_global_function_tolerance
    o.ba_global_max_refinements = conf.ba_global_max_refinements
    o.mapper.ba_global_ignore_redundant_points3D = conf.ba_global_ignore_redundant_points
    o.mapper.num_threads = conf.num_threads
    o.mapper.random_seed = conf.random_seed
    o.triangulation.random_seed = conf.random_seed
    return o


def write_models(recs: list[pycolmap.Reconstruction], output_dir: str | Path) -> None:
    """(Re)write ``output_dir/sparse/<k>`` with ``recs``, largest first (the mapper's
    output layout); an existing ``sparse`` folder is replaced."""
    sparse = Path(output_dir) / "sparse"
    if sparse.exists():
        shutil.rmtree(sparse)
    for k, rec in enumerate(recs):
        d = sparse / str(k)
        d.mkdir(parents=True)
        rec.write(d)


def final_bundle_adjustment(
    rec: pycolmap.Reconstruction, conf: MappingConfig, image_dir: Path | str = "."
) -> None:
    """Global BA of ``rec`` in place with the incremental mapper's global-BA options from
    ``conf`` (intrinsics refinement, loss) but run to convergence (function tolerance 0)."""
    ba = _final_ba_options(conf, image_dir)
    pycolmap.bundle_adjustment(rec, ba)
    filter_and_adjust(rec, conf, image_dir, ba)
    rec.update_point_3d_errors()


def _final_ba_options(conf: MappingConfig, image_dir: Path | str) -> Any:
    """The final BA's options: the mapper's global BA with ``conf``'s loss, to convergence."""
    o = incremental_options(dataclasses.replace(conf, ba_global_function_tolerance=0.0),
                            Path(image_dir))
    ba = o.get_global_bundle_adjustment()
    ba.ceres.loss_function_type = _LOSSES[conf.final_ba_loss]
    ba.ceres.loss_function_scale = float(conf.final_ba_loss_scale)
    ba.ceres.solver_options.function_tolerance = float(conf.final_ba_function_tolerance)
    return ba


def retriangulate(
    rec: pycolmap.Reconstruction, database_path: Path | str, conf: MappingConfig,
    image_dir: Path | str = ".",
) -> pycolmap.Reconstruction:
    """COLMAP's point triangulator on a finished model, then :func:`final_bundle_adjustment`.

    Tracks are re-built from all verified matches of ``database_path`` with the model's
    poses (its points are kept and extended; intrinsics as ``conf``). Run after the
    observation filter: the triangulator then re-adds what fits the final poses and merges
    tracks, which is where the gain measured in :class:`MappingConfig` comes from (on an
    unfiltered mapper model it adds nothing). Returns the new model.
    """
    o = incremental_options(dataclasses.replace(conf, ba_global_function_tolerance=0.0),
                            Path(image_dir))
    n_before = rec.num_points3D()
    with tempfile.TemporaryDirectory() as tmp:
        new = pycolmap.triangulate_points(rec, Path(database_path), Path(image_dir), tmp,
                                          clear_points=False, options=o,
                                          refine_intrinsics=False)
    logger.info("re-triangulated the model: %d -> %d points", n_before, new.num_points3D())
    final_bundle_adjustment(new, conf, image_dir)
    return new


def filter_and_adjust(
    rec: pycolmap.Reconstruction, conf: MappingConfig, image_dir: Path | str = ".",
    ba: pycolmap.BundleAdjustmentOptions | None = None,
) -> int:
    """The ``final_filter_*`` step of :class:`MappingConfig` on a bundle-adjusted model, in
    place: remove the observations over ``final_filter_rel`` times the median reprojection
    error (:func:`filter_observations`) and adjust again (the final BA's options unless
    ``ba``), ``final_filter_rounds`` times. Returns the observations removed."""
    if not (conf.final_filter_rel > 0 and conf.final_filter_rounds > 0):
        return 0
    errors = reprojection_errors(rec)
    if not errors:
        return 0
    if ba is None:
        ba = _final_ba_options(conf, image_dir)
    threshold = conf.final_filter_rel * float(np.median(np.concatenate(
        [e for e, _ in errors.values()])))
    total = 0
    for _ in range(conf.final_filter_rounds):
        removed = filter_observations(rec, threshold, conf.final_filter_min_obs, errors)
        errors = None  # the BA below moves everything
        if not removed:
            break
        total += removed
        pycolmap.bundle_adjustment(rec, ba)
        logger.info("final BA: removed %d observations over %.2f px, adjusted again",
                    removed, threshold)
    rec.update_point_3d_errors()
    return total


def reprojection_errors(
    rec: pycolmap.Reconstruction,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per registered image id: (reprojection errors (K,) in pixels, indices (K,) of the
    points2D with a 3D point); points behind the camera get inf."""
    out = {}
    for image_id, im in rec.images.items():
        if not im.has_pose:
            continue
        idx = np.array([i for i, p in enumerate(im.points2D) if p.has_point3D()],
                       dtype=np.int64)
        if len(idx) == 0:
            continue
        X = np.array([rec.points3D[im.points2D[int(i)].point3D_id].xyz for i in idx])
        xy = np.array([im.points2D[int(i)].xy for i in idx])
        Xc = np.asarray(im.cam_from_world() * X, dtype=np.float64).reshape(-1, 3)
        front = Xc[:, 2] > 1e-12
        err = np.full(len(idx), np.inf)
        if front.any():
            proj = np.asarray(rec.cameras[im.camera_id].img_from_cam(Xc[front]),
                              dtype=np.float64).reshape(-1, 2)
            err[front] = np.linalg.norm(proj - xy[front], axis=1)
        out[int(image_id)] = (err, idx)
    return out


def filter_observations(
    rec: pycolmap.Reconstruction, max_error_px: float, min_obs_per_image: int = 30,
    errors: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> int:
    """Remove the observations whose reprojection error exceeds ``max_error_px``, in place.

    An image whose observations would drop below ``min_obs_per_image`` loses only its worst
    ones down to that count (a weak camera keeps enough to stay constrained). pycolmap
    deletes a 3D point when its track falls below two observations. ``errors``: the
    model's :func:`reprojection_errors` when already computed. Returns the number of
    observations removed.
    """
    removed = 0
    errors = reprojection_errors(rec) if errors is None else errors
    for image_id, (err, idx) in errors.items():
        bad = np.flatnonzero(err > max_error_px)
        allowed = max(len(err) - int(min_obs_per_image), 0)
        if len(bad) > allowed:
            bad = bad[np.argsort(-err[bad])[:allowed]]
        im = rec.images[image_id]
        for k in bad:
            i = int(idx[k])
            if im.points2D[i].has_point3D():  # a deleted short track clears its partner
                rec.delete_observation(image_id, i)
                removed += 1
    return removed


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


def _cameras(database_path: Path) -> list[pycolmap.Camera]:
    with pycolmap.Database.open(database_path) as db:
        return db.read_all_cameras()


def _lack_focal_priors(cams: list[pycolmap.Camera]) -> bool:
    return bool(cams) and sum(c.has_prior_focal_length for c in cams) < 0.5 * len(cams)


def needs_view_graph_calibration(database_path: Path) -> bool:
    """True when < 50 % of the database's cameras have a focal prior."""
    return _lack_focal_priors(_cameras(database_path))


def maybe_calibrate_view_graph(database_path: Path, random_seed: int = 0) -> bool:
    """Run ``pycolmap.calibrate_view_graph`` when < 50 % of the cameras have a focal prior.

    GLOMAP needs reasonable focal lengths; this estimates them from the verified
    fundamental matrices and upgrades the two-view geometries to CALIBRATED in place.
    Returns True when it ran and succeeded.
    """
    cams = _cameras(database_path)
    if not _lack_focal_priors(cams):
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


def map_subset(
    database_path: str | Path,
    image_dir: str | Path,
    names: list[str],
    options: MappingConfig = MappingConfig(),
) -> list[pycolmap.Reconstruction]:
    """Incremental mapping of the images ``names`` of a database alone (pycolmap's
    ``image_names``: only their pairs are used), in a temporary folder, without colours.
    Each model gets one global BA to convergence (the final BA's options, no filter): the
    mapper's global BAs run ``ba_global_max_refinements`` passes only, and the 3D-3D
    placement of such a model (:func:`sadnet_sfm.sfm.check.place_cluster`) needs its
    points where they belong (lego, one state, 10 RANSAC seeds: 9 of 10 placed without
    it, 10 of 10 with it). Returns the models, largest first; none when the images do not
    connect."""
    o = incremental_options(dataclasses.replace(options, extract_colors=False),
                            Path(image_dir))
    o.image_names = list(names)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            models = pycolmap.incremental_mapping(Path(database_path), Path(image_dir), tmp, o)
        except RuntimeError as exc:
            logger.info("mapping %d images alone failed: %s", len(names), exc)
            return []
    recs = [r for r in models.values() if r.num_reg_images() > 0]
    if options.final_ba:
        no_filter = dataclasses.replace(options, final_filter_rel=0.0)
        for rec in recs:
            if rec.num_reg_images() >= 2:
                final_bundle_adjustment(rec, no_filter, image_dir)
    return sorted(recs, key=_model_key, reverse=True)


def _run_mapper(database_path: Path, image_dir: Path, tmp: Path, mapper: str,
                options: MappingConfig, input_model: pycolmap.Reconstruction | None
                ) -> dict[int, pycolmap.Reconstruction]:
    """pycolmap's incremental mapper (from ``input_model`` when given) or GLOMAP (on a
    view-graph-calibrated copy of the database when it needs one), writing into ``tmp``."""
    if mapper == "incremental":
        input_path = ""
        if input_model is not None:
            input_path = str(tmp / "input")
            Path(input_path).mkdir()
            input_model.write(input_path)
            logger.info("mapping: starting from a model with %d registered images",
                        input_model.num_reg_images())
        models = pycolmap.incremental_mapping(
            database_path, image_dir, tmp, incremental_options(options, image_dir),
            input_path=input_path,
        )
    else:
        mapper_db = database_path
        if options.calibrate_view_graph and needs_view_graph_calibration(database_path):
            # on a copy: the calibration rewrites the geometries, and the database's own
            # (as verified) are what the re-triangulation and the silhouette check use
            mapper_db = tmp / "calibrated.db"
            shutil.copy(database_path, mapper_db)
            maybe_calibrate_view_graph(mapper_db, options.random_seed)
        models = pycolmap.global_mapping(
            mapper_db, image_dir, tmp, global_options(options, image_dir)
        )
    return models


def _polish(recs: list[pycolmap.Reconstruction], database_path: Path, image_dir: Path,
            mapper: str, options: MappingConfig) -> list[pycolmap.Reconstruction]:
    """The models after GLOMAP's re-triangulation, or the incremental mapper's final BA and
    re-triangulation, as ``options`` asks."""
    if mapper == "global" and options.global_retriangulate:
        for k, rec in enumerate(recs):
            recs[k] = retriangulate(rec, database_path, options, image_dir)
    if mapper == "incremental" and options.final_ba:
        for k, rec in enumerate(recs):
            final_bundle_adjustment(rec, options, image_dir)
            if options.final_retriangulate:
                recs[k] = retriangulate(rec, database_path, options, image_dir)
    return recs


def run_mapping_models(
    database_path: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    mapper: Literal["incremental", "global"] = "incremental",
    options: MappingConfig = MappingConfig(),
    input_model: pycolmap.Reconstruction | None = None,
) -> list[pycolmap.Reconstruction]:
    """Run the mapper on a database with verified two-view geometries.

    Args:
        database_path: COLMAP database (cameras, rigs, frames, images, keypoints,
            two_view_geometries).
        image_dir: the image folder (for point colours).
        output_dir: models go to ``output_dir/sparse/<k>``, largest first.
        mapper: "incremental" (COLMAP) or "global" (GLOMAP).
        input_model: incremental only: a model built from this database whose registered
            images are kept as the start (pycolmap's ``input_path``); the mapper registers
            the other images into it (and may start further models from the rest) instead
            of starting from an initial pair.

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
    if input_model is not None and mapper != "incremental":
        raise ValueError(f"input_model needs mapper='incremental', got {mapper!r}")
    tmp = output_dir / ".mapping_tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    logger.info("mapping (%s): %s", mapper, options)
    models = _run_mapper(database_path, image_dir, tmp, mapper, options, input_model)
    shutil.rmtree(tmp, ignore_errors=True)
    recs = sorted(models.values(), key=_model_key, reverse=True)
    recs = [r for r in recs if r.num_reg_images() > 0]
    recs = _polish(recs, database_path, image_dir, mapper, options)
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
    write_models(recs, output_dir)
    best = recs[0]
    logger.info(
        "mapping: %d model(s); largest has %d registered images, %d points",
        len(recs),
        best.num_reg_images(),
        best.num_points3D(),
    )
    return recs
