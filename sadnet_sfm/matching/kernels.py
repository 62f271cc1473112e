"""Compiled CPU kernels of the HDM shortlist search (numba), with a torch fallback.

``shortlist_rows`` returns the k best columns of each row of an S_deep chunk in one pass
(insertion into a k-slot buffer: each element costs one comparison against the k-th best
so far); ``chi2_candidate_scores`` the S (eq. 13) of each row against its k candidates, the
exact chi^2 (eq. 11) without the gathered (R, k, B) temporaries. torch's ``topk`` costs a
fixed ~2.4 us a row on the CPU (BENCHMARKS.md, *HDM shortlist kernel*). Without numba the
same results come from torch (``kernel="torch"``), up to float rounding of the chi^2 sum.
"""

from __future__ import annotations

import threading

import numpy as np
import torch

try:  # numba is a dependency; the torch path stays for platforms without its wheels
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None

_COMPILE_LOCK = threading.Lock()
_KERNELS: dict[str, object] = {}


def have_numba() -> bool:
    """Whether the compiled kernels can run here."""
    return numba is not None


def _topk_rows_py(s, k, vals, idx):  # pragma: no cover - compiled by numba
    m, n = s.shape
    bv = np.empty(k, np.float32)
    bi = np.empty(k, np.int64)
    for r in range(m):
        row = s[r]
        thr = np.float32(0.0)
        for c in range(n):
            v = row[c]
            if c < k:  # the first k fill the buffer
                p = c
            elif v > thr:  # strictly greater: among equal values the earlier column stays
                p = k - 1
            else:
                continue
            while p > 0 and bv[p - 1] < v:
                bv[p] = bv[p - 1]
                bi[p] = bi[p - 1]
                p -= 1
            bv[p] = v
            bi[p] = c
            thr = bv[k - 1]
        for c in range(k):
            vals[r, c] = bv[c]
            idx[r, c] = bi[c]


def _chi2_scores_py(vals, idx, t0, t1, w0, w1, out):  # pragma: no cover - compiled by numba
    m, k = idx.shape
    b = t0.shape[1]
    for r in range(m):
        a = t0[r]
        for c in range(k):
            j = idx[r, c]
            q = 0.0
            for t in range(b):
                x = a[t]
                y = t1[j, t]
                tot = x + y
                if tot < 1.0:  # integer counts: a + b >= 1 wherever a != b
                    tot = 1.0
                d = x - y
                q += d * d / tot
            out[r, c] = vals[r, c] - (w0[r] + w1[j]) * np.float32(0.5 * q)


def _kernel(name: str):
    """The numba-compiled kernel ``name`` (compiled on first use, once per process)."""
    fn = _KERNELS.get(name)
    if fn is None:
        with _COMPILE_LOCK:
            fn = _KERNELS.get(name)
            if fn is None:
                py = {"topk": _topk_rows_py, "chi2": _chi2_scores_py}[name]
                fn = numba.njit(nogil=True, cache=True, boundscheck=False)(py)
                _KERNELS[name] = fn
    return fn


def topk_rows(s: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest values of each row of s (R, N) float32, N >= k, in descending order,
    and their columns: (R, k) float32, (R, k) int64 (numba kernel)."""
    s = np.ascontiguousarray(s, dtype=np.float32)
    if s.ndim != 2 or s.shape[1] < k or k < 1:
        raise ValueError(f"topk_rows needs a 2-D array with >= k = {k} columns, got {s.shape}")
    vals = np.empty((s.shape[0], k), np.float32)
    idx = np.empty((s.shape[0], k), np.int64)
    _kernel("topk")(s, k, vals, idx)
    return vals, idx


def chi2_candidate_scores(vals: np.ndarray, idx: np.ndarray, t0: np.ndarray, t1: np.ndarray,
                          w0: np.ndarray, w1: np.ndarray) -> np.ndarray:
    """S = vals - (w0_r + w1_j) * chi^2(t0_r, t1_j) for each row r and candidate j = idx[r, c].

    vals (R, k) float32 S_deep, idx (R, k) int64, t0 (R, B) / t1 (N, B) float32 HOL counts,
    w0 (R,), w1 (N,) float32 decay weights; returns (R, k) float32 (numba kernel)."""
    out = np.empty(vals.shape, np.float32)
    _kernel("chi2")(vals, idx, t0, t1, w0, w1, out)
    return out


def shortlist_rows(sd: torch.Tensor, k: int, kernel: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k S_deep values and columns of each row of sd (R, N) through ``kernel``
    ("numba" or "torch")."""
    if kernel == "numba":
        vals, idx = topk_rows(sd.numpy(), k)
        return torch.from_numpy(vals), torch.from_numpy(idx)
    return torch.topk(sd, k, dim=1)


def resolve_kernel(kernel: str) -> str:
    """"auto" -> "numba" where numba imports, else "torch"; checks the name."""
    if kernel not in ("auto", "numba", "torch"):
        raise ValueError(f"HDMConfig.kernel must be 'auto', 'numba' or 'torch', got {kernel!r}")
    if kernel == "auto":
        return "numba" if have_numba() else "torch"
    if kernel == "numba" and not have_numba():
        raise ValueError("HDMConfig.kernel='numba' needs the numba package: "
                         "pip install numba (or use kernel='torch')")
    return kernel
