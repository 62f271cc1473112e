"""Loaders for the multi-view sets in ``../shared/data/multiview`` (read-only, never copied
into the repository).

- lego (NeRF-synthetic): RGBA PNGs ``train/r_K.png`` (only the even K of the 100 frames
  listed in ``transforms_train.json`` are present), alpha = exact object mask, focal from
  ``camera_angle_x``; :func:`prepare_lego` writes RGB composites on grey (128), COLMAP-named
  masks and a ``reference.json`` so that ``sadnet-sfm reconstruct OUT/images --masks
  OUT/masks`` runs on it.
- fox (instant-ngp): JPEGs ``images/NNNN.jpg``, masks ``masks/NNNN.jpg.png``,
  ``transforms.json`` with OpenCV distortion; 67 frames listed, 50 images present.

Poses are converted from NeRF camera-to-world with OpenGL axes to COLMAP world-to-camera
(:func:`sadnet_sfm.io.reference.opengl_c2w_to_colmap_w2c`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sadnet_sfm.io.reference import (
    CameraReference,
    Reference,
    load_reference,
    save_reference,
)

logger = logging.getLogger("sadnet_sfm")

DEFAULT_DATA_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LEGO_BACKGROUND = 128  # grey level of the composite background


def data_root(root: str | Path | None = None) -> Path | None:
    """``root`` (default :data:`DEFAULT_DATA_ROOT`) if it exists, else None (tests skip)."""
    path = Path(root) if root is not None else DEFAULT_DATA_ROOT
    return path if path.is_dir() else None


def multiview_root(name: str, root: str | Path | None = None) -> Path | None:
    """``<data root>/multiview/<name>`` (``"lego"`` or ``"fox"``) if present, else None."""
    base = data_root(root)
    if base is None:
        return None
    path = base / "multiview" / name
    return path if path.is_dir() else None


@dataclass(frozen=True)
class MultiviewSet:
    """Images, masks and reference cameras of one multi-view set."""

    name: str
    image_dir: Path  # folder holding the images under ``image_names``
    image_names: list[str]  # file names inside image_dir, sorted
    masks_dir: Path | None  # COLMAP-named masks (``NAME.png``), or None (lego originals: alpha)
    reference: Reference  # reference cameras keyed by image name (K, distortion, R, t)

    @property
    def image_paths(self) -> list[Path]:
        return [self.image_dir / n for n in self.image_names]

    @property
    def cameras(self) -> dict[str, CameraReference]:
        return self.reference.cameras

    def mask_path(self, name: str) -> Path:
        """Mask file of image ``name`` (COLMAP naming)."""
        if self.masks_dir is None:
            raise ValueError(f"{self.name}: no masks folder (the lego originals carry the "
                             "mask in their alpha channel; use prepare_lego)")
        return self.masks_dir / f"{name}.png"


@dataclass(frozen=True)
class PreparedSet:
    """What ``sadnet-sfm reconstruct IMAGES --masks MASKS`` and ``sadnet-sfm evaluate OUT
    --reference REFERENCE`` need for one set."""

    images_dir: Path
    masks_dir: Path
    reference: Path  # reference.json


def _require_dir(root: str | Path, what: str, needs: str) -> Path:
    root = Path(root)
    if not (root / needs).exists():
        raise FileNotFoundError(f"{what}: {root / needs} does not exist; pass the folder "
                                f"that holds {needs} (e.g. ../shared/data/multiview/{what})")
    return root


def read_lego_rgba(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A lego RGBA PNG -> (RGB uint8 (H, W, 3) composited on grey 128, mask bool (H, W)
    = alpha >= 128)."""
    from PIL import Image

    with Image.open(path) as img:
        rgba = np.asarray(img.convert("RGBA"), dtype=np.float32)
    alpha = rgba[..., 3:4] / 255.0
    rgb = rgba[..., :3] * alpha + LEGO_BACKGROUND * (1.0 - alpha)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8), rgba[..., 3] >= 128


