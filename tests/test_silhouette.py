"""Epipolar tangency of silhouettes (sadnet_sfm/sfm/check/) on synthetic cameras.

The object is a union of spheres (no symmetry); a sphere's silhouette is the convex hull of
its projected surface samples, so the masks are exact up to rasterisation (< 1 px).
"""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from sadnet_sfm.sfm.check import (
    ModelCheckConfig,
    SilhouetteConfig,
    check_model,
    consistent_group,
    insert_poses,
    map_with_silhouette_check,
    mask_outline,
    pair_support,
    place_cluster,
    pose_agreement,
    resect_image,
    tangency_errors,
    warm_start_model,
    weakly_supported,
)
from sadnet_sfm.sfm.database import read_database
from sadnet_sfm.sfm.mapping import MappingConfig

SIZE = 400
K = np.array([[500.0, 0.0, SIZE / 2], [0.0, 500.0, SIZE / 2], [0.0, 0.0, 1.0]])  # COLMAP px
SPHERES = [((0.0, 0.0, 0.0), 1.0), ((1.5, 0.2, 0.3), 0.5), ((-0.3, 0.9, 0.8), 0.4)]


def _look_at(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``centre`` looking at the origin (z up)."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ centre


def _camera(azimuth_deg: float, elevation_deg: float, dist: float = 6.0):
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return _look_at(dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]))


def _render(R: np.ndarray, t: np.ndarray, size: int = SIZE, K_: np.ndarray = K) -> np.ndarray:
    """bool (size, size) silhouette of the spheres."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    img = np.zeros((size, size), np.uint8)
    for c, r in SPHERES:
        X = np.asarray(c) + r * d
        x = (X @ R.T + t) @ K_.T
        xy = x[:, :2] / x[:, 2:]  # COLMAP coordinates; pixel centres at +0.5
        hull = cv2.convexHull((xy - 0.5).astype(np.float32))
        cv2.fillConvexPoly(img, np.round(hull).astype(np.int32), 1)
    return img.astype(bool)


def _F(P0: tuple[np.ndarray, np.ndarray], P1: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    (R0, t0), (R1, t1) = P0, P1
    R = R1 @ R0.T
    t = t1 - R @ t0
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    return Kinv.T @ tx @ R @ Kinv


def _mirrored(P: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The camera turned by 180 deg about the object's vertical axis (a 'ghost' pose)."""
    S = np.diag([-1.0, -1.0, 1.0])
    return P[0] @ S, P[1]


VIEWS = [(0, 20), (35, 30), (80, 10), (150, 45), (200, 25), (300, 60)]


@pytest.mark.parametrize("i,j", [(0, 1), (0, 2), (1, 3), (2, 4), (3, 5), (0, 5)])
def test_true_fundamental_matrix_is_consistent(i: int, j: int) -> None:
    P0, P1 = _camera(*VIEWS[i]), _camera(*VIEWS[j])
    o0, o1 = mask_outline(_render(*P0)), mask_outline(_render(*P1))
    res = tangency_errors(_F(P0, P1), o0, o1, max_error_px=2.0)
    assert res.epipole_inside == (False, False)
    assert np.all(np.isfinite(res.errors_px))
    assert res.max_error_px < 2.0
    assert res.consistent


@pytest.mark.parametrize("i,j", [(0, 1), (0, 2), (1, 3), (2, 4), (3, 5)])
def test_mirrored_pose_is_inconsistent(i: int, j: int) -> None:
    P0, P1 = _camera(*VIEWS[i]), _camera(*VIEWS[j])
    o0, o1 = mask_outline(_render(*P0)), mask_outline(_render(*P1))
    res = tangency_errors(_F(P0, _mirrored(P1)), o0, o1, max_error_px=8.0)
    assert not res.consistent
    if not any(res.epipole_inside):
        assert res.max_error_px > 8.0


def test_perturbed_fundamental_matrix_fails() -> None:
    P0, P1 = _camera(*VIEWS[0]), _camera(*VIEWS[1])
    o0, o1 = mask_outline(_render(*P0)), mask_outline(_render(*P1))
    R1, t1 = P1
    c, s = np.cos(np.radians(8.0)), np.sin(np.radians(8.0))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # 8 deg in-plane roll of camera 1
    res = tangency_errors(_F(P0, (Rz @ R1, Rz @ t1)), o0, o1, max_error_px=8.0)
    assert not res.consistent


