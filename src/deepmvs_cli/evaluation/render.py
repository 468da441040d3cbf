"""The headless renderer: points splatted with a depth test, eye-dome shading and small holes filled; meshes
sampled densely enough for the view."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from ..core.camera import Camera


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
        lam = np.abs(n_cam @ LIGHT_CAM.astype(np.float32))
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


DEFAULT_ALBEDO = np.array([0.78, 0.80, 0.84], np.float32)  # geometry without colours


MAX_POINTS = 4_000_000  # larger clouds are randomly subsampled (the splat radius grows to match)


LIGHT_CAM = np.array([-0.35, -0.55, -1.0]) / np.linalg.norm([-0.35, -0.55, -1.0])  # head light, upper left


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
