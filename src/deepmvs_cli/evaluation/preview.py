"""Headless previews: a z-buffer splatting renderer for point clouds and meshes, and contact sheets.

No display, OpenGL, EGL or Vulkan is needed (open3d's ``OffscreenRenderer`` needs one of them): points
are projected with numpy and splatted with torch ``scatter_reduce`` / ``index_add`` on the CPU.

Renderer:
    * Every point is a disc whose pixel radius is its world spacing times ``f / z`` (perspective
      correct): the spacing of a cloud is estimated once from its nearest neighbours; a mesh is
      sampled with about one point per output pixel, drawn per triangle in proportion to its
      projected area (large triangles are split first), so each sample knows its own spacing.
    * Pass 1 keeps the nearest depth per pixel; pass 2 blends (Gaussian weights) the colours of the
      splats within a small depth tolerance of it, so surfaces look smooth and hidden ones vanish.
    * Shading: two-sided Lambert from a head light when the geometry has normals, and eye-dome
      lighting (depth-edge darkening) always, which makes structure visible without normals.

Viewpoints (:class:`OrbitFrame`): a *target* (robust centre), an *up* direction and a *forward*
direction (azimuth 0). With workspace cameras: up is the cameras' mean up, forward their mean viewing
direction, so the default view (azimuth 0, elevation 30) looks from above and behind the average
camera. Without cameras: principal axes of the points -- up is the axis of least spread, turned
towards the side the normals face (or the side with the longer tail when there are no normals),
forward is the middle axis, so the longest extent lies across the image.

Conventions are those of :mod:`deepmvs_cli.core.camera` (``cam_from_world``, OpenCV axes, array-index K).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..core.camera import Camera
from ..core.errors import InputError, WorkspaceError
from ..core.images import try_read_rgb
from ..core.workspace import Workspace, atomic_path
from ..io import depthmap as dm

DEFAULT_WIDTH = 1024
DEFAULT_HEIGHT = 768
DEFAULT_FOV_DEG = 55.0
DEFAULT_ELEVATION_DEG = 30.0
DEFAULT_ALBEDO = np.array([0.78, 0.80, 0.84], np.float32)  # geometry without colours
MAX_POINTS = 4_000_000  # larger clouds are randomly subsampled (the splat radius grows to match)
_LIGHT_CAM = np.array([-0.35, -0.55, -1.0]) / np.linalg.norm([-0.35, -0.55, -1.0])  # head light, upper left


# --------------------------------------------------------------------------------------------------
# Geometry
@dataclass
class Geometry:
    """Points (a cloud, or the vertices of a mesh) with optional colours, normals and triangles.

    Attributes:
        points: (N, 3) float64 world coordinates.
        colors: (N, 3) float32 RGB in [0, 1], or None.
        normals: (N, 3) float32 unit normals (clouds), or None.
        triangles: (T, 3) int64 vertex indices (meshes), or None.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    triangles: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.triangles is not None and len(self.triangles) > 0

    def describe(self) -> str:
        if self.is_mesh:
            return f"mesh with {len(self.points)} vertices and {len(self.triangles)} triangles"
        extra = [w for w, a in (("colours", self.colors), ("normals", self.normals)) if a is not None]
        return f"{len(self.points)} points" + (f" with {' and '.join(extra)}" if extra else "")


def ply_element_counts(path: Path) -> dict[str, int] | None:
    """Element counts a PLY header declares (``{"vertex": N, "face": M}``); None when not a PLY."""
    try:
        with open(path, "rb") as f:
            if f.readline().strip() != b"ply":
                return None
            counts: dict[str, int] = {}
            for _ in range(200):
                line = f.readline()
                if not line or line.strip() == b"end_header":
                    break
                tok = line.split()
                if len(tok) == 3 and tok[0] == b"element":
                    counts[tok[1].decode("ascii", "replace")] = int(tok[2])
            return counts
    except (OSError, ValueError):
        return None


