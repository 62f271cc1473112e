"""Automatic object masks (``sadnet-sfm segment``): the hull, the refinement, the stage on
the synthetic scene, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from PIL import Image

from sadnet_sfm.cli import main
from sadnet_sfm.segment import SegmentConfig, check_examples, segment_images
from sadnet_sfm.segment.cameras import ViewCamera
from sadnet_sfm.segment.multiview import (
    HullConfig,
    fixation_point,
    free_space,
    project_hull,
    visual_hull,
    visual_hulls,
)
from sadnet_sfm.segment.refine import colour_models, grabcut_refine
from sadnet_sfm.segment.salient import salient_available


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _ring(n: int, target: np.ndarray, radius: float = 4.0, size: int = 320,
          focal: float = 400.0) -> dict[str, ViewCamera]:
    """``n`` cameras on a ring (two heights) looking at ``target``."""
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        c = target + np.array([radius * np.cos(a), radius * np.sin(a), 1.5 * (-1) ** i])
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        cam = pycolmap.Camera(model="PINHOLE", width=size, height=size,
                              params=[focal, focal, size / 2, size / 2])
        cams[f"{i:02d}.png"] = ViewCamera(R, -R @ c, cam)
    return cams


def _ellipsoid_masks(cams: dict[str, ViewCamera], centre: np.ndarray,
                     axes: np.ndarray) -> dict[str, np.ndarray]:
    """Exact silhouettes of an axis-aligned ellipsoid (dense surface samples)."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 200), np.linspace(0, np.pi, 100))
    pts = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1)
    pts = centre + pts.reshape(-1, 3) * axes
    out = {}
    for n, cam in cams.items():
        uv, _ = cam.project(pts)
        m = np.zeros((cam.camera.height, cam.camera.width), np.uint8)
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(m, hull, 1)
        out[n] = m > 0
    return out


def test_fixation_point_is_where_the_cameras_look() -> None:
    target = np.array([0.3, -0.2, 0.5])
    fix = fixation_point(_ring(10, target))
    np.testing.assert_allclose(fix.point, target, atol=1e-9)
    assert fix.in_front == 1.0 and fix.conditioning > 0.1
    # parallel optical axes (a static camera seen from one place) pin nothing down
    cams = _ring(10, target)
    one = next(iter(cams.values()))
    same = {f"{i}": ViewCamera(one.R, one.t + 1e-3 * i, one.camera) for i in range(5)}
    assert fixation_point(same).conditioning < 1e-6


def test_hull_reprojects_the_silhouettes_and_resists_a_wrong_mask() -> None:
    centre, axes = np.array([0.3, -0.2, 0.5]), np.array([0.8, 0.5, 0.6])
    cams = _ring(12, centre)
    masks = _ellipsoid_masks(cams, centre, axes)
    wrong = dict(masks)
    wrong["00.png"] = np.zeros_like(masks["00.png"])  # the salient net found nothing
    wrong["01.png"] = np.ones_like(masks["01.png"])  # ... or took the whole image
    fix = fixation_point(cams)
    # tolerance 0.1: one miss of 12 views; the vote then keeps a little more around it
    for given, tol, least in ((masks, 0.0, 0.92), (wrong, 0.1, 0.87)):
        hull = visual_hull(cams, given, fix, HullConfig(resolution=96, tolerance=tol))
        assert hull.num_occupied > 0
        for n in ("00.png", "01.png", "05.png"):
            sil = project_hull(hull, cams[n], masks[n].shape, 1.0)
            assert _iou(sil, masks[n]) > least, (n, tol, _iou(sil, masks[n]))
            assert (sil & masks[n]).sum() / masks[n].sum() > 0.98  # nothing cut off


def test_hulls_of_several_tolerances_on_one_grid_match_one_grid_each() -> None:
    centre, axes = np.array([0.3, -0.2, 0.5]), np.array([0.8, 0.5, 0.6])
    cams = _ring(12, centre)
    masks = _ellipsoid_masks(cams, centre, axes)
    masks["01.png"] = np.ones_like(masks["01.png"])  # a wrong mask: the tolerances differ
    fix = fixation_point(cams)
    conf = HullConfig(resolution=64)
    shared = visual_hulls(cams, masks, fix, (0.0, 0.1), conf)
    assert list(shared) == [0.0, 0.1]
    for tol, hull in shared.items():
        alone = visual_hull(cams, masks, fix, HullConfig(resolution=64, tolerance=tol))
        for n in ("00.png", "05.png"):
            a = project_hull(hull, cams[n], masks[n].shape, 1.0)
            b = project_hull(alone, cams[n], masks[n].shape, 1.0)
            assert _iou(a, b) > 0.97, (tol, n, _iou(a, b))
    one = visual_hulls(cams, masks, fix, (0.1,), conf)[0.1]
    alone = visual_hull(cams, masks, fix, HullConfig(resolution=64, tolerance=0.1))
    assert (one.occupied == alone.occupied).all() and one.voxel_size == alone.voxel_size


