"""Feature backends of :func:`sadnet_sfm.sfm.pipeline.reconstruct`: one object per
matcher that extracts the features of every image and matches a pair, so that the
wiring has no branch on the matcher's name.

- :class:`HDMBackend` (``matcher="hdm"``, the paper's): sROI grid keypoints, dense
  descriptors and HOL (:func:`sadnet_sfm.matching.hdm.extract_features`, Sec. III-B) in
  each image's canonical frame (``orientation="auto"``, :mod:`sadnet_sfm.sroi.canonical`)
  plus the extra frames of the pairs those frames leave apart; HOL-Deep matching (eqs.
  13-16) of each pair in every frame it has; optional pair screening.
- :class:`SIFTBackend` (``matcher="sift"``): OpenCV SIFT inside the mask, RootSIFT
  descriptors, mutual nearest neighbours + Lowe's ratio.

Keypoints are in original-image pixels (pixel centres at integers) and inside the
original masks.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.features.base import get_descriptor
from sadnet_sfm.features.sift import detect_rootsift
from sadnet_sfm.io.images import read_grey
from sadnet_sfm.io.masks import inside_mask, resize_mask
from sadnet_sfm.matching.hdm import extract_features, hdm_match
from sadnet_sfm.matching.pairs import screen_pairs
from sadnet_sfm.sfm.config import ReconstructConfig
from sadnet_sfm.sfm.resume import FeatureSet, FrameKey
from sadnet_sfm.sroi.canonical import (
    Canonical,
    CoarseFeatures,
    average_similarities,
    canonical_warp,
    coarse_features,
    pair_frames,
    pair_similarities,
    to_source,
)
from sadnet_sfm.sroi.grid import refine_keypoints
from sadnet_sfm.types import ImageFeatures
from sadnet_sfm.utils import parallel_map

logger = logging.getLogger("sadnet_sfm")

Pair = tuple[str, str]


class HDMBackend:
    """``matcher="hdm"``: sROI grid + HOL-Deep matching, in canonical and pair frames."""

    name = "hdm"

    def extract(self, images_dir: Path, names: list[str], masks: dict[str, np.ndarray],
                conf: ReconstructConfig, timings: dict[str, float]) -> FeatureSet:
        """Features of every image in its canonical frame and of the pairs' extra frames;
        ``timings["canonical"]`` is the cost of the frames (orientation "auto")."""
        descriptor = get_descriptor(conf.features.descriptor)
        dim = int(descriptor.dim)
        if conf.features.orientation != "auto":
            def upright(n: str) -> tuple[Any, np.ndarray, np.ndarray]:
                grey, scale, mask = read_working(images_dir, n, masks[n],
                                                 conf.features.max_image_size)
                return hdm_image_features(images_dir, n, grey, scale, mask, masks[n],
                                          descriptor, dim, conf, Canonical())

            found = parallel_map(upright, names, conf.num_workers, "features", "img")
            return _collect([(n, None) for n in names], found, names, [], None, self.keep)
        t = time.perf_counter()
        loaded, frames, extra_frames, summary = canonical_frames(images_dir, names, masks, conf)
        timings["canonical"] = time.perf_counter() - t
        items: list[Any] = [(k, None) for k in range(len(names))]
        items += sorted({(p.image, p.frame) for p in extra_frames},
                        key=lambda x: (x[0], x[1].angle_deg, x[1].scale))
        uses = np.bincount([k for k, _ in items], minlength=len(names))

        def framed(item: tuple[int, Canonical | None]) -> tuple[Any, np.ndarray, np.ndarray]:
            k, frame = item
            g8, scale, mask = loaded[k]
            uses[k] -= 1
            if uses[k] == 0:
                loaded[k] = None  # free the working image once described in every frame
            n = names[k]
            return hdm_image_features(images_dir, n, g8.astype(np.float32) / 255.0, scale,
                                      mask, masks[n], descriptor, dim, conf,
                                      frames[n] if frame is None else frame)

        found = parallel_map(framed, items, conf.num_workers, "features", "img")
        keys: list[FrameKey] = [(names[k], frame) for k, frame in items]
        return _collect(keys, found, names, extra_frames, summary, self.keep)

    @staticmethod
    def keep(out: FeatureSet, key: FrameKey, features: ImageFeatures) -> None:
        """Store one frame's features in ``out`` (by image and frame)."""
        out.feats[key] = features

    def screen(self, pairs: list[Pair], fs: FeatureSet, cameras: dict[str, Any],
               conf: ReconstructConfig) -> list[Pair] | None:
        """``pairs`` left after the screening pass (``conf.pairs.screen``); None = not screened."""
        if not conf.pairs.screen or not pairs:
            return None
        base = {n: fs.feats[(n, None)] for n in fs.keypoints}
        kept, _ = screen_pairs(pairs, base, fs.keypoints, cameras, conf.matching.hdm,
                               conf.pairs.screening, conf.verify, conf.num_workers)
        return kept

    def match(self, fs: FeatureSet, pair: Pair,
              conf: ReconstructConfig) -> tuple[np.ndarray, np.ndarray]:
        """Matches int64 (K, 2) into ``fs.keypoints`` and their S, float32 (K,): the pair
        in the canonical frames, then in each extra frame it has (other keypoint rows)."""
        a, b = pair
        found = [hdm_match(fs.feats[(a, None)], fs.feats[(b, None)], conf.matching.hdm)]
        extra = fs.pair_frames.get(pair, []) + [
            (kb, ka) for ka, kb in fs.pair_frames.get((b, a), [])]
        for ka, kb in extra:
            m, sc = hdm_match(fs.feats[ka], fs.feats[kb], conf.matching.hdm)
            found.append((m + np.array([fs.offsets[ka], fs.offsets[kb]], m.dtype), sc))
        if len(found) == 1:
            return found[0]
        return np.concatenate([m for m, _ in found]), np.concatenate([x for _, x in found])


