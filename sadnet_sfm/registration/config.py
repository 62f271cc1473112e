"""Options of the IR -> visible registration (:func:`sadnet_sfm.registration.pipeline.register`).

:class:`RegisterConfig` (frozen, unknown keys rejected by ``sadnet_sfm.config.from_dict``)
and :class:`SroiSpec` (where an image's sROI comes from).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sadnet_sfm.matching.fine import FineConfig
from sadnet_sfm.matching.guided import DenseConfig, GuidedConfig
from sadnet_sfm.registration.dense import RemeasureConfig
from sadnet_sfm.registration.grow import GrowConfig

__all__ = ["RegisterConfig", "SroiSpec", "TRANSFORMS", "RESIZE_POLICIES"]

TRANSFORMS = ("tps", "homography", "auto")
RESIZE_POLICIES = ("height", "roi", "none")


@dataclass(frozen=True)
class SroiSpec:
    """Where an image's sROI comes from: a source of ``sadnet_sfm.sroi.sources`` by name
    (``"mask"``, ``"boxes"``, ``"full"``, ``"hot"``) and its options (e.g. ``{"path": ...,
    "tighten": "hot"}``)."""

    source: str = "full"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RegisterConfig:
    """Options of :func:`register`.

    Attributes:
        transform: ``"tps"`` (paper), ``"homography"`` (ablation (ii)) or ``"auto"`` (chosen
            per pair, ``registration.select.fit_control_transform``), for sROIs that are not
            the whole image.
        whole_image_transform: the transform when both sROIs cover at least
            ``guided.full_roi_fraction`` of their images (the whole-image configuration, in
            which the guided matcher also drops HOL): default ``"auto"``: the dense controls
            gated by a ``auto_gate_px`` homography, then TPS or homography by blocked
            cross-validation (a TPS on the whole image bends where it has no control
            points and follows clusters of wrong dense matches).
        whole_image_dense_max_dist_px: whole-image configuration: dense samples only
            within this distance (working px) of a grid inlier (``registration.dense``); 0 =
            everywhere.
        auto_gate_px: homography gate of ``"auto"`` (original px; 0 = off).
        auto_reject_k: ``"auto"``, after the gate: controls farther than this many robust
            standard deviations from the TPS of the kept ones are dropped, three rounds
            (``registration.select.reject_by_tps``); 0 = off (the default: no consistent
            gain on the dev set, BENCHMARKS.md).
        whole_image_grow_rounds: whole-image configuration: seed-and-grow rounds of the
            dense stage (``registration.dense.dense_control_points``): each round samples
            within ``whole_image_dense_max_dist_px`` of the previous round's dense matches,
            predicted by their TPS; 0 = samples near the grid inliers only.
        whole_image_refine_radius, whole_image_refine_half_patch: whole-image
            configuration: > 0: each dense match is re-measured after the infrared
            orientation field is warped by the TPS of the dense matches, within +- radius px
            with a window of this half side (0 = ``dense.half_patch``)
            (``registration.dense.refine_controls_warped``); 0 = off (the default: no
            consistent gain on the dev set, notes in BENCHMARKS.md).
        whole_image_remeasure: whole-image configuration: ``half_patch`` > 0: every dense
            control is re-measured after the warp by a TPS with a larger correlation window
            over a small search radius, ambiguous peaks dropped
            (``registration.dense.RemeasureConfig``); default off (BENCHMARKS.md).
        whole_image_grow: whole-image configuration: ``rounds`` > 0: seed and grow with
            an acceptance test: controls grown ring by ring outward from the dense
            controls, each re-measured after the warp by the current controls' TPS and kept
            only when its correlation peak is unambiguous and forward / backward consistent
            (``registration.grow.GrowConfig``); default off (BENCHMARKS.md). Unlike
            ``whole_image_grow_rounds``, which re-runs the dense stage without such a test.
        whole_image_fade_px, whole_image_fade_model: whole-image configuration, > 0: a TPS
            chosen by ``"auto"`` becomes a ``fade_model`` global model (``"homography"`` or
            ``"affine"``) plus the TPS of the residuals faded to zero with the distance to
            the nearest control (Gaussian of this length, original px;
            ``registration.warp.FadedTPS``); 0 = off (the default, BENCHMARKS.md).
        whole_image_fade_select: with ``whole_image_fade_px`` > 0: the faded TPS is a third
            candidate of ``"auto"``'s blocked cross-validation instead of replacing the TPS.
        tps_reg: TPS regularisation lambda (K + lambda I, eq. 24) in normalised units
            (scale-invariant, see ``registration.tps``); 0 interpolates every inlier;
            ``"ubre"`` (default) chooses it per pair by the unbiased risk estimate with the
            known quantisation noise of grid positions, stride / sqrt(12) working px per
            axis (``registration.tps``; chosen over GCV and fixed values on synthetic warps
            of TNO / LLVIP pairs, not on msrs_flow); ``"gcv"``: generalised cross-validation.
        tps_step: TPS dense evaluation step (px), bilinear in between.
        tps_max_points: at most this many inliers are TPS control points (a fixed-seed
            random subset; the TPS solve is O(N^3) and its evaluation O(N) per pixel).
        tps_fallback: when the TPS cannot be fitted (too few / collinear inliers) use a
            homography instead of failing.
        ransac_model: outlier gate model (``registration.ransac.MODELS``).
        ransac_threshold: gate threshold in working-resolution px (loose: the object's
            non-rigid residual must pass).
        homography_threshold: MAGSAC threshold (original px) of the homography transform.
        working_height: working image height in px (``resize`` policy).
        resize: ``"height"``, ``"roi"`` or ``"none"`` (module docstring).
        descriptor: dense descriptor name (``sadnet_sfm.features.get_descriptor``).
        patch_size: descriptor window side (working px) for descriptors that take one
            (``dense_sift_folded``); None = the descriptor's default.
        descriptor_weights: checkpoint for a learned descriptor (``"learned_xmodal"``,
            ``pipelines/train_xdesc.py``).
        stride: sROI grid stride (the paper's 1/8).
        grid_refine: keypoint placement in a cell (``"center"`` or ``"dog"``); ``"center"``
            is modality-agnostic.
        guided: the two-stage HDM matcher (``matching.guided.GuidedConfig``: stage-1 HDM
            options of eqs. 13-16, consistency check, guided stage; ``enabled=False`` =
            the paper's one-shot HDM).
        fine: the sub-cell fine level of the inlier matches (``matching.fine.FineConfig``;
            ``radius=0`` = off, control points stay on the 8 px grid).
        dense: the dense coarse-to-fine stage (``matching.guided.DenseConfig``,
            ``registration.dense``): visible points every ``stride`` px re-matched by
            orientation correlation around the prediction of a TPS fitted on the (fine)
            grid inliers; the kept dense matches are the TPS control points. ``stride=0`` =
            off (the grid inliers are the control points).
        clahe: equalise both working images (CLAHE, 8 x 8 tiles, clip 2) before
            description (default on: it lifts dark night-time visible images; on
            msrs_flow it turned 3 catastrophic night pairs (EPE 75-177 px) into 11-34 px).
        fusion: fusion method (``sadnet_sfm.fusion.list_fusers()``: ``"laplacian"``, the
            weight-free default, ``"average"``, or ``"ifm"``, the paper's learned module,
            which needs ``fusion_weights``).
        fusion_weights: checkpoint of ``pipelines/train_ifm.py`` for ``fusion="ifm"``.
        metrics_region: ``"bbox"`` or ``"pixels"`` (``fusion.metrics``).
        min_inliers: fewer inlier matches -> ValueError (registration failed). A RANSAC
            homography finds 4-7 "inliers" among a handful of random matches: msrs_flow's
            00016N (8 matches, none correct, 7 inliers) was warped 90 px off (no
            registration: 14 px) when 4 were enough; every pair that registers there has
            30-369.
        ir_box_tighten, vis_box_tighten: how YOLO boxes given to :func:`register` become
            sROIs (``sroi.sources``: ``"none"``, ``"hot"`` / ``"cold"`` for infrared,
            ``"grabcut"`` for visible).
        rescale_tol: rescale pass: when the RANSAC inliers say the object is larger or
            smaller in the infrared working image than in the visible one by more than this
            fraction (:func:`inlier_scale_ratio`; the two cameras have different fields of
            view, so ``resize="height"`` leaves a scale difference), the image showing the
            object smaller is enlarged by the ratio (at most 2x) and matched again; the second
            pass is kept when it has >= max(``min_inliers``, half the first pass's) inliers
            and a ratio closer to 1. The grid descriptor and the dense orientation
            correlation are not scale invariant: on the unregistered pair 006393 (car boxes,
            ratio 1.2) the dense control points went from 131 to 535. 0 = off.
        rescale_min_inliers: the first pass needs this many inliers to trust its ratio.
    """

    transform: str = "tps"
    whole_image_transform: str = "auto"
    whole_image_dense_max_dist_px: float = 40.0
    auto_gate_px: float = 5.0
    auto_reject_k: float = 0.0
    whole_image_grow_rounds: int = 0
    whole_image_refine_radius: int = 0
    whole_image_refine_half_patch: int = 0
    whole_image_remeasure: RemeasureConfig = RemeasureConfig()
    whole_image_grow: GrowConfig = GrowConfig()
    whole_image_fade_px: float = 0.0
    whole_image_fade_model: str = "homography"
    whole_image_fade_select: bool = False
    tps_reg: float | str = "ubre"
    tps_step: int = 4
    tps_max_points: int = 1000
    tps_fallback: bool = True
    ransac_model: str = "homography"
    ransac_threshold: float = 10.0
    homography_threshold: float = 3.0
    working_height: int = 480
    resize: str = "height"
    descriptor: str = "folded_orient_ms"
    patch_size: float | None = None
    descriptor_weights: str | None = None
    stride: int = 8
    grid_refine: str = "center"
    guided: GuidedConfig = GuidedConfig()
    fine: FineConfig = FineConfig()
    dense: DenseConfig = DenseConfig()
    clahe: bool = True
    fusion: str = "laplacian"
    fusion_weights: str | None = None
    metrics_region: str = "bbox"
    min_inliers: int = 10
    ir_box_tighten: str = "none"
    vis_box_tighten: str = "none"
    rescale_tol: float = 0.1
    rescale_min_inliers: int = 20

    def __post_init__(self) -> None:
        for name in ("transform", "whole_image_transform"):
            if getattr(self, name) not in TRANSFORMS:
                raise ValueError(f"{name} must be one of {TRANSFORMS}, got "
                                 f"{getattr(self, name)!r}")
        if min(self.whole_image_dense_max_dist_px, self.auto_gate_px, self.auto_reject_k) < 0:
            raise ValueError(f"whole_image_dense_max_dist_px, auto_gate_px and auto_reject_k "
                             f"must be >= 0, got {self.whole_image_dense_max_dist_px}, "
                             f"{self.auto_gate_px}, {self.auto_reject_k}")
        if min(self.whole_image_grow_rounds, self.whole_image_refine_radius,
               self.whole_image_refine_half_patch) < 0:
            raise ValueError(f"whole_image_grow_rounds, whole_image_refine_radius and "
                             f"whole_image_refine_half_patch must be >= 0 (0 = off / "
                             f"dense.half_patch), got {self.whole_image_grow_rounds}, "
                             f"{self.whole_image_refine_radius}, "
                             f"{self.whole_image_refine_half_patch}")
        if not self.whole_image_fade_px >= 0:
            raise ValueError(f"whole_image_fade_px must be >= 0 (0 = off), got "
                             f"{self.whole_image_fade_px}")
        from sadnet_sfm.registration.warp import FADE_MODELS

        if self.whole_image_fade_model not in FADE_MODELS:
            raise ValueError(f"whole_image_fade_model must be one of {FADE_MODELS}, got "
                             f"{self.whole_image_fade_model!r}")
        if self.resize not in RESIZE_POLICIES:
            raise ValueError(f"resize must be one of {RESIZE_POLICIES}, got {self.resize!r}")
        if self.working_height < 16:
            raise ValueError(f"working_height must be >= 16 px, got {self.working_height}")
        if isinstance(self.tps_reg, str):
            if self.tps_reg not in ("gcv", "ubre"):
                raise ValueError(f"tps_reg must be a number >= 0, 'gcv' or 'ubre', got "
                                 f"{self.tps_reg!r}")
        elif not self.tps_reg >= 0:
            raise ValueError(f"tps_reg must be >= 0, 'gcv' or 'ubre', got {self.tps_reg}")
        if not self.rescale_tol >= 0:
            raise ValueError(f"rescale_tol must be >= 0 (0 = off), got {self.rescale_tol}")
        if self.rescale_min_inliers < 3:
            raise ValueError(f"rescale_min_inliers must be >= 3, got {self.rescale_min_inliers}")
        if self.tps_max_points < 3:
            raise ValueError(f"tps_max_points must be >= 3, got {self.tps_max_points}")
        from sadnet_sfm.sroi.sources import TIGHTEN_MODES

        for name in ("ir_box_tighten", "vis_box_tighten"):
            if getattr(self, name) not in TIGHTEN_MODES:
                raise ValueError(f"{name} must be one of {TIGHTEN_MODES}, got "
                                 f"{getattr(self, name)!r}")
        from sadnet_sfm.config import from_dict

        if isinstance(self.guided, dict):  # from JSON / from_dict
            object.__setattr__(self, "guided", from_dict(GuidedConfig, self.guided))
        if isinstance(self.fine, dict):
            object.__setattr__(self, "fine", from_dict(FineConfig, self.fine))
        if isinstance(self.dense, dict):
            object.__setattr__(self, "dense", from_dict(DenseConfig, self.dense))
        if isinstance(self.whole_image_remeasure, dict):
            object.__setattr__(self, "whole_image_remeasure",
                               from_dict(RemeasureConfig, self.whole_image_remeasure))
        if isinstance(self.whole_image_grow, dict):
            object.__setattr__(self, "whole_image_grow",
                               from_dict(GrowConfig, self.whole_image_grow))

