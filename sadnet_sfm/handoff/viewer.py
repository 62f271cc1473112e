"""``sadnet-sfm viz``: one self-contained static page (``OUT/viewer.html``).

The page holds, with no server and no network (plotly's JavaScript is inlined, the
pictures are inlined JPEGs): the object points and the camera frustums in 3D (plotly
``scatter3d``), the list of images (registered or not, observations, mean reprojection
error, pose error when ``evaluate`` ran), every image with its mask overlaid and its
observations, and match plots (inliers / outliers of the verified two-view geometry) for a
few pairs; ``OUT/mesh.ply``, when ``mesh`` ran, as a trace to switch on. With a baseline
run folder its model is aligned to ours (Sim(3) of the common camera centres) and shown
beside it, and its numbers are listed next to ours.

A ``<div id="viewer-status">`` receives, once plotly has drawn, the number of points and
cameras in the plot, whether a WebGL scene was created and the page's JavaScript errors
(``data-points``, ``data-cameras``, ``data-webgl``, ``data-errors``), for headless checks.
"""

from __future__ import annotations

import base64
import html
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2  # before pycolmap (PNG/JPEG writing)
import numpy as np
import pycolmap

logger = logging.getLogger("sadnet_sfm")

THUMB_SIZE = 200  # px, long side of the per-image thumbnails
MATCH_HEIGHT = 220  # px, height of each image in a match plot


@dataclass(frozen=True)
class ImageStats:
    """Per-image numbers of a model (``registered`` False: the rest is None)."""

    registered: bool
    num_observations: int | None
    reprojection_error_px: float | None


def image_stats(rec: pycolmap.Reconstruction) -> dict[str, ImageStats]:
    """{name: ImageStats} of the registered images of ``rec`` (mean reprojection error
    over the image's observations of 3D points)."""
    out = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        R, t = np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        err = None
        if obs:
            xy = np.array([o[0] for o in obs])
            X = np.array([o[1] for o in obs]) @ R.T + t
            proj = np.asarray(cam.img_from_cam(X, check_cheirality=False))
            err = float(np.nanmean(np.linalg.norm(proj - xy, axis=1)))
        out[image.name] = ImageStats(True, len(obs), err)
    return out


def _frustums(rec: pycolmap.Reconstruction, size: float,
              transform: Any = None) -> tuple[list, list, list, list[str]]:
    """Line coordinates (x, y, z lists with None breaks) of the frustums of the
    registered cameras and their names; ``transform`` maps world points (N, 3)."""
    xs, ys, zs, names = [], [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        R, t = np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)
        w, h = float(cam.width), float(cam.height)
        corners_px = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
        rays = np.asarray(cam.cam_from_img(corners_px))
        local = np.concatenate([rays, np.ones((4, 1))], axis=1) * size
        pts = np.concatenate([np.zeros((1, 3)), local]) @ R + (-R.T @ t)  # R^T (x - t)
        if transform is not None:
            pts = transform(pts)
        c, q = pts[0], pts[1:]
        segs = [(c, q[0]), (c, q[1]), (c, q[2]), (c, q[3]),
                (q[0], q[1]), (q[1], q[2]), (q[2], q[3]), (q[3], q[0])]
        for a, b in segs:
            xs += [a[0], b[0], None]
            ys += [a[1], b[1], None]
            zs += [a[2], b[2], None]
        names.append(image.name)
    return xs, ys, zs, names


def _points(rec: pycolmap.Reconstruction, max_points: int,
            seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    if len(xyz) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
        xyz, rgb = xyz[keep], rgb[keep]
    return xyz, rgb


def _scene_size(rec: pycolmap.Reconstruction) -> float:
    centres = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()])
    if len(centres) < 2:
        return 1.0
    return float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1))) or 1.0


def _baseline_transform(rec: pycolmap.Reconstruction, base: pycolmap.Reconstruction):
    """x_ours = s R x_base + t from the common registered cameras (None with < 3)."""
    from sadnet_sfm.sfm.evaluate import align_sim3

    ours = {rec.images[i].name: rec.images[i].projection_center() for i in rec.reg_image_ids()}
    theirs = {base.images[i].name: base.images[i].projection_center()
              for i in base.reg_image_ids()}
    common = sorted(set(ours) & set(theirs))
    if len(common) < 3:
        return None
    sim = align_sim3(np.array([theirs[n] for n in common]), np.array([ours[n] for n in common]))
    return sim.apply


