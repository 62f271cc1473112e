"""`sadnet-sfm export`: layouts, conventions and round trips of every target, and the
alignment of undistorted masks with their undistorted images.

Checked against the targets' own loaders where they run here (nerfstudio's dataparser,
when importable; COLMAP models through pycolmap) and otherwise against their documented
formats: 3DGS reads ``images.bin`` / ``cameras.bin`` with its own binary reader (parsed
here independently of pycolmap, PINHOLE only) and ``points3D.ply`` with x y z nx ny nz
red green blue; instant-ngp's loader reads ``dynamic_mask_<stem>.png`` next to each image
(non-zero = ignore) and maps ``aabb`` to its unit cube; OpenMVS's ``InterfaceCOLMAP`` reads
``sparse/*.txt`` with PINHOLE cameras and DensifyPointCloud ``<stem>.mask.png``.
"""

from __future__ import annotations

import json
import struct
import sys
import types
from pathlib import Path

import cv2  # before pycolmap (PNG writing)
import numpy as np
import pycolmap
import pytest

from sadnet_sfm.handoff.conventions import (
    NERFSTUDIO_APPLIED_TRANSFORM,
    poses_from_transforms,
    rotation_difference_deg,
)
from sadnet_sfm.handoff.export import ExportConfig, export_model
from sadnet_sfm.handoff.undistort import source_coordinates, warp_image_bilinear
from sadnet_sfm.io.reference import load_reference

ROT_TOL_DEG = 1e-6


@pytest.fixture(scope="module")
def run(tmp_path_factory, synthetic_run):
    return synthetic_run(tmp_path_factory.mktemp("handoff"))


def _poses(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for image in rec.images.values():
        pose = image.cam_from_world()
        out[image.name] = (np.asarray(pose.rotation.matrix()), np.asarray(pose.translation))
    return out


def _assert_same_poses(ours, back, rename=lambda n: n):
    assert len(back) == len(ours)
    for name, (R, t) in ours.items():
        R2, t2 = back[rename(name)]
        assert rotation_difference_deg(R, R2) < ROT_TOL_DEG
        assert np.allclose(-R.T @ t, -R2.T @ t2, atol=1e-9)


def _object_points(run) -> np.ndarray:
    """The model's points whose observations are all inside the masks."""
    rec, masks = run["rec"], run["masks"]
    keep = []
    for p in rec.points3D.values():
        inside = True
        for el in p.track.elements:
            image = rec.images[el.image_id]
            x, y = np.floor(image.points2D[el.point2D_idx].xy).astype(int)
            inside &= bool(masks[image.name][y, x])
        if inside:
            keep.append(p.xyz)
    return np.array(keep)


def _read_ply_xyz(path: Path) -> tuple[list[str], np.ndarray]:
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode().splitlines()
    props = [line.split()[-1] for line in header if line.startswith("property")]
    types_ = {"float": "<f4", "uchar": "u1"}
    dtype = [(line.split()[-1], types_[line.split()[1]]) for line in header
             if line.startswith("property")]
    data = np.frombuffer(raw[end:], dtype=dtype)
    return props, np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)


