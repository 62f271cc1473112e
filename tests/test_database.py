"""COLMAP database round trip, our verification, and mapping on a synthetic scene
(``point_scene`` / ``pinhole_camera`` / ``centre_error``: tests/conftest.py)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from sadnet_sfm.matching.pairs import write_pairs_txt
from sadnet_sfm.sfm.database import (
    VerificationConfig,
    estimate_two_view_geometries,
    estimate_two_view_geometry,
    read_database,
    verify_matches,
    write_database,
    write_two_view_geometries,
)
from sadnet_sfm.sfm.mapping import MappingConfig, run_mapping


def test_round_trip_shifts_keypoints_by_half_pixel(tmp_path, point_scene, pinhole_camera):
    names, _, kps, matches = point_scene(n_images=3, n_points=50)
    cams = [(n, pinhole_camera()) for n in names]
    tvg = pycolmap.TwoViewGeometry(
        config=pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED,
        F=np.eye(3),
        inlier_matches=matches[(names[0], names[1])][:20].astype(np.uint32),
    )
    db_path = tmp_path / "database.db"
    ids = write_database(
        db_path, cams, kps, matches, shared_camera=True,
        two_view_geometries={(names[0], names[1]): tvg},
    )
    assert ids == {n: i + 1 for i, n in enumerate(names)}
    got = read_database(db_path)
    assert set(got.image_ids) == set(names)
    for n in names:
        np.testing.assert_array_equal(got.keypoints[n], kps[n] + np.float32(0.5))
    ours = read_database(db_path, ours=True)
    for n in names:
        np.testing.assert_allclose(ours.keypoints[n], kps[n], atol=1e-6)
    for pair, m in matches.items():
        np.testing.assert_array_equal(got.matches[pair], m)
    assert list(got.two_view_geometries) == [(names[0], names[1])]
    np.testing.assert_array_equal(
        got.two_view_geometries[(names[0], names[1])].inlier_matches, tvg.inlier_matches
    )
    assert all(c.camera_id == 1 for c in got.cameras.values())  # shared camera
    with pycolmap.Database.open(db_path) as db:
        assert db.num_rigs() == 1 and db.num_frames() == 3
    with pytest.raises(FileExistsError):
        write_database(db_path, cams, kps, matches)
    write_database(db_path, cams, kps, matches, overwrite=True)
    with pycolmap.Database.open(db_path) as db:
        assert db.num_cameras() == 3 and db.num_rigs() == 3 and db.num_frames() == 3


def test_write_database_rejects_bad_input(tmp_path, point_scene, pinhole_camera):
    names, _, kps, matches = point_scene(n_images=2, n_points=20)
    cams = [(n, pinhole_camera()) for n in names]
    bad = {names[0]: kps[names[0]][:, :1], names[1]: kps[names[1]]}
    with pytest.raises(ValueError, match="must be \\(N, 2\\)"):
        write_database(tmp_path / "a.db", cams, bad, matches)
    bad_m = {(names[0], names[1]): np.array([[0, 999]])}
    with pytest.raises(ValueError, match="out of range"):
        write_database(tmp_path / "b.db", cams, kps, bad_m)


def test_our_verification_rejects_outliers(point_scene, pinhole_camera):
    names, _, kps, matches = point_scene(n_images=2, n_points=200)
    m = matches[(names[0], names[1])].copy()
    rng = np.random.default_rng(1)
    m[:40, 1] = rng.permutation(m[:40, 1])  # ~40 wrong matches
    wrong = m[:, 1] != matches[(names[0], names[1])][:, 1]
    for cam in (pinhole_camera(), None):
        c = cam if cam is not None else pinhole_camera()
        if cam is None:
            c.has_prior_focal_length = False  # -> fundamental matrix
        tvg = estimate_two_view_geometry(kps[names[0]], kps[names[1]], m, c, c)
        inl = {tuple(r) for r in np.asarray(tvg.inlier_matches).tolist()}
        expected = {tuple(r) for r in m[~wrong].tolist()}
        assert len(inl & expected) >= 0.95 * len(expected)
        assert len(inl - expected) <= 2
        want = (
            pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            if cam is not None
            else pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
        )
        assert tvg.config == want


@pytest.mark.parametrize(
    "verification,mapper", [("ours", "incremental"), ("colmap", "incremental"), ("ours", "global")]
)
def test_mapping_recovers_synthetic_cameras(tmp_path, verification, mapper, point_scene,
                                            pinhole_camera, centre_error):
    names, centres, kps, matches = point_scene()
    cams = {n: pinhole_camera() for n in names}
    db_path = tmp_path / "database.db"
    write_database(db_path, [(n, cams[n]) for n in names], kps, matches, shared_camera=True)
    if verification == "ours":
        tvgs = estimate_two_view_geometries(cams, kps, matches, VerificationConfig())
        assert len(tvgs) == len(matches)
        write_two_view_geometries(db_path, tvgs)
    else:
        pairs_txt = write_pairs_txt(list(matches), tmp_path / "pairs.txt")
        assert verify_matches(db_path, pairs_txt) == len(matches)
    (tmp_path / "images").mkdir()
    conf = MappingConfig(ba_refine_focal_length=False, ba_refine_extra_params=False)
    rec = run_mapping(db_path, tmp_path / "images", tmp_path, mapper, conf)
    assert rec.num_reg_images() == len(names)
    assert rec.num_points3D() > 0.9 * 400
    assert rec.compute_mean_reprojection_error() < 1e-2
    assert centre_error(rec, names, centres) < 1e-3
    assert (tmp_path / "sparse" / "0" / "images.bin").is_file()


def test_mapping_without_geometry_raises(tmp_path, point_scene, pinhole_camera):
    names, _, kps, matches = point_scene(n_images=3, n_points=50)
    db_path = tmp_path / "database.db"
    write_database(db_path, [(n, pinhole_camera()) for n in names], kps, matches)
    (tmp_path / "images").mkdir()
    with pytest.raises(RuntimeError, match="no model"):
        run_mapping(db_path, tmp_path / "images", tmp_path / "out")


# Matches of the SIFT pair 0009 / 0012 of the 16-view demo scene (x0, y0, x1, y1; our
# pixels, COLMAP's camera without a focal prior): OpenCV 5.1's USAC_MAGSAC
# findFundamentalMat asserts ``!model.empty()`` on them instead of returning no model.
_USAC_ASSERT_MATCHES = np.array([
    [251.22216796875, 201.5604705810547, 270.126708984375, 135.7951202392578],
    [343.901123046875, 275.3981018066406, 180.8011016845703, 186.10231018066406],
    [353.4161071777344, 273.8509216308594, 185.33633422851562, 188.36215209960938],
    [353.4935607910156, 265.0911560058594, 188.6228485107422, 182.4735870361328],
    [357.6369323730469, 249.49130249023438, 198.78134155273438, 174.596923828125],
    [361.0764465332031, 285.7791748046875, 186.05328369140625, 199.52392578125],
    [362.9003601074219, 272.678466796875, 190.6051025390625, 190.9543914794922],
    [365.8398132324219, 259.83984375, 197.4747772216797, 183.42344665527344],
    [366.3568115234375, 243.32369995117188, 206.83416748046875, 173.7290496826172],
    [368.6106872558594, 253.17434692382812, 202.8650665283203, 180.15171813964844],
    [369.5234069824219, 267.6370849609375, 197.1498260498047, 190.37937927246094],
    [375.1408996582031, 236.17555236816406, 216.64939880371094, 172.63137817382812],
    [375.24853515625, 249.53285217285156, 209.1268310546875, 180.69361877441406],
    [376.7664489746094, 275.1791076660156, 201.17332458496094, 200.0944061279297],
    [379.22161865234375, 258.2296142578125, 207.80502319335938, 188.98593139648438],
    [379.22161865234375, 258.2296142578125, 207.80502319335938, 188.98593139648438],
    [379.337646484375, 267.3270263671875, 205.31634521484375, 194.89300537109375],
    [379.337646484375, 267.3270263671875, 205.31634521484375, 194.89300537109375],
    [383.9630432128906, 254.11749267578125, 214.42471313476562, 188.02761840820312],
    [383.9757080078125, 238.95425415039062, 221.9500274658203, 177.78990173339844],
    [385.3155212402344, 260.7728576660156, 212.35267639160156, 193.77398681640625],
    [388.60400390625, 245.6136932373047, 222.32821655273438, 184.43618774414062],
    [391.1773681640625, 257.6404724121094, 219.5185089111328, 194.63670349121094],
    [391.31817626953125, 224.32220458984375, 236.84646606445312, 172.12152099609375],
    [392.1336669921875, 251.0142059326172, 223.0550994873047, 190.37506103515625],
    [399.1891784667969, 248.47088623046875, 230.71534729003906, 191.78871154785156],
    [401.1307678222656, 243.69866943359375, 235.18136596679688, 189.57005310058594],
    [403.8442077636719, 255.99896240234375, 233.91268920898438, 202.3386688232422],
    [409.31890869140625, 242.67605590820312, 244.4209442138672, 194.0177459716797],
    [419.6234436035156, 214.28683471679688, 268.947998046875, 177.99285888671875],
    [425.9775695800781, 226.747802734375, 269.39453125, 191.14218139648438],
    [426.2368469238281, 215.474853515625, 274.87567138671875, 182.07806396484375],
    [426.2368469238281, 215.474853515625, 274.87567138671875, 182.07806396484375],
    [431.6182861328125, 235.9291229248047, 273.3962097167969, 202.98403930664062],
    [431.90911865234375, 124.05695343017578, 477.2640686035156, 168.45187377929688],
], dtype=np.float32)


def _degenerate_sets() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(3)
    t = np.linspace(20.0, 400.0, 40)
    p = rng.uniform(20.0, 460.0, size=(7, 2))
    return {
        "collinear": (np.c_[t, 0.5 * t + 30.0], np.c_[1.1 * t + 5.0, 0.4 * t + 60.0]),
        "7 points": (p, p @ np.array([[1.0, 0.1], [-0.1, 1.0]]) + [6.0, -4.0]),
        "identical": (np.tile([[200.0, 150.0]], (40, 1)), np.tile([[230.0, 140.0]], (40, 1))),
        "opencv asserts": (_USAC_ASSERT_MATCHES[:, :2], _USAC_ASSERT_MATCHES[:, 2:]),
    }


@pytest.mark.parametrize("calibrated", [True, False])
@pytest.mark.parametrize("case", list(_degenerate_sets()))
def test_degenerate_matches_give_no_geometry_and_no_error(case, calibrated, pinhole_camera):
    kps0, kps1 = (x.astype(np.float32) for x in _degenerate_sets()[case])
    cam = pinhole_camera()
    cam.has_prior_focal_length = calibrated
    m = np.stack([np.arange(len(kps0))] * 2, axis=1)
    tvg = estimate_two_view_geometry(kps0, kps1, m, cam, cam)
    assert tvg.config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE
    assert len(np.asarray(tvg.inlier_matches)) == 0
    assert estimate_two_view_geometries({"a": cam, "b": cam}, {"a": kps0, "b": kps1},
                                        {("a", "b"): m}) == {}


def test_opencv_failure_is_logged_with_the_pair(monkeypatch, caplog, point_scene,
                                                pinhole_camera):
    import cv2

    names, _, kps, matches = point_scene(n_images=3, n_points=100)
    cams = {n: pinhole_camera() for n in names}
    real = cv2.findFundamentalMat

    def failing(*args, **kwargs):
        raise cv2.error("OpenCV: (-215:Assertion failed) !model.empty()")

    monkeypatch.setattr(cv2, "findFundamentalMat", failing)
    with caplog.at_level("INFO", logger="sadnet_sfm"):
        tvgs = estimate_two_view_geometries(cams, kps, matches, num_workers=2)
    assert tvgs == {}
    text = caplog.text
    for a, b in matches:
        assert f"('{a}', '{b}') not verified, OpenCV failed on its 100 matches" in text
    monkeypatch.undo()
    assert cv2.findFundamentalMat is real
    assert len(estimate_two_view_geometries(cams, kps, matches)) == len(matches)


def test_sift_reconstruct_of_the_demo_scene_registers_all_views(tmp_path):
    """Its pair 0009 / 0012 is the OpenCV assertion above (once a crash of reconstruct)."""
    from sadnet_sfm.scenes.synthetic import render_scene, scene_config, write_scene
    from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct

    scene = write_scene(render_scene(scene_config(num_views=16)), tmp_path / "scene")
    conf = ReconstructConfig(matcher="sift", mapping=MappingConfig(num_threads=1),
                             num_workers=2)
    report = reconstruct(scene / "images", scene / "masks", tmp_path / "out", conf)
    assert report.num_registered == 16
    assert report.num_points3d > 300
