"""Silhouette consistency of two-view geometries (epipolar tangency, frontier points).

An epipolar plane that is tangent to the object touches it at a *frontier point*, which
projects onto the outline of the silhouette in both images (Cipolla et al. 1995; Sinha &
Pollefeys, "Camera network calibration and synchronization from silhouettes", 2010). So
the two epipolar lines through the epipole e0 that are tangent to silhouette 0 must be
the epipolar lines (through e1) that are tangent to silhouette 1: the pencil of epipolar
planes meets the object in one interval, seen the same from both cameras.

For a fundamental matrix F (x1^T F x0 = 0) and the convex hulls of the two masks:

1. the two hull vertices of each silhouette whose lines through the epipole leave all
   other vertices on one side are the tangent vertices (a projective test, valid for
   epipoles far away or at infinity, where an angle parametrisation of the pencil is
   badly conditioned);
2. they are paired by the cyclic order (tangent, interior, tangent) of their lines in
   the pencil through e1 (silhouette 0 transferred through F: lines F p), which F must
   preserve; each of the two tangent correspondences (p_a <-> q_a, p_b <-> q_b) is scored
   with its symmetric epipolar distance in pixels,
   max(d(q, F p), d(p, F^T q)) — like a point match, it is 0 for the true F;
3. a tangent whose vertex lies on the image border in either image is not used (the
   silhouette is cut off there). When the epipole lies inside the hull of a silhouette
   every epipolar plane meets the object and there are no tangents; this must then hold
   in *both* images (the baseline meets the object's hull), else the pair fails.

A ghost pair (matches on a repeated or symmetric part of the object, e.g. the two tracks
of the lego bulldozer) yields an F that is consistent with the matched part but not with
the whole outline, so its tangents usually disagree by many pixels; views whose outline is
itself symmetric (lego from straight above: the rectangular base plate) cannot tell.

Two uses:

- pair level (:func:`filter_two_view_geometries`): the F of each verified pair. With the
  true F the errors stay below 1.3 px on all 1225 lego pairs. On the 411 lego pairs verified
  by our MAGSAC++ F (8 px): 142 of 200 ghost pairs (relative rotation > 30 deg off) fail,
  7 of 157 pairs within 5 deg, and 44 of the 54 pairs 5-30 deg off, many of which have
  right *matches* (median ~1 px from the true epipolar line) and an F fitted to a small
  part of the object. Pairs within 5 deg leave 17 views disconnected from the other 33,
  and mapping after this filter registers 47/50 with 20 still mirrored. So the pipeline
  does not use this filter;
- model level (:func:`map_with_silhouette_check`, used by the pipeline): the relative
  pose of *every* pair of registered cameras, matched or not, from the model. A camera
  placed on the mirrored side of a symmetric object is inconsistent with nearly all
  cameras of the other side (lego: 99.6% of the cross pairs fail at 10 px, 8% of the
  same-side pairs), which splits the model into a consistent group and misplaced cameras;
  the verified pairs that the model explains between the two are the ghost pairs that put
  them there.

Not every misplacement shows in the silhouettes (fox's near-duplicate views placed 52 deg
off by GLOMAP agree with 0.54 / 0.56 of the others); :func:`pair_support` checks each
camera against its own verified pairs' 2D-3D correspondences instead, and the global
mapper's model gets that check last (``ModelCheckConfig.recheck_support``).

Coordinates: COLMAP pixel coordinates (origin at the top-left pixel's corner), like the F
of :mod:`sadnet_sfm.sfm.database`; the hull is that of the mask's pixel *squares*.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from sadnet_sfm.sfm.mapping import write_models

logger = logging.getLogger("sadnet_sfm")

Pair = tuple[str, str]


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


def mask_outline(mask: np.ndarray, border_px: float = 2.0) -> Outline | None:
    """Convex hull of the object pixels of ``mask`` (bool (H, W)); None for an empty mask."""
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
    b = float(border_px)
    on_border = (
        (hull[:, 0] <= b) | (hull[:, 1] <= b) | (hull[:, 0] >= w - b) | (hull[:, 1] >= h - b)
    )
    return Outline(hull, on_border, (w, h))


def normalised_outline(outline: Outline, camera: pycolmap.Camera) -> Outline:
    """The outline in normalised (undistorted) camera coordinates of ``camera``."""
    xy = np.asarray(camera.cam_from_img(outline.vertices), dtype=np.float64)
    return Outline(xy, outline.on_border, outline.size)


def _homog(xy: np.ndarray) -> np.ndarray:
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
    v = _homog(outline.vertices)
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


def _line_distance(lines: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distance in pixels of points (N, 2) to lines (N, 3)."""
    num = np.abs(np.sum(lines * _homog(xy), axis=1))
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
    g0, g1 = _homog(p.mean(axis=0, keepdims=True))[0], _homog(q.mean(axis=0, keepdims=True))[0]
    o_transfer = _orientation(F @ _homog(p[[tp[0]]])[0], F @ g0, F @ _homog(p[[tp[1]]])[0], e1)
    o_own = _orientation(*[np.cross(e1, x) for x in (_homog(q[[tq[0]]])[0], g1,
                                                     _homog(q[[tq[1]]])[0])], e1)
    i0 = np.array(tp)
    i1 = np.array(tq if o_transfer == o_own else tq[::-1])
    d1 = _line_distance(_homog(p[i0]) @ F.T, q[i1])  # in image 1: q to F p
    d0 = _line_distance(_homog(q[i1]) @ F, p[i0])  # in image 0: p to F^T q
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


# ---------------------------------------------------------------------------------------
# Model level: every pair of registered cameras, registered or matched or not.


