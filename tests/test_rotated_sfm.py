"""Views rotated in the image plane and rescaled: the synthetic scene with camera roll over
360 deg and 2x distance changes, and lego with a third of the views rotated (slow)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from datasets.multiview import multiview_root, prepare_lego
from datasets.rotated import rotate_set
from sadnet_sfm.scenes.synthetic import render_scene, scene_config, write_scene
from sadnet_sfm.sfm.config import FeaturesConfig
from sadnet_sfm.sfm.evaluate import evaluate_output
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct
from sadnet_sfm.sroi.canonical import CanonicalConfig

pytestmark = pytest.mark.slow


def _run(images: Path, masks: Path, reference: Path, out: Path,
         conf: ReconstructConfig | None = None) -> dict:
    reconstruct(images, masks, out, conf, overwrite=True)
    evaluate_output(out, reference, masks_dir=masks)
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def rolled_demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("rolled_demo")
    scene = write_scene(render_scene(scene_config(roll_deg=360.0, distance_range=2.0)),
                        tmp / "scene")
    return _run(scene / "images", scene / "masks", scene / "reference.json", tmp / "ours",
                ReconstructConfig(features=FeaturesConfig(orientation="auto")))


def test_demo_scene_with_roll_and_distance_registers_every_view(rolled_demo: dict) -> None:
    rep = rolled_demo
    assert rep["num_registered"] == rep["num_images"] == 24, rep["extra"].get("dropped_views")
    assert len(rep["extra"]["canonical"]["warped"]) >= 12  # the stage did turn views
    assert rep["pose_error"]["num_compared"] == 24
    assert rep["pose_error"]["rotation_deg_max"] <= 2.0
    assert rep["pose_error"]["rotation_deg_median"] <= 0.5
    assert rep["object_fraction"] >= 0.98


def test_demo_scene_with_roll_and_distance_rotation_target(rolled_demo: dict) -> None:
    """Within 1.2x of the upright demo's rotation median (0.164 deg with auto; the
    rolled scene measured 0.131: its pairs of near and far views are matched again at
    the scale their similarity gives)."""
    assert rolled_demo["extra"]["canonical"]["num_pair_frames"] > 0
    assert rolled_demo["pose_error"]["rotation_deg_median"] <= 1.2 * 0.165


def test_lego_with_a_third_rotated(tmp_path_factory: pytest.TempPathFactory) -> None:
    root = multiview_root("lego")
    if root is None:
        pytest.skip("../shared/data/multiview/lego is absent (shared evaluation data)")
    tmp = tmp_path_factory.mktemp("lego_rot")
    up = prepare_lego(root, tmp / "upright")
    angles = rotate_set(up.images_dir, up.masks_dir, up.reference, tmp / "rot", fill=128)
    assert len(angles) == 17
    rep = _run(tmp / "rot" / "images", tmp / "rot" / "masks", tmp / "rot" / "reference.json",
               tmp / "ours", ReconstructConfig(features=FeaturesConfig(orientation="auto"),
                                 mapping=MappingConfig(num_threads=1)))
    assert rep["num_registered"] == 50, rep["extra"].get("dropped_views")
    assert rep["pose_error"]["num_compared"] == 50
    assert rep["pose_error"]["rotation_deg_max"] <= 1.0
    assert rep["pose_error"]["rotation_deg_median"] <= 0.3


def test_demo_views_rotated_among_upright_ones(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Three of 24 demo views turned by 90 / 180 / 270 deg, the set kept upright (no view
    turned, as when few views are rotated): only the pair frames can register the three.
    Without them (``pair_frames=False``) they are lost."""
    tmp = tmp_path_factory.mktemp("demo_few_rotated")
    scene = write_scene(render_scene(scene_config()), tmp / "scene")
    angles = rotate_set(scene / "images", scene / "masks", scene / "reference.json",
                        tmp / "rot", every=8)
    assert sorted(angles.values()) == [90.0, 180.0, 270.0]
    upright = CanonicalConfig(upright_fraction=1.0)
    rot = tmp / "rot"
    rep = _run(rot / "images", rot / "masks", rot / "reference.json", tmp / "ours",
               ReconstructConfig(features=FeaturesConfig(orientation="auto", canonical=upright)))
    assert rep["extra"]["canonical"]["warped"] == {}
    assert rep["extra"]["canonical"]["num_pair_frames"] >= 6
    assert rep["num_registered"] == 24, rep["extra"].get("dropped_views")
    assert rep["pose_error"]["rotation_deg_max"] <= 1.0
    assert rep["pose_error"]["rotation_deg_median"] <= 0.25  # measured 0.15
    off = dataclasses.replace(upright, pair_frames=False)
    rep = _run(rot / "images", rot / "masks", rot / "reference.json", tmp / "off",
               ReconstructConfig(features=FeaturesConfig(orientation="auto", canonical=off)))
    assert rep["num_registered"] <= 22
