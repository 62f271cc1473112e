"""Image, mask and camera I/O."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from sadnet_sfm.io.images import (
    camera_for_image,
    list_images,
    mask_path_for,
    read_grey,
    read_image,
    read_mask,
)


def _write(path, arr):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)
    return path


def test_list_images_sorted_and_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list_images(tmp_path / "nope")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="no images"):
        list_images(tmp_path)
    img = np.zeros((4, 5, 3), np.uint8)
    for n in ["b.PNG", "a.jpg", "sub/c.png"]:
        _write(tmp_path / n, img)
    assert list_images(tmp_path) == ["a.jpg", "b.PNG", "sub/c.png"]


def test_read_image_rgba_composite_and_unreadable(tmp_path):
    rgba = np.zeros((2, 3, 4), np.uint8)
    rgba[0, 0] = [10, 20, 30, 255]  # opaque
    rgba[1, 2] = [200, 200, 200, 0]  # transparent
    p = _write(tmp_path / "a.png", rgba)
    out = read_image(p, background=(0, 0, 255))
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 0], [10, 20, 30])
    np.testing.assert_array_equal(out[1, 2], [0, 0, 255])
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    with pytest.raises(ValueError, match="bad.png"):
        read_image(bad)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_image(tmp_path / "missing.png")


def test_read_grey_resizes(tmp_path):
    p = _write(tmp_path / "a.png", np.full((100, 200, 3), 255, np.uint8))
    g, s = read_grey(p)
    assert g.shape == (100, 200) and g.dtype == np.float32 and s == 1.0
    assert np.allclose(g, 1.0)
    g, s = read_grey(p, max_size=50)
    assert max(g.shape) <= 50 and g.shape == (25, 50) and s == pytest.approx(0.25)


def test_masks_naming_and_shape(tmp_path):
    m = np.zeros((6, 8), np.uint8)
    m[2:4, 3:6] = 255
    _write(tmp_path / "masks" / "img.jpg.png", m)
    p = mask_path_for(tmp_path / "masks", "img.jpg")
    assert p.name == "img.jpg.png"
    mask = read_mask(p, (6, 8))
    assert mask.dtype == bool and mask.sum() == 6 and mask[2, 3]
    _write(tmp_path / "masks" / "other.png", m)
    assert mask_path_for(tmp_path / "masks", "other.jpg").name == "other.png"
    with pytest.raises(FileNotFoundError, match="missing.jpg.png"):
        mask_path_for(tmp_path / "masks", "missing.jpg")
    with pytest.raises(ValueError, match=r"img.jpg.png.*\(6, 8\).*\(12, 16\).*nearest"):
        read_mask(p, (12, 16))
    # a mask of the image turned by 90 deg (a sideways-stored phone photo): say so
    with pytest.raises(ValueError, match=r"\(6, 8\).*\(8, 6\).*EXIF orientation"):
        read_mask(p, (8, 6))


def test_camera_for_image(tmp_path):
    p = _write(tmp_path / "a.png", np.zeros((40, 60, 3), np.uint8))
    cam = camera_for_image(p, 60, 40)
    assert cam.model.name == "SIMPLE_RADIAL"
    assert cam.params[0] == pytest.approx(1.2 * 60) and not cam.has_prior_focal_length
    cam = camera_for_image(p, 60, 40, {"fx": 50, "fy": 51, "cx": 29.5, "cy": 19.5})
    assert cam.model.name == "PINHOLE" and cam.has_prior_focal_length
    np.testing.assert_allclose(cam.params, [50, 51, 30, 20])  # +0.5 to COLMAP's origin
    cam = camera_for_image(p, 60, 40, {"model": "OPENCV", "params": [50, 50, 30, 20, 0.1, 0, 0, 0]})
    assert cam.model.name == "OPENCV"
    with pytest.raises(ValueError, match="intrinsics"):
        camera_for_image(p, 60, 40, {"f": 3})


def test_camera_from_exif(tmp_path):
    img = Image.fromarray(np.zeros((40, 60, 3), np.uint8))
    exif = Image.Exif()
    exif[0xA405] = 36  # FocalLengthIn35mmFilm -> f = max(W, H)
    p = tmp_path / "e.jpg"
    img.save(p, exif=exif)
    cam = camera_for_image(p, 60, 40)
    assert cam.params[0] == pytest.approx(60.0) and cam.has_prior_focal_length
