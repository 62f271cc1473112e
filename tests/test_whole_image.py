"""Whole-image IR/visible registration: no HOL identity bias, robust transform choice."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from sadnet_sfm.features import get_descriptor
from sadnet_sfm.features import orient_ms as _orient_ms  # noqa: F401  (registers)
from sadnet_sfm.matching.guided import GuidedConfig, guided_hdm_match, whole_image_sroi
from sadnet_sfm.matching.hdm import extract_features
from sadnet_sfm.registration.pipeline import RegisterConfig, is_whole_image, register_images
from sadnet_sfm.registration.select import (
    block_folds,
    cv_errors,
    fit_control_transform,
    subsample_controls,
)
from sadnet_sfm.registration.warp import (
    fit_faded_tps,
    homography_backward_map,
    tps_backward_map,
)

W, H = 256, 192
#: ir_warp pixel p shows visible pixel HOM @ p (about 14 px of displacement)
HOM = np.array([[1.02, 0.01, 14.0], [-0.01, 0.99, -10.0], [1e-5, 0.0, 1.0]])


def _repeated_texture(seed: int = 0) -> np.ndarray:
    """float32 (H, W) in [0, 1]: a 24-px periodic tile, weak noise and a few ellipses (the
    repetition leaves only a few distinctive structures, as walls and fields do)."""
    rng = np.random.default_rng(seed)
    img = 0.6 * cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 1.5)
    tile = cv2.GaussianBlur(rng.random((24, 24)).astype(np.float32), (0, 0), 2.0)
    img += np.tile(tile, (H // 24 + 1, W // 24 + 1))[:H, :W]
    for _ in range(10):
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        ax = (int(rng.integers(4, 14)), int(rng.integers(4, 14)))
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(0.5, 1.5)),
                    -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return ((img - img.min()) / np.ptp(img)).astype(np.float32)


def _pair() -> tuple[np.ndarray, np.ndarray]:
    """(ir_warp, vi) float32: contrast-inverted, non-linear infrared warped by HOM."""
    vi = _repeated_texture()
    ir = 1.0 - vi**0.6
    ir_warp = cv2.warpPerspective(ir, HOM, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REFLECT)
    return ir_warp, vi


def _apply(hom: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.concatenate([p, np.ones((len(p), 1))], 1) @ hom.T
    return q[:, :2] / q[:, 2:3]


def test_whole_image_drops_hol_identity_bias():
    ir_warp, vi = _pair()
    desc = get_descriptor("folded_orient_ms")
    full = np.ones((H, W), bool)
    f0 = extract_features(ir_warp, full, desc, stride=8, refine="center")
    f1 = extract_features(vi, full, desc, stride=8, refine="center")
    assert whole_image_sroi(f0, f1, GuidedConfig().full_roi_fraction)

    def accuracy(conf: GuidedConfig) -> tuple[float, dict]:
        m, stats = guided_hdm_match(f0, f1, conf)
        p0, p1 = f0.keypoints[m[:, 0]], f1.keypoints[m[:, 1]]
        return float(np.mean(np.linalg.norm(_apply(HOM, p0) - p1, axis=1) < 8.0)), stats

    acc, stats = accuracy(GuidedConfig())
    assert stats["hol"] == 0 and stats["guided"] > 300 and acc > 0.9, (acc, stats)  # 1.0
    # the HOL term on a whole-image rectangle pulls the repeated texture to the identity
    acc_hol, stats_hol = accuracy(GuidedConfig(full_roi_hol=True))
    assert stats_hol["hol"] == 1 and acc_hol < 0.5, (acc_hol, stats_hol)  # 0.08


def test_box_sroi_keeps_hol():
    ir_warp, vi = _pair()
    desc = get_descriptor("folded_orient_ms")
    box = np.zeros((H, W), bool)
    box[40:150, 60:180] = True
    f0 = extract_features(ir_warp, box, desc, stride=8, refine="center")
    f1 = extract_features(vi, box, desc, stride=8, refine="center")
    assert not whole_image_sroi(f0, f1, 0.5)
    _, stats = guided_hdm_match(f0, f1, GuidedConfig())
    assert stats["hol"] == 1
    assert not is_whole_image(box, np.ones((H, W), bool), RegisterConfig())
    assert is_whole_image(np.ones((H, W), bool), np.ones((H, W), bool), RegisterConfig())
    with pytest.raises(ValueError, match="full_roi_fraction"):
        GuidedConfig(full_roi_fraction=0.0)
    with pytest.raises(ValueError, match="whole_image_transform"):
        RegisterConfig(whole_image_transform="affine")


def _bump(p: np.ndarray) -> np.ndarray:
    """A smooth non-rigid map (a Gaussian bump of 6 px on a shift), visible -> infrared."""
    d = 6.0 * np.exp(-np.sum((p - [300.0, 200.0]) ** 2, 1) / (2 * 90.0**2))
    return p + np.stack([8.0 + d, -5.0 + 0.5 * d], 1)


def _map_error(bmap: np.ndarray, truth, centre=None, radius: float = 0.0) -> float:
    """Median error of the map on an 8-px grid (within ``radius`` of ``centre`` if given)."""
    ys, xs = np.mgrid[0:480:8, 0:640:8]
    p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    err = np.linalg.norm(bmap[ys.ravel(), xs.ravel()] - truth(p), axis=1)
    if centre is not None:
        err = err[np.linalg.norm(p - centre, axis=1) < radius]
    return float(np.median(err))


def _strong_bump(p: np.ndarray) -> np.ndarray:
    """A non-rigid map whose bump (12 px) a 5-px homography gate cuts away."""
    d = 12.0 * np.exp(-np.sum((p - [420.0, 260.0]) ** 2, 1) / (2 * 70.0**2))
    return p + np.stack([6.0 + d, -4.0 - 0.5 * d], 1)


def test_tps_rejection_drops_scattered_wrong_controls_and_keeps_the_bend():
    rng = np.random.default_rng(2)
    vis = np.stack([rng.uniform(0, 640, 800), rng.uniform(0, 480, 800)], 1)
    ir = _strong_bump(vis) + rng.normal(0, 1.0, vis.shape)
    # 15 % scattered wrong dense matches, 8-20 px off in any direction
    wrong = rng.random(len(vis)) < 0.15
    ang = rng.uniform(0, 2 * np.pi, wrong.sum())
    ir[wrong] += rng.uniform(8, 20, wrong.sum())[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    shape = (480, 640)
    tps_map, _, _, _ = fit_control_transform(vis, ir, shape, "tps", 4.0)
    auto_map, auto_name, _, info = fit_control_transform(vis, ir, shape, "auto", 4.0,
                                                         gate_px=0.0, reject_k=2.0)
    gate_map, _, _, _ = fit_control_transform(vis, ir, shape, "auto", 4.0)  # the default
    e_tps, e_auto, e_gate = (_map_error(m, _strong_bump) for m in (tps_map, auto_map, gate_map))
    c_auto, c_gate = (_map_error(m, _strong_bump, (420.0, 260.0), 60.0)
                      for m in (auto_map, gate_map))
    assert auto_name == "tps" and info["gated"] >= 0.9 * wrong.sum(), info
    assert e_auto < 0.8 and e_auto < e_tps, (e_auto, e_tps)
    # the homography gate drops the right controls of the bend with the wrong ones (near
    # the bend the rest of the error is the smoothing the noise level asks for)
    assert c_auto < 0.5 * c_gate and c_gate > 6.0, (c_auto, c_gate)


def test_auto_transform_rejects_wrong_cluster_and_keeps_tps():
    rng = np.random.default_rng(1)
    vis = np.stack([rng.uniform(0, 640, 700), rng.uniform(0, 480, 700)], 1)
    ir = _bump(vis) + rng.normal(0, 1.0, vis.shape)
    # a cluster of self-consistent wrong matches (a wrong grid prediction the dense stage
    # followed): 20 % of the controls, 12 px off. The TPS residual rejection cannot tell
    # it from a bend; the homography gate of the default can.
    cluster = np.linalg.norm(vis - [520.0, 380.0], axis=1) < 110
    ir[cluster] += [12.0, 7.0]
    shape = (480, 640)
    tps_map, name, _, _ = fit_control_transform(vis, ir, shape, "tps", 4.0)
    auto_map, auto_name, _, info = fit_control_transform(vis, ir, shape, "auto", 4.0)
    hom_map, _, _, _ = fit_control_transform(vis, ir, shape, "homography", 4.0)
    e_tps, e_auto, e_hom = (_map_error(m, _bump) for m in (tps_map, auto_map, hom_map))
    assert info["gated"] >= cluster.sum() * 0.9, info
    assert auto_name == "tps" and e_auto < 1.0, (auto_name, info, e_auto)
    assert e_auto < e_hom, (e_auto, e_hom)  # the bump: TPS beats the homography
    # inside the wrong cluster the plain TPS follows it, the gated one does not
    c_tps, c_auto = (_map_error(m, _bump, (520.0, 380.0), 90.0) for m in (tps_map, auto_map))
    assert c_auto < 1.5 < 6.0 < c_tps, (c_auto, c_tps)


def test_auto_transform_picks_homography_for_a_plane():
    rng = np.random.default_rng(2)
    vis = np.stack([rng.uniform(0, 640, 400), rng.uniform(0, 480, 400)], 1)
    hom = np.array([[1.01, 0.02, 9.0], [-0.01, 0.98, -6.0], [2e-5, -1e-5, 1.0]])
    ir = _apply(hom, vis) + rng.normal(0, 2.0, vis.shape)
    bmap, name, reg, info = fit_control_transform(vis, ir, (480, 640), "auto", 2.0)
    errs = info["cv_px"]
    assert set(errs) == {"tps", "homography"} and np.isfinite(list(errs.values())).all()
    assert _map_error(bmap, lambda p: _apply(hom, p)) < 0.6, (name, errs)


def test_select_helpers():
    pts = np.random.default_rng(0).uniform(0, 100, (500, 2))
    folds = block_folds(pts, folds=5, blocks=4)
    assert folds.shape == (500,) and set(np.unique(folds)) == set(range(5))
    a, b = subsample_controls(pts, pts + 1, 100)
    assert len(a) == 100 and np.allclose(b - a, 1)
    errs = cv_errors(pts, pts + [2.0, -1.0], 1.0)
    assert errs["tps"] < 0.1 and errs["homography"] < 0.1
    with pytest.raises(ValueError, match="transform"):
        fit_control_transform(pts, pts, (100, 100), "affine", 1.0)


def test_faded_tps_is_the_global_model_far_from_the_controls():
    """Controls only in the top-left quarter of a bent map: near them the faded fit follows
    the bend like the TPS, far from them (> 5 fade lengths) it is the global homography,
    where the plain TPS extrapolates the bend."""
    rng = np.random.default_rng(4)
    vis = np.stack([rng.uniform(20, 300, 600), rng.uniform(20, 220, 600)], 1)
    ir = _strong_bump(vis + [260.0, 140.0]) - [260.0, 140.0]  # the bump's centre at (160, 120)
    ir += rng.normal(0, 0.3, vis.shape)
    shape = (480, 640)
    cv2.setRNGSeed(0)
    faded = fit_faded_tps(vis, ir, 30.0, 0.3)
    hom_map = homography_backward_map(faded.hom, shape)
    fmap = faded.grid(*shape)
    far = (slice(420, 480), slice(560, 640))  # >= 200 px from every control
    assert np.abs(fmap[far] - hom_map[far]).max() < 1e-3
    ctrl_err = np.linalg.norm(faded(vis) - ir, axis=1)
    assert np.median(ctrl_err) < 0.4, np.median(ctrl_err)
    hom_err = np.linalg.norm(_apply(faded.hom, vis) - ir, axis=1)
    assert np.median(hom_err) > 1.5  # the bend is in the residual, not in the homography
    tps_map, _ = tps_backward_map(vis, ir, shape, reg="ubre", noise_std=0.3)
    assert np.abs(tps_map[far] - hom_map[far]).max() > 2.0  # the TPS extrapolates the bend
    # the "auto" path without its homography gate: the same faded fit where TPS wins
    bmap, name, _, _ = fit_control_transform(vis, ir, shape, "auto", 0.3, gate_px=0.0,
                                             fade_px=30.0)
    assert name == "tps+fade"
    assert np.abs(bmap - fmap).max() < 0.05
    _, name_cv, _, info = fit_control_transform(vis, ir, shape, "auto", 0.3, fade_px=30.0,
                                                fade_select=True)
    assert set(info["cv_px"]) == {"tps", "homography", "fade"}
    assert name_cv in ("tps", "tps+fade", "homography")
    with pytest.raises(ValueError, match="fade_px"):
        fit_faded_tps(vis, ir, 0.0, 0.3)
    with pytest.raises(ValueError, match="model"):
        fit_faded_tps(vis, ir, 30.0, 0.3, model="similarity")


def test_register_images_whole_image():
    ir_warp, vi = _pair()
    full = np.ones((H, W), bool)
    res = register_images((ir_warp * 255).astype(np.uint8), (vi * 255).astype(np.uint8), full,
                          full, RegisterConfig(working_height=H))
    assert res.match_stats["hol"] == 0
    ys, xs = np.mgrid[16:H - 16:4, 16:W - 16:4]
    q = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    # backward map: visible pixel -> infrared (ir_warp) pixel = HOM^-1 q
    err = np.linalg.norm(res.backward_map[ys.ravel(), xs.ravel()] - _apply(np.linalg.inv(HOM), q),
                         axis=1)
    assert np.median(err) < 1.5, (np.median(err), res.transform)


IR_VIS = Path(__file__).resolve().parents[2] / "shared" / "data" / "ir_vis"


@pytest.mark.slow
@pytest.mark.skipif(not (IR_VIS / "tno").is_dir(), reason=f"TNO pairs not found at {IR_VIS}")
def test_whole_image_dev_pair(tmp_path):
    """One synthetic-warp TNO pair of the dev set (tno_01, not among the pairs the
    whole-image settings were chosen on), whole image as sROI. Measured here: HDM accuracy
    0.50 (0.14 with HOL), registered EPE 5.47 px (no registration ~14 px); the best
    transform of dense SIFT's matches 5.23 px, so issue 15's "below every other method"
    is not met on this pair (xfail, so that reaching it shows)."""
    from datasets.ir_vis_dev import write_dev_set
    from sadnet_sfm.registration.eval_matching import eval_matching

    write_dev_set(tmp_path / "dev", IR_VIS, limit=1)
    res = eval_matching(tmp_path / "dev", tmp_path / "out", roi="full",
                        methods=("hdm", "dense_sift"))
    hdm, sift = res["methods"]["hdm"], res["methods"]["dense_sift"]
    assert res["per_pair"]["hdm"][0]["epe_fallback"] is False
    assert hdm["accuracy"] > 0.4 and hdm["mean_correct"] > 600, hdm  # with HOL: 0.14, 440
    reg = hdm["epe_registered_median_px"]
    assert reg < 0.5 * res["epe_none_median_px"], (reg, res["epe_none_median_px"])
    best_sift = min(v for k, v in sift.items() if k.startswith("epe_") and k.endswith("_px")
                    and isinstance(v, float))
    if reg >= best_sift:
        pytest.xfail(f"registered EPE {reg:.2f} px >= dense SIFT's best {best_sift:.2f} px")
