"""The built-in demo: a synthetic scene, object-only SfM vs COLMAP's full-scene SIFT.

Needs no external data: the scene (a textured object inside a textured room, exact masks
and cameras) is rendered by ``sadnet_sfm.scenes.synthetic``. Both reconstructions are evaluated
against the scene's ground truth and set side by side in ``OUT/comparison.md``.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from .io.outputs import prepare_output_dir

logger = logging.getLogger("sadnet_sfm")

ROWS = (
    ("registered images", "num_registered", "{:d}"),
    ("3D points", "num_points3d", "{:d}"),
    ("object fraction", "object_fraction", "{:.3f}"),
    ("surface error / bbox diagonal (median)", "surface_error_rel_median", "{:.4f}"),
    ("rotation error median (deg), rotation-aware alignment",
     ("pose_error", "rotation_deg_median"), "{:.3f}"),
    ("rotation error max (deg), rotation-aware alignment",
     ("pose_error", "rotation_deg_max"), "{:.3f}"),
    ("relative rotation error median (deg), all pairs, no alignment",
     ("pose_error", "relative_rotation_deg_median"), "{:.3f}"),
    ("relative translation direction error median (deg)",
     ("pose_error", "relative_translation_deg_median"), "{:.3f}"),
    ("pose AUC@2deg (pairs, unregistered = failed)", ("pose_error", "pose_auc_2deg"), "{:.3f}"),
    ("rotation error median (deg), centre-only alignment",
     ("pose_error", "rotation_deg_median_center_aligned"), "{:.3f}"),
    ("centre error / scene radius (median)", ("pose_error", "center_rel_median"), "{:.4f}"),
    ("mean reprojection error (px)", "mean_reprojection_error_px", "{:.3f}"),
    ("mean track length", "mean_track_length", "{:.2f}"),
    ("models", "num_models", "{:d}"),
    ("wall time (s)", ("timings_s", "total"), "{:.1f}"),
)


def _get(section: dict[str, Any], key: str | tuple[str, ...]) -> Any:
    if isinstance(key, str):
        return section.get(key)
    value: Any = section
    for k in key:
        value = value.get(k) if isinstance(value, dict) else None
    return value


def comparison_table(sections: dict[str, dict[str, Any]]) -> str:
    """Markdown table with one column per reconstruction."""
    names = list(sections)
    lines = ["| metric | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for label, key, fmt in ROWS:
        cells = []
        for name in names:
            value = _get(sections[name], key)
            if value is None:
                cells.append("–")
            else:
                cells.append(fmt.format(int(value) if "d}" in fmt else float(value)))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _mask_ious(images: Path, auto: Path, exact: Path) -> dict[str, Any]:
    """IoU of the automatic masks against the exact ones (median, min, per image)."""
    import numpy as np

    from .io.images import list_images, mask_path_for, read_mask

    ious = {}
    for n in list_images(images):
        a, b = read_mask(mask_path_for(auto, n)), read_mask(mask_path_for(exact, n))
        ious[n] = float((a & b).sum() / max((a | b).sum(), 1))
    values = list(ious.values())
    return {"iou_median": float(np.median(values)), "iou_min": float(min(values)),
            "iou": ious}


def _run_all(images: Path, exact: Path, reference: Path, out_dir: Path, masks: str,
             pose_refine: str, masked_baseline: bool
             ) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """(the report of each run, evaluated against the exact masks; what masks were used):
    ours (``OUT/object``), COLMAP SIFT full scene (``OUT/baseline``) and masked
    (``OUT/baseline_masked``)."""
    from .sfm.baseline import run_colmap_sift
    from .sfm.evaluate import evaluate_output
    from .sfm.pipeline import ReconstructConfig, reconstruct
    from .sfm.pose_refine import PoseRefineConfig

    sections: dict[str, dict[str, Any]] = {}
    logger.info("object-only SfM (HDM), %s masks", "automatic" if masks == "auto" else "exact")
    reconstruct(images, "auto" if masks == "auto" else exact, out_dir / "object",
                ReconstructConfig(pose_refine=PoseRefineConfig(method=pose_refine)),
                overwrite=True)
    masks_info = {"source": masks}
    if masks == "auto":
        masks_info.update(_mask_ious(images, out_dir / "object" / "masks", exact))
    masks = out_dir / "object" / "masks" if masks == "auto" else exact
    logger.info("COLMAP SIFT, full scene")
    run_colmap_sift(images, out_dir / "baseline", overwrite=True)
    runs = ["object", "baseline"]
    if masked_baseline:
        logger.info("COLMAP SIFT, masked")
        try:
            run_colmap_sift(images, out_dir / "baseline_masked", masks_dir=masks, overwrite=True)
            runs.append("baseline_masked")
        except RuntimeError as exc:  # masked SIFT may produce no model: report it, go on
            logger.warning("masked COLMAP SIFT produced no model: %s", exc)
            sections["baseline_masked"] = {"failed": str(exc)}
    for name in runs:
        evaluate_output(out_dir / name, reference, masks_dir=exact)
        sections[name] = json.loads((out_dir / name / "report.json").read_text())
    return sections, masks_info


def _write_comparison(path: Path, sections: dict[str, dict[str, Any]], conf: Any, seed: int,
                      masked_baseline: bool) -> None:
    """``comparison.md``: the side-by-side table of the runs that produced a model."""
    table = comparison_table({k: v for k, v in sections.items() if "failed" not in v})
    header = (
        "# sadnet-sfm demo: object-only SfM vs COLMAP SIFT\n\n"
        f"Synthetic scene: {conf.num_views} views, {conf.width}x{conf.height}, seed {seed}; "
        "metrics against the rendered ground truth. `object` = sROI grid + HOL-Deep matching "
        "inside the masks; `baseline` = COLMAP's SIFT on the full images"
        + ("; `baseline_masked` = COLMAP's SIFT restricted to the masks" if masked_baseline
           else "") + ". The surface error counts every point, so for the full-scene run it "
        "measures the room, not the object.\n\n")
    path.write_text(header + table)


def run_demo(
    out_dir: Path,
    num_views: int | None = None,
    seed: int = 0,
    overwrite: bool = False,
    masked_baseline: bool = True,
    roll_deg: float = 0.0,
    distance_range: float = 1.0,
    masks: str = "given",
    pose_refine: str = "none",
) -> dict[str, Any]:
    """Render the synthetic scene, run object-only SfM and the COLMAP baselines, compare.

    ``pose_refine``: the object-only run's pose refinement ("none" or "sift").
    ``roll_deg`` / ``distance_range``: camera roll spread and distance factor of the scene
    (``sadnet_sfm.scenes.synthetic.SceneConfig``; 0 / 1 = the upright ring).

    Writes ``OUT/scene`` (images, masks, reference.json, object.ply), ``OUT/object``
    (our reconstruction), ``OUT/baseline`` (COLMAP SIFT, full scene), optionally
    ``OUT/baseline_masked``, then ``OUT/report.json`` with one section per run and
    ``OUT/comparison.md`` and ``OUT/object/viewer.html`` (ours beside the full-scene run).

    ``masks="auto"``: the object-only run and the masked baseline use masks the tool makes
    itself (``reconstruct --masks auto``, in ``OUT/object/masks``) instead of the scene's
    exact ones; every run is still evaluated against the exact masks, and
    ``report["masks"]`` gives the IoU of the automatic masks.
    """
    from sadnet_sfm.scenes.synthetic import render_scene, scene_config, write_scene

    out_dir = prepare_output_dir(out_dir, overwrite)
    start = time.perf_counter()
    options: dict[str, Any] = {"seed": seed, "roll_deg": roll_deg,
                               "distance_range": distance_range}
    if num_views is not None:
        options["num_views"] = num_views
    conf = scene_config(**options)
    logger.info("rendering the synthetic scene (%d views)", conf.num_views)
    scene_dir = write_scene(render_scene(conf), out_dir / "scene")
    images = scene_dir / "images"
    reference = scene_dir / "reference.json"

    if masks not in ("given", "auto"):
        raise ValueError(f"masks must be 'given' or 'auto', got {masks!r}")
    exact = scene_dir / "masks"
    sections, masks_info = _run_all(images, exact, reference, out_dir, masks, pose_refine,
                                    masked_baseline)

    report = {"scene": {"num_views": conf.num_views, "seed": seed,
                        "width": conf.width, "height": conf.height,
                        "roll_deg": roll_deg, "distance_range": distance_range},
              "masks": masks_info, **sections, "demo_total_s": time.perf_counter() - start}
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    _write_comparison(out_dir / "comparison.md", sections, conf, seed, masked_baseline)
    from .handoff.viewer import write_viewer

    viewer = write_viewer(out_dir / "object", baseline_dir=out_dir / "baseline")
    logger.info("viewer page (ours beside COLMAP's full-scene model): %s", viewer)
    logger.info("demo finished in %.1f s", report["demo_total_s"])
    return report