def test_nerfstudio_layout_masks_and_round_trip(run, tmp_path):
    res = export_model(run["out"], ExportConfig("nerfstudio", downscale=(1, 2, 4, 8)),
                       dest=tmp_path / "ns")
    meta = json.loads((res.dest / "transforms.json").read_text())
    assert meta["ply_file_path"] == "sparse_pc.ply"
    assert np.allclose(meta["applied_transform"], NERFSTUDIO_APPLIED_TRANSFORM)
    back = poses_from_transforms(res.dest / "transforms.json")
    _assert_same_poses(_poses(run["rec"]), back, lambda n: f"images/{n}")
    for frame in meta["frames"]:
        img = cv2.imread(str(res.dest / frame["file_path"]), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(res.dest / frame["mask_path"]), cv2.IMREAD_UNCHANGED)
        assert mask.ndim == 2 and mask.shape == img.shape[:2]  # single channel, same size
        assert set(np.unique(mask)) <= {0, 255}
        name = Path(frame["file_path"]).name
        # a PINHOLE model is undistorted to itself: the mask is the run's mask, 0 = ignore
        assert np.array_equal(mask > 0, run["masks"][name])
        assert (frame["w"], frame["h"]) == (img.shape[1], img.shape[0])
        for d in (2, 4, 8):
            small = cv2.imread(str(res.dest / f"images_{d}" / name))
            small_mask = cv2.imread(str(res.dest / f"masks_{d}" / Path(frame["mask_path"]).name),
                                    cv2.IMREAD_UNCHANGED)
            assert small.shape[:2] == small_mask.shape == (img.shape[0] // d, img.shape[1] // d)
    # sparse_pc.ply: the object points only, in nerfstudio's world axes
    props, xyz = _read_ply_xyz(res.dest / "sparse_pc.ply")
    expected = _object_points(run)
    A = NERFSTUDIO_APPLIED_TRANSFORM
    assert res.num_points == len(expected) == len(xyz) and res.num_points_dropped > 0
    assert np.allclose(np.sort(xyz, axis=0), np.sort(expected @ A[:, :3].T, axis=0), atol=1e-5)


def _nerfstudio_parser():
    try:
        import torch.utils.tensorboard  # noqa: F401  (nerfstudio's writer imports it)
    except ImportError:
        stub = types.ModuleType("torch.utils.tensorboard")
        stub.SummaryWriter = object
        sys.modules.setdefault("torch.utils.tensorboard", stub)
    try:
        from nerfstudio.data.dataparsers.nerfstudio_dataparser import (
            NerfstudioDataParserConfig,
        )
    except ImportError as exc:
        pytest.skip(f"nerfstudio's dataparser is not importable here ({exc})")
    return NerfstudioDataParserConfig


def test_nerfstudio_own_dataparser_loads_export(run, tmp_path):
    config = _nerfstudio_parser()
    import torch
    from nerfstudio.data.utils.data_utils import get_image_mask_tensor_from_path

    res = export_model(run["out"], ExportConfig("nerfstudio", downscale=(1, 2)),
                       dest=tmp_path / "ns")
    parser = config(data=res.dest, downscale_factor=2, orientation_method="none",
                    center_method="none", auto_scale_poses=False, train_split_fraction=1.0,
                    load_3D_points=True).setup()
    out = parser.get_dataparser_outputs("train")
    assert len(out.image_filenames) == len(out.mask_filenames) == res.num_images
    assert all("images_2" in str(p) for p in out.image_filenames)
    assert out.metadata["points3D_xyz"].shape == (res.num_points, 3)
    meta = json.loads((res.dest / "transforms.json").read_text())
    c2w = torch.tensor([f["transform_matrix"] for f in meta["frames"]], dtype=torch.float32)
    order = np.argsort([f["file_path"] for f in meta["frames"]])
    assert torch.allclose(out.cameras.camera_to_worlds, c2w[order][:, :3, :4], atol=1e-6)
    mask = get_image_mask_tensor_from_path(out.mask_filenames[0])
    assert mask.dtype == torch.bool and tuple(mask.shape[:2]) == (
        int(out.cameras.height[0]), int(out.cameras.width[0]))


def test_instant_ngp_masks_bounds_and_round_trip(run, tmp_path):
    res = export_model(run["out"], ExportConfig("instant-ngp"), dest=tmp_path / "ngp")
    path = res.dest / "transforms.json"
    meta = json.loads(path.read_text())
    _assert_same_poses(_poses(run["rec"]), poses_from_transforms(path),
                       lambda n: f"images/{n}")
    # the NeRF reader of sadnet_sfm.io.reference (written for instant-ngp's fox) agrees
    ref = load_reference(path)
    _assert_same_poses(_poses(run["rec"]), {n: (c.R, c.t) for n, c in ref.cameras.items()})
    assert meta["aabb_scale"] in (1, 2, 4, 8, 16, 32, 64, 128)
    lo, hi = np.asarray(meta["aabb"])
    pts = run["surface"]  # the object (strays inside every silhouette may fall outside)
    assert np.all(pts.min(0) >= lo) and np.all(pts.max(0) <= hi)
    size = pts.max(0) - pts.min(0)
    assert np.all(hi - lo < 1.5 * size)  # the object's bounds, not the room's
    for frame in meta["frames"]:
        img_path = res.dest / frame["file_path"]
        dyn = cv2.imread(str(img_path.with_name(f"dynamic_mask_{img_path.stem}.png")),
                         cv2.IMREAD_UNCHANGED)
        assert dyn.shape == cv2.imread(str(img_path)).shape[:2]
        assert np.array_equal(dyn != 0, ~run["masks"][img_path.name])  # non-zero = ignore
        assert {"fl_x", "fl_y", "cx", "cy", "w", "h"} <= set(frame)


def _read_cameras_bin(path: Path) -> dict[int, tuple[int, int, int, tuple[float, ...]]]:
    """COLMAP cameras.bin as 3DGS's colmap_loader reads it (model ids: 0 SIMPLE_PINHOLE,
    1 PINHOLE, ...)."""
    raw = path.read_bytes()
    n = struct.unpack_from("<Q", raw, 0)[0]
    off, out = 8, {}
    nparams = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8}
    for _ in range(n):
        cam_id, model, w, h = struct.unpack_from("<iiQQ", raw, off)
        off += 24
        k = nparams[model]
        out[cam_id] = (model, w, h, struct.unpack_from(f"<{k}d", raw, off))
        off += 8 * k
    return out


