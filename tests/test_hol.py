"""HOL descriptors (eqs. 9-10) and the chi^2 cost (eq. 11)."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.matching.hol import (
    HOL_DIM,
    LAYERS,
    chi2_cost,
    chi2_cost_fast,
    hol_bin_capacity,
    hol_descriptors,
)


def _layers(h: np.ndarray) -> np.ndarray:
    """(4K,) -> (K, 4) [top, bottom, left, right] per layer."""
    return h.reshape(-1, 4)


def _brute_hol(cell_mask: np.ndarray, col: int, row: int, k_max: int) -> np.ndarray:
    """Direct enumeration of every ring cell (reference implementation)."""
    hc, wc = cell_mask.shape
    out = np.zeros((k_max, 4))
    for y in range(row - k_max, row + k_max + 1):
        for x in range(col - k_max, col + k_max + 1):
            k = max(abs(x - col), abs(y - row))
            if k == 0 or not (0 <= y < hc and 0 <= x < wc) or not cell_mask[y, x]:
                continue
            if y == row - k:
                side = 0  # top owns both upper corners
            elif y == row + k:
                side = 1  # bottom owns both lower corners
            elif x == col - k:
                side = 2
            else:
                side = 3
            out[k - 1, side] += 1
    return out.reshape(-1)


def test_constants():
    assert LAYERS == 29 and HOL_DIM == 116
    cap = hol_bin_capacity()
    assert cap.shape == (116,)
    np.testing.assert_array_equal(cap[:8], [3, 3, 1, 1, 5, 5, 3, 3])


def test_hol_block_7x7_by_hand():
    cm = np.zeros((15, 15), bool)
    cm[4:11, 4:11] = True  # 7 x 7 block, rows/cols 4..10
    cells = np.array([[7, 7], [4, 4], [0, 0]])  # centre, block corner, outside
    h = hol_descriptors(cm, cells)
    assert h.shape == (3, 116) and h.dtype == np.float32
    centre = _layers(h[0])
    np.testing.assert_array_equal(centre[:4], [[3, 3, 1, 1], [5, 5, 3, 3], [7, 7, 5, 5], [0] * 4])
    assert not centre[3:].any()
    corner = _layers(h[1])
    expected = [[0, 2, 0, 1], [0, 3, 0, 2], [0, 4, 0, 3], [0, 5, 0, 4], [0, 6, 0, 5], [0, 7, 0, 6]]
    np.testing.assert_array_equal(corner[:6], expected)
    assert not corner[6:].any()
    outside = _layers(h[2])
    assert not outside[:3].any()
    np.testing.assert_array_equal(outside[3:5], [[0, 1, 0, 0], [0, 2, 0, 1]])


def test_hol_l_shape_by_hand():
    cm = np.zeros((12, 12), bool)
    cm[2:9, 2] = True  # vertical bar, col 2, rows 2..8
    cm[8, 2:9] = True  # horizontal bar, row 8, cols 2..8
    h = hol_descriptors(cm, np.array([[2, 8], [5, 5]]))
    elbow = _layers(h[0])
    np.testing.assert_array_equal(elbow[:6], [[1, 0, 0, 1]] * 6)
    assert not elbow[6:].any()
    inner = _layers(h[1])
    assert not inner[:2].any()
    np.testing.assert_array_equal(inner[2], [1, 7, 5, 0])
    assert not inner[3:].any()


def test_hol_matches_brute_force_random_mask():
    rng = np.random.default_rng(0)
    cm = rng.random((23, 31)) < 0.6
    cells = np.stack([rng.integers(-3, 34, 40), rng.integers(-3, 26, 40)], axis=1)
    h = hol_descriptors(cm, cells, num_layers=12)
    ref = np.stack([_brute_hol(cm, c, r, 12) for c, r in cells])
    np.testing.assert_array_equal(h, ref)
    full = hol_descriptors(cm, cells)
    np.testing.assert_array_equal(full[:, :48], ref)
    assert (full <= hol_bin_capacity()[None]).all()


def test_hol_input_errors():
    with pytest.raises(ValueError, match="cell_mask"):
        hol_descriptors(np.zeros(5, bool), np.zeros((1, 2), int))
    with pytest.raises(ValueError, match="cells"):
        hol_descriptors(np.zeros((5, 5), bool), np.zeros((3,), int))
    assert hol_descriptors(np.ones((4, 4), bool), np.zeros((0, 2), int)).shape == (0, 116)


def _chi2_loop(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0], b.shape[0]))
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            total = 0.0
            for x, y in zip(a[i], b[j], strict=True):
                if x + y > 0:
                    total += (x - y) ** 2 / (x + y)
            out[i, j] = 0.5 * total
    return out


def test_chi2_exact_vs_loop():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 4, (7, 9)).astype(np.float32)
    b = rng.integers(0, 4, (5, 9)).astype(np.float32)
    a[0] = 0  # all-zero histogram: 0/0 bins count 0
    b[1] = 0
    ref = _chi2_loop(a, b)
    c = chi2_cost(a, b, chunk_elems=50)  # forces several chunks
    assert c.shape == (7, 5) and c.dtype == np.float32
    np.testing.assert_allclose(c, ref, rtol=1e-6, atol=1e-6)
    assert c[0, 1] == 0.0
    with pytest.raises(ValueError, match="bin counts"):
        chi2_cost(a, b[:, :5])


def test_chi2_fast_vs_exact_on_hol():
    rng = np.random.default_rng(2)
    cm0 = np.zeros((60, 80), bool)
    yy, xx = np.mgrid[:60, :80]
    cm0[((xx - 40) / 30.0) ** 2 + ((yy - 30) / 20.0) ** 2 <= 1] = True
    cm1 = np.roll(cm0, (1, 3), axis=(0, 1)) & (rng.random(cm0.shape) < 0.97)
    r0, c0 = np.nonzero(cm0)
    r1, c1 = np.nonzero(cm1)
    h0 = hol_descriptors(cm0, np.stack([c0, r0], 1)[::7])
    h1 = hol_descriptors(cm1, np.stack([c1, r1], 1))
    exact = chi2_cost(h0, h1)
    fast = chi2_cost_fast(h0, h1)
    assert exact.max() > 100  # costs of hundreds ...
    assert np.abs(fast - exact).max() < 1e-2  # ... recovered to < 0.01 (observed ~2e-3)
    np.testing.assert_array_equal(fast.argmin(1), exact.argmin(1))
    # random counts over the whole capacity range, including the extremes
    cap = hol_bin_capacity()
    a = np.floor(rng.random((50, 116)) * (cap + 1)).astype(np.float32)
    b = np.floor(rng.random((40, 116)) * (cap + 1)).astype(np.float32)
    a[0], b[0] = cap, 0
    np.testing.assert_allclose(chi2_cost_fast(a, b), chi2_cost(a, b), atol=2e-2, rtol=0)


def test_chi2_fast_rejects_non_hol():
    with pytest.raises(ValueError, match="integer counts"):
        chi2_cost_fast(np.full((2, 116), 0.5, np.float32), np.zeros((2, 116), np.float32))
    with pytest.raises(ValueError, match="integer counts"):
        chi2_cost_fast(np.full((2, 116), 100.0, np.float32), np.zeros((2, 116), np.float32))
