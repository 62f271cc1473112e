"""Options of :func:`sadnet_sfm.segment.segment_images` and the methods it knows."""

from __future__ import annotations

from dataclasses import dataclass, field

from sadnet_sfm.segment.cameras import CameraConfig
from sadnet_sfm.segment.multiview import HullConfig
from sadnet_sfm.segment.refine import RefineConfig

METHODS = ("auto", "salient", "carve", "examples", "sam")
#: everything :func:`segment_images` writes besides the masks
PRODUCTS = ("overlays.jpg", "segment_report.json")


@dataclass(frozen=True)
class SegmentConfig:
    """Options of :func:`segment_images`.

    Attributes:
        method: one of :data:`METHODS`.
        work_size: long side (px) at which masks are refined (the masks are written at
            the images' own size).
        hull_size: long side (px) of the masks that carve the hull.
        salient_threshold: saliency above which a pixel is object, as a share of the
            image's peak saliency (rembg's min-max normalisation).
        min_saliency: an image whose peak saliency (the network's sigmoid) stays below
            this has no salient object: its first guess is empty.
        replace_below: a view's first guess is replaced by the re-projected hull when it
            covers less than this share of the hull's silhouette, or when more than
            ``outside_above`` of it lies outside the (slightly grown) silhouette.
        rounds: hull + refinement rounds.
        tolerance_candidates: round 1 carves one hull per candidate tolerance (the share
            of the views whose masks may leave a voxel out) and keeps the one whose
            silhouettes agree best with the first guesses (median IoU over the views):
            a small tolerance when most guesses are right, a larger one when many miss a
            part of the object (the free-space carving of :mod:`.multiview` removes the
            background a larger tolerance lets in).
        shared_hull_grid: the candidates' hulls are carved on one fine grid (covering
            every candidate's coarse hull; the votes counted once,
            :func:`sadnet_sfm.segment.multiview.visual_hulls`) instead of one grid each.
        hull_tolerance: the tolerance of rounds 2, 3, ... (the last entry repeats).
        min_registered: the multi-view loop needs at least this share of the views
            registered by the quick reconstruction (else: per-image fallback).
        min_conditioning: the optical axes must pin the fixation point down (smallest
            eigenvalue of mean(I - d d^T)); all-parallel axes (a static camera, a
            turntable reconstructed on its background) give 0.
        min_coverage: a mask covering less of its image than this is reported empty.
        min_hull_support: a view keeps its own refined first guess (and leaves the
            hull: its camera is suspect) when GrabCut keeps less than this share of the
            re-projected hull
            (:func:`sadnet_sfm.segment.refine.hull_support`).
        support_side: that check runs GrabCut on the silhouette's crop scaled to at most
            this long side (px; it only needs the share kept, not a sharp outline).
        sam_weights, classes, device: ``method="sam"``.
        examples_dir: ``method="examples"``: masks the user drew for some of the images.
        keep_guess_above: a view keeps its salient first guess as its mask when the
            multi-view result agrees with it at least this much (IoU); 1 = never (the
            default: the refined mask is the sharper one on the synthetic scene, the guess
            on lego).
        cache_dir: keep the salient maps and the quick cameras here and reuse them on
            the same images and options (:mod:`.cache`); None = no cache.
        colour_model: the colours the refinement separates object and background by:
            "shared" (one pair of models learned over all registered views, from where
            the first guess and the hull agree and a ring around them,
            :func:`sadnet_sfm.segment.refine.colour_models`), "view" (GrabCut's own models
            per view), "suspect" (per view, shared for the views whose camera is suspect).
        recrop_margin: ``auto``, round 1: a view whose first guess disagrees with the hull
            is guessed again by the salient net on the crop around the hull's silhouette
            (its box grown by this share of its size per side), and the hull is carved
            again at the chosen tolerance with those guesses; 0 = off.
        replaced_sure: for a view whose first guess the hull replaces, where the
            object is sure before the band's erosion: "guess" (the hull's silhouette
            where the guess agrees with it) or "hull" (all of the silhouette).
    """

    method: str = "auto"
    work_size: int = 800
    hull_size: int = 320
    salient_threshold: float = 0.5
    min_saliency: float = 0.3
    replace_below: float = 0.5
    outside_above: float = 0.25
    rounds: int = 1
    tolerance_candidates: tuple[float, ...] = (0.2, 0.3, 0.4)
    hull_tolerance: tuple[float, ...] = (0.1,)
    shared_hull_grid: bool = True
    min_registered: float = 0.5
    min_conditioning: float = 0.02
    min_coverage: float = 0.002
    min_hull_support: float = 0.65
    support_side: int = 240
    cameras: CameraConfig = field(default_factory=CameraConfig)
    hull: HullConfig = field(default_factory=lambda: HullConfig(resolution=96,
                                                                coarse_resolution=32))
    refine: RefineConfig = field(default_factory=RefineConfig)
    sam_weights: str | None = None
    classes: tuple[str, ...] | None = None
    device: str = "cpu"
    examples_dir: str | None = None
    num_threads: int = 0
    keep_guess_above: float = 1.0
    cache_dir: str | None = None
    colour_model: str = "shared"
    replaced_sure: str = "guess"
    recrop_margin: float = 0.25

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.rounds < 1 or len(self.hull_tolerance) < 1 or \
                len(self.tolerance_candidates) < 1:
            raise ValueError(f"rounds must be >= 1, hull_tolerance and tolerance_candidates "
                             f"non-empty: {self}")
        if not all(0.0 <= t < 1.0 for t in self.tolerance_candidates + self.hull_tolerance):
            raise ValueError(f"tolerances must be in [0, 1): {self}")
        if self.colour_model not in ("view", "suspect", "shared"):
            raise ValueError(f"colour_model must be 'view', 'suspect' or 'shared', got "
                             f"{self.colour_model!r}")
        if self.replaced_sure not in ("guess", "hull"):
            raise ValueError(f"replaced_sure must be 'guess' or 'hull', got "
                             f"{self.replaced_sure!r}")
        if self.recrop_margin < 0:
            raise ValueError(f"recrop_margin must be >= 0, got {self.recrop_margin}")
        if self.work_size < 32 or self.hull_size < 32 or self.support_side < 32:
            raise ValueError(f"work_size, hull_size and support_side must be >= 32, got "
                             f"{self}")
        if self.method == "sam" and not self.sam_weights:
            raise ValueError("--method sam needs --sam-weights W (train W with "
                             "`python pipelines/train_sam.py --data DIR --out W`)")
        if self.method == "examples" and not self.examples_dir:
            raise ValueError("--method examples needs --examples DIR (masks you drew for "
                             "some of the images, named DIR/<image name>.png)")

