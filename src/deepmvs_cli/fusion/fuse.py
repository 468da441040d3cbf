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
(:func:`slab_normals`: each slab with a margin that holds the neighbours of its points near a face,
so the normals are the whole cloud's up to summation order; the PLY lists the points slab by slab).
``view`` (:func:`view_normals`) takes them from each view's own map as it is fused (in row bands, on
the threads, while the next view is checked); the PLY is then its header and the spill file.
``auto`` (the default): ``view``. ``--voxel-size`` down-samples the whole cloud in memory and
estimates its normals there, whatever ``--normals``. :func:`fuse_maps` fuses maps already in memory.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core import console
from ..core.devices import single_threaded_blas
from ..core.errors import InputError, PipelineError
from ..core.images import try_read_rgb
from ..core.settings import FuseOptions
from ..core.workspace import Workspace, locked
from ..io.depthmap import DepthMap
from ..io.ply import write_verified
from ..io.views import load_views
from .cache import MapCache, MapEntry, scan_depth_maps
from .checks import check_view, unpacked
from .colmap_backend import fuse_colmap
from .normals import row_bands, slab_normals, view_normals
from .spill import Spill, ply_header, write_streamed

NORMALS_BYTES_PER_POINT = 300  # peak of estimate_normals + the arrays around it (measured: 264)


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
        with console.progress() as prog, single_threaded_blas():
            task = prog.add_task("fuse", total=len(order))
            for i in order:
                entry = get(i)
                dm, valid = entry
                finite = dm.disparity > 0
                used = unpacked(consumed.pop(i, None), finite.size).reshape(finite.shape)
                done.add(i)
                rep.candidates += finite.size
                rep.removed_no_depth += int(finite.size - np.count_nonzero(finite))
                rep.removed_low_confidence += int(np.count_nonzero(finite & ~valid))
                rep.removed_consumed += int(np.count_nonzero(valid & used))
                fresh = np.flatnonzero(valid & ~used)
                count, acc, hits, seen_through = check_view(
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
                    normals = [submit(view_normals, dm, consistent, pix[s], knn) for s in row_bands(pix, dm)]
                pending.append((dm, P, colours, normals))
                marks: dict[int, tuple[int, list[np.ndarray]]] = {}
                for j, size, idx, flat in hits:
                    marks.setdefault(j, (size, []))[1].append(flat[keep[idx]])
                for j, (size, parts) in marks.items():
                    flat = np.concatenate(parts)
                    if len(flat):
                        mask = unpacked(consumed.get(j), size)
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
        listed = [e.name for e in load_views(ws)]
        if ws.has_model():
            from ..io.colmap_model import read_model

            unlisted = sorted({v.name for v in read_model(ws.sparse_dir).views} - set(listed))
            if unlisted:
                shown = ", ".join(unlisted[:5]) + (
                    f" and {len(unlisted) - 5} more" if len(unlisted) > 5 else ""
                )
                console.warn(
                    f"{len(unlisted)} registered view(s) are not in {ws.views_path} ({shown}): they have no "
                    f"neighbours; `deepmvs select -w {ws.root}` lists every view"
                )
        missing = [n for n in listed if n not in have]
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
    spill = Spill(out.parent, None if options.normals == "cloud" else options.normals_knn)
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
    rep.output = str(out.resolve())
    rep.timings = {"load": t1 - t0, "fuse": t2 - t1, "normals_write": t3 - t2}
    ws.write_log(
        "fuse",
        asdict(options),
        rep.timings,
        output=rep.output,  # absolute: `deepmvs report` shows this cloud, wherever -o put it
        report={k: v for k, v in asdict(rep).items() if k != "timings"},
    )
    return rep


def _write_cloud(out: Path, spill: Spill, options: FuseOptions, tile_points: int) -> tuple[int, str, int]:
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
        records = slab_normals(spill, options, tile_points)
        write_verified(out, lambda t: write_streamed(t, spill.count, records), "fused cloud")
        return spill.count, mode, math.ceil(spill.count / tile_points)

    def write(path: str) -> bool:
        with open(path, "wb") as f:
            f.write(ply_header(spill.count))
            spill.copy_to(f)
        return True

    write_verified(out, write, "fused cloud")
    return spill.count, mode, 0
