"""Procedural synthetic scenes with exact depth, rendered by open3d ray casting.

Used by the tests, the demo, the SfM tests and network training: a seed gives a scene (meshes plus a
solid texture) and a camera path; every view comes with its exact z-depth and true camera.

Conventions (the same as :mod:`deepmvs_cli.core.camera`):
    * World frame: z up, the ground is the plane z = 0. Poses are ``cam_from_world`` with OpenCV axes.
    * ``Camera.K`` uses the array-index pixel convention: pixel ``img[v, u]`` is centred at (u, v).
    * Depth is z-depth along the optical axis, float32; 0 where the pixel-centre ray hits nothing
      (sky at infinity). The ray of pixel (u, v) is ``centre + s * R^T K^-1 [u, v, 1]``; its camera
      z component is 1, so the ray parameter ``s`` at the hit *is* the z-depth.

Appearance: each hit is shaded by a **solid** texture -- a function of the 3D hit point and the
(view-independent) surface normal only, so a surface point has the same colour in every view --
times Lambert shading from a fixed light. The texture is triplanar: three lookups of a random,
periodic, high-contrast 2D tile (multi-scale value noise plus random coloured discs, boxes and
triangles, i.e. blobs and corners at many scales) in an object-specific rotated frame, blended by
the normal. Colour is supersampled (default 2 x 2, box-filtered); depth is cast separately through
the exact pixel centres of the output grid. Sky is a smooth, deliberately textureless gradient.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.workspace import TMP_MARK, atomic_path, write_json

KINDS = ("outdoor", "room")
_TILE = 2048  # texture tile size (pixels); periodic
_LIGHT = np.array([0.45, -0.55, 0.70]) / np.linalg.norm([0.45, -0.55, 0.70])  # towards the light
_SKY_HORIZON = np.array([0.86, 0.90, 0.96], np.float32)
_SKY_ZENITH = np.array([0.35, 0.55, 0.90], np.float32)


@dataclass
class SynthView:
    """One rendered view.

    Attributes:
        name: image file name, e.g. ``view_000.png``.
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z-depth along the optical axis; 0 where the ray hits nothing (sky).
        camera: the true camera (array-index K, ``cam_from_world``).
    """

    name: str
    image: np.ndarray
    depth: np.ndarray
    camera: Camera


@dataclass
class SynthScene:
    """A rendered synthetic scene.

    Attributes:
        views: rendered views in camera-path order.
        mesh: legacy ``open3d.geometry.TriangleMesh`` of the ground-truth surface (no sky), world frame.
        seed: the seed it was made from.
        kind: ``"outdoor"`` or ``"room"``.
        renderer: renders further views of the same scene (``renderer.render(camera)``).
    """

    views: list[SynthView]
    mesh: o3d.geometry.TriangleMesh
    seed: int
    kind: str = "outdoor"
    renderer: SynthRenderer | None = field(default=None, repr=False, compare=False)


# --------------------------------------------------------------------------------------------------
# Texture
# --------------------------------------------------------------------------------------------------
def _periodic_upsample(small: np.ndarray, size: int) -> np.ndarray:
    """Bicubic upsampling of a periodic (n, n, 3) array to (size, size, 3), periodic itself."""
    n = small.shape[0]
    f = size // n
    pad = 2
    big = np.pad(small, ((pad, pad), (pad, pad), (0, 0)), mode="wrap").astype(np.float32)
    import cv2

    up = cv2.resize(big, ((n + 2 * pad) * f, (n + 2 * pad) * f), interpolation=cv2.INTER_CUBIC)
    return up[pad * f : pad * f + size, pad * f : pad * f + size]


def _make_tile(rng: np.random.Generator, size: int = _TILE) -> np.ndarray:
    """A periodic, high-contrast colour tile, (size, size, 3) uint8 RGB.

    Multi-octave colour value noise, overlaid with ~10 000 random opaque shapes (discs, rotated
    rectangles, triangles) whose sizes are log-uniform over ~3..120 px: corners and blobs at every
    scale SIFT looks at. The period (``size`` px) spans more than the largest surface of a scene, so
    no surface shows a repeated pattern.
    """
    import cv2

    low = size // 4  # the noise is smooth: build it at quarter resolution, upsample once
    acc = np.zeros((low, low, 3), np.float32)
    for n, w in ((8, 1.0), (16, 1.0), (32, 0.9), (64, 0.8), (128, 0.7), (256, 0.6)):
        acc += w * _periodic_upsample(rng.random((n, n, 3)), low)
    acc -= acc.mean(axis=(0, 1))
    acc /= acc.std() + 1e-6
    base = np.clip(0.5 + 0.28 * acc, 0.0, 1.0)
    # luminance-heavy noise keeps contrast high also for grey-level SIFT
    lum = base.mean(axis=2, keepdims=True)
    base = np.clip(0.45 * base + 0.55 * (0.5 + 1.6 * (lum - 0.5)), 0.0, 1.0)
    canvas = np.clip(_periodic_upsample(base * 255.0, size) + 0.5, 0, 255).astype(np.uint8)

    n_shapes = int(2600 * (size / 1024) ** 2)
    radius = np.sort(np.exp(rng.uniform(np.log(3.0), np.log(120.0), n_shapes)))[::-1]  # big first
    centre = rng.uniform(0, size, (n_shapes, 2))
    colour = rng.integers(0, 256, (n_shapes, 3)).astype(np.float64)
    bw = rng.random(n_shapes) < 0.5  # half of them pushed towards black / white: luminance contrast
    colour[bw] = colour[bw] * rng.uniform(0.0, 0.5, (bw.sum(), 1)) + 127.5 * rng.integers(0, 2, (bw.sum(), 1))
    kind = rng.integers(0, 3, n_shapes)
    angle = rng.uniform(0, np.pi, n_shapes)
    aspect = rng.uniform(0.3, 1.0, n_shapes)
    tri = rng.uniform(0, 2 * np.pi, (n_shapes, 1)) + np.sort(rng.uniform(0, 2 * np.pi, (n_shapes, 3)), axis=1)
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    for i in range(n_shapes):
        r, (cx, cy) = radius[i], centre[i]
        col = tuple(int(c) for c in colour[i])
        if kind[i] == 1:
            c, s = np.cos(angle[i]), np.sin(angle[i])
            pts = (square * [r, r * aspect[i]]) @ np.array([[c, s], [-s, c]])
        elif kind[i] == 2:
            pts = r * np.stack([np.cos(tri[i]), np.sin(tri[i])], axis=1)
        for ox in (-size, 0, size):  # draw every periodic copy that touches the tile
            if not -r - 1 <= cx + ox <= size + r + 1:
                continue
            for oy in (-size, 0, size):
                if not -r - 1 <= cy + oy <= size + r + 1:
                    continue
                if kind[i] == 0:
                    cv2.circle(canvas, (int(cx + ox), int(cy + oy)), int(r), col, -1, cv2.LINE_AA)
                else:
                    p = np.round(pts + [cx + ox, cy + oy]).astype(np.int32)
                    cv2.fillPoly(canvas, [p], col, cv2.LINE_AA)
    return canvas


# --------------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------------
@dataclass
class _Obj:
    mesh: o3d.geometry.TriangleMesh
    colour: np.ndarray  # (3,) tint in [0, 1]
    textured: bool = True
    frame: np.ndarray | None = None  # (3, 3) rows = texture axes in world (None: world axes)


def _box(size: np.ndarray, centre: np.ndarray, yaw: float = 0.0, tilt: np.ndarray | None = None):
    m = o3d.geometry.TriangleMesh.create_box(*[float(s) for s in size])
    m.translate(-np.asarray(size, float) / 2)
    m.rotate(_box_rotation(yaw, tilt), center=np.zeros(3))
    m.translate(np.asarray(centre, float))
    return m


def _box_rotation(yaw: float = 0.0, tilt: np.ndarray | None = None) -> np.ndarray:
    R = _rot_z(yaw)
    if tilt is not None:
        R = R @ _rot_x(tilt[0]) @ _rot_y(tilt[1])
    return R


def _quad(corners: np.ndarray) -> o3d.geometry.TriangleMesh:
    """Two triangles over 4 corners given counter-clockwise seen from the front side."""
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(np.asarray(corners, float))
    m.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    return m


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _colour(rng: np.random.Generator) -> np.ndarray:
    import cv2

    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(80, 230), rng.uniform(170, 255)]]], np.float32)
    hsv = hsv.astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


class _Placer:
    """Rejection sampling of non-overlapping footprints (discs) on the ground."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.discs: list[tuple[float, float, float]] = []

    def place(self, radius: float, xlim: tuple[float, float], ylim: tuple[float, float]):
        for _ in range(200):
            x, y = self.rng.uniform(*xlim), self.rng.uniform(*ylim)
            if all((x - a) ** 2 + (y - b) ** 2 > (radius + r + 0.15) ** 2 for a, b, r in self.discs):
                self.discs.append((x, y, radius))
                return x, y
        return None