def _mesh_trace(path: Path, max_triangles: int = 40_000) -> Any:
    """plotly Mesh3d of a vertex-coloured mesh file (decimated to ``max_triangles``)."""
    import open3d as o3d
    import plotly.graph_objects as go

    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) > max_triangles:
        mesh = mesh.simplify_quadric_decimation(max_triangles)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    colours = (np.asarray(mesh.vertex_colors) * 255).round().astype(int) if (
        mesh.has_vertex_colors()) else np.full((len(v), 3), 180)
    return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
                     vertexcolor=[f"rgb({r},{g},{b})" for r, g, b in colours],
                     name=f"mesh ({len(f)} triangles)", showlegend=True, visible="legendonly",
                     meta={"kind": "mesh", "model": "ours"}, hoverinfo="skip")


def figure_3d(rec: pycolmap.Reconstruction, baseline: pycolmap.Reconstruction | None,
              max_points: int, mesh_path: Path | None = None) -> tuple[Any, int, int]:
    """The plotly figure (with ``mesh_path``'s mesh as a trace to switch on); returns
    (figure, points drawn, cameras drawn) of our model."""
    import plotly.graph_objects as go

    size = 0.1 * _scene_size(rec)
    xyz, rgb = _points(rec, max_points)
    colours = [f"rgb({r},{g},{b})" for r, g, b in rgb]
    traces = [go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers",
                           name=f"object points ({len(xyz)})",
                           marker={"size": 2, "color": colours},
                           meta={"kind": "points", "model": "ours"}, hoverinfo="skip")]
    fx, fy, fz, names = _frustums(rec, size)
    traces.append(go.Scatter3d(x=fx, y=fy, z=fz, mode="lines", name=f"cameras ({len(names)})",
                               line={"color": "#1f77b4", "width": 2},
                               meta={"kind": "cameras", "model": "ours", "count": len(names)},
                               hoverinfo="skip"))
    if baseline is not None:
        tf = _baseline_transform(rec, baseline)
        if tf is None:
            logger.warning("viz: fewer than 3 cameras in common with the baseline; not drawn")
        else:
            bxyz, _ = _points(baseline, max_points)
            bxyz = tf(bxyz) if len(bxyz) else bxyz
            traces.append(go.Scatter3d(
                x=bxyz[:, 0], y=bxyz[:, 1], z=bxyz[:, 2], mode="markers",
                name=f"baseline points ({len(bxyz)})", visible="legendonly",
                marker={"size": 1.5, "color": "#999999"},
                meta={"kind": "points", "model": "baseline"}, hoverinfo="skip"))
            bx, by, bz, bnames = _frustums(baseline, size, tf)
            traces.append(go.Scatter3d(
                x=bx, y=by, z=bz, mode="lines", name=f"baseline cameras ({len(bnames)})",
                line={"color": "#ff7f0e", "width": 2},
                meta={"kind": "cameras", "model": "baseline", "count": len(bnames)},
                hoverinfo="skip"))
    if mesh_path is not None and mesh_path.is_file():
        traces.append(_mesh_trace(mesh_path))
    fig = go.Figure(traces)
    fig.update_layout(scene={"aspectmode": "data"}, margin={"l": 0, "r": 0, "t": 0, "b": 0},
                      height=600, legend={"x": 0, "y": 1})
    return fig, len(xyz), len(names)


def _jpeg(img: np.ndarray, quality: int = 80) -> str:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("cv2 could not encode a JPEG thumbnail")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _resize(img: np.ndarray, long_side: int) -> tuple[np.ndarray, float]:
    h, w = img.shape[:2]
    s = min(1.0, long_side / max(h, w))
    if s == 1.0:
        return img, 1.0
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))),
                      interpolation=cv2.INTER_AREA), s


def mask_thumbnail(image: np.ndarray, mask: np.ndarray | None,
                   observations: np.ndarray | None) -> str:
    """JPEG data URL: the image, background darkened outside the mask, mask outline in
    red, observations (COLMAP coordinates, (N, 2)) as green dots."""
    img = image.copy()
    if mask is not None:
        img[~mask] = (img[~mask] * 0.35).astype(np.uint8)
    small, s = _resize(img, THUMB_SIZE)
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8), small.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        small = np.ascontiguousarray(small)
        cv2.drawContours(small, contours, -1, (255, 40, 40), 1)
    if observations is not None:
        for x, y in observations * s:
            cv2.circle(small, (int(x), int(y)), 1, (40, 255, 40), -1)
    return _jpeg(small)


