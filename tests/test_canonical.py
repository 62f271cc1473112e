"""Canonical in-plane rotation / scale stage (sroi/canonical.py) and rotated test views
(datasets/rotated.py), on synthetic ground truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from datasets.rotated import rotate_camera, rotate_image
from sadnet_sfm.io.reference import CameraReference
from sadnet_sfm.sfm.config import FeaturesConfig
from sadnet_sfm.sroi.canonical import (
    Canonical,
    CanonicalConfig,
    PairSimilarity,
    average_similarities,
    canonical_warp,
    coarse_features,
    pair_frames,
    pair_similarities,
    to_source,
)


def _textured(seed: int = 0, size: int = 480) -> tuple[np.ndarray, np.ndarray]:
    """float32 grey (size, size) with multi-scale texture and an elliptic object mask."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for cells in (6, 12, 24, 48):
        img += cv2.resize(rng.random((cells, cells), dtype=np.float32), (size, size),
                          interpolation=cv2.INTER_CUBIC) / cells**0.3
    img = (img - img.min()) / (img.max() - img.min())
    yy, xx = np.mgrid[:size, :size]
    mask = ((xx - size / 2) / (0.33 * size)) ** 2 + ((yy - size / 2) / (0.25 * size)) ** 2 < 1
    return img, mask


def _warp(img: np.ndarray, mask: np.ndarray, angle: float, scale: float):
    h, w = img.shape
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -angle, scale)  # clockwise
    return (cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR),
            cv2.warpAffine(mask.astype(np.uint8), M, (w, h), flags=cv2.INTER_NEAREST) > 0)


@pytest.mark.parametrize("angle,scale", [(63.0, 1.6), (-150.0, 0.6), (90.0, 1.0)])
def test_pair_similarity_recovers_rotation_and_scale(angle: float, scale: float) -> None:
    img, mask = _textured()
    img2, mask2 = _warp(img, mask, angle, scale)
    feats = [coarse_features(img, mask), coarse_features(img2, mask2)]
    sims = pair_similarities(feats)
    assert len(sims) == 1 and (sims[0].i, sims[0].j) == (0, 1)
    err = (sims[0].angle_deg - angle + 180.0) % 360.0 - 180.0
    assert abs(err) < 2.0, sims[0]
    assert abs(math.log(sims[0].scale / scale)) < 0.03, sims[0]
    assert sims[0].num_inliers >= 30


def test_unrelated_images_give_no_similarity() -> None:
    a, mask = _textured(0)
    b, _ = _textured(1)
    assert pair_similarities([coarse_features(a, mask), coarse_features(b, mask)]) == []


def _edges(phi: np.ndarray, logs: np.ndarray, pairs, rng, noise_deg=3.0, outliers=()):
    """Edges theta_ij = phi_i - phi_j (+ noise), s_ij = exp(l_i - l_j); outliers: random."""
    out = []
    for i, j in pairs:
        th = phi[i] - phi[j] + rng.normal(0.0, noise_deg)
        ls = logs[i] - logs[j] + rng.normal(0.0, 0.02)
        if (i, j) in outliers:
            th, ls = rng.uniform(-180, 180), 0.0
        out.append(PairSimilarity(i, j, float((th + 180) % 360 - 180), math.exp(ls),
                                  int(rng.integers(20, 80))))
    return out