class SIFTBackend:
    """``matcher="sift"``: OpenCV SIFT inside the mask, RootSIFT, mutual NN + ratio."""

    name = "sift"

    def extract(self, images_dir: Path, names: list[str], masks: dict[str, np.ndarray],
                conf: ReconstructConfig, timings: dict[str, float]) -> FeatureSet:
        """RootSIFT keypoints of every image inside its mask (``timings`` unused)."""

        def sift(n: str) -> tuple[Any, np.ndarray, np.ndarray]:
            grey, scale, mask = read_working(images_dir, n, masks[n], conf.features.max_image_size)
            found = detect_rootsift(grey, mask, conf.features.sift_max_features)
            xy_orig = ((found.keypoints + 0.5) / scale - 0.5).astype(np.float32)
            inside = inside_mask(masks[n], xy_orig)
            return found.descriptors[inside], xy_orig[inside], found.descriptors[inside]

        found = parallel_map(sift, names, conf.num_workers, "features", "img")
        return _collect([(n, None) for n in names], found, names, [], None, self.keep)

    @staticmethod
    def keep(out: FeatureSet, key: FrameKey, descriptors: np.ndarray) -> None:
        """Store one image's RootSIFT descriptors in ``out`` (by image)."""
        out.sift[key[0]] = descriptors

    def screen(self, pairs: list[Pair], fs: FeatureSet, cameras: dict[str, Any],
               conf: ReconstructConfig) -> list[Pair] | None:
        """No screening for SIFT (None)."""
        return None

    def match(self, fs: FeatureSet, pair: Pair,
              conf: ReconstructConfig) -> tuple[np.ndarray, np.ndarray]:
        """Mutual NN + ratio matches int64 (K, 2); the scores are ones (no S)."""
        m = match_mutual_ratio(fs.sift[pair[0]], fs.sift[pair[1]], conf.matching.sift_ratio)
        return m, np.ones(len(m), np.float32)


BACKENDS = {"hdm": HDMBackend(), "sift": SIFTBackend()}


def backend_for(conf: ReconstructConfig) -> HDMBackend | SIFTBackend:
    """The backend of ``conf.matcher``."""
    return BACKENDS[conf.matcher]


def _collect(keys: list[FrameKey], found: list[tuple[Any, np.ndarray, np.ndarray]],
             names: list[str], extra_frames: list, summary: dict | None,
             keep: Callable[[FeatureSet, FrameKey, Any], None]) -> FeatureSet:
    """The :class:`FeatureSet` of the per-frame results ``found`` (features, keypoints,
    descriptors) of ``keys``, each frame's features stored by the backend's ``keep``: each
    image's keypoints are its frames' rows one after another."""
    out = FeatureSet({}, {}, {}, {}, {}, [], summary)
    kps_parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for key, (f, kps, desc) in zip(keys, found, strict=True):
        n, frame = key
        keep(out, key, f)
        out.offsets[key] = sum(len(x) for x in kps_parts[n])
        kps_parts[n].append(kps)
        if frame is None:
            out.local_descs.append(desc)
    out.keypoints = {n: parts[0] if len(parts) == 1 else np.concatenate(parts)
                     for n, parts in kps_parts.items()}
    for p in extra_frames:
        a, b = names[p.i], names[p.j]
        ka: FrameKey = (a, p.frame if p.image == p.i else None)
        kb: FrameKey = (b, p.frame if p.image == p.j else None)
        out.pair_frames.setdefault((a, b), []).append((ka, kb))
    return out


def strongest(scores: np.ndarray, candidates: np.ndarray, fraction: float) -> np.ndarray:
    """bool (N,): the ``fraction`` of the ``candidates`` (bool (N,)) with the largest scores."""
    keep = np.zeros(len(scores), dtype=bool)
    idx = np.flatnonzero(candidates)
    k = int(np.ceil(fraction * len(idx)))
    if k > 0:
        order = np.argsort(-scores[idx], kind="stable")[:k]
        keep[idx[order]] = True
    return keep


