"""Dense-descriptor registry and the RootSIFT backend (the deep feature of eq. 12)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.features import (
    DenseDescriptor,
    RootSIFT,
    base,
    get_descriptor,
    list_descriptors,
    register_descriptor,
)
from sadnet_sfm.matching.hdm import extract_features
from sadnet_sfm.sroi.grid import sroi_grid_keypoints


def test_registry(monkeypatch):
    # load every backend into the real registry first: a backend module imported while the
    # copy below is in place would register there only, and (cached) never again, which
    # broke tests that ran after this one and used another backend
    list_descriptors()
    monkeypatch.setattr(base, "_REGISTRY", dict(base._REGISTRY))  # keep the test's entry local
    assert "rootsift" in list_descriptors()
    d = get_descriptor("rootsift", patch_size=24)
    assert isinstance(d, RootSIFT) and isinstance(d, DenseDescriptor)
    assert d.name == "rootsift" and d.dim == 128 and d.patch_size == 24
    with pytest.raises(ValueError, match="rootsift"):
        get_descriptor("no-such-descriptor")

    @register_descriptor("test-constant")
    class Constant:
        name = "test-constant"
        dim = 2

        def __call__(self, image, keypoints):
            return np.tile(np.float32([1, 0]), (len(keypoints), 1))

    assert "test-constant" in list_descriptors()
    assert get_descriptor("test-constant")(np.zeros((4, 4)), np.zeros((3, 2))).shape == (3, 2)
    with pytest.raises(ValueError, match="already registered"):
        register_descriptor("rootsift")(Constant)


def test_rootsift_properties_and_shift_invariance(grey_texture):
    h, w = 160, 200
    img = grey_texture(h, w)
    shift = (3.4, -1.6)
    a = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    img2 = cv2.warpAffine(img, a, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    f = sroi_grid_keypoints(img, np.ones((h, w), bool))
    inner = (f.keypoints[:, 0] > 24) & (f.keypoints[:, 0] < w - 24)
    inner &= (f.keypoints[:, 1] > 24) & (f.keypoints[:, 1] < h - 24)
    kp = f.keypoints[inner]
    desc = get_descriptor("rootsift")
    d1 = desc(img, kp)
    d2 = desc(img2, kp + np.float32(shift))
    assert d1.shape == (len(kp), 128) and d1.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d1, axis=1), 1.0, atol=1e-5)
    assert (d1 >= 0).all()
    np.testing.assert_array_equal(d1, desc(img, kp))  # deterministic
    same = (d1 * d2).sum(1)
    other = (d1 * np.roll(d2, 7, axis=0)).sum(1)
    assert np.median(same) > 0.98 and np.median(other) < 0.93  # smooth texture: high baseline
    # nearest neighbours recover the correspondence
    assert ((d1 @ d2.T).argmax(1) == np.arange(len(kp))).mean() > 0.95
    assert desc(img, np.zeros((0, 2), np.float32)).shape == (0, 128)
    rotated = get_descriptor("rootsift", upright=False)(img, kp)
    np.testing.assert_allclose(np.linalg.norm(rotated, axis=1), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="grey"):
        desc(np.zeros((8, 8, 3), np.float32), kp[:1])


def test_extract_features_end_to_end(grey_texture):
    h, w = 96, 128
    img = grey_texture(h, w, 2)
    yy, xx = np.mgrid[:h, :w]
    mask = (xx - 64) ** 2 + (yy - 48) ** 2 <= 40**2
    f = extract_features(img, mask, get_descriptor("rootsift"))
    assert f.descriptors.shape == (len(f), 128) and f.hol.shape == (len(f), 116)
    assert f.hol.dtype == np.float32 and len(f) == f.cell_mask.sum()
