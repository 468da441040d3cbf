"""Point normals of the fused cloud: per view from the depth map (``--normals view``) or over the whole
cloud in slabs of the spill file (``--normals cloud``)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from ..core.settings import FuseOptions
from ..io.depthmap import DepthMap
from .spill import SPILL_DTYPE, Spill, ply_records


def _smallest_eigenvectors(cov: list[np.ndarray]) -> list[np.ndarray]:
    """Unit eigenvectors (x, y, z components) of the smallest eigenvalue of symmetric 3 x 3 matrices
    given by their entries (xx, yy, zz, xy, xz, yz), in closed form; zeros where the matrix has no single
    smallest direction."""
    a, b, c, d, e, f = cov
    q = (a + b + c) / 3
    p1 = d * d + e * e + f * f
    p = np.sqrt(((a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * p1) / 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        ba, bb, bc, bd, be, bf = ((a - q) / p, (b - q) / p, (c - q) / p, d / p, e / p, f / p)
        det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
        phi = np.arccos(np.clip(det / 2, -1, 1)) / 3
        lam = q + 2 * p * np.cos(phi + 2 * np.pi / 3)  # the smallest eigenvalue
    A, B, C = a - lam, b - lam, c - lam
    # the cross products of the rows (A, d, e), (d, B, f), (e, f, C) of cov - lam: 0 x 1, 0 x 2, 1 x 2
    cands = [
        (d * f - e * B, e * d - A * f, A * B - d * d),
        (d * C - e * f, e * e - A * C, A * f - d * e),
        (B * C - f * f, f * e - d * C, d * f - B * e),
    ]
    sizes = [np.sqrt(x * x + y * y + z * z) for x, y, z in cands]
    n, size = list(cands[0]), sizes[0].copy()
    finite = np.isfinite(sizes[0] + sizes[1] + sizes[2])
    for cand, s in zip(cands[1:], sizes[1:], strict=True):  # the largest, the first of equals
        better = s > size
        for k in range(3):
            n[k] = np.where(better, cand[k], n[k])
        size = np.where(better, s, size)
    ok = finite & (size > 0) & (p > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return [np.where(ok, x / size, 0.0) for x in n]


def view_normals(dm: DepthMap, valid: np.ndarray, pix: np.ndarray, knn: int) -> np.ndarray:
    """Normals (M, 3) at the pixels ``pix`` (raveled indices) of ``dm`` from its own map: the direction of
    least spread of the map's points at the ``valid`` pixels (fusion passes those that passed the
    consistency check) in a window of about ``knn`` pixels around each (PCA, as a k-nearest-neighbour
    estimate does on a cloud), oriented towards the camera; the viewing ray where the window holds fewer
    than three points or no single direction of least spread. The sums run in float64 in the camera's
    frame (small numbers) over the rectangle the windows of ``pix`` cover; the normals are then rotated
    into the world."""
    import cv2

    side = max(3, 2 * round((math.sqrt(max(knn, 1)) - 1) / 2) + 1)
    H, W = valid.shape
    if not len(pix):
        return np.zeros((0, 3))
    rv, ru = np.divmod(pix, W)
    half = side // 2
    r0, r1 = max(int(rv.min()) - half, 0), min(int(rv.max()) + half + 1, H)
    c0, c1 = max(int(ru.min()) - half, 0), min(int(ru.max()) + half + 1, W)
    m = valid[r0:r1, c0:c1]
    z = np.zeros(m.shape)
    z[m] = 1.0 / dm.disparity[r0:r1, c0:c1][m].astype(np.float64)
    Kinv = np.linalg.inv(dm.camera.K)
    u, v = np.arange(c0, c1, dtype=np.float64)[None, :], np.arange(r0, r1, dtype=np.float64)[:, None]
    X = [_ray_plane(Kinv[k], u, v) * z for k in range(3)]  # camera frame, 0 where not valid
    at = (rv - r0) * (c1 - c0) + (ru - c0)

    def box(img: np.ndarray) -> np.ndarray:
        out = cv2.boxFilter(img, -1, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)
        return out.ravel()[at]

    pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    sums = np.stack([box(m.astype(np.float64))] + [box(c) for c in X] + [box(X[i] * X[j]) for i, j in pairs])
    out = np.empty((len(pix), 3))
    for lo in range(0, len(pix), _NORMALS_CHUNK):  # the arrays of a chunk stay in the cache
        part = slice(lo, lo + _NORMALS_CHUNK)
        out[part] = _window_normals(sums[:, part], ru[part], rv[part], Kinv)
    return out @ dm.camera.R  # R^T n: into the world


_NORMALS_CHUNK = 8192


def _ray_plane(row: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray | float:
    """``row @ (u, v, 1)`` for the columns ``u`` (1, W) and rows ``v`` (H, 1), without the terms that are 0
    (a row, a column or a number when K has no skew; the same values)."""
    out = row[0] * u + row[2] if row[0] else row[2]
    return out + row[1] * v if row[1] else out


def _window_normals(sums: np.ndarray, u: np.ndarray, v: np.ndarray, Kinv: np.ndarray) -> np.ndarray:
    """(M, 3) camera-frame normals from the window sums (10, M) of :func:`view_normals` (count, x, y, z,
    xx, yy, zz, xy, xz, yz) at the pixels (u, v), oriented towards the camera (the viewing ray where the
    window has fewer than three points or no single direction of least spread)."""
    n = sums[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = [sums[1 + k] / n for k in range(3)]
        pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
        cov = [sums[4 + k] / n - mean[i] * mean[j] for k, (i, j) in enumerate(pairs)]
    normal = _smallest_eigenvectors(cov)
    ray = [Kinv[k, 0] * u + Kinv[k, 1] * v + Kinv[k, 2] for k in range(3)]  # away from the camera
    bad = (n < 3) | ((normal[0] == 0) & (normal[1] == 0) & (normal[2] == 0))
    length = np.sqrt(ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2])
    normal = [np.where(bad, -r / length, x) for r, x in zip(ray, normal, strict=True)]
    flip = normal[0] * ray[0] + normal[1] * ray[1] + normal[2] * ray[2] > 0  # towards the camera
    return np.stack([np.where(flip, -x, x) for x in normal], -1)


NORMAL_ROWS = 60  # view normals are computed in bands of this many image rows (in parallel)


def row_bands(pix: np.ndarray, dm: DepthMap) -> list[slice]:
    """The pixels ``pix`` (raveled, ascending) of ``dm`` in bands of NORMAL_ROWS image rows."""
    h, w = dm.disparity.shape
    cuts = np.searchsorted(pix, np.arange(NORMAL_ROWS, h, NORMAL_ROWS) * w)
    edges = [0, *cuts.tolist(), len(pix)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def _select(spill: Spill, axis: int, ranges: list[tuple[float, float]]) -> list[np.ndarray]:
    """The records of ``spill`` whose coordinate ``axis`` lies in each ``[lo, hi)`` (one pass)."""
    out: list[list[np.ndarray]] = [[] for _ in ranges]
    for rec in spill.blocks():
        c = rec["xyz"][:, axis]
        for k, (lo, hi) in enumerate(ranges):
            out[k].append(rec[(c >= lo) & (c < hi)])
    return [np.concatenate(parts) if parts else np.zeros(0, SPILL_DTYPE) for parts in out]


def _face_margins(spill: Spill, axis: int, faces: np.ndarray, knn: int, start: float) -> np.ndarray:
    """Per slab face: a margin m such that every point within m of the face has its ``knn`` nearest
    neighbours within m (then a slab with margins m holds every neighbour of its points near a face)."""
    from scipy.spatial import cKDTree

    m = np.full(len(faces), start)
    todo = list(range(len(faces)))
    for _ in range(12):
        if not todo:
            break
        near = _select(spill, axis, [(faces[f] - 2 * m[f], faces[f] + 2 * m[f]) for f in todo])
        left = []
        for f, rec in zip(todo, near, strict=True):
            band = np.abs(rec["xyz"][:, axis] - faces[f]) < m[f]
            if band.sum() == 0 or len(rec) <= knn:
                continue
            dist, _ = cKDTree(rec["xyz"]).query(rec["xyz"][band], k=knn)
            reach = float(dist[:, -1].max())
            if reach > m[f]:
                m[f] = max(2 * m[f], 1.01 * reach)
                left.append(f)
        todo = left
    return m


def slab_normals(spill: Spill, options: FuseOptions, tile_points: int) -> Iterator[np.ndarray]:
    """The spilled cloud slab by slab along its longest axis (each slab's points in view order), as
    PLY records with normals oriented towards the camera of each point (see the module docstring)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    axis = int(np.argmax(spill.hi - spill.lo))
    slabs = math.ceil(spill.count / tile_points)
    step = max(1, spill.count // 100_000)
    sample = np.concatenate([rec["xyz"][::step] for rec in spill.blocks()])
    faces = np.quantile(sample[:, axis], np.linspace(0, 1, slabs + 1)[1:-1])
    # margins start at twice the typical k-th neighbour distance (the sample's, scaled to the whole
    # cloud as for a surface) and grow where that is not enough
    k = min(options.normals_knn, len(sample) - 1)
    reach = float(np.median(cKDTree(sample).query(sample, k=k)[0][:, -1]))
    reach *= math.sqrt(len(sample) / spill.count)
    margins = _face_margins(spill, axis, faces, options.normals_knn, max(2 * reach, 1e-9))
    edges = np.concatenate([[-np.inf], faces, [np.inf]])
    pad = np.concatenate([[0.0], margins, [0.0]])
    centers = np.stack(spill.centers)
    for s in range(slabs):
        lo, hi = edges[s], edges[s + 1]
        (rec,) = _select(spill, axis, [(lo - pad[s], hi + pad[s + 1])])
        c = rec["xyz"][:, axis]
        core = (c >= lo) & (c < hi)
        pcd = o3d.geometry.PointCloud()
        pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(rec["xyz"]))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=min(options.normals_knn, len(rec) - 1)))
        n = np.asarray(pcd.normals)[core]
        del pcd
        rec = rec[core]
        flip = np.sum(n * (centers[rec["view"]] - rec["xyz"]), axis=1) < 0
        n[flip] *= -1
        yield ply_records(rec, n)
