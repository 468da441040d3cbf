"""Fusion of per-view disparity maps into one point cloud (COLMAP-style multi-view consistency).

For each view (in image-id order) every pixel with a finite depth (disparity > 0) and enough
confidence is back-projected; each other view that the selection lists as a neighbour checks it
(without ``views.json``: every other view, or the ``--fallback-neighbors`` nearest cameras when there
are more): the point projects inside that view in front of it, the relative depth error against that
view's map is <= ``max_depth_error``, and the point that view's map gives there reprojects into the
first view within ``max_reproj_error`` pixels. Points with at least ``min_views`` agreeing other views
are kept, averaged with the agreeing views' points, and the agreeing pixels are marked consumed so
the same surface is not emitted again by a later view. The checks run in float32 on (u, v, disparity)
with one 3 x 4 matrix per pair of views (numerics: see "Neighbour checks" below), in spans of points
on ``threads`` threads; the output is the same bytes whatever the number of threads.

Memory (``run_fuse``; bounded by ``--max-memory``, not by the number of views): the views are streamed
in image-id order. The maps a view is checked against come through a least-recently-used cache
(:class:`MapCache`) of a quarter of ``max_memory`` (at least two maps; a cached map keeps its disparity
and valid mask, not its confidence). Each view's fused points are appended to an unnamed temporary
file beside the output (51 bytes a point: its PLY record, with its view normal). The consumed-pixel
masks of the views not fused yet are kept in memory as packed bits (H x W / 8 bytes a view: 38 MB for
1,000 views at 640 x 480) and dropped when their view is fused.

Normals (``--normals``): ``cloud`` estimates them from the ``normals_knn`` nearest fused points, in
one piece when the cloud fits in half of ``max_memory`` (about 300 bytes a point; the PLY is then
the same bytes whatever the map cache holds), else in slabs along its longest axis
(:func:`_slab_normals`: each slab with a margin that holds the neighbours of its points near a face,
so the normals are the whole cloud's up to summation order; the PLY lists the points slab by slab).
``view`` (:func:`view_normals`) takes them from each view's own map as it is fused (in row bands, on
the threads, while the next view is checked); the PLY is then its header and the spill file.
``auto``: ``cloud`` when the cloud fits, else ``view``. ``--voxel-size`` down-samples the whole cloud
in memory. :func:`fuse_maps` fuses maps already in memory.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import functools
import math
import os
import shutil
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..core import console
from ..core.camera import Camera
from ..core.errors import InputError, PipelineError, WorkspaceError
from ..core.images import try_read_rgb
from ..core.settings import ExportOptions, FuseOptions
from ..core.workspace import TMP_MARK, Workspace, atomic_path, locked
from ..io.colmap_model import add_camera_copy
from ..io.depthmap import CAM_FROM_WORLD, IMAGE_ID, DepthMap, read_arrays, read_meta
from ..io.depthmap import load_depth_maps as load_depth_maps
from ..io.ply import check_complete, write_verified
from ..sfm.select import load_views, load_views_if_any, neighbor_names

PLY_DTYPE = np.dtype(
    [(k, "<f8") for k in ("x", "y", "z", "nx", "ny", "nz")] + [(k, "u1") for k in ("red", "green", "blue")]
)
_PLY_FIELDS = np.dtype(
    [("xyz", "<f8", (3,)), ("normal", "<f8", (3,)), ("rgb", "u1", (3,))]
)  # PLY_DTYPE's bytes
# a spilled point read back: its PLY record and its view
SPILL_DTYPE = np.dtype(_PLY_FIELDS.descr + [("view", "<i4")])
NORMALS_BYTES_PER_POINT = 300  # peak of estimate_normals + the arrays around it (measured: 264)
_BLOCK = 1 << 18  # spill records read at a time


@dataclass
class FuseReport:
    num_views: int = 0
    candidates: int = 0
    removed_no_depth: int = 0
    removed_low_confidence: int = 0
    removed_consumed: int = 0
    removed_inconsistent: int = 0
    removed_free_space: int = 0  # agreed, but more maps saw through the point than confirmed it
    num_points: int = 0
    maps_loaded: int = 0  # depth maps read from disk (run_fuse; each once when the cache holds them)
    cache_peak_maps: int = 0  # most maps the cache held at once
    normals: str = ""  # how the normals were estimated: cloud (k nearest neighbours) or view (each map's)
    normal_slabs: int = 0  # cloud normals: 0 = the whole cloud in one piece
    output: str = ""
    timings: dict[str, float] = field(default_factory=dict)

    def why_empty(self) -> str:
        return (
            f"no point survived fusion of {self.num_views} depth map(s): of {self.candidates} pixels, "
            f"{self.removed_no_depth} had no finite depth, {self.removed_low_confidence} were below "
            f"--min-confidence, {self.removed_inconsistent} had fewer than --min-views agreeing views, "
            f"{self.removed_free_space} were seen through by more views than confirmed them; "
            "try a lower --min-views, a larger --max-depth-error / --max-reproj-error, "
            + ("--no-free-space, " if self.removed_free_space else "")
            + "or more views"
        )


def backproject(dm: DepthMap, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) and pixel coordinates (M, 2) of the masked pixels of ``dm``."""
    v, u = np.nonzero(mask)
    uv = np.stack([u, v], -1).astype(np.float64)
    return dm.camera.unproject(uv, 1.0 / dm.disparity[v, u].astype(np.float64)), uv


# ------------------------------------------------------------------------------------------------
# Neighbour checks in float32 on (u, v, disparity)
# ------------------------------------------------------------------------------------------------
# Numerics: a pixel (u, v) of view i at disparity d (= 1 / z) maps into view j through one 3 x 4 matrix,
# h = P_ji @ (u, v, d, 1) = K_j X_j / z (see :func:`_pixel_matrix`): its pixel is h[:2] / h[2] and
# h[2] = z_j / z. The relative depth test |z_j - 1/d_j| <= e / d_j is then |h[2] d_j - d| <= e d (both
# sides times d d_j > 0), and the reprojection of j's point back into i is the same product the other
# way round. These run in float32 (pixels to about 1e-4 px at 640 x 480, relative depths to about 1e-6),
# so a point that projects within that of a pixel border is looked up at the adjacent pixel (4e-5 of
# the lookups on the fuse_scale scene), one that close to a threshold may be decided otherwise than in
# float64; the points that are kept are averaged in float64. Same input, same bytes: every point's
# checks and sums run in the same order whatever the number of threads (spans of a fixed size,
# neighbours in order).
SPAN = 16384  # points a check task takes at a time (cv2.remap takes them as one row: < 32767)
_REMAP_MAX = 32766  # cv2.remap asserts sizes below SHRT_MAX


