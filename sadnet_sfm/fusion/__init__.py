"""Infrared/visible fusion (classical, weight-free default) and the paper's Table III metrics."""

from sadnet_sfm.fusion import learned as _learned  # noqa: F401  (registers "ifm")
from sadnet_sfm.fusion.classical import Fuser, fuse, get_fuser, list_fusers, register_fuser
from sadnet_sfm.fusion.metrics import epe, fusion_metrics

__all__ = ["Fuser", "fuse", "get_fuser", "list_fusers", "register_fuser", "epe", "fusion_metrics"]
