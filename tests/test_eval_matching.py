"""Table II evaluation (registration/eval_matching.py) on a synthetic msrs_flow-like folder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from sadnet_sfm.registration.eval_matching import available_methods, eval_matching

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ir_vis" / "msrs_flow"
W, H = 192, 144
BOX = (48.0, 24.0, 144.0, 120.0)  # x0, y0, x1, y1 in vi pixels


def _texture(rng: np.random.Generator) -> np.ndarray:
    """float32 (H, W) in [0, 1]: blurred noise at two scales plus a few bright ellipses."""
    img = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 2.0)
    img += 0.7 * cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 6.0)
    for _ in range(12):
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        ax = (int(rng.integers(4, 16)), int(rng.integers(4, 16)))
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(0.5, 2)), -1)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return ((img - img.min()) / (img.max() - img.min())).astype(np.float32)


def _yolo(box: tuple[float, float, float, float]) -> str:
    x0, y0, x1, y1 = box
    # pixel corners -> normalised (u = (x + 0.5) / W)
    cx, cy = (0.5 * (x0 + x1) + 0.5) / W, (0.5 * (y0 + y1) + 0.5) / H
    return f"0 {cx:.6f} {cy:.6f} {(x1 - x0) / W:.6f} {(y1 - y0) / H:.6f}\n"


def write_msrs_like(root: Path, shift: tuple[float, float], seed: int = 0) -> Path:
    """Two pairs laid out like msrs_flow: ``a.png`` (person box on both sides) and ``b.png``
    (no visible box -> skipped). ir = inverted, non-linear intensities; ir_warp = ir sampled
    at q(p) = p + shift + a smooth 1.5 px ripple, stored as the normalised grid_sample grid."""
    rng = np.random.default_rng(seed)
    for sub in ("vi", "ir", "ir_warp", "flow", "boxes_vi", "boxes_ir"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    qx = xs + shift[0] + 1.5 * np.sin(2 * np.pi * ys / H)
    qy = ys + shift[1] + 1.5 * np.cos(2 * np.pi * xs / W)
    grid = np.stack([(2 * qx + 1) / W - 1, (2 * qy + 1) / H - 1], axis=-1)[None].astype(np.float32)
    for name, vi_box in (("a", True), ("b", False)):
        vi = _texture(rng)
        ir = 1.0 - vi**0.6  # contrast inversion + non-linear response
        ir_warp = cv2.remap(ir, qx, qy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        to8 = lambda a: np.clip(a * 255 + 0.5, 0, 255).astype(np.uint8)  # noqa: E731
        cv2.imwrite(str(root / "vi" / f"{name}.png"), cv2.cvtColor(to8(vi), cv2.COLOR_GRAY2BGR))
        cv2.imwrite(str(root / "ir" / f"{name}.png"), to8(ir))
        cv2.imwrite(str(root / "ir_warp" / f"{name}.png"), to8(ir_warp))
        scipy.io.savemat(str(root / "flow" / f"{name}.png.mat"), {"flow": grid})
        (root / "boxes_vi" / f"{name}.txt").write_text(_yolo(BOX) if vi_box else "")
        (root / "boxes_ir" / f"{name}.txt").write_text(_yolo(BOX))
    return root


@pytest.fixture(scope="module")
def far_results(tmp_path_factory) -> dict:
    root = write_msrs_like(tmp_path_factory.mktemp("msrs_far"), shift=(11.0, 6.0))
    out = tmp_path_factory.mktemp("out_far")
    return eval_matching(root, out, roi="boxes")


def test_results_shape(far_results: dict, tmp_path: Path) -> None:
    res = far_results
    assert res["num_pairs"] == 1 and res["num_skipped"] == 1
    assert res["grid_points_per_pair"] > 50
    assert res["window_px"] is None
    assert set(res["methods"]) == set(available_methods())
    for r in res["methods"].values():
        for key in ("mean_matches", "mean_correct", "accuracy", "pairs_without_matches",
                    "epe_median_px"):
            assert key in r
        assert 0.0 <= r["accuracy"] <= 1.0
        assert r["mean_correct"] <= r["mean_matches"]


def test_files_written_and_overwrite(tmp_path: Path) -> None:
    root = write_msrs_like(tmp_path / "data", shift=(2.0, 1.0))
    out = tmp_path / "out"
    res = eval_matching(root, out, methods=["identity", "hdm"])
    saved = json.loads((out / "results.json").read_text())
    assert saved["num_pairs"] == res["num_pairs"] == 1
    assert set(saved["methods"]) == {"identity", "hdm"}
    assert "SA-DNet (paper)" in (out / "results.md").read_text()
    with pytest.raises(FileExistsError):
        eval_matching(root, out, methods=["identity"])
    eval_matching(root, out, methods=["identity"], overwrite=True)
    assert set(json.loads((out / "results.json").read_text())["methods"]) == {"identity"}


def test_identity_scores_what_it_must(far_results: dict, tmp_path: Path) -> None:
    # |displacement| >= ~10 px everywhere: no identity match is within 8 px.
    ident = far_results["methods"]["identity"]
    assert ident["mean_matches"] > 20
    assert ident["mean_correct"] == 0 and ident["accuracy"] == 0.0
    # |displacement| <= ~4 px everywhere: every identity match is correct.
    root = write_msrs_like(tmp_path / "near", shift=(2.0, 1.0))
    near = eval_matching(root, tmp_path / "out", methods=["identity"])["methods"]["identity"]
    assert near["mean_matches"] > 20 and near["accuracy"] == 1.0


def test_hdm_beats_identity(far_results: dict) -> None:
    hdm = far_results["methods"]["hdm"]
    assert hdm["accuracy"] > far_results["methods"]["identity"]["accuracy"] + 0.5
    assert hdm["mean_correct"] > 20
    # the dense coarse-to-fine control points beat the 8 px grid ends (smooth known warp)
    assert hdm["num_dense_per_pair"] > 100
    assert hdm["epe_dense_median_px"] < 1.0 < hdm["epe_median_px"], hdm
    assert far_results["methods"]["identity"]["epe_dense_median_px"] is None  # not run


def test_rejects_bad_arguments(tmp_path: Path) -> None:
    root = write_msrs_like(tmp_path / "d", shift=(2.0, 1.0))
    with pytest.raises(ValueError, match="roi"):
        eval_matching(root, tmp_path / "o1", roi="nope")
    with pytest.raises(ValueError, match="unknown methods"):
        eval_matching(root, tmp_path / "o2", methods=["superglue"])
    with pytest.raises(FileNotFoundError):
        eval_matching(tmp_path / "missing", tmp_path / "o3")


@pytest.mark.slow
@pytest.mark.skipif(not DATA.is_dir(), reason=f"real data {DATA} not present")
def test_real_msrs_flow(tmp_path: Path) -> None:
    """The 13 msrs_flow pairs with people on both sides. Measured (no window): hdm 138.2
    matches / 96.2 correct / 0.696, hdm_plain 90.8 / 64.6 / 0.712, identity 179.6 / 25.2 /
    0.140, dense_sift 62.8 / 18.9 / 0.301. hdm EPE (median over pairs, px): TPS 5.27 /
    homography 4.95 on the grid ends, 5.14 / 4.12 after the fine level (no registration:
    14.8); after the dense coarse-to-fine stage (registration/dense.py, settings from the
    TNO / LLVIP development set) 4.31 / 4.30. Floors below those figures."""
    res = eval_matching(DATA, tmp_path / "out", methods=["hdm", "identity", "dense_sift"])
    m = res["methods"]
    assert res["num_pairs"] == 13 and res["num_skipped"] == 7
    assert m["hdm"]["accuracy"] > 2 * m["identity"]["accuracy"]
    assert m["hdm"]["mean_correct"] > 2 * m["dense_sift"]["mean_correct"]
    assert m["hdm"]["accuracy"] > m["dense_sift"]["accuracy"]
    assert m["hdm"]["mean_correct"] >= 72.4 and m["hdm"]["accuracy"] >= 0.66
    none = res["epe_none_median_px"]
    for key in ("epe_median_px", "epe_homography_median_px", "epe_fine_median_px",
                "epe_fine_homography_median_px"):
        assert m["hdm"][key] < 0.45 * none, (key, m["hdm"][key], none)
    assert m["hdm"]["epe_fine_homography_median_px"] < m["hdm"]["epe_homography_median_px"]
    assert m["hdm"]["epe_dense_median_px"] < 4.8 < m["hdm"]["epe_median_px"]
    assert m["hdm"]["epe_dense_homography_median_px"] < 0.45 * none


def test_guided_matcher_and_fine_level_on_synthetic_pair() -> None:
    """The shared guided matcher (matching/guided.py) finds the shift of a contrast-inverted
    pair, and the fine level (matching/fine.py) moves quantised grid ends closer to the true
    sub-cell points."""
    from sadnet_sfm.features import (
        get_descriptor,
        orient_ms,  # noqa: F401  (registers the backend)
    )
    from sadnet_sfm.matching.fine import FineConfig, refine_matches
    from sadnet_sfm.matching.guided import GuidedConfig, guided_hdm_match, local_consistency
    from sadnet_sfm.matching.hdm import extract_features

    rng = np.random.default_rng(3)
    vi = _texture(rng)
    shift = np.array([5.0, 3.0])  # ir pixel p shows vi pixel p + shift (sub-cell)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    ir = cv2.remap((1.0 - vi**0.6).astype(np.float32), (xs + shift[0]).astype(np.float32),
                   (ys + shift[1]).astype(np.float32), cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REFLECT)
    mask = np.zeros((H, W), bool)
    mask[24:120, 40:152] = True
    desc = get_descriptor("folded_orient_ms")
    f0 = extract_features(ir, mask, desc, stride=8, refine="center")
    f1 = extract_features(vi, mask, desc, stride=8, refine="center")
    m, stats = guided_hdm_match(f0, f1, GuidedConfig())
    assert stats["stage1"] > 0 and len(m) > 40
    p0, p1 = f0.keypoints[m[:, 0]], f1.keypoints[m[:, 1]]
    true_p0 = p1 - shift  # the ir point showing each vi grid point
    err_grid = np.linalg.norm(p0 - true_p0, axis=1)
    assert np.mean(err_grid < 8) > 0.8
    good = err_grid < 8
    fine = refine_matches(ir, vi, p0[good], p1[good], FineConfig())
    err_fine = np.linalg.norm(fine - true_p0[good], axis=1)
    assert np.median(err_fine) < 1.0 < np.median(err_grid[good])
    off = refine_matches(ir, vi, p0, p1, FineConfig(radius=0))
    np.testing.assert_array_equal(off, p0)
    assert local_consistency(p0, p0 + [3.0, 0.0]).all()


def test_config_json_and_register_options_reach_the_hdm_rows(tmp_path: Path, monkeypatch) -> None:
    """eval-matching writes the options it ran with, and its "EPE register" column uses the
    whole-image options of the given RegisterConfig (seed and grow, fade), through the
    same helpers as ``register`` (registration/controls.py)."""
    from sadnet_sfm.registration import controls
    from sadnet_sfm.registration.config import RegisterConfig
    from sadnet_sfm.registration.grow import GrowConfig

    calls: dict[str, list] = {"grow": [], "fade": []}
    real_grow, real_fit = controls.grow_controls, controls.fit_control_transform

    def grow(*args, **kwargs):
        calls["grow"].append(args[5].rounds)
        return real_grow(*args, **kwargs)

    def fit(*args, **kwargs):
        calls["fade"].append(args[12] if len(args) > 12 else kwargs.get("fade_px", 0.0))
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(controls, "grow_controls", grow)
    monkeypatch.setattr(controls, "fit_control_transform", fit)
    root = write_msrs_like(tmp_path / "data", shift=(2.0, 1.0))
    eval_matching(root, tmp_path / "default", roi="full", methods=["hdm"], names=["a.png"])
    conf = json.loads((tmp_path / "default" / "config.json").read_text())
    assert conf["roi"] == "full" and conf["methods"] == ["hdm"] and conf["names"] == ["a.png"]
    assert conf["register"]["whole_image_grow"]["rounds"] == 0
    assert calls == {"grow": [], "fade": [0.0]}
    reg = RegisterConfig(whole_image_grow=GrowConfig(rounds=2), whole_image_fade_px=30.0)
    eval_matching(root, tmp_path / "opts", roi="full", methods=["hdm"], names=["a.png"],
                  register_conf=reg)
    conf = json.loads((tmp_path / "opts" / "config.json").read_text())
    assert conf["register"]["whole_image_grow"]["rounds"] == 2
    assert conf["register"]["whole_image_fade_px"] == 30.0
    assert calls == {"grow": [2], "fade": [0.0, 30.0]}


def test_cli_register_config(monkeypatch, tmp_path: Path) -> None:
    import sadnet_sfm.registration.eval_matching as em
    from sadnet_sfm.cli import main

    seen = {}

    def fake(data, out, **kw):
        seen.update(kw)
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "results.md").write_text("ok\n")
        return {"methods": {}}

    monkeypatch.setattr(em, "eval_matching", fake)
    reg = tmp_path / "reg.json"
    reg.write_text(json.dumps({"whole_image_grow": {"rounds": 4}, "whole_image_fade_px": 20}))
    assert main(["eval-matching", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--roi", "full", "--register-config", str(reg)]) == 0
    conf = seen["register_conf"]
    assert conf.whole_image_grow.rounds == 4 and conf.whole_image_fade_px == 20.0
    reg.write_text(json.dumps({"whole_image_grow": {"roundz": 4}}))
    seen.clear()
    assert main(["eval-matching", "--data", str(tmp_path), "--out", str(tmp_path / "o2"),
                 "--register-config", str(reg)]) == 2  # unknown option: error, no run
    assert seen == {}
