"""Export (PLY / GLB / COLMAP model) and the report of a reconstruction."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from sadnet_sfm.sfm.export import export_points, write_model
from sadnet_sfm.sfm.report import (
    Report,
    load_report,
    object_fraction,
    report_from_reconstruction,
)

W, H = 10, 8


def hand_built_reconstruction(
    points_xy: list[list[tuple[float, float]]],
) -> pycolmap.Reconstruction:
    """Two registered images; point k is seen at points_xy[k][i] (COLMAP coords) in image i."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[10, 10, 5, 4], camera_id=1)
    rec.add_camera(cam)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(cam.sensor_id)
    rec.add_rig(rig)
    for i in (1, 2):
        fr = pycolmap.Frame(frame_id=i, rig_id=1)
        fr.add_data_id(pycolmap.data_t(cam.sensor_id, i))
        fr.rig_from_world = pycolmap.Rigid3d()
        rec.add_frame(fr)
        im = pycolmap.Image(name=f"{i}.png", camera_id=1, image_id=i, frame_id=i)
        im.points2D = pycolmap.Point2DList(
            [pycolmap.Point2D(np.array(p[i - 1], dtype=np.float64)) for p in points_xy]
        )
        rec.add_image(im)
        rec.register_frame(i)
    rng = np.random.default_rng(0)
    for k in range(len(points_xy)):
        t = pycolmap.Track()
        t.add_element(1, k)
        t.add_element(2, k)
        rec.add_point3D(rng.normal(size=3) + [0, 0, 5], t, np.array([255, k % 256, 0], np.uint8))
    return rec


def test_object_fraction_uses_floor_of_colmap_coords():
    mask = np.zeros((H, W), bool)
    mask[2:4, 2:4] = True  # pixels (col, row) in {2, 3}^2
    masks = {"1.png": mask, "2.png": mask}
    rec = hand_built_reconstruction(
        [
            [(2.0, 2.0), (3.99, 3.99)],  # inside in both (floor -> 2 / 3)
            [(2.5, 2.5), (4.0, 3.0)],  # x = 4.0 -> col 4: outside in image 2
            [(1.99, 2.5), (2.5, 2.5)],  # col 1 in image 1: outside
            [(3.5, 3.5), (3.5, 3.5)],  # inside
        ]
    )
    assert object_fraction(rec, masks) == pytest.approx(0.5)
    # images without a mask are ignored
    assert object_fraction(rec, {"1.png": mask}) == pytest.approx(0.75)
    rep = report_from_reconstruction(rec, 3, {"map": 1.0, "export": 0.5}, masks, method="x")
    assert rep.object_fraction == pytest.approx(0.5)
    assert rep.num_images == 3 and rep.num_registered == 2 and rep.num_points3d == 4
    assert rep.mean_track_length == pytest.approx(2.0)
    assert rep.timings_s["total"] == pytest.approx(1.5)
    assert report_from_reconstruction(rec, 2, {}, None).object_fraction is None


def test_report_json_round_trip(tmp_path):
    rep = Report(4, 3, 100, 0.5, 3.2, None, {"total": 2.0}, 1, "hdm", {"a": np.float32(1.5)})
    path = rep.to_json(tmp_path / "report.json")
    assert json.loads(path.read_text())["extra"]["a"] == 1.5
    back = load_report(path)
    assert back.num_points3d == 100 and back.object_fraction is None and back.extra == {"a": 1.5}
    with pytest.raises(FileNotFoundError):
        load_report(tmp_path / "none.json")


def test_export_ply_glb_and_model(tmp_path):
    import open3d as o3d
    import trimesh

    pts = [[(1.0, 1.0), (1.0, 1.0)]] * 50
    rec = hand_built_reconstruction(pts)
    info = export_points(rec, tmp_path)
    assert info["num_points"] == 50 and info["num_removed"] == 0
    pcd = o3d.io.read_point_cloud(str(info["ply"]))
    assert len(pcd.points) == 50 and pcd.has_colors()
    assert np.allclose(np.asarray(pcd.colors)[:, 0], 1.0)
    scene = trimesh.load(info["glb"])
    geoms = list(scene.geometry.values())
    assert len(geoms) == 1 and len(geoms[0].vertices) == 50

    # one far outlier is removed by the statistical filter
    far = rec.add_point3D(np.array([1e3, 1e3, 1e3]), pycolmap.Track(), np.zeros(3, np.uint8))
    assert far in rec.points3D
    info = export_points(rec, tmp_path / "clean", remove_outliers=True, nb_neighbors=10)
    assert info["num_removed"] >= 1 and info["num_points"] >= 45

    d = write_model(rec, tmp_path / "sparse" / "0")
    back = pycolmap.Reconstruction(d)
    assert back.num_points3D() == 51 and back.num_reg_images() == 2


def test_export_empty_reconstruction(tmp_path):
    info = export_points(pycolmap.Reconstruction(), tmp_path)
    assert info["num_points"] == 0 and info["ply"].is_file() and info["glb"] is None
    assert "element vertex 0" in info["ply"].read_text()