def test_an_object_cut_by_the_image_border_reaches_the_border() -> None:
    centre, axes = np.array([0.3, -0.2, 0.5]), np.array([0.8, 0.5, 0.6])
    cams = _ring(12, centre)
    # in four views the principal point moves right: the object leaves the image there
    cut = ["01.png", "04.png", "07.png", "10.png"]
    for n in cut:
        cam = cams[n]
        shifted = pycolmap.Camera(model="PINHOLE", width=320, height=320,
                                  params=[400.0, 400.0, 300.0, 160.0])
        cams[n] = ViewCamera(cam.R, cam.t, shifted)
    masks = _ellipsoid_masks(cams, centre, axes)
    for n in cut:
        assert masks[n][:, -1].sum() > 40  # the exact mask is cut by the right border
    fix = fixation_point(cams)
    # the out-of-image part is no evidence against the voxels there, in both votes
    hulls = {}
    for tol in (0.0, 0.3):
        hull = hulls[tol] = visual_hull(cams, masks, fix, HullConfig(resolution=96,
                                                                     tolerance=tol))
        for n in cut:
            sil = project_hull(hull, cams[n], masks[n].shape, 1.0)
            edge = masks[n][:, -1]
            assert (sil[:, -1] & edge).sum() / edge.sum() > 0.95, (n, tol)
            assert (sil & masks[n]).sum() / masks[n].sum() > 0.98, (n, tol)
    # the refinement keeps a silhouette cut by the border at the border
    rng = np.random.default_rng(2)
    n = cut[0]
    img = rng.integers(0, 80, (320, 320, 3)).astype(np.uint8)
    img[masks[n]] = rng.integers(150, 255, (int(masks[n].sum()), 3))
    sil = project_hull(hulls[0.0], cams[n], masks[n].shape, 1.0)
    out = grabcut_refine(img, sil)
    assert (out[:, -1] & masks[n][:, -1]).sum() / masks[n][:, -1].sum() > 0.95
    assert _iou(out, masks[n]) > 0.95


def test_free_space_counts_the_rays_that_cross_a_voxel() -> None:
    cam = pycolmap.Camera(model="PINHOLE", width=64, height=64, params=[50, 50, 32, 32])
    cams = {"a.png": ViewCamera(np.eye(3), np.zeros(3), cam)}
    points = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0], [2.0, 0.0, 10.0]])
    observed = {"a.png": np.array([0, 2])}  # point 1 is not observed by the view
    shape = (5, 5, 12)
    counts = free_space(points, observed, cams, np.array([-2.0, -2.0, 0.5]), 1.0, shape,
                        margin=2.0)
    # voxel (i, j, k) spans x in [i - 2.5, i - 1.5), z in [k, k + 1): the ray to (0, 0, 10)
    # crosses the column i = j = 2 up to z = 8
    expected = np.zeros(shape, np.int32)
    expected[2, 2, :9] = 1
    # the ray to (2, 0, 10) runs along x = z / 5 (the margin: 2 voxel sides before it)
    z = np.linspace(0.0, np.sqrt(104) - 2.0, 4000) / np.sqrt(104) * 10.0
    cells = {(int(np.floor(x + 2.5)), 2, int(np.floor(zz))) for x, zz in zip(z / 5, z, strict=True)}
    for c in cells:
        expected[c] += 1
    assert (counts == expected).all(), np.argwhere(counts != expected)


