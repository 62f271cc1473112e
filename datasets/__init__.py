"""Data sets: synthetic object-in-a-room scenes (``datasets.synthetic``), the shared
multi-view sets (``datasets.multiview``) and the MSRS pairs (``datasets.msrs``).

Names are loaded lazily so that ``python -m datasets.synthetic`` runs cleanly and a light
import does not pull in open3d / OpenCV.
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
