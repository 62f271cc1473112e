"""Image pairs to match: exhaustive, sequential, or by global-descriptor retrieval.

Pairs are (name0, name1) tuples with name0 before name1 in the input order, no
duplicates and no self pairs.

Global descriptors for :func:`pairs_retrieval` are one float (N, D) row per image; cosine
similarity is used (rows are L2-normalised there). :func:`vlad_descriptors` builds them
from the images' local descriptors with no learned model: VLAD (Jegou et al. 2010) on a
k-means codebook fitted to the image set itself, with intra-normalisation and signed square
roots (Arandjelovic & Zisserman 2013). On fox (50 views, 416 verified pairs of 1225) 20
neighbours per image keep 90% of the verified pairs (99.2% of their inliers) in 590 pairs;
the plain mean descriptor keeps 83% (98.0%) in 596.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

logger = logging.getLogger("sadnet_sfm")

Pair = tuple[str, str]


def _unique(names: list[str]) -> list[str]:
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError("image names must be unique")
    return names


def pairs_exhaustive(names: list[str]) -> list[Pair]:
    """All N (N - 1) / 2 pairs, in input order."""
    names = _unique(names)
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def pairs_sequential(names: list[str], overlap: int = 10) -> list[Pair]:
    """Each image with its next ``overlap`` images (video / ordered captures)."""
    if overlap < 1:
        raise ValueError(f"overlap must be >= 1, got {overlap}")
    names = _unique(names)
    n = len(names)
    return [(names[i], names[j]) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))]


def vlad_descriptors(
    descriptors: list[np.ndarray],
    num_clusters: int = 64,
    iterations: int = 15,
    sample_per_image: int = 300,
    seed: int = 0,
) -> np.ndarray:
    """VLAD global descriptors of a set of images from their local descriptors.

    The codebook is spherical k-means (cosine assignment) on up to ``sample_per_image``
    descriptors of every image; each image's residuals to their nearest centre are summed
    per centre, signed-square-rooted, L2-normalised per centre (intra-normalisation) and
    flattened.

    Args:
        descriptors: one float (N_i, D) array per image (rows L2-normalised, e.g. RootSIFT);
            an image with no descriptors gets a zero row.
        num_clusters: codebook size K (clipped to the number of sampled descriptors).
        iterations: k-means iterations.
        sample_per_image: descriptors per image used to fit the codebook.
        seed: random seed (sampling and initial centres): the result is deterministic.

    Returns:
        float32 (num_images, K * D).
    """
    if not descriptors:
        raise ValueError("vlad_descriptors needs at least one image's descriptors")
    dims = {int(d.shape[1]) for d in descriptors if np.asarray(d).ndim == 2 and len(d)}
    if len(dims) > 1:
        raise ValueError(f"all images' descriptors must have the same dimension, got {dims}")
    if not dims:
        return np.zeros((len(descriptors), 1), np.float32)
    dim = dims.pop()
    rng = np.random.default_rng(seed)
    sample = []
    for d in descriptors:
        d = np.asarray(d, np.float32)
        if len(d):
            take = min(len(d), sample_per_image)
            sample.append(d[rng.choice(len(d), take, replace=False)])
    data = np.concatenate(sample)
    k = max(1, min(num_clusters, len(data)))
    centres = data[rng.choice(len(data), k, replace=False)].copy()
    for _ in range(iterations):
        assign = np.argmax(data @ centres.T, axis=1)
        sums = np.zeros_like(centres)
        np.add.at(sums, assign, data)
        counts = np.bincount(assign, minlength=k)
        filled = counts > 0
        norms = np.linalg.norm(sums[filled], axis=1, keepdims=True)
        centres[filled] = sums[filled] / np.maximum(norms, 1e-12)
    out = np.zeros((len(descriptors), k * dim), np.float32)
    for i, d in enumerate(descriptors):
        d = np.asarray(d, np.float32)
        if not len(d):
            continue
        assign = np.argmax(d @ centres.T, axis=1)
        v = np.zeros((k, dim), np.float64)
        np.add.at(v, assign, d - centres[assign])
        v = np.sign(v) * np.sqrt(np.abs(v))
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        out[i] = v.ravel()
    return out


def pairs_retrieval(
    global_descs: np.ndarray, names: list[str], num_neighbors: int = 20
) -> list[Pair]:
    """Each image with its ``num_neighbors`` most similar images (cosine similarity).

    Args:
        global_descs: float (N, D), one global descriptor per image, rows in ``names`` order.
        names: the N image names.
        num_neighbors: neighbours per image (clipped to N - 1).

    Returns:
        the union of the k-NN pairs (symmetrised, deduplicated), ordered as in ``names``.
    """
    names = _unique(names)
    d = np.asarray(global_descs, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != len(names):
        raise ValueError(
            f"global_descs must be (N, D) with N = {len(names)} images; got shape {d.shape}"
        )
    if num_neighbors < 1:
        raise ValueError(f"num_neighbors must be >= 1, got {num_neighbors}")
    n = len(names)
    if n < 2:
        return []
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    sim = d @ d.T
    np.fill_diagonal(sim, -np.inf)
    k = min(num_neighbors, n - 1)
    nn = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    keep: set[tuple[int, int]] = set()
    for i in range(n):
        for j in nn[i]:
            keep.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(keep)]


PAIR_MODES = ("auto", "exhaustive", "retrieval", "sequential")


def select_pairs(
    names: list[str],
    global_descs: np.ndarray | Callable[[], np.ndarray] | None = None,
    max_exhaustive: int = 60,
    num_neighbors: int = 20,
    mode: str = "auto",
) -> list[Pair]:
    """Image pairs to match.

    ``mode="auto"``: exhaustive up to ``max_exhaustive`` images, retrieval above;
    ``"exhaustive"``, ``"retrieval"`` (``num_neighbors`` per image by global descriptor)
    and ``"sequential"`` (each image with its next ``num_neighbors``, for videos) force one.
    ``global_descs`` may be a callable that computes them: it is called only for retrieval.

    Raises:
        ValueError: unknown mode, or retrieval without ``global_descs``.
    """
    if mode not in PAIR_MODES:
        raise ValueError(f"pair mode must be one of {PAIR_MODES}, got {mode!r}")
    if mode == "exhaustive" or (mode == "auto" and len(names) <= max_exhaustive):
        pairs = pairs_exhaustive(names)
        logger.info("pairs: exhaustive, %d images -> %d pairs", len(names), len(pairs))
        return pairs
    if mode == "sequential":
        pairs = pairs_sequential(names, num_neighbors)
        logger.info("pairs: sequential (overlap %d), %d images -> %d pairs", num_neighbors,
                    len(names), len(pairs))
        return pairs
    if global_descs is None:
        raise ValueError(
            f"retrieval pairs for {len(names)} images need global_descs (N, D); pass them, "
            "or use exhaustive pairs"
        )
    if callable(global_descs):
        global_descs = global_descs()
    pairs = pairs_retrieval(global_descs, names, num_neighbors)
    logger.info(
        "pairs: retrieval (k=%d), %d images -> %d pairs", num_neighbors, len(names), len(pairs)
    )
    return pairs


def write_pairs_txt(pairs: list[Pair], path: str | Path) -> Path:
    """Write one ``name0 name1`` line per pair (COLMAP / hloc pairs format).

    Raises:
        ValueError: a name contains whitespace (the format cannot hold it).
    """
    path = Path(path)
    for a, b in pairs:
        if any(c.isspace() for c in a + b):
            raise ValueError(f"image names with whitespace cannot go in a pairs file: {a!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def read_pairs_txt(path: str | Path) -> list[Pair]:
    """Read a pairs file written by :func:`write_pairs_txt`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file {path} does not exist")
    out = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 2:
            out.append((parts[0], parts[1]))
    return out
