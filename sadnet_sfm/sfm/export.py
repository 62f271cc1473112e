"""Export a sparse reconstruction: COLMAP model, coloured PLY (open3d) and GLB (trimesh)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

logger = logging.getLogger("sadnet_sfm")


def points_and_colors(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """float64 (P, 3) world points and uint8 (P, 3) RGB colours of ``rec``."""
    pts = rec.points3D
    if len(pts) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    xyz = np.array([p.xyz for p in pts.values()], dtype=np.float64)
    rgb = np.array([p.color for p in pts.values()], dtype=np.uint8).reshape(-1, 3)
    return xyz, rgb


def write_model(rec: pycolmap.Reconstruction, model_dir: str | Path) -> Path:
    """Write ``rec`` in COLMAP's binary format to ``model_dir`` (e.g. ``out/sparse/0``)."""
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(model_dir)
    return model_dir


def export_points(
    rec: pycolmap.Reconstruction,
    out_dir: str | Path,
    remove_outliers: bool = False,
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
) -> dict[str, Any]:
    """Write ``out_dir/points.ply`` (open3d, coloured) and ``out_dir/points.glb``.

    Args:
        remove_outliers: open3d statistical outlier removal (``nb_neighbors``,
            ``std_ratio``) before writing; the COLMAP model itself is not changed.

    Returns:
        {"ply": path, "glb": path (None when there is no point: trimesh cannot write an
        empty GLB), "num_points": exported, "num_removed": removed}.
    """
    import open3d as o3d
    import trimesh

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    xyz, rgb = points_and_colors(rec)
    n_in = len(xyz)
    if remove_outliers and n_in > nb_neighbors:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        _, keep = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
        keep = np.asarray(keep, dtype=np.int64)
        xyz, rgb = xyz[keep], rgb[keep]

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    ply = out_dir / "points.ply"
    if len(xyz) == 0:  # open3d refuses empty clouds; a header-only PLY is valid
        ply.write_text(
            "ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\n"
            "property double z\nproperty uchar red\nproperty uchar green\n"
            "property uchar blue\nend_header\n"
        )
    elif not o3d.io.write_point_cloud(str(ply), pcd, write_ascii=False):
        raise RuntimeError(f"open3d could not write {ply}")

    glb: Path | None = out_dir / "points.glb"
    if len(xyz):
        scene = trimesh.Scene()
        rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(trimesh.PointCloud(xyz, colors=rgba), geom_name="points")
        glb.write_bytes(scene.export(file_type="glb"))
    else:  # trimesh cannot export an empty scene
        logger.warning("no 3D points: %s not written", glb)
        glb = None
    logger.info("exported %d points (%d removed) to %s", len(xyz), n_in - len(xyz), out_dir)
    return {"ply": ply, "glb": glb, "num_points": len(xyz), "num_removed": n_in - len(xyz)}
