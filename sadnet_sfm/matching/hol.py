"""Hierarchical Orientation Line (HOL) descriptors and their chi^2 cost (paper eqs. 9-11).

HOL describes where the sROI lies around a grid point. For layer k = 1..29 (Chebyshev
distance 8k px = k cells on the 1/8 grid; the paper's k in (0, 240) px, k mod 8 = 0) the
square ring of cells at Chebyshev distance exactly k from the point (eqs. 9-10) is split into
four sides and the sROI cells on each side are counted.

Ring partition (corner ownership). For a point in cell (c, r) (col, row; row 0 = image top):

- top    = row r - k, cols c - k .. c + k   (2k + 1 cells, owns both upper corners)
- bottom = row r + k, cols c - k .. c + k   (2k + 1 cells, owns both lower corners)
- left   = col c - k, rows r - k + 1 .. r + k - 1   (2k - 1 cells, no corner)
- right  = col c + k, rows r - k + 1 .. r + k - 1   (2k - 1 cells, no corner)

so the four sides partition the ring (8k cells). Cells outside the image count as background.
Bin layout: ``hol[:, 4 * (k - 1) + s]`` with s = 0 top, 1 bottom, 2 left, 3 right, i.e.
[layer][top, bottom, left, right]; 29 layers -> 116 bins (HOL_DIM).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "LAYERS",
    "HOL_DIM",
    "hol_descriptors",
    "hol_bin_capacity",
    "chi2_cost",
    "chi2_cost_fast",
    "Chi2FeatureMap",
    "chi2_feature_map",
]

LAYERS = 29
HOL_DIM = 4 * LAYERS  # 116


def hol_bin_capacity(num_layers: int = LAYERS) -> np.ndarray:
    """Largest possible count of each HOL bin.

    Returns:
        int64 (4 * num_layers,): 2k + 1 for top/bottom, 2k - 1 for left/right of layer k.
    """
    k = np.arange(1, num_layers + 1)
    return np.stack([2 * k + 1, 2 * k + 1, 2 * k - 1, 2 * k - 1], axis=1).reshape(-1)


def hol_descriptors(
    cell_mask: np.ndarray, cells: np.ndarray, num_layers: int = LAYERS
) -> np.ndarray:
    """HOL histograms of grid points (eqs. 9-10), O(1) per bin via prefix sums.

    Args:
        cell_mask: bool (Hc, Wc), the sROI at 1/stride.
        cells: int (N, 2) (col, row) of each point; points may lie outside ``cell_mask``'s sROI
            (or the grid) -- their rings are counted all the same.
        num_layers: number of rings K (29 in the paper).

    Returns:
        float32 (N, 4 * num_layers) integer-valued counts, layout [layer][top, bottom, left,
        right] (see module docstring for the corner ownership).
    """
    cm = np.asarray(cell_mask, dtype=bool)
    if cm.ndim != 2:
        raise ValueError(f"cell_mask must be bool (Hc, Wc), got shape {cm.shape}")
    cells = np.asarray(cells)
    if cells.ndim != 2 or cells.shape[1] != 2:
        raise ValueError(f"cells must be int (N, 2) (col, row), got shape {cells.shape}")
    if num_layers < 1:
        raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    K = int(num_layers)
    n = cells.shape[0]
    if n == 0:
        return np.zeros((0, 4 * K), np.float32)
    hc, wc = cm.shape
    col = cells[:, 0].astype(np.int64)
    row = cells[:, 1].astype(np.int64)
    # Clip points far outside the grid so that the padding below stays bounded; a ring that
    # does not reach the grid is empty either way.
    col = np.clip(col, -K - 1, wc + K)
    row = np.clip(row, -K - 1, hc + K)
    pad = 2 * K + 2
    p = np.pad(cm.astype(np.int32), pad)  # background outside the image
    # Exclusive prefix sums: rowcum[y, x] = sum p[y, :x], colcum[y, x] = sum p[:y, x].
    rowcum = np.zeros((p.shape[0], p.shape[1] + 1), np.int32)
    np.cumsum(p, axis=1, out=rowcum[:, 1:])
    colcum = np.zeros((p.shape[0] + 1, p.shape[1]), np.int32)
    np.cumsum(p, axis=0, out=colcum[1:, :])
    k = np.arange(1, K + 1, dtype=np.int64)[None, :]  # (1, K)
    c = col[:, None] + pad  # (N, 1) padded coordinates
    r = row[:, None] + pad
    out = np.empty((n, K, 4), np.float32)
    # top / bottom: cols c-k .. c+k of rows r-k / r+k.
    out[:, :, 0] = rowcum[r - k, c + k + 1] - rowcum[r - k, c - k]
    out[:, :, 1] = rowcum[r + k, c + k + 1] - rowcum[r + k, c - k]
    # left / right: rows r-k+1 .. r+k-1 of cols c-k / c+k.
    out[:, :, 2] = colcum[r + k, c - k] - colcum[r - k + 1, c - k]
    out[:, :, 3] = colcum[r + k, c + k] - colcum[r - k + 1, c + k]
    return out.reshape(n, 4 * K)


def _as_tensor(h: np.ndarray | torch.Tensor, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(h) if not isinstance(h, torch.Tensor) else h)
    if t.ndim != 2:
        raise ValueError(
            f"{name} must be a (rows, bins) histogram array, got shape {tuple(t.shape)}"
        )
    return t.to(torch.float32)


def chi2_cost(h0: np.ndarray, h1: np.ndarray, chunk_elems: int = 1 << 24) -> np.ndarray:
    """Exact chi^2 cost matrix (eq. 11): C_ij = 0.5 * sum_b (a_b - b_b)^2 / (a_b + b_b), 0/0 = 0.

    Args:
        h0: (M, B) non-negative histograms.
        h1: (N, B) non-negative histograms.
        chunk_elems: bound on the M_chunk * N * B float32 temporaries (default 16 M = 64 MiB).

    Returns:
        float32 (M, N).
    """
    a = _as_tensor(h0, "h0")
    b = _as_tensor(h1, "h1")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"h0 and h1 have different bin counts: {a.shape[1]} vs {b.shape[1]}")
    m, n, nb = a.shape[0], b.shape[0], a.shape[1]
    out = torch.empty((m, n), dtype=torch.float32)
    if m == 0 or n == 0:
        return out.numpy()
    step = max(1, int(chunk_elems // max(1, n * nb)))
    bb = b[None]
    for i in range(0, m, step):
        aa = a[i : i + step, None, :]
        s = aa + bb
        d = aa - bb
        q = torch.where(s > 0, d * d / torch.where(s > 0, s, torch.ones_like(s)), 0.0)
        out[i : i + step] = 0.5 * q.sum(dim=2)
    return out.numpy()


class Chi2FeatureMap:
    """Explicit low-rank feature map of the additive chi^2 kernel on integer counts.

    (a - b)^2 / (a + b) = a + b - 4 ab / (a + b), and the additive chi^2 kernel
    k(a, b) = ab / (a + b) (k(0, 0) = 0) is positive semi-definite. On the integer range
    0..V its lookup table T = U diag(w) U^T, so phi(a) = U[a, :r] sqrt(w[:r]) gives
    phi(a) . phi(b) ~= k(a, b) with the r leading eigenpairs. Per bin b the table of
    capacity V_b is used; the cost is then

        C = 0.5 * (sum a)[:, None] + 0.5 * (sum b)[None, :] - 2 * Phi(h0) @ Phi(h1)^T.

    Args:
        capacity: int (B,) largest count of each bin.
        tol: max abs error allowed on each kernel-table entry; the rank of each table is the
            smallest one whose reconstruction meets it. The cost error is then bounded by
            2 * B * tol (usually far smaller).
    """

    def __init__(self, capacity: np.ndarray, tol: float = 1e-4) -> None:
        capacity = np.asarray(capacity, dtype=np.int64).reshape(-1)
        self.capacity = capacity
        self.tol = float(tol)
        self._tables: dict[int, np.ndarray] = {}
        tables = [self._table(int(v)) for v in capacity.tolist()]
        self.ranks = np.asarray([t.shape[1] for t in tables], np.int64)
        self.dim = int(self.ranks.sum())
        # One flat lookup: feature column j of a point with counts h is
        # flat[base[j] + h[bin[j]] * ranks[bin[j]]], so the map is a single gather.
        self._flat = np.concatenate([t.reshape(-1) for t in tables]).astype(np.float32)
        starts = np.concatenate([[0], np.cumsum([t.size for t in tables])[:-1]])
        self._bin = np.repeat(np.arange(capacity.size), self.ranks)
        comp = np.concatenate([np.arange(r) for r in self.ranks])
        self._base = (starts[self._bin] + comp).astype(np.int32)
        self._step = self.ranks[self._bin].astype(np.int32)

    def _table(self, v: int) -> np.ndarray:
        """phi table (v + 1, r) for counts 0..v."""
        if v not in self._tables:
            x = np.arange(v + 1, dtype=np.float64)
            s = x[:, None] + x[None, :]
            t = np.divide(x[:, None] * x[None, :], s, out=np.zeros_like(s), where=s > 0)
            w, u = np.linalg.eigh(t)
            order = np.argsort(w)[::-1]
            w, u = np.clip(w[order], 0.0, None), u[:, order]
            phi_full = u * np.sqrt(w)[None, :]
            r = 1
            for r in range(1, v + 2):
                approx = phi_full[:, :r] @ phi_full[:, :r].T
                if np.abs(approx - t).max() <= self.tol:
                    break
            self._tables[v] = phi_full[:, :r].copy()
        return self._tables[v]

    def __call__(self, h: np.ndarray) -> np.ndarray:
        """Features of integer histograms.

        Args:
            h: (N, B) integer-valued counts with 0 <= h[:, b] <= capacity[b].

        Returns:
            float32 (N, dim).
        """
        h = np.asarray(h)
        if h.ndim != 2 or h.shape[1] != self.capacity.size:
            raise ValueError(f"histograms must be (N, {self.capacity.size}), got shape {h.shape}")
        hi = np.rint(h).astype(np.int64)
        if not np.array_equal(hi, h) or (hi < 0).any() or (hi > self.capacity[None]).any():
            raise ValueError(
                "chi2_cost_fast needs integer counts within each bin's capacity "
                "(HOL histograms); use chi2_cost for other histograms"
            )
        idx = hi.astype(np.int32)[:, self._bin]
        idx *= self._step[None, :]
        idx += self._base[None, :]
        return self._flat[idx]


_FEATURE_MAPS: dict[tuple[int, float], Chi2FeatureMap] = {}


def chi2_feature_map(num_bins: int, tol: float = 1e-4) -> Chi2FeatureMap:
    """Cached :class:`Chi2FeatureMap` for HOL histograms with ``num_bins = 4 * layers`` bins."""
    if num_bins % 4:
        raise ValueError(f"HOL histograms have 4 bins per layer, got {num_bins} bins")
    key = (int(num_bins), float(tol))
    if key not in _FEATURE_MAPS:
        _FEATURE_MAPS[key] = Chi2FeatureMap(hol_bin_capacity(num_bins // 4), tol)
    return _FEATURE_MAPS[key]


def chi2_cost_fast(h0: np.ndarray, h1: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """chi^2 cost (eq. 11) of HOL histograms via an explicit kernel feature map: one matmul.

    See :class:`Chi2FeatureMap`; exact up to ~``tol`` per bin (max abs error ~2e-3 on costs
    in the hundreds, tested < 1e-2). The cost is one (M, F) x (F, N) matmul with F = 714 at
    the default ``tol``. Histograms that are not integer counts within the HOL bin
    capacities raise ValueError (use :func:`chi2_cost`).

    Args:
        h0: (M, 4K) HOL counts.
        h1: (N, 4K) HOL counts.
        tol: kernel-table tolerance (see :class:`Chi2FeatureMap`).

    Returns:
        float32 (M, N), clamped at 0.
    """
    h0 = np.asarray(h0)
    h1 = np.asarray(h1)
    if h0.ndim != 2 or h1.ndim != 2 or h0.shape[1] != h1.shape[1]:
        raise ValueError(f"h0 {h0.shape} and h1 {h1.shape} must be (M, B) and (N, B)")
    fmap = chi2_feature_map(h0.shape[1], tol)
    p0 = torch.from_numpy(fmap(h0))
    p1 = torch.from_numpy(fmap(h1))
    s0 = torch.from_numpy(h0.astype(np.float32).sum(1))
    s1 = torch.from_numpy(h1.astype(np.float32).sum(1))
    c = torch.addmm(0.5 * s0[:, None] + 0.5 * s1[None, :], p0, p1.T, beta=1.0, alpha=-2.0)
    return c.clamp_(min=0.0).numpy()
