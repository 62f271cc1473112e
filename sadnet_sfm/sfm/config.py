"""Options of :func:`sadnet_sfm.sfm.pipeline.reconstruct`, one frozen dataclass with the
options of each stage nested in it (:func:`reconstruct_config_from_dict` builds it from a
nested dict, as ``config.json`` holds it)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sadnet_sfm.config import StrEnum, from_dict
from sadnet_sfm.matching.hdm import HDMConfig
from sadnet_sfm.matching.pairs import ScreenConfig
from sadnet_sfm.sfm.database import VerificationConfig
from sadnet_sfm.sfm.guided import GuidedConfig
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pose_refine import PoseRefineConfig
from sadnet_sfm.sroi.canonical import CanonicalConfig


class Matcher(StrEnum):
    """Feature backend (:mod:`sadnet_sfm.sfm.backends`)."""

    HDM = "hdm"
    SIFT = "sift"


class Mapper(StrEnum):
    """COLMAP's incremental mapper or GLOMAP's global one."""

    INCREMENTAL = "incremental"
    GLOBAL = "global"


class Orientation(StrEnum):
    """Canonical and pair frames (auto) or views as they are (upright)."""

    AUTO = "auto"
    UPRIGHT = "upright"


class Verification(StrEnum):
    """Two-view verification: ours (OpenCV MAGSAC++) or pycolmap's."""

    OURS = "ours"
    COLMAP = "colmap"


class PairSelection(StrEnum):
    """Which pairs are matched (:func:`sadnet_sfm.matching.pairs.select_pairs`)."""

    AUTO = "auto"
    EXHAUSTIVE = "exhaustive"
    RETRIEVAL = "retrieval"
    SEQUENTIAL = "sequential"


MATCHERS = tuple(m.value for m in Matcher)
VERIFICATIONS = tuple(m.value for m in Verification)
ORIENTATIONS = tuple(m.value for m in Orientation)


def _mode(enum: type[StrEnum], value: Any, name: str) -> StrEnum:
    """``value`` as a member of ``enum``; anything else raises ValueError naming ``name``."""
    try:
        return enum(value)
    except ValueError:
        raise ValueError(f"{name} must be one of {tuple(m.value for m in enum)}, got "
                         f"{value!r}") from None


# HDM preset for multi-view SfM: HOL (eqs. 9-11) describes the sROI's shape, which changes
# between views, so it is a tie-breaker only (delta 1e-4); a Lowe ratio of 0.9 drops the
# ambiguous grid points; the shortlist search scores 8 S_deep candidates per point (picked
# in bfloat16 where this CPU multiplies it faster). Measurements: BENCHMARKS.md.
SFM_HDM = HDMConfig(delta=1e-4, ratio=0.9, search="shortlist", candidates=8,
                    shortlist_precision="auto")


@dataclass(frozen=True)
class FeaturesConfig:
    """Feature extraction (the features stage).

    Attributes:
        max_image_size: features are computed with max(W, H) <= this (None = full size);
            keypoints are written in original-image pixels.
        stride, descriptor, refine, min_coverage: sROI grid options (HDM matcher).
        keypoint_fraction: share of each image's sROI grid points kept for matching, the
            strongest by |DoG| peak (``refine="dog"``); the sROI itself (HOL, eq. 15 areas)
            stays the whole mask; matching cost grows with the square of the number of
            points (weak points are also less often in a track: BENCHMARKS.md).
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
            window ``matching.hdm.window_px`` assumes "upright".
        canonical: options of that stage.
        sift_max_features: SIFT matcher: keypoints per image.
    """

    max_image_size: int | None = 1024
    stride: int = 8
    descriptor: str = "rootsift"
    refine: str = "dog"
    min_coverage: float = 0.5
    refine_original: bool = False
    keypoint_fraction: float = 1.0
    orientation: Orientation = Orientation.AUTO
    canonical: CanonicalConfig = field(default_factory=CanonicalConfig)
    sift_max_features: int = 4096

    def __post_init__(self) -> None:
        object.__setattr__(self, "orientation",
                           _mode(Orientation, self.orientation, "features.orientation"))
        if not 0.0 < self.keypoint_fraction <= 1.0:
            raise ValueError("features.keypoint_fraction must be in (0, 1], got "
                             f"{self.keypoint_fraction}")
        if self.max_image_size is not None and self.max_image_size < 16:
            raise ValueError("features.max_image_size must be >= 16 or None, got "
                             f"{self.max_image_size}")


