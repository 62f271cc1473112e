"""Resume and determinism of ``reconstruct`` (sfm/resume.py, io/hloc.py) on the synthetic
demo scene: runs in subprocesses, killed with SIGKILL during matching and during mapping."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from sadnet_sfm.cli import main
from sadnet_sfm.sfm.config import FeaturesConfig
from sadnet_sfm.sfm.database import read_database
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct
from sadnet_sfm.sfm.resume import StageMismatchError

NUM_VIEWS = 16
# one mapper thread: repeatable models; two matching threads (results do not depend on it)
CONF = ReconstructConfig(mapping=MappingConfig(num_threads=1), num_workers=2)
_RUN = """
import logging, sys
from sadnet_sfm.sfm.mapping import MappingConfig
from sadnet_sfm.sfm.pipeline import ReconstructConfig, reconstruct
logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
conf = ReconstructConfig(mapping=MappingConfig(num_threads=1), num_workers=2)
reconstruct(sys.argv[1], sys.argv[2], sys.argv[3], conf, resume=sys.argv[4] == "resume")
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sadnet_sfm.scenes.synthetic import render_scene, scene_config, write_scene

    return write_scene(render_scene(scene_config(num_views=NUM_VIEWS)),
                       tmp_path_factory.mktemp("scene"))


