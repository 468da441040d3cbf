"""Fusion of per-view disparity maps into one point cloud (COLMAP-style multi-view consistency).

For each view (in image-id order) every pixel with a finite depth (disparity > 0) and enough
confidence is back-projected; each other view that the selection lists as a neighbour checks it
(without ``views.json``: every other view, or the ``--fallback-neighbors`` nearest cameras when there
are more): the point projects inside that view in front of it, the relative depth error against that
view's map is <= ``max_depth_error``, and the point that view's map gives there reprojects into the
first view within ``max_reproj_error`` pixels. Points with at least ``min_views`` agreeing other views
are kept, averaged with the agreeing views' points, and the agreeing pixels are marked consumed so
the same surface is not emitted again by a later view.

Memory (``run_fuse``; bounded by ``--max-memory``, not by the number of views): the views are streamed
in image-id order. The maps a view is checked against come through a least-recently-used cache
(:class:`MapCache`) of a quarter of ``max_memory`` (at least two maps; a cached map keeps its disparity
and valid mask, not its confidence). Each view's fused points are appended to an unnamed temporary
file beside the output (76 bytes a point, with its view normal). The consumed-pixel masks of the
views not fused yet are kept in memory as packed bits (H x W / 8 bytes a view: 38 MB for 1,000 views
at 640 x 480) and dropped when their view is fused.

Normals (``--normals``): ``cloud`` estimates them from the ``normals_knn`` nearest fused points, in
one piece when the cloud fits in half of ``max_memory`` (about 300 bytes a point; the PLY is then
exactly what it was when every map was held in memory), else in slabs along its longest axis
(:func:`_slab_normals`: each slab with a margin that holds the neighbours of its points near a face,
so the normals are the whole cloud's up to summation order; the PLY lists the points slab by slab).
``view`` (:func:`view_normals`) takes them from each view's own map as it is fused and streams the
points into the PLY in view order. ``auto``: ``cloud`` when the cloud fits, else ``view``.
``--voxel-size`` down-samples the whole cloud in memory. :func:`fuse_maps` fuses maps already in memory.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import os
import shutil
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from . import console
from .camera import Camera
from .depthmap import CAM_FROM_WORLD, DISPARITY, IMAGE_ID, DepthMap, read_arrays
from .depthmap import load_depth_maps as load_depth_maps  # re-exported (its old home)
from .errors import InputError, PipelineError, WorkspaceError
from .images import try_read_rgb
from .plyfile import check_complete, write_verified
from .select_views import load_views, load_views_if_any, neighbor_names
from .settings import ExportOptions, FuseOptions
from .sparse import add_camera_copy
from .workspace import TMP_MARK, Workspace, atomic_path, locked

SPILL_DTYPE = np.dtype([("xyz", "<f8", (3,)), ("rgb", "<f8", (3,)), ("normal", "<f8", (3,)), ("view", "<i4")])
PLY_DTYPE = np.dtype(
    [(k, "<f8") for k in ("x", "y", "z", "nx", "ny", "nz")] + [(k, "u1") for k in ("red", "green", "blue")]
)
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
            f"--min-confidence, {self.removed_inconsistent} had fewer than --min-views agreeing views; "
            "try a lower --min-views, a larger --max-depth-error / --max-reproj-error, or more views"
        )


def backproject(dm: DepthMap, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) and pixel coordinates (M, 2) of the masked pixels of ``dm``."""
    v, u = np.nonzero(mask)
    uv = np.stack([u, v], -1).astype(np.float64)
    return dm.camera.unproject(uv, 1.0 / dm.disparity[v, u].astype(np.float64)), uv


