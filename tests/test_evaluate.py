"""Sim(3) and rotation-aware alignment, relative pose errors and AUC, pose / surface /
object-fraction evaluation and the reference format."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from sadnet_sfm.io.reference import (
    CameraReference,
    Reference,
    colmap_w2c_to_opengl_c2w,
    load_reference,
    opengl_c2w_to_colmap_w2c,
    save_reference,
)
from sadnet_sfm.scenes.synthetic import look_at
from sadnet_sfm.sfm.evaluate import (
    align_rotation_aware,
    align_sim3,
    evaluate_output,
    object_fraction,
    pose_auc,
    pose_error,
    reconstruction_from_reference,
    relative_pose_errors,
    rotation_median,
    surface_error,
    umeyama_sim3,
)

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
SIM_R = Rotation.from_euler("xyz", [25.0, -40.0, 70.0], degrees=True).as_matrix()
SIM = (0.37, SIM_R, np.array([1.5, -2.0, 0.7]))


def ring_reference(n: int = 12, radius: float = 3.0) -> Reference:
    cams = {}
    for i in range(n):
        az = 2 * np.pi * i / n
        c = np.array([radius * np.cos(az), radius * np.sin(az), 0.8 + 0.3 * (i % 2)])
        R, t = look_at(c, np.zeros(3))
        cams[f"{i:03d}.png"] = CameraReference(R, t, K, 320, 240)
    return Reference(cams)


def test_umeyama_exact() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3))
    s, R, t = SIM
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama_sim3(src, dst)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)


def test_umeyama_robust_ignores_outliers() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(12, 3))
    s, R, t = SIM
    dst = s * src @ R.T + t
    dst[3] += [2.0, 0, 0]
    dst[8] += [0, -1.5, 1.0]
    s_ls, _, _ = umeyama_sim3(src, dst)
    assert abs(s_ls - s) > 1e-3  # plain least squares is pulled by the outliers
    sim = align_sim3(src, dst, robust=True)
    assert sim.scale == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(sim.R, R, atol=1e-10)
    np.testing.assert_allclose(sim.t, t, atol=1e-10)
    assert sorted(np.flatnonzero(~sim.inliers)) == [3, 8]
    s2, R2, _ = umeyama_sim3(src, dst, robust=True)
    assert s2 == pytest.approx(s, rel=1e-10)


def test_umeyama_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="N, 3"):
        umeyama_sim3(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=">= 3"):
        umeyama_sim3(np.zeros((2, 3)), np.zeros((2, 3)))


def test_pose_error_transformed_ground_truth() -> None:
    ref = ring_reference()
    rec = reconstruction_from_reference(ref, sim=SIM)
    # rotate camera 5 by 2 degrees about its own optical axis... keep its centre
    img = rec.find_image_with_name("005.png")
    pose = img.cam_from_world()
    R = pose.rotation.matrix()
    c = -R.T @ pose.translation
    R_new = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.8, 0.0])).as_matrix() @ R
    rec.frames[img.frame_id].rig_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(R_new), -R_new @ c)
    err = pose_error(rec, ref)
    assert err["num_compared"] == 12 and err["num_missing"] == 0
    assert err["rotation_deg_max"] == pytest.approx(2.0, abs=1e-6)
    assert err["per_image"]["005.png"]["rotation_deg"] == pytest.approx(2.0, abs=1e-6)
    others = [v["rotation_deg"] for k, v in err["per_image"].items() if k != "005.png"]
    assert max(others) < 1e-6
    assert err["rotation_deg_median"] < 1e-6
    assert err["center_rel_max"] < 1e-9
    assert err["alignment_scale"] == pytest.approx(1 / SIM[0], rel=1e-9)
    assert err["accurate_fraction"] == 1.0


def test_pose_error_robust_to_wrong_cameras_and_missing() -> None:
    ref = ring_reference()
    rec = reconstruction_from_reference(ref, sim=SIM)
    for name in ("002.png", "009.png"):  # move two cameras far away
        img = rec.find_image_with_name(name)
        frame = rec.frames[img.frame_id]
        p = frame.rig_from_world
        frame.rig_from_world = pycolmap.Rigid3d(p.rotation, p.translation + [0.6, 0.0, 0.0])
    rec.deregister_frame(rec.find_image_with_name("004.png").frame_id)
    err = pose_error(rec, ref)
    assert err["num_compared"] == 11 and err["num_missing"] == 1
    assert err["num_alignment_inliers"] == 9
    good = [v["center_rel"] for k, v in err["per_image"].items() if k not in ("002.png",
                                                                             "009.png")]
    assert max(good) < 1e-9
    assert err["per_image"]["002.png"]["center_rel"] > 0.2
    assert err["accurate_fraction"] == pytest.approx(9 / 12)


def test_pose_error_too_few_cameras() -> None:
    ref = ring_reference(4)
    rec = reconstruction_from_reference(ref)
    for name in ("000.png", "001.png"):
        rec.deregister_frame(rec.find_image_with_name(name).frame_id)
    err = pose_error(rec, ref)
    assert err["num_compared"] == 2 and np.isnan(err["rotation_deg_median"])


# ------------------------------------------------------- alignment-free and rotation-aware


def perturbed_reference(ref: Reference, theta_deg: float, center_sigma: float, seed: int,
                        wrong: tuple[str, ...] = ()) -> tuple[Reference, dict[str, np.ndarray]]:
    """``ref`` with every camera turned by exactly ``theta_deg`` about a random axis (in the
    camera frame) and its centre moved by N(0, (center_sigma x radius)^2) per axis; the
    cameras in ``wrong`` turned 30-170 deg and moved half the radius. Returns the
    perturbed reference and the per-camera rotations P (R_new = P R)."""
    rng = np.random.default_rng(seed)
    radius = ref.radius()
    cams, turns = {}, {}
    for name in ref.names:
        cam = ref.cameras[name]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(30.0, 170.0) if name in wrong else theta_deg
        P = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
        shift = center_sigma * radius * rng.normal(size=3)
        if name in wrong:
            shift = shift + 0.5 * radius * axis
        R = P @ cam.R
        cams[name] = CameraReference(R, -R @ (cam.center + shift), cam.K, cam.width,
                                     cam.height)
        turns[name] = P
    return Reference(cams), turns


def test_rotation_aware_figures_recover_the_per_camera_noise() -> None:
    """0.3 deg per camera and centres noisy by 5 % of the radius (per axis): the centre-only
    alignment is tilted by about 1 deg and adds it to every camera; the rotation-aware
    alignment and the relative errors measure the cameras."""
    ref = ring_reference(40)
    noisy, turns = perturbed_reference(ref, 0.3, 0.05, seed=0)
    err = pose_error(reconstruction_from_reference(noisy, sim=SIM), ref)
    assert err["rotation_deg_median"] == pytest.approx(0.3, abs=0.03)
    assert err["rotation_deg_max"] < 0.4
    assert err["num_rotation_inliers"] == 40
    assert err["rotation_deg_median_center_aligned"] > 0.9  # the old figure: 3x the noise
    assert err["center_alignment_rotation_deg"] > 0.8
    # relative rotation errors: the angle of (R_j R_i^T)^T (P_j R_j) (P_i R_i)^T, by scipy
    names, cams = ref.names, ref.cameras
    expected = [np.degrees(Rotation.from_matrix(
        (cams[b].R @ cams[a].R.T).T @ turns[b] @ cams[b].R @ (turns[a] @ cams[a].R).T
    ).magnitude()) for k, a in enumerate(names) for b in names[k + 1:]]
    assert err["num_pairs"] == err["num_pairs_registered"] == len(expected) == 780
    assert err["relative_rotation_deg_median"] == pytest.approx(np.median(expected), abs=1e-9)
    assert err["relative_rotation_deg_median"] == pytest.approx(0.3 * np.sqrt(2), rel=0.1)
    assert err["per_image"]["007.png"]["rotation_deg"] == pytest.approx(0.3, abs=0.06)
    assert set(err["per_image"]["007.png"]) == {
        "rotation_deg", "center_rel", "rotation_deg_center_aligned",
        "center_rel_center_aligned", "relative_rotation_deg_median"}
    # the centres: both alignments put them about as far off as the noise (8 % radius)
    assert 0.05 < err["center_rel_median"] < 0.1
    assert 0.05 < err["center_rel_median_center_aligned"] < 0.1


def test_relative_errors_invariant_to_a_similarity_of_the_estimate() -> None:
    ref = ring_reference(15)
    noisy, _ = perturbed_reference(ref, 0.5, 0.03, seed=1)
    other = (4.2, Rotation.from_euler("zyx", [-120.0, 15.0, 200.0], degrees=True).as_matrix(),
             np.array([-30.0, 4.0, 12.0]))
    errs = [pose_error(reconstruction_from_reference(noisy, sim=sim), ref)
            for sim in (None, SIM, other)]
    keys = ["relative_rotation_deg_median", "relative_translation_deg_median",
            "pose_auc_1deg", "pose_auc_2deg", "pose_auc_5deg", "pose_auc_10deg",
            "rotation_deg_median", "rotation_deg_max", "center_rel_median"]
    for e in errs[1:]:
        for k in keys:
            assert e[k] == pytest.approx(errs[0][k], abs=1e-7), k
    assert errs[0]["relative_translation_deg_median"] > 0.1  # not trivially zero
    R_est = np.stack([noisy.cameras[n].R for n in ref.names])
    c_est = noisy.centers()
    R_ref = np.stack([ref.cameras[n].R for n in ref.names])
    rot, trans = relative_pose_errors(R_est, c_est, R_ref, ref.centers())
    s, Rs, ts = other
    R2 = R_est @ Rs.T
    rot2, trans2 = relative_pose_errors(R2, s * c_est @ Rs.T + ts, R_ref, ref.centers())
    upper = np.triu(np.ones((15, 15), bool), 1)
    np.testing.assert_allclose(rot2[upper], rot[upper], atol=1e-9)
    np.testing.assert_allclose(trans2[upper], trans[upper], atol=1e-7)
    assert np.isnan(rot[~upper]).all()


def test_pose_auc_hand_computed() -> None:
    # errors 1 and 3 deg: the curve (0, 0), (1, .5), (3, 1); area to 2 = .25 + .5
    assert pose_auc(np.array([1.0, 3.0]), (2.0, 5.0)) == pytest.approx([0.375, 0.75])
    # an infinite error (failed pair) counts in the total, never recalled
    assert pose_auc(np.array([0.5, np.inf]), (1.0,)) == pytest.approx([0.375])
    assert pose_auc(np.array([20.0, 30.0])) == [0.0] * 4
    assert pose_auc(np.zeros(4)) == pytest.approx([1.0] * 4)
    assert all(np.isnan(pose_auc(np.array([]))))
    with pytest.raises(ValueError, match="NaN"):
        pose_auc(np.array([1.0, np.nan]))


def test_pose_auc_of_a_reconstruction_and_unregistered_pairs() -> None:
    """Five exact cameras but 003 turned 3 deg in place: its 4 pairs err 3 deg (rotation;
    the direction of t_ij turns with camera j), the other 6 pairs 0: AUC@2 = .6 x 2 / 2,
    AUC@5 = (3 x .65 + 2 x 1) / 5, AUC@10 = (3 x .65 + 7) / 10."""
    ref = ring_reference(5)
    rec = reconstruction_from_reference(ref, sim=SIM)
    img = rec.find_image_with_name("003.png")
    pose = img.cam_from_world()
    R = pose.rotation.matrix()
    c = -R.T @ pose.translation
    R_new = Rotation.from_rotvec(np.radians(3.0) * np.array([0.0, 0.6, 0.8])).as_matrix() @ R
    rec.frames[img.frame_id].rig_from_world = pycolmap.Rigid3d(
        pycolmap.Rotation3d(R_new), -R_new @ c)
    err = pose_error(rec, ref)
    assert err["pose_auc_1deg"] == pytest.approx(0.6)
    assert err["pose_auc_2deg"] == pytest.approx(0.6)
    assert err["pose_auc_5deg"] == pytest.approx(0.79)
    assert err["pose_auc_10deg"] == pytest.approx(0.895)
    assert err["relative_rotation_deg_median"] == pytest.approx(0.0, abs=1e-9)
    assert err["rotation_deg_max"] == pytest.approx(3.0, abs=1e-9)
    assert err["per_image"]["003.png"]["relative_rotation_deg_median"] == pytest.approx(3.0)
    # one camera unregistered: 4 of its 10 pairs count as infinite errors
    exact = reconstruction_from_reference(ref, sim=SIM)
    exact.deregister_frame(exact.find_image_with_name("001.png").frame_id)
    err = pose_error(exact, ref)
    assert err["num_pairs"] == 10 and err["num_pairs_registered"] == 6
    assert err["pose_auc_2deg"] == pytest.approx(0.6)
    assert err["relative_rotation_deg_median"] == pytest.approx(0.0, abs=1e-9)


def test_rotation_aware_alignment_robust_to_wrong_cameras() -> None:
    ref = ring_reference(20)
    wrong = ("003.png", "011.png", "016.png")
    noisy, _ = perturbed_reference(ref, 0.3, 0.01, seed=2, wrong=wrong)
    err = pose_error(reconstruction_from_reference(noisy, sim=SIM), ref)
    assert err["num_rotation_inliers"] == 17 and err["num_alignment_inliers"] == 17
    good = [v for k, v in err["per_image"].items() if k not in wrong]
    assert max(v["rotation_deg"] for v in good) < 0.4
    assert err["rotation_deg_median"] == pytest.approx(0.3, abs=0.05)
    assert max(v["center_rel"] for v in good) < 0.05
    assert err["center_rel_median"] < 0.03
    assert min(err["per_image"][k]["rotation_deg"] for k in wrong) > 25.0
    assert err["accurate_fraction"] == pytest.approx(17 / 20)
    assert err["alignment_scale"] == pytest.approx(1 / SIM[0], rel=0.02)


def test_rotation_median_and_alignment_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="N, 3, 3"):
        rotation_median(np.zeros((0, 3, 3)))
    R = np.stack([np.eye(3)] * 3)
    with pytest.raises(ValueError, match="coincide"):
        align_rotation_aware(R, np.zeros((3, 3)), R, np.eye(3), threshold=0.1)
    R_med, inl = rotation_median(np.stack([np.eye(3)] * 4))
    np.testing.assert_allclose(R_med, np.eye(3), atol=1e-12)
    assert inl.all()


def hand_built_reconstruction() -> pycolmap.Reconstruction:
    """Two images 100x80; 3 points: inside/inside, inside/outside, outside/outside."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=100, height=80, params=[100, 100, 50, 40],
                          camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    xy = {1: [(10.2, 5.7), (49.9, 30.0), (50.0, 30.0)], 2: [(0.0, 0.0), (50.0, 79.9),
                                                            (99.9, 79.9)]}
    for image_id in (1, 2):
        img = pycolmap.Image(name=f"im{image_id}.png", camera_id=1, image_id=image_id)
        img.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array(p)) for p in xy[image_id]])
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d())
    for j in range(3):
        track = pycolmap.Track()
        track.add_element(1, j)
        track.add_element(2, j)
        rec.add_point3D(np.array([0.0, 0.0, 1.0 + j]), track, np.zeros(3, np.uint8))
    return rec