def test_far_epipole_sideways_motion() -> None:
    """Translation parallel to the image plane puts the epipoles (nearly) at infinity."""
    R, t = _camera(0, 0)
    P1 = (R, t + np.array([1.0, 0.0, 0.0]))
    P0 = (R, t + np.array([0.0, 0.0, 1e-9]))
    o0, o1 = mask_outline(_render(*P0)), mask_outline(_render(*P1))
    res = tangency_errors(_F(P0, P1), o0, o1, max_error_px=2.0)
    assert res.consistent and res.max_error_px < 2.0
    wrong = (R, t + np.array([1.0, 0.15, 0.0]))  # tilted baseline: ~8.5 deg
    assert not tangency_errors(_F(P0, wrong), o0, o1, max_error_px=4.0).consistent


def test_epipole_inside_one_hull_only_fails() -> None:
    P0, P1 = _camera(*VIEWS[0]), _camera(*VIEWS[1])
    o0, o1 = mask_outline(_render(*P0)), mask_outline(_render(*P1))
    # camera 1 moved straight towards the object along its axis: e1 is the image centre
    # (inside hull 1) and e0 the projection of camera 1's centre (outside hull 0)
    R1, t1 = P1
    c1 = -R1.T @ t1
    forward = (R1, -R1 @ (0.7 * c1))
    res_fw = tangency_errors(_F(P1, forward), o1, o1, max_error_px=8.0)
    assert res_fw.epipole_inside == (True, True) and res_fw.consistent  # forward motion
    F = _F(P0, P1)
    e1 = np.linalg.svd(F.T)[2][-1]
    # a fake F whose epipole in image 0 is the hull centre, keeping e1 outside hull 1
    centre0 = np.append(o0.vertices.mean(axis=0), 1.0)
    A = np.linalg.svd(F)[2][-1]
    H = np.eye(3) + np.outer(centre0 - A / A[2], [0, 0, 1])  # moves e0 to the centre
    fake = F @ np.linalg.inv(H)
    res = tangency_errors(fake, o0, o1)
    assert res.epipole_inside[0] and not res.epipole_inside[1]
    assert not res.consistent
    e1_fake = np.linalg.svd(fake.T)[2][-1]
    assert abs(abs(e1_fake @ e1) - 1.0) < 1e-9  # only the epipole in image 0 moved


def test_cut_off_tangents_are_not_used() -> None:
    P0, P1 = _camera(*VIEWS[0]), _camera(*VIEWS[2])
    m0 = _render(*P0)
    bottom = np.argwhere(m0.any(axis=1))[-1, 0]
    cut = m0.copy()
    cut[bottom - 20 :, :] = False  # the image ends 20 rows above the object's bottom
    cut = cut[: bottom - 20]
    o_cut = mask_outline(cut, border_px=2.0)
    assert o_cut.on_border.any()
    o1 = mask_outline(_render(*P1))
    res = tangency_errors(_F(P0, P1), o_cut, o1, max_error_px=2.0)
    # the tangent that touches the cut-off rows is NaN, the other one still agrees
    assert np.isnan(res.errors_px).sum() == 1
    assert res.max_error_px < 2.0 and res.consistent


def test_mask_outline_pixel_squares() -> None:
    m = np.zeros((20, 22), bool)
    m[4:7, 5:9] = True  # rows 4-6, cols 5-8 -> COLMAP square [5, 9] x [4, 7]
    o = mask_outline(m)
    assert o.vertices[:, 0].min() == 5 and o.vertices[:, 0].max() == 9
    assert o.vertices[:, 1].min() == 4 and o.vertices[:, 1].max() == 7
    assert not o.on_border.any()
    assert mask_outline(m, border_px=4.0).on_border.any()  # y = 4 is within 4 px
    assert mask_outline(np.zeros((5, 5), bool)) is None
    with pytest.raises(ValueError, match="2-D"):
        mask_outline(np.zeros((2, 2, 2), bool))
    with pytest.raises(ValueError, match="max_error_px"):
        SilhouetteConfig(max_error_px=0)