def test_free_space_carves_the_background_a_loose_vote_keeps() -> None:
    centre, axes = np.array([0.3, -0.2, 0.5]), np.array([0.8, 0.5, 0.6])
    cams = _ring(12, centre)
    exact = _ellipsoid_masks(cams, centre, axes)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (41, 41))
    loose = {n: cv2.dilate(m.astype(np.uint8), k) > 0 for n, m in exact.items()}
    # textured background: points on a sphere around the object, each observed by the
    # views that see it (in the image, not hidden by the ellipsoid)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    points = centre + 2.5 * d / np.linalg.norm(d, axis=1, keepdims=True)
    observed = {}
    for n, cam in cams.items():
        uv, depth = cam.project(points)
        inside = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv < 320).all(1) & (depth > 0)
        c = cam.center
        ray = points - c
        # ray-ellipsoid intersection in the ellipsoid's unit-sphere coordinates
        o, r = (c - centre) / axes, ray / axes
        a, b, cc = (r * r).sum(1), 2 * (o * r).sum(1), (o * o).sum() - 1.0
        disc = b * b - 4 * a * cc
        t0 = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        hidden = (disc > 0) & (t0 > 0) & (t0 < 1)
        observed[n] = np.flatnonzero(inside & ~hidden)
    fix = fixation_point(cams)
    conf = HullConfig(resolution=64, tolerance=0.0)
    plain = visual_hull(cams, loose, fix, conf)
    carved = visual_hull(cams, loose, fix, conf, points=points, observed=observed)
    assert carved.num_occupied < plain.num_occupied
    for n in ("00.png", "03.png", "07.png"):
        before = _iou(project_hull(plain, cams[n], exact[n].shape, 1.0), exact[n])
        sil = project_hull(carved, cams[n], exact[n].shape, 1.0)
        after = _iou(sil, exact[n])
        assert after > before + 0.05, (n, before, after)
        assert (sil & exact[n]).sum() / exact[n].sum() > 0.97  # the object stays


def test_grabcut_refine_recovers_a_disc_from_a_rough_prior() -> None:
    rng = np.random.default_rng(0)
    h, w = 160, 200
    img = rng.integers(0, 80, (h, w, 3)).astype(np.uint8)  # dark noisy background
    truth = np.zeros((h, w), np.uint8)
    cv2.circle(truth, (100, 80), 40, 1, -1)
    truth = truth > 0
    img[truth] = rng.integers(150, 255, (truth.sum(), 3))
    def disc(cx: int, cy: int, r: int) -> np.ndarray:
        m = np.zeros((h, w), np.uint8)
        cv2.circle(m, (cx, cy), r, 1, -1)
        return m > 0

    # a first guess a few px off (its core is still inside the object)
    assert _iou(grabcut_refine(img, disc(101, 81, 42)), truth) > 0.97
    # a first guess that misses most of the object, inside a loose hull
    out = grabcut_refine(img, disc(95, 80, 20), hull=disc(104, 84, 52))
    assert _iou(out, truth) > 0.97


