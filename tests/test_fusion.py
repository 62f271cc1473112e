"""Classical fusion: shape/dtype, identity on equal inputs, colour kept, registry."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.fusion.classical import fuse, get_fuser, list_fusers


def _texture(shape, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 1, size=shape).astype(np.float32)


def test_laplacian_equal_inputs_is_identity():
    x = _texture((37, 53))
    out = get_fuser("laplacian")(x, x)
    assert out.shape == x.shape and out.dtype == np.float32
    np.testing.assert_allclose(out, x, atol=1e-5)


def test_fuse_grey_and_colour_shapes_dtypes():
    vis = (_texture((40, 60, 3), 1) * 255).astype(np.uint8)
    ir = (_texture((40, 60), 2) * 255).astype(np.uint8)
    out = fuse(ir, vis)
    assert out.shape == vis.shape and out.dtype == np.uint8
    grey = fuse(ir, vis[..., 0])
    assert grey.shape == (40, 60) and grey.dtype == np.uint8
    fl = fuse(ir.astype(np.float32) / 255, vis.astype(np.float32) / 255, method="average")
    assert fl.dtype == np.float32 and fl.shape == vis.shape


def test_fuse_equal_luminance_returns_visible_colour():
    import cv2

    vis = (_texture((32, 48, 3), 3) * 255).astype(np.uint8)
    y = cv2.cvtColor(vis.astype(np.float32) / 255, cv2.COLOR_RGB2YCrCb)[..., 0]
    out = fuse(y, vis)
    assert np.abs(out.astype(int) - vis.astype(int)).max() <= 1


def test_fuse_keeps_hot_object_and_visible_outside_valid():
    vis = np.full((64, 64), 0.3, np.float32)
    ir = np.zeros((64, 64), np.float32)
    ir[20:40, 20:40] = 1.0
    out = fuse(ir, vis)
    assert out[30, 30] > 0.6 and abs(out[5, 5] - 0.3) < 0.2
    valid = np.zeros((64, 64), bool)
    np.testing.assert_allclose(fuse(ir, vis, valid=valid), vis, atol=1e-5)


def test_registry_and_errors():
    assert {"laplacian", "average"} <= set(list_fusers())
    with pytest.raises(ValueError, match="unknown fusion"):
        get_fuser("nope")
    with pytest.raises(ValueError, match="differ in size"):
        fuse(np.zeros((4, 4)), np.zeros((5, 5)))
