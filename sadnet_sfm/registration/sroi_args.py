"""The sROI of each image: :func:`resolve_sroi` (a spec, array or file -> bool mask) and the
command line's sROI arguments (:func:`cli_sroi_specs`: ``--roi``, ``--ir-mask`` ...)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sadnet_sfm.registration.config import RegisterConfig, SroiSpec
from sadnet_sfm.registration.working import resize_mask

__all__ = ["resolve_sroi", "cli_sroi_specs", "sroi_specs"]


def resolve_sroi(spec: SroiSpec | np.ndarray | str | Path | None, image: np.ndarray) -> np.ndarray:
    """sROI bool (H, W) of ``image`` from a spec: None -> whole image; bool array -> itself
    (resized nearest when its size differs); ``*.txt`` path -> YOLO person boxes; other
    path -> mask file; :class:`SroiSpec` -> that source."""
    from sadnet_sfm.sroi.sources import get_sroi

    if spec is None:
        return get_sroi("full", image)
    if isinstance(spec, np.ndarray):
        h, w = image.shape[:2]
        return resize_mask(spec.astype(bool), (w, h))
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if path.suffix.lower() == ".txt":
            return get_sroi("boxes", image, path=path)
        return get_sroi("mask", image, path=path)
    return get_sroi(spec.source, image, **spec.options)



def cli_sroi_specs(
    roi: str | None,
    ir_mask: str | Path | None = None,
    vis_mask: str | Path | None = None,
    ir_boxes: str | Path | None = None,
    vis_boxes: str | Path | None = None,
    classes: tuple[int, ...] | None = (0,),
    ir_tighten: str = "none",
    vis_tighten: str = "none",
    sam_weights: str | Path | None = None,
    sam_classes: tuple[str, ...] | None = None,
) -> tuple[SroiSpec, SroiSpec]:
    """The two sROI specs of the command line (``--roi``, ``--ir-mask`` ...).

    ``roi``: ``"masks"`` (both mask files required), ``"boxes"`` (both YOLO files
    required), ``"full"``, ``"hot"`` (infrared: its warmest objects, from its own pixels;
    visible: inferred as below), ``"sam"`` (both from the SAM network ``sam_weights`` run on
    each image alone, ``sam_classes`` = class names, None = all), or None = inferred per
    image: its mask if given, else its boxes, else the whole image (giving both a mask and
    boxes for one image is ambiguous).

    Raises:
        ValueError: a required file is missing, or the choice is ambiguous.
    """
    if roi not in (None, "masks", "boxes", "full", "hot", "sam"):
        raise ValueError(f"roi must be 'masks', 'boxes', 'full', 'hot', 'sam' or None, got "
                         f"{roi!r}")
    if roi == "sam":
        if sam_weights is None:
            raise ValueError("roi='sam' needs the SAM weights (--sam-weights W, trained with "
                             "`python pipelines/train_sam.py --out W`)")
        given = [n for n, v in (("--ir-mask", ir_mask), ("--vis-mask", vis_mask),
                                ("--ir-boxes", ir_boxes), ("--vis-boxes", vis_boxes))
                 if v is not None]
        if given:
            raise ValueError(f"roi='sam' predicts both sROIs; drop {', '.join(given)}")
        from sadnet_sfm.models.sam import load_sam

        load_sam(sam_weights)  # a missing or foreign file fails here, before any work
        spec = SroiSpec("sam", {"weights": str(sam_weights), "classes": sam_classes})
        return spec, spec
    if sam_weights is not None:
        raise ValueError("SAM weights are for roi='sam' (--roi sam)")

    def one(side: str, mask, boxes, tighten) -> SroiSpec:
        box_opts = {"path": boxes, "classes": classes, "tighten": tighten}
        if roi == "full":
            return SroiSpec("full")
        if roi == "masks":
            if mask is None:
                raise ValueError(f"roi='masks' needs the {side} mask (--{side}-mask)")
            return SroiSpec("mask", {"path": mask})
        if roi == "boxes":
            if boxes is None:
                raise ValueError(f"roi='boxes' needs the {side} boxes (--{side}-boxes)")
            return SroiSpec("boxes", box_opts)
        if mask is not None and boxes is not None:
            raise ValueError(f"both a mask and boxes were given for the {side} image; choose "
                             "one with roi='masks' or roi='boxes' (--roi)")
        if mask is not None:
            return SroiSpec("mask", {"path": mask})
        if boxes is not None:
            return SroiSpec("boxes", box_opts)
        return SroiSpec("full")

    if roi == "hot":
        if ir_mask is not None or ir_boxes is not None:
            raise ValueError("roi='hot' builds the infrared sROI from its own pixels; drop "
                             "--ir-mask / --ir-boxes, or use roi='masks' / 'boxes'")
        roi = None
        return SroiSpec("hot"), one("vis", vis_mask, vis_boxes, vis_tighten)
    return (one("ir", ir_mask, ir_boxes, ir_tighten),
            one("vis", vis_mask, vis_boxes, vis_tighten))


def sroi_specs(ir_roi: Any, vis_roi: Any, conf: RegisterConfig, ir_mask: Any, vis_mask: Any,
                ir_boxes: Any, vis_boxes: Any, roi: str | None,
                classes: tuple[int, ...] | None, sam_weights: Any,
                sam_classes: tuple[str, ...] | None) -> tuple[Any, Any]:
    """The two sROI specifications: the Python ones, or those the command line's
    arguments name (:func:`cli_sroi_specs`); both kinds at once raise ValueError."""
    cli_args = (ir_mask, vis_mask, ir_boxes, vis_boxes, roi, sam_weights)
    if any(a is not None for a in cli_args):
        if ir_roi is not None or vis_roi is not None:
            raise ValueError("give the sROIs either as ir_roi/vis_roi or as ir_mask/vis_mask/"
                             "ir_boxes/vis_boxes/roi, not both")
    if ir_roi is None and vis_roi is None:
        return cli_sroi_specs(roi, ir_mask, vis_mask, ir_boxes, vis_boxes, classes,
                              conf.ir_box_tighten, conf.vis_box_tighten, sam_weights,
                              sam_classes)
    return ir_roi, vis_roi

