"""Shared synthetic ground truth for the tests, offered as fixtures.

- ``pinhole_camera()``: the PINHOLE camera (640 x 480, f = 500 px, focal prior) of
  ``point_scene``;
- ``point_scene(n_images, n_points, seed)``: random 3-D points seen by cameras on an arc,
  with exact keypoints and matches (no images);
- ``point_database(root, n_images)``: that scene written to ``root/database.db`` with our
  verified two-view geometries (and an empty ``root/images``);
- ``corner_scene(out_dir, ...)``: images (and masks) of a textured concave cube corner
  ray-cast into pinhole cameras;
- ``synthetic_run(root, ...)``: a finished run folder on the rendered demo scene (true
  cameras, object and room points, database, report.json);
- ``centre_error(rec, names, centres)``: camera-centre error after a Sim(3) alignment;
- ``grey_texture(h, w, seed)``: float32 (H, W) in [0, 1], blurred noise at two scales
  (SIFT-friendly texture).

Each fixture returns a function, so that a test picks its own sizes and folder.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2  # before pycolmap (PNG writing)
import numpy as np
import pycolmap
import pytest
from PIL import Image

# ---- points seen by cameras on an arc (database, mapping) --------------------------------

W, H, F = 640, 480, 500.0


def _pinhole_camera() -> pycolmap.Camera:
    cam = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2])
    cam.has_prior_focal_length = True
    return cam


def _look_at_origin(centre: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``centre`` looking at the origin (y down)."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _point_scene(n_images: int = 6, n_points: int = 400, seed: int = 0):
    """Random points in a unit cube seen by cameras on an arc; exact projections.

    Returns (names, centres (N, 3), keypoints name -> (P, 2) ours, matches pair -> (K, 2)).
    Keypoint order is shuffled per image so that matches are not the identity.
    """
    from sadnet_sfm.matching.pairs import pairs_exhaustive

    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1.0, 1.0, size=(n_points, 3))
    names, centres, keypoints, order = [], [], {}, {}
    for i in range(n_images):
        ang = np.deg2rad(-40.0 + 80.0 * i / (n_images - 1))
        c = np.array([4.0 * np.sin(ang), -0.5 + 0.2 * i / n_images, -4.0 * np.cos(ang)])
        R = _look_at_origin(c)
        pc = (pts - c) @ R.T
        uv = F * pc[:, :2] / pc[:, 2:3] + np.array([W / 2, H / 2])  # COLMAP pixels
        assert np.all(pc[:, 2] > 0) and np.all((uv > 0) & (uv < [W, H]))
        perm = rng.permutation(n_points)
        name = f"img_{i:02d}.png"
        names.append(name)
        centres.append(c)
        keypoints[name] = (uv[perm] - 0.5).astype(np.float32)  # ours: centres at integers
        order[name] = np.argsort(perm)  # point index -> keypoint index
    matches = {
        (a, b): np.stack([order[a], order[b]], axis=1).astype(np.int64)
        for a, b in pairs_exhaustive(names)
    }
    return names, np.array(centres), keypoints, matches


def _point_database(root: Path, n_images: int = 6) -> tuple[Path, list[str], np.ndarray]:
    """``root/database.db`` of :func:`_point_scene` with our verified geometries, one shared
    camera, and an empty ``root/images``. Returns (database, names, centres)."""
    from sadnet_sfm.sfm.database import (
        VerificationConfig,
        estimate_two_view_geometries,
        write_database,
        write_two_view_geometries,
    )

    names, centres, kps, matches = _point_scene(n_images=n_images)
    cams = {n: _pinhole_camera() for n in names}
    db_path = Path(root) / "database.db"
    write_database(db_path, [(n, cams[n]) for n in names], kps, matches, shared_camera=True)
    write_two_view_geometries(db_path, estimate_two_view_geometries(cams, kps, matches,
                                                                    VerificationConfig()))
    (Path(root) / "images").mkdir()
    return db_path, names, centres


# ---- Sim(3) camera-centre error -----------------------------------------------------------


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||s R src + t - dst|| (Umeyama 1991); (N, 3) each."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(xd.T @ xs / len(src))
    e = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / (xs**2).sum(1).mean())
    return s, r, mu_d - s * r @ mu_s


def _centre_error(rec: pycolmap.Reconstruction, names: list[str], centres: np.ndarray) -> float:
    """Max distance of Sim(3)-aligned camera centres to the truth, relative to the spread
    (inf with fewer than 3 registered images)."""
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    common = [i for i, n in enumerate(names) if n in by_name]
    if len(common) < 3:
        return float("inf")
    est = np.array([by_name[names[i]].projection_center() for i in common])
    gt = np.asarray(centres)[common]
    s, r, t = _umeyama(est, gt)
    aligned = s * est @ r.T + t
    return float(np.abs(aligned - gt).max() / np.linalg.norm(gt - gt.mean(0), axis=1).mean())


# ---- textures and the textured cube corner (rendered images) ---------------------------------


def _grey_texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (1.5, 4.0):
        img += cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), s)
    img -= img.min()
    return img / img.max()


def _texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    tex = np.zeros((size, size), np.float32)
    for s, w in ((4, 0.4), (16, 0.3), (64, 0.2), (256, 0.1)):
        t = rng.random((s, s)).astype(np.float32)
        tex += w * cv2.resize(t, (size, size), interpolation=cv2.INTER_CUBIC)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return tex


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, 0.0, 1.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _corner_scene(
    out_dir: Path,
    n_images: int = 6,
    width: int = 320,
    height: int = 240,
    focal: float = 300.0,
    seed: int = 0,
    masks: bool = True,
) -> dict:
    """Render ``images/*.png`` (and ``masks/<name>.png``: True = corner faces) of a concave
    cube corner (faces x = 0, y = 0, z = 0 of [0, 2]^3, random multi-scale texture) seen by
    pinhole cameras around the (1, 1, 1) diagonal.

    Returns {"images": dir, "masks": dir or None, "centres": (N, 3), "names": [...],
    "K": (3, 3) (COLMAP convention: principal point at (W/2, H/2))}.
    """
    rng = np.random.default_rng(seed)
    textures = [_texture(rng) for _ in range(3)]
    img_dir, mask_dir = Path(out_dir) / "images", Path(out_dir) / "masks"
    img_dir.mkdir(parents=True, exist_ok=True)
    if masks:
        mask_dir.mkdir(parents=True, exist_ok=True)
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    target = np.array([0.8, 0.8, 0.8])
    centres, names = [], []
    for i in range(n_images):
        a = np.deg2rad(20 + 50 * i / max(n_images - 1, 1))
        c = np.array([np.cos(a), np.sin(a), 0.9]) * 5.0 + 0.3
        R = _look_at(c, target)
        d = rays_cam @ R  # world directions (R^T d_cam)
        best_t = np.full(d.shape[:2], np.inf)
        val = np.zeros(d.shape[:2], np.float32)
        for ax in range(3):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -c[ax] / d[..., ax]
            p = c + t[..., None] * d
            others = [k for k in range(3) if k != ax]
            ok = (t > 0) & np.all((p[..., others] >= 0) & (p[..., others] <= 2), axis=-1)
            ok &= t < best_t
            tex = textures[ax]
            s = tex.shape[0] - 1
            mx = (p[..., others[0]] / 2 * s).astype(np.float32)
            my = (p[..., others[1]] / 2 * s).astype(np.float32)
            mx[~ok], my[~ok] = 0, 0
            sample = cv2.remap(tex, mx, my, cv2.INTER_LINEAR)
            val[ok] = sample[ok] * (0.7 + 0.1 * ax)
            best_t[ok] = t[ok]
        hit = np.isfinite(best_t)
        img = np.where(hit, val, 0.0)
        rgb = np.clip(np.stack([img, img * 0.9, img * 0.8], -1) * 255, 0, 255).astype(np.uint8)
        name = f"view_{i:02d}.png"
        Image.fromarray(rgb).save(img_dir / name)
        if masks:
            Image.fromarray(hit.astype(np.uint8) * 255).save(mask_dir / f"{name}.png")
        centres.append(c)
        names.append(name)
    return {
        "images": img_dir,
        "masks": mask_dir if masks else None,
        "centres": np.array(centres),
        "names": names,
        "K": K,
    }


# ---- a finished run on the rendered demo scene (hand-off, viewer, mesh) --------------------


def _synthetic_run(root: Path, num_views: int = 4, width: int = 160, height: int = 120,
                   focal: float = 130.0, surface_step: int = 25) -> dict[str, Any]:
    """A run folder ``root/out`` on the rendered demo scene: ``sparse/0`` with the true
    cameras, object points (mesh vertices) and room points (mostly outside the masks),
    ``database.db`` (keypoints = the observations; matches of consecutive images = the
    shared tracks plus 10 wrong ones; verified inliers = the shared tracks) and a
    ``report.json`` naming the images and masks folders."""
    from sadnet_sfm.io.reference import load_reference
    from sadnet_sfm.scenes.synthetic import SceneConfig, render_scene, write_scene
    from sadnet_sfm.sfm.database import write_database
    from sadnet_sfm.sfm.evaluate import reconstruction_from_reference

    scene = render_scene(SceneConfig(num_views=num_views, width=width, height=height,
                                     focal=focal, supersample=1))
    write_scene(scene, root / "scene")
    ref = load_reference(root / "scene" / "reference.json")
    obj = np.asarray(scene.object_mesh.vertices)[::surface_step]
    room = np.random.default_rng(0).uniform(-3.5, 3.5, (40, 3))
    room = room[np.abs(room).max(axis=1) > 1.5]  # away from the object
    rec = reconstruction_from_reference(ref, np.concatenate([obj, room]))
    out = root / "out"
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write(str(out / "sparse" / "0"))
    (out / "report.json").write_text(json.dumps({"extra": {
        "images_dir": str(root / "scene" / "images"),
        "masks_dir": str(root / "scene" / "masks")}}))
    by_name = {im.name: im for im in rec.images.values()}
    kps = {n: np.array([p.xy for p in by_name[n].points2D]).reshape(-1, 2) - 0.5
           for n in scene.names}
    rng = np.random.default_rng(1)
    matches, tvgs = {}, {}
    for a, b in zip(scene.names[:-1], scene.names[1:], strict=True):
        ia, ib = by_name[a].image_id, by_name[b].image_id
        good = []
        for p in rec.points3D.values():
            els = {el.image_id: el.point2D_idx for el in p.track.elements}
            if ia in els and ib in els:
                good.append((els[ia], els[ib]))
        good = np.array(good, dtype=np.int64).reshape(-1, 2)
        bad = np.stack([rng.integers(0, len(kps[a]), 10), rng.integers(0, len(kps[b]), 10)], 1)
        matches[(a, b)] = np.concatenate([good, bad])
        tvg = pycolmap.TwoViewGeometry()
        tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        tvg.inlier_matches = good.astype(np.uint32)
        tvgs[(a, b)] = tvg
    cams = [(n, rec.cameras[by_name[n].camera_id]) for n in scene.names]
    write_database(out / "database.db", cams, kps, matches, two_view_geometries=tvgs)
    masks = {n: cv2.imread(str(root / "scene" / "masks" / f"{n}.png"), 0) > 0
             for n in scene.names}
    return {"out": out, "rec": rec, "masks": masks, "scene": scene, "surface": obj,
            "root": root}


# ---- fixtures --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pinhole_camera() -> Callable[[], pycolmap.Camera]:
    return _pinhole_camera


@pytest.fixture(scope="module")
def point_scene() -> Callable[..., tuple]:
    return _point_scene


@pytest.fixture(scope="module")
def point_database() -> Callable[..., tuple[Path, list[str], np.ndarray]]:
    return _point_database


@pytest.fixture(scope="module")
def centre_error() -> Callable[[pycolmap.Reconstruction, list[str], np.ndarray], float]:
    return _centre_error


@pytest.fixture(scope="module")
def grey_texture() -> Callable[..., np.ndarray]:
    return _grey_texture


@pytest.fixture(scope="module")
def corner_scene() -> Callable[..., dict]:
    return _corner_scene


@pytest.fixture(scope="module")
def synthetic_run() -> Callable[..., dict[str, Any]]:
    return _synthetic_run
