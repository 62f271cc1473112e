"""What :func:`sadnet_sfm.segment.segment_images` reads and writes: the work images, the
user's example masks, the output folder (never overwritten without ``overwrite``), the masks
at the images' own size and the contact sheet."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from sadnet_sfm.io.images import mask_path_for, read_image, read_mask
from sadnet_sfm.segment.config import PRODUCTS
from sadnet_sfm.segment.loop import ViewResult
from sadnet_sfm.segment.overlays import contact_sheet


def work_image(path: Path, size: int) -> tuple[np.ndarray, tuple[int, int]]:
    """uint8 (h, w, 3) RGB at long side <= ``size`` and the original (W, H)."""
    rgb = read_image(path)
    h, w = rgb.shape[:2]
    s = min(1.0, size / max(h, w))
    if s < 1.0:
        rgb = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))),
                         interpolation=cv2.INTER_AREA)
    return rgb, (w, h)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """bool mask resized to (W, H) (smooth boundary: bilinear, then > 0.5)."""
    if mask.shape[::-1] == tuple(size):
        return mask
    up = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    return up > 0.5


def check_examples(examples_dir: Path, names: list[str]) -> dict[str, Path]:
    """Example masks named after images: ``{image name: mask path}``.

    Raises:
        FileNotFoundError: the folder does not exist.
        ValueError: it holds no mask, or masks naming images that are not in the image
            folder (all such files are named).
    """
    examples_dir = Path(examples_dir)
    if not examples_dir.is_dir():
        raise FileNotFoundError(f"examples folder {examples_dir} does not exist")
    files = sorted(p for p in examples_dir.rglob("*") if p.is_file()
                   and p.suffix.lower() == ".png")
    if not files:
        raise ValueError(f"examples folder {examples_dir} holds no mask (.png named "
                         "<image name>.png, e.g. IMG_0001.jpg.png)")
    by_colmap = {f"{n}.png": n for n in names}
    by_stem = {str(Path(n).with_suffix(".png")): n for n in names}
    found, unknown = {}, []
    for f in files:
        rel = f.relative_to(examples_dir).as_posix()
        name = by_colmap.get(rel) or by_stem.get(rel)
        if name is None:
            unknown.append(str(f))
        else:
            found[name] = f
    if unknown:
        raise ValueError(f"example masks name images that are not in the image folder: "
                         f"{', '.join(unknown)}; name each mask <image name>.png after an "
                         "image of the folder")
    return found



def check_output(out_dir: Path, names: list[str], overwrite: bool) -> None:
    """Refuse to overwrite earlier masks or products unless ``overwrite``."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"output path {out_dir} exists and is not a folder; choose "
                              "another --out")
    if overwrite or not out_dir.is_dir():
        return
    clash = [p for p in PRODUCTS if (out_dir / p).exists()]
    for n in names:
        try:
            clash.append(mask_path_for(out_dir, n).name)
        except FileNotFoundError:
            pass
        if len(clash) > 3:
            break
    if clash:
        raise FileExistsError(f"output folder {out_dir} already holds masks or products "
                              f"({', '.join(clash[:4])}); pass --overwrite to replace them, "
                              "or choose another --out")


def write_masks(out_dir: Path, names: list[str], results: dict[str, ViewResult],
                rgbs: dict[str, np.ndarray], sizes: dict[str, tuple[int, int]],
                examples: dict[str, Path]) -> None:
    """``out_dir/<name>.png`` (255 = object) at each image's size (an example mask as the
    user drew it) and ``out_dir/overlays.jpg``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for n in names:
        m = resize_mask(results[n].mask, sizes[n])
        if n in examples:
            m = read_mask(examples[n], sizes[n][::-1])
        dst = out_dir / f"{n}.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(m.astype(np.uint8) * 255).save(dst)
    contact_sheet([(n, rgbs[n], results[n].mask) for n in names], out_dir / "overlays.jpg",
                  notes={n: "hull" if results[n].replaced else "" for n in names})
