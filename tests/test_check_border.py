"""The silhouette check near the image border (sadnet_sfm/sfm/check/): a mask that ends
short of where the object leaves the image (an automatic mask's usual error there) must
not make a right camera inconsistent, and a wrong camera stays inconsistent."""

from __future__ import annotations

import cv2
import numpy as np

from sadnet_sfm.sfm.check import ModelCheckConfig, mask_outline, tangency_errors

SIZE = 400
K = np.array([[500.0, 0.0, SIZE / 2], [0.0, 500.0, SIZE / 2], [0.0, 0.0, 1.0]])
SPHERES = [((0.0, 0.0, 0.0), 1.0), ((1.5, 0.2, 0.3), 0.5), ((-0.3, 0.9, 0.8), 0.4)]


def _camera(azimuth_deg: float, elevation_deg: float, dist: float = 6.0):
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    centre = dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def _render(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """bool (SIZE, SIZE) silhouette of the spheres (COLMAP pixel convention)."""
    d = np.random.default_rng(0).normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    img = np.zeros((SIZE, SIZE), np.uint8)
    for c, r in SPHERES:
        x = ((np.asarray(c) + r * d) @ R.T + t) @ K.T
        hull = cv2.convexHull((x[:, :2] / x[:, 2:] - 0.5).astype(np.float32))
        cv2.fillConvexPoly(img, np.round(hull).astype(np.int32), 1)
    return img.astype(bool)


def _F(P0, P1) -> np.ndarray:
    (R0, t0), (R1, t1) = P0, P1
    R = R1 @ R0.T
    t = t1 - R @ t0
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    return Kinv.T @ tx @ R @ Kinv


def _short_of_the_border(mask: np.ndarray, cut: int, gap: int) -> np.ndarray:
    """The image ends ``cut`` rows above the object's bottom; the mask ends ``gap`` rows
    above the image's last row."""
    bottom = np.argwhere(mask.any(axis=1))[-1, 0]
    out = mask[: bottom - cut].copy()
    out[-gap:] = False
    return out


def test_a_mask_ending_short_of_the_border_keeps_a_right_camera_consistent() -> None:
    P0, P1 = _camera(0, 20), _camera(80, 10)
    m0 = _render(*P0)
    conf = ModelCheckConfig()
    short = _short_of_the_border(m0, cut=30, gap=12)
    diag = float(np.hypot(*short.shape))
    assert 12 < conf.border_rel * diag  # the gap is within the default margin
    o1 = mask_outline(_render(*P1), conf.border_px, conf.border_rel)
    F = _F(P0, P1)
    old = tangency_errors(F, mask_outline(short, conf.border_px), o1, max_error_px=2.0)
    new = tangency_errors(F, mask_outline(short, conf.border_px, conf.border_rel), o1,
                          max_error_px=2.0)
    assert not old.consistent  # the tangent at the mask's false end is used without it
    assert new.consistent and np.isfinite(new.errors_px).sum() == 1


def test_the_margin_still_rejects_a_wrong_camera() -> None:
    conf = ModelCheckConfig()
    P0, P1 = _camera(0, 20), _camera(80, 10)
    R1, t1 = P1
    S = np.diag([-1.0, -1.0, 1.0])  # turned by 180 deg about the vertical axis: a ghost
    o0 = mask_outline(_render(*P0), conf.border_px, conf.border_rel)
    o1 = mask_outline(_render(*P1), conf.border_px, conf.border_rel)
    assert not o0.on_border.any() and not o1.on_border.any()  # nothing near the border
    assert tangency_errors(_F(P0, P1), o0, o1, max_error_px=2.0).consistent
    assert not tangency_errors(_F(P0, (R1 @ S, t1)), o0, o1, max_error_px=2.0).consistent
