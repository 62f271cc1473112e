"""Object-only SfM on the shared real sets (lego, fox), against the issue's targets.

Slow (several minutes each); skipped without ../shared/data. Targets not reached yet are
``xfail(strict=True)`` with the measured figure in the reason, so that a fix shows up as an
unexpected pass and the expectation is updated.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datasets.multiview import multiview_root, prepare_fox, prepare_lego, reference_intrinsics
from sadnet_sfm.sfm.baseline import run_colmap_sift
from sadnet_sfm.sfm.evaluate import evaluate_output
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct

pytestmark = pytest.mark.slow


def _run(images: Path, masks: Path, reference: Path, out: Path,
         conf: ReconstructConfig | None = None) -> dict:
    reconstruct(images, masks, out, conf, overwrite=True)
    evaluate_output(out, reference, masks_dir=masks)
    return json.loads((out / "report.json").read_text())


def _prepared(name: str, prepare, tmp_path_factory: pytest.TempPathFactory):
    """(prepared set, temporary folder) of a shared multi-view set; skips when absent."""
    root = multiview_root(name)
    if root is None:
        pytest.skip(f"../shared/data/multiview/{name} is absent (shared evaluation data)")
    tmp = tmp_path_factory.mktemp(name)
    return prepare(root, tmp / "data"), tmp


@pytest.fixture(scope="module")
def lego(tmp_path_factory: pytest.TempPathFactory) -> dict:
    data, tmp = _prepared("lego", prepare_lego, tmp_path_factory)
    # One mapper thread: a repeatable run. The multi-threaded mapper (the default) is not
    # bit-repeatable, and on lego about one full run in three under load ends with 14
    # cameras still mirrored (a re-mapping round of the silhouette check stays at 36
    # consistent cameras, twice); BENCHMARKS.md has those figures.
    conf = ReconstructConfig(mapping=MappingConfig(num_threads=1))
    return _run(data.images_dir, data.masks_dir, data.reference, tmp / "ours", conf)


@pytest.fixture(scope="module")
def fox(tmp_path_factory: pytest.TempPathFactory) -> dict:
    data, tmp = _prepared("fox", prepare_fox, tmp_path_factory)
    # transforms.json gives the cameras' OPENCV intrinsics: both runs get them (a user with
    # calibrated cameras); without them every method is ~0.6 deg off this reference, whose
    # principal point is 14.6 px off the image centre.
    model, params = reference_intrinsics(data.reference)
    conf = ReconstructConfig(intrinsics={"model": model, "params": params})
    ours = _run(data.images_dir, data.masks_dir, data.reference, tmp / "ours", conf)
    run_colmap_sift(data.images_dir, tmp / "colmap_masked", masks_dir=data.masks_dir,
                    camera_model=model, camera_params=params)
    evaluate_output(tmp / "colmap_masked", data.reference, masks_dir=data.masks_dir)
    masked = json.loads((tmp / "colmap_masked" / "report.json").read_text())
    return {"ours": ours, "colmap_masked": masked, "data": data, "conf": conf,
            "database": tmp / "ours" / "database.db"}


def test_lego_registers_every_view_on_the_object(lego: dict) -> None:
    assert lego["num_registered"] == lego["num_images"] == 50
    assert lego["object_fraction"] >= 0.98
    assert lego["num_points3d"] > 3000


def test_lego_every_camera_right(lego: dict) -> None:
    # Without the silhouette model check (sfm/check/) 23 of 50 cameras were placed
    # on the mirrored side (rotation errors ~180 deg). With it and the robust final BA,
    # three full runs: median 0.170-0.190 deg, max 0.546-0.674 deg (before the robust BA the
    # max was 0.84-1.18 over 7 runs; multi-threaded BA is not bit-repeatable). After the
    # rotation-aware alignment: --orientation upright 0.138 / 0.339 deg, relative rotation
    # 0.200 deg; --orientation auto (the default: pair frames) 0.102 / 0.230, 0.153.
    assert lego["extra"]["silhouette_check"]["misplaced"] == []
    assert lego["pose_error"]["num_compared"] == 50
    assert lego["pose_error"]["rotation_deg_max"] <= 1.0
    assert lego["pose_error"]["rotation_deg_median"] <= 0.3


def test_fox_object_only_beats_masked_colmap(fox: dict) -> None:
    ours, masked = fox["ours"], fox["colmap_masked"]
    assert ours["num_registered"] == ours["num_images"] == 50
    assert ours["object_fraction"] >= 0.98
    object_points = ours["object_fraction"] * ours["num_points3d"]
    assert object_points >= 2 * masked["num_points3d"]
    # Measured with the true intrinsics against transforms.json (one loaded-machine run,
    # BENCHMARKS.md): rotation-aware median / max 0.293 / 0.973 deg (centre-only aligned
    # 0.318 / 1.04; earlier runs 0.266-0.273), relative rotation median 0.439 deg, pose
    # AUC@2deg 0.730. COLMAP masked SIFT, same intrinsics: 37/50 registered, 0.171 / 0.655,
    # relative 0.281, AUC@2deg 0.418 (its 13 unregistered cameras' pairs count as failed).
    assert ours["pose_error"]["rotation_deg_median"] <= 0.5
    assert ours["pose_error"]["num_compared"] == 50
    assert ours["pose_error"]["pose_auc_2deg"] > masked["pose_error"]["pose_auc_2deg"]


@pytest.mark.xfail(strict=True, reason="issue 2: fox median rotation error after the "
                   "rotation-aware alignment 0.293 deg (relative rotation 0.439) against "
                   "transforms.json with the true intrinsics. The reference is a full-scene "
                   "COLMAP model (COLMAP full-scene SIFT: 0.019, relative 0.027); masked "
                   "COLMAP SIFT is 0.171 / 0.281 on its 37 cameras (ours on those 37: "
                   "0.244 / 0.334); for both object-only runs the relative rotation error "
                   "grows with the baseline (a smooth deformation of the camera set, not "
                   "per-camera noise), and our observations fit our poses better than the "
                   "reference's under five losses (pipelines/diagnose_pose_bias.py, "
                   "BENCHMARKS.md). --pose-refine sift (off by default: it costs a third "
                   "of the run) reaches 0.232 on all 50 and 0.148 on masked SIFT's 37 "
                   "cameras (masked SIFT 0.168)")
def test_fox_rotation_target(fox: dict) -> None:
    assert fox["ours"]["pose_error"]["rotation_deg_median"] <= 0.2


def test_fox_pose_refinement_beats_masked_colmap_on_its_cameras(fox: dict,
                                                                 tmp_path: Path) -> None:
    """Issue 13's fox target with ``--pose-refine sift``: on the cameras masked COLMAP SIFT
    registers, our rotation median is no worse than its, and every view stays registered
    (measured 0.148 vs 0.168 deg on its 37 cameras; without the refinement 0.285)."""
    import dataclasses
    import shutil

    import cv2  # noqa: F401  (before pycolmap)
    import pycolmap

    from sadnet_sfm.io.masks import load_masks
    from sadnet_sfm.io.reference import load_reference
    from sadnet_sfm.sfm.config import mapping_options
    from sadnet_sfm.sfm.evaluate import pose_error
    from sadnet_sfm.sfm.pose_refine import PoseRefineConfig, refine_with_sift

    data, ours_dir = fox["data"], fox["database"].parent
    masked_dir = ours_dir.parent / "colmap_masked"
    ref = load_reference(data.reference)
    masked = pycolmap.Reconstruction(masked_dir / "sparse" / "0")
    keep = {im.name for im in masked.images.values() if im.has_pose}
    sub = dataclasses.replace(ref, cameras={n: c for n, c in ref.cameras.items() if n in keep})
    names = sorted(ref.cameras)
    masks, _ = load_masks(data.images_dir, data.masks_dir, names)
    shutil.copy(ours_dir / "database_verified.db", tmp_path / "db.db")
    rec = pycolmap.Reconstruction(ours_dir / "sparse" / "0")
    refined, info = refine_with_sift(rec, tmp_path / "db.db", data.images_dir, masks,
                                     PoseRefineConfig(method="sift"),
                                     mapping_options(fox["conf"]))
    assert refined.num_reg_images() == 50
    assert info["mean_sift_keypoints"] > 1500  # contrast 0.02 on the fur (0.04: ~600)
    ours_sub, masked_sub = pose_error(refined, sub), pose_error(masked, sub)
    assert ours_sub["num_compared"] == masked_sub["num_compared"] == len(keep) >= 30
    assert ours_sub["rotation_deg_median"] <= masked_sub["rotation_deg_median"]
    assert (pose_error(refined, ref)["relative_rotation_deg_median"]
            < fox["ours"]["pose_error"]["relative_rotation_deg_median"])


def test_fox_global_mapper_places_every_camera(fox: dict, tmp_path: Path) -> None:
    # GLOMAP (mapping only, from the database of the incremental run above) put fox's
    # near-duplicate views 0073 / 0074 and 0089 52 deg off, which the silhouettes do not
    # see; the support check (ModelCheckConfig.recheck_support) re-registers the cameras
    # most of whose pairs do not fit them. Measured: 50/50, 0.383 / 1.20-1.23 deg.
    import shutil

    from sadnet_sfm.io.masks import load_masks
    from sadnet_sfm.io.reference import load_reference
    from sadnet_sfm.sfm.check import map_with_silhouette_check
    from sadnet_sfm.sfm.config import mapping_options
    from sadnet_sfm.sfm.evaluate import pose_error

    data = fox["data"]
    shutil.copy(fox["database"], tmp_path / "database.db")
    names = sorted(p.name for p in data.images_dir.iterdir())
    masks, _ = load_masks(data.images_dir, data.masks_dir, names)
    recs, info = map_with_silhouette_check(tmp_path / "database.db", data.images_dir, tmp_path,
                                           masks, "global", mapping_options(fox["conf"]))
    err = pose_error(recs[0], load_reference(data.reference))
    assert recs[0].num_reg_images() == 50, info
    assert err["num_compared"] == 50
    assert err["rotation_deg_max"] <= 10.0, (err["rotation_deg_max"], info)
    assert err["rotation_deg_median"] <= 0.6