def test_consistent_group_two_interpretations() -> None:
    """27 right cameras, 20 on the mirrored side, 1 symmetric view consistent with all."""
    rng = np.random.default_rng(1)
    n_a, n_b = 27, 20
    lab = np.r_[np.zeros(n_a, int), np.ones(n_b, int), [2]]
    m = len(lab)
    ok = (lab[:, None] == lab[None, :]) & (rng.random((m, m)) < 0.9)
    ok[lab == 2, :] = ok[:, lab == 2] = True
    cross = (lab[:, None] != lab[None, :]) & (rng.random((m, m)) < 0.05)
    ok = ok | cross
    ok = ok & ok.T
    np.fill_diagonal(ok, True)
    group = consistent_group(ok)
    assert group[:n_a].all() and not group[n_a : n_a + n_b].any() and group[-1]
    assert consistent_group(np.ones((4, 4), bool)).all()


def test_warm_start_model_only_for_few_misplaced() -> None:
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_frames_per_rig = 1, 20
    rec = pycolmap.synthesize_dataset(opts)
    names = sorted(im.name for im in rec.images.values())
    conf = ModelCheckConfig(warm_start_max_fraction=0.1)
    start = warm_start_model(rec, set(names[:2]), "incremental", conf)
    assert start is not None and start.num_reg_images() == 18
    assert {im.name for im in start.images.values() if im.has_pose} == set(names[2:])
    assert rec.num_reg_images() == 20  # the input is not changed
    assert warm_start_model(rec, set(), "incremental", conf).num_reg_images() == 20
    assert warm_start_model(rec, set(names[:3]), "incremental", conf) is None  # 3 > 0.1 * 20
    assert warm_start_model(rec, set(names[:2]), "global", conf) is None
    never = ModelCheckConfig(warm_start_max_fraction=-1.0)
    assert warm_start_model(rec, set(), "incremental", never) is None


def _synthetic_model(num_frames: int = 12):
    """A pycolmap synthetic model (pinhole camera, 100 points in a unit cube seen by every
    image) and masks = the convex hull of each image's projected points: exact silhouettes
    of the points' hull."""
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_frames_per_rig = 1, num_frames
    opts.camera_model_id = pycolmap.CameraModelId.SIMPLE_PINHOLE
    opts.camera_params = [1280.0, 512.0, 384.0]
    opts.num_points2D_without_point3D = 0
    # pycolmap draws the scene from its global generator: seed it, or the scene depends on
    # what ran before in the process (GLOMAP in tests/test_mapping.py changes the state)
    pycolmap.set_random_seed(0)
    rec = pycolmap.synthesize_dataset(opts)
    cam = next(iter(rec.cameras.values()))
    masks, keypoints = {}, {}
    for im in rec.images.values():
        xy = np.array([p.xy for p in im.points2D], dtype=np.float64)
        keypoints[im.name] = xy.astype(np.float32)
        mask = np.zeros((cam.height, cam.width), np.uint8)
        hull = cv2.convexHull((xy - 0.5).astype(np.float32))
        cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 1)
        masks[im.name] = mask.astype(bool)
    return rec, masks, keypoints


def _shared_matches(a, b, num: int | None = None, seed: int = 0) -> np.ndarray:
    """(K, 2) indices of the points2D of images a and b that observe the same 3D point."""
    ia = {p.point3D_id: i for i, p in enumerate(a.points2D) if p.has_point3D()}
    pairs = [(ia[p.point3D_id], j) for j, p in enumerate(b.points2D)
             if p.has_point3D() and p.point3D_id in ia]
    m = np.array(pairs, dtype=np.int64)
    if num is not None:
        m = m[np.random.default_rng(seed).choice(len(m), num, replace=False)]
    return m


def _tvg(matches: np.ndarray):
    tvg = pycolmap.TwoViewGeometry()
    tvg.inlier_matches = matches
    return tvg


