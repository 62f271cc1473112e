"""End-to-end IR -> visible registration on a synthetic pair with a known warp, plus the
msrs_flow protocol helpers (real data, skipped when absent)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sadnet_sfm.fusion.metrics import epe
from sadnet_sfm.registration.pipeline import RegisterConfig, register, register_images

MSRS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ir_vis" / "msrs_flow"
IR_SCALE = 0.8  # the infrared camera has a smaller image (different size and resolution)


def _displacement(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth non-rigid part (vis px) of the infrared -> visible mapping."""
    return (4.0 * np.sin(x / 37.0 + 0.3) * np.cos(y / 45.0),
            3.0 * np.cos(x / 51.0) * np.sin(y / 33.0 + 1.0))


def _ir_to_vis(p: np.ndarray) -> np.ndarray:
    """G: infrared pixel -> visible pixel (scale + smooth warp + shift)."""
    x = (p[..., 0] + 0.5) / IR_SCALE - 0.5
    y = (p[..., 1] + 0.5) / IR_SCALE - 0.5
    dx, dy = _displacement(x, y)
    return np.stack([x + dx + 6.0, y + dy - 4.0], axis=-1)


def _vis_to_ir(q: np.ndarray) -> np.ndarray:
    """G^-1 by fixed-point iteration (G is a contraction after scaling)."""
    p = (q + 0.5) * IR_SCALE - 0.5
    for _ in range(60):
        p = p + IR_SCALE * (q - _ir_to_vis(p))
    return p


@pytest.fixture(scope="module")
def synthetic_pair():
    rng = np.random.default_rng(7)
    h, w = 240, 320
    noise = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 3.0)
    tex = (noise - noise.min()) / (noise.max() - noise.min())
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    person = ((xx - 160) / 45.0) ** 2 + ((yy - 120) / 70.0) ** 2 <= 1.0
    grey = np.where(person, 0.25 + 0.6 * tex, 0.15 + 0.5 * tex)
    vis = np.stack([grey, 0.8 * grey + 0.1, 0.6 * grey], -1)
    vis = (np.clip(vis, 0, 1) * 255).astype(np.uint8)
    # "infrared": non-linear intensity, inverted in the left half, hot person
    ir_vis_frame = np.where(xx < 150, 1.0 - grey**0.7, grey**1.5) + 0.25 * person
    ir_vis_frame = np.clip(ir_vis_frame, 0, 1).astype(np.float32)
    hi, wi = int(round(h * IR_SCALE)), int(round(w * IR_SCALE))
    py, px = np.mgrid[0:hi, 0:wi].astype(np.float64)
    g = _ir_to_vis(np.stack([px, py], -1)).astype(np.float32)
    ir = cv2.remap(ir_vis_frame, g[..., 0], g[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REFLECT)
    ir = (ir * 255).astype(np.uint8)
    # sROIs by the evaluation protocol: a box on each image, the infrared one is the bbox
    # of the infrared pixels whose visible point lies in the visible box
    x0, y0, x1, y1 = 110, 45, 210, 195
    vis_mask = np.zeros((h, w), bool)
    vis_mask[y0:y1 + 1, x0:x1 + 1] = True
    inside = (g[..., 0] >= x0) & (g[..., 0] <= x1) & (g[..., 1] >= y0) & (g[..., 1] <= y1)
    rows, cols = np.nonzero(inside)
    ir_mask = np.zeros((hi, wi), bool)
    ir_mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1] = True
    gt = _vis_to_ir(np.stack([xx, yy], -1).astype(np.float64)).astype(np.float32)
    return ir, vis, ir_mask, vis_mask, gt


def test_register_images_recovers_warp(synthetic_pair):
    ir, vis, ir_mask, vis_mask, gt = synthetic_pair
    res = register_images(ir, vis, ir_mask, vis_mask, RegisterConfig(working_height=240))
    assert res.backward_map.shape == vis.shape[:2] + (2,)
    assert res.warped_ir.shape == vis.shape[:2]
    assert res.inliers.sum() >= 50
    inner = np.zeros_like(vis_mask)
    inner[60:181, 125:196] = True  # the sROI without its outer margin
    e = epe(res.backward_map, gt, inner)
    assert e["median"] < 1.0 and e["mean"] < 1.5, e  # measured 0.24 / 0.34 px
    assert res.num_dense > 100 and len(res.control_vis) == res.num_dense  # dense stage ran
    err = np.linalg.norm(_ir_to_vis(res.pts_ir.astype(np.float64)) - res.pts_vis, axis=1)
    assert np.mean(err[res.inliers] < 3.0) > 0.9


