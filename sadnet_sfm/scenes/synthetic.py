"""Synthetic object-in-a-room scenes with exact cameras and object masks (CPU, open3d).

A textured, non-symmetric OBJECT (a lobed, twisted blob with a torus handle, a few
thousand triangles) floats in the middle of a textured ROOM (a box: floor, ceiling and
four walls). Cameras sit on a ring around the object at alternating elevations and look
at it; the object fills roughly 15-30 % of each image and the room is visible behind it,
so a full-scene reconstruction is dominated by room features (a fair comparison for
object-only SfM).

Rendering: one ray per pixel of a ``supersample``-times larger image with
``o3d.t.geometry.RaycastingScene``; the colour is a procedural texture evaluated at the
3D hit point (multi-octave value noise pushed through a tanh contrast curve into a
palette: a solid 3D texture on the object, a planar one on each room face, different
palettes) times Lambert shading (ambient + one directional light, two-sided normals);
the image is downsampled with ``cv2.INTER_AREA`` (anti-aliasing). The mask of a pixel is
True when at least half its sub-samples hit the object.

Conventions: ``x_cam = R @ x_world + t`` (COLMAP world-to-camera, camera looks along +z,
y down); ``K`` has COLMAP's +0.5 pixel origin (pixel (col, row) covers
``[col, col + 1) x [row, row + 1)``), world z is up.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger("sadnet_sfm")

_OBJECT_ID = 1  # geometry id of the object in the raycasting scene (the room is 0)


@dataclass(frozen=True)
class SceneConfig:
    """Synthetic scene parameters (lengths in metres, angles in degrees)."""

    num_views: int = 24
    width: int = 640
    height: int = 480
    focal: float = 500.0  # px, square pixels, principal point at the image centre
    seed: int = 0
    supersample: int = 2  # render at this factor and downsample with INTER_AREA
    camera_distance: float = 3.0  # ring radius (distance camera -> object centre)
    elevations_deg: tuple[float, ...] = (12.0, 32.0)  # cycled over the views
    pose_jitter: float = 0.05  # relative jitter of distance / look-at / azimuth
    object_radius: float = 0.7  # base radius of the blob
    object_subdivisions: int = 4  # icosphere subdivisions: 20 * 4**n triangles
    room_half_extent: float = 4.0  # walls at x, y = +-this
    floor_z: float = -1.5
    ceiling_z: float = 3.0
    texel_size: float = 1.0 / 128.0  # room texture resolution (m per texel)
    ambient: float = 0.4  # share of ambient light in the Lambert shading
    roll_deg: float = 0.0  # camera roll about the optical axis spread over [0, roll_deg)
    distance_range: float = 1.0  # distances spread over camera_distance * r^[-1/2, 1/2]

    def __post_init__(self) -> None:
        if self.num_views < 1 or self.width < 8 or self.height < 8 or self.supersample < 1:
            raise ValueError(f"SceneConfig: need num_views >= 1, width/height >= 8 and "
                             f"supersample >= 1, got {self}")
        if not 0.0 <= self.roll_deg <= 360.0 or self.distance_range < 1.0:
            raise ValueError(f"SceneConfig: roll_deg must be in [0, 360] and distance_range "
                             f">= 1, got {self.roll_deg}, {self.distance_range}")
        farthest = self.camera_distance * self.distance_range**0.5 * (1 + self.pose_jitter)
        if farthest >= self.room_half_extent:
            raise ValueError(f"SceneConfig: cameras up to {farthest:.2f} from the object must "
                             f"stay inside the room (room_half_extent {self.room_half_extent}); "
                             "raise room_half_extent or lower camera_distance / distance_range")


@dataclass
class SyntheticScene:
    """A rendered scene: N images with masks and exact cameras."""

    images: list[np.ndarray]  # uint8 (H, W, 3) RGB
    masks: list[np.ndarray]  # bool (H, W), True = object
    names: list[str]  # image file names, "0000.png", ...
    K: np.ndarray  # float64 (3, 3), shared intrinsics
    R: np.ndarray  # float64 (N, 3, 3), world-to-camera rotations
    t: np.ndarray  # float64 (N, 3), world-to-camera translations
    object_mesh: object  # open3d.geometry.TriangleMesh (legacy), world coordinates
    config: SceneConfig

    @property
    def centers(self) -> np.ndarray:
        """Camera centres (N, 3) in world coordinates."""
        return -np.einsum("nji,nj->ni", self.R, self.t)


# --------------------------------------------------------------------------- geometry


def make_object_mesh(conf: SceneConfig, rng: np.random.Generator):
    """The object: a lobed, anisotropic, twisted icosphere plus a torus handle.

    Returns an open3d legacy ``TriangleMesh`` centred near the origin, with vertex normals.
    """
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_icosahedron(1.0)
    sphere = sphere.subdivide_midpoint(conf.object_subdivisions)
    v = np.asarray(sphere.vertices)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    # radial lobes / dents at random directions (non-symmetric)
    dirs = rng.normal(size=(7, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    amps = rng.uniform(0.15, 0.4, size=7) * rng.choice([1.0, 1.0, -0.5], size=7)
    widths = rng.uniform(0.35, 0.7, size=7)
    d2 = ((u[:, None, :] - dirs[None]) ** 2).sum(-1)
    r = 1.0 + (amps * np.exp(-d2 / widths**2)).sum(1)
    p = u * r[:, None] * conf.object_radius
    p *= np.array([1.15, 0.9, 1.0])  # anisotropic
    twist = 0.5 * p[:, 2] / conf.object_radius  # twist about z (radians)
    c, s = np.cos(twist), np.sin(twist)
    p = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]], axis=1)
    blob = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(p), sphere.triangles)
    # a handle: torus sticking out on one side, tilted
    torus = o3d.geometry.TriangleMesh.create_torus(
        torus_radius=0.45 * conf.object_radius, tube_radius=0.11 * conf.object_radius,
        radial_resolution=40, tubular_resolution=16)
    rot = o3d.geometry.get_rotation_matrix_from_xyz((np.pi / 2, 0.3, 0.4))
    torus.rotate(rot, center=(0, 0, 0))
    torus.translate((0.75 * conf.object_radius, -0.55 * conf.object_radius,
                     0.45 * conf.object_radius))
    mesh = blob + torus
    mesh.compute_vertex_normals()
    return mesh


def make_room_mesh(conf: SceneConfig):
    """The room: an axis-aligned box (12 triangles, 2 per face, faces in the order
    -x, +x, -y, +y, floor, ceiling), as an open3d legacy ``TriangleMesh``."""
    import open3d as o3d

    a, z0, z1 = conf.room_half_extent, conf.floor_z, conf.ceiling_z
    verts, tris = [], []
    faces = [  # 4 corners per face
        [(-a, -a, z0), (-a, a, z0), (-a, a, z1), (-a, -a, z1)],
        [(a, -a, z0), (a, a, z0), (a, a, z1), (a, -a, z1)],
        [(-a, -a, z0), (a, -a, z0), (a, -a, z1), (-a, -a, z1)],
        [(-a, a, z0), (a, a, z0), (a, a, z1), (-a, a, z1)],
        [(-a, -a, z0), (a, -a, z0), (a, a, z0), (-a, a, z0)],
        [(-a, -a, z1), (a, -a, z1), (a, a, z1), (-a, a, z1)],
    ]
    for corners in faces:
        k = len(verts)
        verts += corners
        tris += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(verts, float)),
                                     o3d.utility.Vector3iVector(np.array(tris, np.int32)))


def look_at(center: np.ndarray, target: np.ndarray,
            up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` of a camera at ``center`` looking at ``target``
    (COLMAP axes: +z forward, y down in the image, world ``up`` = +z by default)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def roll_about_optical_axis(R: np.ndarray, t: np.ndarray,
                            roll_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The camera (R, t) rolled about its optical axis: its image turns by ``roll_deg``
    clockwise on screen about the principal point (``R' = Rz R``, ``t' = Rz t``)."""
    a = np.radians(roll_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return rz @ R, rz @ t


def make_cameras(conf: SceneConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera rotations (N, 3, 3) and translations (N, 3) on a jittered ring.

    With ``roll_deg`` > 0 view i is rolled by ``roll_deg * frac(0.618 i)`` about its optical
    axis, with ``distance_range`` > 1 its distance is ``camera_distance *
    distance_range^(frac(0.382 i + 0.5) - 0.5)``: neighbouring views differ in roll and
    distance (low-discrepancy spreads; the defaults draw exactly the upright ring).
    """
    n, j = conf.num_views, conf.pose_jitter
    Rs, ts = [], []
    for i in range(n):
        az = 2 * np.pi * (i + rng.uniform(-j, j)) / n
        el = np.radians(conf.elevations_deg[i % len(conf.elevations_deg)]) + rng.uniform(-j, j)
        d = conf.camera_distance * (1 + rng.uniform(-j, j))
        if conf.distance_range != 1.0:
            d *= conf.distance_range ** (((0.381966 * i + 0.5) % 1.0) - 0.5)
        c = d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = rng.uniform(-j, j, size=3) * conf.object_radius
        R, t = look_at(c, target)
        if conf.roll_deg:
            R, t = roll_about_optical_axis(R, t, conf.roll_deg * ((0.618034 * i) % 1.0))
        Rs.append(R)
        ts.append(t)
    return np.stack(Rs), np.stack(ts)


# --------------------------------------------------------------------------- textures


def _contrast_palette(noise: np.ndarray, palette: np.ndarray, gain: float = 1.6) -> np.ndarray:
    """Standardised noise (N,) (zero mean, unit std) -> RGB (N, 3) in [0, 1]: tanh
    contrast, then a palette ramp."""
    v = 0.5 + 0.5 * np.tanh(gain * noise)
    levels = np.linspace(0.0, 1.0, 1024)
    stops = np.linspace(0.0, 1.0, len(palette))
    lut = np.stack([np.interp(levels, stops, palette[:, k]) for k in range(3)], axis=-1)
    return lut.astype(np.float32)[np.round(v * 1023).astype(np.int32)]


def _planar_texture(rng: np.random.Generator, size_uv: tuple[float, float],
                    texel: float, palette: np.ndarray) -> np.ndarray:
    """Multi-octave 2D value noise over a face of ``size_uv`` metres -> float32 RGB
    (Hv, Hu, 3). Octaves from 0.5 to 16 cycles per metre (finest period ~6 cm)."""
    wu, hv = (max(int(round(s / texel)), 2) for s in size_uv)
    acc = np.zeros((hv, wu), np.float32)
    for freq in (0.5, 1.0, 2.0, 4.0, 8.0, 16.0):
        gu, gv = max(int(size_uv[0] * freq), 2) + 1, max(int(size_uv[1] * freq), 2) + 1
        grid = rng.random((gv, gu), dtype=np.float32)
        acc += cv2.resize(grid, (wu, hv), interpolation=cv2.INTER_CUBIC) * freq**-0.45
    acc = (acc - acc.mean()) / (acc.std() + 1e-9)  # statistics of the whole face: fixed
    rgb = _contrast_palette(acc.ravel(), palette).reshape(hv, wu, 3)
    return rgb.astype(np.float32)


class _SolidNoise:
    """Multi-octave 3D value noise (random lattices, cubic spline interpolation for the
    coarse octaves, trilinear for the fine ones) inside a box, standardised with the mean
    and std of 20000 fixed sample points (so a surface point's value never depends on the
    view)."""

    def __init__(self, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray,
                 freqs: tuple[float, ...] = (1.5, 3.0, 6.0, 12.0, 24.0)) -> None:
        from scipy import ndimage

        self.lo = lo.astype(np.float32)
        self.octaves = []
        for f in freqs:
            shape = tuple(int(np.ceil((hi - lo).max() * f)) + 4 for _ in range(3))
            grid = rng.random(shape).astype(np.float32)
            order = 3 if f <= 3.0 else 1  # cubic where the lattice is coarse, cheap above
            coeffs = ndimage.spline_filter(grid, order=3) if order == 3 else grid
            self.octaves.append((f, coeffs, f**-0.25, order))
        self.mean, self.std = 0.0, 1.0
        sample = self(lo + rng.random((20000, 3)) * (hi - lo))
        self.mean, self.std = float(sample.mean()), float(sample.std()) + 1e-9

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        from scipy import ndimage

        out = np.zeros(len(pts), np.float32)
        for f, coeffs, amp, order in self.octaves:
            c = ((pts - self.lo) * np.float32(f) + np.float32(1.5)).T
            out += amp * ndimage.map_coordinates(coeffs, c, order=order, prefilter=False,
                                                 mode="nearest")
        return (out - self.mean) / self.std


_OBJECT_PALETTE = np.array([[0.05, 0.10, 0.40], [0.15, 0.60, 0.90], [0.98, 0.98, 0.92],
                            [0.10, 0.10, 0.10], [0.98, 0.60, 0.05], [0.60, 0.05, 0.15]],
                           np.float32)
_ROOM_PALETTES = [
    np.array([[0.15, 0.08, 0.03], [0.55, 0.35, 0.15], [0.92, 0.85, 0.65], [0.25, 0.45, 0.20],
              [0.05, 0.05, 0.05]], np.float32),
    np.array([[0.30, 0.05, 0.05], [0.85, 0.75, 0.55], [0.10, 0.10, 0.10], [0.70, 0.60, 0.30],
              [0.95, 0.95, 0.85]], np.float32),
]


# --------------------------------------------------------------------------- rendering


class _Renderer:
    def __init__(self, conf: SceneConfig, rng: np.random.Generator, object_mesh) -> None:
        import open3d as o3d

        self.conf = conf
        room = make_room_mesh(conf)
        self.scene = o3d.t.geometry.RaycastingScene()
        room_id = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(room))
        obj_id = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(object_mesh))
        if (room_id, obj_id) != (0, _OBJECT_ID):
            raise RuntimeError(f"unexpected raycasting geometry ids {(room_id, obj_id)}")
        self.obj_tris = np.asarray(object_mesh.triangles)
        self.obj_normals = np.asarray(object_mesh.vertex_normals)
        light = np.array([0.6, -0.45, 0.65])
        self.light = (light / np.linalg.norm(light)).astype(np.float32)
        a, z0, z1 = conf.room_half_extent, conf.floor_z, conf.ceiling_z
        # per room face: (in-plane axes, origin of the texture, texture image)
        self.faces = []
        for k in range(6):
            axes = {0: (1, 2), 1: (1, 2), 2: (0, 2), 3: (0, 2), 4: (0, 1), 5: (0, 1)}[k]
            lo = np.array([-a, -a, z0])[list(axes)]
            size = (np.array([a, a, z1])[list(axes)] - lo)
            tex = _planar_texture(rng, (float(size[0]), float(size[1])), conf.texel_size,
                                  _ROOM_PALETTES[k % 2] * rng.uniform(0.85, 1.1, size=3))
            normal = np.zeros(3, np.float32)
            normal[k // 2] = 1.0  # the sign does not matter: shading is two-sided
            tex *= self._lambert(normal[None], -normal[None])[0]
            self.faces.append((axes, lo.astype(np.float32), tex))
        verts = np.asarray(object_mesh.vertices)
        lo, hi = verts.min(0) - 0.05, verts.max(0) + 0.05
        self.solid = _SolidNoise(rng, lo, hi)  # colour blobs
        self.speckle = _SolidNoise(rng, lo, hi, freqs=(10.0, 20.0, 36.0))  # fine light/dark
        self._dirs: dict[bytes, np.ndarray] = {}

    def _directions(self, K: np.ndarray) -> np.ndarray:
        """Camera-frame ray directions (H*W*ss^2, 3) float32 of the supersampled image."""
        key = K.tobytes()
        if key not in self._dirs:
            ss = self.conf.supersample
            H, W = self.conf.height * ss, self.conf.width * ss
            # sub-pixel (j, i) of the big image has its centre at x = (j + 0.5) / ss in
            # the +0.5-origin coordinates of K
            x = ((np.arange(W, dtype=np.float32) + 0.5) / ss - K[0, 2]) / K[0, 0]
            y = ((np.arange(H, dtype=np.float32) + 0.5) / ss - K[1, 2]) / K[1, 1]
            d = np.empty((H, W, 3), np.float32)
            d[..., 0] = x[None, :]
            d[..., 1] = y[:, None]
            d[..., 2] = 1.0
            self._dirs = {key: d.reshape(-1, 3)}
        return self._dirs[key]

    def render(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image uint8 (H, W, 3) and mask bool (H, W) of the camera (K, R, t)."""
        import open3d as o3d

        conf, ss = self.conf, self.conf.supersample
        H, W = conf.height * ss, conf.width * ss
        # rows: R^T d (einsum: numpy's matmul is slow for (N, 3) @ (3, 3) here)
        d_world = np.einsum("nk,kj->nj", self._directions(K), R.astype(np.float32))
        center = (-R.T @ t).astype(np.float32)
        rays = np.empty((len(d_world), 6), np.float32)
        rays[:, :3] = center
        rays[:, 3:] = d_world
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))
        gid = hit["geometry_ids"].numpy()
        prim = hit["primitive_ids"].numpy()
        color = np.zeros((len(rays), 3), np.float32)
        obj = np.flatnonzero(gid == _OBJECT_ID)
        room = np.flatnonzero(gid == 0)
        t_hit = hit["t_hit"].numpy()
        if len(obj):
            pts = center + d_world[obj] * t_hit[obj, None]
            tri = self.obj_tris[prim[obj]]
            uv = hit["primitive_uvs"].numpy()[obj]
            bu, bv = uv[:, 0:1], uv[:, 1:2]
            vn = self.obj_normals
            n = (1 - bu - bv) * vn[tri[:, 0]] + bu * vn[tri[:, 1]] + bv * vn[tri[:, 2]]
            albedo = _contrast_palette(self.solid(pts), _OBJECT_PALETTE, gain=1.2)
            sp = 0.5 + 0.5 * np.tanh(2.0 * self.speckle(pts))
            albedo *= (0.3 + 0.7 * sp)[:, None]
            color[obj] = albedo * self._lambert(n, d_world[obj])[:, None]
        if len(room):
            # planar faces under a directional light: the Lambert term is constant per face
            # and already folded into the face textures
            face = prim[room] // 2
            for k, (axes, lo, tex) in enumerate(self.faces):
                sel = room[face == k]
                if not len(sel):
                    continue
                th = t_hit[sel]
                u = (center[axes[0]] + d_world[sel, axes[0]] * th - lo[0]) / conf.texel_size
                v = (center[axes[1]] + d_world[sel, axes[1]] * th - lo[1]) / conf.texel_size
                color[sel] = _bilinear(tex, u - 0.5, v - 0.5)
        small = cv2.resize(color.reshape(H, W, 3), (conf.width, conf.height),
                           interpolation=cv2.INTER_AREA)
        image = np.clip(small * 255.0 + 0.5, 0, 255).astype(np.uint8)
        cover = np.zeros(H * W, np.float32)
        cover[obj] = 1.0
        cover = cv2.resize(cover.reshape(H, W), (conf.width, conf.height),
                           interpolation=cv2.INTER_AREA)
        return image, cover >= 0.5

    def _lambert(self, n: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Two-sided Lambert shading (ambient + directional light), (N,) float32."""
        n = n.astype(np.float32)
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        n *= -np.sign((n * d).sum(1, keepdims=True))  # face the camera
        lambert = np.clip(n @ self.light, 0.0, 1.0)
        return (self.conf.ambient + (1 - self.conf.ambient) * lambert).astype(np.float32)


def _bilinear(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample ``tex`` (Hv, Wu, 3) float32 at texel coordinates (u, v) (N,) (centres at
    integers), bilinear, clamped at the border -> (N, 3)."""
    n = len(u)
    rows = -(-n // 1024)  # cv2.remap wants maps < 32767 wide: fold them into rows of 1024
    maps = np.zeros((2, rows * 1024), np.float32)
    maps[0, :n], maps[1, :n] = u, v
    out = cv2.remap(tex, maps[0].reshape(rows, 1024), maps[1].reshape(rows, 1024),
                    interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n]


def scene_config(**values: object) -> SceneConfig:
    """:class:`SceneConfig` from ``values``; with ``distance_range`` > 1 and no
    ``room_half_extent`` given, the room grows to hold the farthest camera (x 1.2)."""
    if "room_half_extent" not in values and float(values.get("distance_range", 1.0)) > 1.0:
        d = float(values.get("camera_distance", SceneConfig.camera_distance))
        jitter = float(values.get("pose_jitter", SceneConfig.pose_jitter))
        far = d * float(values["distance_range"]) ** 0.5 * (1 + jitter)
        values = {**values, "room_half_extent": max(SceneConfig.room_half_extent, 1.2 * far)}
    return SceneConfig(**values)


def intrinsics(conf: SceneConfig) -> np.ndarray:
    """Pinhole K (3, 3) with the principal point at the image centre (+0.5 origin)."""
    return np.array([[conf.focal, 0.0, conf.width / 2.0], [0.0, conf.focal, conf.height / 2.0],
                     [0.0, 0.0, 1.0]])


def render_scene(conf: SceneConfig | None = None) -> SyntheticScene:
    """Render ``conf.num_views`` views of the object in the room; deterministic for a seed.

    Returns:
        :class:`SyntheticScene` with uint8 (H, W, 3) images, bool (H, W) masks, names
        ``"0000.png"``..., the shared K, world-to-camera R (N, 3, 3) / t (N, 3) and the
        object mesh (open3d legacy, world coordinates).
    """
    conf = SceneConfig() if conf is None else conf
    rng = np.random.default_rng(conf.seed)
    mesh = make_object_mesh(conf, np.random.default_rng(rng.integers(2**32)))
    R, t = make_cameras(conf, np.random.default_rng(rng.integers(2**32)))
    renderer = _Renderer(conf, np.random.default_rng(rng.integers(2**32)), mesh)
    K = intrinsics(conf)
    images, masks = [], []
    for i in range(conf.num_views):
        img, mask = renderer.render(K, R[i], t[i])
        images.append(img)
        masks.append(mask)
    names = [f"{i:04d}.png" for i in range(conf.num_views)]
    logger.debug("rendered %d synthetic views, object covers %.1f %% on average",
                 conf.num_views, 100 * float(np.mean([m.mean() for m in masks])))
    return SyntheticScene(images, masks, names, K, R, t, mesh, conf)


def write_scene(scene: SyntheticScene, out_dir: str | Path) -> Path:
    """Write ``images/NAME``, ``masks/NAME.png`` (255 = object, COLMAP naming),
    ``reference.json`` (see :mod:`sadnet_sfm.io.reference`) and ``object.ply``.

    Returns ``out_dir``.
    """
    import open3d as o3d

    from sadnet_sfm.io.reference import CameraReference, save_reference

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    cams = {}
    h, w = scene.images[0].shape[:2]
    for i, name in enumerate(scene.names):
        if not cv2.imwrite(str(out / "images" / name), scene.images[i][..., ::-1]):
            raise OSError(f"could not write {out / 'images' / name}")
        cv2.imwrite(str(out / "masks" / f"{name}.png"), scene.masks[i].astype(np.uint8) * 255)
        cams[name] = CameraReference(scene.R[i], scene.t[i], scene.K, w, h)
    if not o3d.io.write_triangle_mesh(str(out / "object.ply"), scene.object_mesh):
        raise OSError(f"could not write {out / 'object.ply'}")
    save_reference(cams, out / "reference.json", object_mesh="object.ply")
    return out


def main(argv: list[str] | None = None) -> Path:
    """``python -m sadnet_sfm.scenes.synthetic OUT [--num-views N] [--seed S] [--width W
    --height H --focal F]``: render and write a scene (see :func:`write_scene`)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("out_dir", type=Path)
    defaults = SceneConfig()
    parser.add_argument("--num-views", type=int, default=defaults.num_views)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--height", type=int, default=defaults.height)
    parser.add_argument("--focal", type=float, default=defaults.focal)
    parser.add_argument("--roll", type=float, default=0.0, help="camera roll spread (deg)")
    parser.add_argument("--distance-range", type=float, default=1.0,
                        help="camera distances spread over this factor")
    args = parser.parse_args(argv)
    conf = scene_config(num_views=args.num_views, seed=args.seed, width=args.width,
                        height=args.height, focal=args.focal, roll_deg=args.roll,
                        distance_range=args.distance_range)
    out = write_scene(render_scene(conf), args.out_dir)
    print(f"wrote {conf.num_views} views to {out}")
    return out


if __name__ == "__main__":
    main()
