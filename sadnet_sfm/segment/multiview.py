"""Multi-view consistency: fixation point, voxel visual hull with a vote, re-projection.

After Campbell et al., "Automatic object segmentation from calibrated images" (CVMP 2011):
the object of an object-centric capture is where the cameras look, the point nearest
every optical axis (the "center of attention" of instant-ngp's ``colmap2nerf.py``). A
voxel grid around it is carved by the per-view masks with a vote (a voxel stays when the
masks of at least 1 - ``tolerance`` of the views that see it contain it, so a minority of wrong
masks cannot remove the object nor add the background). The sparse points of the quick
reconstruction carve free space: the ray from a camera to a point it observes crosses
empty space, so voxels crossed by several such rays are removed (the background left
around the object by the vote's tolerance, where the background has texture). The hull is
projected back into every view as the prior of the refinement.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import cv2
import numpy as np
from scipy import ndimage

from sadnet_sfm.segment.cameras import ViewCamera

logger = logging.getLogger("sadnet_sfm")

V = TypeVar("V")


@dataclass(frozen=True)
class HullConfig:
    """Options of :func:`visual_hull`.

    Attributes:
        resolution: voxels along the longest side of the fine grid.
        coarse_resolution: voxels along a side of the first, coarse grid (the cube around
            the fixation point that no camera enters), which bounds the fine grid.
        tolerance: share of the views that see a voxel whose masks may leave it out
            (0 = the plain visual hull; a larger share resists wrong masks but keeps more
            background voxels next to the object).
        min_views: a voxel seen by fewer views is empty.
        padding: the fine grid is the coarse hull's box grown by this share per side.
        max_free_rays: a fine voxel crossed by this many camera-to-point rays (of the
            sparse points, :func:`free_space`) is empty; 0 = no free-space carving.
        free_margin: the rays stop this many voxels before their point.
    """

    resolution: int = 128
    coarse_resolution: int = 48
    tolerance: float = 0.25
    min_views: int = 3
    padding: float = 0.1
    max_free_rays: int = 2
    free_margin: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.tolerance < 1.0:
            raise ValueError(f"HullConfig.tolerance must be in [0, 1), got {self.tolerance}")
        if self.max_free_rays < 0 or self.free_margin < 0:
            raise ValueError(f"HullConfig: max_free_rays and free_margin must be >= 0, "
                             f"got {self}")
        if self.resolution < 8 or self.coarse_resolution < 8 or self.min_views < 1:
            raise ValueError(f"HullConfig: resolutions must be >= 8 and min_views >= 1, "
                             f"got {self}")


@dataclass
class Fixation:
    """The point nearest every optical axis and how well the axes pin it down."""

    point: np.ndarray  # (3,)
    conditioning: float  # smallest eigenvalue of mean(I - d d^T): 0 = all axes parallel
    in_front: float  # share of the cameras that have the point in front of them
    min_distance: float  # distance of the nearest camera centre to the point
    spread: float  # median distance of the camera centres to their mean / min_distance


def fixation_point(cameras: dict[str, ViewCamera]) -> Fixation:
    """Least-squares point nearest all optical axes (camera centre + s * axis)."""
    if len(cameras) < 2:
        raise ValueError(f"the fixation point needs >= 2 cameras, got {len(cameras)}")
    A = np.zeros((3, 3))
    b = np.zeros(3)
    centres = []
    for cam in cameras.values():
        d, c = cam.axis, cam.center
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
        centres.append(c)
    n = len(cameras)
    eig = np.linalg.eigvalsh(A / n)
    point = np.linalg.lstsq(A, b, rcond=None)[0]
    centres = np.asarray(centres)
    depths = np.array([(cam.R @ point + cam.t)[2] for cam in cameras.values()])
    dist = np.linalg.norm(centres - point, axis=1)
    spread = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    return Fixation(point, float(eig[0]), float(np.mean(depths > 0)), float(dist.min()),
                    spread / max(float(dist.min()), 1e-12))


@dataclass
class VoxelHull:
    """Occupied voxels of a regular grid: ``occupied`` bool (X, Y, Z), voxel (i, j, k) has
    centre ``origin + (i, j, k) * voxel_size``."""

    occupied: np.ndarray
    origin: np.ndarray  # (3,)
    voxel_size: float

    def centres(self, only_surface: bool = True) -> np.ndarray:
        """(N, 3) centres of the occupied voxels (only those with an empty 6-neighbour)."""
        occ = self.occupied
        if only_surface:
            occ = occ & ~ndimage.binary_erosion(occ, border_value=0)
        return self.origin + np.argwhere(occ) * self.voxel_size

    @property
    def num_occupied(self) -> int:
        return int(self.occupied.sum())


def carve_votes(points: np.ndarray, views: Sequence[V],
                lookup: Callable[[V, np.ndarray], tuple[np.ndarray, np.ndarray]],
                budget: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """int32 (N,) twice: per world point (N, 3) how many ``views`` see it and how many of
    those leave it out of their mask: ``lookup(view, pts)`` gives bool (n,) twice, (the
    point projects into the view's image, it falls outside the view's mask there). A
    point that projects outside an image is no evidence either way in that view.

    With ``budget``, points left out by more than ``budget`` views are not looked up in
    the later views (a vote that allows at most ``budget`` misses drops them anyway).
    Shared by this module's hull and :mod:`sadnet_sfm.handoff.mesh`.
    """
    seen = np.zeros(len(points), np.int32)
    misses = np.zeros(len(points), np.int32)
    alive = np.arange(len(points))
    for view in views:
        inside, miss = lookup(view, points[alive])
        seen[alive] += inside
        misses[alive] += miss
        if budget is not None:
            alive = alive[misses[alive] <= budget]
    return seen, misses


def vote_keeps(seen: np.ndarray, misses: np.ndarray, tolerance: float, min_views: int
               ) -> np.ndarray:
    """bool: the points the vote keeps (seen by ``min_views``, left out by at most
    ``tolerance`` of the views that see them)."""
    return (seen >= min_views) & (misses <= np.floor(tolerance * seen + 1e-9))


def _votes(points: np.ndarray, radius: float, cameras: dict[str, ViewCamera],
           dist: dict[str, np.ndarray], scales: dict[str, float]
           ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`carve_votes` of voxels (centres (N, 3), half side ``radius``).

    A voxel counts as inside a view's mask when the disc of its projected half side meets the
    mask (``dist``: per view, the distance of each pixel to the nearest mask pixel), so
    that parts thinner than a voxel are kept.
    """
    def lookup(name: str, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam = cameras[name]
        uv, depth = cam.project(pts)
        s = scales[name]
        d = dist[name]
        h, w = d.shape
        ok = np.isfinite(uv).all(axis=1)
        col = np.full(len(uv), -1, np.int64)
        row = np.full(len(uv), -1, np.int64)
        col[ok] = np.floor((uv[ok, 0] + 0.5) * s).astype(np.int64)
        row[ok] = np.floor((uv[ok, 1] + 0.5) * s).astype(np.int64)
        inside = ok & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        r_px = radius * float(cam.camera.mean_focal_length()) * s / np.maximum(depth, 1e-9)
        miss = np.zeros(len(uv), bool)
        miss[inside] = d[row[inside], col[inside]] > r_px[inside]
        return inside, miss

    return carve_votes(points, list(cameras), lookup)


def _distance_maps(masks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per mask: float32 distance (px) of each pixel to the nearest mask pixel."""
    out = {}
    for name, m in masks.items():
        if m.any():
            out[name] = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 3)
        else:
            out[name] = np.full(m.shape, np.inf, np.float32)
    return out


def _grid(lo: np.ndarray, hi: np.ndarray, resolution: int) -> tuple[np.ndarray, float, tuple]:
    size = float(np.max(hi - lo)) / resolution
    shape = tuple(int(v) for v in np.maximum(np.ceil((hi - lo) / size), 1))
    origin = lo + 0.5 * size
    return origin, size, shape


def _points(origin: np.ndarray, size: float, shape: tuple) -> np.ndarray:
    idx = np.indices(shape).reshape(3, -1).T
    return origin + idx * size


def free_space(points: np.ndarray, observed: dict[str, np.ndarray],
               cameras: dict[str, ViewCamera], origin: np.ndarray, size: float,
               shape: tuple[int, ...], margin: float = 2.0) -> np.ndarray:
    """int32 ``shape``: per voxel of the grid (centre of voxel (i, j, k) at ``origin + (i,
    j, k) * size``), how many rays from a camera centre to a point it observes
    (``points`` (P, 3), ``observed``: per view the indices of its points) cross it; each
    ray stops ``margin`` voxels before its point and counts once per voxel."""
    counts = np.zeros(int(np.prod(shape)), np.int64)
    lo = np.asarray(origin, np.float64) - 0.5 * size
    hi = lo + np.asarray(shape) * size
    step = 0.5 * size
    for name, cam in cameras.items():
        idx = observed.get(name)
        if idx is None or len(idx) == 0:
            continue
        c = cam.center
        d = points[idx] - c
        length = np.linalg.norm(d, axis=1)
        d = d / np.maximum(length, 1e-12)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - c) / d, (hi - c) / d
            t_in = np.nanmax(np.minimum(t1, t2), axis=1)
            t_out = np.nanmin(np.maximum(t1, t2), axis=1)
        t_in = np.maximum(t_in, 0.0)
        t_out = np.minimum(t_out, length - margin * size)
        ok = t_out > t_in
        if not ok.any():
            continue
        d, t_in, t_out = d[ok], t_in[ok], t_out[ok]
        steps = np.ceil((t_out - t_in) / step).astype(np.int64) + 1
        ray = np.repeat(np.arange(len(steps)), steps)
        k = np.arange(int(steps.sum())) - np.repeat(np.cumsum(steps) - steps, steps)
        t = np.minimum(t_in[ray] + k * step, t_out[ray])
        vox = np.floor((c + d[ray] * t[:, None] - lo) / size).astype(np.int64)
        good = np.all((vox >= 0) & (vox < np.asarray(shape)), axis=1)
        flat = np.ravel_multi_index(tuple(vox[good].T), shape)
        key = np.unique(ray[good] * counts.size + flat)
        counts += np.bincount(key % counts.size, minlength=counts.size)
    return counts.reshape(shape).astype(np.int32)


def visual_hull(cameras: dict[str, ViewCamera], masks: dict[str, np.ndarray],
                fixation: Fixation, conf: HullConfig | None = None,
                image_sizes: dict[str, tuple[int, int]] | None = None,
                points: np.ndarray | None = None,
                observed: dict[str, np.ndarray] | None = None) -> VoxelHull:
    """Voxel visual hull of ``masks`` (bool, any size: each is scaled to its image's
    (W, H) in ``image_sizes``, default the camera's) with the tolerance of ``conf``.

    The coarse grid is the cube around the fixation point of half side the nearest
    camera's distance; the fine grid covers the coarse hull's bounding box. With the
    sparse ``points`` (P, 3) and which views observe them (``observed``), the fine voxels
    crossed by ``conf.max_free_rays`` camera-to-point rays are empty (:func:`free_space`).
    """
    conf = conf or HullConfig()
    return visual_hulls(cameras, masks, fixation, (conf.tolerance,), conf, image_sizes,
                        points, observed)[conf.tolerance]


def _object_component(occ: np.ndarray, fixation: Fixation, origin: np.ndarray,
                      size: float) -> np.ndarray:
    """The component of the coarse hull that holds (or is nearest to) the fixation point;
    a large component elsewhere wins over a speck there."""
    labels, num = ndimage.label(occ)
    if num <= 1:
        return occ
    idx = np.argwhere(occ)
    fix_idx = (fixation.point - origin) / size
    nearest = idx[np.argmin(np.linalg.norm(idx - fix_idx, axis=1))]
    sizes = ndimage.sum(occ, labels, range(1, num + 1))
    lab = labels[tuple(nearest)]
    big = int(np.argmax(sizes)) + 1
    keep_label = lab if sizes[lab - 1] >= 0.2 * sizes[big - 1] else big
    return labels == keep_label


def visual_hulls(cameras: dict[str, ViewCamera], masks: dict[str, np.ndarray],
                 fixation: Fixation, tolerances: tuple[float, ...],
                 conf: HullConfig | None = None,
                 image_sizes: dict[str, tuple[int, int]] | None = None,
                 points: np.ndarray | None = None,
                 observed: dict[str, np.ndarray] | None = None) -> dict[float, VoxelHull]:
    """:func:`visual_hull` for several tolerances at the cost of about one: the votes are
    counted once on the coarse grid and once on one fine grid covering every tolerance's
    coarse hull (``conf.tolerance`` is not used). Returns ``{tolerance: hull}`` (an empty
    hull has one empty voxel)."""
    conf = conf or HullConfig()
    if not tolerances or not all(0.0 <= t < 1.0 for t in tolerances):
        raise ValueError(f"tolerances must be in [0, 1), got {tolerances}")
    names = [n for n in cameras if n in masks]
    cams = {n: cameras[n] for n in names}
    scales = {}
    for n in names:
        w = image_sizes[n][0] if image_sizes else cameras[n].camera.width
        scales[n] = masks[n].shape[1] / float(w)
    half = fixation.min_distance
    lo, hi = fixation.point - half, fixation.point + half
    origin, size, shape = _grid(lo, hi, conf.coarse_resolution)
    dist = _distance_maps({n: masks[n] for n in names})
    seen, misses = _votes(_points(origin, size, shape), 0.5 * size, cams, dist, scales)
    out: dict[float, VoxelHull] = {}
    coarse: dict[float, np.ndarray] = {}
    for tol in tolerances:
        keep = vote_keeps(seen, misses, tol, conf.min_views)
        if not keep.any():
            out[tol] = VoxelHull(np.zeros((1, 1, 1), bool), fixation.point.copy(), size)
            continue
        coarse[tol] = _object_component(keep.reshape(shape), fixation, origin, size)
    if not coarse:
        return out
    idx = np.argwhere(np.logical_or.reduce(list(coarse.values())))
    lo = origin + (idx.min(0) - 0.5) * size
    hi = origin + (idx.max(0) + 0.5) * size
    pad = conf.padding * (hi - lo) + size
    coarse_origin, coarse_size, coarse_shape = origin, size, shape
    grown = {t: ndimage.binary_dilation(c, iterations=2) for t, c in coarse.items()}
    origin, size, shape = _grid(lo - pad, hi + pad, conf.resolution)
    pts = _points(origin, size, shape)
    # only the fine voxels whose coarse voxel (grown by two) is occupied are carved
    cidx = np.floor((pts - coarse_origin) / coarse_size + 0.5).astype(np.int64)
    valid = np.all((cidx >= 0) & (cidx < np.array(coarse_shape)), axis=1)
    cand_of = {}
    for t, g in grown.items():
        c = np.zeros(len(pts), bool)
        c[valid] = g[tuple(cidx[valid].T)]
        cand_of[t] = c
    cand = np.logical_or.reduce(list(cand_of.values()))
    fine_seen = np.zeros(len(pts), np.int32)
    fine_misses = np.zeros(len(pts), np.int32)
    fine_seen[cand], fine_misses[cand] = _votes(pts[cand], 0.5 * size, cams, dist, scales)
    free = None
    if conf.max_free_rays > 0 and points is not None and observed and len(points):
        rays = free_space(points, observed, cams, origin, size, shape, conf.free_margin)
        free = rays < conf.max_free_rays
    for t in coarse:
        occ = (cand_of[t] & vote_keeps(fine_seen, fine_misses, t, conf.min_views)).reshape(shape)
        if free is not None:
            occ &= free
        labels, num = ndimage.label(occ)
        if num > 1:
            sizes = ndimage.sum(occ, labels, range(1, num + 1))
            occ = labels == (int(np.argmax(sizes)) + 1)
        out[t] = VoxelHull(occ, origin, size)
    return {t: out[t] for t in tolerances}


def project_hull(hull: VoxelHull, cam: ViewCamera, shape: tuple[int, int],
                 scale: float) -> np.ndarray:
    """bool ``shape`` (H, W): the silhouette of ``hull`` in a view, at ``scale`` x the
    camera's pixels (voxels drawn as discs of their projected size, holes filled)."""
    out = np.zeros(shape, bool)
    pts = hull.centres(only_surface=True)
    if len(pts) == 0:
        return out
    uv, depth = cam.project(pts)
    ok = np.isfinite(uv).all(axis=1) & (depth > 0)
    if not ok.any():
        return out
    # drawn k times finer and averaged down, so that the boundary is sub-pixel exact
    # even where a voxel projects to about a pixel
    half = 0.5 * hull.voxel_size * float(cam.camera.mean_focal_length()) * scale / depth[ok]
    k = int(np.clip(np.ceil(2.0 / max(float(np.median(half)), 1e-6)), 1, 4))
    uv = (uv[ok] + 0.5) * scale * k
    # disc radii in classes ~9% apart (one dilation per class), at most the image's side
    r = np.clip(half * k, 1.0, float(k * max(shape)))
    r_px = np.where(r > 8, np.exp(np.round(np.log(r) * 8) / 8), np.round(r))
    r_px = np.maximum(np.round(r_px), 1).astype(np.int64)
    pad = int(min(r_px.max(), k * max(shape)))
    h, w = shape[0] * k, shape[1] * k
    col = np.floor(uv[:, 0]).astype(np.int64) + pad
    row = np.floor(uv[:, 1]).astype(np.int64) + pad
    inside = (col >= 0) & (col < w + 2 * pad) & (row >= 0) & (row < h + 2 * pad)
    canvas = np.zeros((h + 2 * pad, w + 2 * pad), np.uint8)
    for r in np.unique(r_px[inside]):  # by radius class: near voxels get larger discs
        sel = inside & (r_px == r)
        layer = np.zeros_like(canvas)
        layer[row[sel], col[sel]] = 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(r) + 1, 2 * int(r) + 1))
        canvas |= cv2.dilate(layer, disc)
    canvas = ndimage.binary_fill_holes(canvas)[pad:pad + h, pad:pad + w]
    if k > 1:
        small = cv2.resize(canvas.astype(np.float32), (shape[1], shape[0]),
                           interpolation=cv2.INTER_AREA)
        return small >= 0.5
    return canvas.copy()