def test_averaging_rotated_third_on_known_graph() -> None:
    rng = np.random.default_rng(0)
    n = 15
    # a third of the views rotated (canonical angle = minus the rotation), one 2x smaller
    phi = np.zeros(n)
    phi[[1, 4, 7, 10, 13]] = [-90.0, -180.0, -270.0, -57.0, 90.0]
    logs = np.zeros(n)
    logs[6] = math.log(2.0)  # object 2x smaller in view 6: enlarged 2x (never reduced)
    ring = [(i, (i + k) % n) for i in range(n) for k in (1, 2, 3)]
    pairs = [(min(a, b), max(a, b)) for a, b in ring]
    edges = _edges(phi, logs, pairs, rng, outliers={pairs[5], pairs[17]})
    canon = average_similarities(n, edges, CanonicalConfig())
    for i in range(n):
        got, want = canon[i].angle_deg, phi[i]
        assert abs((got - want + 180) % 360 - 180) < 6.0, (i, canon[i], want)
        if want == 0.0:
            assert canon[i].angle_deg == 0.0  # exactly: no warp
    assert canon[4].angle_deg in (180.0, -180.0)  # snapped to the pixel permutation
    assert abs(math.log(canon[6].scale) - logs[6]) < 0.05
    assert all(canon[i].scale == 1.0 for i in range(n) if i != 6)


def test_few_rotated_views_in_an_upright_set_get_pair_frames() -> None:
    """Two views of 40 rotated (90 deg, 2x smaller at -130 deg): the set stays upright
    (no view turned, the small one enlarged), and every pair of a rotated view with an
    upright one is matched again with the rotated view (not its neighbour) in the frame
    that undoes it."""
    rng = np.random.default_rng(2)
    n = 40
    phi = np.zeros(n)
    logs = np.zeros(n)
    phi[[3, 11]] = [-90.0, 130.0]
    logs[11] = math.log(2.0)
    pairs = [(i, i + k) for i in range(n) for k in (1, 2, 3) if i + k < n]
    edges = _edges(phi, logs, pairs, rng)
    canon = average_similarities(n, edges)
    assert all(c.angle_deg == 0.0 for c in canon), canon
    assert abs(math.log(canon[11].scale) - logs[11]) < 0.05
    assert all(c.is_identity for k, c in enumerate(canon) if k != 11), canon
    frames = pair_frames(edges, canon)
    odd = {p for p in pairs if 3 in p or 11 in p}
    assert {(f.i, f.j) for f in frames} == odd
    for f in frames:
        want = 3 if 3 in (f.i, f.j) else 11
        assert f.image == want
        assert abs((f.frame.angle_deg - phi[want] + 180) % 360 - 180) <= 7.5 + 1e-9
        assert f.frame.angle_deg % CanonicalConfig().pair_step_deg == 0.0
        assert abs(math.log(f.frame.scale) - logs[want]) < 0.1
    assert pair_frames(edges, canon, CanonicalConfig(pair_frames=False)) == []


def test_consistent_canonical_frames_need_no_pair_frames() -> None:
    """Where the averaged frames already make every pair consistent (a third rotated,
    turned by the averaging), no pair is matched again."""
    rng = np.random.default_rng(3)
    n = 12
    phi = np.where(np.arange(n) % 3 == 1, -90.0, 0.0)
    pairs = [(i, i + k) for i in range(n) for k in (1, 2) if i + k < n]
    edges = _edges(phi, np.zeros(n), pairs, rng)
    canon = average_similarities(n, edges)
    assert [c.angle_deg % 360.0 for c in canon] == [p % 360.0 for p in phi]
    assert pair_frames(edges, canon) == []


def test_upright_set_stays_identity_despite_drift() -> None:
    """Small relative rotations that drift along a chain (up to 60 deg end to end) leave
    every view unwarped: the matcher tolerates each pair's residual."""
    rng = np.random.default_rng(1)
    n = 12
    phi = np.linspace(0.0, 60.0, n)
    pairs = [(i, i + 1) for i in range(n - 1)] + [(i, i + 2) for i in range(n - 2)]
    canon = average_similarities(n, _edges(phi, np.zeros(n), pairs, rng, noise_deg=1.0))
    assert all(c.is_identity for c in canon), canon


