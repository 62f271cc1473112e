"""Reference cameras for pose evaluation, in one format.

``reference.json``::

    {"cameras": {NAME: {"R": 3x3, "t": 3, "K": 3x3, "width": W, "height": H,
                        "distortion": [k1, k2, p1, p2]  (optional, OpenCV)}},
     "scene_radius": float (optional),
     "object_mesh": "object.ply" (optional, relative to the json's folder)}

``R, t`` are COLMAP's world-to-camera pose: ``x_cam = R @ x_world + t``, the camera
looks along +z with y down and x right. :func:`load_reference` also reads NeRF /
instant-ngp ``transforms*.json`` files (camera-to-world, OpenGL axes) and COLMAP model
folders, so every evaluation works on the same :class:`Reference`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# OpenGL camera (x right, y up, z backwards) <-> OpenCV/COLMAP camera (x right, y down, z fwd)
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG", ".tif", ".tiff", ".bmp")


@dataclass(frozen=True)
class CameraReference:
    """One reference camera: world-to-camera pose (COLMAP convention) and intrinsics."""

    R: np.ndarray  # float64 (3, 3), world-to-camera rotation
    t: np.ndarray  # float64 (3,), world-to-camera translation
    K: np.ndarray  # float64 (3, 3), pinhole intrinsics in COLMAP's pixel convention (pixel
    #                (col, row) covers [col, col + 1) x [row, row + 1); centred: cx = W / 2)
    width: int
    height: int
    distortion: np.ndarray | None = None  # float64 (4,), OpenCV k1 k2 p1 p2, or None

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,) = -R^T t."""
        return -self.R.T @ self.t

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project world points (N, 3) to pixels (N, 2) (no distortion; COLMAP's +0.5
        pixel origin, i.e. the pixel (col, row) is (floor(x), floor(y)))."""
        cam = np.asarray(points, dtype=np.float64) @ self.R.T + self.t
        uvw = cam @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "R": np.asarray(self.R, dtype=float).tolist(),
            "t": np.asarray(self.t, dtype=float).tolist(),
            "K": np.asarray(self.K, dtype=float).tolist(),
            "width": int(self.width),
            "height": int(self.height),
        }
        if self.distortion is not None:
            out["distortion"] = np.asarray(self.distortion, dtype=float).tolist()
        return out


@dataclass(frozen=True)
class Reference:
    """Reference cameras keyed by image name, plus optional scene radius and object mesh."""

    cameras: dict[str, CameraReference]
    scene_radius: float | None = None
    object_mesh: Path | None = None  # absolute path of the true object surface, if known
    source: Path | None = field(default=None, compare=False)

    @property
    def names(self) -> list[str]:
        return sorted(self.cameras)

    def centers(self, names: list[str] | None = None) -> np.ndarray:
        """Camera centres (N, 3) of ``names`` (default: all, sorted)."""
        names = self.names if names is None else names
        return np.stack([self.cameras[n].center for n in names]) if names else np.zeros((0, 3))

    def radius(self) -> float:
        """``scene_radius`` if given, else the median distance of the camera centres to
        their centroid (the unit of the relative centre errors)."""
        if self.scene_radius is not None:
            return float(self.scene_radius)
        c = self.centers()
        if len(c) < 2:
            raise ValueError(
                f"reference {self.source} has {len(c)} camera(s): cannot derive a scene "
                "radius; give 'scene_radius' in the reference json"
            )
        return float(np.median(np.linalg.norm(c - c.mean(axis=0), axis=1)))

    def match_names(self, names: list[str]) -> dict[str, str]:
        """Map estimated image names to reference names: exact name first, else by file
        stem (``r_0.png`` <-> ``r_0``; ``images/0001.jpg`` <-> ``0001.jpg``)."""
        by_stem: dict[str, str] = {}
        for ref_name in self.cameras:
            by_stem.setdefault(_stem(ref_name), ref_name)
        out: dict[str, str] = {}
        for name in names:
            if name in self.cameras:
                out[name] = name
            elif _stem(name) in by_stem:
                out[name] = by_stem[_stem(name)]
        return out


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation matrix closest to ``R`` (3, 3) (SVD projection onto SO(3)); reference
    files often store rotations rounded to float32."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _stem(name: str) -> str:
    base = Path(name).name
    for ext in _IMAGE_EXTS:
        if base.endswith(ext):
            return base[: -len(ext)]
    return base


def opengl_c2w_to_colmap_w2c(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NeRF/instant-ngp camera-to-world (4, 4) or (3, 4) with OpenGL axes -> COLMAP
    world-to-camera ``(R (3, 3), t (3,))`` (the rotation is re-orthonormalised; a scaled
    camera-to-world rotation, as some tools write, is not supported)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape not in ((4, 4), (3, 4)):
        raise ValueError(f"camera-to-world matrix must be (4, 4) or (3, 4), got {c2w.shape}")
    rot_c2w = nearest_rotation(c2w[:3, :3]) @ _GL_TO_CV
    center = c2w[:3, 3]
    R = rot_c2w.T
    return R, -R @ center


def colmap_w2c_to_opengl_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opengl_c2w_to_colmap_w2c`: (4, 4) camera-to-world, OpenGL axes."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ _GL_TO_CV
    c2w[:3, 3] = -R.T @ t
    return c2w


def save_reference(
    cameras: dict[str, CameraReference],
    path: str | Path,
    scene_radius: float | None = None,
    object_mesh: str | None = None,
) -> Path:
    """Write ``reference.json`` (format in the module docstring); returns its path."""
    path = Path(path)
    data: dict[str, Any] = {"cameras": {n: c.to_json() for n, c in sorted(cameras.items())}}
    if scene_radius is not None:
        data["scene_radius"] = float(scene_radius)
    if object_mesh is not None:
        data["object_mesh"] = str(object_mesh)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")
    return path


def load_reference(path: str | Path) -> Reference:
    """Load reference cameras from (a) our ``reference.json``, (b) a NeRF / instant-ngp
    ``transforms*.json`` (only frames whose image file exists; names are the image file
    names, e.g. ``0001.jpg`` / ``r_0.png``), or (c) a COLMAP model folder.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not one of the formats above (the message names it).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"reference {path} does not exist")
    if path.is_dir():
        if (path / "reference.json").is_file():
            return load_reference(path / "reference.json")
        return _load_colmap(path)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"reference {path} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"reference {path}: expected a JSON object at the top level")
    if "cameras" in data:
        return _load_ours(path, data)
    if "frames" in data:
        return _load_transforms(path, data)
    raise ValueError(
        f"reference {path} has neither 'cameras' (reference.json) nor 'frames' "
        "(NeRF/instant-ngp transforms.json); give one of these or a COLMAP model folder"
    )


