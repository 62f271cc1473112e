"""``sadnet-sfm mesh``: an object mesh on the CPU from the masks, the cameras and the
sparse points.

Stages (each a function below):

1. :func:`visual_hull`: a voxel grid over the object points' box, carved by the
   silhouettes: a voxel is removed when it projects (through the real camera model,
   distortion included) outside the (slightly dilated) mask of more than
   ``max_outside_fraction`` of the views that see it (the vote of
   :func:`sadnet_sfm.segment.multiview.carve_votes`, shared with ``segment``'s hull);
2. :func:`hull_samples`: points on the hull's surface (the 0.5 level of the smoothed
   occupancy) with outward normals (minus its gradient);
3. :func:`poisson_mesh`: screened Poisson (open3d) on the hull samples plus the object
   points (normals from the nearest hull sample); hull samples close to an object point
   give way to it, so the points refine the hull where they exist; the result is cut by
   the hull (vertices outside it removed) and low-density vertices dropped;
4. :func:`vertex_colours`: the mean colour of each vertex over the cameras that see it
   (ray-cast visibility, weighted by the viewing angle);
5. :func:`mesh_reconstruction`: the stages wired, writing ``OUT/mesh.ply`` and
   ``OUT/mesh.glb``.

:func:`mesh_metrics` compares a mesh with the true object surface (``evaluate``).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2  # before pycolmap (PNG writing)
import numpy as np
import pycolmap

from sadnet_sfm.segment.multiview import carve_votes, vote_keeps

logger = logging.getLogger("sadnet_sfm")


@dataclass(frozen=True)
class MeshConfig:
    """Options of :func:`mesh_reconstruction`.

    Attributes:
        resolution: voxels along the longest side of the carving box.
        coarse_margin: the coarse pass carves the object points' 1-99 % box grown by this
            share of its size on every side (the hull may extend past the points: parts no
            point covers; it is cut by this box where no view bounds it).
        mask_dilation_px: masks are dilated by this many pixels before carving (masks
            that cut into the object).
        max_outside_fraction: a voxel survives while it falls outside the masks of at
            most this share of the views that see it (floor; 0 = strict intersection:
            every tolerated view inflates the hull where few views bound it, so raise it
            only for masks that miss parts of the object in some views).
        min_views, min_view_fraction: voxels seen by fewer than max(min_views,
            min_view_fraction x the number of views) views are removed (space near one
            camera that few others see, e.g. in front of a close-up).
        point_radius_voxels: hull samples within this distance of an object point are
            replaced by the points.
        poisson_depth: octree depth of the Poisson reconstruction.
        density_quantile: vertices with a Poisson density below this quantile are removed
            (0: none; the hull cut bounds the surface, and trimming opens holes where the
            samples are sparse).
        hull_tolerance_voxels: vertices farther than this outside the hull are removed.
        refine_with_points: add the object points to the Poisson samples (False: the
            visual hull alone).
        trim_unseen: vertices that no camera sees and that are farther than this share of
            the object points' box diagonal from every object point are removed (the hull
            is unbounded where no view looks, e.g. behind a wall-mounted object); 0 = off,
            the default: surfaces no camera faces are often right (the demo's underside:
            completeness 0.960 untrimmed, 0.899 with 0.05).
    """

    resolution: int = 128
    coarse_margin: float = 0.5
    mask_dilation_px: int = 0
    max_outside_fraction: float = 0.0
    min_views: int = 3
    min_view_fraction: float = 0.2
    point_radius_voxels: float = 1.5
    poisson_depth: int = 8
    density_quantile: float = 0.0
    hull_tolerance_voxels: float = 1.0
    refine_with_points: bool = True
    trim_unseen: float = 0.0

    def __post_init__(self) -> None:
        if not 16 <= self.resolution <= 512:
            raise ValueError(f"resolution must be in [16, 512], got {self.resolution}")
        if not 0.0 <= self.max_outside_fraction < 0.5:
            raise ValueError(f"max_outside_fraction must be in [0, 0.5), got "
                             f"{self.max_outside_fraction}")


@dataclass
class Grid:
    """A voxel grid: ``origin`` (3,) of voxel (0, 0, 0)'s centre, ``step`` (voxel size),
    ``occupancy`` bool (Nx, Ny, Nz)."""

    origin: np.ndarray
    step: float
    occupancy: np.ndarray

    def centres(self, idx: np.ndarray) -> np.ndarray:
        """World coordinates (N, 3) of voxel indices (N, 3)."""
        return self.origin + idx * self.step

    def to_index(self, xyz: np.ndarray) -> np.ndarray:
        """Fractional voxel coordinates (N, 3) of world points."""
        return (xyz - self.origin) / self.step


@dataclass(frozen=True)
class View:
    """A registered image: camera, world-to-camera (R, t), bool (H, W) mask, its name."""

    name: str
    camera: pycolmap.Camera
    R: np.ndarray
    t: np.ndarray
    mask: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def load_views(rec: pycolmap.Reconstruction, masks_dir: Path) -> list[View]:
    from sadnet_sfm.io.images import mask_path_for, read_mask

    views = []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        mask = read_mask(mask_path_for(masks_dir, image.name), (int(cam.height), int(cam.width)))
        views.append(View(image.name, cam, np.asarray(pose.rotation.matrix()),
                          np.asarray(pose.translation), mask))
    return views


def _project(view: View, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices (col, row) int (N, 2) and bool (N,) in front and inside the image."""
    cam_pts = xyz @ view.R.T + view.t
    front = cam_pts[:, 2] > 1e-9
    uv = np.full((len(xyz), 2), -1.0)
    if front.any():
        uv[front] = np.asarray(view.camera.img_from_cam(cam_pts[front], check_cheirality=False))
    h, w = view.mask.shape
    ok = front & np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (
        uv[:, 1] >= 0) & (uv[:, 1] < h)
    cr = np.floor(np.where(ok[:, None], uv, 0)).astype(np.int64)
    return cr, ok


