"""Camera conventions of the hand-off targets, and their inverses (for round trips).

- COLMAP (our models, 3dgs, openmvs, colmap): world-to-camera ``x_cam = R x_world + t``,
  camera x right, y down, z forward.
- NeRF / instant-ngp ``transforms.json``: ``transform_matrix`` is camera-to-world with
  OpenGL camera axes (x right, y up, z backwards): ``c2w = [R^T diag(1, -1, -1) | -R^T t]``
  (:func:`sadnet_sfm.io.reference.colmap_w2c_to_opengl_c2w`); the world frame is ours.
- nerfstudio ``transforms.json``: the same camera-to-world with the world axes permuted
  as ``ns-process-data`` does (``colmap_to_json``): ``c2w_ns = A c2w``, ``A`` =
  ``applied_transform`` = [[1, 0, 0], [0, 0, 1], [0, -1, 0]] (written in the file), and
  the points of ``sparse_pc.ply`` are ``A x``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sadnet_sfm.io.reference import colmap_w2c_to_opengl_c2w, opengl_c2w_to_colmap_w2c

#: nerfstudio's ``applied_transform`` (3, 4): world (x, y, z) -> (x, z, -y).
NERFSTUDIO_APPLIED_TRANSFORM = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0]]
)


def _h(a: np.ndarray) -> np.ndarray:
    """(3, 4) -> (4, 4) homogeneous."""
    out = np.eye(4)
    out[:3, :4] = a
    return out


def nerf_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) OpenGL camera-to-world of the COLMAP pose (R (3, 3), t (3,))."""
    return colmap_w2c_to_opengl_c2w(R, t)


def nerfstudio_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) nerfstudio camera-to-world (``A @ nerf_c2w``) of the COLMAP pose."""
    return _h(NERFSTUDIO_APPLIED_TRANSFORM) @ nerf_c2w(R, t)


def poses_from_transforms(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """COLMAP world-to-camera poses {file_path: (R, t)} read back from a written
    ``transforms.json``; an ``applied_transform`` (nerfstudio) is undone first."""
    data = json.loads(Path(path).read_text())
    undo = np.eye(4)
    if "applied_transform" in data:
        undo = np.linalg.inv(_h(np.asarray(data["applied_transform"], dtype=np.float64)))
    out = {}
    for frame in data["frames"]:
        c2w = undo @ np.asarray(frame["transform_matrix"], dtype=np.float64)
        out[frame["file_path"]] = opengl_c2w_to_colmap_w2c(c2w)
    return out


def rotation_difference_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (degrees) of ``Ra Rb^T`` (atan2 form, accurate near 0)."""
    M = np.asarray(Ra) @ np.asarray(Rb).T
    c = (np.trace(M) - 1.0) / 2.0
    w = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return float(np.degrees(np.arctan2(0.5 * np.linalg.norm(w), c)))
