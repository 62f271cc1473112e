"""Features and matches in hloc's HDF5 layout (cvg/Hierarchical-Localization).

``features.h5``: one group per image name (a name with ``/`` nests groups, as in hloc):

- ``keypoints`` float32 (N, 2): (x, y) in original-image pixels, pixel centres at integer
  coordinates (ours and hloc's; COLMAP's +0.5 is added when a database is written, as
  hloc's own import does);
- ``descriptors`` (D, N): transposed, as hloc stores them;
- ``scores`` float32 (N,); ``image_size`` int64 (2,) = (width, height).

``matches.h5``: one group per pair named :func:`names_to_pair` (``name0/name1``, a ``/``
inside a name replaced by ``-``; the pair groups nest under image 0's), holding
``matches0`` int32 (N0,) (index into image 1's keypoints, or -1; hloc writes int16) and
``matching_scores0`` float16 (N0,). A pair whose matches ``matches0`` cannot hold exactly
(a keypoint matched twice, or an order other than image 0's) also gets ``matches`` int32
(K, 2) and ``scores`` float32 (K,), read back first; hloc's readers ignore them, as they
ignore any other extra dataset. Scores read from ``matching_scores0`` are float16-rounded.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's pair key (``hloc.utils.parsers.names_to_pair``)."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


def write_image_features(fd: h5py.File, name: str, keypoints: np.ndarray,
                         descriptors: np.ndarray, scores: np.ndarray,
                         image_size: tuple[int, int],
                         extra: dict[str, np.ndarray] | None = None) -> h5py.Group:
    """One image's group: keypoints (N, 2), descriptors given (N, D) and stored (D, N),
    scores (N,), image_size (width, height), plus ``extra`` datasets."""
    kps = np.asarray(keypoints, np.float32).reshape(-1, 2)
    desc = np.asarray(descriptors)
    if desc.ndim != 2 or desc.shape[0] != len(kps) or len(scores) != len(kps):
        raise ValueError(f"features of {name!r}: descriptors {desc.shape} and scores "
                         f"{np.shape(scores)} must have one row per keypoint ({len(kps)})")
    if name in fd:
        del fd[name]
    grp = fd.create_group(name)
    grp.create_dataset("keypoints", data=kps)
    grp.create_dataset("descriptors", data=np.ascontiguousarray(desc.T))
    grp.create_dataset("scores", data=np.asarray(scores, np.float32))
    grp.create_dataset("image_size", data=np.asarray(image_size, np.int64))
    for key, value in (extra or {}).items():
        grp.create_dataset(key, data=value)
    return grp


def read_keypoints(path: str | Path, name: str) -> np.ndarray:
    """float32 (N, 2) keypoints of ``name`` (as ``hloc.utils.io.get_keypoints``)."""
    with h5py.File(str(path), "r") as fd:
        return np.asarray(fd[name]["keypoints"], np.float32)


def to_matches0(matches: np.ndarray, scores: np.ndarray,
                num0: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """(matches0 int32 (num0,), matching_scores0 float16 (num0,), exact): ``exact`` is
    False when the (K, 2) ``matches`` are not ``matches0``'s (one per keypoint of image 0,
    in its order), so that they must be stored as well (scores aside: float16)."""
    m = np.asarray(matches, np.int64).reshape(-1, 2)
    matches0 = np.full(num0, -1, np.int32)
    scores0 = np.zeros(num0, np.float16)
    matches0[m[:, 0]] = m[:, 1]
    scores0[m[:, 0]] = np.asarray(scores, np.float32)
    idx = np.flatnonzero(matches0 >= 0)
    exact = len(idx) == len(m) and np.array_equal(idx, m[:, 0])
    return matches0, scores0, bool(exact)


def write_pair_matches(fd: h5py.File, name0: str, name1: str, matches: np.ndarray,
                       scores: np.ndarray, num0: int) -> None:
    """One pair's group (:func:`names_to_pair`): matches int (K, 2) into the keypoints of
    name0 / name1, scores (K,), ``num0`` = keypoints of name0."""
    pair = names_to_pair(name0, name1)
    if pair in fd:
        del fd[pair]
    grp = fd.create_group(pair)
    matches0, scores0, exact = to_matches0(matches, scores, num0)
    grp.create_dataset("matches0", data=matches0)
    grp.create_dataset("matching_scores0", data=scores0)
    if not exact:
        grp.create_dataset("matches", data=np.asarray(matches, np.int32).reshape(-1, 2))
        grp.create_dataset("scores", data=np.asarray(scores, np.float32))


def find_pair(fd: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    """(key, reversed) of the pair in ``fd`` (as ``hloc.utils.io.find_pair``, also the
    older ``_``-joined keys), or None."""
    for sep in ("/", "_"):
        for a, b, rev in ((name0, name1, False), (name1, name0, True)):
            key = sep.join((a.replace("/", "-"), b.replace("/", "-")))
            if key in fd and isinstance(fd[key], h5py.Group) and "matches0" in fd[key]:
                return key, rev
    return None


def read_pair_matches(fd: h5py.File, name0: str,
                      name1: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(matches int64 (K, 2) into name0 / name1, scores float32 (K,)), or None when the pair
    is not in ``fd``; our exact ``matches`` when stored, else from ``matches0``."""
    found = find_pair(fd, name0, name1)
    if found is None:
        return None
    key, rev = found
    grp = fd[key]
    if "matches" in grp:
        m = np.asarray(grp["matches"], np.int64).reshape(-1, 2)
        s = np.asarray(grp["scores"], np.float32)
    else:
        matches0 = np.asarray(grp["matches0"], np.int64)
        idx = np.flatnonzero(matches0 != -1)
        m = np.stack([idx, matches0[idx]], -1)
        s = (np.asarray(grp["matching_scores0"], np.float32)[idx]
             if "matching_scores0" in grp else np.ones(len(idx), np.float32))
    if rev:
        m = m[:, ::-1].copy()
    return m, s
