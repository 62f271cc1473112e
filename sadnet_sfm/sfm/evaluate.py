"""Evaluation of a reconstruction against reference cameras and the true object.

The alignment geometry (:func:`relative_pose_errors`, :func:`pose_auc`,
:func:`align_rotation_aware`, :func:`align_sim3`, ...) lives in
:mod:`sadnet_sfm.sfm.alignment` and is re-exported here.

- :func:`pose_error`: all pose figures (relative, rotation-aware, centre-only aligned);
- :func:`object_fraction`: share of 3D points whose observations all lie in the sROI masks;
- :func:`surface_error`: distance of the aligned 3D points to the true object surface;
- :func:`evaluate_output`: all of the above for ``OUT/sparse/0``, merged into
  ``OUT/report.json`` (``pose_error`` as a nested dict, ``object_fraction`` and the
  ``surface_*`` keys at the top level).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from sadnet_sfm.io.reference import Reference, load_reference
from sadnet_sfm.sfm.alignment import (
    POSE_AUC_THRESHOLDS_DEG,
    Sim3,
    align_rotation_aware,
    align_sim3,
    pairwise_rotation_deg,
    pose_auc,
    relative_pose_errors,
    rotation_angle_deg,
    rotation_median,
    umeyama_sim3,
)
from sadnet_sfm.sfm.report import object_fraction  # the one implementation (re-exported)

__all__ = [
    "POSE_AUC_THRESHOLDS_DEG",
    "Sim3",
    "align_rotation_aware",
    "align_sim3",
    "evaluate_output",
    "object_fraction",
    "pairwise_rotation_deg",
    "pose_auc",
    "pose_error",
    "reconstruction_from_reference",
    "relative_pose_errors",
    "rotation_median",
    "surface_error",
    "umeyama_sim3",
]

logger = logging.getLogger("sadnet_sfm")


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


def _absolute_errors(sim: Sim3, R_est: np.ndarray, c_est: np.ndarray, R_ref: np.ndarray,
                     c_ref: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera rotation error (deg) and centre error / radius after ``sim``."""
    rot = np.array([rotation_angle_deg(Rr @ sim.R @ Re.T) for Re, Rr in zip(R_est, R_ref,
                                                                            strict=True)])
    cen = np.linalg.norm(sim.apply(c_est) - c_ref, axis=1) / radius
    return rot, cen


def _relative_figures(R_est: np.ndarray, c_est: np.ndarray, R_ref: np.ndarray,
                      c_ref: np.ndarray, n_ref: int, est_names: list[str],
                      per_image: dict[str, dict[str, float]]) -> dict[str, float]:
    """The alignment-free figures of :func:`pose_error` (relative medians, pose AUC over
    all ``n_ref`` reference cameras' pairs); adds each camera's median to ``per_image``."""
    n, nan = len(est_names), float("nan")
    num_pairs = n_ref * (n_ref - 1) // 2
    out: dict[str, float] = {}
    rel_keys = ["relative_rotation_deg_median", "relative_translation_deg_median"] + [
        f"pose_auc_{t:g}deg" for t in POSE_AUC_THRESHOLDS_DEG]
    if n >= 2:
        rot, trans = relative_pose_errors(R_est, c_est, R_ref, c_ref)
        upper = np.triu(np.ones((n, n), dtype=bool), 1)
        r, tr = rot[upper], trans[upper]
        pair_err = np.where(np.isnan(tr), r, np.fmax(r, tr))
        missing = max(num_pairs - len(pair_err), 0)
        aucs = pose_auc(np.concatenate([pair_err, np.full(missing, np.inf)]))
        out["relative_rotation_deg_median"] = float(np.median(r))
        out["relative_translation_deg_median"] = (float(np.nanmedian(tr)) if
                                                  np.isfinite(tr).any() else nan)
        for t, a in zip(POSE_AUC_THRESHOLDS_DEG, aucs, strict=True):
            out[f"pose_auc_{t:g}deg"] = a
        full = np.where(upper, rot, rot.T)
        np.fill_diagonal(full, np.nan)
        for k, e in enumerate(est_names):
            per_image[e]["relative_rotation_deg_median"] = float(np.nanmedian(full[k]))
    else:
        out.update({k: nan for k in rel_keys})
        if n_ref >= 2:
            out.update({f"pose_auc_{t:g}deg": 0.0 for t in POSE_AUC_THRESHOLDS_DEG})
    return out


