"""Image pairs to match: exhaustive, sequential, or by global-descriptor retrieval.

Pairs are (name0, name1) tuples with name0 before name1 in the input order, no
duplicates and no self pairs.

Global descriptors for :func:`pairs_retrieval` are computed by the caller, one float
(N, D) row per image; cosine similarity is used (rows are L2-normalised here). A cheap
choice that needs no learned model is the L2-normalised mean of an image's RootSIFT (or
dense) descriptors inside its mask; a VLAD-lite (residuals to a small k-means codebook,
power- and L2-normalised) separates views better on large sets.
"""

from __future__ import annotations

import logging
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
    global_descs: np.ndarray | None = None,
    max_exhaustive: int = 60,
    num_neighbors: int = 20,
    mode: str = "auto",
) -> list[Pair]:
    """Image pairs to match.

    ``mode="auto"``: exhaustive up to ``max_exhaustive`` images, retrieval above;
    ``"exhaustive"``, ``"retrieval"`` (``num_neighbors`` per image by global descriptor)
    and ``"sequential"`` (each image with its next ``num_neighbors``, for videos) force one.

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
