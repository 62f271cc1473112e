"""``sadnet-sfm export``: hand an object-only sparse model to NeRF / 3DGS / MVS tools.

Stages: read ``OUT/sparse/0`` and the run's images and masks (folders recorded in
``OUT/report.json``, or given) -> keep the object points (every observation inside its
image's mask) -> undistort the images to PINHOLE with pycolmap and warp the masks with the
same maps (:mod:`sadnet_sfm.handoff.undistort`) -> write the target's layout
(:mod:`sadnet_sfm.handoff.targets`) and ``export.json`` (what was written, the convention,
the commands that use it).
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2  # noqa: F401  (before pycolmap: see targets.py)
import numpy as np
import pycolmap

from sadnet_sfm.handoff import targets
from sadnet_sfm.handoff.targets import BACKGROUNDS, Undistorted
from sadnet_sfm.handoff.undistort import source_coordinates, undistort_workspace, warp_mask
from sadnet_sfm.io.images import mask_path_for, read_mask

logger = logging.getLogger("sadnet_sfm")

TARGETS = ("nerfstudio", "instant-ngp", "3dgs", "openmvs", "colmap")
_IN_PLACE = ("openmvs", "colmap")  # the pycolmap workspace is the result itself
_CONVENTIONS = {
    "nerfstudio": "transforms.json: OpenGL camera-to-world, world axes (x, z, -y) of the "
                  "COLMAP model (applied_transform); masks 0 = ignore",
    "instant-ngp": "transforms.json: OpenGL camera-to-world in the COLMAP model's world; "
                   "aabb = object bounds; dynamic_mask_*.png non-zero = ignore",
    "3dgs": "COLMAP model (world-to-camera, PINHOLE), object points only",
    "openmvs": "undistorted COLMAP folder (sparse/*.txt), <stem>.mask.png 0 = background",
    "colmap": "undistorted COLMAP folder, masks/<name>.png 0 = masked out",
}


@dataclass(frozen=True)
class ExportConfig:
    """Options of :func:`export_model`.

    Attributes:
        target: one of ``TARGETS``.
        downscale: factors of the image pyramid (nerfstudio only: ``images_D``, ``masks_D``).
        background: "keep", "black" / "white" (pixels outside the mask filled), or
            "alpha" (RGBA PNG, transparent outside the mask; not for colmap / openmvs).
        bounds_margin: the object's box (instant-ngp ``aabb``) is the box of the object
            points grown by this share of its size on every side.
    """

    target: str
    downscale: tuple[int, ...] = (1,)
    background: str = "keep"
    bounds_margin: float = 0.1

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"export target must be one of {TARGETS}, got {self.target!r}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got "
                             f"{self.background!r}")
        if self.background == "alpha" and self.target in _IN_PLACE:
            raise ValueError(f"--background alpha is not read by {self.target} (COLMAP "
                             "reads RGB); use keep, black or white")
        if not self.downscale or any(d not in (1, 2, 4, 8, 16) for d in self.downscale):
            raise ValueError(f"downscale factors must be among 1, 2, 4, 8, 16, got "
                             f"{self.downscale}")
        if self.target != "nerfstudio" and tuple(self.downscale) != (1,):
            raise ValueError(f"--downscale writes images_D/masks_D for nerfstudio only, "
                             f"not for {self.target}")


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_model` wrote: ``dest``, image / point counts, ``commands``."""

    target: str
    dest: Path
    num_images: int
    num_points: int
    num_points_dropped: int
    commands: tuple[str, ...]


def resolve_inputs(out_dir: Path, images_dir: Path | None,
                   masks_dir: Path | None) -> tuple[Path, Path | None]:
    """The run's images and masks folders: the given ones, else those recorded in
    ``out_dir/report.json`` (``extra.images_dir`` / ``extra.masks_dir``)."""
    extra: dict[str, Any] = {}
    report = out_dir / "report.json"
    if report.is_file():
        try:
            extra = json.loads(report.read_text()).get("extra", {}) or {}
        except json.JSONDecodeError:
            extra = {}
    if images_dir is None:
        recorded = extra.get("images_dir")
        if recorded is None:
            raise ValueError(f"{report} does not record the images folder of the run; "
                             "pass --images IMAGES (and --masks MASKS)")
        images_dir = Path(recorded)
    if masks_dir is None and extra.get("masks_dir"):
        masks_dir = Path(extra["masks_dir"])
    if not Path(images_dir).is_dir():
        raise FileNotFoundError(f"images folder {images_dir} does not exist; pass --images")
    if masks_dir is not None and not Path(masks_dir).is_dir():
        raise FileNotFoundError(f"masks folder {masks_dir} does not exist; pass --masks")
    return Path(images_dir), None if masks_dir is None else Path(masks_dir)


def load_masks(rec: pycolmap.Reconstruction, masks_dir: Path | None) -> dict[str, np.ndarray]:
    """{name: bool (H, W)} original-resolution masks of the registered images (all True
    without ``masks_dir``)."""
    out = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        cam = rec.cameras[image.camera_id]
        shape = (int(cam.height), int(cam.width))
        out[image.name] = (np.ones(shape, bool) if masks_dir is None
                           else read_mask(mask_path_for(masks_dir, image.name), shape))
    return out


