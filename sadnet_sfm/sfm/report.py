"""Summary of one reconstruction run (``report.json``)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap


@dataclass
class Report:
    """What a run produced.

    ``object_fraction``: share of 3D points all of whose observations fall inside their
    image's mask (None without masks). ``timings_s``: seconds per stage plus "total".
    """

    num_images: int
    num_registered: int
    num_points3d: int
    mean_reprojection_error_px: float | None
    mean_track_length: float | None
    object_fraction: float | None
    timings_s: dict[str, float] = field(default_factory=dict)
    num_models: int = 1
    method: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON view (the schema of ``report.json``)."""
        return _jsonable(dataclasses.asdict(self))

    def to_json(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x


def write_run_report(
    out_dir: str | Path,
    recs: list[pycolmap.Reconstruction],
    num_images: int,
    timings: dict[str, float],
    masks: dict[str, np.ndarray] | None,
    method: str,
    extra: dict[str, Any],
) -> Report:
    """The report of a mapping run (largest model first in ``recs``, possibly empty),
    written to ``out_dir/report.json``; shared by our pipeline and the COLMAP baseline."""
    report = report_from_reconstruction(
        recs[0] if recs else None, num_images, timings, masks,
        num_models=len(recs), method=method, extra=extra,
    )
    report.to_json(Path(out_dir) / "report.json")
    return report


def load_report(path: str | Path) -> Report:
    """Read a ``report.json`` written by :meth:`Report.to_json`.

    Keys added later by ``sadnet-sfm evaluate`` (``pose_error``, ``surface_*``, ...) are
    not report fields; they are kept in ``extra["evaluation"]``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"report {path} does not exist")
    data = json.loads(path.read_text())
    names = {f.name for f in dataclasses.fields(Report)}
    required = [f.name for f in dataclasses.fields(Report)
                if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING]
    missing = sorted(set(required) - set(data))
    if missing:
        raise ValueError(f"{path}: not a sadnet-sfm report, missing field(s) {missing}")
    evaluation = {k: data.pop(k) for k in sorted(set(data) - names)}
    report = Report(**data)
    if evaluation:
        report.extra = {**report.extra, "evaluation": evaluation}
    return report


def object_fraction(
    rec: pycolmap.Reconstruction, masks: dict[str, np.ndarray]
) -> float | None:
    """Share of 3D points whose every observation lies inside its image's mask.

    Observations are COLMAP coordinates (pixel centre of the top-left pixel at (0.5,
    0.5)), so pixel (col, row) = (floor(x), floor(y)); observations outside the image
    count as outside the mask. Observations in images without a mask in ``masks``
    are ignored; a point with no masked observation is not counted. None when no point
    is counted.
    """
    inside_all = 0
    counted = 0
    images = rec.images
    for p3d in rec.points3D.values():
        ok, seen = True, False
        for el in p3d.track.elements:
            img = images[el.image_id]
            mask = masks.get(img.name)
            if mask is None:
                continue
            seen = True
            x, y = img.points2D[el.point2D_idx].xy
            c, r = math.floor(x), math.floor(y)
            if not (0 <= r < mask.shape[0] and 0 <= c < mask.shape[1] and mask[r, c]):
                ok = False
                break
        if seen:
            counted += 1
            inside_all += int(ok)
    return inside_all / counted if counted else None


def report_from_reconstruction(
    rec: pycolmap.Reconstruction | None,
    num_images: int,
    timings: dict[str, float],
    masks: dict[str, np.ndarray] | None = None,
    num_models: int = 1,
    method: str = "",
    extra: dict[str, Any] | None = None,
) -> Report:
    """Build a :class:`Report`; ``timings`` gets a "total" (sum of stages) if missing."""
    timings = {k: float(v) for k, v in timings.items()}
    if "total" not in timings:
        timings["total"] = float(sum(timings.values()))
    if rec is None or rec.num_reg_images() == 0:
        return Report(
            num_images=num_images,
            num_registered=0,
            num_points3d=0,
            mean_reprojection_error_px=None,
            mean_track_length=None,
            object_fraction=None,
            timings_s=timings,
            num_models=0,
            method=method,
            extra=dict(extra or {}),
        )
    n_pts = rec.num_points3D()
    return Report(
        num_images=int(num_images),
        num_registered=int(rec.num_reg_images()),
        num_points3d=int(n_pts),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()) if n_pts else None,
        mean_track_length=float(rec.compute_mean_track_length()) if n_pts else None,
        object_fraction=object_fraction(rec, masks) if masks else None,
        timings_s=timings,
        num_models=int(num_models),
        method=method,
        extra=dict(extra or {}),
    )


def registered_names(rec: pycolmap.Reconstruction) -> set[str]:
    """Names of the registered images of a model."""
    return {rec.images[i].name for i in rec.reg_image_ids()}


def dropped_views(
    names: list[str],
    recs: list[pycolmap.Reconstruction],
    num_keypoints: dict[str, int],
    best_inliers: dict[str, int],
    min_points: int,
    min_inliers: int,
) -> dict[str, str]:
    """One line per image not registered in the largest model (``recs[0]``) saying why.

    Args:
        names: every image of the run.
        recs: the models, largest first (possibly empty).
        num_keypoints: keypoints (sROI grid points inside the mask) of each image.
        best_inliers: inliers of each image's best verified pair (0 or absent: none).
        min_points: fewest points a view can be registered with (the mapper's
            ``abs_pose_min_num_inliers``).
        min_inliers: inliers a verified pair needs (``verify.min_num_inliers``).

    Returns:
        {image name: reason}, in the order of ``names``.
    """
    main = registered_names(recs[0]) if recs else set()
    others = {n: k for k, rec in enumerate(recs[1:], start=1) for n in registered_names(rec)}
    out: dict[str, str] = {}
    for n in names:
        if n in main:
            continue
        k, best = num_keypoints.get(n, 0), best_inliers.get(n, 0)
        if k == 0:
            out[n] = "no keypoint: the mask is empty or holds no full sROI grid cell"
        elif k < min_points:
            out[n] = f"mask has {k} grid points (< {min_points}, the fewest a view registers with)"
        elif best < min_inliers:
            out[n] = f"no verified pair with >= {min_inliers} inliers (best: {best})"
        elif n in others:
            out[n] = (f"registered only in model {others[n]} (sparse/{others[n]}), not in the "
                      "largest one")
        else:
            out[n] = f"not registered by the mapper (best verified pair: {best} inliers)"
    return out


class ReconstructionError(RuntimeError):
    """A run that produced no model. ``report`` is the run's :class:`Report` (already
    written to ``report.json``, with ``database.db`` beside it)."""

    def __init__(self, message: str, report: Report) -> None:
        super().__init__(message)
        self.report = report


def no_model_message(report: Report, out_dir: str | Path, min_inliers: int) -> str:
    """One line saying why a run built no model, from the counts in ``report.extra``."""
    extra = report.extra
    pairs, matched = extra.get("num_pairs", 0), extra.get("num_matched_pairs", 0)
    verified = extra.get("num_verified_pairs", 0)
    if not matched:
        why = f"no pair of images has a match (of {pairs} pairs tried)"
    elif not verified:
        why = (f"no matched pair verified with >= {min_inliers} inliers ({matched} of "
               f"{pairs} pairs matched)")
    else:
        why = (f"the mapper could not start or grow a model from {verified} verified pairs "
               f"({matched} of {pairs} pairs matched)")
    msg = f"no model was produced from {report.num_images} images: {why}"
    if extra.get("error"):
        msg += f"; mapper: {str(extra['error']).rstrip('.')}"
    return f"{msg}; report.json and database.db kept in {out_dir}".replace("\n", " ")
