"""Loaders of ../shared/data/multiview/{lego,fox}: counts, pose conventions, outputs."""

from __future__ import annotations

import numpy as np
import pytest

from datasets.multiview import (
    DEFAULT_DATA_ROOT,
    data_root,
    load_fox,
    load_lego,
    multiview_root,
    prepare_fox,
    prepare_lego,
    read_lego_rgba,
    reference_intrinsics,
)
from sadnet_sfm.io.images import read_mask
from sadnet_sfm.io.reference import (
    CameraReference,
    colmap_w2c_to_opengl_c2w,
    load_reference,
    save_reference,
)

LEGO = multiview_root("lego")
FOX = multiview_root("fox")
needs_lego = pytest.mark.skipif(LEGO is None, reason=f"lego set absent under {DEFAULT_DATA_ROOT}")
needs_fox = pytest.mark.skipif(FOX is None, reason=f"fox set absent under {DEFAULT_DATA_ROOT}")


def triangulate_mask_centroids(mset, masks: dict[str, np.ndarray]) -> np.ndarray:
    """The 3D point closest (least squares) to the rays through the masks' centroids."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for name, mask in masks.items():
        cam = mset.cameras[name]
        ys, xs = np.nonzero(mask)
        ray = cam.R.T @ np.linalg.inv(cam.K) @ np.array([xs.mean() + 0.5, ys.mean() + 0.5, 1])
        ray /= np.linalg.norm(ray)
        P = np.eye(3) - np.outer(ray, ray)
        A += P
        b += P @ cam.center
    return np.linalg.solve(A, b)


def check_poses_consistent(mset, masks: dict[str, np.ndarray]) -> None:
    """The triangulated object centre lies in front of every camera and inside its mask
    (fails for a wrong axis convention: the rays would not meet)."""
    X = triangulate_mask_centroids(mset, masks)
    for name, mask in masks.items():
        cam = mset.cameras[name]
        assert (cam.R @ X + cam.t)[2] > 0, name
        u, v = cam.project(X[None])[0]
        assert mask[int(v), int(u)], name


def test_data_root_helpers(tmp_path) -> None:
    assert data_root(tmp_path / "nope") is None
    assert multiview_root("lego", tmp_path) is None
    with pytest.raises(FileNotFoundError, match="transforms_train.json"):
        load_lego(tmp_path)
    with pytest.raises(FileNotFoundError, match="transforms.json"):
        load_fox(tmp_path)


@needs_lego
def test_lego_loader() -> None:
    lego = load_lego(LEGO)
    assert len(lego.image_names) == 50 and "r_0.png" in lego.image_names
    assert "r_1.png" not in lego.image_names  # odd frames are listed but absent
    assert all(p.is_file() for p in lego.image_paths)
    f = 0.5 * 800 / np.tan(0.5 * 0.6911112070083618)
    for name, cam in lego.cameras.items():
        assert (cam.width, cam.height) == (800, 800)
        np.testing.assert_allclose(cam.K, [[f, 0, 400], [0, f, 400], [0, 0, 1]])
        # the cameras look at the origin (the object centre): it projects to the image
        # centre and lies in front of the camera
        assert (cam.R @ np.zeros(3) + cam.t)[2] > 0, name
        np.testing.assert_allclose(cam.project(np.zeros((1, 3)))[0], [400, 400], atol=0.05)
        np.testing.assert_allclose(np.linalg.norm(cam.center), 4.031, atol=0.01)
    masks = {n: read_lego_rgba(lego.image_dir / n)[1] for n in lego.image_names[::5]}
    check_poses_consistent(lego, masks)


@needs_lego
def test_lego_round_trip_matches_the_json() -> None:
    import json

    frames = json.loads((LEGO / "transforms_train.json").read_text())["frames"]
    c2w = {f["file_path"].split("/")[-1] + ".png": np.array(f["transform_matrix"])
           for f in frames}
    lego = load_lego(LEGO)
    for name, cam in list(lego.cameras.items())[:10]:
        np.testing.assert_allclose(colmap_w2c_to_opengl_c2w(cam.R, cam.t), c2w[name],
                                   atol=1e-6)


@needs_lego
def test_prepare_lego(tmp_path) -> None:
    from PIL import Image

    prepared = prepare_lego(LEGO, tmp_path / "lego")
    out = tmp_path / "lego"
    assert prepared.images_dir == out / "images" and prepared.masks_dir == out / "masks"
    assert prepared.reference == out / "reference.json"
    names = sorted(p.name for p in (out / "images").iterdir())
    assert len(names) == 50
    rgb = np.asarray(Image.open(out / "images" / "r_0.png"))
    mask = np.asarray(Image.open(out / "masks" / "r_0.png.png"))
    assert rgb.shape == (800, 800, 3) and mask.shape == (800, 800)
    assert set(np.unique(mask)) <= {0, 255}
    assert (rgb[~(mask > 0)] == 128).mean() > 0.95  # grey background outside the object
    assert 0.05 < (mask > 0).mean() < 0.6
    ref = load_reference(out / "reference.json")
    assert ref.names == names
    lego = load_lego(LEGO, tmp_path / "lego")  # reuses the prepared folder
    assert lego.masks_dir == out / "masks" and lego.mask_path("r_0.png").is_file()


@needs_fox
def test_fox_loader(tmp_path) -> None:
    fox = load_fox(FOX)
    assert len(fox.image_names) == 50 and fox.image_names[0] == "0001.jpg"
    assert all(p.is_file() for p in fox.image_paths)
    assert all(fox.mask_path(n).is_file() for n in fox.image_names)
    cam = fox.cameras["0001.jpg"]
    assert (cam.width, cam.height) == (1080, 1920)
    np.testing.assert_allclose(cam.K[0], [1375.52, 0, 554.558])
    np.testing.assert_allclose(cam.distortion, [0.0578421, -0.0805099, -0.000980296,
                                                0.00015575])
    masks = {n: read_mask(fox.mask_path(n)) for n in fox.image_names[::4]}
    check_poses_consistent(fox, masks)
    prepared = prepare_fox(FOX, tmp_path / "fox")
    assert prepared.images_dir == FOX / "images" and prepared.masks_dir == FOX / "masks"
    ref = load_reference(prepared.reference)
    assert ref.names == fox.image_names
    np.testing.assert_allclose(ref.cameras["0001.jpg"].t, cam.t)


def test_reference_intrinsics(tmp_path):
    K = np.array([[500.0, 0, 320.5], [0, 502.0, 240.25], [0, 0, 1]])
    cam = CameraReference(np.eye(3), np.zeros(3), K, 640, 480)
    save_reference({"a.png": cam, "b.png": cam}, tmp_path / "pin.json")
    assert reference_intrinsics(tmp_path / "pin.json") == ("PINHOLE", [500.0, 502.0, 320.5,
                                                                       240.25])
    dist = CameraReference(np.eye(3), np.zeros(3), K, 640, 480, np.array([0.1, -0.2, 0, 0.01]))
    save_reference({"a.png": dist}, tmp_path / "cv.json")
    model, params = reference_intrinsics(tmp_path / "cv.json")
    assert model == "OPENCV" and np.allclose(params, [500, 502, 320.5, 240.25, 0.1, -0.2, 0, 0.01])
    other = CameraReference(np.eye(3), np.zeros(3), K * [[1.1], [1], [1]], 640, 480)
    save_reference({"a.png": cam, "b.png": other}, tmp_path / "mixed.json")
    with pytest.raises(ValueError, match="do not share"):
        reference_intrinsics(tmp_path / "mixed.json")
