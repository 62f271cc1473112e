"""Automatic object masks for multi-view captures (``sadnet-sfm segment``).

:func:`segment_images` writes ``OUT/<image name>.png`` (255 = object, COLMAP's naming),
``OUT/overlays.jpg`` (contact sheet) and ``OUT/segment_report.json``. Methods:

- ``salient``: the U²-Net-p first guess of each image alone (:mod:`.salient`), refined
  against the image (:mod:`.refine`);
- ``auto`` (default): rough cameras from a quick whole-image reconstruction
  (:mod:`.cameras`), the fixation point and a voxel hull of the first guesses with a vote
  (:mod:`.multiview`), re-projected into every view and refined with colour models
  learned over all views (:mod:`.refine`); a view whose first guess disagrees with the
  hull gets the re-projected hull as its prior, a view whose camera disagrees with the
  hull keeps its own guess, cut by the same colour models. Without
  onnxruntime it runs as ``carve``; without usable cameras it falls back to ``salient``
  and the report says so;
- ``carve``: the same loop seeded from the fixation point and the sparse points alone;
- ``sam`` / ``examples``: the SA-DNet semantic-aware network (:mod:`.learned`).

Modules: :mod:`.config` (options), :mod:`.stage` (:func:`segment_images`, the wiring),
:mod:`.guesses` (first guesses, quick cameras), :mod:`.loop` (the multi-view loop),
:mod:`.multiview` (fixation point, voxel hull), :mod:`.refine` (GrabCut, colour models),
:mod:`.files` (inputs and outputs), :mod:`.cache`, :mod:`.overlays`, :mod:`.salient`,
:mod:`.cameras`, :mod:`.learned`.
"""

from __future__ import annotations

from sadnet_sfm.segment.cameras import CameraConfig
from sadnet_sfm.segment.config import METHODS, PRODUCTS, SegmentConfig
from sadnet_sfm.segment.files import check_examples
from sadnet_sfm.segment.loop import ViewResult
from sadnet_sfm.segment.multiview import HullConfig
from sadnet_sfm.segment.refine import RefineConfig
from sadnet_sfm.segment.stage import segment_images

__all__ = [
    "METHODS",
    "PRODUCTS",
    "CameraConfig",
    "HullConfig",
    "RefineConfig",
    "SegmentConfig",
    "ViewResult",
    "check_examples",
    "segment_images",
]
