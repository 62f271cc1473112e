"""OpenCV SIFT + RootSIFT (features/sift.py), shared by the SIFT matcher, the pose
refinement and the canonical frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.features.sift import detect_rootsift, rootsift_normalise


def test_keypoints_in_the_mask_with_rootsift_descriptors(grey_texture) -> None:
    grey = grey_texture(240, 320)
    mask = np.zeros(grey.shape, bool)
    mask[40:200, 60:260] = True
    found = detect_rootsift(grey, mask, max_features=500)
    n = len(found.keypoints)
    assert 100 < n <= 500
    assert found.keypoints.dtype == np.float32 and found.descriptors.shape == (n, 128)
    assert found.angles.shape == (n,)
    xy = np.rint(found.keypoints).astype(int)
    assert mask[xy[:, 1], xy[:, 0]].all()
    # RootSIFT of OpenCV's own descriptors: sqrt of the L1-normalised SIFT, unit rows
    img8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
    kps, desc = cv2.SIFT_create(nfeatures=500).detectAndCompute(img8, mask.astype(np.uint8) * 255)
    np.testing.assert_array_equal(found.keypoints, np.array([k.pt for k in kps], np.float32))
    want = np.sqrt(desc / desc.sum(axis=1, keepdims=True))
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(found.descriptors, want, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(found.descriptors, axis=1), 1.0, atol=1e-5)
    # a uint8 image is used as it is; the float image is rounded to the same uint8
    again = detect_rootsift(img8, mask, max_features=500)
    np.testing.assert_array_equal(again.descriptors, found.descriptors)


def test_too_few_keypoints_give_an_empty_result(grey_texture) -> None:
    grey = grey_texture(240, 320)
    empty = detect_rootsift(grey, np.zeros(grey.shape, bool))
    assert empty.keypoints.shape == (0, 2) and empty.descriptors.shape == (0, 128)
    assert empty.angles.shape == (0,)
    whole = detect_rootsift(grey, None, max_features=50)
    assert len(whole.keypoints) >= 50
    assert len(detect_rootsift(grey, None, 50, min_keypoints=10_000).keypoints) == 0


def test_bad_shapes_and_zero_rows() -> None:
    with pytest.raises(ValueError, match="grey"):
        detect_rootsift(np.zeros((10, 10, 3), np.uint8), None)
    with pytest.raises(ValueError, match="same size"):
        detect_rootsift(np.zeros((10, 10), np.uint8), np.ones((5, 5), bool))
    out = rootsift_normalise(np.zeros((2, 128), np.float32))
    assert out.dtype == np.float32 and not np.isnan(out).any()
