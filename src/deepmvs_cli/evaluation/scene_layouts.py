"""The synthetic scenes' content: random outdoor and room layouts of textured boxes and quads, and the
periodic texture tiles they are painted with."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

TILE = 2048  # texture tile size (pixels); periodic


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


def make_tile(rng: np.random.Generator, size: int = TILE) -> np.ndarray:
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
class Solid:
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
    R = rot_z(yaw)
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


def rot_z(a: float) -> np.ndarray:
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


def outdoor_layout(rng: np.random.Generator) -> tuple[list[Solid], dict]:
    objs: list[Solid] = []
    g = 16.0
    objs.append(Solid(_quad([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]]), _colour(rng)))
    # back wall (possibly in two segments with a gap) and a side wall forming a corner
    yw, hw, half = rng.uniform(5.5, 7.0), rng.uniform(2.6, 3.8), rng.uniform(6.5, 8.5)
    if rng.random() < 0.5:
        gap = rng.uniform(-3, 3)
        for x0, x1, h in ((-half, gap - 0.6, hw), (gap + 0.6, half, hw * rng.uniform(0.7, 1.0))):
            objs.append(Solid(_box([x1 - x0, 0.3, h], [(x0 + x1) / 2, yw + 0.15, h / 2]), _colour(rng)))
    else:
        objs.append(Solid(_box([2 * half, 0.3, hw], [0, yw + 0.15, hw / 2]), _colour(rng)))
    side = rng.choice([-1.0, 1.0])
    length, hs = rng.uniform(4.0, 7.0), rng.uniform(2.0, 3.4)
    xs = side * rng.uniform(6.0, 7.5)
    objs.append(Solid(_box([0.3, length, hs], [xs, yw - length / 2, hs / 2], 0.0), _colour(rng)))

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
            Solid(_box(sz, [xy[0], xy[1], z], yaw, tilt), _colour(rng), frame=_box_rotation(yaw, tilt).T)
        )
        boxes.append((sz, xy, yaw, tilt))
    # a smaller box stacked on a flat one
    flat = [b for b in boxes if b[3] is None]
    if flat and rng.random() < 0.7:
        sz, xy, yaw, _ = flat[int(rng.integers(len(flat)))]
        top = np.array([sz[0] * rng.uniform(0.4, 0.7), sz[1] * rng.uniform(0.4, 0.7), rng.uniform(0.3, 0.8)])
        c = [xy[0], xy[1], sz[2] + top[2] / 2]
        yaw = yaw + rng.uniform(-0.4, 0.4)
        objs.append(Solid(_box(top, c, yaw), _colour(rng), frame=rot_z(yaw).T))
    for _ in range(int(rng.integers(2, 5))):  # spheres resting on the ground
        r = rng.uniform(0.3, 0.9)
        xy = placer.place(r, lim, (-3.5, 4.5))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=40)
            objs.append(Solid(m.translate([xy[0], xy[1], r]), _colour(rng), frame=_random_rotation(rng)))
    for _ in range(int(rng.integers(3, 6))):  # thin poles (radius 1-1.6 % of the ~10-unit scene)
        r, h = rng.uniform(0.1, 0.16), rng.uniform(1.8, 4.0)
        xy = placer.place(r, (-5.0, 5.0), (-3.0, 5.0))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=24, split=1)
            objs.append(Solid(m.translate([xy[0], xy[1], h / 2]), _colour(rng)))
    for _ in range(int(rng.integers(0, 3))):  # cones
        r, h = rng.uniform(0.3, 0.7), rng.uniform(0.8, 2.0)
        xy = placer.place(r, lim, (-3.0, 4.5))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_cone(r, h, resolution=32, split=1)
            objs.append(Solid(m.translate([xy[0], xy[1], 0.0]), _colour(rng)))
    if rng.random() < 0.6:  # an upright torus (a hole to see through)
        R, r = rng.uniform(0.6, 1.0), rng.uniform(0.12, 0.25)
        xy = placer.place(R + r, lim, (-2.0, 4.5))
        if xy is not None:
            m = o3d.geometry.TriangleMesh.create_torus(R, r, radial_resolution=40, tubular_resolution=16)
            Rt = rot_z(rng.uniform(0, np.pi)) @ _rot_x(np.pi / 2)
            m.rotate(Rt, center=np.zeros(3))
            objs.append(Solid(m.translate([xy[0], xy[1], R + r]), _colour(rng), frame=Rt.T))
    rig = {
        "target": np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.8), rng.uniform(0.6, 1.0)]),
        "radius": rng.uniform(8.5, 10.0),
        "height": rng.uniform(1.9, 2.6),
        "azimuth": -np.pi / 2 + rng.uniform(-0.15, 0.15),
        "default_step_deg": 8.0,
        "texture_scale": 55.0,
    }
    return objs, rig


def room_layout(rng: np.random.Generator) -> tuple[list[Solid], dict]:
    objs: list[Solid] = []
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
        objs.append(Solid(_quad(q), _colour(rng), textured=(i != plain + 1)))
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
        top.rotate(rot_z(yaw), center=np.zeros(3))
        objs.append(Solid(top.translate([xy[0], xy[1], 0.0]), _colour(rng), frame=rot_z(yaw).T))
    for _ in range(int(rng.integers(3, 6))):  # cabinets / shelves / crates
        sz = np.array([rng.uniform(0.4, 1.6), rng.uniform(0.4, 0.9), rng.uniform(0.4, 2.0)])
        xy = placer.place(0.5 * np.hypot(sz[0], sz[1]), xlim, ylim)
        if xy is not None:
            yaw = rng.uniform(0, np.pi)
            objs.append(Solid(_box(sz, [xy[0], xy[1], sz[2] / 2], yaw), _colour(rng), frame=rot_z(yaw).T))
    r = rng.uniform(0.2, 0.4)
    xy = placer.place(r, xlim, ylim)
    if xy is not None:
        m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=32)
        objs.append(Solid(m.translate([xy[0], xy[1], r]), _colour(rng), frame=_random_rotation(rng)))
    xy = placer.place(0.25, xlim, ylim)
    if xy is not None:  # floor lamp: thin pole with a shade
        ph = rng.uniform(1.4, 1.8)
        m = o3d.geometry.TriangleMesh.create_cylinder(0.03, ph, resolution=16, split=1).translate(
            [0, 0, ph / 2]
        )
        m += o3d.geometry.TriangleMesh.create_cone(0.25, 0.3, resolution=24, split=1).translate(
            [0, 0, ph - 0.1]
        )
        objs.append(Solid(m.translate([xy[0], xy[1], 0.0]), _colour(rng)))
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