def test_resection_rejects_a_ghost_pose_and_sorts_the_pairs() -> None:
    # An image left out of the model, with 2 true pairs (20 matches each) and 3 ghost pairs
    # (60 matches each) whose correspondences put it on the far side of the object, where
    # its silhouette does not fit the other cameras. The first RANSAC hypothesis is the
    # ghost pose; resection must reject it by the silhouettes, accept the true one and
    # sort the pairs by it.
    rec, masks, keypoints = _synthetic_model()
    images = sorted(rec.images.values(), key=lambda im: im.name)
    u, others = images[0], images[1:]
    cam = rec.cameras[u.camera_id]
    M = np.asarray(u.cam_from_world().matrix())
    true_pose = (M[:, :3], M[:, 3])
    # ghost: the camera turned by 180 deg about the vertical axis through the points' centre
    X_all = np.array([p.xyz for p in rec.points3D.values()])
    c = X_all.mean(axis=0)
    Rz = np.diag([-1.0, -1.0, 1.0])
    R_g = true_pose[0] @ Rz
    t_g = true_pose[0] @ (c - Rz @ c) + true_pose[1]  # world point c maps as in the true pose
    ghost_pose = (R_g, t_g)

    model = pycolmap.Reconstruction(rec)
    model.deregister_frame(u.frame_id)
    group = {im.name for im in others}
    outlines = {n: mask_outline(m) for n, m in masks.items()}
    conf = ModelCheckConfig()
    assert pose_agreement(true_pose, cam, outlines[u.name], others, model, outlines, conf) > 0.9
    assert pose_agreement(ghost_pose, cam, outlines[u.name], others, model, outlines, conf) < 0.5

    kps = {im.name: keypoints[im.name] for im in others}
    ghost_xy = []
    candidates = {}
    for k, r in enumerate(others[:2]):
        candidates[(u.name, r.name)] = _tvg(_shared_matches(u, r, 20, seed=k))
    n_true = len(keypoints[u.name])
    for r in others[2:5]:
        rows = []
        for j, p in enumerate(r.points2D[:60]):
            X = rec.points3D[p.point3D_id].xyz
            x = cam.img_from_cam((ghost_pose[0] @ X + ghost_pose[1])[None])
            rows.append((n_true + len(ghost_xy), j))
            ghost_xy.append(np.asarray(x, dtype=np.float64).reshape(2))
        candidates[(u.name, r.name)] = _tvg(np.array(rows, dtype=np.int64))
    kps[u.name] = np.concatenate([keypoints[u.name], np.array(ghost_xy, np.float32)])

    res = resect_image(u.name, model, group, kps, candidates, cam, outlines, conf)
    assert res.pose is not None and res.num_hypotheses == 2
    R_err = res.pose[0] @ true_pose[0].T
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.5
    assert sorted(res.agree) == sorted((u.name, r.name) for r in others[:2])
    assert sorted(res.contradict) == sorted((u.name, r.name) for r in others[2:5])


def test_resection_without_enough_correspondences() -> None:
    rec, masks, keypoints = _synthetic_model(6)
    images = sorted(rec.images.values(), key=lambda im: im.name)
    u, r = images[0], images[1]
    model = pycolmap.Reconstruction(rec)
    model.deregister_frame(u.frame_id)
    outlines = {n: mask_outline(m) for n, m in masks.items()}
    candidates = {(r.name, u.name): _tvg(_shared_matches(r, u, 12))}
    res = resect_image(u.name, model, {im.name for im in images[1:]}, keypoints, candidates,
                       rec.cameras[u.camera_id], outlines)
    assert res.pose is None and res.num_hypotheses == 0 and res.num_correspondences == 12


def test_consistent_group_seed_must_agree() -> None:
    # camera 0 agrees with 2 of the 5 others: it must not seed a group that contains it
    ok = np.ones((6, 6), bool)
    ok[0, 3:] = ok[3:, 0] = False
    group = consistent_group(ok)
    assert group.tolist() == [False, True, True, True, True, True]