def test_object_fraction_hand_built() -> None:
    rec = hand_built_reconstruction()
    left = np.zeros((80, 100), bool)
    left[:, :50] = True  # columns 0..49: COLMAP x in [0, 50)
    # point 0: (10.2, 5.7) & (0, 0) in; point 1: (49.9, 30) in, (50.0, 79.9) out; point 2 out
    assert object_fraction(rec, {"im1.png": left, "im2.png": left}) == pytest.approx(1 / 3)
    full = np.ones((80, 100), bool)
    assert object_fraction(rec, {"im1.png": full, "im2.png": full}) == pytest.approx(1.0)
    assert object_fraction(rec, {"im1.png": left, "im2.png": full}) == pytest.approx(2 / 3)


def sphere_mesh():
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_sphere(0.5, 60)
    return mesh, np.asarray(mesh.vertices)


def test_surface_error_zero_for_true_points_and_scales_with_offset() -> None:
    ref = ring_reference()
    mesh, verts = sphere_mesh()
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    diag = np.linalg.norm(verts.max(0) - verts.min(0))
    on = 0.5 * dirs
    rec = reconstruction_from_reference(ref, on, sim=SIM)
    err = surface_error(rec, ref, mesh)
    assert err["surface_error_rel_median"] < 2e-3  # the tessellation's sagitta
    assert err["surface_within_1pct"] == 1.0
    off = on + 0.05 * diag * dirs  # 5 % of the diagonal outwards
    err = surface_error(reconstruction_from_reference(ref, off, sim=SIM), ref, mesh)
    assert err["surface_error_rel_median"] == pytest.approx(0.05, abs=3e-3)


