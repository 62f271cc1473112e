"""End-to-end object-only SfM (sfm/pipeline.py) on a tiny rendered scene."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sadnet_sfm.sfm.config import CheckConfig, ExportConfig, FeaturesConfig, PairsConfig
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct, reconstruct_config_from_dict
from sadnet_sfm.sroi.canonical import CanonicalConfig

OUTPUTS = ("database.db", "pairs.txt", "sparse/0/images.bin", "points.ply", "points.glb",
           "report.json", "config.json")


@pytest.fixture(scope="module")
def scene(tmp_path_factory, corner_scene):
    return corner_scene(tmp_path_factory.mktemp("corner"))


@pytest.mark.parametrize(
    "conf",
    [
        ReconstructConfig(matcher="sift"),
        ReconstructConfig(matcher="hdm"),
        ReconstructConfig(matcher="hdm", verification="colmap"),
        ReconstructConfig(matcher="hdm", mapper="global"),
    ],
    ids=["sift", "hdm", "hdm-colmapverif", "hdm-global"],
)
def test_reconstruct_recovers_cameras(scene, tmp_path, conf, centre_error):
    out = tmp_path / "out"
    rep = reconstruct(scene["images"], scene["masks"], out, conf)
    for f in OUTPUTS:
        assert (out / f).is_file(), f
    assert rep.num_registered == 6, rep
    assert rep.object_fraction is not None and rep.object_fraction > 0.95
    assert rep.mean_reprojection_error_px < 1.5
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    assert centre_error(rec, scene["names"], scene["centres"]) < 5e-2
    saved = json.loads((out / "config.json").read_text())
    assert reconstruct_config_from_dict(saved) == conf


def test_keypoints_written_in_original_pixels(scene, tmp_path):
    out = tmp_path / "out"
    # half resolution
    conf = ReconstructConfig(matcher="sift", features=FeaturesConfig(max_image_size=160))
    reconstruct(scene["images"], scene["masks"], out, conf)
    with pycolmap.Database.open(out / "database.db") as db:
        kps = np.concatenate(
            [np.asarray(db.read_keypoints(im.image_id))[:, :2] for im in db.read_all_images()]
        )
    assert kps[:, 0].max() > 200 and kps[:, 0].max() < 320 and kps[:, 1].max() < 240


def test_reconstruct_refuses_non_empty_out_dir(scene, tmp_path):
    (tmp_path / "junk.txt").write_text("x")
    with pytest.raises(FileExistsError, match="overwrite"):
        reconstruct(scene["images"], scene["masks"], tmp_path)
    with pytest.raises(FileNotFoundError, match="mask directory"):
        reconstruct(scene["images"], tmp_path / "nope", tmp_path / "o")


def test_config_from_dict():
    conf = reconstruct_config_from_dict(
        {"matcher": "sift", "mapping": {"min_num_matches": 20}, "verify": {"max_error_px": 3}}
    )
    assert conf.mapping.min_num_matches == 20 and conf.verify.max_error_px == 3
    with pytest.raises(ValueError, match="unknown option"):
        reconstruct_config_from_dict({"matchr": "sift"})
    with pytest.raises(ValueError, match="unknown option.*'dleta'.*at 'matching.hdm'"):
        reconstruct_config_from_dict({"matching": {"hdm": {"dleta": 1}}})
    # one recursive from_dict builds every nested stage option, at any depth
    nested = reconstruct_config_from_dict({"features": {"canonical": {"max_features": 99}},
                                           "pose_refine": {"method": "sift"}})
    assert nested == ReconstructConfig(
        features=FeaturesConfig(canonical=dataclasses.replace(CanonicalConfig(),
                                                              max_features=99)),
        pose_refine=dataclasses.replace(ReconstructConfig().pose_refine, method="sift"))
    # the flat options of earlier releases' config.json files land in their groups
    flat = reconstruct_config_from_dict({"canonical": {"max_features": 99}, "pairs": "retrieval",
                                         "silhouette_check": False, "remove_outliers": True,
                                         "pose_refine": {"method": "sift"}})
    assert flat == dataclasses.replace(nested, pairs=PairsConfig(selection="retrieval"),
                                       check=CheckConfig(silhouette=False),
                                       export=ExportConfig(remove_outliers=True))
    with pytest.raises(ValueError, match="given twice"):
        reconstruct_config_from_dict({"stride": 6, "features": {"stride": 4}})
    with pytest.raises(ValueError, match="matcher"):
        ReconstructConfig(matcher="loftr")


FOX = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "multiview" / "fox"


@pytest.mark.slow
@pytest.mark.skipif(not (FOX / "images").is_dir(), reason=f"real data not found at {FOX}")
@pytest.mark.parametrize("matcher", ["sift", "hdm"])
def test_fox_first_12_views(tmp_path, matcher, centre_error):
    """12 consecutive fox views at 1024 px, masked: all registered, centres within 5 %
    of instant-ngp's (COLMAP) reference after Sim(3) (measured: sift 0.95 %, hdm 2.9 %)."""
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    names = sorted(p.name for p in (FOX / "images").iterdir())[:12]
    for n in names:  # links, not copies (the data must not be copied)
        (images / n).symlink_to((FOX / "images" / n).resolve())
        (masks / f"{n}.png").symlink_to((FOX / "masks" / f"{n}.png").resolve())
    frames = json.loads((FOX / "transforms.json").read_text())["frames"]
    centres = {Path(f["file_path"]).name: np.array(f["transform_matrix"])[:3, 3] for f in frames}
    conf = ReconstructConfig(matcher=matcher, features=FeaturesConfig(max_image_size=1024))
    rep = reconstruct(images, masks, tmp_path / "out", conf)
    assert rep.num_registered == 12
    assert rep.object_fraction > 0.95
    rec = pycolmap.Reconstruction(tmp_path / "out" / "sparse" / "0")
    assert centre_error(rec, names, np.array([centres[n] for n in names])) < 5e-2


