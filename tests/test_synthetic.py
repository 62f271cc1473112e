"""The synthetic object-in-a-room renderer: exact masks, cameras, determinism, texture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.io.reference import load_reference
from sadnet_sfm.scenes.synthetic import SceneConfig, look_at, render_scene, write_scene


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_views=4, seed=3))


def test_shapes_and_cameras(scene) -> None:
    conf = scene.config
    assert len(scene.images) == len(scene.masks) == len(scene.names) == 4
    assert scene.images[0].shape == (conf.height, conf.width, 3)
    assert scene.images[0].dtype == np.uint8 and scene.masks[0].dtype == bool
    for R, c in zip(scene.R, scene.centers, strict=True):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # the camera looks at the object (near the origin) and stays inside the room
        assert (R @ (np.zeros(3) - c))[2] > 0
        assert np.all(np.abs(c[:2]) < conf.room_half_extent)
        assert conf.floor_z < c[2] < conf.ceiling_z
    assert 2000 <= len(scene.object_mesh.triangles) <= 20000


def test_object_fills_part_of_the_image(scene) -> None:
    cover = [m.mean() for m in scene.masks]
    assert 0.1 < min(cover) and max(cover) < 0.35


def rasterise(scene, i: int, shift_px: float = 0.0) -> np.ndarray:
    """Object silhouette of view i by filling every projected triangle with OpenCV
    (whose pixel centres are at integers: x_cv = x_colmap - 0.5)."""
    verts, tris = np.asarray(scene.object_mesh.vertices), np.asarray(scene.object_mesh.triangles)
    uv = (verts @ scene.R[i].T + scene.t[i]) @ scene.K.T
    uv = uv[:, :2] / uv[:, 2:]
    fixed = np.round((uv - 0.5 + shift_px) * 16).astype(np.int32)  # 4 fractional bits
    out = np.zeros(scene.masks[i].shape, np.uint8)
    for tri in fixed[tris]:
        cv2.fillConvexPoly(out, tri, 1, shift=4)
    return out.astype(bool)


def test_mask_is_the_projection_of_the_object(scene) -> None:
    verts = np.asarray(scene.object_mesh.vertices)
    kernel = np.ones((3, 3), np.uint8)
    for i, mask in enumerate(scene.masks):
        cam = verts @ scene.R[i].T + scene.t[i]
        assert (cam[:, 2] > 0).all()
        uv = cam @ scene.K.T
        uv = uv[:, :2] / uv[:, 2:]
        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        h, w = mask.shape
        assert ((col >= 0) & (col < w) & (row >= 0) & (row < h)).all()
        # every vertex falls in the mask, up to the silhouette's boundary pixels
        assert mask[row, col].mean() > 0.97
        dilated = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
        assert dilated[row, col].all()
        # the mask is the rasterised silhouette (OpenCV also fills pixels the edges
        # touch, so its raster is a little larger), and no half-pixel shift fits better
        raster = rasterise(scene, i)
        iou = (raster & mask).sum() / (raster | mask).sum()
        assert iou > 0.99 and not (mask & ~raster).any()
        for shift in (-0.5, 0.5):
            shifted = rasterise(scene, i, shift)
            assert (shifted & mask).sum() / (shifted | mask).sum() < iou


def test_deterministic_for_a_seed() -> None:
    conf = SceneConfig(num_views=2, width=160, height=120, focal=125.0, seed=7)
    a, b = render_scene(conf), render_scene(conf)
    for x, y in zip(a.images + a.masks, b.images + b.masks, strict=True):
        assert np.array_equal(x, y)
    np.testing.assert_array_equal(a.R, b.R)
    c = render_scene(SceneConfig(num_views=2, width=160, height=120, focal=125.0, seed=8))
    assert not np.array_equal(a.images[0], c.images[0])


def test_texture_does_not_depend_on_the_view() -> None:
    """A 2x zoom (focal 500 vs 250, same cameras) shows the centre of the wide view: the
    solid texture is a fixed function of the 3D point (no per-view normalisation)."""
    kw = {"num_views": 1, "width": 320, "height": 240, "seed": 5}
    wide = render_scene(SceneConfig(focal=250.0, **kw))
    zoom = render_scene(SceneConfig(focal=500.0, **kw))
    crop = wide.images[0][60:180, 80:240].astype(float)
    small = cv2.resize(zoom.images[0], (160, 120), interpolation=cv2.INTER_AREA).astype(float)
    inside = wide.masks[0][60:180, 80:240]
    assert inside.mean() > 0.5  # the object fills most of the compared region
    assert np.abs(crop - small)[inside].mean() < 2.0  # grey levels


def test_room_carries_most_sift_features(scene) -> None:
    sift = cv2.SIFT_create()
    n_in = n_out = 0
    for img, mask in zip(scene.images, scene.masks, strict=True):
        kps = sift.detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
        xy = np.array([k.pt for k in kps])  # OpenCV: pixel centres at integers
        inside = mask[np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int)]
        n_in += int(inside.sum())
        n_out += int((~inside).sum())
    assert n_out > 1000 * len(scene.images) / 4
    assert n_in > 100  # the object is textured too
    assert n_out > 2.5 * n_in


def test_look_at_convention() -> None:
    R, t = look_at(np.array([3.0, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(R @ np.zeros(3) + t, [0, 0, 3.0])  # target straight ahead
    assert (R @ np.array([3.0, 0.0, 1.0]) + t)[1] < 0  # world up is image up (y down)


def test_write_scene(tmp_path, scene) -> None:
    out = write_scene(scene, tmp_path / "s")
    names = sorted(p.name for p in (out / "images").iterdir())
    assert names == scene.names
    mask = cv2.imread(str(out / "masks" / f"{names[1]}.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(mask)) <= {0, 255}
    assert np.array_equal(mask == 255, scene.masks[1])
    img = cv2.imread(str(out / "images" / names[1]))[..., ::-1]
    assert np.array_equal(img, scene.images[1])
    ref = load_reference(out / "reference.json")
    assert ref.names == scene.names and ref.object_mesh == (out / "object.ply").resolve()
    np.testing.assert_allclose(ref.cameras[names[2]].R, scene.R[2], atol=1e-12)
    np.testing.assert_allclose(ref.cameras[names[2]].K, scene.K)