def test_evaluate_output_merges_report(tmp_path) -> None:
    import open3d as o3d
    from PIL import Image

    ref = ring_reference(8)
    mesh, _ = sphere_mesh()
    o3d.io.write_triangle_mesh(str(tmp_path / "object.ply"), mesh)
    save_reference(ref.cameras, tmp_path / "reference.json", object_mesh="object.ply")
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(100, 3))
    pts = 0.5 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rec = reconstruction_from_reference(ref, pts, sim=SIM)
    out = tmp_path / "out"
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write(str(out / "sparse" / "0"))
    (out / "report.json").write_text(json.dumps({"method": "x", "extra": {"keep": 1}}))
    masks = tmp_path / "masks"
    masks.mkdir()
    for name in ref.names:
        Image.fromarray(np.full((240, 320), 255, np.uint8)).save(masks / f"{name}.png")
    metrics = evaluate_output(out, tmp_path / "reference.json", masks)
    pose = metrics["pose_error"]
    assert pose["num_compared"] == 8 and pose["rotation_deg_max"] < 1e-6
    assert set(pose["per_image"]) == set(ref.names)
    assert metrics["object_fraction"] == 1.0
    assert metrics["surface_error_rel_median"] < 2e-3
    report = json.loads((out / "report.json").read_text())
    assert report["method"] == "x" and report["extra"]["keep"] == 1
    assert report["pose_error"]["num_compared"] == 8 and report["object_fraction"] == 1.0
    assert report["surface_error_rel_median"] == pytest.approx(metrics["surface_error_rel_median"])
    with pytest.raises(FileNotFoundError, match="sparse"):
        evaluate_output(tmp_path / "nothing", tmp_path / "reference.json")