def _read_images_bin(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, int]]:
    raw = path.read_bytes()
    n = struct.unpack_from("<Q", raw, 0)[0]
    off, out = 8, {}
    for _ in range(n):
        _, qw, qx, qy, qz, tx, ty, tz, cam_id = struct.unpack_from("<idddddddi", raw, off)
        off += 64
        end = raw.index(b"\x00", off)
        name = raw[off:end].decode()
        off = end + 1
        npts = struct.unpack_from("<Q", raw, off)[0]
        off += 8 + 24 * npts
        q = np.array([qw, qx, qy, qz])
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        out[name] = (np.asarray(R), np.array([tx, ty, tz]), cam_id)
        assert abs(np.linalg.norm(q) - 1) < 1e-9
    return out


@pytest.mark.parametrize("background", ["keep", "alpha"])
def test_3dgs_pinhole_model_and_initial_cloud(run, tmp_path, background):
    res = export_model(run["out"], ExportConfig("3dgs", background=background),
                       dest=tmp_path / "gs")
    model = res.dest / "sparse" / "0"
    cams = _read_cameras_bin(model / "cameras.bin")
    assert cams and all(m in (0, 1) for m, *_ in cams.values())  # 3DGS: PINHOLE only
    images = _read_images_bin(model / "images.bin")
    _assert_same_poses(_poses(run["rec"]), {n: (R, t) for n, (R, t, _) in images.items()})
    for name in images:
        img = cv2.imread(str(res.dest / "images" / Path(name).name), cv2.IMREAD_UNCHANGED)
        assert img is not None
        if background == "alpha":
            assert img.shape[2] == 4
            assert np.array_equal(img[..., 3] > 0, run["masks"][name])
    props, xyz = _read_ply_xyz(model / "points3D.ply")
    assert props == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert len(xyz) == len(_object_points(run)) == pycolmap.Reconstruction(model).num_points3D()


def test_openmvs_and_colmap_folders(run, tmp_path):
    res = export_model(run["out"], ExportConfig("openmvs"), dest=tmp_path / "mvs")
    lines = [ln for ln in (res.dest / "sparse" / "cameras.txt").read_text().splitlines()
             if ln and not ln.startswith("#")]
    assert lines and all(ln.split()[1] == "PINHOLE" for ln in lines)
    _assert_same_poses(_poses(run["rec"]),
                       _poses(pycolmap.Reconstruction(str(res.dest / "sparse"))))
    for name, mask in run["masks"].items():
        m = cv2.imread(str(res.dest / "images" / f"{Path(name).stem}.mask.png"), 0)
        assert np.array_equal(m > 0, mask)  # --ignore-mask-label 0 drops the background

    res = export_model(run["out"], ExportConfig("colmap", background="black"),
                       dest=tmp_path / "colmap")
    rec = pycolmap.Reconstruction(str(res.dest / "sparse"))
    _assert_same_poses(_poses(run["rec"]), _poses(rec))
    assert rec.num_points3D() == len(_object_points(run))
    assert (res.dest / "stereo" / "patch-match.cfg").is_file()
    assert "--StereoFusion.mask_path masks" in (res.dest / "run-colmap-dense.sh").read_text()
    for name, mask in run["masks"].items():
        assert np.array_equal(cv2.imread(str(res.dest / "masks" / f"{name}.png"), 0) > 0, mask)
        img = cv2.imread(str(res.dest / "images" / name))
        assert img[~mask].max() == 0  # background filled with black