def _absolute_figures(sim_c: Sim3 | None, R_est: np.ndarray, c_est: np.ndarray,
                      R_ref: np.ndarray, c_ref: np.ndarray, radius: float, n_ref: int,
                      est_names: list[str], per_image: dict[str, dict[str, float]]
                      ) -> dict[str, Any]:
    """The per-camera figures of :func:`pose_error` after the rotation-aware alignment and
    after ``sim_c`` (centres only; None: fewer than 3 cameras, NaN figures); adds each
    camera's errors to ``per_image``."""
    n, nan = len(est_names), float("nan")
    out: dict[str, Any] = {}
    abs_keys = ["rotation_deg_median", "rotation_deg_max", "center_rel_median",
                "center_rel_max", "alignment_scale", "rotation_deg_median_center_aligned",
                "rotation_deg_max_center_aligned", "center_rel_median_center_aligned",
                "center_rel_max_center_aligned", "center_alignment_rotation_deg"]
    if sim_c is None:
        logger.warning("pose_error: only %d registered image(s) match the reference; "
                       "need 3 for the alignment", n)
        out.update({k: nan for k in abs_keys})
        out.update(num_alignment_inliers=0, num_rotation_inliers=0,
                   num_alignment_inliers_center_aligned=0, accurate_fraction=0.0)
        return out
    sim, rot_inliers = align_rotation_aware(R_est, c_est, R_ref, c_ref, 0.1 * radius)
    rot_a, cen_a = _absolute_errors(sim, R_est, c_est, R_ref, c_ref, radius)
    rot_c, cen_c = _absolute_errors(sim_c, R_est, c_est, R_ref, c_ref, radius)
    for k, e in enumerate(est_names):
        per_image[e].update(rotation_deg=float(rot_a[k]), center_rel=float(cen_a[k]),
                            rotation_deg_center_aligned=float(rot_c[k]),
                            center_rel_center_aligned=float(cen_c[k]))
    out.update(
        rotation_deg_median=float(np.median(rot_a)),
        rotation_deg_max=float(rot_a.max()),
        center_rel_median=float(np.median(cen_a)),
        center_rel_max=float(cen_a.max()),
        num_alignment_inliers=int(sim.inliers.sum()),
        num_rotation_inliers=int(rot_inliers.sum()),
        accurate_fraction=float(((rot_a < 5.0) & (cen_a < 0.05)).sum() / max(n_ref, 1)),
        alignment_scale=float(sim.scale),
        rotation_deg_median_center_aligned=float(np.median(rot_c)),
        rotation_deg_max_center_aligned=float(rot_c.max()),
        center_rel_median_center_aligned=float(np.median(cen_c)),
        center_rel_max_center_aligned=float(cen_c.max()),
        num_alignment_inliers_center_aligned=int(sim_c.inliers.sum()),
        center_alignment_rotation_deg=rotation_angle_deg(sim.R.T @ sim_c.R),
    )
    return out


def pose_error(reconstruction: Any, reference: Reference, robust: bool = True) -> dict[str, Any]:
    """Camera pose errors against the reference: relative (no alignment) and absolute.

    Cameras are matched by image name (or file stem).

    - Relative (:func:`relative_pose_errors`, every pair of registered reference cameras):
      ``relative_rotation_deg_median``, ``relative_translation_deg_median`` and
      ``pose_auc_{1,2,5,10}deg``, the AUC (:func:`pose_auc`) of the larger of the two
      errors per pair over ALL pairs of reference cameras: a pair with an unregistered
      camera counts as an infinite error (so the AUC is at most the registered share of
      the pairs); the medians are over the registered pairs only.
    - Absolute, after :func:`align_rotation_aware` (rotations, then centres):
      ``rotation_deg_median`` / ``_max`` (angle of ``R_ref R_a R_est^T``),
      ``center_rel_median`` / ``_max`` (``|s R_a c_est + t_a - c_ref|`` / scene radius,
      :meth:`Reference.radius`), ``accurate_fraction`` (share of ALL reference cameras
      registered with rotation < 5 deg and centre < 5 % of the radius),
      ``alignment_scale``, ``num_alignment_inliers`` (centres), ``num_rotation_inliers``.
    - The same after the Sim(3) of the centres alone (:func:`align_sim3`, the figures of
      earlier versions): ``rotation_deg_median_center_aligned``, ``..._max_center_aligned``,
      ``center_rel_{median,max}_center_aligned``, ``num_alignment_inliers_center_aligned``,
      and ``center_alignment_rotation_deg``, the angle between the two alignments'
      rotations (added to every camera's error by the centre-only alignment).

    Also ``num_compared`` (registered and in the reference), ``num_missing`` (reference
    cameras not registered), ``num_reference``, ``num_pairs`` (of reference cameras),
    ``num_pairs_registered``, ``scene_radius`` and ``per_image`` = {name: {"rotation_deg",
    "center_rel", "rotation_deg_center_aligned", "center_rel_center_aligned",
    "relative_rotation_deg_median" (over the camera's registered pairs)}}. Absolute values
    are NaN with fewer than 3 compared cameras, relative ones with fewer than 2.
    """
    sim_c, est_names, ref_names, poses = _alignment(reconstruction, reference, robust)
    radius = reference.radius()
    n_ref = len(reference.cameras)
    n = len(est_names)
    R_est = np.stack([poses[e][0] for e in est_names]) if n else np.zeros((0, 3, 3))
    c_est = (np.stack([-poses[e][0].T @ poses[e][1] for e in est_names]) if n
             else np.zeros((0, 3)))
    R_ref = np.stack([reference.cameras[r].R for r in ref_names]) if n else np.zeros((0, 3, 3))
    c_ref = reference.centers(ref_names)
    num_pairs = n_ref * (n_ref - 1) // 2
    out: dict[str, Any] = {
        "num_compared": n,
        "num_missing": n_ref - len(set(ref_names)),
        "num_reference": n_ref,
        "num_pairs": num_pairs,
        "num_pairs_registered": n * (n - 1) // 2,
        "scene_radius": radius,
    }
    per_image: dict[str, dict[str, float]] = {e: {} for e in est_names}
    out.update(_relative_figures(R_est, c_est, R_ref, c_ref, n_ref, est_names, per_image))
    out.update(_absolute_figures(sim_c, R_est, c_est, R_ref, c_ref, radius, n_ref, est_names,
                                 per_image))
    out["per_image"] = per_image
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
        from sadnet_sfm.handoff.mesh import evaluate_mesh  # OUT/mesh.ply of `sadnet-sfm mesh`

        metrics.update(evaluate_mesh(out_dir, rec, reference))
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
    logger.info("evaluation: %d/%d cameras, rotation median %.3f deg (centre-aligned %.3f), "
                "relative rotation median %.3f deg, AUC@2deg %.3f, centre median %.4f",
                pose["num_compared"], pose["num_reference"], pose["rotation_deg_median"],
                pose["rotation_deg_median_center_aligned"],
                pose["relative_rotation_deg_median"], pose["pose_auc_2deg"],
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
