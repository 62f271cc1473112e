"""Placing cameras into a checked model: one image by absolute pose (:func:`resect_image`),
a sub-model by a 3D similarity (:func:`place_cluster`), each hypothesis accepted only when
the silhouettes agree (:func:`sadnet_sfm.sfm.check.scoring.pose_agreement`); and inserting
the placed cameras (:func:`insert_poses`). No database is written here.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import pycolmap

from sadnet_sfm.sfm.check.config import ModelCheckConfig
from sadnet_sfm.sfm.check.geometry import Outline, Pair, Pose, reprojection_errors
from sadnet_sfm.sfm.check.scoring import correspondences, pose_agreement, track_ids

logger = logging.getLogger("sadnet_sfm")


@dataclass(frozen=True)
class Resection:
    """What :func:`resect_image` found for an image left out of a model."""

    pose: Pose | None  # accepted cam_from_world (R, t)
    agreement: float  # pose_agreement of the accepted pose (nan without one)
    agree: list[Pair]  # pairs whose correspondences fit the accepted pose
    contradict: list[Pair]  # pairs whose correspondences do not
    num_correspondences: int
    num_hypotheses: int


def _sort_pairs(pose: Pose, camera: pycolmap.Camera, x: np.ndarray, X: np.ndarray,
                label: np.ndarray, pairs: list[Pair], conf: ModelCheckConfig
                ) -> tuple[list[Pair], list[Pair]]:
    """(pairs agreeing with ``pose``, pairs contradicting it) by their correspondences'
    reprojection errors (:func:`resect_image`)."""
    fits = reprojection_errors(pose, camera, x, X) <= conf.resection_max_error_px
    agree, contradict = [], []
    for k, pair in enumerate(pairs):
        sel = label == k
        if sel.sum() < conf.pair_min_correspondences:
            continue
        share = float(fits[sel].mean())
        if share >= conf.pair_agree_fraction:
            agree.append(pair)
        elif share < conf.support_fraction:
            contradict.append(pair)
    return agree, contradict


def resect_image(
    name: str,
    rec: pycolmap.Reconstruction,
    group: set[str],
    keypoints: dict[str, np.ndarray],
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    camera: pycolmap.Camera,
    outlines: dict[str, Outline | None],
    conf: ModelCheckConfig = ModelCheckConfig(),
    track_ids: dict[str, np.ndarray] | None = None,
) -> Resection:
    """Place an image left out of a checked model by its own 2D-3D correspondences and
    sort its verified pairs by the placement.

    The correspondences are the inlier matches of ``candidates`` (verified pairs, kept or
    deleted) between ``name`` and the registered images of ``group``, whose keypoints have
    3D points. Absolute pose by LO-RANSAC (``pycolmap.estimate_and_refine_absolute_pose``,
    fixed intrinsics); a hypothesis is accepted when its silhouette is consistent with at
    least ``conf.min_agreement`` of the group, else its inliers are set aside and the next
    is drawn from the rest (the ghost pairs of a symmetric object give a mirrored pose).
    Under the accepted pose each pair agrees (share of fitting correspondences >=
    ``conf.pair_agree_fraction``) or contradicts it (< ``conf.support_fraction``); pairs
    with fewer than ``conf.pair_min_correspondences`` correspondences are in neither list.

    Args:
        keypoints: COLMAP coordinates (:func:`sadnet_sfm.sfm.database.read_database`).
        camera: the camera of ``name`` (the model's when it refined a shared one).
        track_ids: cache of :func:`sadnet_sfm.sfm.check.scoring.track_ids` per image name.
    """
    by_name = {im.name: im for im in rec.images.values() if im.has_pose and im.name in group}
    x, X, label, pairs = correspondences(name, rec, by_name, keypoints, candidates, track_ids)
    n = len(x)
    none = Resection(None, float("nan"), [], [], n, 0)
    outline = outlines.get(name)
    if n < conf.resection_min_inliers or outline is None:
        return none
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = conf.resection_max_error_px
    group_images = sorted(by_name.values(), key=lambda im: im.name)
    active = np.ones(n, dtype=bool)
    for h in range(conf.resection_max_hypotheses):
        idx = np.flatnonzero(active)
        if len(idx) < conf.resection_min_inliers:
            return Resection(None, float("nan"), [], [], n, h)
        res = pycolmap.estimate_and_refine_absolute_pose(x[idx], X[idx], camera, est)
        if res is None or int(res["num_inliers"]) < conf.resection_min_inliers:
            return Resection(None, float("nan"), [], [], n, h)
        M = np.asarray(res["cam_from_world"].matrix(), dtype=np.float64)
        pose = (M[:, :3], M[:, 3])
        agreement = pose_agreement(pose, camera, outline, group_images, rec, outlines, conf)
        if agreement >= conf.min_agreement:
            agree, contradict = _sort_pairs(pose, camera, x, X, label, pairs, conf)
            return Resection(pose, agreement, agree, contradict, n, h + 1)
        active[idx[np.asarray(res["inlier_mask"], dtype=bool)]] = False
    return Resection(None, float("nan"), [], [], n, conf.resection_max_hypotheses)


@dataclass(frozen=True)
class ClusterPlacement:
    """What :func:`place_cluster` found for a sub-model of images outside a model."""

    poses: dict[str, Pose]  # accepted cam_from_world; {}: none
    agreement: float  # mean pose_agreement of the accepted poses (nan without)
    num_correspondences: int  # 3D-3D correspondences between the sub-model and the group
    num_inliers: int  # of the accepted similarity
    num_hypotheses: int


def _cluster_correspondences(
    sub: pycolmap.Reconstruction, sub_images: dict[str, pycolmap.Image],
    rec: pycolmap.Reconstruction, group_images: dict[str, pycolmap.Image],
    two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry],
) -> tuple[np.ndarray, np.ndarray]:
    """3D-3D correspondences (sub-model points (N, 3), model points (N, 3)): the two points
    of every inlier match between a sub-model image and a group image whose keypoints both
    have one."""
    Xs, Xg = [], []
    for (a, b), tvg in two_view_geometries.items():
        inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if a in sub_images and b in group_images:
            ims, img = sub_images[a], group_images[b]
        elif b in sub_images and a in group_images:
            ims, img, inl = sub_images[b], group_images[a], inl[:, ::-1]
        else:
            continue
        ids_s, ids_g = track_ids(ims)[inl[:, 0]], track_ids(img)[inl[:, 1]]
        keep = (ids_s >= 0) & (ids_g >= 0)
        Xs += [sub.points3D[int(i)].xyz for i in ids_s[keep]]
        Xg += [rec.points3D[int(i)].xyz for i in ids_g[keep]]
    return np.asarray(Xs, dtype=np.float64), np.asarray(Xg, dtype=np.float64)


def _moved_poses(sub_images: dict[str, pycolmap.Image], tgt_from_src: pycolmap.Sim3d
                 ) -> dict[str, Pose]:
    """cam_from_world of the sub-model's images after the similarity ``tgt_from_src``."""
    M = np.asarray(tgt_from_src.matrix(), dtype=np.float64)  # [s R | t]
    s = float(np.cbrt(np.linalg.det(M[:, :3])))
    R, t = M[:, :3] / s, M[:, 3]
    poses = {}
    for name, im in sub_images.items():
        P = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        poses[name] = (P[:, :3] @ R.T, s * P[:, 3] - P[:, :3] @ R.T @ t)
    return poses


def place_cluster(
    sub: pycolmap.Reconstruction,
    rec: pycolmap.Reconstruction,
    group: set[str],
    two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry],
    outlines: dict[str, Outline | None],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> ClusterPlacement:
    """Place a sub-model (images mapped alone, :func:`sadnet_sfm.sfm.mapping.map_subset`)
    into a checked model as a whole, by a 3D similarity chosen with the silhouettes.

    Similarity by LO-RANSAC (``pycolmap.estimate_sim3d_robust``) on the 3D-3D
    correspondences of the inlier matches between ``sub`` and ``group``; a hypothesis is
    accepted when the moved cameras agree with the group's silhouettes (mean
    :func:`pose_agreement` >= ``conf.min_agreement``), else its inliers are set aside and
    the next is drawn from the rest (ghost pairs place a cluster on the mirrored side, with
    more correspondences than the right pairs). Of an accepted placement only the cameras
    that agree themselves, and did not under a rejected similarity, are returned.
    """
    sub_images = {im.name: im for im in sub.images.values() if im.has_pose}
    group_images = {im.name: im for im in rec.images.values()
                    if im.has_pose and im.name in group}
    Xs_a, Xg_a = _cluster_correspondences(sub, sub_images, rec, group_images,
                                          two_view_geometries)
    n = len(Xs_a)
    none = ClusterPlacement({}, float("nan"), n, 0, 0)
    if n < conf.cluster_min_inliers or len(group_images) < 2:
        return none
    centres = np.array([im.projection_center() for im in group_images.values()])
    scale = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = conf.cluster_max_error_rel * scale
    ransac.random_seed = 0  # repeatable
    others = sorted(group_images.values(), key=lambda im: im.name)
    active = np.ones(n, dtype=bool)
    ambiguous: set[str] = set()  # cameras that agree under a rejected similarity too
    for h in range(conf.cluster_max_hypotheses):
        idx = np.flatnonzero(active)
        if len(idx) < conf.cluster_min_inliers:
            return dataclasses.replace(none, num_hypotheses=h)
        est = pycolmap.estimate_sim3d_robust(Xs_a[idx], Xg_a[idx], ransac)
        if est is None or int(est["num_inliers"]) < conf.cluster_min_inliers:
            return dataclasses.replace(none, num_hypotheses=h)
        poses = _moved_poses(sub_images, est["tgt_from_src"])
        agree = {name: pose_agreement(poses[name], sub.cameras[im.camera_id],
                                      outlines[name], others, rec, outlines, conf)
                 for name, im in sub_images.items() if outlines.get(name) is not None}
        agreement = float(np.mean(list(agree.values()) or [0.0]))
        inliers = idx[np.asarray(est["inlier_mask"], dtype=bool)]
        logger.debug("cluster of %d: similarity %d with %d of %d inliers, agreement %.2f "
                     "(%s)", len(sub_images), h, len(inliers), len(idx), agreement,
                     ", ".join(f"{k} {a:.2f}" for k, a in sorted(agree.items())))
        if agreement >= conf.min_agreement:
            # a sub-model can hold a camera on the mirrored side itself, and a view whose
            # silhouette is symmetric fits either side: leave both out
            poses = {k: p for k, p in poses.items()
                     if agree.get(k, 0.0) >= conf.min_agreement and k not in ambiguous}
            return ClusterPlacement(poses, agreement, n, len(inliers), h + 1)
        ambiguous |= {k for k, a in agree.items() if a >= conf.min_agreement}
        active[inliers] = False
    return dataclasses.replace(none, num_hypotheses=conf.cluster_max_hypotheses)


def without_images(rec: pycolmap.Reconstruction, drop: Collection[str]
                   ) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with the registered images named in ``drop`` de-registered."""
    new = pycolmap.Reconstruction(rec)
    for im in rec.images.values():
        if im.name in drop and im.has_pose:
            new.deregister_frame(im.frame_id)
    return new


def insert_poses(
    rec: pycolmap.Reconstruction,
    poses: dict[str, Pose],
    cameras: dict[str, pycolmap.Camera],
    image_ids: dict[str, int],
    keypoints: dict[str, np.ndarray],
    drop: Collection[str] = frozenset(),
) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with the images ``poses`` registered at those cam_from_world poses
    (R, t) and the images ``drop`` de-registered: their old observations are removed, images
    missing from ``rec`` are added from the database's ``cameras``, ``image_ids`` and
    ``keypoints`` (COLMAP coordinates). Triangulate afterwards
    (:func:`sadnet_sfm.sfm.mapping.retriangulate`)."""
    new = without_images(rec, set(poses) | set(drop))
    for name, (R, t) in poses.items():
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, dtype=np.float64)),
                                np.asarray(t, dtype=np.float64))
        im = new.find_image_with_name(name)
        if im is not None:
            new.frame(im.frame_id).rig_from_world = pose
            new.register_frame(im.frame_id)
            continue
        cam = cameras[name]
        if not new.exists_camera(cam.camera_id):
            new.add_camera_with_trivial_rig(cam)
        new.add_image_with_trivial_frame(
            pycolmap.Image(name=name, keypoints=np.asarray(keypoints[name], dtype=np.float64),
                           camera_id=cam.camera_id, image_id=image_ids[name]), pose)
    return new