def match_plot(img0: np.ndarray, img1: np.ndarray, kp0: np.ndarray, kp1: np.ndarray,
               matches: np.ndarray, inliers: np.ndarray, max_lines: int = 150,
               seed: int = 0) -> str:
    """JPEG data URL: the two images side by side, inlier matches green, the other
    (rejected) matches red; at most ``max_lines`` of each, sampled."""
    def fit(img):
        s = MATCH_HEIGHT / img.shape[0]
        return cv2.resize(img, (max(1, round(img.shape[1] * s)), MATCH_HEIGHT),
                          interpolation=cv2.INTER_AREA), s

    a, sa = fit(img0)
    b, sb = fit(img1)
    canvas = np.ascontiguousarray(np.concatenate([a, b], axis=1))
    inl = {(int(i), int(j)) for i, j in inliers}
    is_in = np.array([(int(i), int(j)) in inl for i, j in matches], dtype=bool)
    rng = np.random.default_rng(seed)
    for sel, colour in ((~is_in, (230, 40, 40)), (is_in, (40, 220, 40))):
        idx = np.flatnonzero(sel)
        if len(idx) > max_lines:
            idx = rng.choice(idx, max_lines, replace=False)
        for k in idx:
            i, j = matches[k]
            p = (int(kp0[i, 0] * sa), int(kp0[i, 1] * sa))
            q = (int(kp1[j, 0] * sb) + a.shape[1], int(kp1[j, 1] * sb))
            cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
    return _jpeg(canvas)


def _choose_pairs(db, registered: set[str], num_pairs: int) -> list[tuple[str, str]]:
    """The verified pairs of registered images with the most inliers, and the one with
    the most rejected matches."""
    scored = []
    for pair, tvg in db.two_view_geometries.items():
        if pair not in db.matches or not set(pair) <= registered:
            continue
        n_in = len(tvg.inlier_matches)
        scored.append((n_in, len(db.matches[pair]) - n_in, pair))
    if not scored:
        return []
    best = [p for *_, p in sorted(scored, key=lambda s: -s[0])[: max(num_pairs - 1, 1)]]
    worst = max(scored, key=lambda s: s[1])[2]
    return best + ([worst] if worst not in best and num_pairs > 1 else [])


def _read_report(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "report.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}


def _fmt(v: Any, spec: str = ".4g") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, spec)
    return html.escape(str(v))


_STYLE = """
body{font-family:system-ui,sans-serif;margin:1.2em;color:#222}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}
th{background:#f0f0f0}tr.unreg td{color:#b00}.grid{display:flex;flex-wrap:wrap;gap:8px}
figure{margin:0;font-size:12px}figure img{display:block}
"""

_HEAD_SCRIPT = """<script>window.__viewerErrors=[];
window.addEventListener('error',function(e){window.__viewerErrors.push(String(e.message));});
(function(){var ce=console.error;console.error=function(){
window.__viewerErrors.push(Array.prototype.join.call(arguments,' '));
ce.apply(console,arguments);};})();
</script>"""

_POST_SCRIPT = """
var gd=document.getElementById('{plot_id}');var st=document.getElementById('viewer-status');
var pts=0,cams=0;gd._fullData.forEach(function(t){if(!t.meta||t.meta.model!=='ours')return;
if(t.meta.kind==='points')pts+=t._length;if(t.meta.kind==='cameras')cams+=t.meta.count;});
st.dataset.points=pts;st.dataset.cameras=cams;
var sc=gd._fullLayout&&gd._fullLayout.scene&&gd._fullLayout.scene._scene;
st.dataset.webgl=!!(sc&&sc.glplot);st.dataset.errors=JSON.stringify(window.__viewerErrors);
st.textContent='plot: '+pts+' points, '+cams+' cameras';
"""