def _array(value: Any, shape: tuple[int, ...], what: str, path: Path) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"reference {path}: {what} must have shape {shape}, got {arr.shape}")
    return arr


def _load_ours(path: Path, data: dict[str, Any]) -> Reference:
    cams: dict[str, CameraReference] = {}
    for name, c in data["cameras"].items():
        missing = {"R", "t", "K", "width", "height"} - set(c)
        if missing:
            raise ValueError(f"reference {path}: camera {name!r} lacks {sorted(missing)}")
        dist = c.get("distortion")
        cams[name] = CameraReference(
            R=nearest_rotation(_array(c["R"], (3, 3), f"camera {name!r} R", path)),
            t=_array(c["t"], (3,), f"camera {name!r} t", path),
            K=_array(c["K"], (3, 3), f"camera {name!r} K", path),
            width=int(c["width"]),
            height=int(c["height"]),
            distortion=None if dist is None else _array(dist, (4,), "distortion", path),
        )
    mesh = data.get("object_mesh")
    mesh_path = None
    if mesh is not None:
        mesh_path = (path.parent / mesh).resolve()
        if not mesh_path.is_file():
            raise FileNotFoundError(f"reference {path} names object mesh {mesh_path}, which "
                                    "does not exist")
    radius = data.get("scene_radius")
    return Reference(cams, None if radius is None else float(radius), mesh_path, path)


def _find_image(root: Path, file_path: str) -> Path | None:
    cand = (root / file_path).resolve()
    if cand.is_file():
        return cand
    for ext in (".png", ".jpg", ".jpeg", ".JPG", ".PNG"):
        c = cand.with_name(cand.name + ext)
        if c.is_file():
            return c
    return None


def _load_transforms(path: Path, data: dict[str, Any]) -> Reference:
    from PIL import Image

    cams: dict[str, CameraReference] = {}
    for i, frame in enumerate(data["frames"]):
        if "file_path" not in frame or "transform_matrix" not in frame:
            raise ValueError(f"reference {path}: frame {i} lacks file_path/transform_matrix")
        image_path = _find_image(path.parent, frame["file_path"])
        if image_path is None:
            continue  # listed but not shipped (e.g. lego's odd frames, fox's 17 extra)
        meta = {**data, **frame}  # instant-ngp allows per-frame intrinsics
        if "w" in meta and "h" in meta:
            width, height = int(meta["w"]), int(meta["h"])
        else:
            with Image.open(image_path) as img:
                width, height = img.size
        if "fl_x" in meta:
            fx = float(meta["fl_x"])
            fy = float(meta.get("fl_y", fx))
        elif "camera_angle_x" in meta:
            fx = fy = 0.5 * width / math.tan(0.5 * float(meta["camera_angle_x"]))
        else:
            raise ValueError(f"reference {path}: no focal length (fl_x or camera_angle_x)")
        cx = float(meta.get("cx", width / 2.0))
        cy = float(meta.get("cy", height / 2.0))
        dist = None
        if any(k in meta for k in ("k1", "k2", "p1", "p2")):
            dist = np.array([float(meta.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")])
        R, t = opengl_c2w_to_colmap_w2c(np.asarray(frame["transform_matrix"]))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cams[image_path.name] = CameraReference(R, t, K, width, height, dist)
    if not cams:
        raise ValueError(f"reference {path}: none of the {len(data['frames'])} frames' image "
                         "files exist next to it")
    return Reference(cams, None, None, path)


def _load_colmap(path: Path) -> Reference:
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises a generic error for a bad folder
        raise ValueError(f"reference {path} is not a COLMAP model folder (cameras/images/"
                         f"points3D .bin or .txt) nor holds reference.json: {exc}") from exc
    cams: dict[str, CameraReference] = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        cam = rec.cameras[image.camera_id]
        cams[image.name] = CameraReference(
            R=np.asarray(pose.rotation.matrix(), dtype=np.float64),
            t=np.asarray(pose.translation, dtype=np.float64),
            K=np.asarray(cam.calibration_matrix(), dtype=np.float64),
            width=int(cam.width),
            height=int(cam.height),
        )
    if not cams:
        raise ValueError(f"reference {path}: COLMAP model has no registered images")
    return Reference(cams, None, None, path)