@dataclass(frozen=True)
class ModelCheckConfig:
    """Options of the model-level silhouette check (:func:`map_with_silhouette_check`).

    Attributes:
        max_error_px: tangency threshold for a pair of registered cameras (pixels), at
            least ``max_error_rel`` times the images' diagonal. Mask outlines are less
            exact on large images: on fox (1080 x 1920, segmented masks) right cameras
            agree with only 33-58% of the others at 10 px (camera 0097 then looks
            misplaced), 57% and more at 22 px (1% of the diagonal); lego's 800 x 800
            renders give 11 px.
        max_error_rel: see ``max_error_px``.
        border_px: see :class:`SilhouetteConfig`.
        min_agreement: a camera belongs to the consistent group when it is consistent with
            at least this share of the group's other members, else it is *misplaced*. On
            lego a camera placed on the mirrored side agrees with 0-25% of the group (views
            from straight above, whose silhouettes are symmetric, with both sides), a right
            one with 97-100%.
        max_rounds: re-mapping rounds at most.
        support_px: a verified pair between the group and a misplaced camera *supports*
            the wrong placement when at least ``support_fraction`` of its inliers lie
            within this distance of the model's epipolar lines; such pairs are deleted
            before re-mapping.
        support_fraction: see ``support_px``.
        protect_consistent: never delete a pair whose own F passes the pair-level
            tangency test (:func:`tangency_errors` with ``pair_max_error_px``): on lego the
            true pairs of a camera on a symmetric view would otherwise be deleted with the
            ghost pairs of the cameras it is matched to.
        pair_max_error_px: see ``protect_consistent``.
        warm_start_max_fraction: incremental mapper: a re-mapping round whose misplaced
            cameras are at most this share of the registered ones starts from the previous
            model without them (the consistent group keeps its poses and points) and only
            registers the rest, instead of mapping from scratch. < 0: never. Fox (1 of
            50 misplaced, round rejected): 1.2 s instead of ~16 s. Warm starts of lego's
            big rounds (23 and 13 of 50 misplaced) cost 25-30 s less but left a camera on
            a symmetric view flipped by 180 deg (undetectable by the check) in one of two
            runs and rotation max 2.2 deg in the other, hence the default.
        resection_max_error_px: registering the images left out of a checked model
            (:func:`resect_image`): RANSAC threshold of the absolute pose and the
            reprojection error under which a 2D-3D correspondence fits a pose (pixels).
        resection_min_inliers: a pose hypothesis needs this many inliers (the mapper's
            ``abs_pose_min_num_inliers``).
        resection_max_hypotheses: pose hypotheses tried per image (each from the
            correspondences the earlier ones left).
        pair_min_correspondences: a pair is judged by an accepted pose only with this many
            2D-3D correspondences.
        pair_agree_fraction: a pair agrees with the accepted pose when at least this share
            of its correspondences fit it, and contradicts it when under
            ``support_fraction`` fit.
        retries: a pair-deletion round whose model is no better is mapped again this many
            times (another random seed) before its pairs are written back.
        warm_start_restore: also warm-start the round that re-maps with the pairs chosen
            for the images left out (:func:`_register_remaining`). Lego: 1.7 s instead of ~9 s, but
            rotation median / max 0.235 / 1.12 deg (2 identical runs) against 0.31 / 0.99 cold.
        insert_resected: images placed by resection are first inserted at those poses
            and the model re-triangulated (:func:`_insert_and_check`); the mapper runs
            only when that does not help. Re-mapping let the mapper register them again
            through the ghost tracks (lego: 2 cameras left mirrored after both retries).
        place_clusters: a round with more misplaced cameras than
            ``warm_start_max_fraction`` first maps the images outside the consistent group
            alone and places each such sub-model into the model as a whole
            (:func:`place_cluster`, :func:`_place_clusters`) before deleting pairs. On lego
            the misplaced cameras form clusters (views of one side) whose pairs among
            themselves are right and whose pairs to the group are nearly all ghost pairs:
            14 such cameras had 8 right pairs to the group (15-32 inliers) against 87 ghost
            pairs (up to 148 inliers), so the mapper put them on the mirrored side again
            with any seed, even after their supporting pairs were deleted.
        cluster_max_error_rel: :func:`place_cluster`: RANSAC threshold of the 3D similarity
            between a sub-model's points and the model's, times the median distance of the
            group's camera centres from their centroid.
        cluster_min_inliers: a similarity hypothesis needs this many 3D-3D inliers (the
            right ones of lego's clusters had 23-38, the ghost ones before them 90-415).
        cluster_max_hypotheses: similarity hypotheses tried per sub-model (each from the
            correspondences the earlier ones left). On lego the right one came 4th to 6th
            over 10 RANSAC seeds of one state (after three ghost similarities and noise
            ones of 16-20 inliers, whose silhouette agreement was at most 0.33), so 10
            leave room; the silhouette agreement, not the count, decides.
        cluster_split: a sub-model that no similarity places as a whole is checked
            itself (:func:`check_model`) and its consistent group placed alone: a sub-model
            can hold cameras mirrored against its own majority, which spoil every
            hypothesis's agreement (lego on automatic masks: 2 of 17 cameras; best
            agreement 0.38 whole, 0.88 without them).
        place_models: when the mapper returns several models, the cameras of the others
            that the largest lacks are placed into it first, each model as a whole
            (:func:`place_cluster`, split as ``cluster_split``). Fox on automatic masks:
            the 11 views from above were registered only in a second model (31 cameras,
            20 of them shared with the largest).
        recheck_support: global mapper only: after the rounds, a camera of the returned
            model most of whose verified pairs (kept or deleted, with at least
            ``pair_min_correspondences`` 2D-3D correspondences to the other cameras'
            points) do not fit its pose (:func:`pair_support`: fewer than
            ``min_pair_support`` of them agree, share >= ``pair_agree_fraction``, out of
            at least ``support_min_pairs``) is taken out with the others like it, its
            deleted pairs are written back and the incremental mapper registers it into
            the rest (:func:`_recheck_support`). GLOMAP placed fox's 0073 and 0074 (near
            duplicates) 52 deg off, held by their shared points alone (1 of 8 pairs
            agreeing), and the silhouettes could not see it (agreement 0.54 / 0.56); the
            cluster inserted next to them then lost its right pairs to them as
            "contradicting". The incremental mapper registers every image against the
            tracks of the others, so its models are not rechecked.
        min_pair_support: see ``recheck_support`` (right fox cameras: 0.44-1.0 of their
            pairs agree; the three 52 deg off: 0-0.13, 0097 at 1.9 deg: 0-0.22).
        support_min_pairs: see ``recheck_support``.
    """

    max_error_px: float = 10.0
    max_error_rel: float = 0.01
    border_px: float = 2.0
    min_agreement: float = 0.5
    max_rounds: int = 5
    support_px: float = 4.0
    support_fraction: float = 0.2
    protect_consistent: bool = False
    pair_max_error_px: float = 8.0
    warm_start_max_fraction: float = 0.1
    warm_start_restore: bool = False
    resection_max_error_px: float = 8.0
    resection_min_inliers: int = 30
    resection_max_hypotheses: int = 3
    pair_min_correspondences: int = 10
    pair_agree_fraction: float = 0.5
    retries: int = 1
    insert_resected: bool = True
    place_clusters: bool = True
    cluster_max_error_rel: float = 0.02
    cluster_min_inliers: int = 15
    cluster_max_hypotheses: int = 10
    cluster_split: bool = True
    place_models: bool = True
    recheck_support: bool = True
    min_pair_support: float = 1.0 / 3.0
    support_min_pairs: int = 3


def _pose(image: pycolmap.Image) -> tuple[np.ndarray, np.ndarray]:
    T = image.cam_from_world()
    M = np.asarray(T.matrix(), dtype=np.float64)
    return M[:, :3], M[:, 3]


def _essential(image0: pycolmap.Image, image1: pycolmap.Image) -> np.ndarray:
    """E (3, 3) of two registered images: x1^T E x0 = 0 in normalised coordinates."""
    return _essential_from(_pose(image0), _pose(image1))


