"""Consistency and pair-support scoring of a model's cameras.

Silhouettes (:func:`check_model`): the relative pose of *every* pair of registered cameras,
matched or not, is tested for epipolar tangency (:mod:`.geometry`); a camera placed on the
mirrored side of a symmetric object fails against nearly all cameras of the other side,
which splits the model into a consistent group and misplaced cameras. Correspondences
(:func:`pair_support`): each camera's verified pairs are judged by its pose, for the
misplacements the silhouettes cannot see.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from sadnet_sfm.sfm.check.config import ModelCheckConfig
from sadnet_sfm.sfm.check.geometry import (
    Outline,
    Pair,
    Pose,
    essential_from_poses,
    essential_matrix,
    homogeneous,
    image_pose,
    line_distance,
    mask_outline,
    normalised_outline,
    reprojection_errors,
    tangency_errors,
)
from sadnet_sfm.sfm.database import read_database


@dataclass(frozen=True)
class ModelCheck:
    """What :func:`check_model` found: image names in the consistent group / misplaced."""

    group: list[str]
    misplaced: list[str]


def model_consistency(
    rec: pycolmap.Reconstruction,
    masks: dict[str, np.ndarray],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> tuple[list[str], np.ndarray]:
    """Epipolar-tangency consistency of every pair of registered images of a model.

    Returns:
        (names of the registered images (M,), bool (M, M) consistency matrix, True on the
        diagonal). A pair whose epipoles lie inside both hulls counts as consistent.
    """
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    names = [im.name for im in images]
    outlines = []
    for im in images:
        o = mask_outline(masks[im.name], conf.border_px, conf.border_rel)
        outlines.append(None if o is None else normalised_outline(o, rec.cameras[im.camera_id]))
    focal = [float(rec.cameras[im.camera_id].mean_focal_length()) for im in images]
    d = np.array([np.hypot(rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height)
                  for im in images], dtype=np.float64)
    diag = 0.5 * (d[:, None] + d[None, :])
    m = len(images)
    ok = np.eye(m, dtype=bool)
    for i in range(m):
        for j in range(i + 1, m):
            if outlines[i] is None or outlines[j] is None:
                ok[i, j] = ok[j, i] = True
                continue
            E = essential_matrix(images[i], images[j])
            res = tangency_errors(E, outlines[i], outlines[j],
                                  max(conf.max_error_px, conf.max_error_rel * diag[i, j]),
                                  0.5 * (focal[i] + focal[j]))
            ok[i, j] = ok[j, i] = res.consistent
    return names, ok


def consistent_group(consistency: np.ndarray, min_agreement: float = 0.5) -> np.ndarray:
    """The largest group of cameras that agree with each other; bool (M,).

    From every seed camera: start with it and its consistent partners, then iterate (a
    camera is in the group when it is consistent with at least ``min_agreement`` of the
    group's other members) until stable; the largest group over all seeds is returned.
    Seeding from each camera matters: a view whose silhouette is itself symmetric (e.g.
    seen from straight above) is consistent with both interpretations. The seed is kept
    while the group grows, then must meet ``min_agreement`` like every other member (else
    a camera consistent with under half of the others would seed a group of everyone).
    """
    ok = np.asarray(consistency, dtype=bool)
    m = len(ok)
    best = np.zeros(m, dtype=bool)
    for seed in range(m):
        group = ok[seed].copy()
        group[seed] = True
        for forced in (True, False):  # grow around the seed, then the seed must agree too
            for _ in range(50):
                new = _agreement(ok, group) >= min_agreement
                if forced:
                    new[seed] = True
                if np.array_equal(new, group):
                    break
                group = new
        if group.sum() > best.sum():
            best = group
    return best


def _agreement(consistency: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Share of the group's other members each camera is consistent with; float (M,)."""
    m = len(group)
    ok = (np.asarray(consistency, dtype=bool) & ~np.eye(m, dtype=bool)).astype(np.float64)
    g = np.asarray(group, dtype=np.float64)
    n_other = np.maximum(g.sum() - g, 1.0)
    return (ok @ g) / n_other


def check_model(
    rec: pycolmap.Reconstruction,
    masks: dict[str, np.ndarray],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> ModelCheck:
    """Split a model's registered images into the silhouette-consistent group
    (:func:`consistent_group`) and the misplaced rest."""
    names, ok = model_consistency(rec, masks, conf)
    group = consistent_group(ok, conf.min_agreement)
    return ModelCheck([n for n, g in zip(names, group, strict=True) if g],
                      [n for n, g in zip(names, group, strict=True) if not g])


def epipolar_share(rec: pycolmap.Reconstruction, ia: pycolmap.Image, ib: pycolmap.Image,
                   keypoints: dict[str, np.ndarray], tvg: pycolmap.TwoViewGeometry,
                   max_px: float) -> float:
    """Share of a verified pair's inlier matches within ``max_px`` of the epipolar lines of
    the two registered images' poses in ``rec`` (symmetric distance, pixels); 0 without
    inliers."""
    inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
    if len(inl) == 0:
        return 0.0
    ca, cb = rec.cameras[ia.camera_id], rec.cameras[ib.camera_id]
    xa = np.asarray(ca.cam_from_img(keypoints[ia.name][inl[:, 0]].astype(np.float64)))
    xb = np.asarray(cb.cam_from_img(keypoints[ib.name][inl[:, 1]].astype(np.float64)))
    E = essential_matrix(ia, ib)
    d1 = line_distance(homogeneous(xa) @ E.T, xb) * float(cb.mean_focal_length())
    d0 = line_distance(homogeneous(xb) @ E, xa) * float(ca.mean_focal_length())
    return float(np.mean(np.maximum(d0, d1) <= max_px))


def supporting_pairs(
    rec: pycolmap.Reconstruction,
    database_path: str | Path,
    group: set[str],
    misplaced: set[str],
    conf: ModelCheckConfig = ModelCheckConfig(),
    masks: dict[str, np.ndarray] | None = None,
) -> list[Pair]:
    """Verified pairs between ``group`` and ``misplaced`` images that the model explains.

    A pair supports the (wrong) relative placement when at least ``conf.support_fraction``
    of its inlier matches lie within ``conf.support_px`` of the model's epipolar lines
    (symmetric distance, pixels). With ``masks`` and ``conf.protect_consistent``, pairs
    whose own F passes the pair-level tangency test are left out. Returns the pairs, keyed
    as in the database.
    """
    contents = read_database(database_path)  # COLMAP coordinates, like the model
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    out: list[Pair] = []
    for (a, b), tvg in contents.two_view_geometries.items():
        if not ((a in group and b in misplaced) or (a in misplaced and b in group)):
            continue
        if epipolar_share(rec, by_name[a], by_name[b], contents.keypoints, tvg,
                          conf.support_px) < conf.support_fraction:
            continue
        if masks is not None and conf.protect_consistent:
            o0 = mask_outline(masks[a], conf.border_px, conf.border_rel)
            o1 = mask_outline(masks[b], conf.border_px, conf.border_rel)
            if o0 is not None and o1 is not None and tangency_errors(
                np.asarray(tvg.F, dtype=np.float64), o0, o1, conf.pair_max_error_px
            ).consistent:
                continue
        out.append((a, b))
    return out


def pose_agreement(
    pose: Pose,
    camera: pycolmap.Camera,
    outline: Outline,
    images: list[pycolmap.Image],
    rec: pycolmap.Reconstruction,
    outlines: dict[str, Outline | None],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> float:
    """Share of the registered ``images`` whose silhouettes are consistent (epipolar
    tangency, thresholds as :func:`model_consistency`) with a camera at ``pose``
    (cam_from_world (R, t)) seeing the silhouette ``outline`` (pixels); 1 without any."""
    o_u = normalised_outline(outline, camera)
    f_u = float(camera.mean_focal_length())
    d_u = float(np.hypot(camera.width, camera.height))
    ok = []
    for im in images:
        o = outlines.get(im.name)
        if o is None:
            continue
        cam = rec.cameras[im.camera_id]
        E = essential_from_poses(image_pose(im), pose)
        thr = max(conf.max_error_px,
                  conf.max_error_rel * 0.5 * (d_u + float(np.hypot(cam.width, cam.height))))
        res = tangency_errors(E, normalised_outline(o, cam), o_u, thr,
                              0.5 * (f_u + float(cam.mean_focal_length())))
        ok.append(res.consistent)
    return float(np.mean(ok)) if ok else 1.0


def track_ids(image: pycolmap.Image) -> np.ndarray:
    """3D point id (int64 (N,)) of each keypoint of a registered image, -1 where none."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D],
                    dtype=np.int64)


def correspondences(
    name: str,
    rec: pycolmap.Reconstruction,
    by_name: dict[str, pycolmap.Image],
    keypoints: dict[str, np.ndarray],
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    cache: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Pair]]:
    """2D-3D correspondences of image ``name``: the inlier matches of its ``candidates``
    pairs with the images ``by_name`` (registered), whose keypoints have 3D points.

    Returns (x (N, 2) keypoints of ``name``, X (N, 3) points, label (N,) index into pairs,
    pairs); ``cache`` keeps :func:`track_ids` per image name.
    """
    cache = cache if cache is not None else {}
    xs, Xs, labels, pairs = [], [], [], []
    for pair, tvg in candidates.items():
        if name not in pair:
            continue
        other = pair[1] if pair[0] == name else pair[0]
        if other not in by_name:
            continue
        inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if pair[0] != name:
            inl = inl[:, ::-1]
        if other not in cache:
            cache[other] = track_ids(by_name[other])
        ids = cache[other][inl[:, 1]]
        keep = ids >= 0
        if not keep.any():
            continue
        xs.append(keypoints[name][inl[keep, 0]].astype(np.float64))
        Xs.append(np.array([rec.points3D[int(i)].xyz for i in ids[keep]], dtype=np.float64))
        labels.append(np.full(int(keep.sum()), len(pairs)))
        pairs.append(pair)
    if not xs:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64), []
    return np.concatenate(xs), np.concatenate(Xs), np.concatenate(labels), pairs


def pair_support(
    rec: pycolmap.Reconstruction,
    keypoints: dict[str, np.ndarray],
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> dict[str, tuple[int, int]]:
    """How far each registered camera's verified pairs fit its pose.

    For every registered image: its 2D-3D correspondences through ``candidates`` to the
    points of the other registered images (:func:`correspondences`), and per pair with at
    least ``conf.pair_min_correspondences`` of them whether it *agrees* (a share of at
    least ``conf.pair_agree_fraction`` within ``conf.resection_max_error_px`` of the
    pose's projection).

    Returns:
        {name: (pairs judged, pairs agreeing)}.
    """
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    cache: dict[str, np.ndarray] = {}
    out: dict[str, tuple[int, int]] = {}
    for name, im in sorted(by_name.items()):
        x, X, label, pairs = correspondences(name, rec, by_name, keypoints, candidates, cache)
        fits = reprojection_errors(image_pose(im), rec.cameras[im.camera_id], x, X) <= (
            conf.resection_max_error_px)
        judged = agree = 0
        for k in range(len(pairs)):
            sel = label == k
            if sel.sum() < conf.pair_min_correspondences:
                continue
            judged += 1
            agree += int(fits[sel].mean() >= conf.pair_agree_fraction)
        out[name] = (judged, agree)
    return out


def weakly_supported(support: dict[str, tuple[int, int]],
                     conf: ModelCheckConfig = ModelCheckConfig()) -> list[str]:
    """The cameras of :func:`pair_support` with at least ``conf.support_min_pairs`` pairs
    judged, fewer than ``conf.min_pair_support`` of which agree."""
    return sorted(n for n, (judged, agree) in support.items()
                  if judged >= conf.support_min_pairs and agree < conf.min_pair_support * judged)
