"""Writers of the hand-off targets from an undistorted, object-only model.

Every writer takes an :class:`Undistorted` (PINHOLE model + undistorted images and masks
in a pycolmap workspace) and a destination folder, and returns the list of commands that
use the result. File layouts and mask polarities (checked against each tool's loader):

- nerfstudio: ``images/NAME``, ``masks/STEM.png`` (single channel, 0 = ignore, 255 =
  object; ``mask_path`` on every frame), ``images_D/``, ``masks_D/`` for each downscale
  factor D (the dataparser looks for ``images_D/<file name>``), ``sparse_pc.ply``
  (``ply_file_path``), ``transforms.json`` (nerfstudio world axes, ``applied_transform``).
- instant-ngp: ``images/NAME``, ``images/dynamic_mask_STEM.png`` (non-zero = ignore, so the
  background is 255), ``transforms.json`` with ``aabb`` = the object's bounds (mapped to
  instant-ngp's unit cube) and ``aabb_scale`` 1; with ``background="alpha"`` RGBA images
  (transparent background) and no dynamic masks.
- 3dgs: ``images/NAME``, ``sparse/0`` (PINHOLE cameras, object points only),
  ``sparse/0/points3D.ply`` (x y z nx ny nz red green blue: the initial cloud), and
  ``masks/NAME.png`` (COLMAP naming) for trainers that read masks.
- openmvs: the undistorted COLMAP folder with ``sparse/*.txt`` (what ``InterfaceCOLMAP``
  reads) and ``images/STEM.mask.png`` (0 = background; ``--ignore-mask-label 0``).
- colmap: the undistorted COLMAP folder (``images/``, ``sparse/``, ``stereo/``) with
  ``masks/NAME.png`` for ``stereo_fusion --StereoFusion.mask_path`` (0 = masked out) and
  ``run-colmap-dense.sh``.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2  # before pycolmap: imported after it, PNG writing crashes (zlib clash)
import numpy as np
import pycolmap

from sadnet_sfm.handoff.conventions import (
    NERFSTUDIO_APPLIED_TRANSFORM,
    nerf_c2w,
    nerfstudio_c2w,
)

logger = logging.getLogger("sadnet_sfm")

BACKGROUNDS = ("keep", "black", "white", "alpha")


@dataclass
class Undistorted:
    """An undistorted, object-only model in a pycolmap workspace.

    ``rec``: PINHOLE cameras, registered images, object points only; ``names``: the
    registered image names (sorted); ``masks``: {name: bool (H, W)} undistorted masks (the
    whole image where the run had no masks); ``workspace``: ``images/`` of
    ``pycolmap.undistort_images``; ``bounds``: float (2, 3) min / max corner of the object.
    """

    rec: pycolmap.Reconstruction
    names: list[str]
    masks: dict[str, np.ndarray]
    workspace: Path
    bounds: np.ndarray | None

    def image_path(self, name: str) -> Path:
        return self.workspace / "images" / name

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        image = self.rec.find_image_with_name(name)
        pose = image.cam_from_world()
        return (np.asarray(pose.rotation.matrix(), dtype=np.float64),
                np.asarray(pose.translation, dtype=np.float64))

    def camera(self, name: str) -> pycolmap.Camera:
        return self.rec.cameras[self.rec.find_image_with_name(name).camera_id]

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """float64 (P, 3) object points and uint8 (P, 3) colours."""
        pts = list(self.rec.points3D.values())
        xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
        rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
        return xyz, rgb


def flat_name(name: str, png: bool = False) -> str:
    """Image name without sub-folders (``a/b.jpg`` -> ``a__b.jpg``); ``png``: extension .png."""
    flat = name.replace("/", "__")
    return str(PurePosixPath(flat).with_suffix(".png")) if png else flat


def flat_names(names: list[str], png: bool = False) -> dict[str, str]:
    """{name: :func:`flat_name`}; raises ValueError when two images would get one name."""
    out = {n: flat_name(n, png) for n in names}
    if len(set(out.values())) != len(out):
        seen: dict[str, str] = {}
        for n, f in out.items():
            if f in seen:
                raise ValueError(f"images {seen[f]!r} and {n!r} would both be written as {f!r} "
                                 "(sub-folders are flattened; alpha images are PNG); rename one")
            seen[f] = n
    return out


def _stem(name: str) -> str:
    return PurePosixPath(name).stem


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read undistorted image {path}")
    return img[..., ::-1]


def _write(path: Path, array: np.ndarray) -> None:
    """Write uint8 (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA with cv2."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3:
        array = array[..., [2, 1, 0, 3]] if array.shape[2] == 4 else array[..., ::-1]
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), np.ascontiguousarray(array), params):
        raise OSError(f"could not write {path}")