# ------------------------------------------------------------------ reference format


def test_c2w_w2c_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        t = rng.normal(size=3)
        R2, t2 = opengl_c2w_to_colmap_w2c(colmap_w2c_to_opengl_c2w(R, t))
        np.testing.assert_allclose(R2, R, atol=1e-12)
        np.testing.assert_allclose(t2, t, atol=1e-12)
    # an OpenGL camera at (0, 0, 5) looking down -z at the origin, y up: COLMAP sees the
    # origin in front (+z) and world +y up in the image (negative image y)
    R, t = opengl_c2w_to_colmap_w2c(np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5.0],
                                              [0, 0, 0, 1]]))
    np.testing.assert_allclose(R @ np.zeros(3) + t, [0, 0, 5.0])
    assert (R @ [0, 1.0, 0])[1] < 0


def test_reference_json_round_trip(tmp_path) -> None:
    ref = ring_reference(5)
    path = save_reference(ref.cameras, tmp_path / "reference.json", scene_radius=2.5)
    ref2 = load_reference(path)
    assert ref2.names == ref.names and ref2.radius() == 2.5
    for n in ref.names:
        np.testing.assert_allclose(ref2.cameras[n].R, ref.cameras[n].R, atol=1e-12)
        np.testing.assert_allclose(ref2.cameras[n].center, ref.cameras[n].center, atol=1e-12)
    assert load_reference(tmp_path).names == ref.names  # a folder holding reference.json


