"""Dense descriptors sampled at sROI grid keypoints (the deep feature of eq. 12)."""

from sadnet_sfm.features import rootsift  # noqa: F401  (registers "rootsift")
from sadnet_sfm.features.base import (
    DenseDescriptor,
    get_descriptor,
    list_descriptors,
    register_descriptor,
)
from sadnet_sfm.features.rootsift import RootSIFT

__all__ = [
    "DenseDescriptor",
    "RootSIFT",
    "get_descriptor",
    "list_descriptors",
    "register_descriptor",
]
