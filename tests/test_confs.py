"""Named configurations (sadnet_sfm/confs.py) and how `reconstruct` combines them with a
config file and flags."""

from __future__ import annotations

import json

import pytest

from sadnet_sfm import cli
from sadnet_sfm.confs import (
    RECONSTRUCT,
    REGISTER,
    merge,
    reconstruct_conf,
    register_conf,
)
from sadnet_sfm.sfm.config import ReconstructConfig


def test_merge_is_deep_and_leaves_its_inputs_alone():
    base = {"a": 1, "hdm": {"delta": 1.0, "ratio": 0.9}}
    out = merge(base, {"hdm": {"ratio": 0.8}, "b": 2})
    assert out == {"a": 1, "b": 2, "hdm": {"delta": 1.0, "ratio": 0.8}}
    assert base == {"a": 1, "hdm": {"delta": 1.0, "ratio": 0.9}}


def test_every_preset_builds_its_config():
    for name in RECONSTRUCT:
        assert isinstance(reconstruct_conf(name), ReconstructConfig)
    for name in REGISTER:
        register_conf(name)
    assert reconstruct_conf("hdm") == ReconstructConfig()
    assert reconstruct_conf("sift", {"mapper": "global"}) == ReconstructConfig(
        matcher="sift", mapper="global")
    paper = register_conf("paper")
    assert not paper.guided.enabled and paper.dense.stride == 0 and paper.fine.radius > 0
    assert paper.tps_reg == 0.0 and paper.transform == "tps"
    with pytest.raises(ValueError, match="unknown reconstruct preset 'fast'.*hdm"):
        reconstruct_conf("fast")
    with pytest.raises(ValueError, match="unknown option"):
        reconstruct_conf("hdm", {"hdm": {"dleta": 1.0}})


def test_cli_preset_then_file_then_flags(tmp_path, monkeypatch):
    seen = {}

    def fake_reconstruct(images, masks, out, conf, overwrite=False, resume=False):
        seen["conf"] = conf
        raise ValueError("stop here")  # the CLI turns it into exit code 2

    monkeypatch.setattr("sadnet_sfm.sfm.pipeline.reconstruct", fake_reconstruct)
    config = tmp_path / "c.json"
    # a flat option name of earlier releases ("num_neighbors") still loads into its group
    config.write_text(json.dumps({"mapper": "global", "verify": {"max_error_px": 3.0},
                                  "num_neighbors": 7}))
    code = cli.main(["reconstruct", str(tmp_path), "--masks", str(tmp_path),
                     "--out", str(tmp_path / "o"),
                     "--preset", "sift", "--config", str(config), "--num-neighbors", "9"])
    assert code == 2
    conf = seen["conf"]
    assert conf.matcher == "sift" and conf.mapper == "global"  # preset, file
    assert conf.verify.max_error_px == 3.0 and conf.pairs.num_neighbors == 9  # file, flag wins
    assert conf.verify.min_num_inliers == ReconstructConfig().verify.min_num_inliers


@pytest.mark.parametrize("text, message", [
    (None, "does not exist"), ("{not json", "not valid JSON"), ("[1, 2]", "JSON object")])
def test_cli_bad_config_file_is_a_clear_error(tmp_path, capsys, text, message):
    config = tmp_path / "c.json"
    if text is not None:
        config.write_text(text)
    code = cli.main(["reconstruct", str(tmp_path), "--masks", str(tmp_path),
                     "--out", str(tmp_path / "o"),
                     "--config", str(config)])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and str(config) in err
    assert not (tmp_path / "o").exists()


def test_paper_register_preset_is_one_pass_and_exact_tps():
    """The paper preset registers a pair related by a known affine map through one HDM
    pass (+ its fine level) + RANSAC + an exact TPS, with no dense stage."""
    import cv2
    import numpy as np

    from sadnet_sfm.registration.pipeline import register_images

    rng = np.random.default_rng(3)
    h, w = 240, 320
    noise = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 3.0)
    grey = (noise - noise.min()) / (noise.max() - noise.min())
    vis = np.repeat((grey * 255).astype(np.uint8)[..., None], 3, axis=2)
    A = np.array([[1.03, 0.02, -6.0], [-0.01, 0.98, 4.0]])  # vis -> ir
    ir = cv2.warpAffine(((1.0 - grey) * 255).astype(np.uint8), A, (w, h))  # inverted contrast
    mask = np.zeros((h, w), bool)
    mask[40:200, 60:260] = True
    ir_mask = cv2.warpAffine(mask.astype(np.uint8), A, (w, h)) > 0
    res = register_images(ir, vis, ir_mask, mask, register_conf("paper",
                                                               {"working_height": 240}))
    assert res.num_dense == 0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    gt = np.stack([A[0, 0] * xx + A[0, 1] * yy + A[0, 2], A[1, 0] * xx + A[1, 1] * yy + A[1, 2]],
                  -1)
    inner = np.zeros_like(mask)
    inner[70:170, 90:230] = True
    err = np.linalg.norm(res.backward_map - gt, axis=-1)[inner]
    # measured 0.72 px; the identity map is 1.47 px off there (grid matches without the
    # fine level snap to it)
    assert np.median(err) < 1.0, np.median(err)