def test_reference_from_transforms_and_colmap(tmp_path) -> None:
    from PIL import Image

    ref = ring_reference(4)
    (tmp_path / "images").mkdir()
    frames = []
    for n in ref.names[:3]:  # the 4th image is listed but absent
        Image.fromarray(np.zeros((240, 320, 3), np.uint8)).save(tmp_path / "images" / n)
    for n in ref.names:
        c = ref.cameras[n]
        frames.append({"file_path": f"./images/{n[:-4]}",  # NeRF style: no extension
                       "transform_matrix": colmap_w2c_to_opengl_c2w(c.R, c.t).tolist()})
    fl = 300.0
    angle = 2 * np.arctan(0.5 * 320 / fl)
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": angle,
                                                          "frames": frames}))
    tr = load_reference(tmp_path / "transforms.json")
    assert tr.names == ref.names[:3]
    for n in tr.names:
        np.testing.assert_allclose(tr.cameras[n].R, ref.cameras[n].R, atol=1e-9)
        np.testing.assert_allclose(tr.cameras[n].t, ref.cameras[n].t, atol=1e-9)
        np.testing.assert_allclose(tr.cameras[n].K, K, atol=1e-9)
    assert tr.match_names(["000", "x.png"]) == {"000": "000.png"}
    model = tmp_path / "model"
    model.mkdir()
    reconstruction_from_reference(ref).write(str(model))
    cm = load_reference(model)
    assert cm.names == ref.names
    np.testing.assert_allclose(cm.cameras["001.png"].R, ref.cameras["001.png"].R, atol=1e-9)


