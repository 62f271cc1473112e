"""COLMAP SIFT baseline on a tiny rendered scene (no data needed).

The scene: a concave cube corner (faces x = 0, y = 0, z = 0 of [0, 2]^3) with a random
multi-scale texture, ray-cast into pinhole cameras placed around the (1, 1, 1) diagonal
(the ``corner_scene`` fixture of tests/conftest.py, also used by the pipeline tests).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def test_colmap_sift_baseline(tmp_path, corner_scene, centre_error):
    import pycolmap

    from sadnet_sfm.sfm.baseline import run_colmap_sift
    from sadnet_sfm.sfm.report import load_report

    scene = corner_scene(tmp_path / "scene")
    out = tmp_path / "out"
    rep = run_colmap_sift(scene["images"], out, scene["masks"], num_threads=2)
    for f in ("database.db", "sparse/0/images.bin", "points.ply", "points.glb",
              "report.json", "config.json"):
        assert (out / f).is_file(), f
    assert rep.num_registered == 6 and rep.num_points3d > 100
    assert rep.object_fraction is not None and rep.object_fraction > 0.95
    assert rep.mean_reprojection_error_px < 1.0
    assert set(rep.timings_s) >= {"extract", "match", "mapping", "export", "total"}
    assert load_report(out / "report.json").num_points3d == rep.num_points3d
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    assert centre_error(rec, scene["names"], scene["centres"]) < 2e-2
    with pytest.raises(FileExistsError, match="overwrite"):
        run_colmap_sift(scene["images"], out)


def test_colmap_sift_baseline_applies_masks(tmp_path, corner_scene):
    """Masks named <stem>.png (not COLMAP's <name>.png) restrict SIFT to the mask."""
    import pycolmap

    from sadnet_sfm.sfm.baseline import run_colmap_sift

    scene = corner_scene(tmp_path / "scene", n_images=3, masks=False)
    masks_dir = tmp_path / "half_masks"
    masks_dir.mkdir()
    half = np.zeros((240, 320), np.uint8)
    half[:, :160] = 255
    for n in scene["names"]:
        Image.fromarray(half).save(masks_dir / (Path(n).stem + ".png"))
    out = tmp_path / "out"
    rep = run_colmap_sift(scene["images"], out, masks_dir, num_threads=2)
    with pycolmap.Database.open(out / "database.db") as db:
        for im in db.read_all_images():
            kps = np.asarray(db.read_keypoints(im.image_id))[:, :2]
            assert len(kps) > 20
            assert np.all(np.floor(kps[:, 0]) < 160), im.name
    assert rep.num_images == 3
