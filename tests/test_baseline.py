"""COLMAP SIFT baseline on a tiny rendered scene (no data needed).

The scene: a concave cube corner (faces x = 0, y = 0, z = 0 of [0, 2]^3) with a random
multi-scale texture, ray-cast into pinhole cameras placed around the (1, 1, 1) diagonal.
``render_corner_scene`` is also used by the pipeline tests.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image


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


def render_corner_scene(
    out_dir: Path,
    n_images: int = 6,
    width: int = 320,
    height: int = 240,
    focal: float = 300.0,
    seed: int = 0,
    masks: bool = True,
) -> dict:
    """Render ``images/*.png`` (and ``masks/<name>.png``: True = corner faces).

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


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||s R src + t - dst|| (Umeyama 1991); (N, 3) each."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(xd.T @ xs / len(src))
    e = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ e @ vt
    s = float(np.trace(np.diag(d) @ e) / (xs**2).sum(1).mean())
    return s, r, mu_d - s * r @ mu_s


def sim3_centre_error(rec, names: list[str], centres: np.ndarray) -> float:
    """Max distance of Sim(3)-aligned camera centres to the truth, relative to the spread
    (inf with fewer than 3 registered images)."""
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    common = [i for i, n in enumerate(names) if n in by_name]
    if len(common) < 3:
        return float("inf")
    est = np.array([by_name[names[i]].projection_center() for i in common])
    gt = centres[common]
    s, r, t = umeyama(est, gt)
    aligned = s * est @ r.T + t
    return float(np.abs(aligned - gt).max() / np.linalg.norm(gt - gt.mean(0), axis=1).mean())


def test_colmap_sift_baseline(tmp_path):
    import pycolmap

    from sadnet_sfm.sfm.baseline import run_colmap_sift
    from sadnet_sfm.sfm.report import load_report

    scene = render_corner_scene(tmp_path / "scene")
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
    assert sim3_centre_error(rec, scene["names"], scene["centres"]) < 2e-2
    with pytest.raises(FileExistsError, match="overwrite"):
        run_colmap_sift(scene["images"], out)


def test_colmap_sift_baseline_applies_masks(tmp_path):
    """Masks named <stem>.png (not COLMAP's <name>.png) restrict SIFT to the mask."""
    import pycolmap

    from sadnet_sfm.sfm.baseline import run_colmap_sift

    scene = render_corner_scene(tmp_path / "scene", n_images=3, masks=False)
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
