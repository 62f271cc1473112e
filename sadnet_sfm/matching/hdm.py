"""HOL-Deep matching (HDM, paper eqs. 12-16).

Score of a pair of sROI points (eq. 13):

    S = S_deep - delta * sigma * lambda * C_HOL,

with S_deep the cosine of the dense descriptors (eq. 12), C_HOL the chi^2 cost of the HOL
histograms (eq. 11), sigma the sROI area ratio (eq. 15) and lambda the Gaussian decay of
eq. 14. Matches are the mutual nearest neighbours of S among the sROI points with S >= theta
(eq. 16).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np
import torch

from sadnet_sfm.features.base import DenseDescriptor
from sadnet_sfm.matching.hdm_pair import (
    KEEP_DEEP_ELEMS,
    PairTensors,
    decay_terms,
    merge_col_max,
    prepare_pair,
    row_max,
    sroi_radii,
    sroi_sigma,
)
from sadnet_sfm.matching.hol import hol_descriptors
from sadnet_sfm.matching.kernels import chi2_candidate_scores, resolve_kernel, shortlist_rows
from sadnet_sfm.sroi.grid import sroi_grid_keypoints
from sadnet_sfm.types import ImageFeatures

__all__ = [
    "HDMConfig",
    "sroi_sigma",
    "sroi_radii",
    "decay_lambda",
    "hdm_scores",
    "hdm_match",
    "extract_features",
    "bf16_matmul_is_faster",
]


@dataclass(frozen=True)
class HDMConfig:
    """HOL-Deep matching options (eqs. 13-16).

    Attributes:
        delta: weight delta of eq. 13 on the chi^2 HOL cost. sigma * lambda lies in
            (0, 2 / sqrt(2 pi)] ~ (0, 0.8]. On a ~2,000-cell blob sROI, C_HOL between
            horizontally adjacent cells has median ~4 and between unrelated cells ~600, while
            the RootSIFT S_deep gap between adjacent cells is ~0.16 (median). delta = 0.01
            thus costs a one-cell misfit <= 0.03 (the descriptor picks the exact cell) but
            an unrelated region several units (HOL picks the region).
        omega: omega of eq. 15 (sigma = omega * min/max area ratio).
        theta: score threshold of eq. 16 (S >= theta); None = no threshold. Default 0.2,
            LoFTR's coarse-matching threshold, which the paper follows.
        mutual: keep only mutual nearest neighbours.
        window_px: optional search-window prior: pairs whose keypoints are farther apart than
            this (px, same working resolution in both images) are excluded. None = off.
        use_hol: False drops the HOL term (S = S_deep), for ablations.
        use_decay: False replaces sigma * lambda by 1 (S = S_deep - delta * C_HOL).
        ratio: optional Lowe ratio on the descriptor distance sqrt(2 - 2 S) of the best vs
            second-best candidate of each row; None = off.
        chunk: rows of S computed at a time (bounds memory to chunk * N floats per temporary).
        exact_chi2: True uses the exact chi^2 of eq. 11 (slow, for checks); default uses the
            explicit feature-map form (``chi2_cost_fast``, error < 1e-2 on costs ~1e2).
        candidates: k of the exact pruned search. The HOL penalty is >= 0, so S <= S_deep:
            the k best S_deep candidates of a row bound every other pair, and a row whose k-th
            S_deep is below its best candidate S is solved exactly without the full HOL cost
            row (other rows fall back to the dense row). Mutual checks use the same bound
            column-wise. 0 = always dense. The result equals the dense search.
        search: "exact" (default: the dense / exact pruned search above) or "shortlist":
            eq. 13 is evaluated only on each row's ``candidates`` best S_deep columns, and
            the row best, second best (ratio) and the mutual check (column best among the
            rows that short-listed it) are taken inside that shortlist. An approximation
            (exact whenever HOL does not move a row's best outside its k best S_deep, which
            holds when delta * C_HOL is small against the S_deep gaps, as in the SfM preset)
            whose cost is one descriptor matmul + top-k + k exact chi^2 per row.
        shortlist_precision: "shortlist" search: dtype of the descriptor matmul that picks
            the candidates, "float32", "bfloat16" or "auto" (bfloat16 where this CPU
            multiplies it at least 1.5x faster than float32, e.g. with AMX;
            :func:`bf16_matmul_is_faster`). The candidates' S_deep is then computed again
            in float32, so only the choice of the k candidates can differ (bfloat16 keeps
            8 bits of mantissa: a cosine is off by about 0.004).
        kernel: "shortlist" search in float32: "numba" (the compiled top-k and candidate
            chi^2 of :mod:`sadnet_sfm.matching.kernels`), "torch" (``torch.topk`` and
            gathered tensors) or "auto" (numba where it imports). The same candidates; the
            chi^2 sums differ by float rounding only.
    """

    delta: float = 0.01
    omega: float = 0.5
    theta: float | None = 0.2
    mutual: bool = True
    window_px: float | None = None
    use_hol: bool = True
    use_decay: bool = True
    ratio: float | None = None
    chunk: int = 2048
    exact_chi2: bool = False
    candidates: int = 8
    search: str = "exact"
    shortlist_precision: str = "float32"
    kernel: str = "auto"


def decay_lambda(
    cells0: np.ndarray,
    cell_mask0: np.ndarray,
    cells1: np.ndarray,
    cell_mask1: np.ndarray,
    sigma: float,
) -> np.ndarray:
    """Gaussian decay lambda of eq. 14 for every pair of points.

    lambda_ij = (exp(-r0_i^2 / (2 sigma^2)) + exp(-r1_j^2 / (2 sigma^2))) / (sigma sqrt(2 pi))
    with r = d(x, x^c) / d^max from :func:`sroi_radii`: a separable outer sum.

    Args:
        cells0: int (M, 2), cell_mask0: bool (Hc0, Wc0), cells1: int (N, 2),
        cell_mask1: bool (Hc1, Wc1), sigma: eq. 15 value in (0, 1].

    Returns:
        float32 (M, N).
    """
    g0, g1 = decay_terms(cells0, cell_mask0, cells1, cell_mask1, sigma)
    return (g0[:, None] + g1[None, :]).astype(np.float32)


def hdm_scores(f0: ImageFeatures, f1: ImageFeatures, conf: HDMConfig | None = None) -> np.ndarray:
    """Dense HOL-Deep score matrix S of eq. 13.

    Args:
        f0: M sROI points with descriptors (M, D); HOL is computed when ``.hol`` is None.
        f1: N sROI points with descriptors (N, D); likewise.
        conf: options (``window_px`` sets excluded pairs to -inf).

    Returns:
        float32 (M, N).
    """
    conf = conf or HDMConfig()
    _check_conf(conf)
    pair = prepare_pair(f0, f1, conf)
    out = np.empty((pair.m, pair.n), np.float32)
    for i in range(0, pair.m, conf.chunk):
        j = min(pair.m, i + conf.chunk)
        out[i:j] = pair.dense_rows(i, j, pair.deep_rows(i, j)).numpy()
    return out


def hdm_match(
    f0: ImageFeatures, f1: ImageFeatures, conf: HDMConfig = HDMConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-nearest-neighbour matches on S (eqs. 13, 16), restricted to the given sROI points.

    The points given are the sROI points (eq. 16: no search outside the sROI). S is computed
    in row chunks (never more than ``chunk`` x N floats per temporary); with HOL on, the exact
    pruned search of ``HDMConfig.candidates`` skips most of the HOL cost matrix.

    Args:
        f0: M sROI points with descriptors (M, D); HOL is computed when ``.hol`` is None.
        f1: N sROI points with descriptors (N, D); likewise.
        conf: options.

    Returns:
        matches int64 (K, 2) (index into f0, index into f1), sorted by the f0 index;
        scores float32 (K,) the S of each match.
    """
    _check_conf(conf)
    pair = prepare_pair(f0, f1, conf)
    m, n = pair.m, pair.n
    if m == 0 or n == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0,), np.float32)
    if conf.search == "shortlist":
        return _shortlist_match(pair, conf)
    need_second = conf.ratio is not None and n > 1
    k = max(conf.candidates, 2) if need_second else conf.candidates
    prune = pair.has_hol and not conf.exact_chi2 and 0 < conf.candidates and k < n
    row_best = torch.empty(m)
    row_arg = torch.empty(m, dtype=torch.int64)
    row_second = torch.full((m,), -torch.inf)
    col_best = torch.full((n,), -torch.inf)
    col_arg = torch.zeros(n, dtype=torch.int64)
    keep_deep = prune and conf.mutual and m * n <= KEEP_DEEP_ELEMS
    deep_chunks: list[torch.Tensor] = []
    for i in range(0, m, conf.chunk):
        j = min(m, i + conf.chunk)
        sd = pair.deep_rows(i, j)
        if keep_deep:
            deep_chunks.append(sd)
        if prune:
            b, a, sec = pair.prunedrow_max(i, j, sd, k, need_second)
        else:
            s = pair.dense_rows(i, j, sd)
            b, a, sec = row_max(s, need_second)
            if conf.mutual:
                merge_col_max(s, i, col_best, col_arg)
        row_best[i:j], row_arg[i:j], row_second[i:j] = b, a, sec
    keep = torch.isfinite(row_best)
    if conf.mutual:
        if prune:
            col_best, col_arg = pair.pruned_col_max(row_best, row_arg, keep, deep_chunks)
        keep &= col_arg[row_arg] == torch.arange(m)
    return _select(row_best, row_arg, row_second, keep, conf, need_second)


