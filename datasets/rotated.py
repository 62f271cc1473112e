"""Views rotated in the image plane, with masks and reference cameras transformed with them.

Rotating an image by an angle ``a`` about a point is a camera rotation about its optical
axis plus a principal-point change: with ``Rz(a)`` the rotation about the camera z axis,
``R' = Rz R``, ``t' = Rz t``, ``pp' = Rot(a) (pp - c) + c'`` (``c``, ``c'``: the centres of
the old and new canvas), ``fx``/``fy`` swapped for 90 / 270 deg (exact) and kept for other
angles (exact when fx = fy, as on lego), OpenCV distortion: k1, k2 unchanged, the
tangential vector ``(p2, p1)`` rotated by ``Rot(a)``. Angles in degrees, positive =
clockwise on screen (``cv2.ROTATE_90_CLOCKWISE`` is 90). Multiples of 90 deg are exact pixel
permutations (the canvas turns for 90 / 270); other angles keep the canvas, sample the image
bilinearly (corners filled with ``fill``) and the mask by nearest neighbour, so the object
may be cut by the border.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import cv2
import numpy as np

from sadnet_sfm.io.reference import CameraReference, load_reference, save_reference

__all__ = ["rotate_camera", "rotate_image", "rotate_view", "rotated_angles", "rotate_set"]

logger = logging.getLogger("sadnet_sfm")


def _rot2(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    if angle_deg % 90.0 == 0.0:
        c, s = float(round(c)), float(round(s))
    return np.array([[c, -s], [s, c]])


def _new_size(width: int, height: int, angle_deg: float) -> tuple[int, int]:
    quarter = angle_deg % 180.0 == 90.0
    return (height, width) if quarter else (width, height)


def rotate_camera(cam: CameraReference, angle_deg: float) -> CameraReference:
    """The reference camera of the view rotated by ``angle_deg`` about its image centre."""
    rot = _rot2(angle_deg)
    rz = np.eye(3)
    rz[:2, :2] = rot
    w, h = _new_size(cam.width, cam.height, angle_deg)
    K = np.asarray(cam.K, np.float64)
    pp = rot @ (K[:2, 2] - [cam.width / 2.0, cam.height / 2.0]) + [w / 2.0, h / 2.0]
    fx, fy = (K[1, 1], K[0, 0]) if angle_deg % 180.0 == 90.0 else (K[0, 0], K[1, 1])
    K2 = np.array([[fx, 0.0, pp[0]], [0.0, fy, pp[1]], [0.0, 0.0, 1.0]])
    dist = None
    if cam.distortion is not None:
        k1, k2, p1, p2 = (float(v) for v in cam.distortion)
        q2, q1 = rot @ [p2, p1]
        dist = np.array([k1, k2, q1, q2])
    return CameraReference(rz @ cam.R, rz @ cam.t, K2, w, h, dist)


def rotate_image(image: np.ndarray, angle_deg: float, interpolation: int = cv2.INTER_LINEAR,
                 fill: int = 0) -> np.ndarray:
    """``image`` (H, W[, C]) rotated by ``angle_deg`` about its centre (see module doc)."""
    k = angle_deg % 360.0
    if k % 90.0 == 0.0:
        return np.ascontiguousarray(np.rot90(image, -int(k // 90)))
    h, w = image.shape[:2]
    rot = _rot2(angle_deg)
    # pixel centres at integers: u' = Rot (u + 0.5 - c) + c' - 0.5, c = c' = (w / 2, h / 2)
    c = np.array([w / 2.0, h / 2.0])
    M = np.concatenate([rot, (rot @ (0.5 - c) + c - 0.5)[:, None]], axis=1)
    return cv2.warpAffine(image, M, (w, h), flags=interpolation,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=fill)


def rotate_view(image: np.ndarray, mask: np.ndarray, cam: CameraReference, angle_deg: float,
                fill: int = 0) -> tuple[np.ndarray, np.ndarray, CameraReference]:
    """(image, mask bool, camera) of the view rotated by ``angle_deg``."""
    img = rotate_image(image, angle_deg, cv2.INTER_LINEAR, fill)
    m = rotate_image(mask.astype(np.uint8), angle_deg, cv2.INTER_NEAREST, 0).astype(bool)
    return img, m, rotate_camera(cam, angle_deg)


def rotated_angles(names: list[str], every: int = 3, seed: int = 0) -> dict[str, float]:
    """Every ``every``-th image (from the second) gets 90, 180, 270 and an arbitrary angle
    in turn (arbitrary: at least 25 deg from a multiple of 90)."""
    rng = np.random.default_rng(seed)
    out: dict[str, float] = {}
    for k, name in enumerate(names[1::every]):
        if k % 4 < 3:
            out[name] = 90.0 * (k % 4 + 1)
        else:
            a = float(rng.uniform(25.0, 65.0) + 90.0 * rng.integers(4))
            out[name] = round(a, 2)
    return out


def rotate_set(images_dir: str | Path, masks_dir: str | Path, reference: str | Path,
               out_dir: str | Path, every: int = 3, seed: int = 0,
               fill: int = 0) -> dict[str, float]:
    """Write ``out_dir/images``, ``out_dir/masks`` (COLMAP naming), ``out_dir/reference.json``
    and ``out_dir/rotations.json`` with a share of the views rotated (:func:`rotated_angles`);
    unrotated images are copied byte for byte. Returns the angle of each rotated image."""
    images_dir, masks_dir, out = Path(images_dir), Path(masks_dir), Path(out_dir)
    ref = load_reference(reference)
    names = sorted(p.name for p in images_dir.iterdir() if p.is_file())
    matched = ref.match_names(names)
    missing = [n for n in names if n not in matched]
    if missing:
        raise ValueError(f"{reference} has no camera for {missing[:3]}...; pass the reference "
                         f"of {images_dir}")
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    angles = rotated_angles(names, every, seed)
    cams = {}
    for n in names:
        cam = ref.cameras[matched[n]]
        mask_src = masks_dir / f"{n}.png"
        if not mask_src.is_file():
            raise FileNotFoundError(f"no mask {mask_src} for image {n}")
        if n not in angles:
            shutil.copyfile(images_dir / n, out / "images" / n)
            shutil.copyfile(mask_src, out / "masks" / f"{n}.png")
            cams[n] = cam
            continue
        img = cv2.imread(str(images_dir / n), cv2.IMREAD_COLOR)
        mask = cv2.imread(str(mask_src), cv2.IMREAD_GRAYSCALE)
        if img is None or mask is None:
            raise ValueError(f"cannot read {images_dir / n} or {mask_src}")
        img, m, cams[n] = rotate_view(img, mask > 0, cam, angles[n], fill)
        params = [cv2.IMWRITE_JPEG_QUALITY, 97] if n.lower().endswith((".jpg", ".jpeg")) else []
        if not cv2.imwrite(str(out / "images" / n), img, params):
            raise OSError(f"could not write {out / 'images' / n}")
        cv2.imwrite(str(out / "masks" / f"{n}.png"), m.astype(np.uint8) * 255)
    save_reference(cams, out / "reference.json", scene_radius=ref.scene_radius)
    (out / "rotations.json").write_text(json.dumps(angles, indent=2) + "\n")
    logger.info("%d of %d views rotated into %s", len(angles), len(names), out)
    return angles