def _essential_from(pose0: tuple[np.ndarray, np.ndarray],
                    pose1: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """E (3, 3) of two cam_from_world poses (R, t)."""
    (R0, t0), (R1, t1) = pose0, pose1
    R = R1 @ R0.T
    t = t1 - R @ t0
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def model_consistency(
    rec: pycolmap.Reconstruction,
    masks: dict[str, np.ndarray],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> tuple[list[str], np.ndarray]:
    """Epipolar-tangency consistency of every pair of registered images of a model.

    Returns:
        (names of the registered images (M,), bool (M, M) consistency matrix, True on the
        diagonal). A pair whose epipoles lie inside both hulls counts as consistent.
    """
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    names = [im.name for im in images]
    outlines = []
    for im in images:
        o = mask_outline(masks[im.name], conf.border_px)
        outlines.append(None if o is None else normalised_outline(o, rec.cameras[im.camera_id]))
    focal = [float(rec.cameras[im.camera_id].mean_focal_length()) for im in images]
    d = np.array([np.hypot(rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height)
                  for im in images], dtype=np.float64)
    diag = 0.5 * (d[:, None] + d[None, :])
    m = len(images)
    ok = np.eye(m, dtype=bool)
    for i in range(m):
        for j in range(i + 1, m):
            if outlines[i] is None or outlines[j] is None:
                ok[i, j] = ok[j, i] = True
                continue
            E = _essential(images[i], images[j])
            res = tangency_errors(E, outlines[i], outlines[j],
                                  max(conf.max_error_px, conf.max_error_rel * diag[i, j]),
                                  0.5 * (focal[i] + focal[j]))
            ok[i, j] = ok[j, i] = res.consistent
    return names, ok


def consistent_group(consistency: np.ndarray, min_agreement: float = 0.5) -> np.ndarray:
    """The largest group of cameras that agree with each other; bool (M,).

    From every seed camera: start with it and its consistent partners, then iterate (a
    camera is in the group when it is consistent with at least ``min_agreement`` of the
    group's other members) until stable; the largest group over all seeds is returned.
    Seeding from each camera matters: a view whose silhouette is itself symmetric (e.g.
    seen from straight above) is consistent with both interpretations. The seed is kept
    while the group grows, then must meet ``min_agreement`` like every other member (else
    a camera consistent with under half of the others, e.g. fox's camera 0097 placed 8 deg
    off, agreement 0.49, would seed a group of everyone).
    """
    ok = np.asarray(consistency, dtype=bool)
    m = len(ok)
    best = np.zeros(m, dtype=bool)
    for seed in range(m):
        group = ok[seed].copy()
        group[seed] = True
        for forced in (True, False):  # grow around the seed, then the seed must agree too
            for _ in range(50):
                new = _agreement(ok, group) >= min_agreement
                if forced:
                    new[seed] = True
                if np.array_equal(new, group):
                    break
                group = new
        if group.sum() > best.sum():
            best = group
    return best


def _agreement(consistency: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Share of the group's other members each camera is consistent with; float (M,)."""
    m = len(group)
    ok = (np.asarray(consistency, dtype=bool) & ~np.eye(m, dtype=bool)).astype(np.float64)
    g = np.asarray(group, dtype=np.float64)
    n_other = np.maximum(g.sum() - g, 1.0)
    return (ok @ g) / n_other


def supporting_pairs(
    rec: pycolmap.Reconstruction,
    database_path: str | Path,
    group: set[str],
    misplaced: set[str],
    conf: ModelCheckConfig = ModelCheckConfig(),
    masks: dict[str, np.ndarray] | None = None,
) -> list[Pair]:
    """Verified pairs between ``group`` and ``misplaced`` images that the model explains.

    A pair supports the (wrong) relative placement when at least ``conf.support_fraction``
    of its inlier matches lie within ``conf.support_px`` of the model's epipolar lines
    (symmetric distance, pixels). With ``masks`` and ``conf.protect_consistent``, pairs
    whose own F passes the pair-level tangency test are left out. Returns the pairs, keyed
    as in the database.
    """
    from sadnet_sfm.sfm.database import read_database

    contents = read_database(database_path)  # COLMAP coordinates, like the model
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    out: list[Pair] = []
    for (a, b), tvg in contents.two_view_geometries.items():
        if not ((a in group and b in misplaced) or (a in misplaced and b in group)):
            continue
        if _epipolar_share(rec, by_name[a], by_name[b], contents.keypoints, tvg,
                           conf.support_px) < conf.support_fraction:
            continue
        if masks is not None and conf.protect_consistent:
            o0, o1 = mask_outline(masks[a], conf.border_px), mask_outline(masks[b], conf.border_px)
            if o0 is not None and o1 is not None and tangency_errors(
                np.asarray(tvg.F, dtype=np.float64), o0, o1, conf.pair_max_error_px
            ).consistent:
                continue
        out.append((a, b))
    return out


def _epipolar_share(rec: pycolmap.Reconstruction, ia: pycolmap.Image, ib: pycolmap.Image,
                    keypoints: dict[str, np.ndarray], tvg: pycolmap.TwoViewGeometry,
                    max_px: float) -> float:
    """Share of a verified pair's inlier matches within ``max_px`` of the epipolar lines of
    the two registered images' poses in ``rec`` (symmetric distance, pixels); 0 without
    inliers."""
    inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
    if len(inl) == 0:
        return 0.0
    ca, cb = rec.cameras[ia.camera_id], rec.cameras[ib.camera_id]
    xa = np.asarray(ca.cam_from_img(keypoints[ia.name][inl[:, 0]].astype(np.float64)))
    xb = np.asarray(cb.cam_from_img(keypoints[ib.name][inl[:, 1]].astype(np.float64)))
    E = _essential(ia, ib)
    d1 = _line_distance(_homog(xa) @ E.T, xb) * float(cb.mean_focal_length())
    d0 = _line_distance(_homog(xb) @ E, xa) * float(ca.mean_focal_length())
    return float(np.mean(np.maximum(d0, d1) <= max_px))


@dataclass(frozen=True)
class ModelCheck:
    """What :func:`check_model` found: image names in the consistent group / misplaced."""

    group: list[str]
    misplaced: list[str]


def check_model(
    rec: pycolmap.Reconstruction,
    masks: dict[str, np.ndarray],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> ModelCheck:
    """Split a model's registered images into the silhouette-consistent group
    (:func:`consistent_group`) and the misplaced rest."""
    names, ok = model_consistency(rec, masks, conf)
    group = consistent_group(ok, conf.min_agreement)
    return ModelCheck([n for n, g in zip(names, group, strict=True) if g],
                      [n for n, g in zip(names, group, strict=True) if not g])


def map_with_silhouette_check(
    database_path: str | Path,
    image_dir: str | Path,
    output_dir: str | Path,
    masks: dict[str, np.ndarray],
    mapper: str = "incremental",
    options: Any = None,
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> tuple[list[pycolmap.Reconstruction], dict[str, Any]]:
    """Mapping, then re-mapping while the largest model has misplaced cameras.

    Each round: map (:func:`sadnet_sfm.sfm.mapping.run_mapping_models`), split the largest
    model's cameras (:func:`check_model`); if some are misplaced, delete the verified pairs
    that support their placement (:func:`supporting_pairs`) from the database and map
    again. A new model is kept only when its consistent group is larger; otherwise it is
    mapped again with another seed (``conf.retries``) and then, if still no better, the
    deleted pairs are written back, the previous models are restored and the loop stops.
    A round with few misplaced cameras starts from the previous model without them
    (``conf.warm_start_max_fraction``), which costs a fraction of mapping from scratch; one
    with more first maps the images outside the consistent group alone and places each
    sub-model as a whole (``conf.place_clusters``, :func:`_place_clusters`), and deletes
    pairs only when that does not help.
    When pairs were deleted or cameras are still misplaced, the pairs of the images
    outside the consistent group are chosen by where their own correspondences place them
    (:func:`_register_remaining`, :func:`resect_image`) and the images mapped once more;
    a round with few misplaced cameras (``conf.warm_start_max_fraction``) tries that first.
    The returned model then gets the observation filter of ``options``
    (:func:`sadnet_sfm.sfm.mapping.filter_and_adjust`) and the re-triangulation, with either
    mapper (a global one when ``options.global_retriangulate``; on the demo scene GLOMAP's
    surface error went 0.0022 -> 0.0012 of the diagonal with it).

    Returns:
        (models, largest first, as :func:`run_mapping_models`; info dict with
        ``rounds``, ``deleted_pairs``, ``misplaced`` (names in the returned model) and
        ``consistent`` (size of its consistent group)).
    """
    from sadnet_sfm.sfm.database import read_database, write_two_view_geometries
    from sadnet_sfm.sfm.mapping import (
        MappingConfig,
        filter_and_adjust,
        retriangulate,
        run_mapping_models,
    )

    options = options if options is not None else MappingConfig()
    final_options = options
    if isinstance(options, MappingConfig):
        # rounds without the observation filter (resection needs the tracks it removes)
        # and without re-triangulation; both run once on the returned model
        options = dataclasses.replace(options, final_filter_rel=0.0, final_retriangulate=False)
    database_path, output_dir = Path(database_path), Path(output_dir)
    recs = run_mapping_models(database_path, image_dir, output_dir, mapper, options)
    check = check_model(recs[0], masks, conf)
    info: dict[str, Any] = {"rounds": 1, "deleted_pairs": 0, "restored_pairs": 0}
    st = _Rounds(database_path, image_dir, output_dir, masks, mapper, options, conf, info)
    deleted = st.deleted
    logger.info("silhouette model check: %d consistent, %d misplaced cameras",
                len(check.group), len(check.misplaced))
    if conf.place_models and len(recs) > 1:
        recs, check = _place_other_models(recs, check, st)
    resected: ModelCheck | None = None  # the state whose resection was tried and failed
    for _ in range(conf.max_rounds - 1):
        if not check.misplaced:
            break
        if len(check.misplaced) <= conf.warm_start_max_fraction * recs[0].num_reg_images():
            # few misplaced (fox: a weak camera 8 deg off): place them by resection first;
            # deleting their supporting pairs left fox's camera 0097 unregistered
            recs, new_check = _register_remaining(recs, check, st)
            if new_check is not check:
                check = new_check
                break
            resected = check
        elif conf.place_clusters and isinstance(options, MappingConfig):
            # many misplaced (lego: views of one side): place them as whole sub-models
            recs, new_check = _place_clusters(recs, check, st)
            if new_check is not check:
                check = new_check
                logger.info("silhouette model check: %d consistent, %d misplaced cameras",
                            len(check.group), len(check.misplaced))
                continue
        pairs = supporting_pairs(recs[0], database_path, set(check.group),
                                 set(check.misplaced), conf, masks)
        if not pairs:
            logger.info("silhouette model check: no verified pair supports the misplaced "
                        "cameras; keeping the model")
            break
        saved = read_database(database_path).two_view_geometries
        saved = {p: saved[p] for p in pairs}
        _delete_pairs(database_path, pairs)
        logger.info("silhouette model check: %d misplaced cameras, deleted %d supporting "
                    "pairs, mapping again", len(check.misplaced), len(pairs))
        start = _start_model(recs[0], set(check.misplaced), mapper, conf)
        for attempt in range(1 + conf.retries):
            # a retry maps again with another seed: under load the multi-threaded mapper
            # can end a round in a worse model from the same pairs (lego: 36 consistent
            # where other runs reach 47-50)
            try:
                new = run_mapping_models(database_path, image_dir, output_dir, mapper,
                                         _reseeded(options, attempt), start)
            except (RuntimeError, IndexError) as exc:
                # pycolmap's warm start can raise IndexError ("unordered_map::at") once
                # pairs of its start model were deleted (fox, automatic masks)
                logger.warning("silhouette model check: re-mapping failed (%s)", exc)
                new = []
            new_check = check_model(new[0], masks, conf) if new else None
            info["rounds"] += 1
            if new_check is not None and len(new_check.group) > len(check.group):
                break
            if attempt < conf.retries:
                logger.info("silhouette model check: no improvement; mapping again with "
                            "another seed")
        if new_check is None or len(new_check.group) <= len(check.group):
            logger.info("silhouette model check: no improvement; restoring the previous model")
            write_two_view_geometries(database_path, saved)
            write_models(recs, output_dir)
            break
        info["deleted_pairs"] += len(pairs)
        deleted.update(saved)
        recs, check = new, new_check
        logger.info("silhouette model check: %d consistent, %d misplaced cameras",
                    len(check.group), len(check.misplaced))
    if (deleted or check.misplaced) and check is not resected:
        recs, check = _register_remaining(recs, check, st)
    if mapper == "global" and conf.recheck_support and isinstance(options, MappingConfig):
        recs, check = _recheck_support(recs, check, st)
    if isinstance(final_options, MappingConfig) and (
            final_options.final_ba if mapper == "incremental"
            else final_options.global_retriangulate):
        # the rounds' models were adjusted (and GLOMAP's re-triangulated) without the filter
        filter_and_adjust(recs[0], final_options, image_dir)
        if final_options.final_retriangulate:
            recs[0] = retriangulate(recs[0], database_path, final_options, image_dir)
        write_models(recs, output_dir)
    info["misplaced"] = list(check.misplaced)
    info["consistent"] = len(check.group)
    return recs, info


@dataclass
class _Rounds:
    """What the rounds of :func:`map_with_silhouette_check` share: where they map, the
    masks, the mapper and its round options, the check's options, the result's info dict
    and the pairs deleted so far (with their geometries, to write back)."""

    database_path: Path
    image_dir: str | Path
    output_dir: Path
    masks: dict[str, np.ndarray]
    mapper: str
    options: Any
    conf: ModelCheckConfig
    info: dict[str, Any]
    deleted: dict[Pair, pycolmap.TwoViewGeometry] = dataclasses.field(default_factory=dict)

    @functools.cached_property
    def outlines(self) -> dict[str, Outline | None]:
        """Mask outline of every image (:func:`mask_outline`), computed once."""
        return {n: mask_outline(m, self.conf.border_px) for n, m in self.masks.items()}

    def candidates(self, contents: Any) -> dict[Pair, pycolmap.TwoViewGeometry]:
        """Every verified pair, kept in the database (``contents``) or deleted so far.
        Deleting a pair moves it to ``deleted`` and restoring one moves it back, so this
        union does not change over the rounds."""
        return {**contents.two_view_geometries, **self.deleted}


def _track_ids(image: pycolmap.Image) -> np.ndarray:
    """3D point id of each keypoint of a registered image, -1 where there is none."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D],
                    dtype=np.int64)


def pose_agreement(
    pose: tuple[np.ndarray, np.ndarray],
    camera: pycolmap.Camera,
    outline: Outline,
    images: list[pycolmap.Image],
    rec: pycolmap.Reconstruction,
    outlines: dict[str, Outline | None],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> float:
    """Share of the registered ``images`` whose silhouettes are consistent (epipolar
    tangency, thresholds as :func:`model_consistency`) with a camera at ``pose``
    (cam_from_world (R, t)) seeing the silhouette ``outline`` (pixels); 1 without any."""
    o_u = normalised_outline(outline, camera)
    f_u = float(camera.mean_focal_length())
    d_u = float(np.hypot(camera.width, camera.height))
    ok = []
    for im in images:
        o = outlines.get(im.name)
        if o is None:
            continue
        cam = rec.cameras[im.camera_id]
        E = _essential_from(_pose(im), pose)
        thr = max(conf.max_error_px,
                  conf.max_error_rel * 0.5 * (d_u + float(np.hypot(cam.width, cam.height))))
        res = tangency_errors(E, normalised_outline(o, cam), o_u, thr,
                              0.5 * (f_u + float(cam.mean_focal_length())))
        ok.append(res.consistent)
    return float(np.mean(ok)) if ok else 1.0


@dataclass(frozen=True)
class Resection:
    """What :func:`resect_image` found for an image left out of a model."""

    pose: tuple[np.ndarray, np.ndarray] | None  # accepted cam_from_world (R, t)
    agreement: float  # pose_agreement of the accepted pose (nan without one)
    agree: list[Pair]  # pairs whose correspondences fit the accepted pose
    contradict: list[Pair]  # pairs whose correspondences do not
    num_correspondences: int
    num_hypotheses: int


def _correspondences(
    name: str,
    rec: pycolmap.Reconstruction,
    by_name: dict[str, pycolmap.Image],
    keypoints: dict[str, np.ndarray],
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    track_ids: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Pair]]:
    """2D-3D correspondences of image ``name``: the inlier matches of its ``candidates``
    pairs with the images ``by_name`` (registered), whose keypoints have 3D points.

    Returns (x (N, 2) keypoints of ``name``, X (N, 3) points, label (N,) index into pairs,
    pairs); ``track_ids`` caches :func:`_track_ids` per image name.
    """
    track_ids = track_ids if track_ids is not None else {}
    xs, Xs, labels, pairs = [], [], [], []
    for pair, tvg in candidates.items():
        if name not in pair:
            continue
        other = pair[1] if pair[0] == name else pair[0]
        if other not in by_name:
            continue
        inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if pair[0] != name:
            inl = inl[:, ::-1]
        if other not in track_ids:
            track_ids[other] = _track_ids(by_name[other])
        ids = track_ids[other][inl[:, 1]]
        keep = ids >= 0
        if not keep.any():
            continue
        xs.append(keypoints[name][inl[keep, 0]].astype(np.float64))
        Xs.append(np.array([rec.points3D[int(i)].xyz for i in ids[keep]], dtype=np.float64))
        labels.append(np.full(int(keep.sum()), len(pairs)))
        pairs.append(pair)
    if not xs:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64), []
    return np.concatenate(xs), np.concatenate(Xs), np.concatenate(labels), pairs


def pair_support(
    rec: pycolmap.Reconstruction,
    keypoints: dict[str, np.ndarray],
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> dict[str, tuple[int, int]]:
    """How far each registered camera's verified pairs fit its pose.

    For every registered image: its 2D-3D correspondences through ``candidates`` to the
    points of the other registered images (:func:`_correspondences`), and per pair with at
    least ``conf.pair_min_correspondences`` of them whether it *agrees* (a share of at
    least ``conf.pair_agree_fraction`` within ``conf.resection_max_error_px`` of the
    pose's projection).

    Returns:
        {name: (pairs judged, pairs agreeing)}.
    """
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    cache: dict[str, np.ndarray] = {}
    out: dict[str, tuple[int, int]] = {}
    for name, im in sorted(by_name.items()):
        x, X, label, pairs = _correspondences(name, rec, by_name, keypoints, candidates, cache)
        fits = _reprojection_errors(_pose(im), rec.cameras[im.camera_id], x, X) <= (
            conf.resection_max_error_px)
        judged = agree = 0
        for k in range(len(pairs)):
            sel = label == k
            if sel.sum() < conf.pair_min_correspondences:
                continue
            judged += 1
            agree += int(fits[sel].mean() >= conf.pair_agree_fraction)
        out[name] = (judged, agree)
    return out


def weakly_supported(support: dict[str, tuple[int, int]],
                     conf: ModelCheckConfig = ModelCheckConfig()) -> list[str]:
    """The cameras of :func:`pair_support` with at least ``conf.support_min_pairs`` pairs
    judged, fewer than ``conf.min_pair_support`` of which agree."""
    return sorted(n for n, (judged, agree) in support.items()
                  if judged >= conf.support_min_pairs and agree < conf.min_pair_support * judged)


def resect_image(
    name: str,
    rec: pycolmap.Reconstruction,
    group: set[str],
    keypoints: dict[str, np.ndarray],
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    camera: pycolmap.Camera,
    outlines: dict[str, Outline | None],
    conf: ModelCheckConfig = ModelCheckConfig(),
    track_ids: dict[str, np.ndarray] | None = None,
) -> Resection:
    """Place an image left out of a checked model by its own 2D-3D correspondences and
    sort its verified pairs by the placement.

    The correspondences are the inlier matches of ``candidates`` (verified pairs, kept or
    deleted) between ``name`` and the registered images of ``group``, whose keypoints have
    3D points. Absolute pose by LO-RANSAC (``pycolmap.estimate_and_refine_absolute_pose``,
    fixed intrinsics); a hypothesis is accepted when its silhouette is consistent with at
    least ``conf.min_agreement`` of the group (:func:`pose_agreement`), else its inliers
    are set aside and the next hypothesis is drawn from the rest: on a symmetric object
    the ghost pairs of a view (matched to the views on the mirrored side) give a second,
    mirrored pose. Under the accepted pose each pair agrees (share of fitting
    correspondences >= ``conf.pair_agree_fraction``) or contradicts it
    (< ``conf.support_fraction``); pairs with fewer than ``conf.pair_min_correspondences``
    correspondences are in neither list.

    Args:
        keypoints: COLMAP coordinates (:func:`sadnet_sfm.sfm.database.read_database`).
        camera: the camera of ``name`` (the model's when it refined a shared one).
        track_ids: cache of :func:`_track_ids` per image name, filled as needed.
    """
    by_name = {im.name: im for im in rec.images.values() if im.has_pose and im.name in group}
    x, X, label, pairs = _correspondences(name, rec, by_name, keypoints, candidates, track_ids)
    n = len(x)
    none = Resection(None, float("nan"), [], [], n, 0)
    outline = outlines.get(name)
    if n < conf.resection_min_inliers or outline is None:
        return none
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = conf.resection_max_error_px
    group_images = sorted(by_name.values(), key=lambda im: im.name)
    active = np.ones(n, dtype=bool)
    for h in range(conf.resection_max_hypotheses):
        idx = np.flatnonzero(active)
        if len(idx) < conf.resection_min_inliers:
            return Resection(None, float("nan"), [], [], n, h)
        res = pycolmap.estimate_and_refine_absolute_pose(x[idx], X[idx], camera, est)
        if res is None or int(res["num_inliers"]) < conf.resection_min_inliers:
            return Resection(None, float("nan"), [], [], n, h)
        M = np.asarray(res["cam_from_world"].matrix(), dtype=np.float64)
        pose = (M[:, :3], M[:, 3])
        agreement = pose_agreement(pose, camera, outline, group_images, rec, outlines, conf)
        if agreement >= conf.min_agreement:
            fits = _reprojection_errors(pose, camera, x, X) <= conf.resection_max_error_px
            agree, contradict = [], []
            for k, pair in enumerate(pairs):
                sel = label == k
                if sel.sum() < conf.pair_min_correspondences:
                    continue
                share = float(fits[sel].mean())
                if share >= conf.pair_agree_fraction:
                    agree.append(pair)
                elif share < conf.support_fraction:
                    contradict.append(pair)
            return Resection(pose, agreement, agree, contradict, n, h + 1)
        active[idx[np.asarray(res["inlier_mask"], dtype=bool)]] = False
    return Resection(None, float("nan"), [], [], n, conf.resection_max_hypotheses)


def _reprojection_errors(pose: tuple[np.ndarray, np.ndarray], camera: pycolmap.Camera,
                         x: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Reprojection errors (pixels, at the mean focal length; inf behind the camera)."""
    R, t = pose
    Xc = X @ R.T + t
    z = Xc[:, 2]
    proj = Xc[:, :2] / np.where(z > 1e-12, z, 1.0)[:, None]
    obs = np.asarray(camera.cam_from_img(x), dtype=np.float64)
    err = np.linalg.norm(proj - obs, axis=1) * float(camera.mean_focal_length())
    return np.where(z > 1e-12, err, np.inf)


def _register_remaining(
    recs: list[pycolmap.Reconstruction], check: ModelCheck, st: _Rounds
) -> tuple[list[pycolmap.Reconstruction], ModelCheck]:
    """Choose the verified pairs of the images outside the consistent group (left out of
    the model, or misplaced) by where their own correspondences place them against the
    group (:func:`resect_image`), map again, and keep the result when its consistent group
    is larger and has no misplaced camera.

    A camera on a symmetric view can lose its true pairs with the ghost pairs of its
    partners, and keep ghost pairs of its own; a weakly matched camera can be registered
    early on a few wrong tracks (fox's 0097: 47 observations, 8 deg off). For each such
    image: deleted pairs that agree with its accepted pose are written back, kept pairs
    that contradict it are deleted. An image without any pose hypothesis (too few
    correspondences) gets back the deleted pairs whose own F passes the pair-level
    tangency test; one whose hypotheses all disagree with the silhouettes gets nothing.
    With misplaced cameras the mapping starts from the model without them when they are
    few (:func:`_start_model`); images only left out are mapped from scratch unless
    ``conf.warm_start_restore``.
    """
    from sadnet_sfm.sfm.database import read_database, write_two_view_geometries
    from sadnet_sfm.sfm.mapping import MappingConfig, run_mapping_models

    database_path, image_dir, output_dir = st.database_path, st.image_dir, st.output_dir
    masks, mapper, options, conf = st.masks, st.mapper, st.options, st.conf
    info, deleted = st.info, st.deleted

    contents = read_database(database_path)
    rec = recs[0]
    group = set(check.group)
    remaining = sorted(n for n in contents.image_ids if n not in group)
    if not remaining:
        return recs, check
    outlines = st.outlines
    candidates = st.candidates(contents)
    back: dict[Pair, pycolmap.TwoViewGeometry] = {}
    remove: dict[Pair, pycolmap.TwoViewGeometry] = {}
    cache: dict[str, np.ndarray] = {}
    resected: list[str] = []
    for name in remaining:
        cam = contents.cameras[name]
        camera = rec.cameras[cam.camera_id] if cam.camera_id in rec.cameras else cam
        r = resect_image(name, rec, group, contents.keypoints, candidates, camera, outlines,
                         conf, cache)
        if r.pose is not None:
            resected.append(name)
            back.update({p: deleted[p] for p in r.agree if p in deleted})
            remove.update({p: candidates[p] for p in r.contradict if p not in deleted})
        elif r.num_hypotheses == 0:
            for (a, b), tvg in deleted.items():
                if name not in (a, b) or (a not in group and b not in group):
                    continue
                o0, o1 = outlines.get(a), outlines.get(b)
                if o0 is not None and o1 is not None and tangency_errors(
                    np.asarray(tvg.F, dtype=np.float64), o0, o1, conf.pair_max_error_px
                ).consistent:
                    back[(a, b)] = tvg
    if not back and not remove and not check.misplaced:
        return recs, check
    if resected and conf.insert_resected and isinstance(options, MappingConfig):
        new_recs, new_check = _grow_by_resection(recs, check, st)
        if new_check is not check:
            return new_recs, new_check
    write_two_view_geometries(database_path, back)
    _delete_pairs(database_path, remove)
    logger.info("silhouette model check: %d of %d images outside the consistent group "
                "placed by resection; restored %d pairs, deleted %d contradicting pairs, "
                "mapping again", len(resected), len(remaining), len(back), len(remove))
    misplaced = set(check.misplaced)
    start = (_start_model(rec, misplaced, mapper, conf)
             if misplaced or conf.warm_start_restore else None)
    for attempt in range(1 + conf.retries):
        try:
            new = run_mapping_models(database_path, image_dir, output_dir, mapper,
                                     _reseeded(options, attempt), start)
        except RuntimeError:
            new = []
        new_check = check_model(new[0], masks, conf) if new else None
        info["rounds"] += 1
        if new_check is not None and not new_check.misplaced and len(new_check.group) > len(
            check.group
        ):
            info["restored_pairs"] = len(back)
            info["deleted_pairs"] += len(remove)
            return new, new_check
        if attempt < conf.retries:
            logger.info("silhouette model check: no improvement; mapping again with another "
                        "seed")
    logger.info("silhouette model check: no improvement; restoring the previous model")
    _delete_pairs(database_path, back)
    write_two_view_geometries(database_path, remove)
    write_models(recs, output_dir)
    return recs, check


@dataclass(frozen=True)
class ClusterPlacement:
    """What :func:`place_cluster` found for a sub-model of images outside a model."""

    poses: dict[str, tuple[np.ndarray, np.ndarray]]  # accepted cam_from_world; {}: none
    agreement: float  # mean pose_agreement of the accepted poses (nan without)
    num_correspondences: int  # 3D-3D correspondences between the sub-model and the group
    num_inliers: int  # of the accepted similarity
    num_hypotheses: int


def place_cluster(
    sub: pycolmap.Reconstruction,
    rec: pycolmap.Reconstruction,
    group: set[str],
    two_view_geometries: dict[Pair, pycolmap.TwoViewGeometry],
    outlines: dict[str, Outline | None],
    conf: ModelCheckConfig = ModelCheckConfig(),
) -> ClusterPlacement:
    """Place a sub-model (images mapped alone, :func:`sadnet_sfm.sfm.mapping.map_subset`)
    into a checked model as a whole, by a 3D similarity chosen with the silhouettes.

    Correspondences: for every inlier match of ``two_view_geometries`` between an image of
    ``sub`` and a registered image of ``group`` in ``rec`` whose keypoints both have 3D
    points, the two points. Similarity by LO-RANSAC (``pycolmap.estimate_sim3d_robust``,
    threshold ``conf.cluster_max_error_rel``); a hypothesis is accepted when the sub-model's
    cameras moved by it agree with the group's silhouettes (mean :func:`pose_agreement` >=
    ``conf.min_agreement``), else its inliers are set aside and the next is drawn from the
    rest: the ghost pairs of a symmetric object place the whole cluster on the mirrored
    side, with more correspondences than the few right pairs. Of an accepted placement
    only the cameras that agree themselves, and did not under a rejected similarity, are
    returned (lego: a top view mirrored inside its sub-model fitted both).
    """
    sub_images = {im.name: im for im in sub.images.values() if im.has_pose}
    group_images = {im.name: im for im in rec.images.values()
                    if im.has_pose and im.name in group}
    Xs, Xg = [], []
    for (a, b), tvg in two_view_geometries.items():
        inl = np.asarray(tvg.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if a in sub_images and b in group_images:
            ims, img = sub_images[a], group_images[b]
        elif b in sub_images and a in group_images:
            ims, img, inl = sub_images[b], group_images[a], inl[:, ::-1]
        else:
            continue
        ids_s, ids_g = _track_ids(ims)[inl[:, 0]], _track_ids(img)[inl[:, 1]]
        keep = (ids_s >= 0) & (ids_g >= 0)
        Xs += [sub.points3D[int(i)].xyz for i in ids_s[keep]]
        Xg += [rec.points3D[int(i)].xyz for i in ids_g[keep]]
    n = len(Xs)
    none = ClusterPlacement({}, float("nan"), n, 0, 0)
    if n < conf.cluster_min_inliers or len(group_images) < 2:
        return none
    Xs_a, Xg_a = np.asarray(Xs, dtype=np.float64), np.asarray(Xg, dtype=np.float64)
    centres = np.array([im.projection_center() for im in group_images.values()])
    scale = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = conf.cluster_max_error_rel * scale
    ransac.random_seed = 0  # repeatable
    others = sorted(group_images.values(), key=lambda im: im.name)
    active = np.ones(n, dtype=bool)
    ambiguous: set[str] = set()  # cameras that agree under a rejected similarity too
    for h in range(conf.cluster_max_hypotheses):
        idx = np.flatnonzero(active)
        if len(idx) < conf.cluster_min_inliers:
            return dataclasses.replace(none, num_hypotheses=h)
        est = pycolmap.estimate_sim3d_robust(Xs_a[idx], Xg_a[idx], ransac)
        if est is None or int(est["num_inliers"]) < conf.cluster_min_inliers:
            return dataclasses.replace(none, num_hypotheses=h)
        M = np.asarray(est["tgt_from_src"].matrix(), dtype=np.float64)  # [s R | t]
        s = float(np.cbrt(np.linalg.det(M[:, :3])))
        R, t = M[:, :3] / s, M[:, 3]
        poses = {}
        for name, im in sub_images.items():
            P = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
            poses[name] = (P[:, :3] @ R.T, s * P[:, 3] - P[:, :3] @ R.T @ t)
        agree = {name: pose_agreement(poses[name], sub.cameras[im.camera_id],
                                      outlines[name], others, rec, outlines, conf)
                 for name, im in sub_images.items() if outlines.get(name) is not None}
        agreement = float(np.mean(list(agree.values()) or [0.0]))
        inliers = idx[np.asarray(est["inlier_mask"], dtype=bool)]
        logger.debug("cluster of %d: similarity %d with %d of %d inliers, agreement %.2f "
                     "(%s)", len(sub_images), h, len(inliers), len(idx), agreement,
                     ", ".join(f"{k} {a:.2f}" for k, a in sorted(agree.items())))
        if agreement >= conf.min_agreement:
            # a sub-model can hold a camera on the mirrored side itself, and a view whose
            # silhouette is symmetric fits either side: leave both out
            poses = {k: p for k, p in poses.items()
                     if agree.get(k, 0.0) >= conf.min_agreement and k not in ambiguous}
            return ClusterPlacement(poses, agreement, n, len(inliers), h + 1)
        ambiguous |= {k for k, a in agree.items() if a >= conf.min_agreement}
        active[inliers] = False
    return dataclasses.replace(none, num_hypotheses=conf.cluster_max_hypotheses)


def insert_poses(
    rec: pycolmap.Reconstruction,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    cameras: dict[str, pycolmap.Camera],
    image_ids: dict[str, int],
    keypoints: dict[str, np.ndarray],
    drop: set[str] = frozenset(),
) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with the images ``poses`` registered at those cam_from_world poses
    (R, t) and the images ``drop`` de-registered: their old observations are removed, images
    missing from ``rec`` are added from the database's ``cameras``, ``image_ids`` and
    ``keypoints`` (COLMAP coordinates). Triangulate afterwards
    (:func:`sadnet_sfm.sfm.mapping.retriangulate`)."""
    new = _without(rec, set(poses) | set(drop))
    for name, (R, t) in poses.items():
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, dtype=np.float64)),
                                np.asarray(t, dtype=np.float64))
        im = new.find_image_with_name(name)
        if im is not None:
            new.frame(im.frame_id).rig_from_world = pose
            new.register_frame(im.frame_id)
            continue
        cam = cameras[name]
        if not new.exists_camera(cam.camera_id):
            new.add_camera_with_trivial_rig(cam)
        new.add_image_with_trivial_frame(
            pycolmap.Image(name=name, keypoints=np.asarray(keypoints[name], dtype=np.float64),
                           camera_id=cam.camera_id, image_id=image_ids[name]), pose)
    return new


def _place_clusters(
    recs: list[pycolmap.Reconstruction], check: ModelCheck, st: _Rounds
) -> tuple[list[pycolmap.Reconstruction], ModelCheck]:
    """Map the images outside the consistent group alone, place each sub-model into the
    model (:func:`place_cluster`) and insert the placed cameras (:func:`_insert_and_check`)."""
    from sadnet_sfm.sfm.database import read_database
    from sadnet_sfm.sfm.mapping import map_subset

    database_path, image_dir, options = st.database_path, st.image_dir, st.options

    contents = read_database(database_path)
    rec, group = recs[0], set(check.group)
    rest = sorted(n for n in contents.image_ids if n not in group)
    if len(rest) < 2:
        return recs, check
    candidates = st.candidates(contents)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for sub in map_subset(database_path, image_dir, rest, options):
        if sub.num_reg_images() < 2:
            continue
        poses.update(_place_split(sub, rec, group, candidates, st).poses)
    if not poses:
        return recs, check
    # the misplaced cameras that were not placed leave the model (resection may place them)
    return _insert_and_check(recs, check, poses, contents, candidates, st,
                             drop=set(check.misplaced) - set(poses))


def _place_split(sub: pycolmap.Reconstruction, rec: pycolmap.Reconstruction, group: set[str],
                 candidates: dict[Pair, pycolmap.TwoViewGeometry], st: _Rounds,
                 what: str = "outside the group") -> ClusterPlacement:
    """:func:`place_cluster`; when no similarity places the sub-model whole, its own
    consistent group alone (``conf.cluster_split``)."""
    conf = st.conf
    placed = place_cluster(sub, rec, group, candidates, st.outlines, conf)
    _log_placement(sub.num_reg_images(), placed, f" {what}")
    if not placed.poses and conf.cluster_split:
        # the sub-model can hold cameras mirrored against its own majority (lego, auto
        # masks: 2 of 17), which no similarity fits: place its consistent group alone
        inner = check_model(sub, st.masks, conf)
        if inner.misplaced and len(inner.group) >= 2:
            placed = place_cluster(_without(sub, set(inner.misplaced)), rec, group,
                                   candidates, st.outlines, conf)
            _log_placement(len(inner.group), placed,
                           f" {what} (its consistent group; {len(inner.misplaced)} left out)")
    return placed


def _place_other_models(
    recs: list[pycolmap.Reconstruction], check: ModelCheck, st: _Rounds
) -> tuple[list[pycolmap.Reconstruction], ModelCheck]:
    """Place the cameras of the mapper's other models that the largest lacks into it
    (:func:`_place_split`, each model as a whole) and insert them
    (:func:`_insert_and_check`)."""
    from sadnet_sfm.sfm.database import read_database

    contents = read_database(st.database_path)
    rec, group = recs[0], set(check.group)
    registered = {im.name for im in rec.images.values() if im.has_pose}
    candidates = st.candidates(contents)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for k, sub in enumerate(recs[1:], start=1):
        new = {im.name for im in sub.images.values() if im.has_pose} - registered - set(poses)
        if not new or sub.num_reg_images() < 2:
            continue
        placed = _place_split(sub, rec, group, candidates, st,
                              f"of model {k} ({len(new)} not in the largest)")
        poses.update({n: p for n, p in placed.poses.items() if n in new})
    if not poses:
        return recs, check
    return _insert_and_check(recs, check, poses, contents, candidates, st)


def _log_placement(num_images: int, placed: ClusterPlacement, what: str = "") -> None:
    """One log line for what :func:`place_cluster` did with a sub-model."""
    logger.info("silhouette model check: sub-model of %d images%s: %s", num_images, what,
                f"placed (agreement {placed.agreement:.2f}, {placed.num_inliers} of "
                f"{placed.num_correspondences} 3D-3D inliers, similarity "
                f"{placed.num_hypotheses})" if placed.poses else
                f"not placed ({placed.num_correspondences} 3D-3D correspondences, "
                f"{placed.num_hypotheses} similarities rejected)")


def _insert_and_check(
    recs: list[pycolmap.Reconstruction],
    check: ModelCheck,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    contents: Any,
    candidates: dict[Pair, pycolmap.TwoViewGeometry],
    st: _Rounds,
    drop: set[str] = frozenset(),
) -> tuple[list[pycolmap.Reconstruction], ModelCheck]:
    """Register images at ``poses`` in the largest model (:func:`insert_poses`; the images
    ``drop`` leave it), sort the verified pairs between them and the other registered
    images by the new poses (a pair with under ``conf.support_fraction`` of its inliers on
    the epipolar lines is deleted, a deleted one with ``conf.pair_agree_fraction`` written
    back), triangulate and adjust
    (:func:`sadnet_sfm.sfm.mapping.retriangulate`). Kept when the consistent group grows
    and no more cameras are misplaced; else the database is restored. No mapper is run:
    it would register the images again by its own resection, through the ghost tracks."""
    from sadnet_sfm.sfm.database import write_two_view_geometries
    from sadnet_sfm.sfm.mapping import retriangulate

    database_path, image_dir, output_dir = st.database_path, st.image_dir, st.output_dir
    masks, options, conf, info, deleted = st.masks, st.options, st.conf, st.info, st.deleted

    rec, group = recs[0], set(check.group)
    new = insert_poses(rec, poses, contents.cameras, contents.image_ids, contents.keypoints,
                       drop)
    registered = {im.name: im for im in new.images.values() if im.has_pose}
    back: dict[Pair, pycolmap.TwoViewGeometry] = {}
    remove: dict[Pair, pycolmap.TwoViewGeometry] = {}
    for (a, b), tvg in candidates.items():
        if (a in poses) == (b in poses) or a not in registered or b not in registered:
            continue
        share = _epipolar_share(new, registered[a], registered[b], contents.keypoints, tvg,
                                conf.support_px)
        if (a, b) in deleted:
            if share >= conf.pair_agree_fraction:
                back[(a, b)] = tvg
        elif share < conf.support_fraction:
            remove[(a, b)] = tvg
    write_two_view_geometries(database_path, back)
    _delete_pairs(database_path, remove)
    info["rounds"] += 1
    try:
        new = retriangulate(new, database_path, options, image_dir)
        new_check = check_model(new, masks, conf)
    except RuntimeError as exc:
        logger.warning("silhouette model check: triangulating the placed cameras failed (%s)",
                       exc)
        new_check = None
    if (new_check is not None and len(new_check.group) > len(group)
            and len(new_check.misplaced) <= len(check.misplaced)):
        logger.info("silhouette model check: inserted %d cameras at their placed poses; "
                    "deleted %d contradicting pairs, restored %d", len(poses), len(remove),
                    len(back))
        for p in back:
            deleted.pop(p, None)
        deleted.update(remove)
        info["deleted_pairs"] += len(remove)
        info["restored_pairs"] += len(back)
        info["inserted"] = info.get("inserted", 0) + len(poses)
        recs = [new, *recs[1:]]
        write_models(recs, output_dir)
        return recs, new_check
    logger.info("silhouette model check: inserting %d placed cameras did not help",
                len(poses))
    _delete_pairs(database_path, back)
    write_two_view_geometries(database_path, remove)
    return recs, check


def _grow_by_resection(
    recs: list[pycolmap.Reconstruction], check: ModelCheck, st: _Rounds
) -> tuple[list[pycolmap.Reconstruction], ModelCheck]:
    """Insert the images outside the consistent group one at a time, each time the one
    whose resection (:func:`resect_image`) fits the silhouettes best (then the one with the
    most correspondences), resecting the others again against the grown model
    (:func:`_insert_and_check`). A view whose silhouette is symmetric fits its mirrored
    pose as well; resected before its neighbours it takes the pose of its ghost pairs
    (lego r_88: agreement 0.72 at 180 deg), after them its true pairs dominate."""
    from sadnet_sfm.sfm.database import read_database

    contents = read_database(st.database_path)  # its keypoints and cameras do not change
    candidates = st.candidates(contents)  # nor does this union (see _Rounds.candidates)
    failed: set[str] = set()
    while True:
        rec, group = recs[0], set(check.group)
        best: tuple[tuple[float, int], str, Resection] | None = None
        cache: dict[str, np.ndarray] = {}
        for name in sorted(n for n in contents.image_ids if n not in group and n not in failed):
            cam = contents.cameras[name]
            camera = rec.cameras[cam.camera_id] if cam.camera_id in rec.cameras else cam
            r = resect_image(name, rec, group, contents.keypoints, candidates, camera,
                             st.outlines, st.conf, cache)
            score = (round(r.agreement, 2), r.num_correspondences)
            if r.pose is not None and (best is None or score > best[0]):
                best = (score, name, r)
        if best is None:
            return recs, check
        _, name, r = best
        new_recs, new_check = _insert_and_check(recs, check, {name: r.pose}, contents,
                                                candidates, st)
        if new_check is check:
            failed.add(name)
        recs, check = new_recs, new_check


def _recheck_support(
    recs: list[pycolmap.Reconstruction], check: ModelCheck, st: _Rounds
) -> tuple[list[pycolmap.Reconstruction], ModelCheck]:
    """``ModelCheckConfig.recheck_support``: take the weakly supported cameras
    (:func:`pair_support`, :func:`weakly_supported`) out of the largest model, write their
    deleted pairs back and let the incremental mapper register them into the rest. The
    result is kept when it registers at least as many images, its consistent group is not
    smaller and it has no more misplaced cameras; else the pairs are deleted again and the
    previous models restored."""
    from sadnet_sfm.sfm.database import read_database, write_two_view_geometries
    from sadnet_sfm.sfm.mapping import run_mapping_models

    contents = read_database(st.database_path)
    rec = recs[0]
    support = pair_support(rec, contents.keypoints, st.candidates(contents), st.conf)
    weak = weakly_supported(support, st.conf)
    if not weak:
        return recs, check
    back = {p: g for p, g in st.deleted.items()
            if (p[0] in weak or p[1] in weak) and p not in contents.two_view_geometries}
    logger.info("support check: %d weakly supported cameras (%s: pairs agreeing / judged "
                "%s); restored %d of their pairs, registering them again (incremental)",
                len(weak), ", ".join(weak),
                ", ".join(f"{support[n][1]}/{support[n][0]}" for n in weak), len(back))
    write_two_view_geometries(st.database_path, back)
    try:
        new = run_mapping_models(st.database_path, st.image_dir, st.output_dir, "incremental",
                                 st.options, _without(rec, weak))
    except RuntimeError as exc:
        logger.warning("support check: mapping failed (%s)", exc)
        new = []
    st.info["rounds"] += 1
    new_check = check_model(new[0], st.masks, st.conf) if new else None
    if (new_check is not None and new[0].num_reg_images() >= rec.num_reg_images()
            and len(new_check.group) >= len(check.group)
            and len(new_check.misplaced) <= len(check.misplaced)):
        for p in back:
            st.deleted.pop(p, None)
        st.info["restored_pairs"] += len(back)
        st.info["reregistered"] = weak
        logger.info("support check: %d registered, %d consistent, %d misplaced cameras",
                    new[0].num_reg_images(), len(new_check.group), len(new_check.misplaced))
        return new, new_check
    logger.info("support check: no improvement; restoring the previous model")
    _delete_pairs(st.database_path, back)
    write_models(recs, st.output_dir)
    return recs, check


def _reseeded(options: Any, attempt: int) -> Any:
    """``options`` with its random seed moved by ``attempt`` (a retry of a mapping round)."""
    from sadnet_sfm.sfm.mapping import MappingConfig

    if attempt and isinstance(options, MappingConfig) and options.random_seed >= 0:
        return dataclasses.replace(options, random_seed=options.random_seed + attempt)
    return options


def _delete_pairs(database_path: Path, pairs: Any) -> None:
    if not pairs:
        return
    with pycolmap.Database.open(database_path) as db:
        ids = {im.name: int(im.image_id) for im in db.read_all_images()}
        for a, b in pairs:
            db.delete_two_view_geometry(ids[a], ids[b])


def _start_model(
    rec: pycolmap.Reconstruction, drop: set[str], mapper: str, conf: ModelCheckConfig
) -> pycolmap.Reconstruction | None:
    """A copy of ``rec`` without the images ``drop`` (their frames deregistered) as the
    start of a re-mapping round; None (map from scratch) unless the mapper is incremental
    and ``drop`` is small enough (``conf.warm_start_max_fraction``)."""
    n_reg = rec.num_reg_images()
    if mapper != "incremental" or conf.warm_start_max_fraction < 0 or (
        drop and len(drop) > conf.warm_start_max_fraction * n_reg
    ):
        return None
    return _without(rec, drop)


def _without(rec: pycolmap.Reconstruction, drop: Any) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with the registered images named in ``drop`` de-registered."""
    new = pycolmap.Reconstruction(rec)
    for im in rec.images.values():
        if im.name in drop and im.has_pose:
            new.deregister_frame(im.frame_id)
    return new
