"""COLMAP database I/O: the ONLY module that knows COLMAP's conventions.

COLMAP puts the pixel origin at the corner of the top-left pixel, so the centre of that
pixel is (0.5, 0.5); our keypoints have pixel centres at integer coordinates
(``sadnet_sfm/types.py``). :func:`write_database` adds the +0.5 exactly once, and
:func:`read_database` (with ``ours=True``) removes it.

pycolmap 4.x stores images inside rigs and frames: every camera gets a rig with that
camera as its reference sensor, and every image a frame of its camera's rig holding only
that image (what COLMAP's own image reader does for monocular images). The incremental
and global mappers read images through those frames.

Two ways to fill the ``two_view_geometries`` table that the mappers read:

- :func:`verify_matches`: COLMAP's own geometric verification (``pycolmap.verify_matches``
  with a pairs file);
- :func:`estimate_two_view_geometries` + :func:`write_two_view_geometries`: our own, with
  OpenCV's MAGSAC++ (essential matrix when the focal length is known, else fundamental).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from sadnet_sfm.utils import parallel_map

logger = logging.getLogger("sadnet_sfm")

#: COLMAP's pixel origin (top-left corner) vs ours (top-left pixel centre).
COLMAP_PIXEL_OFFSET = 0.5

Pair = tuple[str, str]


def _camera_sensor(camera_id: int) -> pycolmap.sensor_t:
    return pycolmap.sensor_t(pycolmap.SensorType.CAMERA, int(camera_id))


def _check_keypoints(name: str, kps: np.ndarray) -> np.ndarray:
    kps = np.asarray(kps)
    if kps.ndim != 2 or kps.shape[1] != 2:
        raise ValueError(f"keypoints of {name!r} must be (N, 2) (x, y); got shape {kps.shape}")
    return kps.astype(np.float32)


def _check_matches(pair: Pair, m: np.ndarray, n0: int, n1: int) -> np.ndarray:
    m = np.asarray(m)
    if m.size == 0:
        return np.zeros((0, 2), dtype=np.uint32)
    if m.ndim != 2 or m.shape[1] != 2:
        raise ValueError(f"matches of pair {pair} must be (K, 2); got shape {m.shape}")
    if m.min() < 0 or m[:, 0].max() >= n0 or m[:, 1].max() >= n1:
        raise ValueError(
            f"matches of pair {pair} index keypoints out of range "
            f"(image 0 has {n0}, image 1 has {n1} keypoints)"
        )
    return m.astype(np.uint32)


def write_database(
    database_path: str | Path,
    images: list[tuple[str, pycolmap.Camera]],
    keypoints: dict[str, np.ndarray],
    matches: dict[Pair, np.ndarray],
    shared_camera: bool = False,
    two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry] | None = None,
    overwrite: bool = False,
) -> dict[str, int]:
    """Write a fresh COLMAP database from custom keypoints and matches.

    Args:
        database_path: the ``.db`` file to create.
        images: (image name relative to the image folder, camera) in order; image ids
            are assigned 1..N in that order.
        keypoints: name -> float32 (N, 2) (x, y), pixel centres at integers (ours);
            written as ``keypoints + 0.5``.
        matches: (name0, name1) -> int (K, 2) indices into keypoints[name0] /
            keypoints[name1] (raw, unverified matches).
        shared_camera: True: all images share the first image's camera (one camera
            and one rig); False: one camera (and rig) per image.
        two_view_geometries: optional (name0, name1) -> verified geometry whose
            ``inlier_matches`` index keypoints[name0] / keypoints[name1].
        overwrite: replace an existing file (else FileExistsError).

    Returns:
        name -> COLMAP image id.
    """
    database_path = Path(database_path)
    if database_path.exists():
        if not overwrite:
            raise FileExistsError(
                f"database {database_path} already exists; delete it or pass overwrite=True"
            )
        database_path.unlink()
    database_path.parent.mkdir(parents=True, exist_ok=True)
    names = [n for n, _ in images]
    if len(set(names)) != len(names):
        raise ValueError("image names passed to write_database must be unique")
    missing = [n for n in names if n not in keypoints]
    if missing:
        raise ValueError(f"no keypoints for image(s) {missing[:5]}")

    name_to_id: dict[str, int] = {}
    with pycolmap.Database.open(database_path) as db:
        shared_ids: tuple[int, int] | None = None
        for name, camera in images:
            if shared_camera and shared_ids is not None:
                camera_id, rig_id = shared_ids
            else:
                cam = pycolmap.Camera(camera.todict())
                camera_id = int(db.write_camera(cam))
                rig = pycolmap.Rig()
                rig.add_ref_sensor(_camera_sensor(camera_id))
                rig_id = int(db.write_rig(rig))
                shared_ids = (camera_id, rig_id)
            image_id = int(db.write_image(pycolmap.Image(name=name, camera_id=camera_id)))
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(pycolmap.data_t(_camera_sensor(camera_id), image_id))
            db.write_frame(frame)
            kps = _check_keypoints(name, keypoints[name]) + np.float32(COLMAP_PIXEL_OFFSET)
            db.write_keypoints(image_id, kps)
            name_to_id[name] = image_id

        for (n0, n1), m in matches.items():
            if n0 not in name_to_id or n1 not in name_to_id:
                raise ValueError(f"matches given for pair ({n0!r}, {n1!r}) of unknown images")
            m = _check_matches((n0, n1), m, len(keypoints[n0]), len(keypoints[n1]))
            db.write_matches(name_to_id[n0], name_to_id[n1], m)

        if two_view_geometries:
            _write_tvgs(db, name_to_id, two_view_geometries)
    logger.info(
        "wrote %s: %d images, %d matched pairs", database_path, len(name_to_id), len(matches)
    )
    return name_to_id


def _write_tvgs(
    db: pycolmap.Database,
    name_to_id: dict[str, int],
    tvgs: dict[Pair, pycolmap.TwoViewGeometry],
) -> None:
    for (n0, n1), tvg in tvgs.items():
        id0, id1 = name_to_id[n0], name_to_id[n1]
        if db.exists_two_view_geometry(id0, id1):
            db.delete_two_view_geometry(id0, id1)
        db.write_two_view_geometry(id0, id1, tvg)


def write_two_view_geometries(
    database_path: str | Path, two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry]
) -> None:
    """Write (or replace) verified geometries, keyed by image names, into a database."""
    with pycolmap.Database.open(Path(database_path)) as db:
        name_to_id = {im.name: int(im.image_id) for im in db.read_all_images()}
        _write_tvgs(db, name_to_id, two_view_geometries)


def verify_matches(
    database_path: str | Path,
    pairs_txt: str | Path,
    options: pycolmap.TwoViewGeometryOptions | None = None,
) -> int:
    """COLMAP's geometric verification of the raw matches of the pairs in ``pairs_txt``.

    Args:
        database_path: a database written by :func:`write_database`.
        pairs_txt: text file, one ``name0 name1`` pair per line (image names as stored).
        options: ``pycolmap.TwoViewGeometryOptions`` (COLMAP's defaults when None:
            RANSAC max_error 4 px, min_num_inliers 15).

    Returns:
        the number of verified image pairs in the database.
    """
    database_path, pairs_txt = Path(database_path), Path(pairs_txt)
    for p in (database_path, pairs_txt):
        if not p.is_file():
            raise FileNotFoundError(f"{p} does not exist")
    opts = options if options is not None else pycolmap.TwoViewGeometryOptions()
    pycolmap.verify_matches(database_path, pairs_txt, opts)
    with pycolmap.Database.open(database_path) as db:
        n = int(db.num_verified_image_pairs())
    logger.info("COLMAP verification: %d verified pairs", n)
    return n


@dataclass(frozen=True)
class VerificationConfig:
    """Our own two-view verification (OpenCV MAGSAC++)."""

    max_error_px: float = 2.0  # inlier threshold (epipolar / Sampson), original-image pixels
    confidence: float = 0.9999
    max_iters: int = 10000
    min_num_inliers: int = 15
    # Cameras with a focal prior: the geometry is CALIBRATED (E = K1^T F K0 with F fitted
    # on undistorted pinhole pixels), else UNCALIBRATED (F on the raw pixels). OpenCV's
    # five-point USAC (findEssentialMat) was measured on fox with the true OPENCV intrinsics:
    # 50 of 205 pairs verified in 111 s, against 71 in 11.9 s for F on the same matches.
    use_essential: bool = True


def _unproject(camera: pycolmap.Camera, xy_colmap: np.ndarray) -> np.ndarray:
    """COLMAP pixel coords (N, 2) -> normalised camera coords (N, 2) (undistorted)."""
    return np.asarray(camera.cam_from_img(xy_colmap.astype(np.float64)), dtype=np.float64)


def _K(camera: pycolmap.Camera) -> np.ndarray:
    return np.asarray(camera.calibration_matrix(), dtype=np.float64)


def _pinhole_pixels(camera: pycolmap.Camera, xy_colmap: np.ndarray) -> np.ndarray:
    """COLMAP pixel coords (N, 2) -> undistorted pixel coords of the camera's pinhole K."""
    n = _unproject(camera, xy_colmap)
    K = _K(camera)
    return n @ K[:2, :2].T + K[:2, 2]