def test_flat_names_refuse_collisions():
    from sadnet_sfm.handoff.targets import flat_names

    assert flat_names(["a/b.jpg", "c.png"]) == {"a/b.jpg": "a__b.jpg", "c.png": "c.png"}
    assert flat_names(["x.jpg"], png=True) == {"x.jpg": "x.png"}
    with pytest.raises(ValueError, match="both"):
        flat_names(["x.jpg", "x.png"], png=True)


def test_export_refuses_bad_options(run, tmp_path):
    with pytest.raises(ValueError, match="alpha"):
        ExportConfig("colmap", background="alpha")
    with pytest.raises(ValueError, match="nerfstudio only"):
        ExportConfig("3dgs", downscale=(1, 2))
    with pytest.raises(ValueError, match="target"):
        ExportConfig("meshroom")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("user file")
    with pytest.raises(FileExistsError):
        export_model(run["out"], ExportConfig("3dgs"), dest=tmp_path / "full", overwrite=True)
    bare = tmp_path / "bare"
    (bare / "sparse" / "0").mkdir(parents=True)
    with pytest.raises(ValueError, match="--images"):
        export_model(bare, ExportConfig("3dgs"))


# ------------------------------------------------------------- distorted camera alignment

W, H, F = 320, 240, 250.0
K1, K2 = -0.25, 0.08
DISKS = np.array([[x, y] for x in (-0.5, -0.15, 0.2, 0.5) for y in (-0.35, 0.0, 0.35)])
RADIUS = 0.06  # normalised image-plane units (15 px)