def _select(best: torch.Tensor, arg: torch.Tensor, second: torch.Tensor, keep: torch.Tensor,
            conf: HDMConfig, need_second: bool) -> tuple[np.ndarray, np.ndarray]:
    """Apply the threshold theta (eq. 16) and the optional ratio test to row maxima."""
    if conf.theta is not None:
        keep &= best >= conf.theta
    if need_second:
        dist1 = torch.sqrt(torch.clamp(2.0 - 2.0 * best, min=0.0))
        dist2 = torch.sqrt(torch.clamp(2.0 - 2.0 * second, min=0.0))
        keep &= dist1 < conf.ratio * dist2
    idx0 = torch.nonzero(keep).flatten()
    matches = torch.stack([idx0, arg[idx0]], dim=1).numpy().astype(np.int64)
    return matches, best[idx0].numpy().astype(np.float32)


@functools.lru_cache(maxsize=1)
def bf16_matmul_is_faster() -> bool:
    """Whether a (1024 x 128) x (128 x 2048) matmul in bfloat16 takes at most 2/3 of the
    float32 time on this CPU with the current torch threads (best of 3 each; measured once
    per process). On the 2-core Xeon with AMX used here: 2.9 vs 22-32 ms."""
    a, b = torch.randn(1024, 128), torch.randn(2048, 128)
    a16, b16 = a.bfloat16(), b.bfloat16()

    def best(x: torch.Tensor, y: torch.Tensor) -> float:
        x @ y.T  # warm-up
        times = []
        for _ in range(3):
            t = time.perf_counter()
            x @ y.T
            times.append(time.perf_counter() - t)
        return min(times)

    return best(a16, b16) * 1.5 <= best(a, b)


