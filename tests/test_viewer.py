"""`sadnet-sfm viz`: the static viewer page, checked as a file and in a real headless
browser (Debian's chromium; skipped with a reason where none is installed)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from sadnet_sfm.handoff.viewer import write_viewer


@pytest.fixture(scope="module")
def run(tmp_path_factory, synthetic_run):
    return synthetic_run(tmp_path_factory.mktemp("viewer"))


def _status(page: str) -> dict[str, str]:
    tag = re.search(r'<div id="viewer-status"([^>]*)>', page)
    assert tag, "no viewer-status element"
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', tag.group(1)))


def test_viewer_page_is_self_contained(run):
    path = write_viewer(run["out"])
    page = path.read_text()
    assert path == run["out"] / "viewer.html"
    assert not re.search(r"<script[^>]+src=", page)  # nothing loaded from elsewhere
    markup = re.sub(r"<script[^>]*>.*?</script>", "", page, flags=re.S)
    assert not re.search(r'(src|href)="https?://', markup)
    assert "Plotly" in page and len(page) > 1_000_000  # plotly.js inlined
    status = _status(page)
    rec = run["rec"]
    assert int(status["expected-points"]) == rec.num_points3D()
    assert int(status["expected-cameras"]) == rec.num_reg_images()
    assert page.count('<img src="data:image/jpeg;base64,') == len(run["scene"].names) + 3
    # matches: the shared tracks as inliers, the 10 random ones as rejected
    assert re.search(r"\d+ inliers \(green\), 10 rejected \(red\)", page)
    # per-image numbers: observations of every registered image
    for image in rec.images.values():
        row = re.search(rf"<tr><td>{re.escape(image.name)}</td><td>yes</td><td>(\d+)</td>",
                        page)
        assert row and int(row.group(1)) == image.num_points3D


def test_viewer_shows_evaluation_and_baseline(run, tmp_path):
    out = run["out"]
    report = json.loads((out / "report.json").read_text())
    name = run["scene"].names[0]
    report["pose_error"] = {"rotation_deg_median": 0.123,
                            "per_image": {name: {"rotation_deg": 0.4567, "center_rel": 0.01}}}
    (out / "report.json").write_text(json.dumps(report))
    base = tmp_path / "baseline"
    shutil.copytree(out / "sparse", base / "sparse")
    page = write_viewer(out, baseline_dir=base).read_text()
    assert "<td>0.4567</td>" in page and "baseline registered" in page
    assert "baseline cameras" in page


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="no chromium here (apt-get install -y chromium)")
def test_viewer_in_headless_chromium(run, tmp_path):
    path = write_viewer(run["out"])
    flags = ["chromium", "--headless", "--no-sandbox", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--virtual-time-budget=20000",
             "--window-size=1280,1800", f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(flags + ["--dump-dom", path.as_uri()], capture_output=True,
                         text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    status = _status(dom.stdout)
    assert status.get("errors") == "[]", status  # no JavaScript error on the page
    assert status["webgl"] == "true"  # plotly created its WebGL scene
    assert status["points"] == status["expected-points"] == str(run["rec"].num_points3D())
    assert status["cameras"] == status["expected-cameras"] == str(run["rec"].num_reg_images())
    assert "Uncaught" not in dom.stderr
    shot = tmp_path / "viewer.png"
    res = subprocess.run(flags + [f"--screenshot={shot}", path.as_uri()], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img.shape[:2] == (1800, 1280) and img.std() > 10  # not a blank page


def test_reconstruct_viz_flag_writes_the_page(run, monkeypatch, tmp_path):
    from sadnet_sfm import cli
    from sadnet_sfm.sfm import pipeline
    from sadnet_sfm.sfm.report import report_from_reconstruction

    def fake_reconstruct(images, masks, out, conf, overwrite=False, resume=False):
        shutil.copytree(run["out"], out, dirs_exist_ok=True)
        return report_from_reconstruction(run["rec"], 4, {"total": 1.0}, None)

    monkeypatch.setattr(pipeline, "reconstruct", fake_reconstruct)
    out = tmp_path / "run"
    scene = run["root"] / "scene"
    assert cli.main(["reconstruct", str(scene / "images"), "--masks", str(scene / "masks"),
                     "--out", str(out), "--viz"]) == 0
    assert (out / "viewer.html").is_file()
    assert np.isfinite(len((out / "viewer.html").read_text()))


def test_viewer_offers_the_mesh(run, tmp_path):
    import open3d as o3d

    out = tmp_path / "with_mesh"
    shutil.copytree(run["out"], out)
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.5)
    sphere.vertex_colors = o3d.utility.Vector3dVector(np.full((len(sphere.vertices), 3), 0.5))
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), sphere)
    page = write_viewer(out).read_text()
    assert f"mesh ({len(sphere.triangles)} triangles)" in page