def load_geometry(path: Path) -> Geometry:
    """Read a point cloud or triangle mesh (PLY; other formats open3d reads also work).

    Raises:
        InputError: the file is missing, unreadable or holds no points.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist (expected a point cloud or mesh, e.g. WS/fused.ply)")
    counts = ply_element_counts(path)
    faces = counts.get("face", 0) if counts is not None else 0
    if counts is None and path.suffix.lower() in (".obj", ".off", ".stl", ".glb", ".gltf"):
        faces = 1
    if faces:
        mesh = o3d.io.read_triangle_mesh(str(path))
        V = np.asarray(mesh.vertices, dtype=np.float64)
        T = np.asarray(mesh.triangles, dtype=np.int64)
        if len(V) and len(T):
            C = np.asarray(mesh.vertex_colors, dtype=np.float32) if mesh.has_vertex_colors() else None
            return Geometry(V, C, None, T)
    pcd = o3d.io.read_point_cloud(str(path))
    P = np.asarray(pcd.points, dtype=np.float64)
    if len(P) == 0:
        raise InputError(f"{path} holds no points (or is not a point cloud / mesh open3d can read)")
    C = np.asarray(pcd.colors, dtype=np.float32) if pcd.has_colors() else None
    N = np.asarray(pcd.normals, dtype=np.float32) if pcd.has_normals() else None
    ok = np.isfinite(P).all(axis=1)
    if not ok.all():
        P, C, N = P[ok], None if C is None else C[ok], None if N is None else N[ok]
    return Geometry(P, C, N, None)


def point_spacing(points: np.ndarray, num_queries: int = 4000, seed: int = 0) -> float:
    """Typical distance between neighbouring surface points (about ``1 / sqrt(surface density)``).

    From the distance to the 8th nearest neighbour of random query points: for a surface sampled with
    density rho, ``rho * pi * d8^2 ~ 8``, so the spacing is ``sqrt(pi / 8) * median(d8)``.
    """
    import open3d as o3d

    n = len(points)
    if n < 2:
        return 1.0
    k = min(9, n)
    rng = np.random.default_rng(seed)
    q = points[rng.choice(n, size=min(num_queries, n), replace=False)]
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points.astype(np.float32)))
    nns.knn_index()
    _, d2 = nns.knn_search(o3d.core.Tensor(q.astype(np.float32)), k)
    d = np.sqrt(np.maximum(d2.numpy()[:, -1].astype(np.float64), 0))
    d = d[d > 0]
    if len(d) == 0:
        return 1.0
    return float(math.sqrt(math.pi / (k - 1)) * np.median(d))


def local_spacing(points: np.ndarray, spacing: float, cell: float = 6.0) -> np.ndarray:
    """Per-point spacing that follows the density: ``h / sqrt(count)`` in voxels of ``h = cell * spacing``,
    calibrated so that its median is the global ``spacing`` and clamped to [0.5, 4] times it."""
    if len(points) < 16 or spacing <= 0:
        return np.full(len(points), spacing)
    h = cell * spacing
    keys = np.floor((points - points.min(axis=0)) / h).astype(np.int64)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    s = h / np.sqrt(counts[inv].astype(np.float64))
    s *= spacing / max(float(np.median(s)), 1e-30)
    return np.clip(s, 0.5 * spacing, 4.0 * spacing)


def _sample_points(geom: Geometry, n: int, seed: int = 0) -> np.ndarray:
    """About ``n`` points spread over the geometry (area-weighted for meshes), for framing."""
    rng = np.random.default_rng(seed)
    if not geom.is_mesh:
        P = geom.points
        return P if len(P) <= n else P[rng.choice(len(P), n, replace=False)]
    V, T = geom.points, geom.triangles
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        return V
    tri = rng.choice(len(T), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


# --------------------------------------------------------------------------------------------------
# Viewpoints
@dataclass(frozen=True)
class OrbitFrame:
    """Where an orbit viewpoint looks: ``target``, unit ``up`` and unit ``forward`` (azimuth 0, ⟂ up)."""

    target: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    source: str  # "cameras" or "pca", for logs


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


def _perpendicular(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    w = v - (v @ up) * up
    if np.linalg.norm(w) < 1e-6:  # v parallel to up: any horizontal direction
        w = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    return _unit(w)


def orbit_frame(geom: Geometry, cameras: list[Camera] | None = None, seed: int = 0) -> OrbitFrame:
    """Target, up and forward directions for orbit viewpoints (see the module docstring)."""
    S = _sample_points(geom, 50_000, seed)
    target = np.median(S, axis=0)
    if cameras:
        up = _unit(-np.mean([c.R[1] for c in cameras], axis=0))
        if np.linalg.norm(up) > 0.5:
            fwd = _perpendicular(np.mean([c.viewing_direction for c in cameras], axis=0), up)
            return OrbitFrame(target, up, fwd, "cameras")
    X = S - S.mean(axis=0)
    if len(X) >= 3:
        _, vecs = np.linalg.eigh(X.T @ X / len(X))  # ascending eigenvalues
        up, fwd = vecs[:, 0].copy(), vecs[:, 1].copy()
    else:
        up, fwd = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    mean_normal = None
    if geom.normals is not None and len(geom.normals):
        mean_normal = np.mean(geom.normals[:: max(1, len(geom.normals) // 50_000)], axis=0)
        side = float(mean_normal @ up)
    else:
        side = float(np.mean((X @ up) ** 3))  # objects stand on the dominant plane: the longer tail
    if side < 0:
        up = -up
    if mean_normal is not None and abs(float(mean_normal @ fwd)) > 1e-3:
        if mean_normal @ fwd > 0:  # look against the normals: the camera is on the side they face
            fwd = -fwd
    elif fwd[np.argmax(np.abs(fwd))] < 0:
        fwd = -fwd
    return OrbitFrame(target, _unit(up), _perpendicular(fwd, _unit(up)), "pca")


def look_from(centre: np.ndarray, direction: np.ndarray, up: np.ndarray) -> np.ndarray:
    """3 x 4 ``cam_from_world`` at ``centre`` looking along ``direction``, image-up close to ``up``."""
    z = _unit(np.asarray(direction, np.float64))
    y = -_perpendicular(np.asarray(up, np.float64), z)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ centre)[:, None]], axis=1)


def orbit_camera(
    geom: Geometry,
    frame: OrbitFrame,
    azimuth: float = 0.0,
    elevation: float = DEFAULT_ELEVATION_DEG,
    distance: float | None = None,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fov_deg: float = DEFAULT_FOV_DEG,
    margin: float = 0.92,
    include: np.ndarray | None = None,
) -> Camera:
    """A camera on the orbit around ``frame.target``.

    Args:
        azimuth: degrees about ``up`` from ``forward`` (positive turns the viewpoint to the right).
        elevation: degrees above the plane ⟂ up (positive looks down on the target); clamped to +-89.
        distance: from the target in model units; None frames 99.8 % of the geometry with ``margin``.
        fov_deg: horizontal field of view.
        include: (M, 3) points that must be in the frame too (e.g. camera centres); framing only.
    """
    az, el = math.radians(azimuth), math.radians(max(-89.0, min(89.0, elevation)))
    side = np.cross(frame.up, frame.forward)
    d = math.cos(el) * (math.cos(az) * frame.forward + math.sin(az) * side) - math.sin(el) * frame.up
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    R = look_from(np.zeros(3), d, frame.up)[:, :3]
    target = frame.target.astype(np.float64)
    if distance is None:
        X = (_sample_points(geom, 20_000) - target) @ R.T  # camera axes, origin at the target
        E = (np.zeros((0, 3)) if include is None else np.asarray(include, np.float64) - target) @ R.T
        lo, hi = np.percentile(X[:, :2], [0.5, 99.5], axis=0)
        if len(E):
            lo, hi = np.minimum(lo, E[:, :2].min(axis=0)), np.maximum(hi, E[:, :2].max(axis=0))
        shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        target = target + R.T @ shift
        X, E = X - shift, E - shift
        tx, ty = margin * (width / 2) / f, margin * (height / 2) / f

        def need(P: np.ndarray) -> np.ndarray:  # distance at which each point is inside the frame
            return np.maximum(np.abs(P[:, 0]) / tx, np.abs(P[:, 1]) / ty) - P[:, 2]

        distance = float(np.percentile(need(X), 99.8))
        if len(E):
            distance = max(distance, float(need(E).max()))
        extent = float(np.percentile(np.linalg.norm(X, axis=1), 90))
        distance = max(distance, 0.3 * extent, 1e-6)
    centre = target - distance * d
    return Camera(K, np.concatenate([R, (-R @ centre)[:, None]], axis=1), width, height)


# --------------------------------------------------------------------------------------------------
# Rendering
@dataclass(frozen=True)
class RenderOptions:
    point_size: float = 1.0  # multiplies the splat radius
    background: tuple[int, int, int] = (255, 255, 255)  # RGB
    edl_strength: float = 1.0  # eye-dome lighting (0 = off)
    max_radius_px: float | None = None  # default: max(3, min(W, H) / 60)
    mesh_samples_per_pixel: float = 1.5
    seed: int = 0


@dataclass
class RenderResult:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 z of the nearest splat, inf where empty
    num_points: int  # points (or mesh samples) splatted
    coverage: float  # fraction of pixels drawn
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)


def _subdivide_for_view(V: np.ndarray, T: np.ndarray, camera: Camera, max_tris: int = 3_000_000):
    """Split triangles that are large relative to their distance from the camera (midpoint, 1 -> 4)."""
    c = camera.center
    for _ in range(10):
        a, b, d = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
        edge = np.max(
            np.stack(
                [np.linalg.norm(a - b, axis=1), np.linalg.norm(b - d, axis=1), np.linalg.norm(d - a, axis=1)]
            ),
            axis=0,
        )
        dist = np.linalg.norm((a + b + d) / 3 - c, axis=1)
        big = edge > 0.3 * dist
        if not big.any() or len(T) + 3 * int(big.sum()) > max_tris:
            break
        Tb = T[big]
        ab, bd, da = (
            (V[Tb[:, 0]] + V[Tb[:, 1]]) / 2,
            (V[Tb[:, 1]] + V[Tb[:, 2]]) / 2,
            (V[Tb[:, 2]] + V[Tb[:, 0]]) / 2,
        )
        n0 = len(V)
        m = len(Tb)
        V = np.concatenate([V, ab, bd, da])
        iab, ibd, ida = n0 + np.arange(m), n0 + m + np.arange(m), n0 + 2 * m + np.arange(m)
        new = np.concatenate(
            [
                np.stack([Tb[:, 0], iab, ida], 1),
                np.stack([iab, Tb[:, 1], ibd], 1),
                np.stack([ida, ibd, Tb[:, 2]], 1),
                np.stack([iab, ibd, ida], 1),
            ]
        )
        T = np.concatenate([T[~big], new])
    return V, T


def _sample_mesh_for_view(geom: Geometry, camera: Camera, n: int, seed: int):
    """Points on the mesh, about uniformly dense on screen. Returns (points, colours, normals, spacing)."""
    V, T = geom.points, geom.triangles
    colors = geom.colors
    if colors is not None:  # carry colours through the subdivision as extra coordinates
        V6, T = _subdivide_for_view(np.concatenate([V, colors.astype(np.float64)], 1), T, camera)
        V, colors = V6[:, :3], V6[:, 3:].astype(np.float32)
    else:
        V, T = _subdivide_for_view(V, T, camera)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    cr = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cr, axis=1)
    nrm = cr / np.maximum(area2, 1e-30)[:, None]
    centroid = (a + b + c) / 3
    zc = camera.to_cam(centroid)[:, 2]
    f = float(camera.K[0, 0])
    view = _unit_rows(centroid - camera.center)
    cosv = np.abs(np.sum(nrm * view, axis=1))
    uv, _ = camera.project(centroid)
    pad = 0.25 * max(camera.width, camera.height)
    inside = (zc > 1e-9) & (uv[:, 0] > -pad) & (uv[:, 0] < camera.width + pad)
    inside &= (uv[:, 1] > -pad) & (uv[:, 1] < camera.height + pad)
    w = np.where(inside, 0.5 * area2 * (f / np.maximum(zc, 1e-9)) ** 2 * np.maximum(cosv, 0.05), 0.0)
    if w.sum() <= 0:
        return np.zeros((0, 3)), None, None, np.zeros(0)
    rng = np.random.default_rng(seed)
    p = w / w.sum()
    tri = rng.choice(len(T), size=n, p=p)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    l0, l1, l2 = 1 - s, s * (1 - r2), s * r2
    P = l0[:, None] * a[tri] + l1[:, None] * b[tri] + l2[:, None] * c[tri]
    C = None
    if colors is not None:
        C = (
            l0[:, None] * colors[T[tri, 0]]
            + l1[:, None] * colors[T[tri, 1]]
            + l2[:, None] * colors[T[tri, 2]]
        ).astype(np.float32)
    # expected samples on a triangle: n * p; its spacing: sqrt(area / samples)
    spacing = np.sqrt(0.5 * area2[tri] / np.maximum(n * p[tri], 1e-12))
    return P, C, nrm[tri].astype(np.float32), spacing


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-30)


def _eye_dome(depth: np.ndarray, strength: float, threshold: float = 0.0) -> np.ndarray:
    """Eye-dome lighting factor in (0, 1]: darkens pixels behind a nearer neighbour (depth edges).

    ``threshold`` (relative depth) ignores the small steps between overlapping splats of one surface.
    """
    valid = np.isfinite(depth)
    if strength <= 0 or not valid.any():
        return np.ones(depth.shape, np.float32)
    ld = np.where(valid, np.log(np.where(valid, depth, 1.0)), np.inf).astype(np.float32)
    far = np.float32(np.max(ld[valid]) + 10)
    ld_pad = np.pad(np.where(valid, ld, far), 2, mode="edge")
    h, w = depth.shape
    resp = np.zeros((h, w), np.float32)
    for r in (1, 2):
        for dy, dx in ((0, r), (0, -r), (r, 0), (-r, 0)):
            nb = ld_pad[2 + dy : 2 + dy + h, 2 + dx : 2 + dx + w]
            resp += np.clip(ld - nb - threshold * r, 0.0, 1.0) / r
    resp[~valid] = 0
    return np.exp(-strength * 60.0 * resp / 6.0).astype(np.float32)


def render(geom: Geometry, camera: Camera, options: RenderOptions = RenderOptions()) -> RenderResult:
    """Render ``geom`` as seen by ``camera`` (at ``camera.width`` x ``camera.height``)."""
    t0 = time.perf_counter()
    W, H = int(camera.width), int(camera.height)
    f = float(np.sqrt(abs(np.linalg.det(camera.K[:2, :2]))))
    timings: dict[str, float] = {}
    if geom.is_mesh:
        n = int(options.mesh_samples_per_pixel * W * H)
        P, C, N, spacing = _sample_mesh_for_view(geom, camera, n, options.seed)
    else:
        P, C, N = geom.points, geom.colors, geom.normals
        if len(P) > MAX_POINTS:
            sel = np.random.default_rng(options.seed).choice(len(P), MAX_POINTS, replace=False)
            P, C, N = P[sel], None if C is None else C[sel], None if N is None else N[sel]
        spacing = local_spacing(P, point_spacing(P, seed=options.seed))
    radius_scale = 1.4 if geom.is_mesh else 1.0  # random (Poisson) mesh samples need more overlap
    timings["prepare"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    pc = camera.to_cam(P)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (camera.K[0, 0] * pc[:, 0] + camera.K[0, 1] * pc[:, 1]) / z + camera.K[0, 2]
        v = camera.K[1, 1] * pc[:, 1] / z + camera.K[1, 2]
    r_cap = options.max_radius_px or max(3.0, min(W, H) / 60.0)
    near = 1e-6 * max(float(np.median(np.abs(z))) if len(z) else 1.0, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        rad = np.clip(radius_scale * options.point_size * spacing * f / z, 0.71, r_cap)
    keep = (z > near) & (u > -rad - 1) & (u < W + rad) & (v > -rad - 1) & (v < H + rad)
    idx = np.nonzero(keep)[0]
    z, u, v, rad = z[idx], u[idx], v[idx], rad[idx]
    tol = 1.5 * spacing[idx] + 0.002 * z  # depth blending tolerance
    albedo = (C[idx] if C is not None else np.broadcast_to(DEFAULT_ALBEDO, (len(idx), 3))).astype(np.float32)
    if N is not None:
        n_cam = N[idx].astype(np.float32) @ camera.R.T.astype(np.float32)
        lam = np.abs(n_cam @ _LIGHT_CAM.astype(np.float32))
        shade = 0.38 + 0.62 * lam
        rgb = albedo * shade[:, None]
    else:
        rgb = albedo
    timings["project"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # these many small scatter kernels are as fast on one thread, and far faster
    try:  # than several when the cores are shared (measured: 0.45 s vs 3-10 s for 500k points)
        img, zbuf, cov = _splat(u, v, z, rad, tol, rgb, W, H)
    finally:
        torch.set_num_threads(threads)
    timings["splat"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    img, zbuf, cov = _fill_small_holes(img, zbuf, cov)
    rel_tol = float(np.median(tol / z)) if len(z) else 0.0
    edl = _eye_dome(zbuf, options.edl_strength * (0.6 if N is not None else 1.0), 2.0 * rel_tol)
    bg = np.array(options.background, np.float32) / 255.0
    out = np.where(cov[..., None], img * edl[..., None], bg)
    image = (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)
    timings["shade"] = time.perf_counter() - t3
    return RenderResult(image, zbuf, len(idx), float(cov.mean()), time.perf_counter() - t0, timings)


def _splat(u, v, z, rad, tol, rgb, W: int, H: int):  # noqa: ANN001 - numpy arrays
    """Two-pass splatting. Returns (H, W, 3) float colours, (H, W) depth (inf = empty), coverage mask."""
    HW = H * W
    order = np.argsort(-np.asarray(rad, np.float32), kind="stable")  # largest splats first
    ut = torch.from_numpy(np.ascontiguousarray(u[order], np.float32))
    vt = torch.from_numpy(np.ascontiguousarray(v[order], np.float32))
    zt = torch.from_numpy(np.ascontiguousarray(z[order], np.float32))
    rt = torch.from_numpy(np.ascontiguousarray(rad[order], np.float32))
    tolt = torch.from_numpy(np.ascontiguousarray(np.broadcast_to(tol, z.shape)[order], np.float32))
    ct = torch.from_numpy(np.ascontiguousarray(rgb[order], np.float32))
    xi, yi = torch.round(ut), torch.round(vt)
    fx, fy = ut - xi, vt - yi  # sub-pixel offset of the centre from its pixel, in [-0.5, 0.5]
    xi, yi = xi.to(torch.int64), yi.to(torch.int64)
    R = int(math.ceil(float(rt[0]))) if len(rt) else 0
    offsets = [
        (dx, dy) for dy in range(-R, R + 1) for dx in range(-R, R + 1) if dx * dx + dy * dy <= (R + 0.71) ** 2
    ]
    neg_r = -rt.numpy()
    zbuf = torch.full((HW,), float("inf"))
    plan = []
    for dx, dy in offsets:
        # only splats with radius >= |offset| - 0.71 can reach this offset: a prefix (sorted by radius)
        m = int(np.searchsorted(neg_r, -(math.hypot(dx, dy) - 0.71), side="right"))
        if m == 0:
            continue
        d2 = (dx - fx[:m]) ** 2 + (dy - fy[:m]) ** 2
        x, y = xi[:m] + dx, yi[:m] + dy
        sel = (d2 <= rt[:m] * rt[:m]) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
        ids = torch.nonzero(sel).squeeze(1)
        if len(ids) == 0:
            continue
        pix = y[ids] * W + x[ids]
        zbuf.scatter_reduce_(0, pix, zt[ids], reduce="amin")
        plan.append((ids, pix, d2[ids]))
    acc = torch.zeros((HW, 3))
    wsum = torch.zeros(HW)
    for ids, pix, d2 in plan:
        front = zt[ids] <= zbuf[pix] + tolt[ids]
        ids, pix, d2 = ids[front], pix[front], d2[front]
        w = torch.exp(-1.5 * d2 / (rt[ids] * rt[ids]))
        acc.index_add_(0, pix, ct[ids] * w[:, None])
        wsum.index_add_(0, pix, w)
    cov = wsum > 0
    img = acc / torch.clamp(wsum, min=1e-12)[:, None]
    return (
        img.reshape(H, W, 3).numpy(),
        zbuf.reshape(H, W).numpy(),
        cov.reshape(H, W).numpy(),
    )


def _fill_small_holes(img: np.ndarray, zbuf: np.ndarray, cov: np.ndarray):
    """Fill isolated empty pixels surrounded (>= 6 of 8) by drawn ones with their mean."""
    m = cov.astype(np.float32)
    k = np.ones((3, 3), np.float32)
    k[1, 1] = 0
    cnt = cv2.filter2D(m, -1, k, borderType=cv2.BORDER_CONSTANT)
    hole = (~cov) & (cnt >= 6)
    if not hole.any():
        return img, zbuf, cov
    s = cv2.filter2D(img * m[..., None], -1, k, borderType=cv2.BORDER_CONSTANT)
    zf = np.where(cov, zbuf, 0).astype(np.float32)
    zs = cv2.filter2D(zf, -1, k, borderType=cv2.BORDER_CONSTANT)
    img = img.copy()
    zbuf = zbuf.copy()
    img[hole] = s[hole] / cnt[hole, None]
    zbuf[hole] = zs[hole] / cnt[hole]
    return img, zbuf, cov | hole


def frustum_size(geom: Geometry, cameras: list[Camera]) -> float:
    """A frustum depth for drawing cameras: small next to the scene and to the camera spacing."""
    S = _sample_points(geom, 20_000)
    extent = float(np.percentile(np.linalg.norm(S - np.median(S, axis=0), axis=1), 90)) if len(S) else 1.0
    size = 0.08 * extent
    if len(cameras) > 1:
        C = np.array([c.center for c in cameras])
        D = np.linalg.norm(C[:, None] - C[None], axis=2) + np.diag(np.full(len(C), np.inf))
        size = min(size, 0.8 * float(np.median(D.min(axis=1))))
    return max(size, 1e-9)


def draw_cameras(image: np.ndarray, view_camera: Camera, cameras: list[Camera], size: float) -> np.ndarray:
    """Draw each camera as a small wire frustum (``size`` model units deep) onto an RGB image."""
    out = np.ascontiguousarray(image.copy())
    for cam in cameras:
        Kinv = np.linalg.inv(cam.K)
        corners = [(0, 0), (cam.width - 1, 0), (cam.width - 1, cam.height - 1), (0, cam.height - 1)]
        pts_c = [Kinv @ np.array([x, y, 1.0]) * size for x, y in corners]
        pts_w = np.array([cam.center] + [cam.R.T @ (p - cam.t) for p in pts_c])
        uv, z = view_camera.project(pts_w)
        if np.any(z <= 0) or not np.isfinite(uv).all():
            continue
        q = [tuple(int(round(c)) for c in p) for p in uv]
        colour = (214, 39, 40)
        for i in range(1, 5):
            cv2.line(out, q[0], q[i], colour, 1, cv2.LINE_AA)
            cv2.line(out, q[i], q[1 + i % 4], colour, 1, cv2.LINE_AA)
        cv2.line(out, q[1], q[2], (40, 40, 40), 2, cv2.LINE_AA)  # top edge thicker: which way is up
    return out


def parse_color(text: str) -> tuple[int, int, int]:
    """``white``, ``black``, ``grey`` or ``#rrggbb`` -> RGB."""
    named = {"white": (255, 255, 255), "black": (0, 0, 0), "grey": (128, 128, 128), "gray": (128, 128, 128)}
    t = text.strip().lower()
    if t in named:
        return named[t]
    h = t.lstrip("#")
    if len(h) == 6:
        try:
            return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)
        except ValueError:
            pass
    raise InputError(f"--background {text!r}: use white, black, grey or #rrggbb")


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB image atomically (PNG, or JPEG when ``path`` ends in .jpg)."""
    path = Path(path)
    with atomic_path(path, suffix=path.suffix or ".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise InputError(f"cannot write {path} (unsupported extension? use .png or .jpg)")


# --------------------------------------------------------------------------------------------------
# The `deepmvs preview` entry points
@dataclass(frozen=True)
class ViewRequest:
    """Which viewpoint to render from: a workspace camera (``view``) or an orbit (az / el / distance)."""

    view: str | None = None
    azimuth: float | None = None
    elevation: float | None = None
    distance: float | None = None
    width: int = DEFAULT_WIDTH
    height: int | None = None
    fov_deg: float = DEFAULT_FOV_DEG


def workspace_cameras(ws: Workspace) -> dict[str, Camera]:
    """Registered cameras of the workspace model by image name (full resolution)."""
    from ..io.colmap_model import read_model

    ws.require_model()
    return {v.name: v.camera for v in read_model(ws.sparse_dir).views}


def camera_for(
    geom: Geometry, req: ViewRequest, cameras: dict[str, Camera] | None, frame_cameras: bool = False
) -> tuple[Camera, dict]:
    """The render camera for a request, and a JSON-able description of it.

    ``frame_cameras``: an automatic distance keeps the workspace cameras in the picture too.
    """
    if req.view is not None:
        if cameras is None:
            raise InputError("--view needs a workspace (-w WS) whose model has that image")
        if req.view not in cameras:
            sample = ", ".join(list(cameras)[:3])
            raise InputError(
                f"--view {req.view!r} is not a registered image of the workspace (e.g. {sample})"
            )
        cam = cameras[req.view]
        height = req.height or max(1, round(req.width * cam.height / cam.width))
        return cam.resized(req.width, height), {"view": req.view}
    frame = orbit_frame(geom, list(cameras.values()) if cameras else None)
    az = 0.0 if req.azimuth is None else req.azimuth
    el = DEFAULT_ELEVATION_DEG if req.elevation is None else req.elevation
    height = req.height or round(req.width * DEFAULT_HEIGHT / DEFAULT_WIDTH)
    include = np.array([c.center for c in cameras.values()]) if frame_cameras and cameras else None
    cam = orbit_camera(geom, frame, az, el, req.distance, req.width, height, req.fov_deg, include=include)
    dist = float(np.linalg.norm(cam.center - frame.target))
    return cam, {"azimuth": az, "elevation": el, "distance": dist, "frame": frame.source}


def render_file(
    input_path: Path,
    output: Path,
    req: ViewRequest = ViewRequest(),
    ws: Workspace | None = None,
    options: RenderOptions = RenderOptions(),
    show_cameras: bool = False,
) -> dict[str, Any]:
    """Render a PLY to an image file. Returns a summary (output, geometry, viewpoint, timings)."""
    t0 = time.perf_counter()
    geom = load_geometry(input_path)
    t_load = time.perf_counter() - t0
    cameras = workspace_cameras(ws) if ws is not None else None
    cam, desc = camera_for(geom, req, cameras, frame_cameras=show_cameras)
    res = render(geom, cam, options)
    image = res.image
    if show_cameras and cameras:
        image = draw_cameras(image, cam, list(cameras.values()), frustum_size(geom, list(cameras.values())))
    write_png(output, image)
    return {
        "output": str(output),
        "input": str(input_path),
        "geometry": geom.describe(),
        "size": [cam.width, cam.height],
        "viewpoint": desc,
        "splats": res.num_points,
        "coverage": round(res.coverage, 4),
        "timings_s": {"load": t_load, **res.timings, "total": time.perf_counter() - t0},
    }


# --------------------------------------------------------------------------------------------------
# Contact sheets
def confidence_preview(confidence: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR viridis colour map of a confidence map in [0, 1] (dark = unsure, yellow = sure)."""
    x = np.clip(np.nan_to_num(confidence, nan=0.0), 0, 1)
    return cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