def _outdoor(rng: np.random.Generator) -> tuple[list[_Obj], dict]:
    objs: list[_Obj] = []
    g = 16.0
    objs.append(_Obj(_quad([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]]), _colour(rng)))
    # back wall (possibly in two segments with a gap) and a side wall forming a corner
    yw, hw, half = rng.uniform(5.5, 7.0), rng.uniform(2.6, 3.8), rng.uniform(6.5, 8.5)
    if rng.random() < 0.5:
        gap = rng.uniform(-3, 3)
        for x0, x1, h in ((-half, gap - 0.6, hw), (gap + 0.6, half, hw * rng.uniform(0.7, 1.0))):
            objs.append(_Obj(_box([x1 - x0, 0.3, h], [(x0 + x1) / 2, yw + 0.15, h / 2]), _colour(rng)))
    else:
        objs.append(_Obj(_box([2 * half, 0.3, hw], [0, yw + 0.15, hw / 2]), _colour(rng)))
    side = rng.choice([-1.0, 1.0])
    length, hs = rng.uniform(4.0, 7.0), rng.uniform(2.0, 3.4)
    xs = side * rng.uniform(6.0, 7.5)
    objs.append(_Obj(_box([0.3, length, hs], [xs, yw - length / 2, hs / 2], 0.0), _colour(rng)))

    placer = _Placer(rng)
    lim = (-4.2, 4.2)
    boxes = []
    for _ in range(int(rng.integers(5, 9))):
        sz = np.array([rng.uniform(0.5, 1.8), rng.uniform(0.5, 1.8), rng.uniform(0.4, 2.4)])
        xy = placer.place(0.5 * np.hypot(sz[0], sz[1]), lim, (-3.5, 4.5))
        if xy is None:
            continue
        tilt = rng.uniform(-0.25, 0.25, 2) if rng.random() < 0.25 else None
        z = sz[2] / 2 - (0.2 * max(sz) if tilt is not None else 0.0)
        yaw = rng.uniform(0, np.pi / 2)
        objs.append(
            _Obj(_box(sz, [xy[0], xy[1], z], yaw, tilt), _colour(rng), frame=_box_rotation(yaw, tilt).T)
        )
        boxes.append((sz, xy, yaw, tilt))
    # a smaller box stacked on a flat one
    flat = [b for b in boxes if b[3] is None]
    if flat and rng.random() < 0.7:
        sz, xy, yaw, _ = flat[int(rng.integers(len(flat)))]
        top = np.array([sz[0] * rng.uniform(0.4, 0.7), sz[1] * rng.uniform(0.4, 0.7), rng.uniform(0.3, 0.8)])
        c = [xy[0], xy[1], sz[2] + top[2] / 2]
        yaw = yaw + rng.uniform(-0.4, 0.4)
        objs.append(_Obj(_box(top, c, yaw), _colour(rng), frame=_rot_z(yaw).T))
    for _ in range(int(rng.integers(2, 5))):  # spheres resting on the ground
        r = rng.uniform(0.3, 0.9)
        xy = placer.place(r, lim, (-3.5, 4.5))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=40)
            objs.append(_Obj(m.translate([xy[0], xy[1], r]), _colour(rng), frame=_random_rotation(rng)))
    for _ in range(int(rng.integers(3, 6))):  # thin poles (radius 1-1.6 % of the ~10-unit scene)
        r, h = rng.uniform(0.1, 0.16), rng.uniform(1.8, 4.0)
        xy = placer.place(r, (-5.0, 5.0), (-3.0, 5.0))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=24, split=1)
            objs.append(_Obj(m.translate([xy[0], xy[1], h / 2]), _colour(rng)))
    for _ in range(int(rng.integers(0, 3))):  # cones
        r, h = rng.uniform(0.3, 0.7), rng.uniform(0.8, 2.0)
        xy = placer.place(r, lim, (-3.0, 4.5))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_cone(r, h, resolution=32, split=1)
            objs.append(_Obj(m.translate([xy[0], xy[1], 0.0]), _colour(rng)))
    if rng.random() < 0.6:  # an upright torus (a hole to see through)
        R, r = rng.uniform(0.6, 1.0), rng.uniform(0.12, 0.25)
        xy = placer.place(R + r, lim, (-2.0, 4.5))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_torus(R, r, radial_resolution=40, tubular_resolution=16)
            Rt = _rot_z(rng.uniform(0, np.pi)) @ _rot_x(np.pi / 2)
            m.rotate(Rt, center=np.zeros(3))
            objs.append(_Obj(m.translate([xy[0], xy[1], R + r]), _colour(rng), frame=Rt.T))
    rig = {
        "target": np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.8), rng.uniform(0.6, 1.0)]),
        "radius": rng.uniform(8.5, 10.0),
        "height": rng.uniform(1.9, 2.6),
        "azimuth": -np.pi / 2 + rng.uniform(-0.15, 0.15),
        "default_step_deg": 8.0,
        "texture_scale": 55.0,
    }
    return objs, rig