def test_given_intrinsics_are_kept_fixed_unless_asked():
    from sadnet_sfm.sfm.config import ReconstructConfig, mapping_options

    free = mapping_options(ReconstructConfig())
    assert free.ba_refine_focal_length and free.ba_refine_extra_params
    known = {"model": "PINHOLE", "params": [500.0, 500.0, 320.0, 240.0]}
    fixed = mapping_options(ReconstructConfig(intrinsics=known))
    assert not (fixed.ba_refine_focal_length or fixed.ba_refine_extra_params
                or fixed.ba_refine_principal_point)
    asked = mapping_options(ReconstructConfig(intrinsics=known, refine_intrinsics=True))
    assert asked.ba_refine_focal_length and asked.ba_refine_extra_params
    assert not mapping_options(ReconstructConfig(refine_intrinsics=False)).ba_refine_focal_length


def test_strongest_keeps_the_top_fraction_of_candidates():
    from sadnet_sfm.sfm.backends import strongest

    scores = np.array([0.5, 0.9, 0.1, 0.7, 0.3, 0.8], np.float32)
    cand = np.array([True, True, True, True, True, False])  # the 0.8 point is off the mask
    keep = strongest(scores, cand, 0.6)  # ceil(0.6 * 5) = 3 of the 5 candidates
    np.testing.assert_array_equal(keep, [True, True, False, True, False, False])
    assert not strongest(scores, np.zeros(6, bool), 0.5).any()
    with pytest.raises(ValueError, match="keypoint_fraction"):
        FeaturesConfig(keypoint_fraction=0.0)


def test_empty_mask_is_reported(tmp_path, caplog):
    import logging

    import cv2

    from sadnet_sfm.io.masks import load_masks

    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    for name, value in (("a.png", 255), ("b.png", 0)):
        cv2.imwrite(str(tmp_path / "images" / name), np.full((20, 30), 128, np.uint8))
        cv2.imwrite(str(tmp_path / "masks" / name), np.full((20, 30), value, np.uint8))
    with caplog.at_level(logging.WARNING, logger="sadnet_sfm"):
        masks, sizes = load_masks(tmp_path / "images", tmp_path / "masks", ["a.png", "b.png"])
    assert masks["a.png"].all() and not masks["b.png"].any() and sizes["a.png"] == (30, 20)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "b.png" in warned[0] and "empty" in warned[0]


def _blank_scene(root: Path, n: int = 3) -> tuple[Path, Path]:
    """Uniform grey images with a central mask: keypoints but nothing to match."""
    import cv2

    images, masks = root / "images", root / "masks"
    images.mkdir(parents=True)
    masks.mkdir()
    mask = np.zeros((120, 160), np.uint8)
    mask[20:100, 30:130] = 255
    for i in range(n):
        cv2.imwrite(str(images / f"v{i}.png"), np.full((120, 160, 3), 128, np.uint8))
        cv2.imwrite(str(masks / f"v{i}.png.png"), mask)
    return images, masks


