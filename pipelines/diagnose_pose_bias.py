"""Diagnostic: is an object-only model's rotation error against a full-scene reference in the
matcher, or in the object's own observations?

Three experiments on finished models (e.g. the ``ours/`` and ``colmap_full/`` folders of a
``pipelines/bench_sfm.py`` run on fox):

1. ``--colmap MODEL``: COLMAP's full-scene SIFT model (it matches a full-scene reference to
   ~0.02 deg) with only the points whose every observation is inside the masks (and, as a
   control, only the others), bundle-adjusted from its own poses. Where the object-only
   observations lead away from the reference, no object-only matcher is held at it.
2. ``--ours MODEL``: our model with every pose set to the reference and every point
   re-triangulated from those poses, bundle-adjusted, for several robust losses; the cost
   of that minimum against the cost of our own model's minimum under the same loss. A
   lower cost for ours means the reference is not the best fit to these observations.
3. ``--ours MODEL``: the principal point (and focal length, distortion) refined as well,
   from our poses: where it moves, and what that does to the rotation error.

Intrinsics are kept fixed (as the reference gives them) except in experiment 3.

    python pipelines/diagnose_pose_bias.py \
        --reference ../shared/data/multiview/fox/transforms.json \
        --masks ../shared/data/multiview/fox/masks --ours OUT/ours/sparse/0 \
        --colmap OUT/colmap_full/sparse/0 --json OUT/pose_bias.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import pycolmap  # noqa: E402

from sadnet_sfm.io.images import mask_path_for, read_mask  # noqa: E402
from sadnet_sfm.io.reference import load_reference  # noqa: E402
from sadnet_sfm.sfm.evaluate import pose_error  # noqa: E402
from sadnet_sfm.sfm.mapping import MappingConfig, _final_ba_options  # noqa: E402

LOSSES = [("cauchy", 1.5), ("cauchy", 0.5), ("cauchy", 4.0), ("soft_l1", 1.5), ("trivial", 1.0)]


def _rot(rec: pycolmap.Reconstruction, ref) -> dict:
    e = pose_error(rec, ref)
    keys = ("rotation_deg_median", "rotation_deg_max", "relative_rotation_deg_median",
            "pose_auc_2deg", "rotation_deg_median_center_aligned")
    return {**{k: round(e[k], 4) for k in keys}, "num_registered": rec.num_reg_images()}


def _adjust(rec: pycolmap.Reconstruction, loss: str = "cauchy", scale: float = 1.5,
            focal: bool = False, pp: bool = False, extra: bool = False) -> None:
    conf = MappingConfig(ba_refine_focal_length=focal, ba_refine_principal_point=pp,
                         ba_refine_extra_params=extra, final_ba_loss=loss,
                         final_ba_loss_scale=scale)
    ba = _final_ba_options(conf, ".")
    ba.refine_principal_point = pp
    pycolmap.bundle_adjustment(rec, ba)


def robust_cost(rec: pycolmap.Reconstruction, loss: str, scale: float) -> float:
    """sum over observations of Ceres' rho(squared error) for ``loss`` (scale a).

    Projects every observation, points behind a camera included, as the BA's residual does
    (``sadnet_sfm.sfm.mapping.reprojection_errors`` gives those inf: a re-triangulated
    start from the reference has a few)."""
    total = 0.0
    for im in rec.images.values():
        if not im.has_pose:
            continue
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[0] for o in obs])
        Xc = np.asarray(im.cam_from_world() * np.array([o[1] for o in obs])).reshape(-1, 3)
        proj = np.asarray(rec.cameras[im.camera_id].img_from_cam(Xc)).reshape(-1, 2)
        s = np.sum((proj - xy) ** 2, axis=1)
        a2 = scale * scale
        if loss == "cauchy":
            rho = a2 * np.log1p(s / a2)
        elif loss == "soft_l1":
            rho = 2.0 * a2 * (np.sqrt(1.0 + s / a2) - 1.0)
        else:
            rho = s
        total += float(np.sum(rho))
    return total


def keep_points(rec: pycolmap.Reconstruction, masks: dict[int, np.ndarray], inside: bool,
                min_obs: int) -> int:
    """Delete the points that are not (``inside``) / are (not ``inside``) object points,
    then de-register images left with fewer than ``min_obs`` observations."""
    def in_mask(image_id: int, xy: np.ndarray) -> bool:
        m = masks[image_id]
        x, y = int(xy[0]), int(xy[1])
        return 0 <= x < m.shape[1] and 0 <= y < m.shape[0] and bool(m[y, x])

    drop = []
    for pid, p in rec.points3D.items():
        obj = all(in_mask(e.image_id, rec.images[e.image_id].points2D[e.point2D_idx].xy)
                  for e in p.track.elements)
        if obj != inside:
            drop.append(pid)
    for pid in drop:
        rec.delete_point3D(pid)
    dropped = 0
    for im in list(rec.images.values()):
        if sum(p.has_point3D() for p in im.points2D) < min_obs:
            rec.deregister_frame(im.frame_id)
            dropped += 1
    return dropped


def set_reference_poses(rec: pycolmap.Reconstruction, ref) -> None:
    """Every pose from ``ref``, every point re-triangulated (DLT) from those poses."""
    names = {im.name: i for i, im in rec.images.items()}
    match = ref.match_names(sorted(names))
    poses = {}
    for name, i in names.items():
        c = ref.cameras[match[name]]
        R, t = np.asarray(c.R, np.float64), np.asarray(c.t, np.float64)
        poses[i] = np.hstack([R, t[:, None]])
        rec.frames[rec.images[i].frame_id].rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(R), t)
    bad = []
    for pid, p in rec.points3D.items():
        A = []
        for e in p.track.elements:
            im = rec.images[e.image_id]
            n = np.asarray(rec.cameras[im.camera_id].cam_from_img(
                np.asarray(im.points2D[e.point2D_idx].xy)[None])).reshape(-1)[:2]
            P = poses[e.image_id]
            A += [n[0] * P[2] - P[0], n[1] * P[2] - P[1]]
        X = np.linalg.svd(np.array(A))[2][-1]
        if abs(X[3]) < 1e-12:
            bad.append(pid)
        else:
            p.xyz = X[:3] / X[3]
    for pid in bad:
        rec.delete_point3D(pid)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", type=Path, required=True, help="transforms.json or model")
    ap.add_argument("--masks", type=Path, help="masks folder (needed for --colmap)")
    ap.add_argument("--ours", type=Path, help="an object-only model (sparse/0)")
    ap.add_argument("--colmap", type=Path, help="a full-scene COLMAP model of the same images")
    ap.add_argument("--min-obs", type=int, default=25,
                    help="experiment 1: de-register images with fewer object observations")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    for p in (args.reference, args.ours, args.colmap, args.masks):
        if p is not None and not p.exists():
            sys.exit(f"error: {p} does not exist")
    if args.colmap is not None and args.masks is None:
        sys.exit("error: --colmap needs --masks (object points are those inside the masks)")
    ref = load_reference(args.reference)
    out: dict = {}
    if args.colmap is not None:
        base = pycolmap.Reconstruction(str(args.colmap))
        masks = {i: read_mask(mask_path_for(args.masks, im.name)) for i, im in base.images.items()}
        out["colmap_full"] = {"as_given": _rot(base, ref), "num_points3d": base.num_points3D()}
        for label, inside in (("object_points_only", True), ("background_points_only", False)):
            rec = pycolmap.Reconstruction(str(args.colmap))
            dropped = keep_points(rec, masks, inside, args.min_obs)
            n = rec.num_points3D()
            _adjust(rec)
            out["colmap_full"][label] = {**_rot(rec, ref), "num_points3d": n,
                                         "deregistered": dropped}
        print("1. COLMAP full-scene model, bundle-adjusted from its own poses:")
        for k, v in out["colmap_full"].items():
            print(f"   {k}: {v}")
    if args.ours is not None:
        print("2. our observations: BA from the reference poses vs our own minimum")
        rows = []
        for loss, scale in LOSSES:
            ours = pycolmap.Reconstruction(str(args.ours))
            _adjust(ours, loss, scale)
            start = pycolmap.Reconstruction(str(args.ours))
            set_reference_poses(start, ref)
            _adjust(start, loss, scale)
            row = {"loss": loss, "scale": scale,
                   "ours": {**_rot(ours, ref), "cost": round(robust_cost(ours, loss, scale), 1)},
                   "from_reference": {**_rot(start, ref),
                                      "cost": round(robust_cost(start, loss, scale), 1)}}
            rows.append(row)
            print(f"   {loss} {scale}: ours {row['ours']}, from the reference "
                  f"{row['from_reference']}")
        out["ours_vs_reference_start"] = rows
        print("3. intrinsics refined from our poses (focal, principal point, distortion):")
        rows = []
        for focal, pp, extra in ((False, True, False), (True, True, False), (True, True, True),
                                 (False, False, True)):
            rec = pycolmap.Reconstruction(str(args.ours))
            before = np.asarray(next(iter(rec.cameras.values())).params).tolist()
            _adjust(rec, focal=focal, pp=pp, extra=extra)
            after = np.asarray(next(iter(rec.cameras.values())).params).tolist()
            row = {"focal": focal, "principal_point": pp, "extra": extra, **_rot(rec, ref),
                   "params_before": before, "params_after": after}
            rows.append(row)
            print(f"   focal={focal} pp={pp} extra={extra}: {_rot(rec, ref)}, params "
                  f"{np.round(after[:4], 2).tolist()} (were {np.round(before[:4], 2).tolist()})")
        out["intrinsics_refined"] = rows
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