def test_inlier_scale_ratio():
    from sadnet_sfm.registration.pipeline import inlier_scale_ratio

    rng = np.random.default_rng(3)
    vis = rng.uniform(0, 200, size=(60, 2))
    c, s = np.cos(0.1), np.sin(0.1)
    ir = 1.3 * vis @ np.array([[c, -s], [s, c]]).T + np.array([5.0, -7.0])
    ir[:10] = rng.uniform(0, 200, size=(10, 2))  # outliers do not move the median
    assert inlier_scale_ratio(ir, vis) == pytest.approx(1.3, abs=0.02)
    assert inlier_scale_ratio(ir[:2], vis[:2]) is None


def test_register_rescale_pass_different_field_of_view(synthetic_pair):
    """The infrared camera sees less of the scene (cropped rows): resize='height' leaves
    the object 1.26x larger in the infrared working image; the rescale pass enlarges the
    visible one and matches again."""
    from dataclasses import replace

    ir, vis, ir_mask, vis_mask, gt = synthetic_pair
    top, bottom = 20, 172
    ir_c, mask_c = ir[top:bottom], ir_mask[top:bottom]
    gt_c = gt - np.array([0.0, top], np.float32)
    from sadnet_sfm.matching.guided import DenseConfig

    conf = RegisterConfig(working_height=240, dense=DenseConfig(stride=0))  # fast: grid TPS
    res = register_images(ir_c, vis, mask_c, vis_mask, conf)
    off = register_images(ir_c, vis, mask_c, vis_mask, replace(conf, rescale_tol=0.0))
    assert off.rescale is None
    assert res.rescale is not None and res.rescale["kept"]
    assert res.rescale["ratio"] == pytest.approx(240 / 152 * IR_SCALE, abs=0.06)
    assert res.rescale["ir_factor"] == 1.0 and res.rescale["vis_factor"] > 1.2
    assert res.scales["vis"][0] > 1.2 and res.backward_map.shape == vis.shape[:2] + (2,)
    inner = np.zeros_like(vis_mask)
    inner[60:181, 125:196] = True
    e_on = epe(res.backward_map, gt_c, inner)["median"]
    e_off = epe(off.backward_map, gt_c, inner)["median"]
    assert e_on < 0.75 and e_on < e_off, (e_on, e_off)  # measured 0.64 vs 0.79 px
    assert res.inliers.sum() > 1.3 * off.inliers.sum()  # 345 vs 210


def test_register_homography_ablation(synthetic_pair):
    ir, vis, ir_mask, vis_mask, gt = synthetic_pair
    res = register_images(ir, vis, ir_mask, vis_mask,
                          RegisterConfig(working_height=240, transform="homography"))
    assert res.transform == "homography"
    assert epe(res.backward_map, gt, vis_mask)["median"] < 5.0


def test_register_writes_outputs(synthetic_pair, tmp_path):
    ir, vis, ir_mask, vis_mask, _ = synthetic_pair
    cv2.imwrite(str(tmp_path / "ir.png"), ir)
    cv2.imwrite(str(tmp_path / "vis.png"), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "vis_mask.png"), vis_mask.astype(np.uint8) * 255)
    out = tmp_path / "out"
    rep = register(tmp_path / "ir.png", tmp_path / "vis.png", out, ir_roi=ir_mask,
                   vis_roi=tmp_path / "vis_mask.png", conf=RegisterConfig(working_height=240))
    for name in ("warped_ir.png", "fused.png", "matches.png", "report.json", "config.json"):
        assert (out / name).is_file(), name
    warped = cv2.imread(str(out / "warped_ir.png"), cv2.IMREAD_UNCHANGED)
    assert warped.shape == vis.shape[:2]
    assert cv2.imread(str(out / "fused.png")).shape == vis.shape
    disk = json.loads((out / "report.json").read_text())
    assert disk["num_matches"] == rep["num_matches"] >= disk["num_inliers"] > 0
    assert disk["transform"] == "tps"
    assert disk["num_dense_matches"] > 0
    assert set(disk["metrics"]) == {"AG", "CE", "EI", "MI", "SSIM", "CT"}
    assert "total" in disk["timings_s"]
    with pytest.raises(FileExistsError):
        register(tmp_path / "ir.png", tmp_path / "vis.png", out)