@dataclass(frozen=True)
class PairsConfig:
    """Which image pairs are matched (the pairs stage).

    Attributes:
        selection, max_exhaustive, num_neighbors: "auto": exhaustive up to
            ``max_exhaustive`` images, else ``num_neighbors`` retrieval pairs per image;
            "exhaustive", "retrieval", "sequential" (``matching.pairs.select_pairs``).
        expansion_min_inliers, expansion_rounds: when the selected pairs are not every
            pair (retrieval, sequential), the pairs (a, c) whose images are both verified
            with a third by at least ``expansion_min_inliers`` inliers are matched too, up
            to ``expansion_rounds`` rounds (``matching.pairs.transitive_pairs``): the
            overlaps a global descriptor misses. 0 = off.
        screen: HDM matcher: match the selected pairs first on a subsample of every
            image's grid points, verify those coarse matches, and match in full only the
            pairs with enough coarse inliers (``matching.pairs.screen_pairs``; options in
            ``screening``). Ignored by the SIFT matcher. ``pairs.txt`` lists the screened
            pairs; ``timings["screen"]`` is also counted in ``timings["matching"]``. Off by
            default: it drops pairs that verify with few inliers, and at a threshold safe
            for symmetric objects it saves little (BENCHMARKS.md).
    """

    selection: PairSelection = PairSelection.AUTO
    max_exhaustive: int = 60
    num_neighbors: int = 20
    expansion_min_inliers: int = 30
    expansion_rounds: int = 5
    screen: bool = False
    screening: ScreenConfig = field(default_factory=ScreenConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "selection",
                           _mode(PairSelection, self.selection, "pairs.selection"))
        if self.expansion_min_inliers < 0 or self.expansion_rounds < 0:
            raise ValueError("pairs.expansion_min_inliers and pairs.expansion_rounds must be "
                             f">= 0 (0 = off), got {self.expansion_min_inliers}, "
                             f"{self.expansion_rounds}")
        if not isinstance(self.screening, ScreenConfig):
            raise ValueError(
                f"pairs.screening must be a ScreenConfig (a dict only through "
                f"reconstruct_config_from_dict), got {type(self.screening).__name__}"
            )


@dataclass(frozen=True)
class MatchingConfig:
    """Matching of each selected pair (the matches stage).

    Attributes:
        hdm: HOL-Deep matching options (eqs. 13-16) of the HDM matcher.
        sift_ratio: SIFT matcher: Lowe ratio of the mutual nearest neighbours.
    """

    hdm: HDMConfig = field(default_factory=lambda: SFM_HDM)
    sift_ratio: float = 0.8


@dataclass(frozen=True)
class CheckConfig:
    """The model check after mapping (with masks).

    Attributes:
        silhouette: check the largest model against the silhouettes (epipolar tangency of
            every pair of registered cameras,
            :func:`sadnet_sfm.sfm.check.map_with_silhouette_check`) and, while some
            cameras disagree with the consistent group (a symmetric object's mirrored
            placements), delete the verified pairs that support their placement and map
            again.
        guided_fallback: when the largest model holds fewer than
            ``guided_fallback.min_model_fraction`` of the views (sparse captures: few
            keypoints of a view matched in both of its neighbouring pairs), the verified
            pairs are re-matched along their epipolar lines and mapped again; the result is
            kept when it registers more views and the silhouette check accepts every camera
            (:mod:`sadnet_sfm.sfm.guided`; ``report.json`` ``silhouette_check.guided``).
    """

    silhouette: bool = True
    guided_fallback: GuidedConfig = field(default_factory=GuidedConfig)


@dataclass(frozen=True)
class ExportConfig:
    """Filtering of the exported points (``remove_outliers``: open3d's statistical outlier
    removal with ``outlier_nb_neighbors`` / ``outlier_std_ratio``)."""

    remove_outliers: bool = False
    outlier_nb_neighbors: int = 20
    outlier_std_ratio: float = 2.0


