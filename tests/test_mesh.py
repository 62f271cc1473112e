"""`sadnet-sfm mesh`: visual hull + sparse points -> coloured mesh; `evaluate` adds the
mesh metrics. On the demo scene with its true cameras (16 views, 320x240)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sadnet_sfm.handoff.mesh import MeshConfig, mesh_reconstruction


@pytest.fixture(scope="module")
def meshed(tmp_path_factory, synthetic_run):
    run = synthetic_run(tmp_path_factory.mktemp("mesh"), num_views=16, width=320,
                        height=240, focal=260, surface_step=4)
    res = mesh_reconstruction(run["out"])
    return run, res


def test_mesh_files_with_vertex_colours(meshed):
    import open3d as o3d
    import trimesh

    run, res = meshed
    assert res.ply == run["out"] / "mesh.ply" and res.glb.is_file()
    mesh = o3d.io.read_triangle_mesh(str(res.ply))
    assert len(mesh.triangles) == res.num_triangles > 1000 and mesh.has_vertex_colors()
    colours = np.asarray(mesh.vertex_colors)
    assert colours.std(axis=0).min() > 0.05  # textured, not one grey
    glb = trimesh.load(res.glb)
    geom = list(glb.geometry.values())[0]
    assert len(geom.vertices) == res.num_vertices
    assert geom.visual.vertex_colors.shape == (res.num_vertices, 4)


def test_mesh_meets_the_issue_targets_and_evaluate_reports_them(meshed):
    from sadnet_sfm.sfm.evaluate import evaluate_output

    run, res = meshed
    metrics = evaluate_output(run["out"], run["root"] / "scene" / "reference.json")
    assert metrics["mesh_surface_error_rel_median"] <= 0.01
    assert metrics["mesh_completeness"] >= 0.9
    report = json.loads((run["out"] / "report.json").read_text())
    assert report["mesh_completeness"] == pytest.approx(metrics["mesh_completeness"])


def test_strict_carving_is_tighter_than_a_tolerant_one(meshed, tmp_path):
    from sadnet_sfm.handoff.export import load_masks, object_point_ids
    from sadnet_sfm.handoff.mesh import carve, load_views

    run, _ = meshed
    rec, masks = run["rec"], run["root"] / "scene" / "masks"
    views = load_views(rec, masks)
    pts = np.array([rec.points3D[i].xyz for i in object_point_ids(rec, load_masks(rec, masks))])
    strict = carve(views, pts, MeshConfig(resolution=48))
    loose = carve(views, pts, MeshConfig(resolution=48, max_outside_fraction=0.2))
    vol = lambda g: g.occupancy.sum() * g.step**3  # noqa: E731
    assert vol(strict) < vol(loose)
    # every true surface point is inside the strict hull (up to one voxel)
    from scipy import ndimage

    grown = ndimage.binary_dilation(strict.occupancy, iterations=1)
    idx = np.round(strict.to_index(run["surface"])).astype(int)
    ok = np.all((idx >= 0) & (idx < grown.shape), axis=1)
    assert ok.all() and grown[tuple(idx.T)].mean() > 0.99


def test_mesh_needs_masks(meshed, tmp_path):
    import shutil

    run, _ = meshed
    out = tmp_path / "nomask"
    shutil.copytree(run["out"] / "sparse", out / "sparse")
    with pytest.raises(ValueError, match="masks"):
        mesh_reconstruction(out, images_dir=run["root"] / "scene" / "images")


def test_cli_mesh(meshed, capsys):
    from sadnet_sfm.cli import main

    run, _ = meshed
    # the fixture's run already wrote OUT/mesh.ply: the CLI keeps it unless --overwrite
    assert main(["mesh", str(run["out"]), "--resolution", "64"]) == 2
    assert main(["mesh", str(run["out"]), "--resolution", "64", "--overwrite"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["vertices"] > 0
    assert json.loads((run["out"] / "report.json").read_text())["mesh"]["num_vertices"] > 0


def test_rendered_mesh_covers_the_mask(meshed):
    import open3d as o3d

    from sadnet_sfm.handoff.mesh import render_mesh

    run, res = meshed
    mesh = o3d.io.read_triangle_mesh(str(res.ply))
    rec = run["rec"]
    image = rec.images[sorted(rec.reg_image_ids())[0]]
    pose = image.cam_from_world()
    img = render_mesh(mesh, rec.cameras[image.camera_id], np.asarray(pose.rotation.matrix()),
                      np.asarray(pose.translation), background=(255, 0, 255))
    drawn = np.any(img != (255, 0, 255), axis=2)
    mask = run["masks"][image.name]
    iou = (drawn & mask).sum() / (drawn | mask).sum()
    assert iou > 0.9


def test_mesh_views_sheet_shows_photo_beside_the_mesh(meshed, tmp_path):
    """`mesh --pictures N`: N rows of (photo | mesh rendered by that camera); the mesh half
    covers the view's mask."""
    import cv2

    from sadnet_sfm.handoff.mesh import mesh_views

    run, _ = meshed
    path = mesh_views(run["out"], 2)
    sheet = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert sheet.shape == (2 * 240, 2 * 320, 3)
    rec = run["rec"]
    first = sorted(rec.images[i].name for i in rec.reg_image_ids())[0]
    drawn = np.any(sheet[:240, 320:] < 235, axis=2)  # white background, JPEG noise
    mask = run["masks"][first]
    assert (drawn & mask).sum() / (drawn | mask).sum() > 0.85
    with pytest.raises(FileNotFoundError, match="mesh.ply"):
        mesh_views(tmp_path, 2)