def _line_spread(pts: np.ndarray) -> float:
    """RMS distance (px) of points (N, 2) to their best-fit line (0 when collinear)."""
    centred = pts - pts.mean(axis=0)
    return float(np.sqrt(max(np.linalg.eigvalsh(centred.T @ centred / len(pts))[0], 0.0)))


def estimate_two_view_geometry(
    kps0: np.ndarray,
    kps1: np.ndarray,
    matches: np.ndarray,
    camera0: pycolmap.Camera,
    camera1: pycolmap.Camera,
    conf: VerificationConfig = VerificationConfig(),
    pair: Pair | None = None,
) -> pycolmap.TwoViewGeometry:
    """Verify one pair with OpenCV's MAGSAC++ and return a ``pycolmap.TwoViewGeometry``.

    Args:
        kps0, kps1: float32 (N0, 2), (N1, 2) keypoints (ours: pixel centres at integers).
        matches: int (K, 2) raw matches.
        camera0, camera1: the images' cameras (COLMAP conventions).

    Returns:
        CALIBRATED when both cameras have a focal prior and ``conf.use_essential``: F is
        fitted (MAGSAC++, ``max_error_px``) on undistorted pinhole pixels and
        E = K1^T F K0; else UNCALIBRATED (F on the raw COLMAP pixels). DEGENERATE with no
        inliers when fewer than ``conf.min_num_inliers`` survive, when the inliers of
        either image lie within ``conf.max_error_px`` of one line (F is then
        unconstrained), or when OpenCV finds no model or fails on the match set (logged
        with ``pair``, the images' names, if given). F maps (pinhole) pixels of image 0
        to image 1 (x1^T F x0 = 0), and ``inlier_matches`` index kps0 / kps1.
    """
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    degenerate = pycolmap.TwoViewGeometry(
        config=pycolmap.TwoViewGeometryConfiguration.DEGENERATE,
        inlier_matches=np.zeros((0, 2), dtype=np.uint32),
    )
    if len(matches) < max(conf.min_num_inliers, 8):
        return degenerate
    p0 = kps0[matches[:, 0]].astype(np.float64) + COLMAP_PIXEL_OFFSET
    p1 = kps1[matches[:, 1]].astype(np.float64) + COLMAP_PIXEL_OFFSET
    calibrated = (
        conf.use_essential and camera0.has_prior_focal_length and camera1.has_prior_focal_length
    )
    if calibrated:
        p0, p1 = _pinhole_pixels(camera0, p0), _pinhole_pixels(camera1, p1)
    try:
        F, mask = cv2.findFundamentalMat(
            p0,
            p1,
            method=cv2.USAC_MAGSAC,
            ransacReprojThreshold=conf.max_error_px,
            confidence=conf.confidence,
            maxIters=conf.max_iters,
        )
    except cv2.error as exc:
        # USAC asserts (e.g. ``!model.empty()``) on some near-degenerate match sets
        # instead of returning no model.
        logger.info("verification: pair %s not verified, OpenCV failed on its %d matches: %s",
                    pair, len(matches), str(exc).strip().splitlines()[-1])
        return degenerate
    if F is None or F.shape != (3, 3) or mask is None:
        return degenerate
    E = _K(camera1).T @ F @ _K(camera0) if calibrated else None
    keep = mask.ravel().astype(bool)
    inliers = matches[keep]
    if len(inliers) < conf.min_num_inliers:
        return degenerate
    spread = min(_line_spread(p0[keep]), _line_spread(p1[keep]))
    if spread <= conf.max_error_px:
        logger.debug("verification: pair %s not verified, its %d inliers lie %.2f px from "
                     "one line", pair, len(inliers), spread)
        return degenerate
    kwargs = {"F": F, "inlier_matches": inliers.astype(np.uint32)}
    if calibrated:
        kwargs["E"] = E
        kwargs["config"] = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    else:
        kwargs["config"] = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    return pycolmap.TwoViewGeometry(**kwargs)