def load_lego(root: str | Path, out_dir: str | Path | None = None) -> MultiviewSet:
    """The lego set: reference cameras for the 50 present images ``r_K.png``.

    Args:
        root: the lego folder (holds ``transforms_train.json`` and ``train/``).
        out_dir: if given, :func:`prepare_lego` writes (or reuses) RGB images and masks
            there and the set points at them; else it points at the RGBA originals
            (``masks_dir`` None: the alpha channel is the mask).
    """
    root = _require_dir(root, "lego", "transforms_train.json")
    if out_dir is not None:
        prepared = prepare_lego(root, out_dir)
        ref = load_reference(prepared.reference)
        return MultiviewSet("lego", prepared.images_dir, sorted(ref.cameras),
                            prepared.masks_dir, ref)
    ref = load_reference(root / "transforms_train.json")
    return MultiviewSet("lego", root / "train", sorted(ref.cameras), None, ref)


def prepare_lego(root: str | Path, out_dir: str | Path, overwrite: bool = False) -> PreparedSet:
    """Write ``out_dir/images/r_K.png`` (RGB on grey 128), ``out_dir/masks/r_K.png.png``
    (255 = object, from alpha) and ``out_dir/reference.json``; files already there are
    kept unless ``overwrite``. Returns the three paths."""
    from PIL import Image

    root = _require_dir(root, "lego", "transforms_train.json")
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    ref = load_reference(root / "transforms_train.json")
    for name in sorted(ref.cameras):
        img_path, mask_path = out / "images" / name, out / "masks" / f"{name}.png"
        if img_path.is_file() and mask_path.is_file() and not overwrite:
            continue
        rgb, mask = read_lego_rgba(root / "train" / name)
        Image.fromarray(rgb).save(img_path)
        Image.fromarray(mask.astype(np.uint8) * 255).save(mask_path)
    ref_path = out / "reference.json"
    if overwrite or not ref_path.is_file():
        save_reference(ref.cameras, ref_path, scene_radius=ref.scene_radius)
    logger.info("lego: %d images and masks in %s", len(ref.cameras), out)
    return PreparedSet(out / "images", out / "masks", ref_path)


def load_fox(root: str | Path) -> MultiviewSet:
    """The fox set: the 50 present images ``images/NNNN.jpg`` with masks
    ``masks/NNNN.jpg.png`` and reference cameras (K, OpenCV k1 k2 p1 p2) from
    ``transforms.json``. Images and masks are used in place."""
    root = _require_dir(root, "fox", "transforms.json")
    ref = load_reference(root / "transforms.json")
    masks = root / "masks"
    return MultiviewSet("fox", root / "images", sorted(ref.cameras),
                        masks if masks.is_dir() else None, ref)


def prepare_fox(root: str | Path, out_dir: str | Path) -> PreparedSet:
    """Write ``out_dir/reference.json`` for the fox set; the images and masks stay in place
    (``sadnet-sfm reconstruct ROOT/images --masks ROOT/masks``). Returns the three paths."""
    fox = load_fox(root)
    if fox.masks_dir is None:
        raise FileNotFoundError(f"fox: no masks folder {Path(root) / 'masks'}")
    ref_path = save_reference(fox.cameras, Path(out_dir) / "reference.json")
    return PreparedSet(fox.image_dir, fox.masks_dir, ref_path)


def reference_intrinsics(reference: str | Path) -> tuple[str, list[float]]:
    """The shared intrinsics of a reference file, as COLMAP's model name and parameters.

    OPENCV (fx, fy, cx, cy, k1, k2, p1, p2) when the reference has distortion, else PINHOLE
    (fx, fy, cx, cy); the reference's K is in COLMAP's pixel convention already. For
    ``sadnet-sfm reconstruct/baseline --camera-model M --camera-params P``.

    Raises:
        ValueError: the cameras of the reference do not share one set of intrinsics.
    """
    ref = load_reference(reference)
    cams = list(ref.cameras.values())
    if not cams:
        raise ValueError(f"{reference} has no cameras")

    def params(c: CameraReference) -> list[float]:
        K = np.asarray(c.K, dtype=float)
        p = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
        if c.distortion is not None:
            p += [float(v) for v in c.distortion]
        return p

    first = params(cams[0])
    for c in cams[1:]:
        p = params(c)
        if len(p) != len(first) or not np.allclose(p, first, rtol=1e-6, atol=1e-6):
            raise ValueError(f"{reference}: the cameras do not share one set of intrinsics")
    return ("OPENCV" if len(first) == 8 else "PINHOLE"), first