def _box(points: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    pad = margin * (hi - lo)
    return lo - pad, hi + pad


def visual_hull(views: list[View], lo: np.ndarray, hi: np.ndarray,
                conf: MeshConfig) -> Grid:
    """Carve the box [lo, hi] by the silhouettes of ``views`` (see the module docstring)."""
    step = float((hi - lo).max()) / conf.resolution
    shape = np.maximum(np.ceil((hi - lo) / step).astype(int), 1)
    origin = lo + 0.5 * step
    kernel = None
    if conf.mask_dilation_px > 0:
        k = 2 * conf.mask_dilation_px + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    masks = [view.mask if kernel is None else
             cv2.dilate(view.mask.astype(np.uint8), kernel).astype(bool) for view in views]

    def lookup(i: int, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cr, ok = _project(views[i], xyz)
        inside = np.zeros(len(xyz), bool)
        inside[ok] = masks[i][cr[ok, 1], cr[ok, 0]]
        return ok, ok & ~inside

    idx = np.indices(tuple(shape)).reshape(3, -1).T
    budget = max(0, int(np.floor(conf.max_outside_fraction * len(views))))
    seen, outside = carve_votes(origin + idx * step, range(len(views)), lookup, budget)
    # the views that see a voxel decide; allow max_outside_fraction of them
    need = max(conf.min_views, int(np.ceil(conf.min_view_fraction * len(views))))
    occ = vote_keeps(seen, outside, conf.max_outside_fraction, need)
    return Grid(origin, step, occ.reshape(tuple(shape)))


def carve(views: list[View], points: np.ndarray, conf: MeshConfig) -> Grid:
    """Two passes: a coarse hull (``resolution / 2``) in the points' box grown by
    ``coarse_margin``, then the hull at ``resolution`` in the box of the coarse hull
    (grown by 2 coarse voxels): the hull can extend past the points (parts no point
    covers; regions hidden behind the object in every view)."""
    lo, hi = _box(points, conf.coarse_margin)
    coarse_conf = MeshConfig(**{**conf.__dict__, "resolution": max(16, conf.resolution // 2)})
    coarse = _object_component(visual_hull(views, lo, hi, coarse_conf), points)
    if not coarse.occupancy.any():
        return coarse
    if _touches_border(coarse.occupancy):
        logger.warning("mesh: the coarse hull touches its box; the mesh is cut by the box")
    idx = np.argwhere(coarse.occupancy)
    lo2 = coarse.centres(idx.min(axis=0) - 2)
    hi2 = coarse.centres(idx.max(axis=0) + 2)
    return _object_component(visual_hull(views, np.maximum(lo2, lo), np.minimum(hi2, hi),
                                         conf), points)


def _object_component(grid: Grid, points: np.ndarray) -> Grid:
    """The grid with only the connected part of the hull that holds most object points
    (the largest part when none falls inside)."""
    from scipy import ndimage

    labels, num = ndimage.label(grid.occupancy)
    if num <= 1:
        return grid
    idx = np.round(grid.to_index(points)).astype(int)
    ok = np.all((idx >= 0) & (idx < np.array(labels.shape)), axis=1)
    hits = np.bincount(labels[tuple(idx[ok].T)], minlength=num + 1)[1:] if ok.any() else None
    if hits is None or hits.max() == 0:
        hits = ndimage.sum(grid.occupancy, labels, range(1, num + 1))
    keep = int(np.argmax(hits)) + 1
    return Grid(grid.origin, grid.step, labels == keep)


def _touches_border(occ: np.ndarray) -> bool:
    return bool(occ[0].any() or occ[-1].any() or occ[:, 0].any() or occ[:, -1].any()
                or occ[:, :, 0].any() or occ[:, :, -1].any())


def hull_samples(grid: Grid, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray, Any]:
    """Points (N, 3) on the hull surface, outward unit normals (N, 3), and the smoothed
    occupancy field (for inside tests)."""
    from scipy import ndimage

    field = ndimage.gaussian_filter(np.pad(grid.occupancy, 2).astype(np.float32), sigma)
    gx, gy, gz = np.gradient(field)
    occ = grid.occupancy
    padded = np.pad(occ, 1)
    interior = padded[1:-1, 1:-1, 1:-1]
    boundary = interior & ~(padded[:-2, 1:-1, 1:-1] & padded[2:, 1:-1, 1:-1]
                            & padded[1:-1, :-2, 1:-1] & padded[1:-1, 2:, 1:-1]
                            & padded[1:-1, 1:-1, :-2] & padded[1:-1, 1:-1, 2:])
    idx = np.argwhere(boundary)
    p = idx + 2  # index in the padded field
    g = np.stack([gx[tuple(p.T)], gy[tuple(p.T)], gz[tuple(p.T)]], axis=1)
    f = field[tuple(p.T)]
    gn = np.linalg.norm(g, axis=1)
    good = gn > 1e-6
    idx, g, f, gn = idx[good], g[good], f[good], gn[good]
    offset = -((f - 0.5) / gn**2)[:, None] * g  # one Newton step to the 0.5 level
    offset = np.clip(offset, -1.0, 1.0)
    pts = grid.centres(idx + offset)
    normals = -g / gn[:, None]
    return pts, normals, field


def _inside_field(grid: Grid, field: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Smoothed occupancy (0..1) at world points (trilinear)."""
    from scipy import ndimage

    c = grid.to_index(xyz) + 2
    return ndimage.map_coordinates(field, c.T, order=1, mode="constant", cval=0.0)


def poisson_mesh(samples: np.ndarray, normals: np.ndarray, points: np.ndarray, grid: Grid,
                 field: np.ndarray, conf: MeshConfig):
    """open3d legacy TriangleMesh from hull samples + object points (module docstring)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    pts, nrm = samples, normals
    if len(points):
        # object points inside (or on) the hull only; normals from the nearest hull sample
        inside = _inside_field(grid, field, points) > 0.2
        points = points[inside]
    if len(points):
        tree = cKDTree(samples)
        _, nearest = tree.query(points)
        p_normals = normals[nearest]
        near = cKDTree(points).query(samples, distance_upper_bound=(
            conf.point_radius_voxels * grid.step))[0]
        keep = ~np.isfinite(near)
        pts = np.concatenate([samples[keep], points])
        nrm = np.concatenate([normals[keep], p_normals])
        logger.info("mesh: %d hull samples (%d replaced) + %d object points",
                    int(keep.sum()), int((~keep).sum()), len(points))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    # one thread: open3d's threaded Poisson slows down badly on a busy machine (10x here)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=conf.poisson_depth, linear_fit=True, n_threads=1)
    density = np.asarray(density)
    verts = np.asarray(mesh.vertices)
    tol = conf.hull_tolerance_voxels
    # outside the hull grown by `tol` voxels: the field there is ~0
    from scipy import ndimage

    grown = ndimage.binary_dilation(grid.occupancy, iterations=max(1, int(np.ceil(tol))))
    grown_field = np.pad(grown, 2).astype(np.float32)
    in_hull = _inside_field(grid, grown_field, verts) > 0.5
    low = (density < np.quantile(density, conf.density_quantile) if conf.density_quantile > 0
           else np.zeros(len(density), bool))
    mesh.remove_vertices_by_mask(~in_hull | low)
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def vertex_colours(mesh, views: list[View],
                   images: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """float (V, 3) RGB in [0, 1]: for each vertex the mean image colour over the views
    that see it (ray-cast visibility), weighted by cos^4 of the viewing angle (grey where
    none does); and bool (V,): seen by some view."""
    import open3d as o3d

    verts = np.asarray(mesh.vertices)
    normals = np.asarray(mesh.vertex_normals)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    acc = np.zeros((len(verts), 3))
    wsum = np.zeros(len(verts))
    for view in views:
        img = images.get(view.name)
        if img is None:
            continue
        c = view.centre
        d = verts - c
        dist = np.linalg.norm(d, axis=1)
        d_unit = d / np.maximum(dist[:, None], 1e-12)
        cos = -(normals * d_unit).sum(axis=1)
        cr, ok = _project(view, verts)
        cand = ok & (cos > 0.1)
        if not cand.any():
            continue
        rays = np.concatenate([np.repeat(c[None], cand.sum(), 0), d_unit[cand]], axis=1)
        hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        visible = np.zeros(len(verts), bool)
        visible[cand] = np.abs(hit - dist[cand]) < 5e-3 * max(float(dist[cand].mean()), 1e-9)
        h, w = img.shape[:2]
        sel = visible
        col = np.clip(cr[sel, 0], 0, w - 1)
        row = np.clip(cr[sel, 1], 0, h - 1)
        wt = cos[sel] ** 4
        acc[sel] += img[row, col].astype(np.float64) * wt[:, None]
        wsum[sel] += wt
    out = np.full((len(verts), 3), 0.5)
    seen = wsum > 0
    out[seen] = acc[seen] / wsum[seen, None] / 255.0
    return out, seen


@dataclass(frozen=True)
class MeshResult:
    """What :func:`mesh_reconstruction` wrote."""

    ply: Path
    glb: Path
    num_vertices: int
    num_triangles: int
    hull_voxels: int
    voxel_size: float
    seconds: float


def mesh_reconstruction(
    out_dir: str | Path,
    conf: MeshConfig | None = None,
    images_dir: str | Path | None = None,
    masks_dir: str | Path | None = None,
) -> MeshResult:
    """Mesh of the object of the run in ``out_dir`` -> ``out_dir/mesh.ply`` and
    ``out_dir/mesh.glb`` (vertex colours); images / masks default to the run's."""
    import open3d as o3d
    import trimesh

    from sadnet_sfm.handoff.export import load_masks, object_point_ids, resolve_inputs
    from sadnet_sfm.io.images import read_image

    t0 = time.perf_counter()
    conf = conf or MeshConfig()
    out_dir = Path(out_dir)
    model = out_dir / "sparse" / "0"
    if not model.is_dir():
        raise FileNotFoundError(f"no model at {model}; run `sadnet-sfm reconstruct` first")
    images, masks = resolve_inputs(out_dir, None if images_dir is None else Path(images_dir),
                                   None if masks_dir is None else Path(masks_dir))
    if masks is None:
        raise ValueError("mesh needs the object masks (a visual hull); pass --masks MASKS")
    rec = pycolmap.Reconstruction(str(model))
    views = load_views(rec, masks)
    if len(views) < 3:
        raise ValueError(f"model {model} has {len(views)} registered images; a visual hull "
                         "needs at least 3")
    keep = object_point_ids(rec, load_masks(rec, masks))
    points = np.array([rec.points3D[i].xyz for i in keep]).reshape(-1, 3)
    if len(points) < 10:
        raise ValueError(f"model {model} has {len(points)} object points; too few to bound "
                         "the object")
    grid = carve(views, points, conf)
    if not grid.occupancy.any():
        raise RuntimeError("the visual hull is empty: the masks do not agree with the "
                           "cameras (check the masks folder)")
    samples, normals, field = hull_samples(grid)
    mesh = poisson_mesh(samples, normals, points if conf.refine_with_points else points[:0],
                        grid, field, conf)
    imgs = {v.name: read_image(images / v.name) for v in views}
    colours, seen = vertex_colours(mesh, views, imgs)
    mesh.vertex_colors = o3d.utility.Vector3dVector(colours)
    if conf.trim_unseen > 0 and not seen.all():
        from scipy.spatial import cKDTree

        lo, hi = _box(points, 0.0)
        dist, _ = cKDTree(points).query(np.asarray(mesh.vertices))
        drop = ~seen & (dist > conf.trim_unseen * float(np.linalg.norm(hi - lo)))
        mesh.remove_vertices_by_mask(drop)
        mesh.remove_unreferenced_vertices()
        logger.info("mesh: %d unseen vertices far from the object points removed",
                    int(drop.sum()))
    ply, glb = out_dir / "mesh.ply", out_dir / "mesh.glb"
    if not o3d.io.write_triangle_mesh(str(ply), mesh):
        raise RuntimeError(f"open3d could not write {ply}")
    colours = (np.asarray(mesh.vertex_colors) * 255).round().astype(np.uint8)
    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles),
                         vertex_colors=np.concatenate(
                             [colours, np.full((len(colours), 1), 255, np.uint8)], axis=1),
                         process=False)
    glb.write_bytes(trimesh.Scene(tm).export(file_type="glb"))
    res = MeshResult(ply, glb, len(mesh.vertices), len(mesh.triangles),
                     int(grid.occupancy.sum()), grid.step, time.perf_counter() - t0)
    logger.info("mesh: %d vertices, %d triangles (hull %d voxels of %.4g) in %.1f s -> %s",
                res.num_vertices, res.num_triangles, res.hull_voxels, res.voxel_size,
                res.seconds, ply)
    return res


def _sample_surface(verts: np.ndarray, tris: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n points (n, 3) uniformly on the triangle mesh (area-weighted)."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    k = rng.choice(len(tris), n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[k] + u[:, None] * (b[k] - a[k]) + v[:, None] * (c[k] - a[k])


def mesh_metrics(mesh_path: str | Path, reconstruction: pycolmap.Reconstruction,
                 reference: Any, num_samples: int = 200_000) -> dict[str, Any]:
    """Mesh vs the reference's object surface, after the Sim(3) of the camera centres.

    Returns ``mesh_surface_error_rel_median`` (median distance of the mesh vertices to the
    true surface / its bounding-box diagonal), ``mesh_completeness`` (share of the true
    surface, sampled uniformly, within 0.02 of the diagonal of the mesh) and
    ``mesh_num_vertices``; NaN when fewer than 3 cameras match the reference.
    """
    import open3d as o3d

    from sadnet_sfm.sfm.evaluate import align_sim3

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if len(mesh.triangles) == 0:
        raise ValueError(f"mesh {mesh_path} has no triangles")
    true = o3d.io.read_triangle_mesh(str(reference.object_mesh))
    tv, tt = np.asarray(true.vertices), np.asarray(true.triangles)
    diag = float(np.linalg.norm(tv.max(axis=0) - tv.min(axis=0)))
    nan = float("nan")
    out: dict[str, Any] = {"mesh_num_vertices": len(mesh.vertices),
                           "mesh_surface_error_rel_median": nan, "mesh_completeness": nan}
    poses = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.images[image_id]
        poses[image.name] = image.projection_center()
    match = reference.match_names(sorted(poses))
    names = sorted(match)
    if len(names) < 3:
        return out
    sim = align_sim3(np.array([poses[n] for n in names]),
                     reference.centers([match[n] for n in names]),
                     threshold=0.1 * reference.radius())
    verts = sim.apply(np.asarray(mesh.vertices))
    tris = np.asarray(mesh.triangles)
    true_scene = o3d.t.geometry.RaycastingScene()
    true_scene.add_triangles(o3d.core.Tensor(tv.astype(np.float32)),
                             o3d.core.Tensor(tt.astype(np.uint32)))
    d_verts = true_scene.compute_distance(o3d.core.Tensor(verts.astype(np.float32))).numpy()
    est_scene = o3d.t.geometry.RaycastingScene()
    est_scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                            o3d.core.Tensor(tris.astype(np.uint32)))
    samples = _sample_surface(tv, tt, num_samples)
    d_true = est_scene.compute_distance(o3d.core.Tensor(samples.astype(np.float32))).numpy()
    out.update(mesh_surface_error_rel_median=float(np.median(d_verts) / diag),
               mesh_surface_error_rel_p90=float(np.percentile(d_verts, 90) / diag),
               mesh_completeness=float((d_true < 0.02 * diag).mean()))
    return out


def evaluate_mesh(out_dir: str | Path, reconstruction: pycolmap.Reconstruction,
                  reference: Any) -> dict[str, Any]:
    """:func:`mesh_metrics` of ``out_dir/mesh.ply`` when it exists and the reference names
    an object mesh, else {} (the hook of ``sadnet_sfm.sfm.evaluate.evaluate_output``)."""
    path = Path(out_dir) / "mesh.ply"
    if reference.object_mesh is None or not path.is_file():
        return {}
    metrics = mesh_metrics(path, reconstruction, reference)
    logger.info("mesh evaluation: median %.4f of the diagonal, completeness %.3f",
                metrics["mesh_surface_error_rel_median"], metrics["mesh_completeness"])
    return metrics


def write_mesh_report(out_dir: Path, result: MeshResult) -> None:
    """Merge the mesh figures into ``out_dir/report.json`` (``mesh`` section)."""
    path = out_dir / "report.json"
    report = json.loads(path.read_text()) if path.is_file() else {}
    report["mesh"] = {"ply": str(result.ply), "glb": str(result.glb),
                      "num_vertices": result.num_vertices, "num_triangles": result.num_triangles,
                      "hull_voxels": result.hull_voxels, "voxel_size": result.voxel_size,
                      "seconds": result.seconds}
    path.write_text(json.dumps(report, indent=2) + "\n")


def render_mesh(mesh, camera: pycolmap.Camera, R: np.ndarray, t: np.ndarray,
                background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """uint8 (H, W, 3) picture of a vertex-coloured open3d mesh seen by a PINHOLE-like
    ``camera`` at world-to-camera (R, t): ray casting, interpolated vertex colours times a
    headlight Lambert term (no GPU, no display)."""
    import open3d as o3d

    w, h = int(camera.width), int(camera.height)
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.asarray(camera.cam_from_img(np.stack([cols.ravel(), rows.ravel()], 1)))
    d = np.concatenate([rays_cam, np.ones((len(rays_cam), 1))], axis=1) @ R  # R^T d
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = -R.T @ t
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rays = np.concatenate([np.repeat(centre[None], len(d), 0), d], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(hit["t_hit"].numpy())
    out = np.tile(np.asarray(background, np.float64), (len(d), 1))
    if ok.any():
        tris = np.asarray(mesh.triangles)[prim[ok]]
        uv = hit["primitive_uvs"].numpy()[ok]
        bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        colours = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full(
            (len(mesh.vertices), 3), 0.7)
        col = (colours[tris] * bary[..., None]).sum(axis=1)
        n = hit["primitive_normals"].numpy()[ok]
        shade = 0.35 + 0.65 * np.abs((n * d[ok]).sum(axis=1))
        out[ok] = np.clip(col * shade[:, None] * 255.0, 0, 255)
    return out.reshape(h, w, 3).astype(np.uint8)


def mesh_views(out_dir: str | Path, num_views: int = 3, images_dir: str | Path | None = None,
               max_side: int = 480) -> Path:
    """``out_dir/mesh_views.jpg``: ``num_views`` registered views spread over the run, each
    its photo beside the mesh of ``out_dir/mesh.ply`` rendered by that camera
    (:func:`render_mesh`), to check the mesh at a glance."""
    import open3d as o3d

    from sadnet_sfm.handoff.export import resolve_inputs
    from sadnet_sfm.io.images import read_image

    out_dir = Path(out_dir)
    ply = out_dir / "mesh.ply"
    if not ply.is_file():
        raise FileNotFoundError(f"no mesh at {ply}; run `sadnet-sfm mesh {out_dir}` first")
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    images, _ = resolve_inputs(out_dir, None if images_dir is None else Path(images_dir), None)
    if images is None:
        raise ValueError("mesh_views needs the images; pass images_dir")
    mesh = o3d.io.read_triangle_mesh(str(ply))
    mesh.compute_triangle_normals()
    rec = pycolmap.Reconstruction(str(out_dir / "sparse" / "0"))
    ids = sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name)
    picks = [ids[k] for k in np.unique(np.linspace(0, len(ids) - 1, num_views).round()
                                       .astype(int))]
    rows = []
    for image_id in picks:
        image = rec.images[image_id]
        cam = rec.cameras[image.camera_id]
        scale = min(1.0, max_side / max(cam.width, cam.height))
        small = pycolmap.Camera(model="PINHOLE", width=max(1, round(cam.width * scale)),
                                height=max(1, round(cam.height * scale)),
                                params=[cam.focal_length_x * scale, cam.focal_length_y * scale,
                                        cam.principal_point_x * scale,
                                        cam.principal_point_y * scale])
        pose = image.cam_from_world()
        picture = render_mesh(mesh, small, np.asarray(pose.rotation.matrix()),
                              np.asarray(pose.translation))
        photo = cv2.resize(read_image(images / image.name), (small.width, small.height),
                           interpolation=cv2.INTER_AREA)
        rows.append(np.concatenate([photo, picture], axis=1))
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)),
                                   constant_values=255) for r in rows], axis=0)
    path = out_dir / "mesh_views.jpg"
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    logger.info("mesh: %d views (photo | mesh) -> %s", len(rows), path)
    return path

