"""HOL-Deep matching (eqs. 12-16)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sadnet_sfm.config import from_dict
from sadnet_sfm.matching.hdm import (
    HDMConfig,
    bf16_matmul_is_faster,
    decay_lambda,
    hdm_match,
    hdm_scores,
    sroi_radii,
    sroi_sigma,
)
from sadnet_sfm.matching.hol import chi2_cost, hol_descriptors
from sadnet_sfm.types import ImageFeatures


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _features(cell_mask: np.ndarray, desc: np.ndarray, order: np.ndarray | None = None):
    rows, cols = np.nonzero(cell_mask)
    cells = np.stack([cols, rows], axis=1).astype(np.int32)
    if order is not None:
        cells = cells[order]
    kps = (cells * 8 + 3.5).astype(np.float32)
    return ImageFeatures(kps, cells, cell_mask, 8, desc)


def _ellipse(h: int, w: int, cx: float, cy: float, a: float, b: float) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return ((xx - cx) / a) ** 2 + ((yy - cy) / b) ** 2 <= 1


def _noisy_pair(seed: int) -> tuple[ImageFeatures, ImageFeatures]:
    """Two overlapping ellipse sROIs with noisy copies of the same descriptors."""
    rng = np.random.default_rng(seed)
    cm0 = _ellipse(30, 40, 20, 15, 17, 12)
    cm1 = _ellipse(30, 40, 21, 14, 16, 12)
    base = rng.standard_normal((cm0.sum(), 32))
    f0 = _features(cm0, _unit(base))
    d1 = np.resize(base, (cm1.sum(), 32)) + 0.9 * rng.standard_normal((cm1.sum(), 32))
    return f0, _features(cm1, _unit(d1))


def test_sroi_sigma():
    assert sroi_sigma(100, 80, 0.5) == pytest.approx(0.4)
    assert sroi_sigma(80, 100, 1.0) == pytest.approx(0.8)
    assert sroi_sigma(7, 7, 0.5) == 0.5
    with pytest.raises(ValueError, match="areas"):
        sroi_sigma(0, 5, 0.5)
    with pytest.raises(ValueError, match="omega"):
        sroi_sigma(5, 5, 1.5)


def test_radii_and_lambda_by_hand():
    cm0 = np.zeros((5, 5), bool)
    cm0[:, :] = True  # centroid (2, 2); farthest cell (0, 0): d_max = sqrt(8)
    cm1 = np.zeros((6, 6), bool)
    cm1[1:4, 1:4] = True  # centroid (2, 2); d_max = sqrt(2)
    cells0 = np.array([[2, 2], [4, 2], [0, 0]])
    cells1 = np.array([[2, 2], [3, 2]])
    np.testing.assert_allclose(sroi_radii(cells0, cm0), [0.0, 2 / math.sqrt(8), 1.0], atol=1e-6)
    np.testing.assert_allclose(sroi_radii(cells1, cm1), [0.0, 1 / math.sqrt(2)], atol=1e-6)
    sigma = sroi_sigma(25, 9, 0.5)
    assert sigma == pytest.approx(0.18)
    lam = decay_lambda(cells0, cm0, cells1, cm1, sigma)
    assert lam.shape == (3, 2) and lam.dtype == np.float32
    r0 = [0.0, 2 / math.sqrt(8), 1.0]
    r1 = [0.0, 1 / math.sqrt(2)]
    for i in range(3):
        for j in range(2):
            ref = (
                math.exp(-(r0[i] ** 2) / (2 * sigma**2)) + math.exp(-(r1[j] ** 2) / (2 * sigma**2))
            ) / (sigma * math.sqrt(2 * math.pi))
            assert lam[i, j] == pytest.approx(ref, rel=1e-5)
    # both centroids: 2 / (0.18 sqrt(2 pi)) = 4.4326...
    assert lam[0, 0] == pytest.approx(4.43270, rel=1e-4)


def test_scores_match_formula():
    rng = np.random.default_rng(3)
    cm0 = _ellipse(12, 16, 8, 6, 7, 5)
    cm1 = _ellipse(12, 16, 7, 6, 6, 5)
    f0 = _features(cm0, _unit(rng.standard_normal((cm0.sum(), 16))))
    f1 = _features(cm1, _unit(rng.standard_normal((cm1.sum(), 16))))
    conf = HDMConfig(delta=0.02, omega=0.7, exact_chi2=True, chunk=7)
    s = hdm_scores(f0, f1, conf)
    sigma = 0.7 * min(cm0.sum(), cm1.sum()) / max(cm0.sum(), cm1.sum())
    lam = decay_lambda(f0.cells, cm0, f1.cells, cm1, sigma)
    c = chi2_cost(hol_descriptors(cm0, f0.cells), hol_descriptors(cm1, f1.cells))
    ref = f0.descriptors @ f1.descriptors.T - 0.02 * sigma * lam * c
    np.testing.assert_allclose(s, ref, atol=1e-5)
    fast = hdm_scores(f0, f1, dataclasses.replace(conf, exact_chi2=False))
    np.testing.assert_allclose(fast, ref, atol=1e-4)
    no_decay = hdm_scores(f0, f1, dataclasses.replace(conf, use_decay=False))
    np.testing.assert_allclose(no_decay, f0.descriptors @ f1.descriptors.T - 0.02 * c, atol=1e-3)
    no_hol = hdm_scores(f0, f1, dataclasses.replace(conf, use_hol=False))
    np.testing.assert_allclose(no_hol, f0.descriptors @ f1.descriptors.T, atol=1e-6)


def test_match_recovers_permutation():
    rng = np.random.default_rng(4)
    cm = _ellipse(40, 50, 25, 20, 22, 16)
    n = int(cm.sum())
    d = rng.standard_normal((n, 64))
    perm = rng.permutation(n)
    f0 = _features(cm, _unit(d))
    f1 = _features(cm, _unit(d[perm] + 0.05 * rng.standard_normal((n, 64))), order=perm)
    for conf in (HDMConfig(), HDMConfig(candidates=0), HDMConfig(use_hol=False)):
        m, s = hdm_match(f0, f1, conf)
        assert m.dtype == np.int64 and s.dtype == np.float32
        assert len(m) == n
        np.testing.assert_array_equal(perm[m[:, 1]], m[:, 0])
        assert (s >= 0.2).all()


def test_hol_rescues_weak_descriptors_on_shifted_sroi():
    """sROI shifted by (3, 2) cells, descriptors barely informative: HOL fixes the matches."""
    rng = np.random.default_rng(5)
    cm0 = np.zeros((40, 56), bool)
    cm0[5:30, 6:40] = _ellipse(25, 34, 17, 12, 16, 11) | _ellipse(25, 34, 8, 6, 8, 6)
    cm1 = np.roll(cm0, (2, 3), axis=(0, 1))
    n = int(cm0.sum())
    d = rng.standard_normal((n, 64))
    f0 = _features(cm0, _unit(d))
    f1 = _features(cm1, _unit(d + 3.0 * rng.standard_normal((n, 64))))  # same cell order
    acc = {}
    for name, conf in {
        "hol": HDMConfig(theta=None),
        "deep": HDMConfig(theta=None, use_hol=False),
    }.items():
        m, _ = hdm_match(f0, f1, conf)
        acc[name] = (m[:, 0] == m[:, 1]).sum() / n
    # observed: 28 % correct with S_deep alone, 80 % with the default HOL-Deep score
    assert acc["deep"] < 0.4
    assert acc["hol"] > 0.75


@pytest.mark.parametrize(
    "conf",
    [
        HDMConfig(theta=None),
        HDMConfig(theta=0.1, ratio=0.95),
        HDMConfig(theta=None, window_px=60.0, chunk=100),
        HDMConfig(theta=None, mutual=False, chunk=64),
        HDMConfig(theta=None, use_decay=False, candidates=4),
        HDMConfig(theta=None, ratio=0.9, candidates=1),
    ],
)
def test_pruned_equals_dense(conf):
    f0, f1 = _noisy_pair(6)
    m_p, s_p = hdm_match(f0, f1, conf)
    m_d, s_d = hdm_match(f0, f1, dataclasses.replace(conf, candidates=0))
    assert len(m_d) > 50
    np.testing.assert_array_equal(m_p, m_d)
    np.testing.assert_allclose(s_p, s_d, atol=1e-4)
    if conf.window_px is not None:
        dist = np.linalg.norm(f0.keypoints[m_p[:, 0]] - f1.keypoints[m_p[:, 1]], axis=1)
        assert (dist <= conf.window_px).all()


def test_match_options_and_errors():
    rng = np.random.default_rng(7)
    cm = _ellipse(20, 20, 10, 10, 8, 8)
    f0 = _features(cm, _unit(rng.standard_normal((cm.sum(), 8))))
    f1 = _features(cm, _unit(rng.standard_normal((cm.sum(), 8))))
    mutual, _ = hdm_match(f0, f1, HDMConfig(theta=None))
    one_way, _ = hdm_match(f0, f1, HDMConfig(theta=None, mutual=False))
    assert len(one_way) == len(f0) > len(mutual)
    strict, s = hdm_match(f0, f1, HDMConfig(theta=0.8))
    assert (s >= 0.8).all() and 0 < len(strict) < len(mutual)
    empty = ImageFeatures(
        np.zeros((0, 2), np.float32),
        np.zeros((0, 2), np.int32),
        cm,
        8,
        np.zeros((0, 8), np.float32),
    )
    m, s = hdm_match(empty, f1)
    assert m.shape == (0, 2) and s.shape == (0,)
    with pytest.raises(ValueError, match="descriptors is None"):
        hdm_match(dataclasses.replace(f0, descriptors=None), f1)
    with pytest.raises(ValueError, match="ratio"):
        hdm_match(f0, f1, HDMConfig(ratio=1.5))
    with pytest.raises(dataclasses.FrozenInstanceError):
        HDMConfig().delta = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="unknown option"):
        from_dict(HDMConfig, {"detla": 0.1})


@pytest.mark.parametrize("delta,ratio,min_agree", [(1e-4, 0.9, 1.0), (1e-4, None, 1.0),
                                                   (0.01, None, 0.5)])
def test_shortlist_search_against_exact(delta, ratio, min_agree):
    """search="shortlist" equals the exact search while HOL only breaks ties (small delta,
    the SfM preset); with a strong HOL weight it is an approximation that stays useful."""
    f0, f1 = _noisy_pair(7)
    exact = HDMConfig(delta=delta, ratio=ratio, theta=None)
    m_e, _ = hdm_match(f0, f1, exact)
    m_s, s_s = hdm_match(f0, f1, dataclasses.replace(exact, search="shortlist", candidates=16))
    assert len(m_e) > 50
    agree = len(set(map(tuple, m_e)) & set(map(tuple, m_s))) / len(m_e)
    assert agree >= min_agree
    if min_agree == 1.0:
        np.testing.assert_array_equal(m_s, m_e)
    # every returned score is the eq. 13 score of that pair
    full = hdm_scores(f0, f1, exact)
    np.testing.assert_allclose(s_s, full[m_s[:, 0], m_s[:, 1]], atol=1e-2)
    with pytest.raises(ValueError, match="search"):
        hdm_match(f0, f1, dataclasses.replace(exact, search="fast"))


def test_shortlist_in_bfloat16_keeps_the_float32_scores():
    """shortlist_precision="bfloat16" picks the candidates from a bfloat16 S_deep but scores
    them in float32: the matches are (nearly) the float32 ones and every score is exact."""
    f0, f1 = _noisy_pair(7)
    conf = HDMConfig(delta=1e-4, ratio=0.9, search="shortlist", candidates=8)
    m32, s32 = hdm_match(f0, f1, conf)
    m16, s16 = hdm_match(f0, f1, dataclasses.replace(conf, shortlist_precision="bfloat16"))
    assert len(m32) > 50
    common = set(map(tuple, m32)) & set(map(tuple, m16))
    assert len(common) >= 0.98 * max(len(m32), len(m16))
    full = hdm_scores(f0, f1, HDMConfig(delta=1e-4, ratio=0.9, theta=None))
    np.testing.assert_allclose(s16, full[m16[:, 0], m16[:, 1]], atol=1e-4)
    # a search window is applied before the shortlist in both precisions
    win = dataclasses.replace(conf, window_px=12.0, shortlist_precision="bfloat16")
    m_w, _ = hdm_match(f0, f1, win)
    d = np.linalg.norm(f0.keypoints[m_w[:, 0]] - f1.keypoints[m_w[:, 1]], axis=1)
    assert len(m_w) and (d <= 12.0).all()
    assert isinstance(bf16_matmul_is_faster(), bool)
    with pytest.raises(ValueError, match="shortlist_precision"):
        hdm_match(f0, f1, dataclasses.replace(conf, shortlist_precision="half"))


def test_numpy_product_equals_torch_product():
    """The shortlist's S_deep product through numpy's BLAS is torch's a @ b.T (any row
    slice), and parallel workers run it with one BLAS thread each."""
    import torch
    from threadpoolctl import threadpool_info

    from sadnet_sfm.matching.hdm_pair import numpy_product
    from sadnet_sfm.utils import parallel_map

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(300, 128, generator=g), torch.randn(257, 128, generator=g)
    out = numpy_product(a[17:211], b)
    assert out.shape == (194, 257) and out.dtype == torch.float32
    torch.testing.assert_close(out, a[17:211] @ b.T, rtol=1e-5, atol=1e-5)
    threads = parallel_map(lambda _: [p["num_threads"] for p in threadpool_info()
                                      if p["user_api"] == "blas"], range(2), num_workers=2)
    assert all(t and set(t) == {1} for t in threads)