def _pixel_matrix(to: Camera, frm: Camera, frm_Kinv: np.ndarray | None = None) -> np.ndarray:
    """3 x 4 ``P`` with ``P @ (u, v, d, 1) = K_to X_to / z`` for the pixel (u, v) of ``frm`` at depth z
    (disparity d = 1 / z), X_to being that point in ``to``'s frame: the homogeneous pixel of ``to``, whose
    third coordinate is z_to / z. ``frm_Kinv``: the inverse of ``frm.K`` when at hand."""
    R, t = to.relative_to(frm)
    A = to.K @ R @ (np.linalg.inv(frm.K) if frm_Kinv is None else frm_Kinv)
    out = np.empty((3, 4))
    out[:, :2], out[:, 2], out[:, 3] = A[:, :2], to.K @ t, A[:, 2]
    return out


def _nearest(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` at the nearest pixel (np.rint: halves to even) of the float32 points (x, y); 0 outside
    (and where x or y is not finite). cv2.remap when the sizes allow, else numpy."""
    import cv2

    h, w = img.shape
    if len(x) <= _REMAP_MAX and h <= _REMAP_MAX and w <= _REMAP_MAX:
        if not len(x):
            return np.zeros(0, img.dtype)
        return cv2.remap(
            img,
            x.reshape(1, -1),
            y.reshape(1, -1),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        ).ravel()
    with np.errstate(invalid="ignore"):
        u, v = np.rint(x), np.rint(y)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(x), img.dtype)
    out[inside] = img[v[inside].astype(np.intp), u[inside].astype(np.intp)]
    return out


def _pixels(dm: DepthMap, flat: np.ndarray) -> np.ndarray:
    """(4, M) float32 rows u, v, d, 1 of the pixels ``flat`` (indices into the raveled map) of ``dm``."""
    w = dm.disparity.shape[1]
    pts = np.empty((4, len(flat)), np.float32)
    v, u = np.divmod(flat, w)
    pts[0], pts[1], pts[2], pts[3] = u, v, dm.disparity.ravel()[flat], 1.0
    return pts


def _rays(cam: Camera, Kinv: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) ``R^T K^-1``: the world direction of a pixel (u, v, 1) of ``cam`` at depth 1 (``Kinv``: the
    inverse of ``cam.K`` when at hand)."""
    return cam.R.T @ (np.linalg.inv(cam.K) if Kinv is None else Kinv)


def _world(rays: np.ndarray, center: np.ndarray, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(3, M) float64 world points of the pixels (u, v) at disparities ``d`` of the camera with ``rays``
    (:func:`_rays`) and ``center``."""
    z = 1.0 / d.astype(np.float64)
    uvz = np.empty((3, len(z)))
    np.multiply(u, z, out=uvz[0])
    np.multiply(v, z, out=uvz[1])
    uvz[2] = z
    out = rays @ uvz
    out += center[:, None]
    return out


@dataclass(frozen=True)
class _Neighbour:
    """A map that checks the points of a view: its arrays and the view's pixel matrices both ways."""

    to_j: np.ndarray  # (3, 4) float32: _pixel_matrix(its camera, the view's)
    to_i: np.ndarray  # (3, 4) float32: _pixel_matrix(the view's camera, its)
    rays: np.ndarray  # (3, 3) its _rays
    center: np.ndarray  # (3,) its camera centre
    disparity: np.ndarray  # (H, W) float32
    valid: np.ndarray  # (H, W) uint8: 1 where valid

    @classmethod
    def of(
        cls, cam_i: Camera, other: DepthMap, valid: np.ndarray, Kinv_i: np.ndarray | None = None
    ) -> _Neighbour:
        Kinv_j = np.linalg.inv(other.camera.K)
        return cls(
            _pixel_matrix(other.camera, cam_i, Kinv_i).astype(np.float32),
            _pixel_matrix(cam_i, other.camera, Kinv_j).astype(np.float32),
            _rays(other.camera, Kinv_j),
            other.camera.center,
            np.ascontiguousarray(other.disparity, np.float32),
            np.ascontiguousarray(valid).view(np.uint8),
        )


def _agreeing(
    pts: np.ndarray, ed: np.ndarray, nb: _Neighbour, opts: FuseOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The points ``pts`` ((4, M) float32 u, v, d, 1 of the view) that ``nb`` confirms: in front of it at
    a valid pixel (the nearest), relative depth error <= max_depth_error (``ed`` = max_depth_error * d),
    and its point there reprojects into the view within max_reproj_error pixels. Returns (their indices
    (ascending), those pixels of ``nb`` (column, row: float32), its disparities there, and with
    ``opts.free_space`` the points ``nb`` sees through (M,) bool: nearer to it, by more than
    ``free_space_margin`` of relative depth, than the surface its valid map answers there; else None)."""
    h = nb.to_j @ pts
    with np.errstate(divide="ignore", invalid="ignore"):  # in the camera plane: not finite, not seen
        x, y = h[0] / h[2], h[1] / h[2]
    dj = _nearest(nb.disparity, x, y)
    t = dj * h[2]
    t -= pts[2]  # d (z_nb / z_seen - 1): negative where the point is nearer than what nb sees
    valid_j = _nearest(nb.valid, x, y).view(bool)
    through = None
    if opts.free_space:
        # seen through: nearer than nb's surface by more than free_space_margin (relative depth,
        # wider than the agreement tolerance: the maps' own noise is not a free-space violation)
        through = (t < np.float32(-opts.free_space_margin) * pts[2]) & valid_j & (h[2] > 0) & (dj > 0)
    ok = np.abs(t, out=t) <= ed
    ok &= valid_j
    if opts.max_depth_error >= 1:  # below 1 the test implies both
        ok &= (h[2] > 0) & (dj > 0)
    cand = np.flatnonzero(ok)
    back = np.empty((4, len(cand)), np.float32)
    np.rint(x[cand], out=back[0])
    np.rint(y[cand], out=back[1])
    back[2], back[3] = dj[cand], 1.0
    q = nb.to_i @ back
    with np.errstate(divide="ignore", invalid="ignore"):
        ex = q[0] / q[2]
        ey = q[1] / q[2]
    ex -= pts[0][cand]
    ey -= pts[1][cand]
    ex *= ex
    ey *= ey
    ex += ey
    ok = ex <= np.float32(opts.max_reproj_error) ** 2
    ok &= q[2] > 0
    return cand[ok], back[0][ok], back[1][ok], back[2][ok], through


def depth_disagreement(dm: DepthMap, others: list[DepthMap]) -> np.ndarray:
    """Per pixel of ``dm``: the smallest relative depth difference |z - z_other| / z_other over the
    ``others`` that see it (the pixel's 3D point projected into each other map, nearest pixel); inf
    where no other map sees it or none answers there. A left-right / multi-view consistency measure:
    matching errors rarely agree across views. Computed in float32 as the fusion checks are (the
    relative differences to about 1e-6)."""
    H, W = dm.disparity.shape
    best = np.full(H * W, np.inf)
    valid = np.isfinite(dm.disparity) & (dm.disparity > 0)
    flat = np.flatnonzero(valid)
    if not len(flat):
        return best.reshape(H, W)
    pts = _pixels(dm, flat)
    mats = [
        (_pixel_matrix(o.camera, dm.camera).astype(np.float32), o.disparity.astype(np.float32))
        for o in others
    ]
    with _single_threaded_blas():
        for lo in range(0, len(flat), SPAN):
            p = pts[:, lo : lo + SPAN]
            out = np.full(p.shape[1], np.inf, np.float32)
            for P, disp in mats:
                h = P @ p
                with np.errstate(divide="ignore", invalid="ignore"):
                    dj = _nearest(disp, h[0] / h[2], h[1] / h[2])
                    rel = np.abs(h[2] * dj / p[2] - 1.0)  # |z_j / z_map - 1|, z_j = h[2] / d, z_map = 1 / dj
                rel[~((h[2] > 0) & (dj > 0) & np.isfinite(dj))] = np.inf
                np.minimum(out, rel, out=out)
            best[flat[lo : lo + SPAN]] = out
    return best.reshape(H, W)


@dataclass(frozen=True)
class MapEntry:
    """What fusion knows of a stored map before reading its pixels."""

    image_id: int
    name: str
    center: np.ndarray  # camera centre (world)


def scan_depth_maps(ws: Workspace) -> list[MapEntry]:
    """Every finished depth map of the workspace (id, name, camera centre; its pixels are not read),
    sorted by image name."""
    names = ws.depth_names()
    if not names:
        raise WorkspaceError(f"no depth maps in {ws.depth_dir}: run `deepmvs depth --all -w {ws.root}` first")
    out = []
    for name in names:
        path = ws.depth_path(name)
        arrays = read_arrays(path, (IMAGE_ID, CAM_FROM_WORLD))
        try:
            pose = np.asarray(arrays[CAM_FROM_WORLD], np.float64).reshape(3, 4)
            image_id = int(arrays[IMAGE_ID])
        except (KeyError, ValueError, TypeError):
            DepthMap.load(path)  # raises the checked error naming the file and the fix
            raise
        out.append(MapEntry(image_id, name, -pose[:, :3].T @ pose[:, 3]))
    return out


class MapCache:
    """Depth maps by image id, read on demand and kept least-recently-used while they fit in
    ``capacity`` bytes (the last one read is always kept). An entry is (the map without its confidence,
    its valid mask: finite depth and confidence >= ``min_confidence``); with ``disparity="unrefined"``
    the map's disparity is its ``disparity_unrefined`` where it has one (``fuse --disparity``)."""

    def __init__(
        self,
        ws: Workspace,
        names: dict[int, str],
        min_confidence: float,
        capacity: float,
        disparity: str = "refined",
    ) -> None:
        self._ws, self._names, self._min_confidence = ws, names, min_confidence
        self._unrefined = disparity == "unrefined"
        self.capacity = capacity
        self._held: OrderedDict[int, tuple[DepthMap, np.ndarray]] = OrderedDict()
        self.bytes = 0
        self.loads = 0
        self.peak_entries = 0

    @staticmethod
    def entry_bytes(entry: tuple[DepthMap, np.ndarray]) -> int:
        return entry[0].disparity.nbytes + entry[1].nbytes

    def __len__(self) -> int:
        return len(self._held)

    def swept(self, image_id: int) -> dict[str, np.ndarray]:
        """The neighbours the view's map was swept against with a corrected pose (``depth
        --pose-check``): name -> that ``cam_from_world`` (3, 4). Read from the map's meta each time
        (a few hundred bytes; once per view in the fusion loop)."""
        from ..mvs.posecheck import swept_poses

        return swept_poses(read_meta(self._ws.depth_path(self._names[image_id])).get("pose_check", {}))

    def get(self, image_id: int) -> tuple[DepthMap, np.ndarray]:
        hit = self._held.get(image_id)
        if hit is not None:
            self._held.move_to_end(image_id)
            return hit
        # the evidence's own answer where the map has it (maps made with a CRF), with --disparity unrefined
        dm = DepthMap.load(self._ws.depth_path(self._names[image_id]), self._unrefined)
        valid = (dm.disparity > 0) & (dm.confidence >= self._min_confidence)
        entry = (DepthMap(dm.image_id, dm.name, dm.disparity, _NO_CONFIDENCE, dm.camera), valid)
        self.loads += 1
        size = self.entry_bytes(entry)
        while self._held and self.bytes + size > self.capacity:
            self.bytes -= self.entry_bytes(self._held.popitem(last=False)[1])
        self._held[image_id] = entry
        self.bytes += size
        self.peak_entries = max(self.peak_entries, len(self._held))
        return entry


_NO_CONFIDENCE = np.ones((0, 0), np.float32)


def _neighbor_ids(ws: Workspace, entries: list[MapEntry], cap: int) -> dict[int, list[int]]:
    """Neighbours of every map among the maps: views.json's, else every other map (in the order of
    ``entries``), or the ``cap`` nearest camera centres when there are more."""
    ids = [e.image_id for e in entries]
    centers = np.stack([e.center for e in entries]) if entries else np.zeros((0, 3))

    def fallback(k: int) -> list[int]:
        if len(ids) - 1 <= cap:
            return [j for j in ids if j != ids[k]]
        d = np.linalg.norm(centers - centers[k], axis=1)
        d[k] = np.inf
        return [ids[m] for m in np.argsort(d, kind="stable")[:cap]]

    listed: dict[int, list[int]] = {}
    if ws.views_path.is_file():
        have = set(ids)
        for e in load_views(ws):
            listed[e.id] = [n.id for n in e.neighbors if n.id in have]
    return {i: listed[i] if i in listed else fallback(k) for k, i in enumerate(ids)}


def _colors_at(ws: Workspace, dm: DepthMap, pix: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] of the pixels ``pix`` (raveled indices) of ``dm``'s image (0.5 grey when
    unreadable)."""
    img = try_read_rgb(ws.image_path(dm.name), (dm.disparity.shape[1], dm.disparity.shape[0]))
    if img is None:
        return np.full((len(pix), 3), 0.5)
    return img.reshape(-1, 3)[pix].astype(np.float64) / 255.0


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


@functools.cache
def _openblas_threads() -> tuple[Callable[[], int], Callable[[int], None]] | None:
    """(get, set) of the number of threads of the OpenBLAS that numpy loaded, None when not found."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            libs = sorted({ln.split()[-1] for ln in f if "openblas" in ln and ".so" in ln})
    except OSError:
        return None
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", ""):
            for prefix in ("scipy_openblas", "openblas"):
                get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    put.argtypes = [ctypes.c_int]
                    return get, put
    return None


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """numpy's OpenBLAS on one thread inside. Fusion's products are (M, 3) x (3, 3): BLAS threads only
    contend with the view threads (a 300k-point back-projection measured 0.25 s against 0.07 s on one
    thread, 2 busy cores). The values are the same: threads split the rows, each row computed alike."""
    found = _openblas_threads()
    if found is None:
        yield
        return
    get, put = found
    old = int(get())
    put(1)
    try:
        yield
    finally:
        put(old)


def _unpacked(packed: np.ndarray | None, n: int) -> np.ndarray:
    return np.zeros(n, bool) if packed is None else np.unpackbits(packed, count=n).view(bool)


def _spans(n: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + SPAN, n)) for lo in range(0, n, SPAN)]


def _check_span(
    cam: Camera,
    Kinv: np.ndarray,
    pts: np.ndarray,
    ed: np.ndarray,
    span: tuple[int, int],
    part: list[tuple[int, _Neighbour, bool]],
    acc: np.ndarray,
    count: np.ndarray,
    seen_through: np.ndarray,
    opts: FuseOptions,
    init: bool,
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Check the points ``span`` of a view against the maps ``part`` (id, map, whether its pixels are
    wanted) in order, adding the agreeing points to ``acc`` (3, M) and ``count`` (M,) there (after the
    view's own points when ``init``). Returns (map id, the agreeing points' indices, their pixels in that
    map (raveled), both int32) per map whose pixels are wanted."""
    lo, hi = span
    p, e, a, c = pts[:, lo:hi], ed[lo:hi], acc[:, lo:hi], count[lo:hi]
    if init:
        a[:] = _world(_rays(cam, Kinv), cam.center, p[0], p[1], p[2])
    out = []
    for j, nb, wanted in part:
        idx, uj, vj, dj, through = _agreeing(p, e, nb, opts)
        if through is not None:
            seen_through[lo:hi] += through
        X = _world(nb.rays, nb.center, uj, vj, dj)
        for k in range(3):  # each index once: adds X exactly, faster than a[k][idx] += X[k]
            a[k] += np.bincount(idx, X[k], hi - lo)
        c += np.bincount(idx, minlength=hi - lo).astype(c.dtype)
        if wanted:
            flat = vj.astype(np.int32) * np.int32(nb.disparity.shape[1]) + uj.astype(np.int32)
            out.append((j, (idx + lo).astype(np.int32), flat))
    return out


def at_swept_pose(dm: DepthMap, swept: dict[str, np.ndarray] | None) -> DepthMap:
    """A neighbour's map at the pose the view was swept against it with (``depth --pose-check`` may
    have corrected it: ``swept`` maps its name to that ``cam_from_world``, :func:`posecheck.swept_poses`),
    else as it is; the fusion and the consistency pass compare the views this way."""
    if not swept or dm.name not in swept:
        return dm
    c = dm.camera
    return dataclasses.replace(dm, camera=Camera(c.K, swept[dm.name], c.width, c.height))


def _as_swept(
    entry: tuple[DepthMap, np.ndarray], swept: dict[str, np.ndarray] | None
) -> tuple[DepthMap, np.ndarray]:
    """:func:`at_swept_pose` of a :class:`MapCache` entry (map, valid mask)."""
    return at_swept_pose(entry[0], swept), entry[1]


def _check_view(
    dm: DepthMap,
    fresh: np.ndarray,
    ids: list[int],
    get: Callable[[int], tuple[DepthMap, np.ndarray]],
    step: int,
    pool: ThreadPoolExecutor | None,
    options: FuseOptions,
    done: set[int],
    swept: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """Check the pixels ``fresh`` (raveled indices) of ``dm`` against the maps ``ids`` (``step`` held at a
    time), in spans on ``pool``. Returns (per point: how many maps agree, the sum of its point and theirs
    (3, M)), and per map not in ``done`` and span in order: (map id, its pixel count, the indices of the
    agreeing points, their pixels there)."""
    pts = _pixels(dm, fresh)
    ed = np.float32(options.max_depth_error) * pts[2]
    acc = np.empty((3, len(fresh)))
    count = np.zeros(len(fresh), np.int32)
    seen_through = np.zeros(len(fresh), np.int32)
    spans = _spans(len(fresh))
    hits = []
    Kinv = np.linalg.inv(dm.camera.K)
    for b in range(0, max(len(ids), 1), step):
        part = [
            (j, _Neighbour.of(dm.camera, *_as_swept(get(j), swept), Kinv), j not in done)
            for j in ids[b : b + step]
        ]
        sizes = {j: nb.valid.size for j, nb, _ in part}

        def check(
            span: tuple[int, int], part: list[tuple[int, _Neighbour, bool]] = part, init: bool = b == 0
        ) -> list:
            return _check_span(dm.camera, Kinv, pts, ed, span, part, acc, count, seen_through, options, init)

        found = pool.map(check, spans) if pool is not None and len(spans) > 1 else map(check, spans)
        hits += [(j, sizes[j], idx, flat) for span_hits in found for j, idx, flat in span_hits]
    return count, acc, hits, seen_through


def _fuse_views(
    ws: Workspace,
    order: list[int],
    nbrs: dict[int, list[int]],
    get: Callable[[int], tuple[DepthMap, np.ndarray]],
    options: FuseOptions,
    emit: Callable[[DepthMap, np.ndarray, np.ndarray, np.ndarray | None], None],
    batch: Callable[[tuple[DepthMap, np.ndarray]], int],
    knn: int | None = None,
    swept: Callable[[int], dict[str, np.ndarray]] | None = None,
) -> FuseReport:
    """The fusion loop: the views ``order``, their maps from ``get`` (map, valid mask), each view's fused
    points to ``emit(map, points (K, 3), colours (K, 3), view normals (K, 3) with a window of ``knn``
    pixels, None without knn)``, in view order; at most ``batch(entry of the view)`` neighbour maps are
    held at a time. With more than one thread the points are checked in spans of :data:`SPAN`, and a
    view's colours and normals (in bands of :data:`NORMAL_ROWS` rows) computed while the next view is
    checked, on the same threads; a view's points, colours and normals are the same whatever the number
    of threads."""
    if options.min_views < 0:
        raise InputError("--min-views must be >= 0")
    rep = FuseReport(num_views=len(order))
    done: set[int] = set()
    consumed: dict[int, np.ndarray] = {}  # packed bits of the maps not fused yet
    threads = options.threads or os.cpu_count() or 1
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    submit = pool.submit if pool is not None else _done
    pending: list[tuple] = []  # views not emitted yet: (map, points, futures of its colours, of its normals)

    def flush(keep_last: bool) -> None:
        while len(pending) > keep_last:
            dm, P, colours, normals = pending.pop(0)
            N = None
            if normals is not None:  # a view with no point has no band
                N = np.concatenate([f.result() for f in normals] or [np.zeros((0, 3))])
            emit(dm, P, colours.result(), N)

    try:
        with console.progress() as prog, _single_threaded_blas():
            task = prog.add_task("fuse", total=len(order))
            for i in order:
                entry = get(i)
                dm, valid = entry
                finite = dm.disparity > 0
                used = _unpacked(consumed.pop(i, None), finite.size).reshape(finite.shape)
                done.add(i)
                rep.candidates += finite.size
                rep.removed_no_depth += int(finite.size - np.count_nonzero(finite))
                rep.removed_low_confidence += int(np.count_nonzero(finite & ~valid))
                rep.removed_consumed += int(np.count_nonzero(valid & used))
                fresh = np.flatnonzero(valid & ~used)
                count, acc, hits, seen_through = _check_view(
                    dm,
                    fresh,
                    nbrs[i],
                    get,
                    max(1, batch(entry)),
                    pool,
                    options,
                    done,
                    swept(i) if swept is not None else None,
                )
                keep = count >= options.min_views
                rep.removed_inconsistent += int(len(keep) - np.count_nonzero(keep))
                if options.free_space:
                    # more of the checked maps see through the point than confirm it: a floater
                    floating = keep & (seen_through > count)
                    rep.removed_free_space += int(np.count_nonzero(floating))
                    keep &= ~floating
                pix = fresh[keep]
                P = (acc[:, keep] / (count[keep] + 1)).T.copy()
                del acc, count
                colours = submit(_colors_at, ws, dm, pix)
                normals = None
                if knn is not None:
                    consistent = valid & used  # the pixels fused before, and those fused now
                    consistent.ravel()[pix] = True
                    normals = [submit(view_normals, dm, consistent, pix[s], knn) for s in _row_bands(pix, dm)]
                pending.append((dm, P, colours, normals))
                marks: dict[int, tuple[int, list[np.ndarray]]] = {}
                for j, size, idx, flat in hits:
                    marks.setdefault(j, (size, []))[1].append(flat[keep[idx]])
                for j, (size, parts) in marks.items():
                    flat = np.concatenate(parts)
                    if len(flat):
                        mask = _unpacked(consumed.get(j), size)
                        mask[flat] = True
                        consumed[j] = np.packbits(mask)
                del hits, marks
                flush(keep_last=True)  # the previous view: its colours and normals were computed meanwhile
                prog.advance(task)
            flush(keep_last=False)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return rep


NORMAL_ROWS = 60  # view normals are computed in bands of this many image rows (in parallel)


def _row_bands(pix: np.ndarray, dm: DepthMap) -> list[slice]:
    """The pixels ``pix`` (raveled, ascending) of ``dm`` in bands of NORMAL_ROWS image rows."""
    h, w = dm.disparity.shape
    cuts = np.searchsorted(pix, np.arange(NORMAL_ROWS, h, NORMAL_ROWS) * w)
    edges = [0, *cuts.tolist(), len(pix)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def _done(fn: Callable, *args: object) -> Future:
    """``fn(*args)`` run now, as a finished future (no pool)."""
    out: Future = Future()
    out.set_result(fn(*args))
    return out


def fuse_maps(
    ws: Workspace, maps: list[DepthMap], options: FuseOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray, FuseReport]:
    """Fuse depth maps held in memory. Returns (points (M, 3), colours (M, 3) in [0, 1], camera centres
    (M, 3), report)."""
    if options.min_views < 0:
        raise InputError("--min-views must be >= 0")
    by_id = {m.image_id: (m, (m.disparity > 0) & (m.confidence >= options.min_confidence)) for m in maps}
    entries = [MapEntry(m.image_id, m.name, m.camera.center) for m in maps]
    pts_all, col_all, cen_all = [], [], []

    def emit(dm: DepthMap, P: np.ndarray, C: np.ndarray, _: np.ndarray | None) -> None:
        pts_all.append(P)
        col_all.append(C)
        cen_all.append(np.repeat(dm.camera.center[None], len(P), 0))

    rep = _fuse_views(
        ws,
        sorted(by_id),
        _neighbor_ids(ws, entries, options.fallback_neighbors),
        by_id.__getitem__,
        options,
        emit,
        lambda _: len(maps),
    )
    P = np.concatenate(pts_all) if pts_all else np.zeros((0, 3))
    C = np.concatenate(col_all) if col_all else np.zeros((0, 3))
    O = np.concatenate(cen_all) if cen_all else np.zeros((0, 3))
    rep.num_points = len(P)
    return P, C, O, rep


class _Spill:
    """Fused points appended to an unnamed temporary file in ``directory`` as PLY records (it disappears
    when closed, also when the process is killed; the view of each point is kept as a count per view);
    read back with plain reads, so the cloud never counts towards the resident memory as a mapped file
    would, or copied by the kernel into the PLY when the normals are the views' (:meth:`copy_to`)."""

    def __init__(self, directory: Path, knn: int | None) -> None:
        self.knn = knn  # view normals with this window (None: none, the cloud's are estimated later)
        self.file: BinaryIO = tempfile.TemporaryFile(prefix=TMP_MARK + "fuse.", dir=directory)  # noqa: SIM115
        self.count = 0
        self.centers: list[np.ndarray] = []  # camera centre of each view that emitted points
        self.ends: list[int] = []  # after how many points each of those views' points end
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def add(self, dm: DepthMap, P: np.ndarray, C: np.ndarray, N: np.ndarray | None) -> None:
        """Append the points ``P`` of ``dm``, their colours ``C`` in [0, 1] and normals ``N`` (None: 0)."""
        if not len(P):
            return
        rec = np.empty(len(P), _PLY_FIELDS)
        rec["xyz"], rec["rgb"], rec["normal"] = P, _color_bytes(C), 0.0 if N is None else N
        self.file.write(rec.data)
        self.centers.append(dm.camera.center)
        self.count += len(P)
        self.ends.append(self.count)
        self.lo = np.minimum(self.lo, P.min(0))
        self.hi = np.maximum(self.hi, P.max(0))

    def blocks(self, size: int = _BLOCK) -> Iterator[np.ndarray]:
        """The points as SPILL_DTYPE records, ``size`` at a time."""
        self.file.flush()
        fd, item, ends = self.file.fileno(), PLY_DTYPE.itemsize, np.asarray(self.ends)
        for start in range(0, self.count, size):
            n = min(size, self.count - start)
            rec = np.empty(n, SPILL_DTYPE)
            raw = np.frombuffer(os.pread(fd, n * item, start * item), np.uint8).reshape(n, item)
            rec.view(np.uint8).reshape(n, SPILL_DTYPE.itemsize)[:, :item] = raw
            rec["view"] = np.searchsorted(ends, np.arange(start, start + n), side="right")
            yield rec

    def all(self) -> np.ndarray:
        return np.concatenate(list(self.blocks())) if self.count else np.zeros(0, SPILL_DTYPE)

    def copy_to(self, out: BinaryIO) -> None:
        """Append the PLY records (with the view normals) to the file ``out``."""
        self.file.flush()
        out.flush()
        size, done = self.count * PLY_DTYPE.itemsize, 0
        try:
            while done < size:
                sent = os.sendfile(out.fileno(), self.file.fileno(), done, size - done)
                if sent == 0:
                    break
                done += sent
        except OSError:  # no file-to-file sendfile here: plain reads and writes
            if done:
                raise
        if done < size:
            self.file.seek(done)
            shutil.copyfileobj(self.file, out, 1 << 24)

    def close(self) -> None:
        self.file.close()


def _select(spill: _Spill, axis: int, ranges: list[tuple[float, float]]) -> list[np.ndarray]:
    """The records of ``spill`` whose coordinate ``axis`` lies in each ``[lo, hi)`` (one pass)."""
    out: list[list[np.ndarray]] = [[] for _ in ranges]
    for rec in spill.blocks():
        c = rec["xyz"][:, axis]
        for k, (lo, hi) in enumerate(ranges):
            out[k].append(rec[(c >= lo) & (c < hi)])
    return [np.concatenate(parts) if parts else np.zeros(0, SPILL_DTYPE) for parts in out]


def _face_margins(spill: _Spill, axis: int, faces: np.ndarray, knn: int, start: float) -> np.ndarray:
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


def _slab_normals(spill: _Spill, options: FuseOptions, tile_points: int) -> Iterator[np.ndarray]:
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
        yield _ply_records(rec, n)


def _ply_records(rec: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """PLY records of spilled points (their own normals, or ``normals``)."""
    out = np.empty(len(rec), PLY_DTYPE)
    out.view(np.uint8).reshape(-1, PLY_DTYPE.itemsize)[:] = rec.view(np.uint8).reshape(
        -1, SPILL_DTYPE.itemsize
    )[:, : PLY_DTYPE.itemsize]
    if normals is not None:
        for a, key in enumerate(("nx", "ny", "nz")):
            out[key] = normals[:, a]
    return out


def _color_bytes(colors: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] as the bytes open3d writes: round(clip(c, 0, 1) * 255), halves away from 0."""
    v = np.clip(colors, 0, 1) * 255.0
    r = np.floor(v)
    return (r + (v - r >= 0.5)).astype(np.uint8)


def _ply_header(count: int) -> bytes:
    props = "".join(f"property double {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
    props += "".join(f"property uchar {k}\n" for k in ("red", "green", "blue"))
    return (
        f"ply\nformat binary_little_endian 1.0\ncomment Created by deepmvs\nelement vertex {count}\n"
        f"{props}end_header\n"
    ).encode("ascii")


def _write_streamed(path: str, count: int, records: Iterator[np.ndarray]) -> bool:
    written = 0
    with open(path, "wb") as f:
        f.write(_ply_header(count))
        for rec in records:
            f.write(np.ascontiguousarray(rec).data)
            written += len(rec)
    if written != count:
        raise PipelineError(f"internal error: {written} of {count} fused points reached {path}")
    return True


def make_point_cloud(points: np.ndarray, colors: np.ndarray, centers: np.ndarray, options: FuseOptions):  # noqa: ANN201
    """open3d cloud with colours and normals oriented towards the camera that produced each point."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points)
    pcd.colors = o3d.utility.Vector3dVector(np.clip(colors, 0, 1))
    if len(points) >= 3:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=min(options.normals_knn, len(points) - 1)))
        n = np.asarray(pcd.normals)
        flip = np.sum(n * (centers - points), axis=1) < 0
        n[flip] *= -1
        pcd.normals = o3d.utility.Vector3dVector(n)
    if options.voxel_size:
        pcd = pcd.voxel_down_sample(options.voxel_size)
    return pcd


def ply_output(ws: Workspace, output: Path | None, default: Path) -> Path:
    """The output path of a step that writes a PLY (checked before any work is done)."""
    ws.require_exists()
    out = Path(output) if output is not None else default
    if out.suffix.lower() != ".ply":
        raise InputError(f"output {out} must end in .ply")
    return out


@locked("fuse")
def run_fuse(
    ws: Workspace,
    output: Path | None = None,
    options: FuseOptions = FuseOptions(),
    overwrite: bool = True,
    backend: str = "own",
) -> FuseReport:
    """Fuse every depth map in the workspace and write a binary PLY (xyz, rgb, normals).

    ``backend``: ``own`` (this module's consistency fusion) or ``colmap`` (``pycolmap.stereo_fusion``
    on exported COLMAP maps, :func:`fuse_colmap`)."""
    if backend == "colmap":
        return fuse_colmap(ws, output, options)
    if backend != "own":
        raise InputError(f"unknown fusion backend {backend!r}: own or colmap")
    out = ply_output(ws, output, ws.fused_path)
    t0 = time.perf_counter()
    entries = scan_depth_maps(ws)
    if ws.views_path.is_file():
        have = {e.name for e in entries}
        missing = [e.name for e in load_views(ws) if e.name not in have]
        if missing:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            console.warn(
                f"fusing {len(entries)} of {len(entries) + len(missing)} views: no depth map for {shown} "
                f"(`deepmvs depth --all -w {ws.root}` computes the missing ones)"
            )
    budget = options.max_memory * 2**20
    cache = MapCache(
        ws, {e.image_id: e.name for e in entries}, options.min_confidence, budget / 4, options.disparity
    )
    nbrs = _neighbor_ids(ws, entries, options.fallback_neighbors)
    t1 = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    tile_points = max(1, int(budget / 2 / NORMALS_BYTES_PER_POINT))
    # auto: each point's normal from its own depth map as it is fused (COLMAP's fusion also takes
    # them from the views), streamed; the cloud's k nearest neighbours cost seconds per million points
    spill = _Spill(out.parent, None if options.normals == "cloud" else options.normals_knn)
    held = cache.capacity
    try:
        rep = _fuse_views(
            ws,
            [e.image_id for e in sorted(entries, key=lambda e: e.image_id)],
            nbrs,
            cache.get,
            options,
            spill.add,
            lambda entry: int(held // MapCache.entry_bytes(entry)) - 1,
            spill.knn,
            cache.swept,
        )
        rep.maps_loaded, rep.cache_peak_maps = cache.loads, cache.peak_entries
        del cache
        t2 = time.perf_counter()
        if spill.count == 0:
            raise PipelineError(rep.why_empty())
        rep.num_points, rep.normals, rep.normal_slabs = _write_cloud(out, spill, options, tile_points)
    finally:
        spill.close()
    t3 = time.perf_counter()
    rep.output = str(out)
    rep.timings = {"load": t1 - t0, "fuse": t2 - t1, "normals_write": t3 - t2}
    ws.write_log(
        "fuse", asdict(options), rep.timings, report={k: v for k, v in asdict(rep).items() if k != "timings"}
    )
    return rep


def _write_cloud(out: Path, spill: _Spill, options: FuseOptions, tile_points: int) -> tuple[int, str, int]:
    """Write the spilled cloud to the PLY ``out`` (verified, atomically). Cloud normals: in one piece
    through open3d when it has at most ``tile_points`` points or is voxel down-sampled, else slab by
    slab; view normals: the spilled ones, in view order (without importing open3d: seconds). Returns
    (points written, normals, slabs)."""
    mode = options.normals
    if mode == "auto":
        mode = "cloud" if spill.knn is None else "view"
    if options.voxel_size or (mode == "cloud" and spill.count <= tile_points):
        import open3d as o3d

        rec = spill.all()
        P, C = np.ascontiguousarray(rec["xyz"]), rec["rgb"] / 255.0
        O = np.stack(spill.centers)[rec["view"]]
        del rec
        pcd = make_point_cloud(P, C, O, options)
        del P, C, O
        write_verified(out, lambda t: o3d.io.write_point_cloud(t, pcd, write_ascii=False), "fused cloud")
        return len(pcd.points), "cloud", 0
    if mode == "cloud":
        records = _slab_normals(spill, options, tile_points)
        write_verified(out, lambda t: _write_streamed(t, spill.count, records), "fused cloud")
        return spill.count, mode, math.ceil(spill.count / tile_points)

    def write(path: str) -> bool:
        with open(path, "wb") as f:
            f.write(_ply_header(spill.count))
            spill.copy_to(f)
        return True

    write_verified(out, write, "fused cloud")
    return spill.count, mode, 0


# ------------------------------------------------------------------------------------------------
# COLMAP fusion
# ------------------------------------------------------------------------------------------------
@dataclass
class ColmapFuseReport:
    num_views: int = 0
    num_points: int = 0
    output: str = ""
    neighbors: str = ""
    options: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def _graph_model(ws: Workspace, out_dir: Path, nbrs: dict[str, list[str]]) -> int:
    """Copy the workspace model (poses, cameras) to ``out_dir`` with one fake 3D point per neighbour pair.

    COLMAP's fusion takes each image's candidate views from the sparse points the images share; this
    makes those exactly our view graph (symmetrised). Returns the largest neighbour count.
    """
    import pycolmap

    src = pycolmap.Reconstruction(str(ws.sparse_dir))
    name_to_id = {im.name: int(i) for i, im in src.images.items() if im.has_pose}
    pairs = set()
    for n, lst in nbrs.items():
        for m in lst:
            if n in name_to_id and m in name_to_id and n != m:
                pairs.add(tuple(sorted((name_to_id[n], name_to_id[m]))))
    obs: dict[int, int] = {i: 0 for i in name_to_id.values()}
    for a, b in pairs:
        obs[a] += 1
        obs[b] += 1
    rec = pycolmap.Reconstruction()
    centers = {}
    for image_id in sorted(name_to_id.values()):
        im = src.image(image_id)
        cam = src.camera(im.camera_id)
        add_camera_copy(rec, cam)
        pose = im.cam_from_world
        pose = pose() if callable(pose) else pose
        pts2d = pycolmap.Point2DList([pycolmap.Point2D(np.zeros(2)) for _ in range(obs[image_id])])
        new = pycolmap.Image(name=im.name, points2D=pts2d, camera_id=im.camera_id, image_id=image_id)
        rec.add_image_with_trivial_frame(new, pose)
        M = np.asarray(pose.matrix())
        centers[image_id] = -M[:, :3].T @ M[:, 3]
    used = {i: 0 for i in name_to_id.values()}
    for a, b in sorted(pairs):
        track = pycolmap.Track([pycolmap.TrackElement(a, used[a]), pycolmap.TrackElement(b, used[b])])
        used[a] += 1
        used[b] += 1
        rec.add_point3D(0.5 * (centers[a] + centers[b]), track)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out_dir))
    return max(obs.values()) if obs else 0


def _model_has_points(ws: Workspace) -> bool:
    import pycolmap

    return pycolmap.Reconstruction(str(ws.sparse_dir)).num_points3D() > 0


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.symlink(src.resolve(), dst, target_is_directory=True)
    except OSError:
        shutil.copytree(src, dst)


def fuse_colmap(
    ws: Workspace,
    output: Path | None = None,
    options: FuseOptions | None = None,
    *,
    neighbors: str = "views",
    max_normal_error: float | None = None,
    export: bool = True,
    export_options: ExportOptions | None = None,
    num_threads: int = -1,
) -> ColmapFuseReport:
    """Fuse the depth maps with ``pycolmap.stereo_fusion`` (CPU) into a PLY (xyz, normals, rgb).

    Args:
        output: PLY path (default ``WS/fused.ply``); COLMAP also writes ``<output>.vis``.
        options: the built-in fusion's options, mapped to COLMAP's: ``min_num_pixels = min_views + 1``
            (COLMAP counts the reference pixel; its default 5 silently yields nothing on few views),
            ``max_reproj_error``, ``max_depth_error`` (both relative depth), ``min_confidence`` (applied
            when exporting the maps), ``disparity`` (which of each map's disparities is exported, as
            for the built-in fusion). ``voxel_size`` down-samples the result like the built-in fusion.
        neighbors: ``views``: candidate views from ``views.json`` (every other view without it), passed
            to COLMAP through a scratch workspace whose sparse model encodes that graph; ``sparse``:
            COLMAP's own rule (images sharing sparse points) on the workspace itself.
        max_normal_error: COLMAP's normal-consistency threshold in degrees (default
            ``options.max_normal_error``; our normals are estimated
            from the depth maps).
        export: (re)write the COLMAP maps first (with ``options.min_confidence``).
    """
    import pycolmap

    from ..io.export import export_colmap

    options = options or FuseOptions()
    if max_normal_error is None:
        max_normal_error = options.max_normal_error
    ws.require_model()
    if options.min_views < 0:
        raise InputError("--min-views must be >= 0")
    if neighbors not in ("views", "sparse"):
        raise InputError(f"unknown neighbour source {neighbors!r}: views or sparse")
    out = Path(output) if output is not None else ws.fused_path
    if out.suffix.lower() != ".ply":
        raise InputError(f"output {out} must end in .ply")
    eo = export_options or ExportOptions()
    eo = ExportOptions(**{**asdict(eo), "min_confidence": options.min_confidence})
    t0 = time.perf_counter()
    if export:
        names = export_colmap(ws, load_depth_maps(ws, options.disparity == "unrefined"), eo)
    else:
        if not ws.colmap_fusion_cfg_path.is_file():
            raise WorkspaceError(
                f"{ws.colmap_fusion_cfg_path} is missing: run `deepmvs export --format colmap`"
            )
        names = [ln.strip() for ln in ws.colmap_fusion_cfg_path.read_text().splitlines() if ln.strip()]
    if not names:
        raise WorkspaceError(f"no depth map of {ws.depth_dir} matches an image of the sparse model")
    t1 = time.perf_counter()
    check_num = 50
    if neighbors == "views":
        root = ws.colmap_fusion_scratch_dir
        if root.exists():
            shutil.rmtree(root)
        root.mkdir(parents=True)
        check_num = max(1, _graph_model(ws, root / "sparse", neighbor_names(load_views_if_any(ws), names)))
        _link_or_copy(ws.images_dir, root / "images")
        _link_or_copy(ws.stereo_dir, root / "stereo")
    else:
        root = ws.root
        if not _model_has_points(ws):
            raise WorkspaceError(
                f"the sparse model in {ws.sparse_dir} has no 3D points, so COLMAP's fusion would find no "
                "overlapping images; use the views.json neighbours instead (neighbors='views')"
            )
    fo = pycolmap.StereoFusionOptions()
    fo.min_num_pixels = int(options.min_views) + 1
    fo.max_num_pixels = max(int(fo.max_num_pixels), fo.min_num_pixels)
    fo.max_reproj_error = float(options.max_reproj_error)
    fo.max_depth_error = float(options.max_depth_error)
    fo.max_normal_error = float(max_normal_error)
    fo.check_num_images = int(check_num)
    fo.num_threads = int(num_threads)
    log = ws.colmap_log_path("fuse_colmap")
    log.parent.mkdir(parents=True, exist_ok=True)
    from ..sfm.reconstruction import colmap_output_to

    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, suffix=".ply") as tmp:
        try:
            with colmap_output_to(log):
                pycolmap.stereo_fusion(
                    str(tmp),
                    str(root),
                    workspace_format="COLMAP",
                    input_type=eo.input_type,
                    options=fo,
                    output_type="PLY",
                )
        except Exception as exc:
            raise PipelineError(f"COLMAP stereo fusion failed: {exc} (log: {log})") from exc
        vis = Path(str(tmp) + ".vis")
        pcd = _read_ply_points(tmp)
        n = len(pcd.points)
        if n == 0:
            raise PipelineError(
                f"COLMAP's fusion produced no point from {len(names)} depth map(s) (min_num_pixels="
                f"{fo.min_num_pixels}); try a lower --min-views, a larger --max-depth-error / "
                f"--max-reproj-error / max_normal_error, or more views (log: {log})"
            )
        if options.voxel_size:
            import open3d as o3d

            pcd = pcd.voxel_down_sample(options.voxel_size)
            n = len(pcd.points)
            if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
                raise PipelineError(f"open3d could not write {out}")
            vis.unlink(missing_ok=True)
        elif vis.is_file():
            os.replace(vis, str(out) + ".vis")
        check_complete(tmp, out, "fused cloud")
    t2 = time.perf_counter()
    rep = ColmapFuseReport(
        num_views=len(names),
        num_points=n,
        output=str(out),
        neighbors=neighbors,
        options={
            "min_num_pixels": fo.min_num_pixels,
            "max_reproj_error": fo.max_reproj_error,
            "max_depth_error": fo.max_depth_error,
            "max_normal_error": fo.max_normal_error,
            "check_num_images": fo.check_num_images,
            "min_confidence": options.min_confidence,
        },
        timings={"export": t1 - t0, "fusion": t2 - t1},
    )
    ws.write_log(
        "fuse_colmap",
        {**asdict(options), **rep.options, "neighbors": neighbors},
        rep.timings,
        report={"num_points": n, "num_views": len(names), "output": str(out)},
    )
    return rep


def _read_ply_points(path: Path):  # noqa: ANN202 - open3d cloud
    import open3d as o3d

    return o3d.io.read_point_cloud(str(path))