def _start(scene: Path, out: Path, resume: bool = False) -> tuple[subprocess.Popen, Path]:
    log = out.with_name(out.name + (".resume.log" if resume else ".log"))
    proc = subprocess.Popen(
        [sys.executable, "-c", _RUN, str(scene / "images"), str(scene / "masks"), str(out),
         "resume" if resume else "fresh"],
        stdout=log.open("w"), stderr=subprocess.STDOUT,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    return proc, log


def _run(scene: Path, out: Path, resume: bool = False) -> dict:
    proc, log = _start(scene, out, resume)
    assert proc.wait(timeout=600) == 0, log.read_text()[-3000:]
    return json.loads((out / "report.json").read_text())


def _kill_when(proc: subprocess.Popen, ready, what: str, timeout: float = 300.0) -> None:
    start = time.monotonic()
    while not ready():
        assert proc.poll() is None, f"the run ended before {what}"
        assert time.monotonic() - start < timeout, f"no {what} within {timeout} s"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def _model(out: Path) -> tuple[list[str], int, dict[str, np.ndarray]]:
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    centres = {im.name: np.asarray(im.projection_center()) for im in rec.images.values()
               if im.has_pose}
    return sorted(centres), rec.num_points3D(), centres


def _matches(out: Path) -> dict[str, np.ndarray]:
    out_m: dict[str, np.ndarray] = {}
    with h5py.File(out / "matches.h5", "r") as fd:
        fd.visititems(lambda k, v: out_m.__setitem__(k, np.asarray(v))
                      if isinstance(v, h5py.Dataset) and k.endswith("matches0") else None)
    return out_m


@pytest.fixture(scope="module")
def reference(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run."""
    out = tmp_path_factory.mktemp("ref") / "out"
    _run(scene, out)
    return out


def _assert_same_model(out: Path, reference: Path) -> None:
    names, num_points, centres = _model(out)
    ref_names, ref_points, ref_centres = _model(reference)
    assert names == ref_names and len(names) >= NUM_VIEWS - 1
    assert num_points == ref_points
    diff = max(np.abs(centres[n] - ref_centres[n]).max() for n in names)
    assert diff < 1e-6, diff


def test_two_runs_give_identical_matches_and_model(scene, reference, tmp_path):
    out = tmp_path / "again"
    _run(scene, out)
    ref_m, m = _matches(reference), _matches(out)
    assert len(m) == len(ref_m) > 100
    for key, value in ref_m.items():
        assert np.array_equal(m[key], value), key
    a = read_database(reference / "database_verified.db").two_view_geometries
    b = read_database(out / "database_verified.db").two_view_geometries
    assert sorted(a) == sorted(b)
    for pair, g in a.items():
        assert np.array_equal(g.inlier_matches, b[pair].inlier_matches), pair
    _assert_same_model(out, reference)


def test_killed_during_matching_resumes_to_the_same_result(scene, reference, tmp_path):
    out = tmp_path / "out"
    parts = out / "matches.parts"
    proc, _ = _start(scene, out)
    _kill_when(proc, lambda: parts.is_dir() and any(parts.glob("*.npz")), "matches written")
    assert not (out / "matches.h5").exists() and (out / "features.h5").is_file()
    rep = _run(scene, out, resume=True)
    resumed = rep["extra"]["resumed"]
    assert resumed["features"] and not resumed["database"]
    assert 0 < resumed["matched_pairs"] < rep["extra"]["num_pairs"]
    assert not parts.exists()
    ref_m = _matches(reference)
    m = _matches(out)
    assert m.keys() == ref_m.keys()
    assert all(np.array_equal(m[k], v) for k, v in ref_m.items())
    _assert_same_model(out, reference)


def test_killed_during_mapping_resumes_to_the_same_result(scene, reference, tmp_path):
    out = tmp_path / "out"
    proc, log = _start(scene, out)
    _kill_when(proc, lambda: "mapping (incremental)" in log.read_text(), "mapping")
    assert not (out / "report.json").exists(), "the run finished before it was killed"
    rep = _run(scene, out, resume=True)
    resumed = rep["extra"]["resumed"]
    assert resumed["features"] and resumed["database"]
    assert resumed["matched_pairs"] == rep["extra"]["num_pairs"]
    _assert_same_model(out, reference)
    assert rep["num_points3d"] == json.loads((reference / "report.json").read_text())[
        "num_points3d"]


def test_hloc_layout_round_trip(reference, scene):
    """Read features.h5 / matches.h5 the way hloc's utils/io.py does and compare with the
    database the same run wrote."""
    db = read_database(reference / "database_verified.db", ours=True)
    with h5py.File(reference / "features.h5", "r") as fd:
        for name, kps in db.keypoints.items():
            grp = fd[name]
            assert np.allclose(grp["keypoints"].__array__(), kps, atol=1e-4)
            n = len(kps)
            assert grp["descriptors"].shape == (128, n) and grp["scores"].shape == (n,)
            assert tuple(grp["image_size"].__array__()) == (640, 480)
    with h5py.File(reference / "matches.h5", "r") as fd:
        for (a, b), m in db.matches.items():
            pair, reverse = f"{a}/{b}", False  # hloc names_to_pair: name0/name1
            if pair not in fd:
                pair, reverse = f"{b}/{a}", True
            matches0 = fd[pair]["matches0"].__array__()
            scores = fd[pair]["matching_scores0"].__array__()
            assert matches0.dtype == np.int32 and scores.shape == matches0.shape
            idx = np.where(matches0 != -1)[0]
            got = np.stack([idx, matches0[idx]], -1)
            if reverse:
                got = np.flip(got, -1)
            truth = sorted(map(tuple, m))
            if "matches" in fd[pair]:
                # a keypoint of image 0 matched twice (a pair frame of orientation "auto"):
                # matches0 holds one of them, the exact list is in our extra dataset
                exact = fd[pair]["matches"].__array__().astype(np.int64)
                exact = np.flip(exact, -1) if reverse else exact
                assert sorted(map(tuple, exact)) == truth, (a, b)
                assert set(map(tuple, got)) <= set(truth), (a, b)
            else:
                assert sorted(map(tuple, got)) == truth, (a, b)


def test_resume_with_other_options_names_the_file_and_touches_nothing(reference, scene,
                                                                      tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(StageMismatchError, match=r"features\.h5.*stride.*--overwrite"):
        reconstruct(scene / "images", scene / "masks", out,
                    ReconstructConfig(features=FeaturesConfig(stride=6), mapping=CONF.mapping),
                    resume=True)
    mapping = MappingConfig(num_threads=1, min_num_matches=20)
    with pytest.raises(StageMismatchError, match=r"stages\.json.*min_num_matches"):
        reconstruct(scene / "images", scene / "masks", out,
                    ReconstructConfig(mapping=mapping), resume=True)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    # the same options: the finished run's report, nothing recomputed
    rep = reconstruct(scene / "images", scene / "masks", out, CONF, resume=True)
    assert rep.num_points3d == json.loads((reference / "report.json").read_text())[
        "num_points3d"]
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_cli_needs_overwrite_or_resume_for_a_used_folder(reference, scene, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    args = ["reconstruct", str(scene / "images"), "--masks", str(scene / "masks"),
            "--out", str(out)]
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(args + ["--resume", "--overwrite"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    # the CLI's mapper runs on every core: another mapping stage than the reference's
    assert main(args + ["--resume"]) == 2
    err = capsys.readouterr().err
    assert "stages.json" in err and "mapping.num_threads" in err and "--overwrite" in err


def _features(rng: np.random.Generator, n: int, scores: bool):
    from sadnet_sfm.types import ImageFeatures

    return ImageFeatures(
        keypoints=rng.uniform(0, 100, (n, 2)).astype(np.float32),
        cells=rng.integers(0, 12, (n, 2)).astype(np.int32),
        cell_mask=rng.random((12, 13)) > 0.5, stride=8,
        descriptors=rng.random((n, 128)).astype(np.float32),
        hol=rng.random((n, 116)).astype(np.float32), scale=0.5,
        scores=rng.random(n).astype(np.float32) if scores else None)


def test_feature_set_round_trip_with_pair_frames(tmp_path):
    """Every field the matching needs comes back exactly, extra frames included."""
    from sadnet_sfm.sfm.resume import FeatureSet, load_features, save_features
    from sadnet_sfm.sroi.canonical import Canonical

    rng = np.random.default_rng(0)
    frame = Canonical(angle_deg=90.0, scale=1.25)
    fs = FeatureSet({}, {}, {}, {}, {}, [], {"num_pair_frames": 1})
    for name, keys in (("a.png", [None]), ("sub/b.png", [None, frame])):
        parts = []
        for k, fr in enumerate(keys):
            f = _features(rng, 20 + 5 * k, scores=k == 0)
            fs.feats[(name, fr)] = f
            fs.offsets[(name, fr)] = sum(len(p) for p in parts)
            parts.append(f.keypoints_original())
        fs.keypoints[name] = np.concatenate(parts)
        fs.local_descs.append(fs.feats[(name, None)].descriptors)
    fs.pair_frames[("a.png", "sub/b.png")] = [(("a.png", None), ("sub/b.png", frame))]
    names = ["a.png", "sub/b.png"]
    values = {"stage": "features", "x": 1}
    path = save_features(tmp_path / "features.h5", fs, names,
                         {n: (200, 100) for n in names}, values)
    back = load_features(path, names, values)
    assert back.offsets == fs.offsets and back.pair_frames == fs.pair_frames
    assert back.canonical == fs.canonical and back.feats.keys() == fs.feats.keys()
    for key, f in fs.feats.items():
        g = back.feats[key]
        for field in ("keypoints", "cells", "cell_mask", "descriptors", "hol"):
            assert np.array_equal(getattr(g, field), getattr(f, field)), (key, field)
        assert (g.scores is None) == (f.scores is None) and g.scale == f.scale
        assert g.stride == f.stride
    assert all(np.array_equal(x, y) for x, y in zip(back.local_descs, fs.local_descs, strict=True))
    with pytest.raises(StageMismatchError, match=r"features\.h5.*\bx\b.*--overwrite"):
        load_features(path, names, {"stage": "features", "x": 2})


def test_matches_that_matches0_cannot_hold_are_kept_exactly(tmp_path):
    from sadnet_sfm.io.hloc import read_pair_matches, write_pair_matches

    # keypoint 3 of image 0 matched twice (an extra frame), rows not in index order
    m = np.array([[5, 1], [3, 2], [3, 7]])
    s = np.array([0.5, 0.25, 0.75], np.float32)
    exact = np.array([[1, 4], [3, 0]])
    with h5py.File(tmp_path / "m.h5", "w") as fd:
        write_pair_matches(fd, "x/a.png", "b.png", m, s, num0=8)
        write_pair_matches(fd, "c.png", "d.png", exact, s[:2], num0=4)
    with h5py.File(tmp_path / "m.h5", "r") as fd:
        assert "x-a.png/b.png" in fd and "matches" in fd["x-a.png/b.png"]
        assert "matches" not in fd["c.png/d.png"]
        got, sc = read_pair_matches(fd, "x/a.png", "b.png")
        assert np.array_equal(got, m) and np.array_equal(sc, s)
        got, _ = read_pair_matches(fd, "d.png", "c.png")  # reversed, as hloc's find_pair
        assert np.array_equal(got, exact[:, ::-1])
        assert read_pair_matches(fd, "a.png", "c.png") is None


def test_sift_feature_set_round_trip(tmp_path):
    from sadnet_sfm.sfm.resume import FeatureSet, load_features, save_features

    rng = np.random.default_rng(1)
    names = ["a.png", "b.png"]
    desc = {n: rng.random((30 + k, 128)).astype(np.float32) for k, n in enumerate(names)}
    fs = FeatureSet({}, {}, {}, dict(desc), {n: rng.random((len(d), 2)).astype(np.float32)
                                            for n, d in desc.items()},
                    list(desc.values()), None)
    values = {"stage": "features", "matcher": "sift"}
    path = save_features(tmp_path / "features.h5", fs, names, {n: (64, 48) for n in names},
                         values)
    back = load_features(path, names, values)
    assert not back.feats and back.canonical is None and not back.pair_frames
    for n in names:
        assert np.array_equal(back.sift[n], desc[n])
        assert np.array_equal(back.keypoints[n], fs.keypoints[n])
    with h5py.File(path, "r") as fd:
        assert fd["a.png"]["descriptors"].shape == (128, 30)


def test_import_hloc_of_our_own_files_gives_the_same_model(reference, scene, tmp_path):
    """hloc-layout files in, our verification and mapping: the run's own features.h5 /
    matches.h5 give its database and model again; keypoints outside the masks go."""
    from sadnet_sfm.sfm.import_hloc import import_hloc, masked_matches

    out = tmp_path / "imported"
    assert main(["import-hloc", str(reference / "features.h5"), str(reference / "matches.h5"),
                 str(reference / "pairs.txt"), "--images", str(scene / "images"), "--masks",
                 str(scene / "masks"), "--out", str(out)]) == 0
    a = read_database(reference / "database_verified.db")
    b = read_database(out / "database.db")
    assert all(np.array_equal(a.keypoints[n], b.keypoints[n]) for n in a.keypoints)
    assert sorted(a.two_view_geometries) == sorted(b.two_view_geometries)
    rep = import_hloc(reference / "features.h5", reference / "matches.h5",
                      reference / "pairs.txt", scene / "images", scene / "masks",
                      tmp_path / "imported1", CONF)
    _assert_same_model(tmp_path / "imported1", reference)
    assert rep.method == "hloc_ours_incremental"
    assert rep.num_registered == NUM_VIEWS - sum(
        1 for _ in json.loads((reference / "report.json").read_text())["extra"][
            "dropped_views"])
    # half masks: only the keypoints on their left half stay, matches re-indexed to them
    names = sorted(a.keypoints)
    half = {}
    for n in names:
        m = np.zeros((480, 640), bool)
        m[:, :320] = True
        half[n] = m
    pairs = [tuple(line.split()) for line in (reference / "pairs.txt").read_text().splitlines()]
    kps, matches = masked_matches(reference / "features.h5", reference / "matches.h5", pairs,
                                  half)
    full, _ = masked_matches(reference / "features.h5", reference / "matches.h5", pairs,
                             {n: np.ones((480, 640), bool) for n in names})
    for n in names:
        assert np.all(kps[n][:, 0] < 319.5) and 0 < len(kps[n]) < len(full[n])
    for (p, q), m in matches.items():
        assert m[:, 0].max() < len(kps[p]) and m[:, 1].max() < len(kps[q])


def test_stage_hash_holds_the_package_version(monkeypatch):
    """Another release of the package never resumes this one's stages."""
    from sadnet_sfm.config import to_dict
    from sadnet_sfm.sfm import resume

    conf = to_dict(ReconstructConfig())
    before = resume.stage_values(conf, {"images": []})
    monkeypatch.setattr(resume, "__version__", "999.0")
    after = resume.stage_values(conf, {"images": []})
    assert all(resume.stage_hash(before[k]) != resume.stage_hash(after[k]) for k in before)
