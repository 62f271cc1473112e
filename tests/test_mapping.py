"""Mapping options and starting the incremental mapper from an existing model
(``point_database`` and the other fixtures: tests/conftest.py)."""

from __future__ import annotations

import dataclasses

import pycolmap
import pytest

from sadnet_sfm.sfm.database import (
    VerificationConfig,
    estimate_two_view_geometries,
    write_database,
    write_two_view_geometries,
)
from sadnet_sfm.sfm.mapping import MappingConfig, incremental_options, run_mapping_models

CONF = MappingConfig(ba_refine_focal_length=False, ba_refine_extra_params=False)


def test_incremental_options_global_ba_tolerance():
    assert incremental_options(CONF, "img").ba_global_function_tolerance == 0.0
    loose = MappingConfig(ba_global_function_tolerance=1e-4)
    assert incremental_options(loose, "img").ba_global_function_tolerance == pytest.approx(1e-4)


def test_mapping_from_input_model_registers_the_rest(tmp_path, point_database, centre_error):
    db_path, names, centres = point_database(tmp_path)
    rec = run_mapping_models(db_path, tmp_path / "images", tmp_path / "a", options=CONF)[0]
    assert rec.num_reg_images() == len(names)
    start = pycolmap.Reconstruction(rec)
    dropped = [im for im in rec.images.values() if im.name in names[-2:]]
    for im in dropped:
        start.deregister_frame(im.frame_id)
    assert start.num_reg_images() == len(names) - 2
    kept_pose = {im.name: im.cam_from_world().matrix() for im in start.images.values()
                 if im.has_pose}
    recs = run_mapping_models(db_path, tmp_path / "images", tmp_path / "b", options=CONF,
                              input_model=start)
    new = recs[0]
    assert new.num_reg_images() == len(names)
    assert centre_error(new, names, centres) < 1e-3
    # the start model's frame is kept (up to the BA's refinement), not re-initialised
    by_name = {im.name: im for im in new.images.values()}
    n = next(iter(kept_pose))
    assert abs(by_name[n].cam_from_world().matrix() - kept_pose[n]).max() < 1e-3
    assert not (tmp_path / "b" / ".mapping_tmp").exists()


def test_input_model_needs_incremental(tmp_path, point_database):
    db_path, _, _ = point_database(tmp_path, n_images=3)
    with pytest.raises(ValueError, match="incremental"):
        run_mapping_models(db_path, tmp_path / "images", tmp_path / "o", "global", CONF,
                           pycolmap.Reconstruction())


def test_robust_final_ba_resists_a_gross_observation(tmp_path, point_database, centre_error):
    from sadnet_sfm.sfm.mapping import final_bundle_adjustment

    db_path, names, centres = point_database(tmp_path)
    rec = run_mapping_models(db_path, tmp_path / "images", tmp_path / "a", options=CONF)[0]
    # move one observation of 20% of the points by 30 px (wrong matches kept in the tracks)
    ids = sorted(rec.point3D_ids())[::5]
    for pid in ids:
        el = rec.points3D[pid].track.elements[0]
        p2 = rec.images[el.image_id].points2D[el.point2D_idx]
        p2.xy = p2.xy + 30.0
    errors = {}
    for loss in ("trivial", "cauchy"):
        r = pycolmap.Reconstruction(rec)
        final_bundle_adjustment(r, MappingConfig(ba_refine_focal_length=False,
                                                 ba_refine_extra_params=False,
                                                 final_ba_loss=loss, final_filter_rel=0.0))
        errors[loss] = centre_error(r, names, centres)
    assert errors["trivial"] > 1e-3  # the corrupted observations do pull a squared loss
    assert errors["cauchy"] < 0.5 * errors["trivial"], errors
    with pytest.raises(ValueError, match="final_ba_loss"):
        MappingConfig(final_ba_loss="l2")


def _corrupted_model(point_database, tmp_path, every: int = 5, offset: float = 30.0):
    """A mapped synthetic model with one observation of every ``every``-th point moved."""
    db_path, names, centres = point_database(tmp_path)
    rec = run_mapping_models(db_path, tmp_path / "images", tmp_path / "a", options=CONF)[0]
    ids = sorted(rec.point3D_ids())[::every]
    moved = []
    for pid in ids:
        el = rec.points3D[pid].track.elements[0]
        p2 = rec.images[el.image_id].points2D[el.point2D_idx]
        p2.xy = p2.xy + offset
        moved.append((el.image_id, el.point2D_idx))
    return rec, moved, names, centres


def test_filter_observations_removes_the_gross_ones(tmp_path, point_database):
    from sadnet_sfm.sfm.mapping import filter_observations, reprojection_errors

    rec, moved, _, _ = _corrupted_model(point_database, tmp_path)
    n_obs = rec.compute_num_observations()
    removed = filter_observations(rec, 10.0, min_obs_per_image=0)
    # each moved observation goes; a track of two then loses its point (two observations)
    assert all(not rec.images[i].points2D[k].has_point3D() for i, k in moved)
    assert len(moved) <= removed <= 2 * len(moved)
    assert rec.compute_num_observations() <= n_obs - removed
    worst = max(float(e.max()) for e, _ in reprojection_errors(rec).values())
    assert worst <= 10.0