def test_colour_models_of_other_views_recover_a_part_the_guess_misses() -> None:
    rng = np.random.default_rng(1)
    h, w = 160, 200

    def view(x0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 1] = rng.integers(120, 200, (h, w))  # green noisy background
        img[..., 0] = rng.integers(0, 60, (h, w))
        red = np.zeros((h, w), bool)
        blue = np.zeros((h, w), bool)
        red[40:120, x0:x0 + 50] = True
        blue[40:120, x0 + 50:x0 + 90] = True
        img[red] = np.stack([rng.integers(180, 255, red.sum()), rng.integers(0, 50, red.sum()),
                             rng.integers(0, 50, red.sum())], 1)
        img[blue] = np.stack([rng.integers(0, 50, blue.sum()), rng.integers(0, 50, blue.sum()),
                              rng.integers(180, 255, blue.sum())], 1)
        return img, red, blue

    img1, red1, blue1 = view(30)
    obj1 = red1 | blue1
    ring = ~cv2.dilate(obj1.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert colour_models([(img1, obj1, np.zeros_like(obj1))]) is None  # no background
    models = colour_models([(img1, obj1, ring)])
    assert models is not None and models[0].shape == (1, 65) and models[1].shape == (1, 65)
    img2, red2, blue2 = view(60)
    # the guess holds the red part only; the blue part lies in the undecided region
    hull = cv2.dilate(red2.astype(np.uint8), np.ones((1, 95), np.uint8)).astype(bool)
    out = grabcut_refine(img2, red2, hull=hull, models=models)
    assert _iou(out, red2 | blue2) > 0.95


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sadnet_sfm.scenes.synthetic import SceneConfig, render_scene, write_scene

    out = tmp_path_factory.mktemp("segscene")
    return write_scene(render_scene(SceneConfig(num_views=16, width=400, height=300,
                                                focal=320.0, seed=3)), out / "scene")


def _scene_ious(masks_dir: Path, scene: Path) -> np.ndarray:
    from sadnet_sfm.io.images import mask_path_for, read_mask

    names = sorted(p.name for p in (scene / "images").iterdir())
    return np.array([_iou(read_mask(mask_path_for(masks_dir, n)),
                          read_mask(mask_path_for(scene / "masks", n))) for n in names])


@pytest.mark.skipif(salient_available() is not None, reason="needs the segment extra")
def test_auto_masks_on_the_synthetic_scene(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "masks"
    assert main(["segment", str(scene / "images"), "--out", str(out)]) == 0
    report = json.loads((out / "segment_report.json").read_text())
    assert report["method"] == "auto" and report["notes"] == []
    assert report["multiview"]["registered"] == 16
    assert all(v["source"] in ("salient+hull", "hull", "salient (confirmed by the hull)")
               for v in report["images"].values())
    ious = _scene_ious(out, scene)
    assert np.median(ious) >= 0.93 and ious.min() >= 0.85, ious
    assert (out / "overlays.jpg").is_file()
    with Image.open(out / "overlays.jpg") as im:
        assert im.size[0] >= 4 * 200


def test_shortlisted_pairs_are_the_views_that_overlap(scene: Path, tmp_path: Path) -> None:
    from sadnet_sfm.io.images import list_images
    from sadnet_sfm.io.reference import load_reference
    from sadnet_sfm.segment.cameras import shortlist_pairs

    names = list_images(scene / "images")
    database = tmp_path / "database.db"
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = 400
    opts.sift.max_num_features = 1024
    pycolmap.extract_features(database, scene / "images", image_names=names,
                              extraction_options=opts)
    pairs = shortlist_pairs(database, 3)
    assert len(set(pairs)) == len(pairs) and all(a < b for a, b in pairs)
    partners = {n: set() for n in names}
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)
    assert all(len(p) >= 3 for p in partners.values())
    # the shortlisted partners look from nearer directions than the average other view
    ref = load_reference(scene / "reference.json").cameras
    axis = {n: ref[n].R[2] for n in names}

    def angle(a: str, b: str) -> float:
        return float(np.degrees(np.arccos(np.clip(axis[a] @ axis[b], -1.0, 1.0))))

    chosen = np.mean([angle(a, b) for a, b in pairs])
    every = np.mean([angle(a, b) for i, a in enumerate(names) for b in names[i + 1:]])
    assert chosen < 0.6 * every, (chosen, every)


def test_carve_without_the_extra(scene: Path, tmp_path: Path, monkeypatch,
                                 caplog) -> None:
    """Missing onnxruntime: ``auto`` runs as ``carve`` and says how to install the extra;
    ``salient`` fails with that message and writes nothing."""
    import sadnet_sfm.segment.salient as salient

    monkeypatch.setattr(salient, "salient_available",
                        lambda weights=None: "onnxruntime is not installed: "
                        + salient.EXTRA_HINT)
    out = tmp_path / "masks"
    code = main(["segment", str(scene / "images"), "--out", str(tmp_path / "s"),
                 "--method", "salient"])
    assert code == 1 and not (tmp_path / "s").exists()
    report = segment_images(scene / "images", out)
    assert report["method"] == "carve"
    assert any('pip install "sadnet_sfm[segment]"' in n for n in report["notes"])
    ious = _scene_ious(out, scene)
    assert np.median(ious) >= 0.85, ious


def _blank_folder(path: Path, n: int = 6) -> Path:
    path.mkdir(parents=True)
    for i in range(n):
        Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(path / f"{i}.png")
    return path


def test_folder_without_an_object_fails_clearly(tmp_path: Path, capsys) -> None:
    images = _blank_folder(tmp_path / "blank")
    code = main(["segment", str(images), "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert code == 2 and "no object found" in err, err
    assert not (tmp_path / "m").exists()


def test_examples_naming_missing_images(scene: Path, tmp_path: Path, capsys) -> None:
    ex = tmp_path / "examples"
    ex.mkdir()
    for name in ("0000.png.png", "nope.jpg.png", "other.png"):
        Image.fromarray(np.zeros((300, 400), np.uint8)).save(ex / name)
    out = tmp_path / "out"
    out.mkdir()
    (out / "0000.png.png").write_bytes(b"user mask")
    code = main(["segment", str(scene / "images"), "--out", str(out), "--method", "examples",
                 "--examples", str(ex)])
    err = capsys.readouterr().err
    assert code == 2
    assert "nope.jpg.png" in err and "other.png" in err and "0000.png.png" not in err, err
    assert (out / "0000.png.png").read_bytes() == b"user mask"
    with pytest.raises(ValueError, match="nope.jpg.png"):
        check_examples(ex, ["0000.png"])
    assert check_examples(ex, ["0000.png", "nope.jpg", "other.jpg"]) == {
        "0000.png": ex / "0000.png.png", "nope.jpg": ex / "nope.jpg.png",
        "other.jpg": ex / "other.png"}


def test_existing_masks_are_not_overwritten(scene: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "0003.png.png").write_bytes(b"user mask")
    code = main(["segment", str(scene / "images"), "--out", str(out)])
    assert code == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "0003.png.png").read_bytes() == b"user mask"
    assert sorted(p.name for p in out.iterdir()) == ["0003.png.png"]


def test_config_rejects_bad_options() -> None:
    with pytest.raises(ValueError, match="method"):
        SegmentConfig(method="magic")
    with pytest.raises(ValueError, match="--sam-weights"):
        SegmentConfig(method="sam")
    with pytest.raises(ValueError, match="--examples"):
        SegmentConfig(method="examples")
    with pytest.raises(ValueError, match="tolerances"):
        SegmentConfig(tolerance_candidates=(0.2, 1.0))
    with pytest.raises(ValueError, match="max_free_rays"):
        HullConfig(max_free_rays=-1)
    with pytest.raises(ValueError, match="colour_model"):
        SegmentConfig(colour_model="global")
    with pytest.raises(ValueError, match="replaced_sure"):
        SegmentConfig(replaced_sure="all")


def test_cache_round_trip(tmp_path: Path) -> None:
    from sadnet_sfm.segment import cache
    from sadnet_sfm.segment.cameras import QuickModel

    cams = _ring(3, np.zeros(3))
    model = QuickModel(cams, np.arange(12.0).reshape(4, 3), 1.5,
                       observed={"00.png": np.array([0, 2]), "02.png": np.array([3])})
    cache.save_model(tmp_path / "c.npz", model)
    back = cache.load_model(tmp_path / "c.npz")
    assert back is not None and list(back.cameras) == list(cams) and back.error is None
    for n, c in cams.items():
        assert np.allclose(back.cameras[n].R, c.R) and np.allclose(back.cameras[n].t, c.t)
        assert np.allclose(back.cameras[n].camera.params, c.camera.params)
    assert np.array_equal(back.points, model.points) and set(back.observed) == {"00.png",
                                                                                "02.png"}
    maps = {"a.png": np.full((4, 5), 0.25, np.float32), "b.png": np.zeros((3, 2), np.float32)}
    cache.save_salient(tmp_path / "s.npz", maps)
    got = cache.load_salient(tmp_path / "s.npz", ["a.png", "b.png"])
    assert got is not None and np.allclose(got["a.png"], 0.25) and got["b.png"].shape == (3, 2)
    assert cache.load_salient(tmp_path / "s.npz", ["a.png"]) is None  # other images
    (tmp_path / "img").mkdir()
    (tmp_path / "img" / "a.png").write_bytes(b"x")
    k1 = cache.cache_key(tmp_path / "img", ["a.png"], {"w": 1})
    assert k1 != cache.cache_key(tmp_path / "img", ["a.png"], {"w": 2})


@pytest.mark.skipif(salient_available() is not None, reason="needs the segment extra")
def test_demo_on_automatic_masks(tmp_path: Path) -> None:
    """``demo --masks auto``: the object-only run on masks the tool made itself, evaluated
    against the scene's exact masks (tests/test_demo.py runs it on the exact masks)."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--masks", "auto"]) == 0
    report = json.loads((out / "report.json").read_text())
    obj, n = report["object"], report["scene"]["num_views"]
    assert report["masks"]["source"] == "auto" and obj["extra"]["masks_source"] == "auto"
    assert (out / "object" / "masks" / "overlays.jpg").is_file()
    assert report["masks"]["iou_median"] >= 0.9, report["masks"]
    assert obj["num_registered"] == obj["num_images"] == n
    assert obj["surface_error_rel_median"] <= 0.005
    assert obj["object_fraction"] >= 0.9  # against the exact masks


def test_examples_method_dispatches_to_the_sam_fine_tuning(scene: Path, tmp_path: Path,
                                                            monkeypatch) -> None:
    """``--method examples`` hands every image and the user's masks to
    ``learned.segment_from_examples`` and keeps the user's masks for their own views."""
    import sadnet_sfm.segment.learned as learned

    seen = {}

    def fake(images, examples, seed=0):
        seen["images"], seen["examples"] = sorted(images), sorted(examples)
        return {n: np.ones(img.shape[:2], bool) for n, img in images.items()}

    monkeypatch.setattr(learned, "segment_from_examples", fake)
    ex = tmp_path / "ex"
    ex.mkdir()
    drawn = np.zeros((300, 400), np.uint8)
    drawn[100:200, 150:250] = 255
    Image.fromarray(drawn).save(ex / "0002.png.png")
    out = tmp_path / "out"
    assert main(["segment", str(scene / "images"), "--out", str(out), "--method", "examples",
                 "--examples", str(ex)]) == 0
    assert seen["examples"] == ["0002.png"] and len(seen["images"]) == 16
    report = json.loads((out / "segment_report.json").read_text())
    assert report["images"]["0002.png"]["source"] == "example"
    assert report["images"]["0005.png"]["source"] == "examples"
    assert np.array_equal(np.asarray(Image.open(out / "0002.png.png")) > 0, drawn > 0)
    assert (np.asarray(Image.open(out / "0005.png.png")) > 0).all()


def test_carve_votes_with_a_budget_keep_what_the_full_count_keeps() -> None:
    """The early drop of ``carve_votes(..., budget)`` (the mesh hull's) keeps exactly the
    points the full count keeps at that tolerance; a point off-image is no evidence."""
    from sadnet_sfm.segment.multiview import carve_votes, vote_keeps

    rng = np.random.default_rng(0)
    inside = rng.random((9, 500)) < 0.9  # per view: the point projects into the image
    miss = inside & (rng.random((9, 500)) < 0.15)

    def lookup(i: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = pts[:, 0].astype(int)
        return inside[i, idx], miss[i, idx]

    pts = np.stack([np.arange(500.0), np.zeros(500), np.zeros(500)], axis=1)
    seen, misses = carve_votes(pts, range(9), lookup)
    assert np.array_equal(seen, inside.sum(0)) and np.array_equal(misses, miss.sum(0))
    for tol in (0.0, 0.2, 0.35):
        budget = int(np.floor(tol * 9 + 1e-9))
        s2, m2 = carve_votes(pts, range(9), lookup, budget)
        assert np.array_equal(vote_keeps(s2, m2, tol, 3), vote_keeps(seen, misses, tol, 3))
    assert vote_keeps(np.array([20]), np.array([7]), 0.35, 3)[0]  # 0.35 x 20 = 7 misses


def test_recropped_guesses_replace_a_guess_on_a_background_object(monkeypatch) -> None:
    """A view whose first guess is a background object gets the salient net's guess on the
    crop around the hull's silhouette; a view whose guess agrees keeps it (no net run)."""
    import sadnet_sfm.segment.loop as loop

    inputs = []

    class FakeNet:
        def __init__(self, num_threads: int = 0) -> None:
            pass

        def predict(self, rgb: np.ndarray, normalise: bool = False) -> np.ndarray:
            inputs.append(rgb.shape[:2])
            h, w = rgb.shape[:2]
            out = np.full((h, w), 0.1, np.float32)  # salient: the crop's middle 2/3
            out[h // 6:h - h // 6, w // 6:w - w // 6] = 0.9
            return out

    monkeypatch.setattr(loop, "SalientNet", FakeNet)
    h, w = 200, 300
    sil = np.zeros((h, w), bool)
    sil[80:140, 120:200] = True
    wrong = np.zeros((h, w), bool)
    wrong[10:40, 10:40] = True  # e.g. the rose on the wallpaper
    rgbs = {n: np.zeros((h, w, 3), np.uint8) for n in ("a", "b")}
    conf = SegmentConfig()
    out = loop.recropped_guesses(rgbs, {"a": sil, "b": sil}, {"a": wrong, "b": sil.copy()},
                                 ["a", "b"], conf)
    assert list(out) == ["a"] and inputs == [(60 + 2 * 14, 80 + 2 * 19)]
    assert _iou(out["a"], sil) > 0.9 and not (out["a"] & wrong).any()