def finished_image(und: Undistorted, name: str, background: str) -> np.ndarray:
    """uint8 (H, W, 3) undistorted image, background filled, or (H, W, 4) with alpha."""
    rgb = _read_rgb(und.image_path(name))
    mask = und.masks[name]
    if background == "keep":
        return rgb
    if background == "alpha":
        return np.concatenate([rgb, (mask * 255).astype(np.uint8)[..., None]], axis=2)
    out = rgb.copy()
    out[~mask] = 0 if background == "black" else 255
    return out


def _place_image(und: Undistorted, name: str, dst: Path, background: str) -> np.ndarray | None:
    """Write the image of ``name`` at ``dst``: copied unchanged when ``background`` is
    "keep" (returns None), else re-encoded with the background filled (returns it)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if background == "keep":
        shutil.copyfile(und.image_path(name), dst)
        return None
    img = finished_image(und, name, background)
    _write(dst, img)
    return img


def _mask_u8(mask: np.ndarray, invert: bool = False) -> np.ndarray:
    m = ~mask if invert else mask
    return m.astype(np.uint8) * 255


def downscale_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """bool (H, W) -> bool (size[1], size[0]) by area coverage >= 0.5 (the same pixel
    footprint as the INTER_AREA image, so no half-pixel shift)."""
    cover = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    return cover >= 0.5


def _intrinsics(cam: pycolmap.Camera) -> dict[str, float | int]:
    fx, fy, cx, cy = (float(v) for v in cam.params[:4])
    w, h = int(cam.width), int(cam.height)
    return {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}


def _write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, normals: bool = False) -> None:
    """Binary PLY (x, y, z as float, [nx, ny, nz], red, green, blue as uchar)."""
    n = len(xyz)
    props = ["float x", "float y", "float z"]
    if normals:
        props += ["float nx", "float ny", "float nz"]
    props += ["uchar red", "uchar green", "uchar blue"]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\n" + "".join(f"property {p}\n" for p in props)
              + "end_header\n")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.zeros(n, dtype=fields)
    data["x"], data["y"], data["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    path.write_bytes(header.encode("ascii") + data.tobytes())


# --------------------------------------------------------------------------- targets


def write_nerfstudio(und: Undistorted, dest: Path, background: str,
                     downscale: tuple[int, ...]) -> list[str]:
    frames = []
    files = flat_names(und.names, png=background == "alpha")
    for name in und.names:
        file_name = files[name]
        mask_name = f"{_stem(file_name)}.png"
        img = _place_image(und, name, dest / "images" / file_name, background)
        mask = und.masks[name]
        _write(dest / "masks" / mask_name, _mask_u8(mask))
        for d in downscale:
            if d == 1:
                continue
            if img is None:
                img = finished_image(und, name, background)
            h, w = mask.shape
            size = (max(1, w // d), max(1, h // d))
            _write(dest / f"images_{d}" / file_name,
                   cv2.resize(img, size, interpolation=cv2.INTER_AREA))
            _write(dest / f"masks_{d}" / mask_name, _mask_u8(downscale_mask(mask, size)))
        R, t = und.pose(name)
        frame = {"file_path": f"images/{file_name}", "mask_path": f"masks/{mask_name}",
                 "transform_matrix": nerfstudio_c2w(R, t).tolist(),
                 "colmap_im_id": int(und.rec.find_image_with_name(name).image_id)}
        frame.update(_intrinsics(und.camera(name)))
        frames.append(frame)
    xyz, rgb = und.points()
    A = NERFSTUDIO_APPLIED_TRANSFORM
    _write_ply(dest / "sparse_pc.ply", xyz @ A[:, :3].T + A[:, 3], rgb)
    meta = {"camera_model": "OPENCV", "frames": frames,
            "applied_transform": A.tolist(), "ply_file_path": "sparse_pc.ply"}
    (dest / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    return [f"ns-train splatfacto --data {dest}", f"ns-train nerfacto --data {dest}"]


def write_instant_ngp(und: Undistorted, dest: Path, background: str) -> list[str]:
    if und.bounds is None:
        raise ValueError("the model has no object point: cannot write instant-ngp's aabb "
                         "(the object's bounds)")
    frames = []
    files = flat_names(und.names, png=background == "alpha")
    for name in und.names:
        file_name = files[name]
        _place_image(und, name, dest / "images" / file_name, background)
        if background != "alpha":
            _write(dest / "images" / f"dynamic_mask_{_stem(file_name)}.png",
                   _mask_u8(und.masks[name], invert=True))
        R, t = und.pose(name)
        cam = _intrinsics(und.camera(name))
        frame = {"file_path": f"images/{file_name}",
                 "transform_matrix": nerf_c2w(R, t).tolist(), **cam}
        frames.append(frame)
    first = und.camera(und.names[0])
    top = _intrinsics(first)
    top["camera_angle_x"] = 2.0 * math.atan(0.5 * top["w"] / top["fl_x"])
    top["camera_angle_y"] = 2.0 * math.atan(0.5 * top["h"] / top["fl_y"])
    ups = [-und.pose(n)[0][1] for n in und.names]  # camera "up" (-y) in the world
    up = np.mean(ups, axis=0)
    meta = {**top, "aabb_scale": 1, "aabb": und.bounds.tolist(),
            "up": (up / max(np.linalg.norm(up), 1e-12)).tolist(), "frames": frames}
    (dest / "transforms.json").write_text(json.dumps(meta, indent=2) + "\n")
    return [f"./instant-ngp {dest / 'transforms.json'}"]


def _rename_images(rec: pycolmap.Reconstruction, mapping: dict[str, str]) -> None:
    for image in rec.images.values():
        if image.name in mapping:
            image.name = mapping[image.name]


def write_3dgs(und: Undistorted, dest: Path, background: str) -> list[str]:
    mapping = flat_names(und.names, png=background == "alpha")
    for name in und.names:
        file_name = mapping[name]
        _place_image(und, name, dest / "images" / file_name, background)
        _write(dest / "masks" / f"{file_name}.png", _mask_u8(und.masks[name]))
    model = dest / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction(und.rec)
    _rename_images(rec, mapping)
    rec.write(str(model))
    xyz, rgb = und.points()
    _write_ply(model / "points3D.ply", xyz, rgb, normals=True)
    cmd = f"python train.py -s {dest}"
    return [cmd + (" --white_background" if background == "white" else "")]


def _colmap_masks(und: Undistorted, dest: Path, background: str) -> None:
    for name in und.names:
        if background != "keep":
            _write(und.image_path(name), finished_image(und, name, background))
        _write(dest / "masks" / f"{name}.png", _mask_u8(und.masks[name]))


def write_colmap(und: Undistorted, dest: Path, background: str) -> list[str]:
    """``dest`` is the pycolmap workspace itself."""
    _colmap_masks(und, dest, background)
    und.rec.write(str(dest / "sparse"))
    script = (
        "#!/usr/bin/env bash\n# COLMAP dense reconstruction of this folder, fused inside "
        "the object masks (needs COLMAP with CUDA for patch_match_stereo).\nset -e\n"
        'cd "$(dirname "$0")"\n'
        "colmap patch_match_stereo --workspace_path . --workspace_format COLMAP "
        "--PatchMatchStereo.geom_consistency true\n"
        "colmap stereo_fusion --workspace_path . --workspace_format COLMAP "
        "--input_type geometric --StereoFusion.mask_path masks --output_path fused.ply\n"
        "colmap poisson_mesher --input_path fused.ply --output_path meshed-poisson.ply\n")
    (dest / "run-colmap-dense.sh").write_text(script)
    (dest / "run-colmap-dense.sh").chmod(0o755)
    return [f"bash {dest / 'run-colmap-dense.sh'}"]


def write_openmvs(und: Undistorted, dest: Path, background: str) -> list[str]:
    """``dest`` is the pycolmap workspace itself."""
    for name in und.names:
        if background != "keep":
            _write(und.image_path(name), finished_image(und, name, background))
        mask_path = und.image_path(name).with_name(f"{_stem(name)}.mask.png")
        _write(mask_path, _mask_u8(und.masks[name]))
    und.rec.write(str(dest / "sparse"))
    und.rec.write_text(str(dest / "sparse"))
    return [f"InterfaceCOLMAP -i {dest} -o {dest / 'scene.mvs'} --image-folder "
            f"{dest / 'images'}",
            f"DensifyPointCloud {dest / 'scene.mvs'} --mask-path {dest / 'images'} "
            "--ignore-mask-label 0"]