def match_mutual_ratio(d0: np.ndarray, d1: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest neighbours (L2) passing Lowe's ratio test; int64 (K, 2)."""
    if len(d0) < 2 or len(d1) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(d0, d1, k=2)
    back = bf.match(d1, d0)
    back_idx = np.full(len(d1), -1, np.int64)
    for m in back:
        back_idx[m.queryIdx] = m.trainIdx
    out = [
        (m[0].queryIdx, m[0].trainIdx)
        for m in knn
        if len(m) == 2
        and m[0].distance < ratio * m[1].distance
        and back_idx[m[0].trainIdx] == m[0].queryIdx
    ]
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def read_working(images_dir: Path, name: str, mask: np.ndarray,
                  max_size: int | None) -> tuple[np.ndarray, float, np.ndarray]:
    """(grey float32 (h, w) at the working resolution, its scale, mask bool (h, w))."""
    grey, scale = read_grey(images_dir / name, max_size)
    return grey, scale, resize_mask(mask, grey.shape)


def hdm_image_features(images_dir: Path, name: str, grey: np.ndarray, scale: float,
                  mask: np.ndarray, orig_mask: np.ndarray, descriptor: Any, dim: int,
                  conf: ReconstructConfig, canon: Canonical) -> tuple[ImageFeatures, np.ndarray,
                                                                      np.ndarray]:
    """sROI grid features of one image in its canonical frame (the working image itself
    when ``canon`` is the identity), keypoints in original pixels, descriptors; all inside
    the original mask."""
    work_scale = 1.0
    if canon.is_identity:
        M = None
    else:
        grey, mask, M = canonical_warp(grey, mask, canon, conf.features.canonical,
                                       max_side=2 * max(grey.shape))
        work_scale = float(np.hypot(M[0, 0], M[1, 0]))
    fc = conf.features
    f = extract_features(grey, mask, descriptor, fc.stride, fc.refine, fc.min_coverage)
    f.scale = scale
    if M is None:
        kps = f.keypoints_original()
    else:
        kps = (to_source(f.keypoints, M) + 0.5) / scale - 0.5
    total = scale * work_scale  # working-frame px per original px
    if fc.refine_original and total < 1.0 and fc.refine == "dog":
        full, _ = read_grey(images_dir / name, None)
        kps = refine_keypoints(full, kps, fc.stride / 4.0 / total, max(1, round(0.5 / total)))
    # The grid lives on the resized (and warped) mask; keep only points whose
    # original-resolution pixel is in the original mask: every observation is an object pixel.
    inside = inside_mask(orig_mask, kps)
    if conf.features.keypoint_fraction < 1.0 and f.scores is not None:
        inside &= strongest(f.scores, inside, conf.features.keypoint_fraction)
    f = f.subset(inside)
    desc = f.descriptors if f.descriptors is not None else np.zeros((0, dim), np.float32)
    return f, kps[inside].astype(np.float32), desc


def canonical_frames(images_dir: Path, names: list[str], masks: dict[str, np.ndarray],
                      conf: ReconstructConfig) -> tuple[list, dict[str, Canonical], list, dict]:
    """Working images (uint8 grey, scale, mask) of every image, the canonical similarity of
    each and the extra frames of the pairs they leave apart (:mod:`sadnet_sfm.sroi.
    canonical`), with a summary for the report."""

    def load(n: str) -> tuple[np.ndarray, float, np.ndarray, CoarseFeatures]:
        grey, scale, mask = read_working(images_dir, n, masks[n], conf.features.max_image_size)
        # uint8 keeps the grey exactly (read_grey divides 8-bit values by 255)
        g8 = np.rint(grey * 255.0).astype(np.uint8)
        return g8, scale, mask, coarse_features(g8, mask, conf.features.canonical)

    loaded = parallel_map(load, names, conf.num_workers, "coarse", "img")
    edges = pair_similarities([x[3] for x in loaded], conf.features.canonical)
    canon = average_similarities(len(names), edges, conf.features.canonical)
    extra_frames = pair_frames(edges, canon, conf.features.canonical)
    frames = {n: c for n, c in zip(names, canon, strict=True)}
    moved = {n: [round(c.angle_deg, 2), round(c.scale, 4)] for n, c in frames.items()
             if not c.is_identity}
    logger.info("canonical frames: %d pair similarities, %d of %d images rotated / scaled%s; "
                "%d pairs matched again in a frame of their own",
                len(edges), len(moved), len(names),
                (": " + ", ".join(f"{n} {a:g} deg x{s:g}" for n, (a, s) in moved.items()))
                if moved else "", len(extra_frames))
    summary = {"num_pair_similarities": len(edges), "warped": moved,
               "num_pair_frames": len(extra_frames),
               "pair_frames": sorted({f"{names[p.image]} {p.frame.angle_deg:g} deg "
                                      f"x{p.frame.scale:.3g}" for p in extra_frames})}
    return [x[:3] for x in loaded], frames, extra_frames, summary