def object_point_ids(rec: pycolmap.Reconstruction, masks: dict[str, np.ndarray]) -> list[int]:
    """Ids of the 3D points all of whose observations fall inside their image's mask
    (COLMAP coordinates: the pixel of (x, y) is (floor(x), floor(y)))."""
    names = {i: rec.images[i].name for i in rec.reg_image_ids()}
    keep = []
    for pid, point in rec.points3D.items():
        ok = True
        for el in point.track.elements:
            mask = masks.get(names.get(el.image_id, ""))
            if mask is None:
                continue
            xy = rec.images[el.image_id].points2D[el.point2D_idx].xy
            col, row = int(np.floor(xy[0])), int(np.floor(xy[1]))
            h, w = mask.shape
            if not (0 <= col < w and 0 <= row < h and mask[row, col]):
                ok = False
                break
        if ok:
            keep.append(int(pid))
    return keep


def object_bounds(xyz: np.ndarray, margin: float) -> np.ndarray | None:
    """float (2, 3) box of the points (1st-99th percentile per axis, robust to a few
    strays) grown by ``margin`` of its size on each side; None without points."""
    if len(xyz) == 0:
        return None
    lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
    pad = margin * (hi - lo)
    return np.stack([lo - pad, hi + pad])


def _prepare_dest(dest: Path, overwrite: bool) -> None:
    if dest.exists() and any(dest.iterdir()):
        if not overwrite:
            raise FileExistsError(f"export folder {dest} is not empty; pass --overwrite or "
                                  "choose another --dest")
        if not (dest / "export.json").is_file():
            raise FileExistsError(f"export folder {dest} is not empty and holds no "
                                  "export.json (not written by `sadnet-sfm export`); "
                                  "choose another --dest")
        shutil.rmtree(dest)
    dest.mkdir(parents=True, exist_ok=True)


def undistort(out_dir: Path, images_dir: Path, masks_dir: Path | None, workspace: Path,
              bounds_margin: float = 0.1) -> tuple[Undistorted, int]:
    """Undistorted, object-only model of ``out_dir/sparse/0`` in ``workspace``.

    Returns the :class:`Undistorted` and the number of points dropped (not on the object).
    """
    model = out_dir / "sparse" / "0"
    if not model.is_dir():
        raise FileNotFoundError(f"no model at {model}; run `sadnet-sfm reconstruct` first")
    rec = pycolmap.Reconstruction(str(model))
    if rec.num_reg_images() == 0:
        raise ValueError(f"model {model} has no registered image")
    masks = load_masks(rec, masks_dir)
    keep = set(object_point_ids(rec, masks))
    und_rec = undistort_workspace(model, images_dir, workspace)
    dropped = 0
    for pid in list(und_rec.points3D.keys()):
        if int(pid) not in keep:
            und_rec.delete_point3D(pid)
            dropped += 1
    und_masks = {}
    for image_id in und_rec.reg_image_ids():
        image = und_rec.images[image_id]
        src = rec.cameras[rec.find_image_with_name(image.name).camera_id]
        dst = und_rec.cameras[image.camera_id]
        und_masks[image.name] = warp_mask(masks[image.name], source_coordinates(src, dst))
    names = sorted(und_masks)
    xyz = np.array([p.xyz for p in und_rec.points3D.values()]).reshape(-1, 3)
    und = Undistorted(und_rec, names, und_masks, workspace, object_bounds(xyz, bounds_margin))
    return und, dropped


def export_model(
    out_dir: str | Path,
    conf: ExportConfig,
    dest: str | Path | None = None,
    images_dir: str | Path | None = None,
    masks_dir: str | Path | None = None,
    overwrite: bool = False,
) -> ExportResult:
    """Export ``out_dir/sparse/0`` for ``conf.target`` into ``dest``
    (default ``out_dir/export/<target>``); see :mod:`sadnet_sfm.handoff.targets`."""
    out_dir = Path(out_dir)
    dest = Path(dest) if dest is not None else out_dir / "export" / conf.target
    images, masks = resolve_inputs(out_dir, None if images_dir is None else Path(images_dir),
                                   None if masks_dir is None else Path(masks_dir))
    if masks is None:
        logger.warning("export: the run has no masks; every pixel counts as object")
    _prepare_dest(dest, overwrite)
    in_place = conf.target in _IN_PLACE
    workspace = dest if in_place else dest / ".undistorted"
    und, dropped = undistort(out_dir, images, masks, workspace, conf.bounds_margin)
    if conf.target == "nerfstudio":
        commands = targets.write_nerfstudio(und, dest, conf.background, conf.downscale)
    elif conf.target == "instant-ngp":
        commands = targets.write_instant_ngp(und, dest, conf.background)
    elif conf.target == "3dgs":
        commands = targets.write_3dgs(und, dest, conf.background)
    elif conf.target == "openmvs":
        commands = targets.write_openmvs(und, dest, conf.background)
    else:
        commands = targets.write_colmap(und, dest, conf.background)
    if not in_place:
        shutil.rmtree(workspace)
    result = ExportResult(conf.target, dest, len(und.names), int(und.rec.num_points3D()),
                          dropped, tuple(commands))
    summary = {"target": conf.target, "source_model": str(out_dir / "sparse" / "0"),
               "images_dir": str(images), "masks_dir": None if masks is None else str(masks),
               "convention": _CONVENTIONS[conf.target], "background": conf.background,
               "downscale": list(conf.downscale), "num_images": result.num_images,
               "num_points": result.num_points, "num_points_dropped": dropped,
               "object_bounds": None if und.bounds is None else und.bounds.tolist(),
               "commands": list(commands)}
    (dest / "export.json").write_text(json.dumps(summary, indent=2) + "\n")
    logger.info("export %s: %d images, %d object points (%d dropped) -> %s", conf.target,
                result.num_images, result.num_points, dropped, dest)
    return result
