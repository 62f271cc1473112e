"""sadnet_sfm: object-only SfM and semantic-region IR/visible registration (SA-DNet).

The public API, imported on first use (so that ``import sadnet_sfm`` stays light)::

    from sadnet_sfm import reconstruct, segment_images, evaluate_output, register
    from sadnet_sfm import run_colmap_sift, export_model, ReconstructConfig
    from sadnet_sfm import ReconstructionError  # raised by reconstruct when no model is made
    from sadnet_sfm import reconstruct_conf, register_conf  # named presets (confs.py)
"""

import importlib
import logging
from typing import Any

__version__ = "0.1.0"

logger = logging.getLogger("sadnet_sfm")
logger.addHandler(logging.NullHandler())

_API = {
    "reconstruct": "sadnet_sfm.sfm.pipeline",
    "ReconstructConfig": "sadnet_sfm.sfm.pipeline",
    "reconstruct_config_from_dict": "sadnet_sfm.sfm.pipeline",
    "ReconstructionError": "sadnet_sfm.sfm.report",
    "run_colmap_sift": "sadnet_sfm.sfm.baseline",
    "evaluate_output": "sadnet_sfm.sfm.evaluate",
    "segment_images": "sadnet_sfm.segment",
    "SegmentConfig": "sadnet_sfm.segment",
    "register": "sadnet_sfm.registration.pipeline",
    "export_model": "sadnet_sfm.handoff.export",
    "reconstruct_conf": "sadnet_sfm.confs",
    "register_conf": "sadnet_sfm.confs",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        import cv2  # noqa: F401  (before pycolmap: their bundled zlib builds clash otherwise)

        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sadnet_sfm' has no attribute {name!r}")