def test_cluster_placement_rejects_the_ghost_similarity() -> None:
    # Four images mapped alone (a sub-model in its own frame: scaled, turned, shifted),
    # with 2 true pairs to the rest of the model and 3 ghost pairs: the model's texture is
    # made symmetric (half of the points are the other half turned by 180 deg about the
    # vertical axis) while the silhouettes are not, as on lego. The ghost pairs' 3D-3D
    # correspondences outnumber the true ones; the placement must reject the similarity
    # they give by the silhouettes and find the true one.
    num_frames = 12
    rec, masks, keypoints = _synthetic_model(num_frames)  # masks from the asymmetric points
    ids = sorted(rec.points3D)
    half = len(ids) // 2
    c = np.mean([rec.points3D[i].xyz for i in ids], axis=0)
    Rz = np.diag([-1.0, -1.0, 1.0])
    partner = {}
    for a, b in zip(ids[:half], ids[half:2 * half], strict=True):
        rec.points3D[b].xyz = Rz @ (rec.points3D[a].xyz - c) + c
        partner[a] = b
    images = sorted(rec.images.values(), key=lambda im: im.name)
    cluster = images[2:6]  # their ghost poses agree with <= 3 of the 8 others (none is tied)
    group = [im for im in images if im not in cluster]
    sub = pycolmap.Reconstruction(rec)
    for im in group:
        sub.deregister_frame(im.frame_id)
    sub.transform(pycolmap.Sim3d(0.4, pycolmap.Rotation3d(np.array([0.3, -0.2, 0.5])),
                                 np.array([2.0, -1.0, 0.5])))

    def ghost_matches(a, b, num):
        kb = {p.point3D_id: j for j, p in enumerate(b.points2D) if p.has_point3D()}
        rows = [(i, kb[partner[p.point3D_id]]) for i, p in enumerate(a.points2D)
                if p.has_point3D() and partner.get(p.point3D_id) in kb]
        return np.array(rows[:num], dtype=np.int64)

    candidates = {
        (cluster[0].name, group[0].name): _tvg(_shared_matches(cluster[0], group[0], 12)),
        (cluster[1].name, group[1].name): _tvg(_shared_matches(cluster[1], group[1], 12)),
    }
    for k in range(3):
        candidates[(cluster[k + 1].name, group[k + 3].name)] = _tvg(
            ghost_matches(cluster[k + 1], group[k + 3], 40))
    assert sum(len(t.inlier_matches) for t in candidates.values()) > 100
    model = pycolmap.Reconstruction(rec)
    for im in cluster:
        model.deregister_frame(im.frame_id)
    outlines = {n: mask_outline(m) for n, m in masks.items()}
    conf = ModelCheckConfig(cluster_min_inliers=15)
    placed = place_cluster(sub, model, {im.name for im in group}, candidates, outlines, conf)
    assert placed.num_hypotheses == 2 and 20 <= placed.num_inliers <= 24  # of the 24 true
    assert placed.agreement > 0.9
    # a camera whose silhouette also fits the ghost similarity (the true pose turned about
    # the vertical axis through c) would be left out as ambiguous: none here
    ghost_fits = set()
    for im in cluster:
        M = np.asarray(im.cam_from_world().matrix())
        ghost = (M[:, :3] @ Rz, M[:, :3] @ (c - Rz @ c) + M[:, 3])
        if pose_agreement(ghost, rec.cameras[im.camera_id], outlines[im.name], group, model,
                          outlines, conf) >= conf.min_agreement:
            ghost_fits.add(im.name)
    assert not ghost_fits
    assert sorted(placed.poses) == sorted(im.name for im in cluster)
    for im in (im for im in cluster if im.name in placed.poses):
        M = np.asarray(im.cam_from_world().matrix())
        R, t = placed.poses[im.name]
        cos = (np.trace(R @ M[:, :3].T) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.01
        assert np.allclose(-R.T @ t, -M[:, :3].T @ M[:, 3], atol=1e-6)
    # only the ghost similarity: no placement
    ghosts = {p: t for p, t in candidates.items() if p[1] not in (group[0].name, group[1].name)}
    none = place_cluster(sub, model, {im.name for im in group}, ghosts, outlines, conf)
    assert not none.poses and none.num_hypotheses == 1

    # inserting the poses registers the four images again (tracks come from triangulation)
    cams = {im.name: rec.cameras[im.camera_id] for im in images}
    ids_by_name = {im.name: im.image_id for im in images}
    true_poses = {im.name: (np.asarray(im.cam_from_world().matrix())[:, :3],
                            np.asarray(im.cam_from_world().matrix())[:, 3]) for im in cluster}
    new = insert_poses(model, true_poses, cams, ids_by_name, keypoints, drop={group[0].name})
    assert new.num_reg_images() == num_frames - 1 and model.num_reg_images() == num_frames - 4
    assert not new.find_image_with_name(group[0].name).has_pose
    assert len(check_model(new, masks, conf).misplaced) == 0


def test_insert_poses_adds_an_image_the_model_lacks() -> None:
    rec, _, keypoints = _synthetic_model(6)
    images = sorted(rec.images.values(), key=lambda im: im.name)
    cam = rec.cameras[images[0].camera_id]
    partial = pycolmap.Reconstruction()
    partial.add_camera_with_trivial_rig(cam)
    for im in images[1:]:
        partial.add_image_with_trivial_frame(
            pycolmap.Image(name=im.name, keypoints=keypoints[im.name].astype(np.float64),
                           camera_id=cam.camera_id, image_id=im.image_id),
            im.cam_from_world())
    u = images[0]
    M = np.asarray(u.cam_from_world().matrix())
    new = insert_poses(partial, {u.name: (M[:, :3], M[:, 3])}, {u.name: cam},
                       {u.name: u.image_id}, keypoints)
    assert partial.find_image_with_name(u.name) is None
    placed = new.find_image_with_name(u.name)
    assert new.num_reg_images() == 6 and placed.has_pose
    assert np.allclose(np.asarray(placed.cam_from_world().matrix()), M, atol=1e-9)
    assert len(placed.points2D) == len(keypoints[u.name])


def test_pair_support_flags_a_camera_its_pairs_do_not_fit() -> None:
    # Every pair of a synthetic model shares 40 points; camera 0's pose is turned by 20 deg
    # (points unchanged): its pairs no longer fit it, while every other camera keeps all of
    # its pairs but the one with camera 0 (whose keypoints still see the same points).
    rec, _, keypoints = _synthetic_model(8)
    images = sorted(rec.images.values(), key=lambda im: im.name)
    candidates = {(a.name, b.name): _tvg(_shared_matches(a, b, 40, seed=i))
                  for i, a in enumerate(images) for b in images[i + 1:]}
    conf = ModelCheckConfig()
    support = pair_support(rec, keypoints, candidates, conf)
    assert all(s == (len(images) - 1, len(images) - 1) for s in support.values())
    assert weakly_supported(support, conf) == []

    u = images[0]
    R = u.cam_from_world().rotation.matrix()
    a = np.radians(20.0)
    turn = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    rec.frames[u.frame_id].rig_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(turn @ R), np.asarray(u.cam_from_world().translation))
    support = pair_support(rec, keypoints, candidates, conf)
    assert support[u.name] == (len(images) - 1, 0)
    assert all(s == (len(images) - 1, len(images) - 1) for n, s in support.items() if n != u.name)
    assert weakly_supported(support, conf) == [u.name]
    # too few pairs judged: not flagged
    few = ModelCheckConfig(support_min_pairs=len(images))
    assert weakly_supported(support, few) == []


