"""Pair selection."""

from __future__ import annotations

import numpy as np
import pytest

from sadnet_sfm.matching.pairs import (
    pairs_exhaustive,
    pairs_retrieval,
    pairs_sequential,
    read_pairs_txt,
    select_pairs,
    write_pairs_txt,
)

NAMES = [f"{i}.png" for i in range(6)]


def test_exhaustive_and_sequential():
    p = pairs_exhaustive(NAMES)
    assert len(p) == 15 and len(set(p)) == 15 and all(a < b for a, b in p)
    s = pairs_sequential(NAMES, overlap=2)
    assert s[:3] == [("0.png", "1.png"), ("0.png", "2.png"), ("1.png", "2.png")]
    assert len(s) == 5 + 4
    with pytest.raises(ValueError):
        pairs_sequential(NAMES, overlap=0)
    with pytest.raises(ValueError, match="unique"):
        pairs_exhaustive(["a", "a"])


def test_retrieval_picks_nearest():
    # two clusters of three images
    d = np.array([[1, 0], [0.99, 0.1], [0.98, 0.2], [0, 1], [0.1, 0.99], [0.2, 0.98]])
    p = pairs_retrieval(d, NAMES, num_neighbors=2)
    assert set(p) == {
        ("0.png", "1.png"), ("0.png", "2.png"), ("1.png", "2.png"),
        ("3.png", "4.png"), ("3.png", "5.png"), ("4.png", "5.png"),
    }
    assert len(pairs_retrieval(d, NAMES, num_neighbors=50)) == 15
    with pytest.raises(ValueError, match="global_descs"):
        pairs_retrieval(d[:3], NAMES)


def test_select_pairs_switches_to_retrieval(tmp_path):
    assert select_pairs(NAMES) == pairs_exhaustive(NAMES)
    with pytest.raises(ValueError, match="global_descs"):
        select_pairs(NAMES, max_exhaustive=3)
    d = np.random.default_rng(0).normal(size=(6, 8))
    p = select_pairs(NAMES, d, max_exhaustive=3, num_neighbors=1)
    assert 3 <= len(p) <= 6
    path = write_pairs_txt(p, tmp_path / "pairs.txt")
    assert read_pairs_txt(path) == p
    with pytest.raises(ValueError, match="whitespace"):
        write_pairs_txt([("a b", "c")], tmp_path / "x.txt")
