"""Image pairs to match: exhaustive, sequential, or by global-descriptor retrieval, and
the coarse-HDM screen of candidate pairs (:func:`screen_pairs`).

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

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from sadnet_sfm.matching.hdm import HDMConfig, hdm_match
from sadnet_sfm.sfm.database import VerificationConfig, estimate_two_view_geometry
from sadnet_sfm.types import ImageFeatures
from sadnet_sfm.utils import parallel_map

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


def transitive_pairs(names: list[str], inliers: dict[Pair, int], tried: set[frozenset[str]],
                     min_inliers: int) -> list[Pair]:
    """Pairs (a, c) not yet ``tried`` whose images share a neighbour b with a-b and b-c
    verified by at least ``min_inliers`` inliers (``inliers``: per verified pair): the
    overlaps a retrieval or a sequential pair list left out (COLMAP's transitive matching).

    Returns the pairs in the order of ``names`` (name0 before name1), sorted.
    """
    order = {n: i for i, n in enumerate(names)}
    neighbours: dict[str, set[str]] = {}
    for (a, b), k in inliers.items():
        if k >= min_inliers:
            neighbours.setdefault(a, set()).add(b)
            neighbours.setdefault(b, set()).add(a)
    found: set[Pair] = set()
    for near in neighbours.values():
        near_sorted = sorted(near, key=order.__getitem__)
        for i, a in enumerate(near_sorted):
            for c in near_sorted[i + 1:]:
                if frozenset((a, c)) not in tried:
                    found.add((a, c))
    return sorted(found, key=lambda p: (order[p[0]], order[p[1]]))


@dataclass(frozen=True)
class ScreenConfig:
    """Pair screening by a coarse HDM pass (:func:`screen_pairs`).

    Attributes:
        step: keep the sROI grid points whose cell (col, row) has col % step == 0 and
            row % step == 0 (step 2: ~1/4 of the points in each image, ~1/16 of the
            descriptor matmul of the full match).
        candidates: HDM shortlist size of the coarse pass (the full match's is 16); the
            coarse pass only has to count, and on fox k = 4 halves its cost with the same
            screen.
        min_inliers: keep a pair when its coarse matches have at least this many inliers
            in the coarse verification. The count on pairs that do not overlap is the fit
            of an F to random matches: median 10 (fox) / 9 (lego), 95th percentile 11-13
            (about 300-800 coarse matches per pair), and the pairs that verify with only
            15-29 inliers get 9-19, inside that noise. On lego 12 maps 14 of 50 cameras
            on the mirrored side and 11 registers 48 of 50; 10 (the default) is the largest
            value that kept lego right, and it screens out only 14% of fox's pairs
            (1058 of 1225 kept, every pair that verifies among them).
        max_error_px: inlier threshold of the coarse verification (original-image pixels).
            Wider than the full verification's 2 px: a coarse point's true correspondence
            is often between two coarse grid points of the other image.
        max_iters: RANSAC iterations of the coarse verification.
    """

    step: int = 2
    candidates: int = 4
    min_inliers: int = 10
    max_error_px: float = 4.0
    max_iters: int = 1000

    def __post_init__(self) -> None:
        if self.step < 1:
            raise ValueError(f"ScreenConfig.step must be >= 1, got {self.step}")
        if self.candidates < 2:
            raise ValueError(f"ScreenConfig.candidates must be >= 2, got {self.candidates}")
        if self.min_inliers < 1:
            raise ValueError(f"ScreenConfig.min_inliers must be >= 1, got {self.min_inliers}")
        if not self.max_error_px > 0:
            raise ValueError(f"ScreenConfig.max_error_px must be > 0, got {self.max_error_px}")
        if self.max_iters < 1:
            raise ValueError(f"ScreenConfig.max_iters must be >= 1, got {self.max_iters}")


def grid_subsample(cells: np.ndarray, step: int) -> np.ndarray:
    """bool (N,): the grid points whose cell (col, row) (int (N, 2)) has col and row
    divisible by ``step`` (the sROI grid at ``step`` times the stride)."""
    if step < 1:
        raise ValueError(f"grid subsampling step must be >= 1, got {step}")
    cells = np.asarray(cells).reshape(-1, 2)
    return (cells[:, 0] % step == 0) & (cells[:, 1] % step == 0)


def screen_pairs(
    pairs: list[Pair],
    features: dict[str, ImageFeatures],
    keypoints: dict[str, np.ndarray],
    cameras: dict[str, pycolmap.Camera],
    hdm_conf: HDMConfig,
    conf: ScreenConfig | None = None,
    verify: VerificationConfig | None = None,
    num_workers: int | None = None,
) -> tuple[list[Pair], dict[Pair, int]]:
    """The pairs worth a full match, by HDM on a subsample of each image's grid points.

    Not a lossless screen, hence off by default (``ReconstructConfig.pairs.screen``): the pairs
    that verify with few inliers cannot be told from pairs that do not overlap on a
    subsample, and dropping them costs accuracy (see ``ScreenConfig.min_inliers``).

    Every pair is matched (HDM, eqs. 13-16, ``hdm_conf`` with ``conf.candidates``) on the
    points of :func:`grid_subsample` (``conf.step``) and its coarse matches are verified
    like the full ones (:func:`sadnet_sfm.sfm.database.estimate_two_view_geometry`, with
    ``conf.max_error_px`` and ``conf.max_iters``); pairs with ``>= conf.min_inliers``
    coarse inliers are kept. The raw coarse match count is a poor screen: pairs that do
    not overlap still get hundreds of mutual matches on a grid, and their number depends
    on the set (fox: every pair that verifies with >= 30 inliers has >= 46 coarse
    matches, lego: >= 21). Measured with ``min_inliers=12`` (exhaustive pairs, full
    verification as the truth): fox keeps 530 of 1225 pairs, 100% of those with >= 50
    inliers, 99.6% of those with >= 30 (243), 89% of those with >= 15 (419) and 99.2% of
    all inliers; lego keeps 351, 100% / 99.6% (228) / 78% (411), 96.8% of the inliers.
    End to end this halves fox's matching time but raised its median rotation error
    (0.35-0.50 deg against 0.23-0.31 deg, two runs each) and put 14 of lego's 50 cameras
    on the mirrored side. With 10, lego stays right (median 0.24 deg, 655 pairs kept).

    Args:
        pairs: candidate pairs (names in ``features``).
        features: ImageFeatures per image (keypoints (N, 2), cells (N, 2),
            descriptors (N, D), hol (N, 116)), the ones the full match will use.
        keypoints: float32 (N, 2) per image, the same points in original-image pixels
            (row i = ``features[name]`` point i), as written to the database.
        cameras: the images' cameras (verification).
        hdm_conf: the full match's HDM options (the coarse pass changes ``candidates``).
        conf: screening options (None = defaults).
        verify: the full verification's options (``confidence``, ``use_essential``;
            None = defaults).
        num_workers: pairs screened at once (None = one per CPU core).

    Returns:
        (kept pairs in input order, coarse inlier count of every pair).
    """
    conf = conf if conf is not None else ScreenConfig()
    verify = verify if verify is not None else VerificationConfig()
    coarse_hdm = dataclasses.replace(hdm_conf, candidates=conf.candidates)
    coarse_verify = dataclasses.replace(verify, max_error_px=conf.max_error_px,
                                        max_iters=conf.max_iters, min_num_inliers=1)
    sub: dict[str, tuple[ImageFeatures, np.ndarray]] = {}
    for name in {n for p in pairs for n in p}:
        f = features[name]
        keep = grid_subsample(f.cells, conf.step)
        sub[name] = (f.subset(keep), np.flatnonzero(keep))

    def count(pair: Pair) -> int:
        (f0, i0), (f1, i1) = sub[pair[0]], sub[pair[1]]
        m = hdm_match(f0, f1, coarse_hdm)[0]
        if len(m) < 8:
            return 0
        m = np.stack([i0[m[:, 0]], i1[m[:, 1]]], axis=1)
        tvg = estimate_two_view_geometry(keypoints[pair[0]], keypoints[pair[1]], m,
                                         cameras[pair[0]], cameras[pair[1]], coarse_verify)
        return int(len(tvg.inlier_matches))

    counts = dict(zip(pairs, parallel_map(count, pairs, num_workers, "screen"), strict=True))
    kept = [p for p in pairs if counts[p] >= conf.min_inliers]
    logger.info("pairs: coarse screen (every %d cells, >= %d coarse inliers) kept %d of %d",
                conf.step, conf.min_inliers, len(kept), len(pairs))
    return kept, counts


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