def test_register_fails_loudly_on_empty_sroi(synthetic_pair):
    ir, vis, ir_mask, vis_mask, _ = synthetic_pair
    with pytest.raises(ValueError, match="empty"):
        register_images(ir, vis, np.zeros_like(ir_mask), vis_mask)


@pytest.mark.skipif(not MSRS.is_dir(), reason=f"msrs_flow data not found at {MSRS}")
def test_msrs_protocol():
    from sadnet_sfm.registration import msrs

    names, skipped = msrs.evaluation_pairs(MSRS)
    assert len(names) == 13 and len(skipped) == 7  # people in 13 boxes_vi files
    pair = msrs.load_pair(MSRS, names[0])
    h, w = pair.ir_warp.shape
    assert pair.gt.shape == (h, w, 2) and pair.vi.shape == (h, w, 3)
    ir_mask, vi_mask = msrs.sroi_masks(pair)
    assert ir_mask.any() and vi_mask.any()
    # the ground truth is self-consistent: gt at p is counted correct, +10 px is not
    p = np.array([[100.0, 200.0], [320.5, 240.25]])
    q = msrs.lookup(pair.gt, p)
    assert msrs.is_correct(p, q, pair.gt).all()
    assert not msrs.is_correct(p, q + [10.0, 0.0], pair.gt).any()
    assert not msrs.is_correct(np.array([[-5.0, 3.0]]), np.zeros((1, 2)), pair.gt)[0]
    inv = msrs.invert_map(pair.gt)
    back = msrs.lookup(pair.gt, inv[100:380:20, 100:540:20].reshape(-1, 2))
    ys, xs = np.mgrid[100:380:20, 100:540:20]
    assert np.abs(back - np.stack([xs.ravel(), ys.ravel()], 1)).max() < 0.05


@pytest.mark.slow
@pytest.mark.skipif(not MSRS.is_dir(), reason=f"msrs_flow data not found at {MSRS}")
def test_msrs_day_pairs_register(tmp_path):
    """Real pairs (daytime: the person is visible in both images), via the one evaluation
    path (eval_matching, which uses the registration pipeline's matcher and fine level)."""
    from sadnet_sfm.registration.eval_matching import eval_matching

    res = eval_matching(MSRS, tmp_path / "out", methods=["hdm"],
                        names=["00081D.png", "00085D.png"])
    assert res["num_pairs"] == 2 and res["num_skipped"] == 0
    hdm = res["methods"]["hdm"]
    assert hdm["accuracy"] > 0.75 and hdm["mean_correct"] > 80
    assert hdm["epe_median_px"] < 5.0 and hdm["epe_fine_median_px"] < 5.0
    assert hdm["epe_dense_median_px"] < 4.0 and hdm["num_dense_per_pair"] > 50  # 3.41, 388


def test_folded_descriptor_is_contrast_inversion_invariant():
    from sadnet_sfm.features.base import get_descriptor
    from sadnet_sfm.features.crossmodal import FoldedDenseSIFT  # noqa: F401  (registers)

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 1, (64, 80)).astype(np.float32), (0, 0), 2.0)
    desc = get_descriptor("dense_sift_folded")
    kps = np.array([[30.0, 30.0], [50.5, 25.25], [2.0, 3.0]], np.float32)
    d = desc(img, kps)
    assert d.shape == (3, 128) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(desc(1.0 - img, kps), d, atol=1e-5)
    other = desc(img, kps + 12.0)
    assert (d * other).sum(1)[:2].max() < 0.95  # it is not constant


