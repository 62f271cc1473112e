"""Views rotated in the image plane and rescaled: the synthetic scene with camera roll over
360 deg and 2x distance changes, and lego with a third of the views rotated (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datasets.multiview import multiview_root, prepare_lego
from datasets.rotated import rotate_set
from datasets.synthetic import render_scene, scene_config, write_scene
from sadnet_sfm.sfm.evaluate import evaluate_output
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct

pytestmark = pytest.mark.slow


def _run(images: Path, masks: Path, reference: Path, out: Path,
         conf: ReconstructConfig | None = None) -> dict:
    reconstruct(images, masks, out, conf, overwrite=True)
    evaluate_output(out, reference, masks_dir=masks)
    return json.loads((out / "report.json").read_text())


def test_demo_scene_with_roll_and_distance_registers_every_view(tmp_path: Path) -> None:
    scene = write_scene(render_scene(scene_config(roll_deg=360.0, distance_range=2.0)),
                        tmp_path / "scene")
    rep = _run(scene / "images", scene / "masks", scene / "reference.json", tmp_path / "ours")
    assert rep["num_registered"] == rep["num_images"] == 24, rep["extra"].get("dropped_views")
    assert rep["extra"]["canonical"]["warped"]  # the stage did turn views
    assert rep["pose_error"]["num_compared"] == 24
    # the upright demo asserts <= 0.3 (tests/test_demo.py); the issue allows 1.2x
    assert rep["pose_error"]["rotation_deg_median"] <= 0.36
    assert rep["object_fraction"] >= 0.98


def test_lego_with_a_third_rotated(tmp_path_factory: pytest.TempPathFactory) -> None:
    root = multiview_root("lego")
    if root is None:
        pytest.skip("../shared/data/multiview/lego is absent (shared evaluation data)")
    tmp = tmp_path_factory.mktemp("lego_rot")
    up = prepare_lego(root, tmp / "upright")
    angles = rotate_set(up.images_dir, up.masks_dir, up.reference, tmp / "rot", fill=128)
    assert len(angles) == 17
    rep = _run(tmp / "rot" / "images", tmp / "rot" / "masks", tmp / "rot" / "reference.json",
               tmp / "ours", ReconstructConfig(mapping=MappingConfig(num_threads=1)))
    assert rep["num_registered"] == 50, rep["extra"].get("dropped_views")
    assert rep["pose_error"]["num_compared"] == 50
    assert rep["pose_error"]["rotation_deg_max"] <= 1.0
    assert rep["pose_error"]["rotation_deg_median"] <= 0.3
