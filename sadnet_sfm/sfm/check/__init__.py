"""Silhouette model check of a sparse model (epipolar tangency against the masks), by layer.

- :mod:`.geometry`: epipolar tangency of two silhouettes, pure geometry;
- :mod:`.scoring`: consistency of a model's cameras (:func:`check_model`) and the support of
  their verified pairs (:func:`pair_support`);
- :mod:`.placement`: placing cameras by absolute pose or a sub-model by a 3D similarity,
  accepted by the silhouettes, and inserting them;
- :mod:`.repair`: the loop that maps, checks and repairs (:func:`map_with_silhouette_check`);
- :mod:`.config`: :class:`ModelCheckConfig`.
"""

from sadnet_sfm.sfm.check.config import ModelCheckConfig
from sadnet_sfm.sfm.check.geometry import (
    Outline,
    SilhouetteConfig,
    TangencyResult,
    filter_two_view_geometries,
    mask_outline,
    normalised_outline,
    tangency_errors,
)
from sadnet_sfm.sfm.check.placement import (
    ClusterPlacement,
    Resection,
    insert_poses,
    place_cluster,
    resect_image,
    without_images,
)
from sadnet_sfm.sfm.check.repair import map_with_silhouette_check, warm_start_model
from sadnet_sfm.sfm.check.scoring import (
    ModelCheck,
    check_model,
    consistent_group,
    model_consistency,
    pair_support,
    pose_agreement,
    supporting_pairs,
    weakly_supported,
)

__all__ = [
    "ClusterPlacement",
    "ModelCheck",
    "ModelCheckConfig",
    "Outline",
    "Resection",
    "SilhouetteConfig",
    "TangencyResult",
    "check_model",
    "consistent_group",
    "filter_two_view_geometries",
    "insert_poses",
    "map_with_silhouette_check",
    "mask_outline",
    "model_consistency",
    "normalised_outline",
    "pair_support",
    "place_cluster",
    "pose_agreement",
    "resect_image",
    "supporting_pairs",
    "tangency_errors",
    "warm_start_model",
    "weakly_supported",
    "without_images",
]
