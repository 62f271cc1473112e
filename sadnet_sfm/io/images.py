"""Image, mask and camera I/O.

Conventions (see ``sadnet_sfm/types.py``): images are uint8 (H, W, 3) RGB, grey images
float32 (H, W) in [0, 1], masks bool (H, W) with True = object. Masks follow COLMAP's
naming convention ``MASKS/<image name>.png`` (e.g. ``masks/img_001.jpg.png``); the
shorter ``MASKS/<image stem>.png`` is also accepted.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from PIL import ExifTags, Image

logger = logging.getLogger("sadnet_sfm")

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")

#: COLMAP's default focal length when nothing is known: 1.2 * max(W, H)
#: (``ImageReaderOptions.default_focal_length_factor``).
DEFAULT_FOCAL_LENGTH_FACTOR = 1.2


def list_images(images_dir: str | Path) -> list[str]:
    """Sorted image names (relative POSIX paths, recursive) under ``images_dir``.

    Raises:
        FileNotFoundError: ``images_dir`` does not exist or is not a directory.
        ValueError: it holds no file with an extension in ``IMAGE_EXTENSIONS``.
    """
    root = Path(images_dir)
    if not root.is_dir():
        raise FileNotFoundError(
            f"image directory {root} does not exist; pass the folder holding the images"
        )
    names = sorted(
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    )
    if not names:
        raise ValueError(
            f"no images ({', '.join(IMAGE_EXTENSIONS)}) found in {root}; "
            "check the path or the file extensions"
        )
    return names


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    try:
        img = Image.open(path)
        img.load()
    except Exception as exc:  # PIL raises several exception types
        raise ValueError(f"cannot read image {path}: {exc}; is it a valid image file?") from exc
    return img


def read_image(
    path: str | Path, background: tuple[int, int, int] = (255, 255, 255)
) -> np.ndarray:
    """Read an image as uint8 (H, W, 3) RGB.

    Images with an alpha channel are composited on ``background`` (RGB, 0..255), so that
    transparent pixels (e.g. NeRF-synthetic renders) take that colour.
    """
    path = Path(path)
    img = _open(path)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        rgba = np.asarray(img.convert("RGBA"), dtype=np.float32)
        alpha = rgba[..., 3:4] / 255.0
        bg = np.asarray(background, dtype=np.float32).reshape(1, 1, 3)
        out = rgba[..., :3] * alpha + bg * (1.0 - alpha)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img, dtype=np.float32)
        arr = arr / max(float(arr.max()), 1.0) * 255.0
        return np.repeat(arr.astype(np.uint8)[..., None], 3, axis=2)
    return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()


def read_grey(path: str | Path, max_size: int | None = None) -> tuple[np.ndarray, float]:
    """Read an image as float32 (H, W) grey in [0, 1], optionally downscaled.

    Returns:
        (grey, scale): ``grey`` resized so that max(H, W) <= ``max_size`` (never upscaled),
        ``scale`` = new size / old size (1.0 when not resized).
    """
    rgb = read_image(path)
    grey = Image.fromarray(rgb).convert("L")
    scale = 1.0
    w, h = grey.size
    if max_size is not None and max(w, h) > max_size:
        scale = float(max_size) / float(max(w, h))
        new_size = (max(1, round(w * scale)), max(1, round(h * scale)))
        grey = grey.resize(new_size, Image.Resampling.BILINEAR)
        # the exact per-axis ratio can differ by < 1 px; report the long-side ratio
        scale = float(max(new_size)) / float(max(w, h))
    return np.asarray(grey, dtype=np.float32) / 255.0, scale


def mask_path_for(masks_dir: str | Path, image_name: str) -> Path:
    """Path of the mask of ``image_name``: ``masks_dir/<image name>.png`` (COLMAP's
    convention) or else ``masks_dir/<image stem>.png``.

    Raises:
        FileNotFoundError: neither file exists (the message names both candidates).
    """
    masks_dir = Path(masks_dir)
    colmap_style = masks_dir / f"{image_name}.png"
    stem_style = (masks_dir / image_name).with_suffix(".png")
    for cand in (colmap_style, stem_style):
        if cand.is_file():
            return cand
    raise FileNotFoundError(
        f"no mask for image {image_name!r}: expected {colmap_style} (COLMAP convention) "
        f"or {stem_style}"
    )


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask as bool (H, W): 0 = not object, nonzero = object.

    RGBA masks use the alpha channel when it is not fully opaque, else the RGB values.

    Raises:
        ValueError: ``shape`` = (H, W) is given and the mask's size differs.
    """
    path = Path(path)
    img = _open(path)
    if img.mode in ("RGBA", "LA"):
        arr = np.asarray(img)
        alpha = arr[..., -1]
        mask = alpha > 0 if alpha.min() < 255 else arr[..., :-1].max(axis=-1) > 0
    else:
        arr = np.asarray(img)
        mask = (arr.max(axis=-1) if arr.ndim == 3 else arr) > 0
    if shape is not None and tuple(mask.shape) != tuple(shape[:2]):
        if tuple(mask.shape) == tuple(shape[:2])[::-1]:
            hint = ("the mask is the image turned by 90 deg: a phone photo stored sideways "
                    "with an EXIF orientation tag shows upright in viewers, but COLMAP and "
                    "this tool read the stored pixels; draw or rotate the mask on the stored "
                    "pixels (or save the photos upright first, e.g. `mogrify -auto-orient`)")
        else:
            hint = ("masks must have the size of the original image (resize the mask with "
                    "nearest-neighbour interpolation)")
        raise ValueError(f"mask {path} has size (H, W) = {tuple(mask.shape)} but its image "
                         f"has {tuple(shape[:2])}; {hint}")
    return mask.astype(bool)