_BF16_BUCKET = 256
_NUMBA_CHUNK = 512


def _padded_rows(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """``x`` with zero rows appended up to a multiple of ``multiple`` rows."""
    pad = -(-x.shape[0] // multiple) * multiple - x.shape[0]
    return torch.cat([x, x.new_zeros(pad, x.shape[1])]) if pad else x


def _low_precision(conf: HDMConfig) -> bool:
    if conf.shortlist_precision == "auto":
        return bf16_matmul_is_faster()
    return conf.shortlist_precision == "bfloat16"


def _shortlist_match(pair: PairTensors, conf: HDMConfig) -> tuple[np.ndarray, np.ndarray]:
    """``HDMConfig.search == "shortlist"``: eq. 13 on each row's k best S_deep columns."""
    m, n = pair.m, pair.n
    k = min(n, max(conf.candidates, 2))
    need_second = conf.ratio is not None and n > 1
    low = _low_precision(conf)
    kern = resolve_kernel(conf.kernel)
    # the compiled kernels read each chunk of S_deep while it is still in the cache
    step = min(conf.chunk, _NUMBA_CHUNK) if kern == "numba" and not low else conf.chunk
    if low:
        # oneDNN keeps a kernel per matmul shape (bfloat16 on AMX): zero-padded to multiples
        # of _BF16_BUCKET rows / columns, a run over 1,225 fox pairs of ~2,600 points each
        # stays at a few dozen shapes instead of holding ~1 GB of cached kernels
        d0_low = _padded_rows(pair.d0.bfloat16(), _BF16_BUCKET)
        d1_low = _padded_rows(pair.d1.bfloat16(), _BF16_BUCKET)
    rows_all, cols_all, vals_all = [], [], []
    for i in range(0, m, step):
        j = min(m, i + step)
        if low:
            # candidates from a bfloat16 S_deep, their S_deep again in float32
            r = -(-(j - i) // _BF16_BUCKET) * _BF16_BUCKET
            sd_low = (d0_low[i:i + r] @ d1_low.T)[: j - i]
            sd_low[:, n:] = -torch.inf
            if pair.k0 is not None:
                dist2 = torch.cdist(pair.k0[i:j], pair.k1).square_()
                sd_low[:, :n].masked_fill_(dist2 > conf.window_px**2, -torch.inf)
            vals_low, idx = torch.topk(sd_low, k, dim=1)
            idx.clamp_(max=n - 1)  # a padding column only where the row has < k finite
            cand = pair.d1.index_select(0, idx.reshape(-1)).view(j - i, k, -1)
            vals = torch.bmm(cand, pair.d0[i:j, :, None])[:, :, 0]
            vals.masked_fill_(torch.isneginf(vals_low), -torch.inf)
        else:
            sd = pair.deep_rows(i, j, numpy_blas=True)
            vals, idx = shortlist_rows(sd, k, kern)
        rows = torch.arange(i, j)[:, None].expand(-1, k)
        if not pair.has_hol:
            sc = vals
        elif kern == "numba":
            sc = torch.from_numpy(chi2_candidate_scores(
                vals.numpy(), idx.numpy(), pair.t0[i:j].numpy(), pair.t1.numpy(),
                pair.w0[i:j].numpy(), pair.w1.numpy()))
        else:
            sc = pair.candidate_scores(i, j, vals, idx)
        rows_all.append(rows.reshape(-1))
        cols_all.append(idx.reshape(-1))
        vals_all.append(sc.reshape(-1))
    rows, cols, sc = torch.cat(rows_all), torch.cat(cols_all), torch.cat(vals_all)
    sc2 = sc.view(m, k)
    best, local, second = row_max(sc2, need_second)
    arg = cols.view(m, k).gather(1, local[:, None])[:, 0]
    keep = torch.isfinite(best)
    if conf.mutual:
        col_best = torch.full((n,), -torch.inf)
        col_best.scatter_reduce_(0, cols, sc, reduce="amax", include_self=True)
        top = (sc == col_best[cols]) & torch.isfinite(sc)
        col_arg = torch.full((n,), m, dtype=torch.int64)
        col_arg.scatter_reduce_(0, cols[top], rows[top], reduce="amin", include_self=True)
        keep &= col_arg[arg] == torch.arange(m)
    return _select(best, arg, second, keep, conf, need_second)


def extract_features(
    image: np.ndarray,
    mask: np.ndarray,
    descriptor: DenseDescriptor,
    stride: int = 8,
    refine: str = "dog",
    min_coverage: float = 0.5,
) -> ImageFeatures:
    """sROI grid keypoints + dense descriptors + HOL of one image.

    Args:
        image: float32 (H, W) grey in [0, 1]; mask: bool (H, W) sROI;
        descriptor: a dense descriptor (see ``sadnet_sfm.features.get_descriptor``);
        stride, refine, min_coverage: see ``sadnet_sfm.sroi.grid.sroi_grid_keypoints``.

    Returns:
        ImageFeatures with descriptors float32 (N, D) and hol float32 (N, 116).
    """
    feats = sroi_grid_keypoints(
        image, mask, stride=stride, refine=refine, min_coverage=min_coverage
    )
    desc = np.asarray(descriptor(np.asarray(image, np.float32), feats.keypoints), np.float32)
    if desc.shape[0] != len(feats):
        raise ValueError(
            f"descriptor {getattr(descriptor, 'name', descriptor)!r} returned {desc.shape[0]} rows "
            f"for {len(feats)} keypoints"
        )
    feats.descriptors = desc
    feats.hol = hol_descriptors(feats.cell_mask, feats.cells)
    return feats


def _check_conf(conf: HDMConfig) -> None:
    if conf.delta < 0:
        raise ValueError(f"HDMConfig.delta must be >= 0, got {conf.delta}")
    if conf.chunk < 1:
        raise ValueError(f"HDMConfig.chunk must be >= 1, got {conf.chunk}")
    if conf.candidates < 0:
        raise ValueError(f"HDMConfig.candidates must be >= 0 (0 = dense), got {conf.candidates}")
    if conf.ratio is not None and not 0.0 < conf.ratio <= 1.0:
        raise ValueError(f"HDMConfig.ratio must be in (0, 1] or None, got {conf.ratio}")
    if conf.window_px is not None and conf.window_px <= 0:
        raise ValueError(f"HDMConfig.window_px must be > 0 or None, got {conf.window_px}")
    if conf.search not in ("exact", "shortlist"):
        raise ValueError(f"HDMConfig.search must be 'exact' or 'shortlist', got {conf.search!r}")
    resolve_kernel(conf.kernel)
    if conf.shortlist_precision not in ("float32", "bfloat16", "auto"):
        raise ValueError("HDMConfig.shortlist_precision must be 'float32', 'bfloat16' or "
                         f"'auto', got {conf.shortlist_precision!r}")
    if conf.search == "shortlist" and conf.candidates < 2:
        raise ValueError("HDMConfig.search='shortlist' needs candidates >= 2, "
                         f"got {conf.candidates}")