def test_a_round_that_does_not_help_is_rolled_back(tmp_path, point_database, point_scene,
                                                    pinhole_camera) -> None:
    # One camera's mask is the other cameras' silhouette turned by 180 deg, so it stays
    # "misplaced" whatever the pairs: the deletion round and the resection round do not
    # help, and each must leave the database's verified pairs and the model as they were.
    db, names, _ = point_database(tmp_path)
    _, _, keypoints, _ = point_scene()
    cam = pinhole_camera()
    masks = {}
    for n in names:
        m = np.zeros((cam.height, cam.width), np.uint8)
        cv2.fillConvexPoly(m, cv2.convexHull(np.rint(keypoints[n]).astype(np.int32)), 1)
        masks[n] = m.astype(bool)
    masks[names[2]] = masks[names[2]][::-1, ::-1]
    before = read_database(db).two_view_geometries
    recs, info = map_with_silhouette_check(db, tmp_path / "images", tmp_path / "out", masks,
                                           "incremental", MappingConfig(num_threads=1))
    after = read_database(db).two_view_geometries
    assert info["misplaced"] == [names[2]] and info["rounds"] > 2
    assert info["deleted_pairs"] == 0 and info["restored_pairs"] == 0
    assert set(after) == set(before)
    for p, g in before.items():
        assert np.array_equal(np.asarray(after[p].inlier_matches), np.asarray(g.inlier_matches))
    assert recs[0].num_reg_images() == len(names)
    saved = pycolmap.Reconstruction(tmp_path / "out" / "sparse" / "0")
    assert saved.num_reg_images() == len(names)
