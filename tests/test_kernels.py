"""Compiled shortlist kernels (matching/kernels.py) against their torch equivalents."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from sadnet_sfm.matching import kernels
from sadnet_sfm.matching.hdm import HDMConfig, hdm_match
from sadnet_sfm.matching.hdm_pair import prepare_pair
from sadnet_sfm.types import ImageFeatures

needs_numba = pytest.mark.skipif(not kernels.have_numba(), reason="numba is not installed")


def _pair(seed: int, m: int = 300, n: int = 280):
    rng = np.random.default_rng(seed)
    mask = np.zeros((30, 30), bool)
    mask[3:27, 4:28] = True
    rows, cols = np.nonzero(mask)
    cells = np.stack([cols, rows], axis=1).astype(np.int32)
    base = rng.standard_normal((len(cells), 64)).astype(np.float32)
    d0 = base + 0.3 * rng.standard_normal(base.shape).astype(np.float32)
    d1 = base + 0.3 * rng.standard_normal(base.shape).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    kps = (cells * 8 + 3.5).astype(np.float32)
    f0 = ImageFeatures(kps[:m], cells[:m], mask, 8, d0[:m])
    f1 = ImageFeatures(kps[:n], cells[:n], mask, 8, d1[:n])
    return f0, f1


@needs_numba
@pytest.mark.parametrize("k", [1, 2, 8])
def test_topk_rows_equals_torch_topk(k):
    """Same values and columns as torch.topk (distinct values), descending, -inf allowed."""
    rng = np.random.default_rng(k)
    s = rng.standard_normal((57, 300)).astype(np.float32)
    s[::5, 10:200] = -np.inf  # a search window leaves rows with few finite entries
    vals, idx = kernels.topk_rows(s, k)
    tv, ti = torch.topk(torch.from_numpy(s), k, dim=1)
    np.testing.assert_array_equal(vals, tv.numpy())
    np.testing.assert_array_equal(idx, ti.numpy())
    assert (np.diff(vals, axis=1) <= 0).all()
    with pytest.raises(ValueError, match="columns"):
        kernels.topk_rows(s[:, :k - 1] if k > 1 else s[:, :0], k)


@needs_numba
def test_chi2_candidate_scores_equal_the_torch_scores():
    """The compiled chi^2 of a row against its candidates is PairTensors.candidate_scores."""
    f0, f1 = _pair(3)
    conf = HDMConfig(delta=1e-2, search="shortlist")
    pair = prepare_pair(f0, f1, conf)
    sd = pair.deep_rows(0, pair.m)
    vals, idx = torch.topk(sd, 8, dim=1)
    want = pair.candidate_scores(0, pair.m, vals, idx).numpy()
    got = kernels.chi2_candidate_scores(vals.numpy(), idx.numpy(), pair.t0.numpy(),
                                        pair.t1.numpy(), pair.w0.numpy(), pair.w1.numpy())
    assert np.abs(vals.numpy() - want).max() > 1e-3  # the HOL term is not negligible here
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)


@needs_numba
@pytest.mark.parametrize("delta,ratio", [(1e-4, 0.9), (1e-2, None)])
def test_shortlist_match_is_the_same_with_either_kernel(delta, ratio):
    """hdm_match's shortlist search gives the same matches through numba and torch (any chunk
    size: the numba path reads S_deep in smaller chunks)."""
    f0, f1 = _pair(5, m=576, n=560)
    conf = HDMConfig(delta=delta, ratio=ratio, search="shortlist", candidates=8, chunk=100)
    m_t, s_t = hdm_match(f0, f1, dataclasses.replace(conf, kernel="torch"))
    m_n, s_n = hdm_match(f0, f1, dataclasses.replace(conf, kernel="numba"))
    assert len(m_t) > 100
    np.testing.assert_array_equal(m_n, m_t)
    np.testing.assert_allclose(s_n, s_t, atol=2e-6)
    m_a, _ = hdm_match(f0, f1, dataclasses.replace(conf, kernel="auto", chunk=2048))
    np.testing.assert_array_equal(m_a, m_t)


def test_kernel_option_is_checked(monkeypatch):
    f0, f1 = _pair(1)
    with pytest.raises(ValueError, match="kernel"):
        hdm_match(f0, f1, HDMConfig(search="shortlist", kernel="cuda"))
    monkeypatch.setattr(kernels, "numba", None)
    assert kernels.resolve_kernel("auto") == "torch"
    with pytest.raises(ValueError, match="pip install numba"):
        kernels.resolve_kernel("numba")
    m, _ = hdm_match(f0, f1, HDMConfig(search="shortlist", kernel="auto"))
    assert len(m) > 50
