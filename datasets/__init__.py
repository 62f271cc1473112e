"""Data sets: synthetic object-in-a-room scenes and the shared multi-view sets."""

from datasets.multiview import (
    DEFAULT_DATA_ROOT,
    MultiviewSet,
    PreparedSet,
    data_root,
    load_fox,
    load_lego,
    multiview_root,
    prepare_fox,
    prepare_lego,
)
from datasets.synthetic import SceneConfig, SyntheticScene, render_scene, write_scene

__all__ = [
    "DEFAULT_DATA_ROOT",
    "MultiviewSet",
    "PreparedSet",
    "SceneConfig",
    "SyntheticScene",
    "data_root",
    "load_fox",
    "load_lego",
    "multiview_root",
    "prepare_fox",
    "prepare_lego",
    "render_scene",
    "write_scene",
]
