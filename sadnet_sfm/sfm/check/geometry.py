"""Epipolar tangency of two silhouettes (frontier points): pure geometry, no database.

An epipolar plane tangent to the object touches it at a *frontier point*, which projects
onto the outline of the silhouette in both images (Cipolla et al. 1995; Sinha & Pollefeys
2010). So the two epipolar lines through e0 tangent to silhouette 0 must be the epipolar
lines through e1 tangent to silhouette 1. For a fundamental matrix F (x1^T F x0 = 0) and
the convex hulls of the two masks:

1. the tangent vertices of each hull are those whose line through the epipole leaves all
   other vertices on one side (a projective test, valid for epipoles at infinity);
2. they are paired by the cyclic order (tangent, interior, tangent) of their lines in the
   pencil through e1, which F preserves; each tangent correspondence p <-> q is scored by
   its symmetric epipolar distance max(d(q, F p), d(p, F^T q)) in pixels (0 for the true F);
3. a tangent whose vertex lies on the image border in either image is not used (the
   silhouette is cut off there). An epipole inside a hull leaves no tangents; that must
   then hold in *both* images (the baseline meets the object), else the pair fails.

A ghost pair (matches on a repeated or symmetric part of the object) gives an F consistent
with the matched part but not with the whole outline. Coordinates: COLMAP pixels (origin
at the top-left pixel's corner), like the F of :mod:`sadnet_sfm.sfm.database`; the hull is
that of the mask's pixel *squares*.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

logger = logging.getLogger("sadnet_sfm")

Pair = tuple[str, str]
Pose = tuple[np.ndarray, np.ndarray]  # cam_from_world (R (3, 3), t (3,))


@dataclass(frozen=True)
class SilhouetteConfig:
    """Options of the epipolar-tangency test.

    Attributes:
        max_error_px: a pair fails when a usable tangent's symmetric epipolar distance
            exceeds this (original-image pixels).
        border_px: hull vertices closer than this to the image border are cut-off
            silhouette, their tangents are not used.
    """

    max_error_px: float = 8.0
    border_px: float = 2.0

    def __post_init__(self) -> None:
        if not self.max_error_px > 0:
            raise ValueError(f"max_error_px must be > 0, got {self.max_error_px}")
        if self.border_px < 0:
            raise ValueError(f"border_px must be >= 0, got {self.border_px}")


@dataclass(frozen=True)
class Outline:
    """Convex hull of a mask's pixel squares, in COLMAP pixel coordinates.

    Attributes:
        vertices: float64 (M, 2) hull vertices (x, y), counter-clockwise in image axes.
        on_border: bool (M,) vertices within ``border_px`` of the image border.
        size: (W, H) of the image.
    """

    vertices: np.ndarray
    on_border: np.ndarray
    size: tuple[int, int]


@dataclass(frozen=True)
class TangencyResult:
    """Outcome of :func:`tangency_errors` for one pair.

    Attributes:
        errors_px: float64 (2,) symmetric epipolar distance of the two tangent
            correspondences (start, end of the pencil interval); NaN where unusable.
        epipole_inside: (image 0, image 1) whether the epipole lies inside the hull.
        consistent: False when the errors exceed the threshold or the epipole is inside
            the hull in only one image; True otherwise (also when nothing was testable).
    """

    errors_px: np.ndarray
    epipole_inside: tuple[bool, bool]
    consistent: bool

    @property
    def max_error_px(self) -> float:
        """Largest usable error (NaN when no tangent was usable)."""
        e = self.errors_px[np.isfinite(self.errors_px)]
        return float(e.max()) if len(e) else float("nan")


def mask_outline(mask: np.ndarray, border_px: float = 2.0,
                 border_rel: float = 0.0) -> Outline | None:
    """Convex hull of the object pixels of ``mask`` (bool (H, W)); None for an empty mask.

    Vertices within max(``border_px``, ``border_rel`` x the image diagonal) of the image
    border are marked ``on_border`` (cut-off silhouette: their tangents are not used).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {mask.shape}")
    h, w = mask.shape
    contours, _ = cv2.findContours(
        mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
    )
    if not contours:
        return None
    centres = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
    # pixel (col, row) covers [col, col+1] x [row, row+1] in COLMAP coordinates
    corners = np.concatenate([centres + d for d in ((0, 0), (1, 0), (0, 1), (1, 1))])
    hull = cv2.convexHull(corners.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    b = max(float(border_px), float(border_rel) * float(np.hypot(w, h)))
    on_border = (
        (hull[:, 0] <= b) | (hull[:, 1] <= b) | (hull[:, 0] >= w - b) | (hull[:, 1] >= h - b)
    )
    return Outline(hull, on_border, (w, h))


def normalised_outline(outline: Outline, camera: pycolmap.Camera) -> Outline:
    """The outline in normalised (undistorted) camera coordinates of ``camera``."""
    xy = np.asarray(camera.cam_from_img(outline.vertices), dtype=np.float64)
    return Outline(xy, outline.on_border, outline.size)


def homogeneous(xy: np.ndarray) -> np.ndarray:
    """Points (N, 2) -> (N, 3) with a trailing 1."""
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def _null_vector(M: np.ndarray) -> np.ndarray:
    """Unit right null vector of a rank-2 (3, 3) matrix."""
    return np.linalg.svd(M)[2][-1]


def _inside_hull(e: np.ndarray, outline: Outline) -> bool:
    """Whether the homogeneous point ``e`` (3,) lies inside the convex hull."""
    if abs(e[2]) < 1e-12 * np.linalg.norm(e):
        return False
    xy = e[:2] / e[2]
    return bool(cv2.pointPolygonTest(outline.vertices.astype(np.float32), tuple(xy), False) >= 0)


def _tangents(e: np.ndarray, outline: Outline) -> tuple[int, int]:
    """Indices of the two hull vertices whose lines through ``e`` are tangent to the hull.

    Vertex i is a tangent vertex when every other vertex lies on one side of the line
    e x v_i: the "+" tangent has them all on its positive side, the "-" tangent on its
    negative side. The test is projective (no angle parametrisation), so it also holds for
    epipoles far away or at infinity. ``e`` (3,) must lie outside the hull.
    """
    v = homogeneous(outline.vertices)
    lines = np.cross(e[None, :] / np.linalg.norm(e), v)  # (M, 3)
    d = (lines @ v.T) / np.maximum(np.linalg.norm(lines[:, :2], axis=1, keepdims=True), 1e-300)
    return int(np.argmax(d.min(axis=1))), int(np.argmin(d.max(axis=1)))


def _orientation(l0: np.ndarray, l1: np.ndarray, l2: np.ndarray, e: np.ndarray) -> float:
    """Sign of the cyclic order of three lines (3,) of the pencil through ``e`` (3,).

    For lines of one pencil, l x m is a multiple of e, and (l x m) . e is the determinant of
    their pencil coordinates; the product over the three pairs does not depend on the
    lines' signs and flips under an orientation-reversing map of the pencil.
    """
    dets = [np.dot(np.cross(a, b), e) for a, b in ((l0, l1), (l1, l2), (l2, l0))]
    return float(np.sign(dets[0] * dets[1] * dets[2]))


def line_distance(lines: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distance in pixels of points (N, 2) to lines (N, 3)."""
    num = np.abs(np.sum(lines * homogeneous(xy), axis=1))
    return num / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-300)


def tangency_errors(
    F: np.ndarray,
    outline0: Outline,
    outline1: Outline,
    max_error_px: float = 8.0,
    px_per_unit: float = 1.0,
) -> TangencyResult:
    """Epipolar-tangency errors of a fundamental matrix (module docstring, steps 1-3).

    Args:
        F: (3, 3) with x1^T F x0 = 0 in the outlines' coordinates (COLMAP pixels, or
            normalised camera coordinates with F = E, see :func:`normalised_outline`).
        outline0, outline1: the two silhouettes' hulls (:func:`mask_outline`).
        max_error_px: threshold on the usable errors for ``consistent``.
        px_per_unit: pixels per unit of the coordinates (1 for pixels, the focal length
            for normalised coordinates); the errors are reported in pixels.
    """
    F = np.asarray(F, dtype=np.float64)
    e0, e1 = _null_vector(F), _null_vector(F.T)
    inside = (_inside_hull(e0, outline0), _inside_hull(e1, outline1))
    nan = np.full(2, np.nan)
    if inside[0] or inside[1]:
        return TangencyResult(nan, inside, inside[0] and inside[1])
    p, q = outline0.vertices, outline1.vertices
    tp, tq = _tangents(e0, outline0), _tangents(e1, outline1)
    # match the tangents by the cyclic order (tangent+, interior, tangent-) in pencil 1
    g0 = homogeneous(p.mean(axis=0, keepdims=True))[0]
    g1 = homogeneous(q.mean(axis=0, keepdims=True))[0]
    t0a, t0b = homogeneous(p[[tp[0]]])[0], homogeneous(p[[tp[1]]])[0]
    t1a, t1b = homogeneous(q[[tq[0]]])[0], homogeneous(q[[tq[1]]])[0]
    o_transfer = _orientation(F @ t0a, F @ g0, F @ t0b, e1)
    o_own = _orientation(*[np.cross(e1, x) for x in (t1a, g1, t1b)], e1)
    i0 = np.array(tp)
    i1 = np.array(tq if o_transfer == o_own else tq[::-1])
    d1 = line_distance(homogeneous(p[i0]) @ F.T, q[i1])  # in image 1: q to F p
    d0 = line_distance(homogeneous(q[i1]) @ F, p[i0])  # in image 0: p to F^T q
    errors = np.maximum(d0, d1) * float(px_per_unit)
    usable = ~(outline0.on_border[i0] | outline1.on_border[i1])
    errors = np.where(usable, errors, np.nan)
    finite = errors[np.isfinite(errors)]
    consistent = bool(np.all(finite <= max_error_px))
    return TangencyResult(errors, inside, consistent)


def filter_two_view_geometries(
    two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry],
    masks: dict[str, np.ndarray],
    conf: SilhouetteConfig = SilhouetteConfig(),
) -> tuple[dict[Pair, pycolmap.TwoViewGeometry], dict[Pair, TangencyResult]]:
    """Drop the verified pairs whose F is inconsistent with the two silhouettes.

    Not used by the pipeline: a pair's F, fitted to part of the object, fails often where
    its matches are right; the model-level check (:mod:`sadnet_sfm.sfm.check.scoring`)
    tests the model's poses instead.

    Args:
        two_view_geometries: verified pairs keyed (name0, name1); their ``F`` maps COLMAP
            coordinates of image name0 to name1.
        masks: bool (H, W) mask per image name at original resolution.

    Returns:
        (kept geometries, per-pair :class:`TangencyResult` of every tested pair).
    """
    outlines: dict[str, Outline | None] = {}
    kept: dict[Pair, pycolmap.TwoViewGeometry] = {}
    results: dict[Pair, TangencyResult] = {}
    for (n0, n1), tvg in two_view_geometries.items():
        for n in (n0, n1):
            if n not in outlines:
                outlines[n] = mask_outline(masks[n], conf.border_px)
        o0, o1 = outlines[n0], outlines[n1]
        F = np.asarray(tvg.F, dtype=np.float64)
        if o0 is None or o1 is None or not np.all(np.isfinite(F)) or np.allclose(F, 0):
            kept[(n0, n1)] = tvg
            continue
        res = tangency_errors(F, o0, o1, conf.max_error_px)
        results[(n0, n1)] = res
        if res.consistent:
            kept[(n0, n1)] = tvg
    logger.info(
        "silhouette tangency: %d / %d verified pairs kept (max error %.1f px)",
        len(kept),
        len(two_view_geometries),
        conf.max_error_px,
    )
    return kept, results


def image_pose(image: pycolmap.Image) -> Pose:
    """cam_from_world (R, t) of a registered image."""
    T = image.cam_from_world()
    M = np.asarray(T.matrix(), dtype=np.float64)
    return M[:, :3], M[:, 3]


def essential_from_poses(pose0: Pose, pose1: Pose) -> np.ndarray:
    """E (3, 3) of two cam_from_world poses (R, t): x1^T E x0 = 0 in normalised coordinates."""
    (R0, t0), (R1, t1) = pose0, pose1
    R = R1 @ R0.T
    t = t1 - R @ t0
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def essential_matrix(image0: pycolmap.Image, image1: pycolmap.Image) -> np.ndarray:
    """E (3, 3) of two registered images (:func:`essential_from_poses`)."""
    return essential_from_poses(image_pose(image0), image_pose(image1))


def reprojection_errors(pose: Pose, camera: pycolmap.Camera, x: np.ndarray,
                        X: np.ndarray) -> np.ndarray:
    """Reprojection errors (N,) of keypoints x (N, 2) (COLMAP pixels) and points X (N, 3)
    under ``pose``: pixels at the mean focal length, inf behind the camera."""
    R, t = pose
    Xc = X @ R.T + t
    z = Xc[:, 2]
    proj = Xc[:, :2] / np.where(z > 1e-12, z, 1.0)[:, None]
    obs = np.asarray(camera.cam_from_img(x), dtype=np.float64)
    err = np.linalg.norm(proj - obs, axis=1) * float(camera.mean_focal_length())
    return np.where(z > 1e-12, err, np.inf)