def test_config_from_dict_and_sroi_spec(synthetic_pair, tmp_path):
    from sadnet_sfm.config import from_dict, to_dict
    from sadnet_sfm.registration.pipeline import SroiSpec, resolve_sroi

    conf = from_dict(RegisterConfig, {"transform": "homography",
                                      "guided": {"stage1": {"theta": 0.1}},
                                      "fine": {"radius": 4}, "dense": {"stride": 0}})
    assert conf.guided.stage1.theta == 0.1 and to_dict(conf)["guided"]["stage1"]["theta"] == 0.1
    assert conf.fine.radius == 4 and conf.dense.stride == 0
    assert to_dict(conf)["dense"]["stride"] == 0
    with pytest.raises(ValueError, match="tps_reg"):
        RegisterConfig(tps_reg="loo")
    with pytest.raises(ValueError, match="unknown option"):
        from_dict(RegisterConfig, {"tps_lambda": 1.0})
    with pytest.raises(ValueError, match="transform"):
        RegisterConfig(transform="affine")
    ir, _, ir_mask, _, _ = synthetic_pair
    rows, cols = np.nonzero(ir_mask)
    box = np.array([[cols.min(), rows.min(), cols.max(), rows.max()]], np.float32)
    hot = resolve_sroi(SroiSpec("boxes", {"boxes": box, "tighten": "hot"}), ir)
    assert hot.any() and not (hot & ~ir_mask).any() and hot.sum() < ir_mask.sum()
    assert resolve_sroi(None, ir).all()


def test_register_cli_style_boxes(synthetic_pair, tmp_path):
    from sadnet_sfm.registration.pipeline import cli_sroi_specs

    ir, vis, ir_mask, vis_mask, _ = synthetic_pair
    cv2.imwrite(str(tmp_path / "ir.png"), ir)
    cv2.imwrite(str(tmp_path / "vis.png"), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
    for name, m in (("ir", ir_mask), ("vis", vis_mask)):
        rows, cols = np.nonzero(m)
        h, w = m.shape
        cx, cy = (cols.min() + cols.max() + 1) / 2 / w, (rows.min() + rows.max() + 1) / 2 / h
        bw, bh = (cols.max() - cols.min() + 1) / w, (rows.max() - rows.min() + 1) / h
        (tmp_path / f"{name}.txt").write_text(f"0 {cx} {cy} {bw} {bh}\n2 0.1 0.1 0.05 0.05\n")
    rep = register(tmp_path / "ir.png", tmp_path / "vis.png", tmp_path / "out",
                   ir_boxes=tmp_path / "ir.txt", vis_boxes=tmp_path / "vis.txt",
                   conf=RegisterConfig(working_height=240))
    assert rep["sroi_pixels"]["vis"] == vis_mask.sum()  # class 2 box filtered out
    assert rep["num_inliers"] >= 50
    with pytest.raises(ValueError, match="needs the ir mask"):
        cli_sroi_specs("masks", vis_mask=tmp_path / "m.png")
    with pytest.raises(ValueError, match="ambiguous|both a mask and boxes"):
        cli_sroi_specs(None, ir_mask=tmp_path / "m.png", ir_boxes=tmp_path / "ir.txt")
    assert cli_sroi_specs(None)[0].source == "full"


def test_register_cli_tighten_and_rescale_flags(monkeypatch, tmp_path):
    import sadnet_sfm.registration.pipeline as rp
    from sadnet_sfm.cli import main

    seen = {}

    def fake_register(ir, vis, out, conf=None, **kw):
        seen["conf"], seen["kw"] = conf, kw
        return {}

    monkeypatch.setattr(rp, "register", fake_register)
    assert main(["register", "ir.png", "vis.png", "--out", str(tmp_path / "o"), "--ir-boxes",
                 "a.txt", "--vis-boxes", "b.txt", "--ir-tighten", "hot", "--vis-tighten",
                 "grabcut", "--rescale-tol", "0"]) == 0
    conf = seen["conf"]
    assert (conf.ir_box_tighten, conf.vis_box_tighten, conf.rescale_tol) == ("hot", "grabcut", 0.0)
    with pytest.raises(SystemExit):
        main(["register", "ir.png", "vis.png", "--out", "o", "--vis-tighten", "hot"])
