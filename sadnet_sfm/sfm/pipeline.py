"""Object-only SfM: sROI features -> pairs -> matches -> verification -> mapping -> export.

Stages (each a plain function from the modules it wires):

1. read images (grey, resized to ``max_image_size``) and masks (``masks_dir`` or the whole
   image), build one camera per image (:func:`sadnet_sfm.io.images.camera_for_image`);
2. features: ``matcher="hdm"``: sROI grid keypoints + dense descriptor + HOL
   (:func:`sadnet_sfm.matching.hdm.extract_features`, paper Sec. III-B);
   ``matcher="sift"``: OpenCV SIFT detected inside the mask, RootSIFT descriptors;
3. pairs: exhaustive up to ``max_exhaustive`` images, else retrieval on VLAD global
   descriptors of each image's local descriptors (:mod:`sadnet_sfm.matching.pairs`);
4. matching: HDM (eqs. 13-16) or mutual nearest neighbours + Lowe ratio;
5. database (keypoints in original-image pixels; the +0.5 is added by
   :mod:`sadnet_sfm.sfm.database`), verification (``"ours"``: OpenCV MAGSAC++;
   ``"colmap"``: ``pycolmap.verify_matches``), mapping (:mod:`sadnet_sfm.sfm.mapping`);
6. export ``points.ply`` / ``points.glb`` and ``report.json``.

Outputs in ``out_dir``: ``database.db``, ``pairs.txt``, ``sparse/0`` (largest model;
others in ``sparse/1..``), ``points.ply``, ``points.glb``, ``report.json``, ``config.json``;
``features.h5`` / ``matches.h5`` (hloc's layout, :mod:`sadnet_sfm.io.hloc`),
``database_verified.db`` (the database as verified, before mapping edits it) and
``stages.json``, which ``resume`` reads (:mod:`sadnet_sfm.sfm.resume`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sadnet_sfm.config import from_dict, to_dict, write_config
from sadnet_sfm.features.base import get_descriptor
from sadnet_sfm.features.sift import detect_rootsift
from sadnet_sfm.io.images import (
    camera_for_image,
    image_size,
    list_images,
    mask_path_for,
    read_grey,
    read_mask,
)
from sadnet_sfm.matching.hdm import HDMConfig, extract_features, hdm_match
from sadnet_sfm.matching.pairs import (
    ScreenConfig,
    screen_pairs,
    select_pairs,
    vlad_descriptors,
    write_pairs_txt,
)
from sadnet_sfm.sfm.database import (
    VerificationConfig,
    estimate_two_view_geometries,
    read_database,
    verify_matches,
    write_database,
    write_two_view_geometries,
)
from sadnet_sfm.sfm.export import export_points
from sadnet_sfm.sfm.mapping import MappingConfig, run_mapping_models, write_models
from sadnet_sfm.sfm.pose_refine import PoseRefineConfig, refine_with_sift
from sadnet_sfm.sfm.report import (
    ReconstructionError,
    Report,
    dropped_views,
    no_model_message,
    write_run_report,
)
from sadnet_sfm.sfm.resume import (
    FeatureSet,
    FrameKey,
    MatchStore,
    copy_database,
    finished_run,
    input_fingerprint,
    load_features,
    prepare_resume,
    read_stage,
    save_features,
    stage_values,
    write_stage,
)
from sadnet_sfm.sfm.silhouette import map_with_silhouette_check
from sadnet_sfm.sroi.canonical import (
    Canonical,
    CanonicalConfig,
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

MATCHERS = ("hdm", "sift")
VERIFICATIONS = ("ours", "colmap")
ORIENTATIONS = ("auto", "upright")


# HDM preset for multi-view SfM. HOL (eqs. 9-11) describes the sROI *shape* around a point;
# the paper designs it for IR/visible pairs seen from (nearly) the same viewpoint. Between
# SfM views the object's silhouette changes, so its weight delta must be far smaller than
# the IR/visible default: on the synthetic demo (views 15-45 deg apart, 640x480) the share
# of HDM matches within 1 px of the true epipolar line falls from 0.68 (delta = 1e-4) to
# 0.09 (delta = 0.01), and the mapper then fails (median rotation error 129 deg). A Lowe
# ratio of 0.9 on the descriptor distance removes the ambiguous grid points (0.68 -> 0.86).
# With HOL as a tie-breaker the shortlist search (16 S_deep candidates per point) gives the
# exact search's matches (lego: 150 of 150, demo: 391 of 391) about 5x faster. 8 candidates
# instead of 16 (top-k and the k chi^2 HOL terms cost more than the descriptor product),
# quiet machine: fox matching 60-64 s -> 41.5 s, rotation median / max 0.279 / 0.73 deg
# (16: 0.23-0.35 over runs); lego 46-53 s -> 38.0 s, 50/50, 0.178 / 0.49; 4 candidates
# saved only 3.5 s more on fox (0.307 / 1.88). The candidates come from a bfloat16 S_deep
# where this CPU multiplies bfloat16 faster (AMX here: 2 vs 12-15 ms per 2048 x 2625 x 128
# product), scored again in float32: 8 fox views, 28 pairs, 43 -> 38 ms per pair (the top-k
# then costs the most), 27,416 of 27,418 matches unchanged.
SFM_HDM = HDMConfig(delta=1e-4, ratio=0.9, search="shortlist", candidates=8,
                    shortlist_precision="auto")


@dataclass(frozen=True)
class ReconstructConfig:
    """Options of :func:`reconstruct`.

    Attributes:
        matcher: "hdm" (sROI grid + HOL-Deep matching, the paper's matcher) or "sift"
            (classical: OpenCV SIFT inside the mask, RootSIFT, mutual NN + ratio).
        mapper: "incremental" (COLMAP) or "global" (GLOMAP).
        max_image_size: features are computed with max(W, H) <= this (None = full size);
            keypoints are written in original-image pixels.
        stride, descriptor, refine, min_coverage: sROI grid options (HDM matcher).
        keypoint_fraction: share of each image's sROI grid points kept for matching, the
            strongest by |DoG| peak (``refine="dog"``); the sROI itself (HOL, eq. 15 areas)
            stays the whole mask. On fox, grid points in the weakest |DoG| decile are 3x
            less often in a track than those of the strongest (15% vs 44%) and have a
            larger reprojection error (1.30 vs 0.99 px median); matching cost grows with
            the square of the number of points.
        refine_original: when features are computed on a downscaled image, move each
            grid keypoint to the nearest fixed-scale |DoG| maximum of the original image
            (same physical scale) before it is written to the database
            (:func:`sadnet_sfm.sroi.grid.refine_keypoints`).
        orientation: HDM matcher: "auto" (the default) brings each view to a canonical
            in-plane rotation and scale before its sROI grid, descriptors and HOL are
            computed, and matches the pairs those frames leave apart once more in a frame
            of their own (:mod:`sadnet_sfm.sroi.canonical`: a coarse SIFT pass, pair
            similarities, rotation / scale averaging, pair frames); a set most of whose
            pairs agree with no rotation is left unturned. "upright" skips the stage.
            ``timings["canonical"]`` (also counted in ``timings["features"]``) is its cost;
            ``extra["canonical"]`` lists the warped views and the pair frames. The search
            window ``hdm.window_px`` assumes "upright".
        canonical: options of that stage.
        hdm: HOL-Deep matching options (eqs. 13-16).
        sift_max_features, sift_ratio: SIFT matcher options.
        pairs, max_exhaustive, num_neighbors: pair selection ("auto": exhaustive up to
            ``max_exhaustive`` images, else ``num_neighbors`` retrieval pairs per image;
            "exhaustive", "retrieval", "sequential"; see ``matching.pairs.select_pairs``).
        screen: HDM matcher: match the selected pairs first on a subsample of every
            image's grid points, verify those coarse matches, and match in full only the
            pairs with enough coarse inliers (``matching.pairs.screen_pairs``; options in
            ``screening``). Ignored by the SIFT matcher. ``pairs.txt`` lists the screened
            pairs; ``timings["screen"]`` is also counted in ``timings["matching"]``. Off by
            default: it drops pairs that verify with few inliers (on lego a threshold of 12
            put 14 of 50 cameras on the mirrored side), and at the threshold that keeps
            lego right (10) it saves little on fox.
        verification: "ours" (OpenCV MAGSAC++, E with a focal prior else F) or "colmap".
        verify: options of our verification; ``verify.max_error_px`` and
            ``verify.min_num_inliers`` are also used for COLMAP's.
        shared_camera: None = one shared camera when all images have the same size.
        intrinsics: optional known intrinsics for every image (see ``camera_for_image``).
        refine_intrinsics: refine focal length and distortion in bundle adjustment (as
            ``mapping`` says). None = refine unless ``intrinsics`` gives full parameters:
            given intrinsics are then trusted and kept fixed. Measured on fox with the true
            OPENCV intrinsics: median rotation error 0.31 deg fixed, 0.44 deg refined.
        mapping: mapper options.
        num_workers: image pairs matched at once, each with one torch thread (None = one
            per CPU core). Small per-pair tensors scale badly with intra-op threads: on the
            2-core machine one fox pair takes 0.34 s with 2 torch threads under load and
            0.11 s with one.
        remove_outliers, outlier_nb_neighbors, outlier_std_ratio: export filtering.
        silhouette_check: with masks, check the largest model against the silhouettes
            (epipolar tangency of every pair of registered cameras,
            :func:`sadnet_sfm.sfm.silhouette.map_with_silhouette_check`) and, while some
            cameras disagree with the consistent group (lego: 23 of 50 placed on the
            mirrored side), delete the verified pairs that support their placement and map
            again (the check itself takes about a second for 50 cameras).
        pose_refine: HDM matcher: after mapping, SIFT keypoints inside the masks matched
            along the model's epipolar geometry are added to the tracks, which are
            re-triangulated and adjusted with the grid's (:mod:`sadnet_sfm.sfm.pose_refine`;
            ``method="sift"``; off by default). ``timings["pose_refine"]`` is its cost.
    """

    matcher: str = "hdm"
    mapper: str = "incremental"
    max_image_size: int | None = 1024
    stride: int = 8
    descriptor: str = "rootsift"
    refine: str = "dog"
    min_coverage: float = 0.5
    refine_original: bool = False
    keypoint_fraction: float = 1.0
    orientation: str = "auto"
    canonical: CanonicalConfig = field(default_factory=CanonicalConfig)
    hdm: HDMConfig = field(default_factory=lambda: SFM_HDM)
    sift_max_features: int = 4096
    sift_ratio: float = 0.8
    pairs: str = "auto"
    max_exhaustive: int = 60
    num_neighbors: int = 20
    screen: bool = False
    screening: ScreenConfig = field(default_factory=ScreenConfig)
    verification: str = "ours"
    verify: VerificationConfig = field(default_factory=VerificationConfig)
    shared_camera: bool | None = None
    intrinsics: dict[str, Any] | None = None
    refine_intrinsics: bool | None = None
    mapping: MappingConfig = field(default_factory=MappingConfig)
    num_workers: int | None = None
    remove_outliers: bool = False
    outlier_nb_neighbors: int = 20
    outlier_std_ratio: float = 2.0
    silhouette_check: bool = True
    pose_refine: PoseRefineConfig = field(default_factory=PoseRefineConfig)

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {MATCHERS}, got {self.matcher!r}")
        if self.verification not in VERIFICATIONS:
            raise ValueError(
                f"verification must be one of {VERIFICATIONS}, got {self.verification!r}"
            )
        if self.mapper not in ("incremental", "global"):
            raise ValueError(f"mapper must be 'incremental' or 'global', got {self.mapper!r}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation must be one of {ORIENTATIONS}, got "
                             f"{self.orientation!r}")
        if not 0.0 < self.keypoint_fraction <= 1.0:
            raise ValueError(f"keypoint_fraction must be in (0, 1], got {self.keypoint_fraction}")
        if self.max_image_size is not None and self.max_image_size < 16:
            raise ValueError(f"max_image_size must be >= 16 or None, got {self.max_image_size}")
        if not isinstance(self.screening, ScreenConfig):
            raise ValueError(
                f"screening must be a ScreenConfig (a dict only through "
                f"reconstruct_config_from_dict), got {type(self.screening).__name__}"
            )


_NESTED = {"hdm": HDMConfig, "verify": VerificationConfig, "mapping": MappingConfig,
           "screening": ScreenConfig, "canonical": CanonicalConfig,
           "pose_refine": PoseRefineConfig}


def _strongest(scores: np.ndarray, candidates: np.ndarray, fraction: float) -> np.ndarray:
    """bool (N,): the ``fraction`` of the ``candidates`` (bool (N,)) with the largest scores."""
    keep = np.zeros(len(scores), dtype=bool)
    idx = np.flatnonzero(candidates)
    k = int(np.ceil(fraction * len(idx)))
    if k > 0:
        order = np.argsort(-scores[idx], kind="stable")[:k]
        keep[idx[order]] = True
    return keep


def _mapping_options(conf: ReconstructConfig) -> MappingConfig:
    """``conf.mapping`` with the intrinsics refinement that ``conf.refine_intrinsics`` asks."""
    refine = conf.refine_intrinsics
    if refine is None:
        refine = not (conf.intrinsics and "params" in conf.intrinsics)
    if refine:
        return conf.mapping
    return dataclasses.replace(conf.mapping, ba_refine_focal_length=False,
                               ba_refine_principal_point=False, ba_refine_extra_params=False)


def reconstruct_config_from_dict(values: dict[str, Any] | None) -> ReconstructConfig:
    """:class:`ReconstructConfig` from a (nested) dict; unknown keys raise ValueError."""
    values = dict(values or {})
    for key, cls in _NESTED.items():
        if isinstance(values.get(key), dict):
            values[key] = from_dict(cls, values[key])
    return from_dict(ReconstructConfig, values)


def _resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if mask.shape == shape:
        return mask
    out = cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return out.astype(bool)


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


def _inside(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """bool (N,): keypoints (pixel centres at integers) that fall on a True mask pixel."""
    h, w = mask.shape
    col = np.clip(np.floor(xy[:, 0] + 0.5).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(xy[:, 1] + 0.5).astype(np.int64), 0, h - 1)
    return mask[row, col]


def _load_masks(
    images_dir: Path, masks_dir: Path | None, names: list[str]
) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, int]]]:
    sizes, masks = {}, {}
    for n in names:
        w, h = image_size(images_dir / n)
        sizes[n] = (w, h)
        if masks_dir is None:
            masks[n] = np.ones((h, w), bool)
        else:
            path = mask_path_for(masks_dir, n)
            masks[n] = read_mask(path, (h, w))
            if not masks[n].any():
                logger.warning("mask %s is empty (no nonzero pixel): image %s gets no "
                               "keypoints and cannot be registered", path, n)
    return masks, sizes


def _read_working(images_dir: Path, name: str, mask: np.ndarray,
                  max_size: int | None) -> tuple[np.ndarray, float, np.ndarray]:
    """(grey float32 (h, w) at the working resolution, its scale, mask bool (h, w))."""
    grey, scale = read_grey(images_dir / name, max_size)
    return grey, scale, _resize_mask(mask, grey.shape)


def _hdm_features(images_dir: Path, name: str, grey: np.ndarray, scale: float,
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
        grey, mask, M = canonical_warp(grey, mask, canon, conf.canonical,
                                       max_side=2 * max(grey.shape))
        work_scale = float(np.hypot(M[0, 0], M[1, 0]))
    f = extract_features(grey, mask, descriptor, conf.stride, conf.refine, conf.min_coverage)
    f.scale = scale
    if M is None:
        kps = f.keypoints_original()
    else:
        kps = (to_source(f.keypoints, M) + 0.5) / scale - 0.5
    total = scale * work_scale  # working-frame px per original px
    if conf.refine_original and total < 1.0 and conf.refine == "dog":
        full, _ = read_grey(images_dir / name, None)
        kps = refine_keypoints(full, kps, conf.stride / 4.0 / total, max(1, round(0.5 / total)))
    # The grid lives on the resized (and warped) mask; keep only points whose
    # original-resolution pixel is in the original mask: every observation is an object pixel.
    inside = _inside(orig_mask, kps)
    if conf.keypoint_fraction < 1.0 and f.scores is not None:
        inside &= _strongest(f.scores, inside, conf.keypoint_fraction)
    f = f.subset(inside)
    desc = f.descriptors if f.descriptors is not None else np.zeros((0, dim), np.float32)
    return f, kps[inside].astype(np.float32), desc


def _canonical_frames(images_dir: Path, names: list[str], masks: dict[str, np.ndarray],
                      conf: ReconstructConfig) -> tuple[list, dict[str, Canonical], list, dict]:
    """Working images (uint8 grey, scale, mask) of every image, the canonical similarity of
    each and the extra frames of the pairs they leave apart (:mod:`sadnet_sfm.sroi.
    canonical`), with a summary for the report."""

    def load(n: str) -> tuple[np.ndarray, float, np.ndarray, CoarseFeatures]:
        grey, scale, mask = _read_working(images_dir, n, masks[n], conf.max_image_size)
        # uint8 keeps the grey exactly (read_grey divides 8-bit values by 255)
        g8 = np.rint(grey * 255.0).astype(np.uint8)
        return g8, scale, mask, coarse_features(g8, mask, conf.canonical)

    loaded = parallel_map(load, names, conf.num_workers, "coarse", "img")
    edges = pair_similarities([x[3] for x in loaded], conf.canonical)
    canon = average_similarities(len(names), edges, conf.canonical)
    extra_frames = pair_frames(edges, canon, conf.canonical)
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


def _image_features(images_dir: Path, names: list[str], masks: dict[str, np.ndarray],
                    conf: ReconstructConfig, timings: dict[str, float]) -> FeatureSet:
    """Feature stage: HDM (or SIFT) features of every image in its canonical frame, and
    of the extra frames of pairs (orientation "auto"); keypoints in original pixels."""
    out = FeatureSet({}, {}, {}, {}, {}, [], None)
    descriptor = get_descriptor(conf.descriptor) if conf.matcher == "hdm" else None
    dim = int(descriptor.dim) if descriptor is not None else 128
    extra_frames: list = []
    if conf.matcher == "hdm" and conf.orientation == "auto":
        t = time.perf_counter()
        loaded, frames, extra_frames, out.canonical = _canonical_frames(
            images_dir, names, masks, conf)
        timings["canonical"] = time.perf_counter() - t
        items: list[Any] = [(k, None) for k in range(len(names))]
        items += sorted({(p.image, p.frame) for p in extra_frames},
                        key=lambda x: (x[0], x[1].angle_deg, x[1].scale))
        uses = np.bincount([k for k, _ in items], minlength=len(names))

        def image_features(item: tuple[int, Canonical | None]) -> tuple[Any, np.ndarray,
                                                                         np.ndarray]:
            k, frame = item
            g8, scale, mask = loaded[k]
            uses[k] -= 1
            if uses[k] == 0:
                loaded[k] = None  # free the working image once described in every frame
            n = names[k]
            return _hdm_features(images_dir, n, g8.astype(np.float32) / 255.0, scale, mask,
                                 masks[n], descriptor, dim, conf,
                                 frames[n] if frame is None else frame)

        keys: list[FrameKey] = [(names[k], frame) for k, frame in items]
    else:

        def image_features(n: str) -> tuple[Any, np.ndarray, np.ndarray]:
            grey, scale, mask = _read_working(images_dir, n, masks[n], conf.max_image_size)
            if conf.matcher == "hdm":
                return _hdm_features(images_dir, n, grey, scale, mask, masks[n], descriptor,
                                     dim, conf, Canonical())
            found = detect_rootsift(grey, mask, conf.sift_max_features)
            xy, desc = found.keypoints, found.descriptors
            xy_orig = ((xy + 0.5) / scale - 0.5).astype(np.float32)
            inside = _inside(masks[n], xy_orig)
            return desc[inside], xy_orig[inside], desc[inside]

        items = list(names)
        keys = [(n, None) for n in names]

    kps_parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for key, (f, kps, desc) in zip(
        keys, parallel_map(image_features, items, conf.num_workers, "features", "img"),
        strict=True,
    ):
        n, frame = key
        if conf.matcher == "hdm":
            out.feats[key] = f
        else:
            out.sift[n] = f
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


def _match_stage(fs: FeatureSet, pairs: list[tuple[str, str]], store: MatchStore,
                 conf: ReconstructConfig) -> dict[tuple[str, str], np.ndarray]:
    """Matches int64 (K, 2) of every pair with any (in ``pairs`` order); the pairs not yet
    in ``store`` are matched and added to it as they come."""

    def match_pair(pair: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
        a, b = pair
        if conf.matcher != "hdm":
            m = match_mutual_ratio(fs.sift[a], fs.sift[b], conf.sift_ratio)
            return m, np.ones(len(m), np.float32)  # mutual NN + ratio: no score
        found = [hdm_match(fs.feats[(a, None)], fs.feats[(b, None)], conf.hdm)]
        # the pair again in its own frame; its keypoints are other rows of the same images
        extra = fs.pair_frames.get(pair, []) + [
            (kb, ka) for ka, kb in fs.pair_frames.get((b, a), [])]
        for ka, kb in extra:
            m, sc = hdm_match(fs.feats[ka], fs.feats[kb], conf.hdm)
            found.append((m + np.array([fs.offsets[ka], fs.offsets[kb]], m.dtype), sc))
        if len(found) == 1:
            return found[0]
        return np.concatenate([m for m, _ in found]), np.concatenate([x for _, x in found])

    todo = [p for p in pairs if p not in store]
    parallel_map(match_pair, todo, conf.num_workers, "matching",
                 on_result=lambda pair, r: store.add(pair, *r))
    store.finish(pairs)
    logger.info("matching: %d pairs matched, %d read back; %s written (%.2f s)", len(todo),
                len(pairs) - len(todo), store.path, store.write_s)
    return {p: store.found[p][0] for p in pairs if len(store.found[p][0])}


def verify_stage(database: Path, pairs_txt: Path, cameras: dict[str, Any],
                  keypoints: dict[str, np.ndarray], matches: dict[tuple[str, str], np.ndarray],
                  shared: bool, conf: ReconstructConfig) -> tuple[int, dict[tuple[str, str], int]]:
    """Write the database and verify its pairs; (verified pairs, inliers per pair)."""
    names = list(cameras)
    write_database(database, [(n, cameras[n]) for n in names], keypoints, matches, shared)
    if conf.verification == "ours":
        tvgs = estimate_two_view_geometries(cameras, keypoints, matches, conf.verify, True,
                                            conf.num_workers)
        write_two_view_geometries(database, tvgs)
        return len(tvgs), {pair: len(g.inlier_matches) for pair, g in tvgs.items()}
    import pycolmap

    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.max_error = conf.verify.max_error_px
    opts.min_num_inliers = conf.verify.min_num_inliers
    num_verified = verify_matches(database, pairs_txt, opts)
    return num_verified, {pair: len(g.inlier_matches)
                          for pair, g in read_database(database).two_view_geometries.items()}


def map_stage(database: Path, images_dir: Path, out_dir: Path, names: list[str],
              masks: dict[str, np.ndarray], masks_dir: Path | None, num_kps: dict[str, int],
              verified: dict[tuple[str, str], int], extra: dict[str, Any],
              timings: dict[str, float], t_start: float, conf: ReconstructConfig,
              method: str | None = None) -> Report:
    """Mapping (with the silhouette model check when there are masks), optional pose
    refinement, export and ``report.json`` from a verified ``database``; ``verified`` =
    inliers per pair; ``method`` names the run in the report (None: from ``conf``).
    Raises ReconstructionError when no model was produced."""
    best_inliers: dict[str, int] = {}
    for (a, b), k in verified.items():
        for n in (a, b):
            best_inliers[n] = max(best_inliers.get(n, 0), k)
    t = time.perf_counter()
    recs = []
    mapping = _mapping_options(conf)
    logger.info("mapping (%s) from %s", conf.mapper, database)
    try:
        if conf.silhouette_check and masks_dir is not None:
            recs, extra["silhouette_check"] = map_with_silhouette_check(
                database, images_dir, out_dir, masks, conf.mapper, mapping
            )
        else:
            recs = run_mapping_models(database, images_dir, out_dir, conf.mapper, mapping)
    except RuntimeError as exc:
        logger.error("%s", exc)
        extra["error"] = str(exc)
    timings["mapping"] = time.perf_counter() - t

    if recs and conf.pose_refine.method == "sift" and conf.matcher == "hdm":
        t = time.perf_counter()
        recs[0], extra["pose_refine"] = refine_with_sift(
            recs[0], database, images_dir, masks, conf.pose_refine, mapping, conf.num_workers)
        write_models(recs, out_dir)
        timings["pose_refine"] = time.perf_counter() - t

    if recs:
        t = time.perf_counter()
        info = export_points(
            recs[0],
            out_dir,
            conf.remove_outliers,
            conf.outlier_nb_neighbors,
            conf.outlier_std_ratio,
        )
        extra["num_exported_points"] = info["num_points"]
        timings["export"] = time.perf_counter() - t
    extra["dropped_views"] = dropped_views(names, recs, num_kps, best_inliers,
                                           mapping.abs_pose_min_num_inliers,
                                           conf.verify.min_num_inliers)
    for n, why in extra["dropped_views"].items():
        logger.warning("view %s not registered: %s", n, why)
    timings["total"] = time.perf_counter() - t_start
    report = write_run_report(out_dir, recs, len(names), timings,
                              masks if masks_dir is not None else None,
                              method or f"{conf.matcher}_{conf.verification}_{conf.mapper}",
                              extra)
    logger.info(
        "reconstruct: %d/%d images registered, %d points, object fraction %s, %.1f s (%s)",
        report.num_registered,
        report.num_images,
        report.num_points3d,
        report.object_fraction,
        timings["total"],
        ", ".join(f"{k} {v:.1f}" for k, v in timings.items()),
    )
    if not recs:
        raise ReconstructionError(
            no_model_message(report, out_dir, conf.verify.min_num_inliers), report)
    return report


def reconstruct(
    images_dir: str | Path,
    masks_dir: str | Path | None,
    out_dir: str | Path,
    conf: ReconstructConfig | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> Report:
    """Object-only SfM of the images in ``images_dir`` restricted to their masks.

    Args:
        images_dir: folder of images (listed recursively).
        masks_dir: masks (``<image name>.png`` or ``<stem>.png``, nonzero = object);
            None = whole images; "auto" = made first by :func:`sadnet_sfm.segment.
            segment_images` into ``out_dir/masks``.
        out_dir: output folder; a non-empty one is refused unless ``overwrite`` or
            ``resume``.
        conf: options (defaults when None).
        overwrite: start afresh in a non-empty ``out_dir`` (only this tool's products
            are removed).
        resume: continue the run in ``out_dir`` (:mod:`sadnet_sfm.sfm.resume`): features
            and verified database with the same stage hash are reused, matching keeps the
            pairs already written, mapping starts again from the verified database; an
            output made with other options or inputs raises StageMismatchError.

    Returns:
        the :class:`Report` (also written to ``out_dir/report.json``).

    Raises:
        ReconstructionError: no model was produced; the message says why (pair counts,
            the mapper's error), raised after ``report.json`` and ``database.db`` are written
            (``exc.report`` is the report).
    """
    conf = conf if conf is not None else ReconstructConfig()
    t_start = time.perf_counter()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    auto_masks = masks_dir is not None and str(masks_dir) == "auto"
    masks_dir = Path(masks_dir) if masks_dir is not None and not auto_masks else None
    if masks_dir is not None and not masks_dir.is_dir():
        raise FileNotFoundError(f"mask directory {masks_dir} does not exist")
    names = list_images(images_dir)
    prepare_resume(out_dir, overwrite, resume)
    if auto_masks:
        from sadnet_sfm.segment import segment_images

        masks_dir = out_dir / "masks"
        if not (resume and (masks_dir / "segment_report.json").is_file()):
            segment_images(images_dir, masks_dir, overwrite=overwrite or resume)
    values = stage_values(to_dict(conf), input_fingerprint(images_dir, names, masks_dir))
    finished = finished_run(out_dir, values) if resume else None
    if finished is not None:
        return finished
    write_config(conf, out_dir / "config.json")
    logger.info("reconstruct %d images from %s: %s", len(names), images_dir, to_dict(conf))
    timings: dict[str, float] = {}
    resumed: dict[str, Any] = {}

    t = time.perf_counter()
    masks, sizes = _load_masks(images_dir, masks_dir, names)
    cameras = {
        n: camera_for_image(images_dir / n, sizes[n][0], sizes[n][1], conf.intrinsics)
        for n in names
    }
    shared = conf.shared_camera
    if shared is None:
        shared = len(set(sizes.values())) == 1
    timings["load"] = time.perf_counter() - t

    # features (working resolution, canonical frame) -> keypoints in original pixels
    t = time.perf_counter()
    features_h5 = out_dir / "features.h5"
    fs = load_features(features_h5, names, values["features"]) if resume else None
    resumed["features"] = fs is not None
    if fs is None:
        fs = _image_features(images_dir, names, masks, conf, timings)
        t_h5 = time.perf_counter()
        save_features(features_h5, fs, names, sizes, values["features"])
        logger.info("features: %s written (%.2f s)", features_h5, time.perf_counter() - t_h5)
    keypoints, local_descs = fs.keypoints, fs.local_descs
    timings["features"] = time.perf_counter() - t
    num_kps = {n: len(k) for n, k in keypoints.items()}
    logger.info("features: mean %.0f keypoints per image", np.mean(list(num_kps.values())))

    t = time.perf_counter()
    pairs = select_pairs(names, lambda: vlad_descriptors(local_descs), conf.max_exhaustive,
                         conf.num_neighbors, mode=conf.pairs)
    local_descs.clear()
    num_candidate_pairs = len(pairs)
    if conf.screen and conf.matcher == "hdm" and pairs:
        base = {n: fs.feats[(n, None)] for n in names}
        pairs, _ = screen_pairs(pairs, base, keypoints, cameras, conf.hdm, conf.screening,
                                conf.verify, conf.num_workers)
        timings["screen"] = time.perf_counter() - t
    # pairs whose similarity asked for an extra frame overlap: match them even if the
    # retrieval or the screening left them out
    selected = set(pairs)
    pairs += [p for p in fs.pair_frames if p not in selected and p[::-1] not in selected]
    pairs_txt = write_pairs_txt(pairs, out_dir / "pairs.txt")
    store = MatchStore(out_dir / "matches.h5", values["matches"], num_kps, pairs, resume)
    resumed["matched_pairs"] = len(store.found)
    matches = _match_stage(fs, pairs, store, conf)
    timings["matching"] = time.perf_counter() - t
    fs.feats.clear()
    fs.sift.clear()

    t = time.perf_counter()
    database, verified_db = out_dir / "database.db", out_dir / "database_verified.db"
    record = read_stage(out_dir, "database", values["database"]) if resume else None
    resumed["database"] = record is not None and verified_db.is_file()
    if resumed["database"]:
        copy_database(verified_db, database)
        num_verified = int(record["num_verified"])
        verified = {(a, b): int(k) for a, b, k in record["verified"]}
        logger.info("verification: %s read back (same stage hash)", verified_db)
    else:
        for suffix in ("", "-wal", "-shm", "-journal"):  # a killed run's
            database.with_name(database.name + suffix).unlink(missing_ok=True)
        num_verified, verified = verify_stage(database, pairs_txt, cameras, keypoints,
                                               matches, shared, conf)
        copy_database(database, verified_db)
        write_stage(out_dir, "database", values["database"], num_verified=int(num_verified),
                    verified=[[a, b, k] for (a, b), k in verified.items()])
    timings["verification"] = time.perf_counter() - t
    extra: dict[str, Any] = {
        "matcher": conf.matcher,
        "images_dir": str(images_dir.resolve()),  # read by `export` / `mesh` / `viz`
        "masks_dir": str(masks_dir.resolve()) if masks_dir is not None else None,
        "masks_source": "auto" if auto_masks else ("given" if masks_dir else "none"),
        "verification": conf.verification,
        "num_pairs": len(pairs),
        "num_candidate_pairs": num_candidate_pairs,
        "num_matched_pairs": len(matches),
        "num_verified_pairs": int(num_verified),
        "mean_num_keypoints": float(np.mean(list(num_kps.values()))),
        "mean_num_matches": float(np.mean([len(m) for m in matches.values()]))
        if matches
        else 0.0,
        "shared_camera": bool(shared),
    }
    if fs.canonical is not None:
        extra["canonical"] = fs.canonical
    if resume:
        extra["resumed"] = resumed
    try:
        report = map_stage(database, images_dir, out_dir, names, masks, masks_dir, num_kps,
                           verified, extra, timings, t_start, conf)
    except ReconstructionError:
        write_stage(out_dir, "mapping", None)
        raise
    write_stage(out_dir, "mapping", values["mapping"])
    return report
