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
from .scene_layouts import TILE, Solid, make_tile, outdoor_layout, room_layout, rot_z

KINDS = ("outdoor", "room")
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
        self,
        objects: list[Solid],
        rng: np.random.Generator,
        supersample: int = 2,
        texture_scale: float = 55.0,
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
        self.tile = make_tile(rng)
        # per object: a texture frame (aligned with a box's faces, so one triplanar projection
        # dominates each face), a scale (tile px per world unit), tile offsets, a tint and its
        # strength. Entry n of each table belongs to "no hit" so that lookups never need a mask.
        eye = np.eye(3)
        frames = [eye if o.frame is None else np.asarray(o.frame, float) for o in objects] + [eye]
        self.frames = np.stack(frames).reshape(n + 1, 9).T.astype(np.float32).copy()  # (9, n + 1)
        self.scales = np.append(rng.uniform(0.7, 1.3, n) * texture_scale, 0.0).astype(np.float32)
        self.offsets = np.concatenate([rng.uniform(0, TILE, (n, 3)), np.zeros((1, 3))]).astype(np.float32)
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
        q = [x - np.floor(x * np.float32(1.0 / TILE)) * np.float32(TILE) for x in q]  # wrap into the tile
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
    R = rot_z(roll) @ R  # roll about the optical axis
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
    objects, rig = (outdoor_layout if kind == "outdoor" else room_layout)(rng)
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