def _exif(path: Path) -> dict[str, Any]:
    try:
        with Image.open(path) as img:
            exif = img.getexif()
            data = {ExifTags.TAGS.get(k, k): v for k, v in exif.items()}
            try:
                data.update(
                    {ExifTags.TAGS.get(k, k): v for k, v in exif.get_ifd(0x8769).items()}
                )
            except Exception:  # no Exif sub-IFD
                pass
            return data
    except Exception:
        return {}


def focal_from_exif(path: str | Path, width: int, height: int) -> float | None:
    """Focal length in pixels from EXIF, or None.

    Uses ``FocalLengthIn35mmFilm`` (f_px = f35 / 36 * max(W, H)), else ``FocalLength``
    (mm) with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` (assumed to refer
    to the stored image size). No sensor-width database.
    """
    exif = _exif(Path(path))
    max_dim = float(max(width, height))
    f35 = exif.get("FocalLengthIn35mmFilm")
    try:
        if f35 and float(f35) > 0:
            return float(f35) / 36.0 * max_dim
    except (TypeError, ValueError):
        pass
    f_mm = exif.get("FocalLength")
    try:
        f_mm = float(f_mm) if f_mm is not None else None
    except (TypeError, ValueError):
        f_mm = None
    if not f_mm or f_mm <= 0:
        return None
    xres, unit = exif.get("FocalPlaneXResolution"), exif.get("FocalPlaneResolutionUnit")
    try:
        if xres and float(xres) > 0 and unit in (2, 3, 4):
            mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0}[int(unit)]
            # pixels per mm on the sensor at the EXIF resolution; assume the image is that size
            return f_mm * float(xres) / mm_per_unit
    except (TypeError, ValueError):
        pass
    return None


def camera_for_image(
    path: str | Path,
    width: int,
    height: int,
    known: dict[str, Any] | None = None,
) -> pycolmap.Camera:
    """COLMAP camera for one image.

    Args:
        path: the image file (for EXIF).
        width, height: the image size in pixels.
        known: optional intrinsics, either ``{"model": "PINHOLE"|"OPENCV"|..., "params":
            [...]}`` (COLMAP's parameter order) or ``{"fx", "fy", "cx", "cy"}`` (pixel
            centres at integers, i.e. our convention; COLMAP's principal point is
            ``cx + 0.5``) with optional ``"k1", "k2", "p1", "p2"`` (-> OPENCV).

    Returns:
        ``pycolmap.Camera``: the given intrinsics (``has_prior_focal_length`` True), else
        SIMPLE_RADIAL with the EXIF focal (prior True), else SIMPLE_RADIAL with COLMAP's
        default f = 1.2 * max(W, H) (prior False), principal point at the image centre.
    """
    width, height = int(width), int(height)
    if known:
        if "params" in known:
            cam = pycolmap.Camera(
                model=str(known.get("model", "PINHOLE")),
                width=width,
                height=height,
                params=[float(p) for p in known["params"]],
            )
        elif {"fx", "fy", "cx", "cy"} <= set(known):
            base = [
                float(known["fx"]),
                float(known["fy"]),
                float(known["cx"]) + 0.5,
                float(known["cy"]) + 0.5,
            ]
            dist = [float(known.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")]
            if any(dist):
                cam = pycolmap.Camera(
                    model="OPENCV", width=width, height=height, params=base + dist
                )
            else:
                cam = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=base)
        else:
            raise ValueError(
                f"intrinsics {known} for {path} need 'params' (+ 'model') or fx, fy, cx, cy"
            )
        cam.has_prior_focal_length = True
        return cam
    focal = focal_from_exif(path, width, height)
    prior = focal is not None
    if focal is None:
        focal = DEFAULT_FOCAL_LENGTH_FACTOR * max(width, height)
    cam = pycolmap.Camera(
        model="SIMPLE_RADIAL",
        width=width,
        height=height,
        params=[focal, width / 2.0, height / 2.0, 0.0],
    )
    cam.has_prior_focal_length = prior
    return cam


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image without decoding its pixels."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as img:
            return int(img.size[0]), int(img.size[1])
    except Exception as exc:
        raise ValueError(f"cannot read image {path}: {exc}") from exc
