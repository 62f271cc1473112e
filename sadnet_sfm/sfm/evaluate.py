"""Evaluation of a reconstruction against reference cameras and the true object.

- :func:`umeyama_sim3`: similarity ``dst ~ s R src + t`` (Umeyama 1991), optionally robust
  (RANSAC over triplets, then refits on the inliers) so a few wrong cameras do not spoil
  the alignment of the others;
- :func:`pose_error`: rotation / centre errors of the registered cameras after the Sim(3)
  alignment of the camera centres;
- :func:`object_fraction`: share of 3D points whose observations all lie in the sROI masks;
- :func:`surface_error`: distance of the aligned 3D points to the true object surface;
- :func:`evaluate_output`: all of the above for ``OUT/sparse/0``, merged into
  ``OUT/report.json`` (``pose_error`` as a nested dict, ``object_fraction`` and the
  ``surface_*`` keys at the top level).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sadnet_sfm.io.reference import Reference, load_reference
from sadnet_sfm.sfm.report import object_fraction  # the one implementation (re-exported)

__all__ = [
    "Sim3",
    "align_sim3",
    "evaluate_output",
    "object_fraction",
    "pose_error",
    "reconstruction_from_reference",
    "surface_error",
    "umeyama_sim3",
]

logger = logging.getLogger("sadnet_sfm")


@dataclass(frozen=True)
class Sim3:
    """``x_dst = scale * R @ x_src + t``; ``inliers`` (N,) bool of the fit's points."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    inliers: np.ndarray  # bool (N,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (N, 3) -> (N, 3)."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.R.T + self.t


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs**2).sum() / len(src))
    if var_s <= 1e-18:
        raise ValueError("Sim(3) alignment: all source points coincide")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def align_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    robust: bool = True,
    threshold: float | None = None,
    iterations: int = 500,
    seed: int = 0,
) -> Sim3:
    """Sim(3) ``dst ~ s R src + t`` with the inlier set.

    Args:
        src, dst: float (N, 3), N >= 3 corresponding points (e.g. camera centres).
        robust: RANSAC over random triplets (all triplets when N is small), then two
            refits on the inliers; else plain least squares (all inliers).
        threshold: inlier distance in ``dst`` units; default 0.1 x the median distance of
            ``dst`` to its centroid (10 % of the scene radius).
        iterations: number of random triplets.
        seed: RNG seed (the result is deterministic).

    Raises:
        ValueError: shapes differ, fewer than 3 points, or degenerate points.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"Sim(3): src {src.shape} and dst {dst.shape} must both be (N, 3)")
    n = len(src)
    if n < 3:
        raise ValueError(f"Sim(3) alignment needs >= 3 point pairs, got {n}")
    if not robust or n == 3:
        s, R, t = _umeyama(src, dst)
        return Sim3(s, R, t, np.ones(n, dtype=bool))
    if threshold is None:
        threshold = 0.1 * float(np.median(np.linalg.norm(dst - dst.mean(axis=0), axis=1)))
    rng = np.random.default_rng(seed)
    if n <= 20:
        from itertools import combinations

        samples = np.array(list(combinations(range(n), 3)))
    else:
        samples = np.stack([rng.choice(n, 3, replace=False) for _ in range(iterations)])
    best_inl, best_cost = None, np.inf
    for idx in samples:
        try:
            s, R, t = _umeyama(src[idx], dst[idx])
        except ValueError:
            continue
        if not np.isfinite(s) or s <= 0:
            continue
        res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        cost = np.minimum(res, threshold).sum()  # MSAC cost
        if cost < best_cost:
            best_cost, best_inl = cost, res < threshold
    if best_inl is None or best_inl.sum() < 3:
        s, R, t = _umeyama(src, dst)
        return Sim3(s, R, t, np.ones(n, dtype=bool))
    inl = best_inl
    for _ in range(3):
        s, R, t = _umeyama(src[inl], dst[inl])
        res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        new = res < threshold
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    return Sim3(s, R, t, inl)


def umeyama_sim3(
    src: np.ndarray, dst: np.ndarray, robust: bool = False, threshold: float | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R (3, 3), t (3,))`` with ``dst ~ s R src + t`` (Umeyama 1991).

    ``robust=True`` fits on the RANSAC inliers (see :func:`align_sim3`).
    """
    sim = align_sim3(src, dst, robust=robust, threshold=threshold)
    return sim.scale, sim.R, sim.t


