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
