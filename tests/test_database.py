"""COLMAP database round trip, our verification, and mapping on a synthetic scene."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from sadnet_sfm.matching.pairs import pairs_exhaustive, write_pairs_txt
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

W, H, F = 640, 480, 500.0


def _camera() -> pycolmap.Camera:
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])
    cam.has_prior_focal_length = True
    return cam


def _look_at(centre: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``centre`` looking at the origin (y down)."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def synthetic_scene(n_images: int = 6, n_points: int = 400, seed: int = 0):
    """Random points in a unit cube seen by cameras on an arc; exact projections.

    Returns (names, centres (N, 3), keypoints name -> (P, 2) ours, matches pair -> (K, 2)).
    Keypoint order is shuffled per image so that matches are not the identity.
    """
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1.0, 1.0, size=(n_points, 3))
    names, centres, keypoints, order = [], [], {}, {}
    for i in range(n_images):
        ang = np.deg2rad(-40.0 + 80.0 * i / (n_images - 1))
        c = np.array([4.0 * np.sin(ang), -0.5 + 0.2 * i / n_images, -4.0 * np.cos(ang)])
        R = _look_at(c)
        pc = (pts - c) @ R.T
        uv = F * pc[:, :2] / pc[:, 2:3] + np.array([W / 2, H / 2])  # COLMAP pixels
        assert np.all(pc[:, 2] > 0) and np.all((uv > 0) & (uv < [W, H]))
        perm = rng.permutation(n_points)
        name = f"img_{i:02d}.png"
        names.append(name)
        centres.append(c)
        keypoints[name] = (uv[perm] - 0.5).astype(np.float32)  # ours: centres at integers
        order[name] = np.argsort(perm)  # point index -> keypoint index
    matches = {
        (a, b): np.stack([order[a], order[b]], axis=1).astype(np.int64)
        for a, b in pairs_exhaustive(names)
    }
    return names, np.array(centres), keypoints, matches


def test_round_trip_shifts_keypoints_by_half_pixel(tmp_path):
    names, _, kps, matches = synthetic_scene(n_images=3, n_points=50)
    cams = [(n, _camera()) for n in names]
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


def test_write_database_rejects_bad_input(tmp_path):
    names, _, kps, matches = synthetic_scene(n_images=2, n_points=20)
    cams = [(n, _camera()) for n in names]
    bad = {names[0]: kps[names[0]][:, :1], names[1]: kps[names[1]]}
    with pytest.raises(ValueError, match="must be \\(N, 2\\)"):
        write_database(tmp_path / "a.db", cams, bad, matches)
    bad_m = {(names[0], names[1]): np.array([[0, 999]])}
    with pytest.raises(ValueError, match="out of range"):
        write_database(tmp_path / "b.db", cams, kps, bad_m)


def test_our_verification_rejects_outliers():
    names, _, kps, matches = synthetic_scene(n_images=2, n_points=200)
    m = matches[(names[0], names[1])].copy()
    rng = np.random.default_rng(1)
    m[:40, 1] = rng.permutation(m[:40, 1])  # ~40 wrong matches
    wrong = m[:, 1] != matches[(names[0], names[1])][:, 1]
    for cam in (_camera(), None):
        c = cam if cam is not None else _camera()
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


def _sim3_centre_error(rec: pycolmap.Reconstruction, names, centres) -> float:
    by_name = {im.name: im for im in rec.images.values()}
    est = np.array([by_name[n].projection_center() for n in names])
    sim = pycolmap.estimate_sim3d(est, centres)
    aligned = np.array([sim * p for p in est])
    scale = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    return float(np.abs(aligned - centres).max() / scale)


@pytest.mark.parametrize(
    "verification,mapper", [("ours", "incremental"), ("colmap", "incremental"), ("ours", "global")]
)
def test_mapping_recovers_synthetic_cameras(tmp_path, verification, mapper):
    names, centres, kps, matches = synthetic_scene()
    cams = {n: _camera() for n in names}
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
    assert _sim3_centre_error(rec, names, centres) < 1e-3
    assert (tmp_path / "sparse" / "0" / "images.bin").is_file()


def test_mapping_without_geometry_raises(tmp_path):
    names, _, kps, matches = synthetic_scene(n_images=3, n_points=50)
    db_path = tmp_path / "database.db"
    write_database(db_path, [(n, _camera()) for n in names], kps, matches)
    (tmp_path / "images").mkdir()
    with pytest.raises(RuntimeError, match="no model"):
        run_mapping(db_path, tmp_path / "images", tmp_path / "out")