def test_averaging_with_roll_over_360() -> None:
    """Every view rolled differently (no upright majority): relative angles recovered."""
    rng = np.random.default_rng(2)
    n = 40
    phi = rng.uniform(-180, 180, n)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))]
    canon = average_similarities(n, _edges(phi, np.zeros(n), pairs, rng), CanonicalConfig())
    got = np.array([c.angle_deg for c in canon])
    res = np.array([(got[i] - got[j] - (phi[i] - phi[j]) + 180) % 360 - 180 for i, j in pairs])
    # tolerance_deg (20) is what the grid matcher tolerates; snapping to multiples of 90 deg
    # (snap_deg 20 per view, so up to 40 between two views) leaves a few pairs above it
    assert (np.abs(res) < 20.0).mean() >= 0.9, res
    assert np.abs(res).max() < 40.0, res
    assert sum(c.is_identity for c in canon) < n // 2  # no upright majority to keep


def test_no_edges_identity() -> None:
    assert average_similarities(3, []) == [Canonical()] * 3


@pytest.mark.parametrize("canon", [Canonical(90.0, 1.0), Canonical(180.0, 1.0),
                                   Canonical(-37.0, 1.0), Canonical(25.0, 1.8),
                                   Canonical(0.0, 0.6)])
def test_canonical_warp_round_trip(canon: Canonical) -> None:
    img, mask = _textured(3, 200)
    out, m, M = canonical_warp(img, mask, canon)
    # a pixel of the warped mask maps back inside the source mask, and a source point
    # maps forward and back to itself
    pts = np.array([[100.0, 100.0], [57.3, 121.9], [140.2, 80.6]])
    fwd = pts @ M[:, :2].T + M[:, 2]
    assert np.abs(to_source(fwd, M) - pts).max() < 1e-4
    assert m.sum() == pytest.approx(mask.sum() * canon.scale**2, rel=0.05)
    rows, cols = np.nonzero(m)
    back = to_source(np.stack([cols, rows], 1).astype(np.float32), M)
    inside = mask[np.clip(np.rint(back[:, 1]).astype(int), 0, 199),
                  np.clip(np.rint(back[:, 0]).astype(int), 0, 199)]
    assert inside.mean() > 0.98
    # sampled values: the warped image at fwd equals the source at pts (bilinear)
    x, y = fwd[0]
    assert abs(float(out[int(round(y)), int(round(x))]) - float(img[100, 100])) < 0.08
    if canon.scale == 1.0 and canon.angle_deg % 90.0 == 0.0:  # exact pixel permutation
        assert np.isin(out[m], img[mask]).all()
        assert np.allclose(M[:, :2], np.rint(M[:, :2]))


