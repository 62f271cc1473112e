"""Table III metrics (AG, CE, EI, MI, SSIM, CT) and the end-point error on hand-made arrays."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.fusion.metrics import (
    average_gradient,
    contrast,
    cross_entropy,
    edge_intensity,
    epe,
    fusion_metrics,
    mutual_information,
    ssim,
)


def test_average_gradient_of_ramps():
    ramp = np.tile(np.arange(20, dtype=np.float64) * 3.0, (10, 1))  # dx = 3, dy = 0
    assert average_gradient(ramp) == pytest.approx(3.0 / np.sqrt(2.0))
    diag = ramp + np.arange(10)[:, None] * 4.0  # dx = 3, dy = 4
    assert average_gradient(diag) == pytest.approx(5.0 / np.sqrt(2.0))
    assert average_gradient(np.full((5, 5), 7.0)) == 0.0


def test_edge_intensity_of_ramp():
    ramp = np.tile(np.arange(12, dtype=np.float64) * 2.0, (8, 1))
    # Sobel x of a ramp of slope s: (1 + 2 + 1) * 2 s = 8 s; Sobel y = 0
    assert edge_intensity(ramp) == pytest.approx(16.0)


def test_float_unit_images_are_scaled_to_255():
    ramp = np.tile(np.arange(20, dtype=np.float32) / 255.0, (10, 1))
    assert average_gradient(ramp) == pytest.approx(1.0 / np.sqrt(2.0), rel=1e-5)


def test_mutual_information_identical_and_independent():
    a = np.tile(np.array([[0, 0, 255, 255]], np.uint8), (4, 1))
    b = np.tile(np.array([[0, 255, 0, 255]], np.uint8), (4, 1))
    assert mutual_information(a, a) == pytest.approx(1.0)  # H(a) = 1 bit
    assert mutual_information(a, b) == pytest.approx(0.0, abs=1e-12)
    four = np.array([[0, 64], [128, 255]], np.uint8)
    assert mutual_information(four, four) == pytest.approx(2.0)


def test_cross_entropy():
    a = np.array([[0, 0, 255, 255]], np.uint8)
    assert cross_entropy(a, a[:, ::-1]) == pytest.approx(0.0)  # same histogram
    b = np.array([[0, 255, 255, 255]], np.uint8)
    expected = 0.5 * np.log2(0.5 / 0.25) + 0.5 * np.log2(0.5 / 0.75)
    assert cross_entropy(a, b) == pytest.approx(expected)


def test_ssim():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 255, size=(32, 32))
    assert ssim(x, x) == pytest.approx(1.0)
    assert ssim(x, 255 - x) < 0
    noisy = ssim(x, x + rng.normal(0, 20, x.shape))
    # ~ 2 var(x) / (2 var(x) + var(noise)) = 0.96 for uniform x and sigma 20
    assert 0.93 < noisy < 0.99
    # constant images: sigma terms cancel, SSIM = (2 a b + C1) / (a^2 + b^2 + C1)
    c1 = (0.01 * 255) ** 2
    a, b = np.full((16, 16), 100.0), np.full((16, 16), 50.0)
    assert ssim(a, b) == pytest.approx((2 * 100 * 50 + c1) / (100**2 + 50**2 + c1))


def test_contrast_tamura():
    # binary image: sigma = 127.5, kurtosis = 1 -> Tamura contrast = 127.5
    b = np.array([[0, 255] * 8] * 4, np.uint8)
    assert contrast(b) == pytest.approx(127.5)
    assert contrast(np.full((4, 4), 9, np.uint8)) == 0.0


def test_masks_bbox_and_pixels():
    img = np.zeros((20, 20))
    img[:, 10:] = np.tile(np.arange(10) * 2.0, (20, 1))
    mask = np.zeros((20, 20), bool)
    mask[5:15, 12:18] = True
    assert average_gradient(img, mask) == pytest.approx(2.0 / np.sqrt(2.0))
    assert average_gradient(img, mask, region="pixels") == pytest.approx(2.0 / np.sqrt(2.0))
    ring = mask.copy()
    ring[8:12, 14:16] = False
    assert average_gradient(img, ring, region="pixels") == pytest.approx(np.sqrt(2.0))
    with pytest.raises(ValueError, match="empty"):
        average_gradient(img, np.zeros_like(mask))
    with pytest.raises(ValueError, match="region"):
        average_gradient(img, mask, region="circle")
    m = fusion_metrics(img, img, img, mask)
    assert set(m) == {"AG", "CE", "EI", "MI", "SSIM", "CT"}
    assert m["SSIM"] == pytest.approx(1.0) and m["CE"] == pytest.approx(0.0)


def test_epe_of_known_map():
    gt = np.zeros((4, 5, 2))
    est = gt.copy()
    est[..., 0] += 3.0
    est[..., 1] += 4.0  # |(3, 4)| = 5
    est[0, 0] = [0.0, 0.0]
    r = epe(est, gt)
    assert r["count"] == 20 and r["median"] == pytest.approx(5.0)
    assert r["mean"] == pytest.approx(5.0 * 19 / 20)
    mask = np.zeros((4, 5), bool)
    mask[0, 0] = True
    assert epe(est, gt, mask)["mean"] == 0.0
    est[1, 1] = np.nan
    assert epe(est, gt)["count"] == 19
    with pytest.raises(ValueError):
        epe(est[..., :1], gt)