def _rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (atan2 form: accurate near 0 and 180)."""
    c = (np.trace(R) - 1.0) / 2.0
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(0.5 * np.linalg.norm(w), c)))


def _registered_poses(reconstruction: Any) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        out[image.name] = (
            np.asarray(pose.rotation.matrix(), dtype=np.float64),
            np.asarray(pose.translation, dtype=np.float64),
        )
    return out


def _alignment(
    reconstruction: Any, reference: Reference, robust: bool = True
) -> tuple[Sim3 | None, list[str], list[str], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Sim(3) estimated-world -> reference-world from the matched camera centres."""
    poses = _registered_poses(reconstruction)
    match = reference.match_names(sorted(poses))
    est_names = sorted(match)
    ref_names = [match[n] for n in est_names]
    if len(est_names) < 3:
        return None, est_names, ref_names, poses
    src = np.stack([-R.T @ t for R, t in (poses[n] for n in est_names)])
    dst = reference.centers(ref_names)
    threshold = 0.1 * reference.radius()
    return align_sim3(src, dst, robust=robust, threshold=threshold), est_names, ref_names, poses


def pose_error(reconstruction: Any, reference: Reference, robust: bool = True) -> dict[str, Any]:
    """Camera pose errors after the Sim(3) alignment of the camera centres.

    Cameras are matched by image name (or file stem). The rotation error of a camera is
    the angle of ``R_ref R_a R_est^T`` where ``R_a`` is the alignment's rotation (the
    estimated camera rotation expressed in the reference world is ``R_est R_a^T``); the
    centre error is ``|s R_a c_est + t_a - c_ref|`` divided by the scene radius
    (:meth:`Reference.radius`).

    Returns:
        dict with ``rotation_deg_median``, ``rotation_deg_max``, ``center_rel_median``,
        ``center_rel_max``, ``num_compared`` (registered and in the reference),
        ``num_missing`` (reference cameras not registered), ``num_alignment_inliers``,
        ``accurate_fraction`` (share of ALL reference cameras registered with rotation
        < 5 deg and centre < 5 % of the radius), ``scene_radius``, ``alignment_scale``
        and ``per_image`` = {name: {"rotation_deg", "center_rel"}}. Values are NaN when
        fewer than 3 cameras can be compared.
    """
    sim, est_names, ref_names, poses = _alignment(reconstruction, reference, robust)
    radius = reference.radius()
    n_ref = len(reference.cameras)
    out: dict[str, Any] = {
        "num_compared": len(est_names),
        "num_missing": n_ref - len(set(ref_names)),
        "num_reference": n_ref,
        "scene_radius": radius,
    }
    nan = float("nan")
    if sim is None:
        logger.warning("pose_error: only %d registered image(s) match the reference; "
                       "need 3 for the alignment", len(est_names))
        out.update(rotation_deg_median=nan, rotation_deg_max=nan, center_rel_median=nan,
                   center_rel_max=nan, num_alignment_inliers=0, accurate_fraction=0.0,
                   alignment_scale=nan, per_image={})
        return out
    rot_err, cen_err, per_image = [], [], {}
    for est, ref in zip(est_names, ref_names, strict=True):
        R_est, t_est = poses[est]
        cam = reference.cameras[ref]
        r = _rotation_angle_deg(cam.R @ sim.R @ R_est.T)
        c = float(np.linalg.norm(sim.apply((-R_est.T @ t_est)[None])[0] - cam.center)) / radius
        rot_err.append(r)
        cen_err.append(c)
        per_image[est] = {"rotation_deg": r, "center_rel": c}
    rot, cen = np.array(rot_err), np.array(cen_err)
    out.update(
        rotation_deg_median=float(np.median(rot)),
        rotation_deg_max=float(rot.max()),
        center_rel_median=float(np.median(cen)),
        center_rel_max=float(cen.max()),
        num_alignment_inliers=int(sim.inliers.sum()),
        accurate_fraction=float(((rot < 5.0) & (cen < 0.05)).sum() / max(n_ref, 1)),
        alignment_scale=float(sim.scale),
        per_image=per_image,
    )
    return out


