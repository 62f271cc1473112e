"""Pair screening by a coarse HDM pass (matching/pairs.py: screen_pairs)."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from sadnet_sfm.cli import build_parser
from sadnet_sfm.matching.hol import hol_descriptors
from sadnet_sfm.matching.pairs import ScreenConfig, grid_subsample, screen_pairs
from sadnet_sfm.sfm.config import PairsConfig
from sadnet_sfm.sfm.pipeline import (
    SFM_HDM,
    ReconstructConfig,
    reconstruct,
    reconstruct_config_from_dict,
)
from sadnet_sfm.types import ImageFeatures

GRID = 30  # 30 x 30 sROI cells, stride 8: a 240 x 240 image
F_PX = 300.0


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _project(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    cam = points @ R.T + t
    return (F_PX * cam[:, :2] / cam[:, 2:3] + GRID * 4).astype(np.float32)


def _features(xy: np.ndarray, desc: np.ndarray) -> ImageFeatures:
    rows, cols = np.mgrid[0:GRID, 0:GRID]
    cells = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.int32)
    cell_mask = np.ones((GRID, GRID), bool)
    return ImageFeatures(keypoints=xy, cells=cells, cell_mask=cell_mask, stride=8,
                         descriptors=desc.astype(np.float32),
                         hol=hol_descriptors(cell_mask, cells))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def views():
    """Views a, b of one random 3-D point set (point i in grid cell i of both, descriptors
    equal up to noise) and a view c of another set with unrelated descriptors."""
    rng = np.random.default_rng(0)
    n = GRID * GRID
    points = rng.uniform([-1, -1, 4], [1, 1, 6], size=(n, 3))
    other = rng.uniform([-1, -1, 4], [1, 1, 6], size=(n, 3))
    desc = _unit(rng.normal(size=(n, 128)))
    xy = {
        "a": _project(points, np.eye(3), np.zeros(3)),
        "b": _project(points, _rot_y(8.0), np.array([-0.7, 0.0, 0.1])),
        "c": _project(other, _rot_y(-8.0), np.array([0.7, 0.0, 0.0])),
    }
    descs = {
        "a": desc,
        "b": _unit(desc + 0.05 * rng.normal(size=desc.shape)),
        "c": _unit(rng.normal(size=(n, 128))),
    }
    feats = {k: _features(xy[k], descs[k]) for k in xy}
    cam = pycolmap.Camera(model="PINHOLE", width=GRID * 8, height=GRID * 8,
                          params=[F_PX, F_PX, GRID * 4 + 0.5, GRID * 4 + 0.5])
    cam.has_prior_focal_length = True
    return feats, xy, {k: cam for k in xy}


def test_grid_subsample_keeps_every_step_th_cell():
    cells = np.array([[0, 0], [1, 0], [2, 0], [0, 2], [2, 3], [4, 4]])
    assert grid_subsample(cells, 2).tolist() == [True, False, True, True, False, True]
    assert grid_subsample(cells, 1).all()
    with pytest.raises(ValueError, match="step"):
        grid_subsample(cells, 0)


def test_screen_keeps_matching_pair_and_drops_unrelated(views):
    feats, xy, cams = views
    pairs = [("a", "b"), ("a", "c"), ("b", "c")]
    kept, counts = screen_pairs(pairs, feats, xy, cams, SFM_HDM, ScreenConfig(), num_workers=1)
    assert kept == [("a", "b")]
    # (GRID / 2)^2 = 225 coarse points per image, nearly all of a-b's coarse matches verify
    assert counts[("a", "b")] >= 200
    assert counts[("a", "c")] < ScreenConfig().min_inliers
    assert counts[("b", "c")] < ScreenConfig().min_inliers
    # a threshold above every count drops every pair
    kept, _ = screen_pairs(pairs, feats, xy, cams, SFM_HDM, ScreenConfig(min_inliers=10_000),
                           num_workers=1)
    assert kept == []


@pytest.mark.parametrize(
    ("values", "option"),
    [
        ({"step": 0}, "step"),
        ({"candidates": 1}, "candidates"),
        ({"min_inliers": 0}, "min_inliers"),
        ({"max_error_px": 0.0}, "max_error_px"),
        ({"max_iters": 0}, "max_iters"),
    ],
)
def test_screen_config_rejects_bad_values(values, option):
    with pytest.raises(ValueError, match=option):
        ScreenConfig(**values)
    with pytest.raises(ValueError, match=option):
        reconstruct_config_from_dict({"screen": True, "screening": values})


def test_reconstruct_config_screen_options():
    conf = reconstruct_config_from_dict({"screen": True, "screening": {"min_inliers": 20}})
    assert conf.pairs.screen and conf.pairs.screening == ScreenConfig(min_inliers=20)
    with pytest.raises(ValueError, match="bogus"):
        reconstruct_config_from_dict({"screening": {"bogus": 1}})
    with pytest.raises(ValueError, match="screening"):
        PairsConfig(screening={"min_inliers": 20})  # type: ignore[arg-type]


def test_cli_screen_flags():
    args = build_parser().parse_args(
        ["reconstruct", "imgs", "--masks", "m", "--out", "o", "--screen",
         "--screen-min-inliers", "20"]
    )
    assert args.screen is True and args.screen_min_inliers == 20
    args = build_parser().parse_args(["reconstruct", "imgs", "--masks", "m", "--out", "o"])
    assert args.screen is None and args.screen_min_inliers is None


def test_reconstruct_with_screen(tmp_path, corner_scene):
    scene = corner_scene(tmp_path / "scene")
    out = tmp_path / "out"
    conf = ReconstructConfig(matcher="hdm", pairs=PairsConfig(screen=True))
    rep = reconstruct(scene["images"], scene["masks"], out, conf)
    assert rep.num_registered == 6
    assert rep.extra["num_candidate_pairs"] == 15
    assert 0 < rep.extra["num_pairs"] <= 15
    assert len((out / "pairs.txt").read_text().splitlines()) == rep.extra["num_pairs"]
    assert "screen" in rep.timings_s
    assert reconstruct_config_from_dict(json.loads((out / "config.json").read_text())) == conf
