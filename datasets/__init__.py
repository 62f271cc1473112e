"""Loaders for the shared data sets: the multi-view sets (``datasets.multiview``), the
MSRS pairs (``datasets.msrs``, re-exporting :mod:`sadnet_sfm.registration.msrs`), msrs_seg
(``datasets.msrs_seg``) and the IR/visible dev set (``datasets.ir_vis_dev``).

This folder is not installed: tests and ``pipelines/`` import it from the repository root.
The synthetic scenes are :mod:`sadnet_sfm.scenes.synthetic` (``datasets.synthetic`` re-exports
them). Names are loaded lazily so that a light import does not pull in open3d / OpenCV.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "DEFAULT_DATA_ROOT": "multiview",
    "MultiviewSet": "multiview",
    "PreparedSet": "multiview",
    "data_root": "multiview",
    "load_fox": "multiview",
    "load_lego": "multiview",
    "multiview_root": "multiview",
    "prepare_fox": "multiview",
    "prepare_lego": "multiview",
    "SceneConfig": "synthetic",
    "SyntheticScene": "synthetic",
    "render_scene": "synthetic",
    "write_scene": "synthetic",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"datasets.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'datasets' has no attribute {name!r}")