def points_array(reconstruction: Any) -> np.ndarray:
    """3D points of a reconstruction as float64 (N, 3)."""
    pts = [p.xyz for p in reconstruction.points3D.values()]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def surface_error(reconstruction: Any, reference: Reference, mesh: Any) -> dict[str, Any]:
    """Distance of the reconstruction's 3D points to the true object surface.

    The points are moved into the reference frame with the Sim(3) of the camera centres
    (as in :func:`pose_error`); the unsigned distance to ``mesh`` (open3d legacy or tensor
    TriangleMesh, or a path to one) is divided by the mesh's bounding-box diagonal.

    Returns:
        dict with ``surface_error_rel_median`` / ``surface_error_rel_p90`` over all points,
        ``surface_within_1pct`` (share of points closer than 1 % of the diagonal),
        ``surface_error_rel_median_near`` (median over the points inside the object's
        bounding box grown by 25 %, NaN when none), ``surface_num_points``.
    """
    import open3d as o3d

    if isinstance(mesh, (str, Path)):
        legacy = o3d.io.read_triangle_mesh(str(mesh))
        if len(legacy.triangles) == 0:
            raise ValueError(f"object mesh {mesh} has no triangles (not a mesh file?)")
        mesh = legacy
    if isinstance(mesh, o3d.t.geometry.TriangleMesh):
        verts = mesh.vertex.positions.numpy().astype(np.float64)
        tris = mesh.triangle.indices.numpy()
    else:
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        tris = np.asarray(mesh.triangles)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    nan = float("nan")
    out: dict[str, Any] = {"surface_num_points": int(reconstruction.num_points3D()),
                           "object_bbox_diagonal": diag}
    sim, *_ = _alignment(reconstruction, reference, robust=True)
    pts = points_array(reconstruction)
    if sim is None or len(pts) == 0:
        out.update(surface_error_rel_median=nan, surface_error_rel_p90=nan,
                   surface_within_1pct=nan, surface_error_rel_median_near=nan)
        return out
    aligned = sim.apply(pts)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                        o3d.core.Tensor(tris.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(aligned.astype(np.float32))).numpy() / diag
    grow = 0.25 * (hi - lo)
    near = np.all((aligned >= lo - grow) & (aligned <= hi + grow), axis=1)
    out.update(
        surface_error_rel_median=float(np.median(dist)),
        surface_error_rel_p90=float(np.percentile(dist, 90)),
        surface_within_1pct=float((dist < 0.01).mean()),
        surface_error_rel_median_near=float(np.median(dist[near])) if near.any() else nan,
        surface_num_points_near=int(near.sum()),
    )
    return out


def _load_masks(masks_dir: Path, reconstruction: Any) -> dict[str, np.ndarray]:
    from sadnet_sfm.io.images import mask_path_for, read_mask

    masks = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            masks[image.name] = read_mask(mask_path_for(masks_dir, image.name))
    return masks