def test_rotate_camera_matches_rotated_pixels() -> None:
    K = np.array([[1375.5, 0.0, 554.6], [0.0, 1374.5, 965.3], [0.0, 0.0, 1.0]])
    cam = CameraReference(np.eye(3), np.array([0.0, 0.0, 5.0]), K, 1080, 1920,
                          np.array([0.05, -0.08, -1e-3, 2e-4]))
    pts = np.random.default_rng(0).normal(size=(20, 3))
    for angle in (90.0, 180.0, 270.0):
        rot = rotate_camera(cam, angle)
        a = math.radians(angle)
        R2 = np.round([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        want = (cam.project(pts) - [540.0, 960.0]) @ R2.T + [rot.width / 2, rot.height / 2]
        assert np.abs(rot.project(pts) - want).max() < 1e-9
        assert (rot.width, rot.height) == ((1920, 1080) if angle != 180.0 else (1080, 1920))
    # the image itself: a pixel lands where the camera says
    img = np.zeros((6, 10), np.uint8)
    img[1, 7] = 255
    out = rotate_image(img, 90.0)
    y, x = np.argwhere(out == 255)[0]
    assert (x + 0.5, y + 0.5) == (4.5, 7.5)  # (7.5, 1.5) - (5, 3) turned + (3, 5)


def test_dropped_views_say_why() -> None:
    from sadnet_sfm.sfm.report import dropped_views

    names = ["a.png", "b.png", "c.png", "d.png"]
    why = dropped_views(names, [], {"a.png": 0, "b.png": 12, "c.png": 900, "d.png": 900},
                        {"c.png": 7, "d.png": 120}, min_points=30, min_inliers=15)
    assert list(why) == names
    assert "empty" in why["a.png"]
    assert why["b.png"].startswith("mask has 12 grid points (< 30")
    assert why["c.png"] == "no verified pair with >= 15 inliers (best: 7)"
    assert why["d.png"] == "not registered by the mapper (best verified pair: 120 inliers)"


def test_orientation_option_is_checked() -> None:
    from sadnet_sfm.sfm.pipeline import reconstruct_config_from_dict

    with pytest.raises(ValueError, match="orientation"):
        FeaturesConfig(orientation="rotated")
    conf = reconstruct_config_from_dict({"orientation": "upright",
                                         "canonical": {"snap_deg": 10.0}})
    assert conf.features.canonical.snap_deg == 10.0
    with pytest.raises(ValueError, match="unknown option"):
        reconstruct_config_from_dict({"canonical": {"snap": 1.0}})


def test_scene_roll_and_distance_ground_truth() -> None:
    """The generator's cameras carry the roll: the rolled scene's views differ from the
    upright ones by a rotation about each optical axis (same centres up to the distance)."""
    from sadnet_sfm.scenes.synthetic import make_cameras, scene_config

    up = scene_config(num_views=8)
    R0, t0 = make_cameras(up, np.random.default_rng(5))
    R2, t2 = make_cameras(scene_config(num_views=8, distance_range=2.0),
                          np.random.default_rng(5))
    c0 = -np.einsum("nji,nj->ni", R0, t0)
    c2 = -np.einsum("nji,nj->ni", R2, t2)
    d = np.linalg.norm(c2, axis=1) / np.linalg.norm(c0, axis=1)
    assert d.min() < 0.8 and d.max() > 1.25 and d.max() / d.min() <= 2.0 + 1e-9
    R1, t1 = make_cameras(scene_config(num_views=8, roll_deg=360.0), np.random.default_rng(5))
    assert np.allclose(-np.einsum("nji,nj->ni", R1, t1), c0)  # roll keeps the centres
    for i in range(8):
        assert np.allclose(R1[i][2], R0[i][2], atol=1e-9)  # same optical axis
        roll = np.degrees(np.arctan2(R0[i][0] @ R1[i][1], R0[i][0] @ R1[i][0]))
        assert abs((roll - 360.0 * ((0.618034 * i) % 1.0) + 180) % 360 - 180) < 1e-6


def test_pipeline_features_in_canonical_frame_map_back_to_original_pixels() -> None:
    """Features of a view described in its 90-deg canonical frame: each keypoint, mapped
    back to original pixels and then into the 90-deg-rotated image, has there exactly the
    descriptor computed in the canonical frame (the warp is a pixel permutation)."""
    from pathlib import Path

    from sadnet_sfm.features.base import get_descriptor
    from sadnet_sfm.sfm.backends import hdm_image_features
    from sadnet_sfm.sfm.config import ReconstructConfig

    img, mask = _textured(4, 160)
    img = np.rint(img * 255.0).astype(np.float32) / 255.0
    conf = ReconstructConfig()
    desc = get_descriptor("rootsift")
    f, kps, d = hdm_image_features(Path("."), "x.png", img, 1.0, mask, mask, desc, 128, conf,
                              Canonical(90.0, 1.0))
    assert len(kps) > 100 and np.isfinite(kps).all()
    rows = np.clip(np.rint(kps[:, 1]).astype(int), 0, 159)
    cols = np.clip(np.rint(kps[:, 0]).astype(int), 0, 159)
    assert mask[rows, cols].all()
    rotated = rotate_image(img, 90.0)
    # pixel centres: u' = Rot90 (u + 0.5 - c) + c - 0.5 (square image: c' = c = 80)
    kps2 = (kps + 0.5 - 80.0) @ np.array([[0.0, -1.0], [1.0, 0.0]]).T + 80.0 - 0.5
    assert np.abs(desc(rotated, kps2.astype(np.float32)) - d).max() < 1e-4