def _lookup(other: DepthMap, Xw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Project world points into ``other``: (indices of the points in front of it whose nearest pixel
    is inside its map, that pixel's column and row, every point's depth in ``other``)."""
    uv, z = other.camera.project(Xw)
    h, w = other.disparity.shape
    with np.errstate(invalid="ignore"):
        uj, vj = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    idx = np.nonzero((z > 0) & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h))[0]
    return idx, uj[idx].astype(np.int64), vj[idx].astype(np.int64), z


def depth_disagreement(dm: DepthMap, others: list[DepthMap]) -> np.ndarray:
    """Per pixel of ``dm``: the smallest relative depth difference |z - z_other| / z_other over the
    ``others`` that see it (the pixel's 3D point projected into each other map, nearest pixel); inf
    where no other map sees it or none answers there. A left-right / multi-view consistency measure:
    matching errors rarely agree across views."""
    H, W = dm.disparity.shape
    best = np.full(H * W, np.inf)
    valid = np.isfinite(dm.disparity) & (dm.disparity > 0)
    if not valid.any():
        return best.reshape(H, W)
    Xw, _ = backproject(dm, valid)
    flat = np.flatnonzero(valid)
    for other in others:
        idx, uj, vj, z = _lookup(other, Xw)
        d_other = other.disparity[vj, uj].astype(np.float64)
        answered = np.isfinite(d_other) & (d_other > 0)
        idx, d_other = idx[answered], d_other[answered]
        rel = np.abs(z[idx] * d_other - 1.0)  # |z - 1/d| / (1/d)
        best[flat[idx]] = np.minimum(best[flat[idx]], rel)
    return best.reshape(H, W)


def _agreeing(
    Xw: np.ndarray,
    uv_i: np.ndarray,
    cam_i: Camera,
    other: DepthMap,
    valid_other: np.ndarray,
    opts: FuseOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points ``other`` confirms: (their indices in ``Xw`` (ascending), other's points there, the
    pixel rows and columns of other's map they came from)."""
    idx, uj, vj, z = _lookup(other, Xw)
    flat = vj * other.disparity.shape[1] + uj
    good = valid_other.ravel()[flat]
    idx, uj, vj, flat = idx[good], uj[good], vj[good], flat[good]
    z_map = 1.0 / other.disparity.ravel()[flat].astype(np.float64)
    depth_ok = np.abs(z[idx] - z_map) <= opts.max_depth_error * z_map
    idx, uj, vj, z_map = idx[depth_ok], uj[depth_ok], vj[depth_ok], z_map[depth_ok]
    Xo = other.camera.unproject(np.stack([uj, vj], -1), z_map)
    back, zb = cam_i.project(Xo)
    err = np.linalg.norm(back - uv_i[idx], axis=1)
    ok = (zb > 0) & (err <= opts.max_reproj_error)
    return idx[ok], Xo[ok], vj[ok], uj[ok]


def _check_view(
    Xw: np.ndarray,
    uv_i: np.ndarray,
    cam_i: Camera,
    other: DepthMap,
    valid_other: np.ndarray,
    opts: FuseOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which points ``other`` confirms. Returns (agree mask, other's points, their pixel rows, cols)."""
    idx, Xo, rows_o, cols_o = _agreeing(Xw, uv_i, cam_i, other, valid_other, opts)
    agree = np.zeros(len(Xw), dtype=bool)
    agree[idx] = True
    pts = np.zeros_like(Xw)
    pts[idx] = Xo
    rows = np.full(len(Xw), -1, np.int64)
    cols = np.full(len(Xw), -1, np.int64)
    rows[idx], cols[idx] = rows_o, cols_o
    return agree, pts, rows, cols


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
    its valid mask: finite depth and confidence >= ``min_confidence``)."""

    def __init__(self, ws: Workspace, names: dict[int, str], min_confidence: float, capacity: float) -> None:
        self._ws, self._names, self._min_confidence = ws, names, min_confidence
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

    def get(self, image_id: int) -> tuple[DepthMap, np.ndarray]:
        hit = self._held.get(image_id)
        if hit is not None:
            self._held.move_to_end(image_id)
            return hit
        dm = DepthMap.load(self._ws.depth_path(self._names[image_id]))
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


def _colors_at(ws: Workspace, dm: DepthMap, uv: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] of the pixels ``uv`` (M, 2) of ``dm``'s image (0.5 grey when unreadable)."""
    img = try_read_rgb(ws.image_path(dm.name), (dm.disparity.shape[1], dm.disparity.shape[0]))
    if img is None:
        return np.full((len(uv), 3), 0.5)
    return img[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64) / 255.0


def _smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """Unit eigenvectors of the smallest eigenvalue of symmetric 3 x 3 matrices given as (M, 6) rows
    (xx, yy, zz, xy, xz, yz), in closed form; zeros where the matrix has no single smallest direction."""
    a, b, c, d, e, f = cov.T
    q = (a + b + c) / 3
    p1 = d * d + e * e + f * f
    p = np.sqrt(((a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * p1) / 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        ba, bb, bc, bd, be, bf = ((a - q) / p, (b - q) / p, (c - q) / p, d / p, e / p, f / p)
        det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
        phi = np.arccos(np.clip(det / 2, -1, 1)) / 3
        lam = q + 2 * p * np.cos(phi + 2 * np.pi / 3)  # the smallest eigenvalue
    r0 = np.stack([a - lam, d, e], -1)
    r1 = np.stack([d, b - lam, f], -1)
    r2 = np.stack([e, f, c - lam], -1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], 1)  # (M, 3, 3)
    norms = np.linalg.norm(cands, axis=2)
    best = np.argmax(norms, axis=1)
    rows = np.arange(len(cov))
    n, size = cands[rows, best], norms[rows, best]
    ok = np.isfinite(size) & (size > 0) & (p > 0)
    n[ok] /= size[ok, None]
    n[~ok] = 0.0
    return n


def view_normals(
    dm: DepthMap,
    valid: np.ndarray,
    uv: np.ndarray,
    knn: int,
    points: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Normals (M, 3) at the pixels ``uv`` of ``dm`` from its own map: the direction of least spread of
    the map's points at the ``valid`` pixels (fusion passes those that passed the consistency check) in
    a window of about ``knn`` pixels around each (PCA, as a k-nearest-neighbour estimate does on a
    cloud), oriented towards the camera; the viewing ray where the window holds fewer than three
    points or no single direction of least spread. ``points``: (a mask that holds ``valid``, the world
    points of its pixels) when they are at hand."""
    import cv2

    side = max(3, 2 * round((math.sqrt(max(knn, 1)) - 1) / 2) + 1)
    H, W = valid.shape
    X = np.zeros((H, W, 3))
    if points is None:
        points = (valid, backproject(dm, valid)[0])
    X[points[0]] = points[1] - dm.camera.center  # relative to the camera: small numbers
    X[~valid] = 0.0
    m = valid.astype(np.float64)

    def box(img: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(img, -1, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)

    cols, rows = uv[:, 0].astype(int), uv[:, 1].astype(int)
    n = box(m)[rows, cols]
    s = box(X)[rows, cols]  # (M, 3)
    pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    cov = np.stack([box(X[..., i] * X[..., j])[rows, cols] for i, j in pairs], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = s / n[:, None]
        cov = cov / n[:, None] - np.stack([mean[:, i] * mean[:, j] for i, j in pairs], -1)
    normals = _smallest_eigenvectors(cov)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(dm.camera.K).T @ dm.camera.R  # world, away from camera
    bad = (n < 3) | ~np.any(normals, axis=1)
    normals[bad] = -rays[bad] / np.linalg.norm(rays[bad], axis=1, keepdims=True)
    flip = np.sum(normals * rays, axis=1) > 0  # towards the camera
    normals[flip] *= -1
    return normals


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


def _fuse_views(
    ws: Workspace,
    order: list[int],
    nbrs: dict[int, list[int]],
    get: Callable[[int], tuple[DepthMap, np.ndarray]],
    options: FuseOptions,
    emit: Callable[[DepthMap, np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, ...]], None],
    batch: Callable[[tuple[DepthMap, np.ndarray]], int],
) -> FuseReport:
    """The fusion loop: the views ``order``, their maps from ``get`` (map, valid mask), each view's fused
    points to ``emit(map, their pixels, points, colours, (valid mask, the valid pixels' points, the
    consistent pixels: fused by then))``; at most ``batch(entry of the view)`` neighbour maps are held
    at a time."""
    if options.min_views < 0:
        raise InputError("--min-views must be >= 0")
    rep = FuseReport(num_views=len(order))
    done: set[int] = set()
    consumed: dict[int, np.ndarray] = {}  # packed bits of the maps not fused yet
    threads = options.threads or os.cpu_count() or 1
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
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
                Xall, uv_all = backproject(dm, valid)  # every valid pixel, for the normals too
                fresh = ~used[valid]
                Xw, uv = Xall[fresh], uv_all[fresh]
                count = np.zeros(len(Xw), np.int64)
                acc = Xw.copy()
                hits = []  # (map id, its pixel count, indices of the agreeing points, their pixels there)
                ids, step = nbrs[i], max(1, batch(entry))
                for b in range(0, len(ids), step):
                    part = [(j, get(j)) for j in ids[b : b + step]]

                    def check(item: tuple[int, tuple[DepthMap, np.ndarray]]) -> tuple[np.ndarray, ...]:
                        return _agreeing(Xw, uv, dm.camera, item[1][0], item[1][1], options)  # noqa: B023

                    found = pool.map(check, part) if pool is not None and len(part) > 1 else map(check, part)
                    for (j, (other, _)), (idx, pts, rows, cols) in zip(part, found, strict=True):
                        count[idx] += 1
                        acc[idx] += pts
                        if j not in done:
                            w = other.disparity.shape[1]
                            hits.append((j, other.disparity.size, idx, (rows * w + cols).astype(np.int32)))
                    del part
                keep = count >= options.min_views
                rep.removed_inconsistent += int(len(keep) - np.count_nonzero(keep))
                for j, n, idx, flat in hits:
                    sel = keep[idx]
                    if sel.any():
                        mask = _unpacked(consumed.get(j), n)
                        mask[flat[sel]] = True
                        consumed[j] = np.packbits(mask)
                del hits
                uv = uv[keep]
                consistent = valid & used  # the pixels fused before, and those fused now
                consistent[uv[:, 1].astype(int), uv[:, 0].astype(int)] = True
                emit(
                    dm,
                    uv,
                    acc[keep] / (count[keep, None] + 1),
                    _colors_at(ws, dm, uv),
                    (valid, Xall, consistent),
                )
                prog.advance(task)
    finally:
        if pool is not None:
            pool.shutdown()
    return rep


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

    def emit(dm: DepthMap, uv: np.ndarray, P: np.ndarray, C: np.ndarray, _: tuple[np.ndarray, ...]) -> None:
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
    """Fused points appended to an unnamed temporary file in ``directory`` (it disappears when closed,
    also when the process is killed); read back with plain reads, so the cloud never counts towards
    the resident memory as a mapped file would."""

    def __init__(self, directory: Path, knn: int | None) -> None:
        self.knn = knn  # view normals with this window (None: none, the cloud's are estimated later)
        self.file: BinaryIO = tempfile.TemporaryFile(prefix=TMP_MARK + "fuse.", dir=directory)  # noqa: SIM115
        self.count = 0
        self.centers: list[np.ndarray] = []  # camera centre of each view that emitted points
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def add(
        self, dm: DepthMap, uv: np.ndarray, P: np.ndarray, C: np.ndarray, pixels: tuple[np.ndarray, ...]
    ) -> None:
        if not len(P):
            return
        rec = np.empty(len(P), SPILL_DTYPE)
        rec["xyz"], rec["rgb"], rec["view"] = P, C, len(self.centers)
        rec["normal"] = 0.0 if self.knn is None else view_normals(dm, pixels[2], uv, self.knn, pixels[:2])
        self.centers.append(dm.camera.center)
        self.file.write(rec.tobytes())
        self.count += len(P)
        self.lo = np.minimum(self.lo, P.min(0))
        self.hi = np.maximum(self.hi, P.max(0))

    def blocks(self, size: int = _BLOCK) -> Iterator[np.ndarray]:
        self.file.flush()
        fd, item = self.file.fileno(), SPILL_DTYPE.itemsize
        for start in range(0, self.count, size):
            n = min(size, self.count - start)
            yield np.frombuffer(os.pread(fd, n * item, start * item), SPILL_DTYPE)

    def all(self) -> np.ndarray:
        return np.concatenate(list(self.blocks())) if self.count else np.zeros(0, SPILL_DTYPE)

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


def _ply_records(rec: np.ndarray, normals: np.ndarray) -> np.ndarray:
    out = np.empty(len(rec), PLY_DTYPE)
    for a, key in enumerate("xyz"):
        out[key] = rec["xyz"][:, a]
        out["n" + key] = normals[:, a]
    rgb = _color_bytes(rec["rgb"])
    for a, key in enumerate(("red", "green", "blue")):
        out[key] = rgb[:, a]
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
            f.write(rec.tobytes())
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
    cache = MapCache(ws, {e.image_id: e.name for e in entries}, options.min_confidence, budget / 4)
    nbrs = _neighbor_ids(ws, entries, options.fallback_neighbors)
    t1 = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    tile_points = max(1, int(budget / 2 / NORMALS_BYTES_PER_POINT))
    # view normals cost a pass per view: skip them when even a cloud of every pixel of every map (the
    # first map's size times the maps) gets the cloud's normals in one piece
    h, w = read_arrays(ws.depth_path(entries[0].name), (DISPARITY,))[DISPARITY].shape
    small = options.normals == "auto" and len(entries) * h * w <= tile_points
    spill = _Spill(out.parent, None if options.normals == "cloud" or small else options.normals_knn)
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
    slab; view normals: the spilled ones, in view order. Returns (points written, normals, slabs)."""
    import open3d as o3d

    mode = options.normals
    if mode == "auto":  # without spilled view normals (maps larger than the first): the cloud's, in slabs
        mode = "cloud" if spill.count <= tile_points or spill.knn is None else "view"
    if options.voxel_size or (mode == "cloud" and spill.count <= tile_points):
        rec = spill.all()
        P, C = np.ascontiguousarray(rec["xyz"]), np.ascontiguousarray(rec["rgb"])
        O = np.stack(spill.centers)[rec["view"]]
        del rec
        pcd = make_point_cloud(P, C, O, options)
        del P, C, O
        write_verified(out, lambda t: o3d.io.write_point_cloud(t, pcd, write_ascii=False), "fused cloud")
        return len(pcd.points), "cloud", 0
    if mode == "cloud":
        records = _slab_normals(spill, options, tile_points)
        slabs = math.ceil(spill.count / tile_points)
    else:
        records = (_ply_records(rec, rec["normal"]) for rec in spill.blocks())
        slabs = 0
    write_verified(out, lambda t: _write_streamed(t, spill.count, records), "fused cloud")
    return spill.count, mode, slabs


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
            when exporting the maps). ``voxel_size`` down-samples the result like the built-in fusion.
        neighbors: ``views``: candidate views from ``views.json`` (every other view without it), passed
            to COLMAP through a scratch workspace whose sparse model encodes that graph; ``sparse``:
            COLMAP's own rule (images sharing sparse points) on the workspace itself.
        max_normal_error: COLMAP's normal-consistency threshold in degrees (default
            ``options.max_normal_error``; our normals are estimated
            from the depth maps).
        export: (re)write the COLMAP maps first (with ``options.min_confidence``).
    """
    import pycolmap

    from .export import export_colmap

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
        names = export_colmap(ws, load_depth_maps(ws), eo)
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
    from .sfm import colmap_output_to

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