def evaluate_output(
    out_dir: str | Path, reference_path: str | Path, masks_dir: str | Path | None = None
) -> dict[str, Any]:
    """Evaluate ``out_dir/sparse/0`` against a reference and merge into ``report.json``.

    Computes :func:`pose_error`, :func:`object_fraction` (when ``masks_dir`` is given) and
    :func:`surface_error` (when the reference names an object mesh) and merges them into
    ``out_dir/report.json`` (created if missing; other keys are kept, NaN is written as
    null). ``load_report`` keeps the added keys in ``Report.extra["evaluation"]``.

    Returns:
        ``{"evaluation_reference": path, "pose_error": {...pose_error() incl. per_image},
        "object_fraction": float (with masks), "surface_error_rel_median": ..., and the
        other surface_error() keys (with an object mesh)}`` -- the keys added to the report.

    Raises:
        FileNotFoundError: ``out_dir/sparse/0`` or the reference does not exist.
    """
    import pycolmap

    out_dir = Path(out_dir)
    model = out_dir / "sparse" / "0"
    if not model.is_dir():
        raise FileNotFoundError(f"no reconstruction at {model}; run `sadnet-sfm reconstruct` "
                                "first (or the mapper registered no model)")
    rec = pycolmap.Reconstruction(str(model))
    reference = load_reference(reference_path)
    metrics: dict[str, Any] = {
        "evaluation_reference": str(Path(reference_path)),
        "pose_error": pose_error(rec, reference),
    }
    if masks_dir is not None:
        frac = object_fraction(rec, _load_masks(Path(masks_dir), rec))
        metrics["object_fraction"] = float("nan") if frac is None else float(frac)
    if reference.object_mesh is not None:
        metrics.update(surface_error(rec, reference, reference.object_mesh))
    report_path = out_dir / "report.json"
    report: dict[str, Any] = {}
    if report_path.is_file():
        try:
            report = json.loads(report_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{report_path} is not valid JSON ({exc}); remove or fix it") from exc
    report.setdefault("num_registered", int(rec.num_reg_images()))  # a bare COLMAP output
    report.setdefault("num_points3d", int(rec.num_points3D()))
    report.update(metrics)
    report_path.write_text(json.dumps(_jsonable(report), indent=2) + "\n")
    pose = metrics["pose_error"]
    logger.info("evaluation: %d/%d cameras, rotation median %.3f deg, centre median %.4f",
                pose["num_compared"], pose["num_reference"], pose["rotation_deg_median"],
                pose["center_rel_median"])
    return metrics


def _jsonable(x: Any) -> Any:
    """Plain JSON: numpy scalars/arrays to Python, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def reconstruction_from_reference(
    reference: Reference,
    points: np.ndarray | None = None,
    sim: tuple[float, np.ndarray, np.ndarray] | None = None,
) -> Any:
    """A ``pycolmap.Reconstruction`` with the reference cameras (PINHOLE, one per image)
    and optional 3D points (N, 3) observed by every camera that sees them in front, all
    moved by the similarity ``sim = (s, R, t)`` (x_new = s R x + t) if given. For tests and
    for checking an evaluation end to end.
    """
    import pycolmap

    s, Rs, ts = (1.0, np.eye(3), np.zeros(3)) if sim is None else sim
    Rs, ts = np.asarray(Rs, float), np.asarray(ts, float)
    rec = pycolmap.Reconstruction()
    obs: dict[int, list[tuple[int, np.ndarray]]] = {}
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, float).reshape(-1, 3)
    for image_id, name in enumerate(reference.names, start=1):
        cam = reference.cameras[name]
        K = cam.K
        camera = pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height,
                                 params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                                 camera_id=image_id)
        rec.add_camera_with_trivial_rig(camera)
        # camera coordinates scale with s: x_cam' = s x_cam, x = (R^T(x' - t)) / s
        R_new = cam.R @ Rs.T
        t_new = s * cam.t - R_new @ ts
        image = pycolmap.Image(name=name, camera_id=image_id, image_id=image_id)
        xy = []
        if len(pts):
            depth = pts @ cam.R[2] + cam.t[2]
            uv = cam.project(pts)
            ok = ((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0)
                  & (uv[:, 1] < cam.height))
            for j in np.flatnonzero(ok):
                obs.setdefault(int(j), []).append((image_id, len(xy)))
                xy.append(uv[j])
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.asarray(p)) for p in xy])
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(R_new), t_new))
    for j, elems in sorted(obs.items()):
        track = pycolmap.Track()
        for image_id, idx in elems:
            track.add_element(image_id, idx)
        rec.add_point3D(s * Rs @ pts[j] + ts, track, np.zeros(3, np.uint8))
    return rec