def test_reconstruct_without_a_model_raises_after_writing_the_report(tmp_path):
    from sadnet_sfm import ReconstructionError

    images, masks = _blank_scene(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(ReconstructionError, match="no model was produced from 3 images") as exc:
        reconstruct(images, masks, out, ReconstructConfig())
    assert "no pair of images has a match (of 3 pairs tried)" in str(exc.value)
    assert exc.value.report.num_registered == 0
    assert isinstance(exc.value, RuntimeError)
    saved = json.loads((out / "report.json").read_text())
    assert saved["num_registered"] == 0 and saved["extra"]["num_verified_pairs"] == 0
    assert len(saved["extra"]["dropped_views"]) == 3
    assert (out / "database.db").is_file()


def test_cli_reconstruct_without_a_model_exits_1_with_the_reason(tmp_path):
    import subprocess
    import sys

    images, masks = _blank_scene(tmp_path)
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "sadnet_sfm.cli", "reconstruct", str(images),
                          "--masks", str(masks), "--out", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("sadnet-sfm reconstruct: failed: no model was produced from 3 "
                           "images: no pair of images has a match"), last
    assert f"kept in {out}" in last
    assert (out / "report.json").is_file() and (out / "database.db").is_file()


def test_retrieval_pairs_are_expanded_through_verified_neighbours(tmp_path, corner_scene,
                                                                  centre_error):
    """With one retrieval neighbour per image, the transitive expansion matches the pairs
    whose images are both verified with a third: more pairs than retrieval gave, every view
    registered; with the expansion off only the retrieval pairs are matched."""
    scene = corner_scene(tmp_path / "scene", n_images=8)
    runs = {}
    for name, expand in (("on", 30), ("off", 0)):
        conf = ReconstructConfig(matcher="hdm", pairs=PairsConfig(
            selection="retrieval", num_neighbors=1, expansion_min_inliers=expand))
        out = tmp_path / name
        runs[name] = (reconstruct(scene["images"], scene["masks"], out, conf),
                      len((out / "pairs.txt").read_text().split("\n")))
    (on, n_on), (off, n_off) = runs["on"], runs["off"]
    assert on.extra["pair_expansion"]["rounds"] >= 1
    assert "pair_expansion" not in off.extra
    assert on.extra["num_pairs"] == off.extra["num_pairs"] + on.extra["pair_expansion"][
        "added_pairs"] and n_on > n_off
    assert on.num_registered == 8
    assert on.extra["num_verified_pairs"] > off.extra["num_verified_pairs"]
    rec = pycolmap.Reconstruction(tmp_path / "on" / "sparse" / "0")
    assert centre_error(rec, scene["names"], scene["centres"]) < 5e-2


def test_resumed_run_reads_the_expanded_pairs_back(tmp_path, corner_scene, caplog):
    """A run resumed after its matching finished reads the pairs the expansion added from
    matches.h5 instead of matching them again, and ends with the same model."""
    scene = corner_scene(tmp_path / "scene", n_images=8)
    conf = ReconstructConfig(matcher="hdm", pairs=PairsConfig(selection="retrieval",
                                                              num_neighbors=1),
                             mapping=MappingConfig(num_threads=1))
    out = tmp_path / "out"
    first = reconstruct(scene["images"], scene["masks"], out, conf)
    assert first.extra["pair_expansion"]["added_pairs"] > 0
    (out / "database_verified.db").unlink()  # as if killed before the verification ended
    (out / "report.json").unlink()
    caplog.clear()  # only the resumed run's records
    with caplog.at_level(logging.INFO, logger="sadnet_sfm"):
        again = reconstruct(scene["images"], scene["masks"], out, conf, resume=True)
    matched = [r.getMessage() for r in caplog.records
               if r.getMessage().startswith("matching: ") and "pairs matched" in r.getMessage()]
    assert matched and all(m.startswith("matching: 0 pairs matched") for m in matched)
    assert again.extra["num_pairs"] == first.extra["num_pairs"]
    assert (again.num_registered, again.num_points3d) == (first.num_registered,
                                                         first.num_points3d)