@dataclass
class DepthView:
    """A stored depth map with what the previews need."""

    name: str
    image_id: int
    disparity: np.ndarray
    confidence: np.ndarray
    max_disparity: float
    meta: dict[str, Any]


def load_depth_view(ws: Workspace, name: str) -> DepthView:
    path = ws.depth_path(name)
    try:
        z = dm.read_arrays(path, (dm.DISPARITY, dm.CONFIDENCE, dm.META, dm.IMAGE_ID))
        disp = z[dm.DISPARITY].astype(np.float32)
        conf = z[dm.CONFIDENCE].astype(np.float32) if dm.CONFIDENCE in z else np.ones_like(disp)
        meta = dm.meta_of(z)
        image_id = int(z[dm.IMAGE_ID]) if dm.IMAGE_ID in z else -1
    except (KeyError, ValueError) as exc:
        raise WorkspaceError(
            f"{path} is not a deepmvs depth map ({exc}); rerun `deepmvs depth --overwrite`"
        ) from exc
    max_disp = meta.get("max_disparity")
    if not max_disp:
        pos = disp[disp > 0]
        max_disp = float(np.percentile(pos, 99)) if len(pos) else 1.0
    return DepthView(name, image_id, disp, conf, float(max_disp), meta)


read_image_rgb = try_read_rgb  # old name (images.try_read_rgb)


