"""One image pair's tensors for the chunked HOL-Deep score (eq. 13) of
:mod:`sadnet_sfm.matching.hdm`: descriptors, the separable decay weights (eqs. 14-15), the
chi^2 HOL terms, and the row / column maxima the mutual search folds chunk by chunk."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from sadnet_sfm.matching.hol import chi2_cost, chi2_feature_map, hol_descriptors
from sadnet_sfm.types import ImageFeatures

if TYPE_CHECKING:
    from sadnet_sfm.matching.hdm import HDMConfig


def sroi_sigma(n0: int, n1: int, omega: float) -> float:
    """sROI area ratio sigma of eq. 15: omega * min(n0, n1) / max(n0, n1).

    Args:
        n0, n1: sROI areas (numbers of sROI points / cells), > 0.
        omega: hyper-parameter in (0, 1].

    Returns:
        sigma in (0, 1].
    """
    if n0 <= 0 or n1 <= 0:
        raise ValueError(
            f"sROI areas must be > 0 (got {n0} and {n1}); an empty sROI has no matches"
        )
    if not 0.0 < omega <= 1.0:
        raise ValueError(f"omega must be in (0, 1] (eq. 15), got {omega}")
    return float(omega) * min(n0, n1) / max(n0, n1)


def sroi_radii(cells: np.ndarray, cell_mask: np.ndarray) -> np.ndarray:
    """Normalised distance d(x, x^c) / d^max of each point to its sROI centroid (eq. 14).

    Args:
        cells: int (N, 2) (col, row).
        cell_mask: bool (Hc, Wc) sROI.

    Returns:
        float32 (N,) in [0, 1] for points inside the sROI.
    """
    cm = np.asarray(cell_mask, dtype=bool)
    cells = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    rows, cols = np.nonzero(cm)
    if rows.size == 0:
        raise ValueError("cell_mask has no sROI cell; cannot compute the sROI centroid (eq. 14)")
    cx, cy = cols.mean(), rows.mean()
    # d^max: farthest sROI cell from the centroid (it lies on the sROI edge); at least half a
    # cell so that a one-cell sROI stays finite.
    dmax = max(float(np.sqrt((cols - cx) ** 2 + (rows - cy) ** 2).max()), 0.5)
    d = np.sqrt((cells[:, 0] - cx) ** 2 + (cells[:, 1] - cy) ** 2)
    return (d / dmax).astype(np.float32)


def decay_terms(
    cells0: np.ndarray,
    cell_mask0: np.ndarray,
    cells1: np.ndarray,
    cell_mask1: np.ndarray,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The two separable terms of lambda (eq. 14): lambda_ij = g0_i + g1_j (float64)."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 (eq. 15), got {sigma}")
    norm = 1.0 / (sigma * math.sqrt(2.0 * math.pi))
    r0 = sroi_radii(cells0, cell_mask0).astype(np.float64)
    r1 = sroi_radii(cells1, cell_mask1).astype(np.float64)
    g0 = norm * np.exp(-(r0**2) / (2.0 * sigma**2))
    g1 = norm * np.exp(-(r1**2) / (2.0 * sigma**2))
    return g0, g1


def check_features(f: ImageFeatures, name: str) -> np.ndarray:
    if f.descriptors is None:
        raise ValueError(f"{name}.descriptors is None; run extract_features or a DenseDescriptor")
    d = np.asarray(f.descriptors, np.float32)
    if d.ndim != 2 or d.shape[0] != len(f):
        raise ValueError(f"{name}.descriptors must be (N={len(f)}, D), got shape {d.shape}")
    return d


KEEP_DEEP_ELEMS = 1 << 25  # keep S_deep (<= 128 MiB) between the two pruned passes
GATHER_ELEMS = 1 << 22  # bound on gathered feature temporaries (16 MiB)


def numpy_product(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b.T`` of float32 CPU tensors a (R, D), b (N, D) through numpy's BLAS (R, N).

    numpy's OpenBLAS picks its kernel by the CPU it finds; torch's MKL runs a generic path on
    AMD CPUs, where this product takes twice as long (BENCHMARKS.md, *HDM shortlist product*).
    """
    return torch.from_numpy(np.matmul(a.numpy(), b.numpy().T))