def _image_table(names: list[str], stats: dict[str, ImageStats],
                 bstats: dict[str, ImageStats], per_image: dict[str, Any],
                 bper_image: dict[str, Any], with_baseline: bool) -> str:
    """HTML table: one row per image, ours (and the baseline's) registration and errors."""
    rows = []
    for n in names:
        s = stats.get(n, ImageStats(False, None, None))
        pe = per_image.get(n, {})
        cells = [html.escape(n), _fmt(s.registered), _fmt(s.num_observations),
                 _fmt(s.reprojection_error_px), _fmt(pe.get("rotation_deg")),
                 _fmt(pe.get("center_rel"), ".4f")]
        if with_baseline:
            b = bstats.get(n, ImageStats(False, None, None))
            bpe = bper_image.get(n, {})
            cells += [_fmt(b.registered), _fmt(b.num_observations),
                      _fmt(b.reprojection_error_px), _fmt(bpe.get("rotation_deg"))]
        cls = "" if s.registered else ' class="unreg"'
        rows.append(f"<tr{cls}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = ["image", "registered", "observations", "reproj. error (px)", "rotation error (deg)",
            "centre error / radius"]
    if with_baseline:
        head += ["baseline registered", "baseline obs.", "baseline reproj. (px)",
                 "baseline rotation error (deg)"]
    table = ("<table><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"
             + "".join(rows) + "</table>")
    return table


def _summary_table(report: dict[str, Any], base_report: dict[str, Any],
                   with_baseline: bool) -> str:
    """HTML table of the run's (and the baseline's) headline figures."""
    summary_keys = ["num_images", "num_registered", "num_points3d",
                    "mean_reprojection_error_px", "mean_track_length", "object_fraction",
                    "surface_error_rel_median", "mesh_surface_error_rel_median",
                    "mesh_completeness"]
    srows = []
    for k in summary_keys:
        if k not in report and k not in base_report:
            continue
        cells = [k, _fmt(report.get(k))] + ([_fmt(base_report.get(k))] if with_baseline else [])
        srows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    pose = report.get("pose_error") or {}
    for k in ("rotation_deg_median", "rotation_deg_max", "center_rel_median"):
        if k in pose:
            bpose = base_report.get("pose_error") or {}
            cells = [f"pose {k}", _fmt(pose.get(k))] + (
                [_fmt(bpose.get(k))] if with_baseline else [])
            srows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    summary = ("<table><tr><th>metric</th><th>this run</th>"
               + ("<th>baseline</th>" if with_baseline else "") + "</tr>" + "".join(srows)
               + "</table>")
    return summary


def _thumbnails(rec: Any, stats: dict[str, ImageStats], names: list[str], images: Path,
                masks: Path | None) -> list[str]:
    """One HTML figure per image: its mask and the observations of 3D points drawn on it."""
    from sadnet_sfm.io.images import mask_path_for, read_image, read_mask

    thumbs = []
    for n in names:
        path = images / n
        if not path.is_file():
            continue
        img = read_image(path)
        mask = None
        if masks is not None:
            try:
                mask = read_mask(mask_path_for(masks, n), img.shape[:2])
            except FileNotFoundError:
                mask = None
        obs = None
        image = rec.find_image_with_name(n)
        if image is not None and stats.get(n, ImageStats(False, 0, None)).registered:
            obs = np.array([p.xy for p in image.points2D if p.has_point3D()]).reshape(-1, 2)
        cap = "registered" if n in stats else "NOT registered"
        thumbs.append(f'<figure><img src="{mask_thumbnail(img, mask, obs)}" '
                      f'alt="{html.escape(n)}"><figcaption>{html.escape(n)} '
                      f"({cap})</figcaption></figure>")
    return thumbs


def _match_figures(db: Any, stats: dict[str, ImageStats], images: Path,
                   num_pairs: int) -> list[str]:
    """HTML figures of the matches of ``num_pairs`` verified pairs (inliers green)."""
    from sadnet_sfm.io.images import read_image

    match_html = []
    for a, b in _choose_pairs(db, set(stats), num_pairs):
        m = db.matches[(a, b)]
        inl = np.asarray(db.two_view_geometries[(a, b)].inlier_matches).reshape(-1, 2)
        src = match_plot(read_image(images / a), read_image(images / b),
                         db.keypoints[a], db.keypoints[b], m, inl)
        match_html.append(
            f'<figure><img src="{src}" alt="matches {html.escape(a)} {html.escape(b)}">'
            f"<figcaption>{html.escape(a)} – {html.escape(b)}: {len(inl)} inliers "
            f"(green), {len(m) - len(inl)} rejected (red)</figcaption></figure>")
    return match_html