def _room(rng: np.random.Generator) -> tuple[list[_Obj], dict]:
    objs: list[_Obj] = []
    a, b, h = rng.uniform(4.0, 5.0), rng.uniform(3.2, 4.0), rng.uniform(2.6, 3.2)
    plain = rng.choice([1, 3])  # one side wall is deliberately textureless
    quads = [
        [[-a, -b, 0], [a, -b, 0], [a, b, 0], [-a, b, 0]],  # floor
        [[-a, -b, h], [-a, b, h], [a, b, h], [a, -b, h]],  # ceiling
        [[a, -b, 0], [a, -b, h], [a, b, h], [a, b, 0]],  # x = +a
        [[-a, b, 0], [a, b, 0], [a, b, h], [-a, b, h]],  # y = +b (far wall)
        [[-a, -b, 0], [-a, b, 0], [-a, b, h], [-a, -b, h]],  # x = -a
        [[-a, -b, 0], [-a, -b, h], [a, -b, h], [a, -b, 0]],  # y = -b (behind the cameras)
    ]
    for i, q in enumerate(quads):
        objs.append(_Obj(_quad(q), _colour(rng), textured=(i != plain + 1)))
    placer = _Placer(rng)
    xlim, ylim = (-a + 0.6, a - 0.6), (-0.3 * b, b - 0.5)
    # a table: top plus four thin legs
    tw, td, th = rng.uniform(1.2, 1.8), rng.uniform(0.7, 1.0), rng.uniform(0.7, 0.8)
    xy = placer.place(0.5 * np.hypot(tw, td), xlim, ylim)
    if xy is not None:
        yaw = rng.uniform(0, np.pi)
        top = _box([tw, td, 0.06], [0, 0, th - 0.03])
        for sx in (-1, 1):
            for sy in (-1, 1):
                top += _box(
                    [0.06, 0.06, th - 0.06], [sx * (tw / 2 - 0.08), sy * (td / 2 - 0.08), (th - 0.06) / 2]
                )
        top.rotate(_rot_z(yaw), center=np.zeros(3))
        objs.append(_Obj(top.translate([xy[0], xy[1], 0.0]), _colour(rng), frame=_rot_z(yaw).T))
    for _ in range(int(rng.integers(3, 6))):  # cabinets / shelves / crates
        sz = np.array([rng.uniform(0.4, 1.6), rng.uniform(0.4, 0.9), rng.uniform(0.4, 2.0)])
        xy = placer.place(0.5 * np.hypot(sz[0], sz[1]), xlim, ylim)
        if xy is not None:
            yaw = rng.uniform(0, np.pi)
            objs.append(_Obj(_box(sz, [xy[0], xy[1], sz[2] / 2], yaw), _colour(rng), frame=_rot_z(yaw).T))
    r = rng.uniform(0.2, 0.4)
    xy = placer.place(r, xlim, ylim)
    if xy is not None:
        m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=32)
        objs.append(_Obj(m.translate([xy[0], xy[1], r]), _colour(rng), frame=_random_rotation(rng)))
    xy = placer.place(0.25, xlim, ylim)
    if xy is not None:  # floor lamp: thin pole with a shade
        ph = rng.uniform(1.4, 1.8)
        m = o3d.geometry.TriangleMesh.create_cylinder(0.03, ph, resolution=16, split=1).translate(
            [0, 0, ph / 2]
        )
        m += o3d.geometry.TriangleMesh.create_cone(0.25, 0.3, resolution=24, split=1).translate(
            [0, 0, ph - 0.1]
        )
        objs.append(_Obj(m.translate([xy[0], xy[1], 0.0]), _colour(rng)))
    target = np.array([rng.uniform(-0.3, 0.3), 0.25 * b, rng.uniform(0.9, 1.2)])
    rig = {
        "target": target,
        "radius": target[1] + b - rng.uniform(0.8, 1.0),
        "height": rng.uniform(1.3, 1.7),
        "azimuth": -np.pi / 2 + rng.uniform(-0.1, 0.1),
        "default_step_deg": 7.0,
        "texture_scale": 120.0,
    }
    return objs, rig


