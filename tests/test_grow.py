"""Seed and grow with an acceptance test (registration.grow) on a synthetic cross-modal pair
with a known smooth deformation, a flat region and a striped region."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sadnet_sfm.registration.grow import GrowConfig, far_fraction, grow_controls
from sadnet_sfm.registration.select import subsample_controls
from sadnet_sfm.registration.tps import fit_tps

H, W = 200, 280
FLAT = (slice(0, 90), slice(180, 280))  # rows, cols: constant in both images
STRIPES = (slice(110, 200), slice(180, 280))  # vertical stripes of period 6 px


def _ir_to_vis(p: np.ndarray) -> np.ndarray:
    """Known deformation (infrared px -> visible px): two smooth bumps of 6-7 px."""
    x, y = p[..., 0], p[..., 1]

    def bump(cx, cy, s):
        return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * s * s))

    dx = 6.0 * bump(110, 70, 45.0) - 7.0 * bump(190, 150, 50.0) + 2.0
    dy = -6.0 * bump(160, 60, 50.0) + 1.5
    return np.stack([x + dx, y + dy], -1)


def _vis_to_ir(q: np.ndarray) -> np.ndarray:
    p = np.asarray(q, np.float64).copy()
    for _ in range(60):
        p = p + (q - _ir_to_vis(p))
    return p


def _make_pair():
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.normal(size=(H, W)).astype(np.float32), (0, 0), 2.0)
    vis = ((noise - noise.min()) / (noise.max() - noise.min())).astype(np.float32)
    vis[FLAT] = 0.5
    xs = np.arange(W)[STRIPES[1]]
    vis[STRIPES] = (0.5 + 0.4 * np.sin(2 * np.pi * xs / 6.0))[None, :]
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    g = _ir_to_vis(np.stack([xs, ys], -1)).astype(np.float32)
    # "infrared": inverted, non-linear intensity of the visible image, deformed
    ir = cv2.remap(1.0 - vis**0.7, g[..., 0], g[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REFLECT)
    # seeds: exact correspondences on a 4 px grid in the left quarter only
    sy, sx = np.mgrid[10 : H - 10 : 4, 10:70:4]
    seed_vis = np.stack([sx.ravel(), sy.ravel()], 1).astype(np.float64)
    seed_ir = _vis_to_ir(seed_vis)
    return ir, vis, seed_vis, seed_ir


@pytest.fixture(scope="module")
def pair():
    return _make_pair()


def _in(region, pts: np.ndarray) -> np.ndarray:
    rows, cols = region
    x, y = pts[:, 0], pts[:, 1]
    return (x >= cols.start) & (x < cols.stop) & (y >= rows.start) & (y < rows.stop)


#: the flat and striped regions more than a window half side (16 px) from the texture
FLAT_INNER = (slice(0, 74), slice(196, 280))
STRIPES_INNER = (slice(126, 200), slice(196, 280))
STRICT = GrowConfig(rounds=40, half_patch=16)
LOOSE = GrowConfig(rounds=40, half_patch=16, max_peak_ratio=1.0, min_sharpness=0.0,
                   backward_tol_px=0.0)


@pytest.fixture(scope="module")
def grown(pair):
    ir, vis, seed_vis, seed_ir = pair
    mask = np.ones((H, W), bool)
    return {name: grow_controls(ir, vis, mask, seed_vis, seed_ir, conf)
            for name, conf in (("strict", STRICT), ("loose", LOOSE))}


def _grown_errors(seed_vis: np.ndarray, v: np.ndarray, i: np.ndarray):
    n0 = len(seed_vis)
    gv, gi = v[n0:].astype(np.float64), i[n0:].astype(np.float64)
    return gv, np.linalg.norm(gi - _vis_to_ir(gv), axis=1)


def _map_error(v: np.ndarray, i: np.ndarray, region: np.ndarray) -> float:
    """Median error (px) over ``region`` of the TPS of the controls against the truth."""
    ys, xs = np.mgrid[0:H:2, 0:W:2]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    tps = fit_tps(*subsample_controls(np.asarray(v, np.float64), np.asarray(i, np.float64),
                                      1000), reg="ubre", noise_std=1.0)
    err = np.linalg.norm(tps(p) - _vis_to_ir(p), axis=1)
    return float(np.median(err[region[ys.ravel(), xs.ravel()]]))


def test_grow_covers_the_textured_image_accurately(pair, grown):
    ir, vis, seed_vis, seed_ir = pair
    textured = np.ones((H, W), bool)
    textured[FLAT] = textured[STRIPES] = False
    v, i, info = grown["strict"]
    assert np.array_equal(v[: len(seed_vis)], seed_vis.astype(np.float32))
    gv, err = _grown_errors(seed_vis, v, i)
    # measured: 1939 grown in 22 rounds, error median 0.18 px, p90 0.41; the textured
    # area farther than 40 px from a control 0.44 -> 0.00; the TPS of the controls over the
    # textured area: 1.24 px from the seeds alone, 0.13 px with the grown controls
    assert info["grown"] == len(gv) > 1000
    assert np.median(err) < 0.4 and np.percentile(err, 90) < 0.8
    assert far_fraction(seed_vis, textured, 40.0) > 0.4
    assert far_fraction(v, textured, 40.0) < 0.05 and gv[:, 0].max() > 250
    assert _map_error(v, i, textured) < 0.3 * _map_error(seed_vis, seed_ir, textured)


def test_acceptance_test_keeps_out_of_stripes_and_flat_regions(pair, grown):
    seed_vis = pair[2]
    gv, err = _grown_errors(seed_vis, *grown["strict"][:2])
    lv, lerr = _grown_errors(seed_vis, *grown["loose"][:2])
    # measured: strict 0 controls in the stripes, 14 in the flat region; without the
    # test 40 in the stripes (53 % more than 1.5 px off, p90 3.3 px: a period is 6 px)
    # and 38 in the flat region
    assert _in(STRIPES_INNER, gv).sum() <= 5
    loose_stripes = _in(STRIPES_INNER, lv)
    assert loose_stripes.sum() > 20 and (lerr[loose_stripes] > 1.5).mean() > 0.3
    assert _in(FLAT_INNER, gv).sum() < 0.6 * _in(FLAT_INNER, lv).sum()


def test_grow_off_and_config_validation(pair):
    ir, vis, seed_vis, seed_ir = pair
    mask = np.ones((H, W), bool)
    v, i, info = grow_controls(ir, vis, mask, seed_vis, seed_ir, GrowConfig())
    assert info["grown"] == 0 and info["rounds"] == 0 and len(v) == len(seed_vis)
    for bad in ({"rounds": -1}, {"radius": 0}, {"ambiguity_radius": 4},
                {"max_peak_ratio": 0.0}, {"max_tries": 0}, {"step_px": 0.0}):
        with pytest.raises(ValueError, match="GrowConfig"):
            GrowConfig(**bad)


def test_auto_gate_keeps_trusted_controls():
    """``fit_control_transform(..., trusted=...)``: the homography gate of "auto" is fitted
    on the untrusted controls and never drops a trusted one."""
    from sadnet_sfm.registration.select import fit_control_transform

    rng = np.random.default_rng(0)
    vis = rng.uniform(0, 200, (300, 2))
    ir = vis + np.array([3.0, -2.0])
    bent = vis[:, 0] > 150  # a bend the homography does not follow: 0 -> 20 px
    ir[bent, 1] += 20.0 * (vis[bent, 0] - 150.0) / 50.0
    trusted = bent.copy()
    _, _, _, info = fit_control_transform(vis, ir, (200, 200), "auto", 1.0)
    _, _, _, info_t = fit_control_transform(vis, ir, (200, 200), "auto", 1.0, trusted=trusted)
    assert info["gated"] >= 0.6 * bent.sum()  # measured: the plain gate drops 69 of 85
    assert info_t["gated"] == 0  # trusted: kept, and the rest fits the homography