def fit(img: np.ndarray, width: int, height: int, background: int = 235) -> np.ndarray:
    """Resize keeping the aspect ratio and centre on a ``width`` x ``height`` canvas."""
    h, w = img.shape[:2]
    s = min(width / w, height / h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    small = cv2.resize(img, (nw, nh), interpolation=interp)
    canvas = np.full((height, width, 3), background, np.uint8)
    y0, x0 = (height - nh) // 2, (width - nw) // 2
    canvas[y0 : y0 + nh, x0 : x0 + nw] = small
    return canvas


def _text(
    img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5, colour=(30, 30, 30), thick: int = 1
) -> None:  # noqa: ANN001
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _ellipsize(text: str, max_px: int, scale: float) -> str:
    def width(t: str) -> int:
        return cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]

    if width(text) <= max_px:
        return text
    while len(text) > 4 and width("..." + text) > max_px:
        text = text[1:]
    return "..." + text


def contact_sheet(
    ws: Workspace, max_views: int = 12, width: int = DEFAULT_WIDTH
) -> tuple[np.ndarray, list[str]]:
    """One row per depth map: image | disparity colour map | confidence map, labelled.

    Returns (RGB sheet, names shown). Raises WorkspaceError when the workspace has no depth maps.
    """
    ws.require_exists()
    names = ws.depth_names()
    if not names:
        raise WorkspaceError(f"no depth maps in {ws.depth_dir}: run `deepmvs depth --all -w {ws.root}` first")
    shown = names[: max(1, max_views)]
    first = load_depth_view(ws, shown[0])
    aspect = first.disparity.shape[0] / first.disparity.shape[1]
    gap = 6
    cell_w = (width - 4 * gap) // 3
    cell_h = max(16, round(cell_w * aspect))
    label_h, header_h = 24, 34
    row_h = label_h + cell_h + gap
    footer_h = 26 if len(names) > len(shown) else 0
    sheet = np.full((header_h + row_h * len(shown) + gap + footer_h, width, 3), 255, np.uint8)
    heads = ["image", "disparity (red near, blue far)", "confidence (dark 0 .. yellow 1)"]
    for c, head in enumerate(heads):
        _text(sheet, head, (gap + c * (cell_w + gap) + 4, 22), 0.55, (20, 20, 20), 1)
    cv2.line(sheet, (0, header_h - 4), (width, header_h - 4), (200, 200, 200), 1)
    for r, name in enumerate(shown):
        dv = first if r == 0 else load_depth_view(ws, name)
        y = header_h + r * row_h
        valid = float((dv.disparity > 0).mean())
        label = (
            f"{name}  (id {dv.image_id})   max disparity {dv.max_disparity:.3g}   "
            f"finite {100 * valid:.0f}%   mean confidence {float(dv.confidence.mean()):.2f}"
        )
        _text(sheet, _ellipsize(label, width - 2 * gap, 0.45), (gap + 2, y + 17), 0.45, (40, 40, 40))
        img = try_read_rgb(ws.image_path(name))
        if img is None:
            img = np.full((*dv.disparity.shape, 3), 200, np.uint8)
            _text(img, "image missing", (8, 24), 0.6, (120, 0, 0))
        disp = cv2.cvtColor(_depth_to_rgb(dv), cv2.COLOR_BGR2RGB)
        conf = cv2.cvtColor(confidence_preview(dv.confidence), cv2.COLOR_BGR2RGB)
        for c, cell in enumerate((img, disp, conf)):
            x = gap + c * (cell_w + gap)
            sheet[y + label_h : y + label_h + cell_h, x : x + cell_w] = fit(cell, cell_w, cell_h)
    if footer_h:
        note = f"{len(shown)} of {len(names)} depth maps shown (raise --max-views for more)"
        _text(sheet, note, (gap + 2, sheet.shape[0] - 9), 0.45, (110, 110, 110))
    return sheet, shown


def _depth_to_rgb(dv: DepthView) -> np.ndarray:
    return dm.disparity_preview(dv.disparity, dv.max_disparity)