def _load_models(out_dir: Path, baseline_dir: str | Path | None) -> tuple[Any, Any]:
    """(the run's largest model, the baseline's or None); a missing one raises
    FileNotFoundError naming its folder."""
    model = out_dir / "sparse" / "0"
    if not model.is_dir():
        raise FileNotFoundError(f"no model at {model}; run `sadnet-sfm reconstruct` first")
    baseline = None
    if baseline_dir is not None:
        bmodel = Path(baseline_dir) / "sparse" / "0"
        if not bmodel.is_dir():
            raise FileNotFoundError(f"no baseline model at {bmodel}")
        baseline = pycolmap.Reconstruction(str(bmodel))
    return pycolmap.Reconstruction(str(model)), baseline


def write_viewer(
    out_dir: str | Path,
    baseline_dir: str | Path | None = None,
    images_dir: str | Path | None = None,
    masks_dir: str | Path | None = None,
    max_points: int = 100_000,
    num_pairs: int = 3,
) -> Path:
    """Write ``out_dir/viewer.html`` for the run in ``out_dir`` (see the module docstring).

    Images and masks come from the folders recorded in ``out_dir/report.json`` unless
    given; without images the page has no thumbnails and no match plots.
    """
    import plotly.io as pio

    from sadnet_sfm.handoff.export import resolve_inputs
    from sadnet_sfm.io.images import list_images

    out_dir = Path(out_dir)
    rec, baseline = _load_models(out_dir, baseline_dir)
    try:
        images, masks = resolve_inputs(out_dir, None if images_dir is None else Path(images_dir),
                                       None if masks_dir is None else Path(masks_dir))
    except (ValueError, FileNotFoundError) as exc:
        logger.warning("viz: %s; the page has no thumbnails or match plots", exc)
        images, masks = None, None
    report = _read_report(out_dir)
    base_report = _read_report(Path(baseline_dir)) if baseline_dir is not None else {}
    fig, n_points, n_cams = figure_3d(rec, baseline, max_points, out_dir / "mesh.ply")
    plot = pio.to_html(fig, full_html=False, include_plotlyjs=True, div_id="scene3d",
                       post_script=_POST_SCRIPT, config={"displaylogo": False})

    stats = image_stats(rec)
    bstats = image_stats(baseline) if baseline is not None else {}
    per_image = (report.get("pose_error") or {}).get("per_image") or {}
    bper_image = (base_report.get("pose_error") or {}).get("per_image") or {}
    db = None
    if (out_dir / "database.db").is_file():
        from sadnet_sfm.sfm.database import read_database

        db = read_database(out_dir / "database.db")
    names = sorted(set(stats) | (set(db.image_ids) if db else set())
                   | (set(list_images(images)) if images else set()))

    table = _image_table(names, stats, bstats, per_image, bper_image, baseline is not None)

    summary = _summary_table(report, base_report, baseline is not None)

    thumbs, match_html = [], []
    if images is not None:
        thumbs = _thumbnails(rec, stats, names, images, masks)
        if db is not None:
            match_html = _match_figures(db, stats, images, num_pairs)

    title = f"sadnet-sfm: {out_dir.name}"
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{_STYLE}</style>{_HEAD_SCRIPT}</head><body>
<h1>{html.escape(title)}</h1>
<div id="viewer-status" data-expected-points="{n_points}" data-expected-cameras="{n_cams}">
loading the 3D view…</div>
{summary}
<h2>Object points and cameras</h2>
{plot}
<h2>Images</h2>
{table}
<h2>Masks and observations</h2>
<p>Outside the mask darkened, mask outline red, observations of 3D points green.</p>
<div class="grid">{''.join(thumbs) or '<p>(no images found)</p>'}</div>
<h2>Matches</h2>
<div class="grid">{''.join(match_html) or '<p>(no database or no verified pair)</p>'}</div>
</body></html>
"""
    path = out_dir / "viewer.html"
    path.write_text(page, encoding="utf-8")
    logger.info("viewer: %s (%d points, %d cameras, %.1f MB)", path, n_points, n_cams,
                path.stat().st_size / 1e6)
    return path
