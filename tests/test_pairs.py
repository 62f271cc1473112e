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
    vlad_descriptors,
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


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_vlad_retrieval_groups_views_of_the_same_content():
    # Two "places", three images each: every image sees a random 80% of its place's 200
    # descriptors, slightly perturbed. The most similar images must be from the same place.
    rng = np.random.default_rng(1)
    places = [_unit(rng.normal(size=(200, 32))) for _ in range(2)]
    descs = []
    for i in range(6):
        base = places[i // 3]
        keep = rng.choice(200, 160, replace=False)
        descs.append(_unit(base[keep] + 0.05 * rng.normal(size=(160, 32))))
    g = vlad_descriptors(descs, num_clusters=8)
    assert g.shape == (6, 8 * 32) and g.dtype == np.float32
    np.testing.assert_array_equal(g, vlad_descriptors(descs, num_clusters=8))  # deterministic
    pairs = pairs_retrieval(g, NAMES, num_neighbors=2)
    assert sorted(pairs) == [("0.png", "1.png"), ("0.png", "2.png"), ("1.png", "2.png"),
                             ("3.png", "4.png"), ("3.png", "5.png"), ("4.png", "5.png")]
    # an image without descriptors gets a zero row; mixed dimensions are refused
    g2 = vlad_descriptors(descs[:2] + [np.zeros((0, 32), np.float32)], num_clusters=4)
    assert not g2[2].any() and g2[0].any()
    with pytest.raises(ValueError, match="same dimension"):
        vlad_descriptors([descs[0], descs[1][:, :16]])


def test_select_pairs_computes_global_descriptors_only_for_retrieval():
    calls = []
    d = np.random.default_rng(0).normal(size=(6, 8))

    def lazy() -> np.ndarray:
        calls.append(1)
        return d

    assert select_pairs(NAMES, lazy) == pairs_exhaustive(NAMES) and not calls
    assert select_pairs(NAMES, lazy, max_exhaustive=3, num_neighbors=1) == select_pairs(
        NAMES, d, max_exhaustive=3, num_neighbors=1)
    assert calls == [1]


def test_transitive_pairs_joins_images_verified_with_a_common_third():
    """a-b and b-c verified by >= min inliers propose a-c (once, in input order); a weak
    link proposes nothing; pairs already tried are not proposed again."""
    from sadnet_sfm.matching.pairs import transitive_pairs

    names = ["a", "b", "c", "d", "e"]
    inliers = {("a", "b"): 50, ("b", "c"): 40, ("c", "d"): 10, ("b", "e"): 30}
    got = transitive_pairs(names, inliers, {frozenset(p) for p in inliers}, 30)
    assert got == [("a", "c"), ("a", "e"), ("c", "e")]
    tried = {frozenset(p) for p in inliers} | {frozenset(("a", "c"))}
    assert transitive_pairs(names, inliers, tried, 30) == [("a", "e"), ("c", "e")]
    assert transitive_pairs(names, inliers, tried, 60) == []
