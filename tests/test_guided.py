"""Guided re-matching of verified pairs (sfm/guided.py): a band-limited nearest neighbour
that finds matches the global ratio test rejects, and the fallback that joins the synthetic
scene's 12 views 30 deg apart into one model."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sadnet_sfm.io.reference import load_reference
from sadnet_sfm.scenes.synthetic import render_scene, scene_config, write_scene
from sadnet_sfm.sfm.config import CheckConfig, ReconstructConfig
from sadnet_sfm.sfm.evaluate import pose_error
from sadnet_sfm.sfm.guided import GuidedConfig, guided_pair_matches
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import reconstruct
from sadnet_sfm.sfm.report import ReconstructionError


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_band_limited_matching_finds_twins_the_ratio_test_rejects() -> None:
    # pure horizontal translation: F = [t]x with t = (1, 0, 0), epipolar lines y = const
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    rng = np.random.default_rng(0)
    n = 60
    p0 = np.c_[rng.uniform(0, 600, n), np.arange(n) * 8.0 + 4.0]
    p1 = p0 + np.c_[rng.uniform(-40, 40, n), np.zeros(n)]
    d = _unit(rng.normal(size=(n, 32)))
    # image 1 also holds a twin of every descriptor, 4 rows (32 px) off its epipolar line
    twins = np.c_[p1[:, 0], (p1[:, 1] + 32.0) % (n * 8.0)]
    q1 = np.r_[p1, twins]
    d1 = np.tile(_unit(d + 0.02 * rng.normal(size=d.shape)), (2, 1))  # twins look alike
    m = guided_pair_matches(p0, d, q1, d1, F, GuidedConfig(max_epipolar_px=2.0, ratio=0.9))
    assert len(m) == n and np.array_equal(m[:, 1], m[:, 0])
    # the global ratio test (what the first matching does) keeps none of them
    two = np.sort(2 - 2 * d @ d1.T, axis=1)[:, :2]
    assert not np.any(two[:, 0] < 0.9**2 * two[:, 1])


def test_guided_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="ratio"):
        GuidedConfig(ratio=0.0)
    with pytest.raises(ValueError, match="min_model_fraction"):
        GuidedConfig(min_model_fraction=1.5)


def test_twelve_views_30_deg_apart_join_one_model(tmp_path: Path) -> None:
    # the demo scene with 12 views: the first matching leaves a few keypoints of each view
    # matched in both of its neighbouring pairs, and the mapper splits the views into
    # several models (3 to 6 views in the largest); reconstruct's guided fallback joins them
    scene = write_scene(render_scene(scene_config(num_views=12, seed=0)), tmp_path / "scene")
    conf = ReconstructConfig(mapping=MappingConfig(num_threads=1))
    off = dataclasses.replace(conf, check=CheckConfig(
        guided_fallback=GuidedConfig(min_model_fraction=0.0)))
    try:
        first = reconstruct(scene / "images", scene / "masks", tmp_path / "off", off).num_registered
    except ReconstructionError:
        first = 0
    out = tmp_path / "ours"
    rep = reconstruct(scene / "images", scene / "masks", out, conf)
    guided = rep.extra["silhouette_check"]["guided"]
    assert guided["used"], (first, guided)
    assert rep.num_registered >= 10 > first, (first, guided)
    err = pose_error(pycolmap.Reconstruction(out / "sparse" / "0"),
                     load_reference(scene / "reference.json"))
    assert err["rotation_deg_median"] < 1.5, err
    assert (out / "database_guided.db").is_file()