def estimate_two_view_geometries(
    cameras: dict[str, pycolmap.Camera],
    keypoints: dict[str, np.ndarray],
    matches: dict[Pair, np.ndarray],
    conf: VerificationConfig = VerificationConfig(),
    progress: bool = False,
    num_workers: int | None = 1,
) -> dict[Pair, pycolmap.TwoViewGeometry]:
    """Our own verification of every pair (see :func:`estimate_two_view_geometry`), on
    ``num_workers`` threads (None = one per CPU core; OpenCV releases the GIL).

    Returns only the pairs that pass (not DEGENERATE), keyed like ``matches``.
    """
    items = list(matches.items())

    def verify(item: tuple[Pair, np.ndarray]) -> pycolmap.TwoViewGeometry:
        (n0, n1), m = item
        return estimate_two_view_geometry(
            keypoints[n0], keypoints[n1], m, cameras[n0], cameras[n1], conf, pair=(n0, n1)
        )

    tvgs = parallel_map(verify, items, num_workers, "verify" if progress else None)
    out: dict[Pair, pycolmap.TwoViewGeometry] = {}
    for (pair, _), tvg in zip(items, tvgs, strict=True):
        if tvg.config != pycolmap.TwoViewGeometryConfiguration.DEGENERATE:
            out[pair] = tvg
    logger.info("our verification: %d / %d pairs verified", len(out), len(matches))
    return out