# --------------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------------
class SynthRenderer:
    """Renders any pinhole view of a fixed textured scene (see the module docstring for conventions).

    Args:
        objects: the scene's objects (internal).
        rng: the generator the texture parameters are drawn from.
        supersample: colour samples per pixel along each axis (1 = none).
        texture_scale: texture tile pixels per world unit (the mean over objects).
    """

    def __init__(
        self, objects: list[_Obj], rng: np.random.Generator, supersample: int = 2, texture_scale: float = 55.0
    ) -> None:
        self.supersample = int(supersample)
        self.scene = o3d.t.geometry.RaycastingScene()
        planes, first = [], [0]
        for o in objects:
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o.mesh))
            V = np.asarray(o.mesh.vertices, dtype=np.float64)
            T = np.asarray(o.mesh.triangles, dtype=np.int64)
            nrm = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
            planes.append(np.concatenate([nrm, np.sum(nrm * V[T[:, 0]], axis=1, keepdims=True)], axis=1))
            first.append(first[-1] + len(T))
        # float64 plane (n, n . x) of every triangle, to refine embree's float32 hit distances
        self.planes = np.concatenate(planes)
        self.first_triangle = np.array(first[:-1], np.int64)
        n = len(objects)
        self.tile = _make_tile(rng)
        # per object: a texture frame (aligned with a box's faces, so one triplanar projection
        # dominates each face), a scale (tile px per world unit), tile offsets, a tint and its
        # strength. Entry n of each table belongs to "no hit" so that lookups never need a mask.
        eye = np.eye(3)
        frames = [eye if o.frame is None else np.asarray(o.frame, float) for o in objects] + [eye]
        self.frames = np.stack(frames).reshape(n + 1, 9).T.astype(np.float32).copy()  # (9, n + 1)
        self.scales = np.append(rng.uniform(0.7, 1.3, n) * texture_scale, 0.0).astype(np.float32)
        self.offsets = np.concatenate([rng.uniform(0, _TILE, (n, 3)), np.zeros((1, 3))]).astype(np.float32)
        self.tints = np.concatenate([np.stack([o.colour for o in objects]), np.zeros((1, 3))]).astype(
            np.float32
        )
        self.tint_mix = np.append(rng.uniform(0.25, 0.6, n), 0.0).astype(np.float32)
        self.tint_rgb = self.tints * (1.4 * self.tint_mix[:, None])
        self.tints *= 0.8  # plain (untextured) surfaces use the tint as albedo
        self.textured = np.append([o.textured for o in objects], True)
        self.n_objects = n

    def _cast(self, camera: Camera) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
        """Cast the rays through the pixel centres of ``camera``.

        Returns the world ray direction as three (H, W) float32 planes (camera z component 1) and the
        ``cast_rays`` answers as numpy arrays.
        """
        import cv2

        h, w = camera.height, camera.width
        M = (camera.R.T @ np.linalg.inv(camera.K)).astype(np.float32)  # world direction = M @ [u, v, 1]
        u = np.arange(w, dtype=np.float32)[None, :]
        v = np.arange(h, dtype=np.float32)[:, None]
        d = [u * M[c, 0] + (v * M[c, 1] + M[c, 2]) for c in range(3)]
        o = [np.full((h, w), c, np.float32) for c in camera.center.astype(np.float32)]
        rays = cv2.merge(o + d)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        return d, {k: val.numpy() for k, val in ans.items()}

    def depth(self, camera: Camera) -> np.ndarray:
        """(H, W) float32 exact z-depth through the pixel centres; 0 where nothing is hit.

        The hit triangle comes from the float32 ray cast; the distance is then recomputed in float64
        as the intersection of the exact pixel-centre ray with that triangle's plane.
        """
        _, ans = self._cast(camera)
        t = ans["t_hit"]
        hit = np.isfinite(t)
        z = np.zeros(t.shape, np.float64)
        rows, cols = np.nonzero(hit)
        tri = self.first_triangle[ans["geometry_ids"][hit].astype(np.int64)] + ans["primitive_ids"][hit]
        pl = self.planes[tri]
        M = camera.R.T @ np.linalg.inv(camera.K)  # world direction (camera z = 1) = M @ [u, v, 1]
        d = cols[:, None] * M[:, 0] + rows[:, None] * M[:, 1] + M[:, 2]
        den = np.sum(pl[:, :3] * d, axis=1)
        t64 = t[hit].astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            exact = (pl[:, 3] - pl[:, :3] @ camera.center) / den
        good = np.isfinite(exact) & (np.abs(exact - t64) < 1e-3 * t64 + 1e-6)  # else keep embree's
        z[hit] = np.where(good, exact, t64) * (d @ camera.R[2])  # (R d)_z == 1
        return z.astype(np.float32)

    def colour(self, camera: Camera) -> np.ndarray:
        """(H, W, 3) float32 linear RGB in [0, 1] at the pixel centres of ``camera`` (no supersampling)."""
        import cv2

        d, ans = self._cast(camera)
        t = ans["t_hit"]
        hit = np.isfinite(t)
        tt = np.where(hit, t, np.float32(0.0))
        gid = np.minimum(ans["geometry_ids"], self.n_objects).astype(np.intp)
        c = camera.center.astype(np.float32)
        p = [c[i] + tt * d[i] for i in range(3)]
        n = [np.ascontiguousarray(x) for x in cv2.split(ans["primitive_normals"])]
        scale = np.take(self.scales, gid)
        # local (object texture frame) coordinates in tile pixels, and triplanar weights |n_local|^8
        q, wts = [], []
        for k in range(3):
            f = [np.take(self.frames[3 * k + i], gid) for i in range(3)]
            loc = f[0] * p[0] + f[1] * p[1] + f[2] * p[2]
            q.append(loc * scale + np.take(self.offsets[:, k], gid))
            nk = f[0] * n[0] + f[1] * n[1] + f[2] * n[2]
            nk *= nk
            nk *= nk
            wts.append(nk * nk)
        inv = np.float32(1.0 / 255.0) / (wts[0] + wts[1] + wts[2] + np.float32(1e-12))
        q = [x - np.floor(x * np.float32(1.0 / _TILE)) * np.float32(_TILE) for x in q]  # wrap into the tile
        alb = None
        for k, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
            smp = cv2.remap(self.tile, q[i], q[j], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            smp = smp.astype(np.float32) * cv2.merge([wts[k] * inv] * 3)
            alb = smp if alb is None else alb + smp
        # per-object tint: alb <- (1 - mix) * alb + lum * tint
        chans = cv2.split(alb)
        lum = (chans[0] + chans[1] + chans[2]) * np.float32(1.0 / 3.0)
        keep = np.take(1.0 - self.tint_mix, gid)
        tinted = [chans[ch] * keep + lum * np.take(self.tint_rgb[:, ch], gid) for ch in range(3)]
        # Lambert from a fixed light with a hemispherical ambient term; normals face the camera
        sign = np.where(d[0] * n[0] + d[1] * n[1] + d[2] * n[2] > 0, np.float32(-1.0), np.float32(1.0))
        L = _LIGHT.astype(np.float32)
        ndl = (n[0] * L[0] + n[1] * L[1] + n[2] * L[2]) * sign
        shade = np.float32(0.30) + np.float32(0.10) * n[2] * sign + np.float32(0.65) * np.maximum(ndl, 0.0)
        out = [np.clip(x * shade, 0.0, 1.0) for x in tinted]
        plain = ~np.take(self.textured, gid)
        if plain.any():
            for ch in range(3):
                out[ch][plain] = (np.take(self.tints[:, ch], gid) * shade)[plain]
        # sky: a smooth gradient of the ray elevation, textureless
        if not hit.all():
            el = d[2] / np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            s = np.clip(el * np.float32(1 / 0.6), 0.0, 1.0) ** np.float32(0.8)
            for ch in range(3):
                sky = _SKY_HORIZON[ch] + (_SKY_ZENITH[ch] - _SKY_HORIZON[ch]) * s
                np.copyto(out[ch], sky, where=~hit)
        return cv2.merge(out)

    def render(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Render ``camera``. Returns ((H, W, 3) uint8 RGB image, (H, W) float32 z-depth, 0 = sky)."""
        import cv2

        ss = self.supersample
        if ss > 1:
            big = self.colour(camera.resized(camera.width * ss, camera.height * ss))
            img = cv2.resize(big, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        else:
            img = self.colour(camera)
        img = np.clip(img ** (1 / 1.4) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return img, self.depth(camera)


# --------------------------------------------------------------------------------------------------
# Cameras and the public API
# --------------------------------------------------------------------------------------------------
def look_at(centre: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """3 x 4 ``cam_from_world`` of a camera at ``centre`` looking at ``target`` (world z up, OpenCV axes)."""
    f = np.asarray(target, float) - np.asarray(centre, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    R = _rot_z(roll) @ R  # roll about the optical axis
    return np.concatenate([R, (-R @ np.asarray(centre, float))[:, None]], axis=1)


def make_scene(
    seed: int = 0,
    num_views: int = 8,
    width: int = 640,
    height: int = 480,
    *,
    kind: str = "outdoor",
    baseline: float | None = None,
    supersample: int = 2,
) -> SynthScene:
    """Generate and render a synthetic scene; the same arguments always give identical output.

    Args:
        seed: seeds ``np.random.default_rng``: geometry, texture, cameras.
        num_views: number of views on the camera path.
        width, height: image size in pixels.
        kind: ``"outdoor"`` (ground, walls, boxes, spheres, thin poles, cones, a torus; sky) or
            ``"room"`` (camera inside a box room with a table, cabinets, a ball, a lamp; one plain wall).
        baseline: total angular spread of the camera arc about the scene centre, in degrees.
            Default ``min(step * (num_views - 1), 120)`` with step 8 deg (outdoor) or 7 deg (room).
        supersample: colour samples per pixel along each axis (depth is always exact at pixel centres).

    Returns:
        The scene; views are named ``view_000.png``, ... in path order. All views share one K with
        ``fx = fy`` in ``[0.8, 1.0] * width`` and the principal point at ``((w - 1) / 2, (h - 1) / 2)``.

    Raises:
        InputError: unknown ``kind`` or a non-positive size / view count.
    """
    if kind not in KINDS:
        raise InputError(f"unknown synthetic scene kind {kind!r}; choose one of {', '.join(KINDS)}")
    if num_views < 1 or width < 8 or height < 8 or supersample < 1:
        raise InputError(
            f"bad synthetic scene size: num_views={num_views}, {width}x{height}, supersample={supersample}"
        )
    rng = np.random.default_rng(seed)
    objects, rig = (_outdoor if kind == "outdoor" else _room)(rng)
    renderer = SynthRenderer(objects, rng, supersample, rig["texture_scale"])
    cam_rng = np.random.default_rng([seed, 1])  # cameras independent of the scene's draw count

    f = cam_rng.uniform(0.8, 1.0) * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    spread = np.deg2rad(
        baseline if baseline is not None else min(rig["default_step_deg"] * (num_views - 1), 120.0)
    )
    step = spread / max(num_views - 1, 1)
    views = []
    for i in range(num_views):
        az = rig["azimuth"] + (i - (num_views - 1) / 2) * step + cam_rng.uniform(-0.12, 0.12) * step
        rad = rig["radius"] * (1 + cam_rng.uniform(-0.03, 0.03))
        tgt = rig["target"]
        c = np.array(
            [
                tgt[0] + rad * np.cos(az),
                tgt[1] + rad * np.sin(az),
                rig["height"] + cam_rng.uniform(-0.12, 0.12),
            ]
        )
        look = tgt + cam_rng.normal(0, 0.12, 3)
        cam = Camera(K, look_at(c, look, roll=np.deg2rad(cam_rng.uniform(-2, 2))), width, height)
        img, depth = renderer.render(cam)
        views.append(SynthView(f"view_{i:03d}.png", img, depth, cam))

    mesh = o3d.geometry.TriangleMesh()
    for o in objects:
        mesh += o.mesh
    mesh.compute_vertex_normals()
    return SynthScene(views, mesh, int(seed), kind, renderer)


def write_scene(scene: SynthScene, out: Path) -> None:
    """Write ``scene`` under ``out``, every file atomically.

    Layout::

        out/images/view_000.png ...       RGB images (PNG)
        out/depth/view_000.png.npy ...    float32 z-depth, 0 = sky
        out/sparse/                       COLMAP PINHOLE model of the true poses, image ids 1..N in view order
        out/gt_mesh.ply                   ground-truth surface
        out/scene.json                    seed, kind, num_views, size, K (array-index convention)
    """
    import cv2

    from ..io.colmap_model import write_model

    out = Path(out)
    for v in scene.views:
        with atomic_path(out / "images" / v.name) as tmp:
            if not cv2.imwrite(str(tmp), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR)):
                raise InputError(f"cannot write {out / 'images' / v.name}")
        with atomic_path(out / "depth" / f"{v.name}.npy") as tmp, open(tmp, "wb") as fh:
            np.save(fh, v.depth.astype(np.float32))
    sparse = out / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=TMP_MARK + "sparse.", dir=out) as tmpdir:
        write_model(Path(tmpdir), [v.name for v in scene.views], [v.camera for v in scene.views])
        for p in sorted(Path(tmpdir).iterdir()):
            os.replace(p, sparse / p.name)
    with atomic_path(out / "gt_mesh.ply") as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), scene.mesh):
            raise InputError(f"cannot write {out / 'gt_mesh.ply'}")
    v0 = scene.views[0].camera if scene.views else None
    write_json(
        out / "scene.json",
        {
            "seed": scene.seed,
            "kind": scene.kind,
            "num_views": len(scene.views),
            "size": [v0.width, v0.height] if v0 else None,
            "K": v0.K if v0 else None,
            "K_convention": "array-index (top-left pixel centre at (0, 0))",
            "depth": "z-depth along the optical axis, float32, 0 = sky",
        },
    )


def sample_surface(
    scene_or_mesh: SynthScene | o3d.geometry.TriangleMesh,
    num_points: int,
    seed: int = 0,
    *,
    visible_only: bool = False,
) -> np.ndarray:
    """Uniform (area-weighted) random points on the ground-truth surface.

    Args:
        scene_or_mesh: a :class:`SynthScene` (its ``mesh``) or a legacy triangle mesh.
        num_points: number of points drawn.
        seed: seeds ``np.random.default_rng``.
        visible_only: (scenes only) keep just the points seen unoccluded by at least one view --
            the fair reference for completeness. Then fewer than ``num_points`` come back.

    Returns:
        (N, 3) float64 world points.
    """
    mesh = scene_or_mesh.mesh if isinstance(scene_or_mesh, SynthScene) else scene_or_mesh
    V = np.asarray(mesh.vertices, dtype=np.float64)
    T = np.asarray(mesh.triangles, dtype=np.int64)
    if len(T) == 0 or num_points <= 0:
        return np.zeros((0, 3))
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(T), size=num_points, p=area / area.sum())
    r1, r2 = rng.random(num_points), rng.random(num_points)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    if not visible_only:
        return pts
    if not isinstance(scene_or_mesh, SynthScene):
        raise InputError("sample_surface(visible_only=True) needs a SynthScene (its cameras)")
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    seen = np.zeros(num_points, bool)
    for v in scene_or_mesh.views:
        cam = v.camera
        uv, z = cam.project(pts)
        inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5)
        inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
        idx = np.flatnonzero(inside & ~seen)
        if len(idx) == 0:
            continue
        d = pts[idx] - cam.center
        rays = np.concatenate([np.broadcast_to(cam.center, d.shape), d], axis=1).astype(np.float32)
        t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        dist = np.linalg.norm(d, axis=1)
        seen[idx[(1.0 - t) * dist < 1e-3 * np.maximum(dist, 1.0)]] = True
    return pts[seen]