def test_reference_errors_name_the_file(tmp_path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_reference(bad)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"foo": 1}))
    with pytest.raises(ValueError, match="other.json"):
        load_reference(other)
    with pytest.raises(FileNotFoundError, match="missing"):
        load_reference(tmp_path / "missing.json")
    empty = tmp_path / "empty_model"
    empty.mkdir()
    with pytest.raises(ValueError, match="empty_model"):
        load_reference(empty)


@pytest.mark.slow
def test_full_scene_sift_on_synthetic_scene(tmp_path) -> None:
    """End to end on real SfM output: COLMAP SIFT on a rendered scene registers every view,
    the evaluation finds sub-degree errors, and the room carries most of the points."""
    from sadnet_sfm.scenes.synthetic import SceneConfig, render_scene, write_scene

    scene_dir = write_scene(render_scene(SceneConfig(num_views=12, seed=1)), tmp_path / "s")
    out = tmp_path / "out"
    (out / "sparse").mkdir(parents=True)
    db = out / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    pycolmap.extract_features(db, scene_dir / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=extraction)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    pycolmap.match_exhaustive(db, matching_options=matching)
    models = pycolmap.incremental_mapping(db, scene_dir / "images", out / "sparse")
    assert models
    best = max(models, key=lambda k: models[k].num_reg_images())
    if best != 0:
        (out / "sparse" / "0").rename(out / "sparse" / "tmp")
        (out / "sparse" / str(best)).rename(out / "sparse" / "0")
    m = evaluate_output(out, scene_dir / "reference.json", scene_dir / "masks")
    pose = m["pose_error"]
    assert pose["num_compared"] == 12
    assert pose["rotation_deg_median"] < 0.5 and pose["center_rel_median"] < 0.01
    assert m["object_fraction"] < 0.5
    assert m["surface_error_rel_median_near"] < 0.01