@dataclass
class DatabaseContents:
    """What :func:`read_database` returns (keys are image names)."""

    image_ids: dict[str, int]
    cameras: dict[str, pycolmap.Camera]
    keypoints: dict[str, np.ndarray]  # float32 (N, 2)
    matches: dict[Pair, np.ndarray]  # int64 (K, 2), ordered as (name of smaller id, other)
    two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry]


def read_database(database_path: str | Path, ours: bool = False) -> DatabaseContents:
    """Read a COLMAP database back.

    Args:
        ours: False: keypoints as stored (COLMAP coordinates, pixel centre of the
            top-left pixel at 0.5); True: converted back to ours (-0.5).
    """
    database_path = Path(database_path)
    if not database_path.is_file():
        raise FileNotFoundError(f"database {database_path} does not exist")
    with pycolmap.Database.open(database_path) as db:
        images = db.read_all_images()
        id_to_name = {int(im.image_id): im.name for im in images}
        image_ids = {v: k for k, v in id_to_name.items()}
        cameras = {im.name: db.read_camera(im.camera_id) for im in images}
        keypoints = {}
        for im in images:
            if db.exists_keypoints(im.image_id):
                kps = np.asarray(db.read_keypoints(im.image_id), dtype=np.float32)[:, :2]
            else:
                kps = np.zeros((0, 2), dtype=np.float32)
            keypoints[im.name] = kps - COLMAP_PIXEL_OFFSET if ours else kps
        matches: dict[Pair, np.ndarray] = {}
        pair_ids, ms = db.read_all_matches()
        for pid, m in zip(pair_ids, ms, strict=True):
            i0, i1 = pycolmap.pair_id_to_image_pair(pid)
            matches[(id_to_name[int(i0)], id_to_name[int(i1)])] = np.asarray(m, dtype=np.int64)
        tvgs: dict[Pair, pycolmap.TwoViewGeometry] = {}
        pair_ids, gs = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, gs, strict=True):
            i0, i1 = pycolmap.pair_id_to_image_pair(pid)
            tvgs[(id_to_name[int(i0)], id_to_name[int(i1)])] = g
    return DatabaseContents(image_ids, cameras, keypoints, matches, tvgs)