def row_max(s: torch.Tensor, need_second: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Best value, its column and the second-best value of each row of s (R, N)."""
    if need_second:
        top = torch.topk(s, 2, dim=1)
        return top.values[:, 0], top.indices[:, 0], top.values[:, 1]
    b, a = s.max(dim=1)
    return b, a, torch.full_like(b, -torch.inf)


def merge_col_max(s: torch.Tensor, i0: int, col_best: torch.Tensor, col_arg: torch.Tensor) -> None:
    """Fold the column maxima of rows i0.. (s) into the running ones (earlier rows win ties)."""
    cb, ca = s.max(dim=0)
    better = cb > col_best
    col_best[better] = cb[better]
    col_arg[better] = ca[better] + i0


@dataclass
class PairTensors:
    """Tensors of one image pair for the chunked score of eq. 13.

    d0 (M, D), d1 (N, D): descriptors. With HOL: w0 (M,), w1 (N,) with
    delta * sigma * lambda_ij = w0_i + w1_j (eq. 14 is an outer sum), and either the raw HOL
    (exact chi^2) or the chi^2 feature maps p0 (M, F), p1 (N, F) and half-sums s0, s1 so that
    C_ij = s0_i + s1_j - 2 p0_i . p1_j, plus the HOL tensors t0, t1 for
    exact per-pair costs. k0, k1: keypoints for the search window.
    """

    conf: HDMConfig
    d0: torch.Tensor
    d1: torch.Tensor
    w0: torch.Tensor | None = None
    w1: torch.Tensor | None = None
    hol0: np.ndarray | None = None
    hol1: np.ndarray | None = None
    p0: torch.Tensor | None = None
    p1: torch.Tensor | None = None
    s0: torch.Tensor | None = None
    s1: torch.Tensor | None = None
    t0: torch.Tensor | None = None
    t1: torch.Tensor | None = None
    k0: torch.Tensor | None = None
    k1: torch.Tensor | None = None

    @property
    def m(self) -> int:
        return int(self.d0.shape[0])

    @property
    def n(self) -> int:
        return int(self.d1.shape[0])

    @property
    def fmap0(self) -> torch.Tensor:
        """chi^2 feature map of HOL0 (M, F), built on first use (the pruned search often
        never needs it)."""
        if self.p0 is None:
            self.p0 = torch.from_numpy(chi2_feature_map(self.hol0.shape[1])(self.hol0))
        return self.p0

    @property
    def fmap1(self) -> torch.Tensor:
        """chi^2 feature map of HOL1 (N, F), built on first use."""
        if self.p1 is None:
            self.p1 = torch.from_numpy(chi2_feature_map(self.hol1.shape[1])(self.hol1))
        return self.p1

    @property
    def has_hol(self) -> bool:
        return self.w0 is not None

    def deep_rows(self, i: int, j: int, numpy_blas: bool = False) -> torch.Tensor:
        """S_deep (eq. 12) of rows i:j, (j - i, N), -inf outside the search window;
        ``numpy_blas``: the product through :func:`numpy_product`."""
        sd = numpy_product(self.d0[i:j], self.d1) if numpy_blas else self.d0[i:j] @ self.d1.T
        if self.k0 is not None:
            dist2 = torch.cdist(self.k0[i:j], self.k1).square_()
            sd.masked_fill_(dist2 > self.conf.window_px**2, -torch.inf)
        return sd

    def dense_rows(self, i: int, j: int, sd: torch.Tensor) -> torch.Tensor:
        """S (eq. 13) of rows i:j from their S_deep rows (modified in place)."""
        if not self.has_hol:
            return sd
        if self.conf.exact_chi2:
            c = torch.from_numpy(chi2_cost(self.hol0[i:j], self.hol1))
        else:
            c = torch.addmm(
                self.s0[i:j, None] + self.s1[None, :], self.fmap0[i:j], self.fmap1.T, alpha=-2.0
            )
            c.clamp_(min=0.0)
        c.mul_(self.w0[i:j, None] + self.w1[None, :])
        return sd.sub_(c)

    def pair_scores(self, rows: torch.Tensor, cols: torch.Tensor, sd: torch.Tensor) -> torch.Tensor:
        """S of the pairs (rows[t], cols[t]) given their S_deep values sd (any equal shapes).

        Uses the exact chi^2 of eq. 11 on the gathered HOL rows (B = 116 values per pair,
        cheaper than the F-dimensional feature map for a sparse set of pairs).
        """
        shape = rows.shape
        rows, cols, sd = rows.reshape(-1), cols.reshape(-1), sd.reshape(-1)
        out = torch.empty_like(sd)
        step = max(1, GATHER_ELEMS // max(1, self.t0.shape[1]))
        for t in range(0, rows.numel(), step):
            r, c = rows[t : t + step], cols[t : t + step]
            a = self.t0.index_select(0, r)
            b = self.t1.index_select(0, c)
            tot = a + b
            diff = a.sub_(b)
            q = diff.mul_(diff).div_(tot.clamp_(min=1.0))  # counts are integers: a + b >= 1
            cost = 0.5 * q.sum(dim=1)
            w = self.w0.index_select(0, r) + self.w1.index_select(0, c)
            out[t : t + step] = sd[t : t + step] - w * cost
        return out.reshape(shape)

    def candidate_scores(
        self, i: int, j: int, vals: torch.Tensor, idx: torch.Tensor
    ) -> torch.Tensor:
        """S (eq. 13) of rows i:j against their candidate columns idx (R, k), S_deep vals.

        Exact chi^2 (eq. 11) of each row against its k candidates; the row's own HOL is
        broadcast, only the candidates' HOL rows are gathered: (R, k, B) temporaries.
        """
        k = idx.shape[1]
        a = self.t0[i:j, None, :]
        b = self.t1.index_select(0, idx.reshape(-1)).view(j - i, k, -1)
        tot = (a + b).clamp_(min=1.0)  # integer counts: a + b >= 1 wherever a != b
        q = b.sub_(a).square_().div_(tot)
        cost = 0.5 * q.sum(dim=2)
        w = self.w0[i:j, None] + self.w1[idx]
        return vals - w * cost

    def prunedrow_max(
        self, i: int, j: int, sd: torch.Tensor, k: int, need_second: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Exact row maxima of S on rows i:j from the top-k S_deep candidates (S <= S_deep)."""
        vals, idx = torch.topk(sd, k, dim=1)
        sc = self.candidate_scores(i, j, vals, idx)
        best, local, second = row_max(sc, need_second)
        arg = idx.gather(1, local[:, None])[:, 0]
        bound = vals[:, -1]  # every non-candidate has S <= S_deep <= bound
        ref = second if need_second else best
        solved = (bound < ref) | torch.isneginf(bound)
        todo = torch.nonzero(~solved).flatten()
        if todo.numel():
            s = self.dense_rows_subset(i + todo, sd[todo])
            b2, a2, s2 = row_max(s, need_second)
            best[todo], arg[todo], second[todo] = b2, a2, s2
        return best, arg, second

    def dense_rows_subset(self, rows: torch.Tensor, sd: torch.Tensor) -> torch.Tensor:
        """S of the given rows (R,) from their S_deep rows (R, N)."""
        if self.p0 is None:  # map only the rows needed
            p0 = torch.from_numpy(chi2_feature_map(self.hol0.shape[1])(self.hol0[rows.numpy()]))
        else:
            p0 = self.p0[rows]
        c = torch.addmm(self.s0[rows, None] + self.s1[None, :], p0, self.fmap1.T, alpha=-2.0)
        c.clamp_(min=0.0).mul_(self.w0[rows, None] + self.w1[None, :])
        return sd - c

    def pruned_col_max(
        self,
        row_best: torch.Tensor,
        row_arg: torch.Tensor,
        valid: torch.Tensor,
        deep_chunks: list[torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact column maxima of S on the columns claimed by a row's best match.

        For a claimed column j with claim t_j = max S of the rows claiming it, only rows with
        S_deep >= t_j can reach t_j, so only those pairs are scored. Unclaimed columns keep
        -inf / 0 (no row's best match can be checked against them).
        """
        n = self.n
        # t_j = the largest claim, so that every claimer (S <= t_j ... = t_j) is scored too.
        claim = torch.full((n,), torch.inf)
        if valid.any():
            t = torch.full((n,), -torch.inf)
            t.scatter_reduce_(0, row_arg[valid], row_best[valid], reduce="amax", include_self=True)
            claim = torch.where(torch.isneginf(t), torch.inf, t)
        col_best = torch.full((n,), -torch.inf)
        col_arg = torch.zeros(n, dtype=torch.int64)
        step = self.conf.chunk
        for c_idx, i in enumerate(range(0, self.m, step)):
            j = min(self.m, i + step)
            sd = deep_chunks[c_idx] if deep_chunks else self.deep_rows(i, j)
            hit = sd >= claim[None, :]
            nnz = int(hit.sum())
            if nnz == 0:
                continue
            if nnz > 8 * (j - i) * max(1, self.conf.candidates):
                s = self.dense_rows(i, j, sd.clone())
                s.masked_fill_(~hit, -torch.inf)
                merge_col_max(s, i, col_best, col_arg)
                continue
            r, c = torch.nonzero(hit, as_tuple=True)
            sv = self.pair_scores(r + i, c, sd[r, c])
            cb = torch.full((n,), -torch.inf)
            cb.scatter_reduce_(0, c, sv, reduce="amax", include_self=True)
            top = sv == cb[c]  # ties: smallest row index wins, as in the dense search
            ca = torch.full((n,), self.m, dtype=torch.int64)
            ca.scatter_reduce_(0, c[top], r[top] + i, reduce="amin", include_self=True)
            better = cb > col_best
            col_best[better] = cb[better]
            col_arg[better] = ca[better]
        return col_best, col_arg


def prepare_pair(f0: ImageFeatures, f1: ImageFeatures, conf: HDMConfig) -> PairTensors:
    """Validate the features and build the tensors of :class:`PairTensors`."""
    d0 = check_features(f0, "f0")
    d1 = check_features(f1, "f1")
    if d0.shape[1] != d1.shape[1]:
        raise ValueError(f"descriptor dims differ: {d0.shape[1]} vs {d1.shape[1]}")
    pair = PairTensors(conf, torch.from_numpy(d0), torch.from_numpy(d1))
    if conf.use_hol and conf.delta > 0 and len(f0) and len(f1):
        hol0 = f0.hol if f0.hol is not None else hol_descriptors(f0.cell_mask, f0.cells)
        hol1 = f1.hol if f1.hol is not None else hol_descriptors(f1.cell_mask, f1.cells)
        hol0, hol1 = np.asarray(hol0, np.float32), np.asarray(hol1, np.float32)
        if hol0.shape[0] != len(f0) or hol1.shape[0] != len(f1) or hol0.shape[1] != hol1.shape[1]:
            raise ValueError(f"HOL shapes {hol0.shape}, {hol1.shape} do not fit the features")
        if conf.use_decay:
            # sROI areas = number of sROI cells (one grid point per cell, eq. 15).
            sigma = sroi_sigma(int(f0.cell_mask.sum()), int(f1.cell_mask.sum()), conf.omega)
            g0, g1 = decay_terms(f0.cells, f0.cell_mask, f1.cells, f1.cell_mask, sigma)
            # delta * sigma * lambda_ij = delta * sigma * (g0_i + g1_j)
            pair.w0 = torch.from_numpy((conf.delta * sigma * g0).astype(np.float32))
            pair.w1 = torch.from_numpy((conf.delta * sigma * g1).astype(np.float32))
        else:
            pair.w0 = torch.full((len(f0),), conf.delta, dtype=torch.float32)
            pair.w1 = torch.zeros((len(f1),), dtype=torch.float32)
        pair.hol0, pair.hol1 = hol0, hol1
        if not conf.exact_chi2:
            pair.s0 = torch.from_numpy(0.5 * hol0.sum(1))
            pair.s1 = torch.from_numpy(0.5 * hol1.sum(1))
            pair.t0, pair.t1 = torch.from_numpy(hol0), torch.from_numpy(hol1)
    if conf.window_px is not None:
        pair.k0 = torch.from_numpy(np.asarray(f0.keypoints, np.float32))
        pair.k1 = torch.from_numpy(np.asarray(f1.keypoints, np.float32))
    return pair