@dataclass(frozen=True)
class ReconstructConfig:
    """Options of :func:`reconstruct`: the matcher and mapper, what the images are, and one
    group of options per stage (features -> pairs -> matching -> verify -> mapping ->
    check -> pose_refine -> export).

    Attributes:
        matcher: "hdm" (sROI grid + HOL-Deep matching, the paper's matcher) or "sift"
            (classical: OpenCV SIFT inside the mask, RootSIFT, mutual NN + ratio).
        mapper: "incremental" (COLMAP) or "global" (GLOMAP).
        features, pairs, matching: options of those stages.
        verification: "ours" (OpenCV MAGSAC++, E with a focal prior else F) or "colmap".
        verify: options of our verification; ``verify.max_error_px`` and
            ``verify.min_num_inliers`` are also used for COLMAP's.
        shared_camera: None = one shared camera when all images have the same size.
        intrinsics: optional known intrinsics for every image (see ``camera_for_image``).
        refine_intrinsics: refine focal length and distortion in bundle adjustment (as
            ``mapping`` says). None = refine unless ``intrinsics`` gives full parameters:
            given intrinsics are then trusted and kept fixed (more accurate on fox:
            BENCHMARKS.md).
        mapping: mapper options.
        check: the silhouette model check and the sparse-capture fallback (with masks).
        pose_refine: HDM matcher: after mapping, SIFT keypoints inside the masks matched
            along the model's epipolar geometry are added to the tracks, which are
            re-triangulated and adjusted with the grid's (:mod:`sadnet_sfm.sfm.pose_refine`;
            ``method="sift"``; off by default). ``timings["pose_refine"]`` is its cost.
        export: filtering of the exported points.
        num_workers: image pairs matched at once, each with one torch thread (None = one
            per CPU core): small per-pair tensors scale badly with intra-op threads.
    """

    matcher: Matcher = Matcher.HDM
    mapper: Mapper = Mapper.INCREMENTAL
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    pairs: PairsConfig = field(default_factory=PairsConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    verification: Verification = Verification.OURS
    verify: VerificationConfig = field(default_factory=VerificationConfig)
    shared_camera: bool | None = None
    intrinsics: dict[str, Any] | None = None
    refine_intrinsics: bool | None = None
    mapping: MappingConfig = field(default_factory=MappingConfig)
    check: CheckConfig = field(default_factory=CheckConfig)
    pose_refine: PoseRefineConfig = field(default_factory=PoseRefineConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    num_workers: int | None = None

    def __post_init__(self) -> None:
        for name, enum in (("matcher", Matcher), ("mapper", Mapper),
                           ("verification", Verification)):
            object.__setattr__(self, name, _mode(enum, getattr(self, name), name))
        for name, cls in (("features", FeaturesConfig), ("pairs", PairsConfig),
                          ("matching", MatchingConfig), ("check", CheckConfig),
                          ("export", ExportConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"{name} must be a {cls.__name__} (a dict only through "
                                 f"reconstruct_config_from_dict), got "
                                 f"{type(getattr(self, name)).__name__}")


#: flat option names of earlier releases -> (group, option): a config.json or --config file
#: written by them still loads
LEGACY_KEYS: dict[str, tuple[str, str]] = {
    **{k: ("features", k) for k in ("max_image_size", "stride", "descriptor", "refine",
                                    "min_coverage", "refine_original", "keypoint_fraction",
                                    "orientation", "canonical", "sift_max_features")},
    "pairs": ("pairs", "selection"),
    **{k: ("pairs", k) for k in ("max_exhaustive", "num_neighbors", "expansion_min_inliers",
                                 "expansion_rounds", "screen", "screening")},
    "hdm": ("matching", "hdm"), "sift_ratio": ("matching", "sift_ratio"),
    "silhouette_check": ("check", "silhouette"),
    "guided_fallback": ("check", "guided_fallback"),
    **{k: ("export", k) for k in ("remove_outliers", "outlier_nb_neighbors",
                                  "outlier_std_ratio")},
}


def nest_legacy_options(values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with the flat options of :data:`LEGACY_KEYS` moved into their groups
    (``pairs`` only when it is a mode string, not the new group)."""
    out = dict(values)
    for key, (group, name) in LEGACY_KEYS.items():
        if key not in out or (key == "pairs" and isinstance(out[key], dict)):
            continue
        value = out.pop(key)
        sub = dict(out.get(group) or {})
        if name in sub:
            raise ValueError(f"option {key!r} is given twice: flat (earlier releases) and as "
                             f"{group}.{name}; keep {group}.{name}")
        sub[name] = value
        out[group] = sub
    return out


def mapping_options(conf: ReconstructConfig) -> MappingConfig:
    """``conf.mapping`` with the intrinsics refinement that ``conf.refine_intrinsics`` asks."""
    refine = conf.refine_intrinsics
    if refine is None:
        refine = not (conf.intrinsics and "params" in conf.intrinsics)
    if refine:
        return conf.mapping
    return dataclasses.replace(conf.mapping, ba_refine_focal_length=False,
                               ba_refine_principal_point=False, ba_refine_extra_params=False)


def reconstruct_config_from_dict(values: dict[str, Any] | None) -> ReconstructConfig:
    """:class:`ReconstructConfig` from a (nested) dict; unknown keys raise ValueError at any
    depth."""
    return from_dict(ReconstructConfig, nest_legacy_options(values or {}))