def test_filter_observations_keeps_a_minimum_per_image(tmp_path, point_database):
    from sadnet_sfm.sfm.mapping import filter_observations, reprojection_errors

    rec, _, _, _ = _corrupted_model(point_database, tmp_path, every=2)
    counts = {i: len(e) for i, (e, _) in reprojection_errors(rec).items()}
    bad = {i: int((e > 10.0).sum()) for i, (e, _) in reprojection_errors(rec).items()}
    n_obs = rec.compute_num_observations()
    # floor = every image's count: nothing may go
    assert filter_observations(pycolmap.Reconstruction(rec), 10.0, max(counts.values())) == 0
    # floor one below an image's count: that image loses only its single worst observation
    i = max(bad, key=bad.get)
    assert bad[i] >= 2
    r = pycolmap.Reconstruction(rec)
    floor = counts[i] - 1
    filter_observations(r, 10.0, floor)
    err, _ = reprojection_errors(r)[i]
    assert int((err > 10.0).sum()) == bad[i] - 1 or len(err) < floor  # partners may go too
    assert r.compute_num_observations() < n_obs
    with pytest.raises(ValueError, match="final_filter_rel"):
        MappingConfig(final_filter_rel=-1.0)


def test_final_filter_frees_a_squared_loss_from_gross_observations(tmp_path, point_database,
                                                                   centre_error):
    from sadnet_sfm.sfm.mapping import final_bundle_adjustment

    rec, _, names, centres = _corrupted_model(point_database, tmp_path)
    errors = {}
    for rel in (0.0, 2.0):
        r = pycolmap.Reconstruction(rec)
        final_bundle_adjustment(r, MappingConfig(ba_refine_focal_length=False,
                                                 ba_refine_extra_params=False,
                                                 final_ba_loss="trivial", final_filter_rel=rel))
        errors[rel] = centre_error(r, names, centres)
    assert errors[0.0] > 1e-3
    assert errors[2.0] < 0.2 * errors[0.0], errors


def test_retriangulate_rebuilds_tracks_from_the_database(tmp_path, point_database, centre_error):
    from sadnet_sfm.sfm.mapping import retriangulate

    db_path, names, centres = point_database(tmp_path)
    conf = dataclasses.replace(CONF, final_retriangulate=False)
    rec = run_mapping_models(db_path, tmp_path / "images", tmp_path / "a", options=conf)[0]
    # drop half of the points: the triangulator must build them again from the matches
    n = rec.num_points3D()
    for pid in sorted(rec.point3D_ids())[::2]:
        rec.delete_point3D(pid)
    assert rec.num_points3D() < 0.6 * n
    new = retriangulate(rec, db_path, dataclasses.replace(conf, final_filter_rel=0.0),
                        tmp_path / "images")
    assert new.num_points3D() > 0.9 * n
    assert new.num_reg_images() == rec.num_reg_images()
    assert centre_error(new, names, centres) < 0.05


def test_global_mapping_keeps_the_verified_geometries_and_retriangulates(
        tmp_path, point_scene, pinhole_camera, centre_error):
    from sadnet_sfm.sfm.database import read_database

    names, centres, kps, matches = point_scene(n_images=6)
    cams = {n: pinhole_camera() for n in names}
    db_path = tmp_path / "database.db"
    write_database(db_path, [(n, cams[n]) for n in names], kps, matches, shared_camera=True)
    write_two_view_geometries(db_path, estimate_two_view_geometries(cams, kps, matches,
                                                                    VerificationConfig()))
    with pycolmap.Database.open(db_path) as db:  # no focal prior: the view graph is calibrated
        for cam in db.read_all_cameras():
            cam.has_prior_focal_length = False
            db.update_camera(cam)
    (tmp_path / "images").mkdir()

    def geometries():
        return {p: (int(g.config), len(g.inlier_matches))
                for p, g in read_database(db_path).two_view_geometries.items()}

    before = geometries()
    conf = MappingConfig()  # no focal prior: the focal length is refined
    plain = run_mapping_models(db_path, tmp_path / "images", tmp_path / "a", "global",
                               dataclasses.replace(conf, global_retriangulate=False))[0]
    assert geometries() == before  # GLOMAP read a calibrated copy
    recs = run_mapping_models(db_path, tmp_path / "images", tmp_path / "b", "global", conf)
    assert geometries() == before
    rec = recs[0]
    assert rec.num_reg_images() == len(names)
    assert centre_error(rec, names, centres) < 0.05
    # the re-triangulation from the verified matches keeps or adds points, never loses
    assert rec.num_points3D() >= plain.num_points3D()
    assert not (tmp_path / "b" / ".mapping_tmp").exists()
