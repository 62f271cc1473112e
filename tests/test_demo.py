"""End to end: the built-in demo (object-only SfM vs COLMAP full-scene SIFT) and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sadnet_sfm.cli import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out), "--overwrite"]) == 0
    return out


def test_demo_object_only_beats_full_scene(demo_dir: Path) -> None:
    """The issue's targets: every view registered, object points only, accurate surface
    and poses; COLMAP's full-scene SIFT reconstruction is dominated by the room."""
    report = json.loads((demo_dir / "report.json").read_text())
    obj, base = report["object"], report["baseline"]
    n = report["scene"]["num_views"]
    assert obj["num_images"] == n and obj["num_registered"] == n
    assert obj["object_fraction"] >= 0.98
    assert obj["surface_error_rel_median"] <= 0.005
    assert obj["pose_error"]["rotation_deg_median"] <= 0.3
    assert obj["pose_error"]["num_compared"] == n
    assert base["object_fraction"] < 0.5
    assert base["num_registered"] == n  # the scene is fair: SIFT works on the room
    for key in ("num_points3d", "mean_reprojection_error_px", "mean_track_length"):
        assert obj[key] > 0
    assert obj["timings_s"]["total"] > 0


def test_demo_outputs(demo_dir: Path) -> None:
    import open3d as o3d
    import pycolmap
    import trimesh

    table = (demo_dir / "comparison.md").read_text()
    assert "| object fraction |" in table and "baseline" in table
    assert "| pose AUC@2deg" in table and "| relative rotation error median" in table
    page = (demo_dir / "object" / "viewer.html").read_text()
    assert "plotly" in page.lower() and "baseline" in page.lower()
    obj = demo_dir / "object"
    rec = pycolmap.Reconstruction(str(obj / "sparse" / "0"))
    report = json.loads((obj / "report.json").read_text())
    assert rec.num_reg_images() == report["num_registered"]
    assert rec.num_points3D() == report["num_points3d"]
    pcd = o3d.io.read_point_cloud(str(obj / "points.ply"))
    assert len(pcd.points) == rec.num_points3D()
    glb = trimesh.load(obj / "points.glb")
    verts = np.concatenate([g.vertices for g in glb.geometry.values()])
    assert len(verts) == rec.num_points3D()
    conf = json.loads((obj / "config.json").read_text())
    assert conf["matcher"] == "hdm" and "hdm" in conf["matching"]


def test_reconstruct_refuses_non_empty_out(demo_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    scene = demo_dir / "scene"
    code = main(["reconstruct", str(scene / "images"), "--masks", str(scene / "masks"),
                 "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--overwrite" in err
    assert (out / "keep.txt").read_text() == "user data"


def test_reconstruct_missing_mask_names_the_file(demo_dir: Path, tmp_path: Path, capsys) -> None:
    scene = demo_dir / "scene"
    images = tmp_path / "images"
    images.mkdir()
    for name in sorted(p.name for p in (scene / "images").iterdir())[:3]:
        (images / name).write_bytes((scene / "images" / name).read_bytes())
    masks = tmp_path / "masks"
    masks.mkdir()
    code = main(["reconstruct", str(images), "--masks", str(masks), "--out",
                 str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert "0000.png" in err


def test_evaluate_command_adds_pose_error(demo_dir: Path, capsys) -> None:
    scene = demo_dir / "scene"
    code = main(["evaluate", str(demo_dir / "baseline"), "--reference",
                 str(scene / "reference.json"), "--masks", str(scene / "masks")])
    assert code == 0
    report = json.loads((demo_dir / "baseline" / "report.json").read_text())
    for key in ("rotation_deg_median", "rotation_deg_max", "center_rel_median",
                "relative_rotation_deg_median", "relative_translation_deg_median",
                "pose_auc_2deg", "rotation_deg_median_center_aligned"):
        assert np.isfinite(report["pose_error"][key]), key
    assert 0.0 <= report["pose_error"]["pose_auc_2deg"] <= 1.0
    assert report["object_fraction"] < 0.5