def _pattern(camera: pycolmap.Camera, ss: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Image (uint8 grey x3, anti-aliased white disks) and mask (coverage >= 0.5) of the
    known disk pattern (circles in the normalised image plane) seen by ``camera``."""
    cols, rows = np.meshgrid((np.arange(W * ss) + 0.5) / ss, (np.arange(H * ss) + 0.5) / ss)
    xy = camera.cam_from_img(np.stack([cols.ravel(), rows.ravel()], axis=1))
    d2 = ((xy[:, None, :] - DISKS[None]) ** 2).sum(-1).min(axis=1)
    inside = (d2 < RADIUS**2).reshape(H * ss, W * ss).astype(np.float32)
    cover = inside.reshape(H, ss, W, ss).mean(axis=(1, 3))
    img = np.repeat(np.clip(cover * 255 + 0.5, 0, 255).astype(np.uint8)[..., None], 3, 2)
    return img, cover >= 0.5


def _distorted_run(root: Path) -> tuple[Path, pycolmap.Camera]:
    cam = pycolmap.Camera(model="OPENCV", width=W, height=H,
                          params=[F, F, W / 2, H / 2, K1, K2, 0.0, 0.0], camera_id=1)
    img, mask = _pattern(cam)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    for i in (1, 2):
        name = f"view{i}.png"
        cv2.imwrite(str(root / "images" / name), img)
        cv2.imwrite(str(root / "masks" / f"{name}.png"), mask.astype(np.uint8) * 255)
        image = pycolmap.Image(name=name, camera_id=1, image_id=i)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([W / 2, H / 2]))])
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([0.1 * i, 0, 0]))
        rec.add_image_with_trivial_frame(image, pose)
    track = pycolmap.Track()
    track.add_element(1, 0)
    track.add_element(2, 0)
    rec.add_point3D(np.array([0.0, 0.0, 4.0]), track, np.zeros(3, np.uint8))
    out = root / "out"
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write(str(out / "sparse" / "0"))
    return out, cam


def _centroids(weights: np.ndarray, centres: np.ndarray, r_px: float) -> np.ndarray:
    h, w = weights.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # COLMAP coords
    out = []
    for cx, cy in centres:
        win = (cols - cx) ** 2 + (rows - cy) ** 2 < (1.6 * r_px) ** 2
        wts = weights * win
        out.append([(wts * cols).sum() / wts.sum(), (wts * rows).sum() / wts.sum()])
    return np.array(out)


@pytest.mark.parametrize("target", ["colmap", "nerfstudio"])
def test_undistorted_mask_stays_on_its_image(tmp_path, target):
    out, cam = _distorted_run(tmp_path)
    res = export_model(out, ExportConfig(target), dest=tmp_path / target,
                       images_dir=tmp_path / "images", masks_dir=tmp_path / "masks")
    und = pycolmap.Reconstruction(str(res.dest / "sparse")) if target == "colmap" else None
    for name in ("view1.png", "view2.png"):
        if target == "colmap":
            img = cv2.imread(str(res.dest / "images" / name), 0).astype(np.float64)
            mask = cv2.imread(str(res.dest / "masks" / f"{name}.png"), 0) > 0
            pin = und.cameras[und.find_image_with_name(name).camera_id]
        else:
            meta = json.loads((res.dest / "transforms.json").read_text())
            frame = next(f for f in meta["frames"] if f["file_path"].endswith(name))
            img = cv2.imread(str(res.dest / frame["file_path"]), 0).astype(np.float64)
            mask = cv2.imread(str(res.dest / frame["mask_path"]), 0) > 0
            pin = pycolmap.Camera(model="PINHOLE", width=frame["w"], height=frame["h"],
                                  params=[frame["fl_x"], frame["fl_y"], frame["cx"],
                                          frame["cy"]])
        assert pin.model == pycolmap.CameraModelId.PINHOLE and img.shape == mask.shape
        expected = np.asarray(pin.img_from_cam(np.c_[DISKS, np.ones(len(DISKS))]))
        r_px = RADIUS * float(pin.params[0])
        c_img = _centroids(img / 255.0, expected, r_px)
        c_mask = _centroids(mask.astype(np.float64), expected, r_px)
        assert np.abs(c_img - c_mask).max() <= 0.5  # image and mask agree
        assert np.abs(c_mask - expected).max() <= 0.5  # both where PINHOLE projects
        assert np.abs(c_img - expected).max() <= 0.5
        # distortion was real: without undistortion the disks would sit elsewhere
        orig = np.asarray(cam.img_from_cam(np.c_[DISKS, np.ones(len(DISKS))]))
        assert np.abs(orig - expected).max() > 5.0


def test_mask_maps_are_pycolmaps_image_maps(tmp_path):
    """Our maps warp the original image into pycolmap's undistorted image (bilinear)."""
    out, cam = _distorted_run(tmp_path)
    res = export_model(out, ExportConfig("colmap"), dest=tmp_path / "c",
                       images_dir=tmp_path / "images", masks_dir=tmp_path / "masks")
    und = pycolmap.Reconstruction(str(res.dest / "sparse"))
    pin = und.cameras[und.find_image_with_name("view1.png").camera_id]
    coords = source_coordinates(cam, pin)
    ours = warp_image_bilinear(cv2.imread(str(tmp_path / "images" / "view1.png")), coords)
    theirs = cv2.imread(str(res.dest / "images" / "view1.png"))
    diff = np.abs(ours.astype(int) - theirs.astype(int))
    assert diff.mean() < 0.5 and np.percentile(diff, 99.9) <= 2
    shifted = warp_image_bilinear(cv2.imread(str(tmp_path / "images" / "view1.png")),
                                  coords + 0.5)  # a half-pixel error would show
    assert np.abs(shifted.astype(int) - theirs.astype(int)).mean() > 2 * diff.mean()


def test_cli_export(run, tmp_path, capsys):
    from sadnet_sfm.cli import main

    dest = tmp_path / "cli"
    assert main(["export", str(run["out"]), "--to", "nerfstudio", "--dest", str(dest),
                 "--downscale", "1,2", "--background", "white"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["dest"] == str(dest) and printed["num_images"] == 4
    assert (dest / "images_2").is_dir() and not (dest / "images_4").exists()
    assert main(["export", str(run["out"]), "--to", "nerfstudio", "--dest", str(dest)]) == 2
    assert main(["export", str(run["out"]), "--to", "3dgs", "--downscale", "2"]) == 2
