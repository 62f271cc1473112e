"""Options of the model-level silhouette check (:mod:`sadnet_sfm.sfm.check`).

How the defaults were chosen (lego, fox, the synthetic scenes): docs/MODEL_CHECK.md.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ModelCheckConfig:
    """Options of :func:`sadnet_sfm.sfm.check.map_with_silhouette_check`.

    Attributes:
        max_error_px: tangency threshold for a pair of registered cameras (pixels), at
            least ``max_error_rel`` times the images' diagonal (mask outlines are less exact
            on large images).
        max_error_rel: see ``max_error_px``.
        border_px: see :class:`sadnet_sfm.sfm.check.geometry.SilhouetteConfig`.
        border_rel: outline vertices within this share of the image diagonal from the
            border are also cut-off silhouette (a mask is least sure where the object
            leaves the image: an automatic mask ends short of the border there).
        min_agreement: a camera belongs to the consistent group when it is consistent with
            at least this share of the group's other members, else it is *misplaced*.
        max_rounds: re-mapping rounds at most.
        support_px: a verified pair between the group and a misplaced camera *supports*
            the wrong placement when at least ``support_fraction`` of its inliers lie
            within this distance of the model's epipolar lines; such pairs are deleted
            before re-mapping.
        support_fraction: see ``support_px``.
        protect_consistent: never delete a pair whose own F passes the pair-level
            tangency test (with ``pair_max_error_px``): the true pairs of a camera on a
            symmetric view would otherwise go with the ghost pairs of its partners.
        pair_max_error_px: see ``protect_consistent``.
        warm_start_max_fraction: incremental mapper: a round whose misplaced cameras are
            at most this share of the registered ones starts from the model without them
            and only registers the rest (much faster than from scratch, but a symmetric
            view can stay flipped). < 0: never.
        warm_start_restore: also warm-start the round that re-maps with the pairs chosen
            for the images left out.
        resection_max_error_px: registering an image left out of a checked model: RANSAC
            threshold of its absolute pose and the reprojection error under which a 2D-3D
            correspondence fits a pose (pixels).
        resection_min_inliers: a pose hypothesis needs this many inliers (the mapper's
            ``abs_pose_min_num_inliers``).
        resection_max_hypotheses: pose hypotheses tried per image (each from the
            correspondences the earlier ones left).
        pair_min_correspondences: a pair is judged by a pose only with this many 2D-3D
            correspondences.
        pair_agree_fraction: a pair agrees with a pose when at least this share of its
            correspondences fit it, and contradicts it when under ``support_fraction`` fit.
        retries: a round whose model is no better is mapped again this many times (another
            random seed) before its pair edits are undone.
        insert_resected: images placed by resection are inserted at those poses and the
            model re-triangulated; the mapper runs only when that does not help (it would
            register them again through the ghost tracks).
        place_clusters: a round with more misplaced cameras than
            ``warm_start_max_fraction`` first maps the images outside the consistent group
            alone and places each sub-model into the model as a whole, before deleting
            pairs (the mirrored cameras of a symmetric object form such clusters).
        cluster_max_error_rel: RANSAC threshold of the 3D similarity between a sub-model's
            points and the model's, times the median distance of the group's camera
            centres from their centroid.
        cluster_min_inliers: a similarity hypothesis needs this many 3D-3D inliers.
        cluster_max_hypotheses: similarity hypotheses tried per sub-model (each from the
            correspondences the earlier ones left); the silhouettes, not the count, decide.
        cluster_split: a sub-model that no similarity places as a whole is checked itself
            and its consistent group placed alone (it can hold cameras mirrored against
            its own majority).
        place_models: when the mapper returns several models, the cameras of the others
            that the largest lacks are placed into it first, each model as a whole.
        recheck_support: global mapper only: after the rounds, the cameras most of whose
            verified pairs do not fit their pose (fewer than ``min_pair_support`` agree, of
            at least ``support_min_pairs`` judged) are taken out, their deleted pairs
            written back and the incremental mapper registers them into the rest (a
            misplacement the silhouettes cannot see).
        min_pair_support: see ``recheck_support``.
        support_min_pairs: see ``recheck_support``.
    """

    max_error_px: float = 10.0
    max_error_rel: float = 0.01
    border_px: float = 2.0
    border_rel: float = 0.03
    min_agreement: float = 0.5
    max_rounds: int = 5
    support_px: float = 4.0
    support_fraction: float = 0.2
    protect_consistent: bool = False
    pair_max_error_px: float = 8.0
    warm_start_max_fraction: float = 0.1
    warm_start_restore: bool = False
    resection_max_error_px: float = 8.0
    resection_min_inliers: int = 30
    resection_max_hypotheses: int = 3
    pair_min_correspondences: int = 10
    pair_agree_fraction: float = 0.5
    retries: int = 1
    insert_resected: bool = True
    place_clusters: bool = True
    cluster_max_error_rel: float = 0.02
    cluster_min_inliers: int = 15
    cluster_max_hypotheses: int = 10
    cluster_split: bool = True
    place_models: bool = True
    recheck_support: bool = True
    min_pair_support: float = 1.0 / 3.0
    support_min_pairs: int = 3
