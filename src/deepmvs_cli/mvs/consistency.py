"""Multi-view agreement of depth maps: the neighbour test shared with fusion and the consistency pass of
``depth`` (multi-view agreement folded into each map's confidence)."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass

import numpy as np
import torch

from ..core.camera import Camera
from ..core.devices import single_threaded_blas
from ..core.settings import DepthOptions, FuseOptions
from ..core.workspace import Workspace
from ..io.depthmap import (
    CONFIDENCE,
    CONFIDENCE_PHOTOMETRIC,
    DISAGREEMENT,
    META,
    DepthMap,
    meta_of,
    read_arrays,
    write_arrays,
)
from ..io.views import load_views
from .refine.crf import contiguous_chunks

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


def map_pixels(dm: DepthMap, flat: np.ndarray) -> np.ndarray:
    """(4, M) float32 rows u, v, d, 1 of the pixels ``flat`` (indices into the raveled map) of ``dm``."""
    w = dm.disparity.shape[1]
    pts = np.empty((4, len(flat)), np.float32)
    v, u = np.divmod(flat, w)
    pts[0], pts[1], pts[2], pts[3] = u, v, dm.disparity.ravel()[flat], 1.0
    return pts


def pixel_rays(cam: Camera, Kinv: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) ``R^T K^-1``: the world direction of a pixel (u, v, 1) of ``cam`` at depth 1 (``Kinv``: the
    inverse of ``cam.K`` when at hand)."""
    return cam.R.T @ (np.linalg.inv(cam.K) if Kinv is None else Kinv)


def world_points(
    rays: np.ndarray, center: np.ndarray, u: np.ndarray, v: np.ndarray, d: np.ndarray
) -> np.ndarray:
    """(3, M) float64 world points of the pixels (u, v) at disparities ``d`` of the camera with ``rays``
    (:func:`pixel_rays`) and ``center``."""
    z = 1.0 / d.astype(np.float64)
    uvz = np.empty((3, len(z)))
    np.multiply(u, z, out=uvz[0])
    np.multiply(v, z, out=uvz[1])
    uvz[2] = z
    out = rays @ uvz
    out += center[:, None]
    return out


@dataclass(frozen=True)
class NeighbourMap:
    """A map that checks the points of a view: its arrays and the view's pixel matrices both ways."""

    to_j: np.ndarray  # (3, 4) float32: _pixel_matrix(its camera, the view's)
    to_i: np.ndarray  # (3, 4) float32: _pixel_matrix(the view's camera, its)
    rays: np.ndarray  # (3, 3) its pixel_rays
    center: np.ndarray  # (3,) its camera centre
    disparity: np.ndarray  # (H, W) float32
    valid: np.ndarray  # (H, W) uint8: 1 where valid

    @classmethod
    def of(
        cls, cam_i: Camera, other: DepthMap, valid: np.ndarray, Kinv_i: np.ndarray | None = None
    ) -> NeighbourMap:
        Kinv_j = np.linalg.inv(other.camera.K)
        return cls(
            _pixel_matrix(other.camera, cam_i, Kinv_i).astype(np.float32),
            _pixel_matrix(cam_i, other.camera, Kinv_j).astype(np.float32),
            pixel_rays(other.camera, Kinv_j),
            other.camera.center,
            np.ascontiguousarray(other.disparity, np.float32),
            np.ascontiguousarray(valid).view(np.uint8),
        )


def agreeing_points(
    pts: np.ndarray, ed: np.ndarray, nb: NeighbourMap, opts: FuseOptions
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
    pts = map_pixels(dm, flat)
    mats = [
        (_pixel_matrix(o.camera, dm.camera).astype(np.float32), o.disparity.astype(np.float32))
        for o in others
    ]
    with single_threaded_blas():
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


def at_swept_pose(dm: DepthMap, swept: dict[str, np.ndarray] | None) -> DepthMap:
    """A neighbour's map at the pose the view was swept against it with (``depth --pose-check`` may
    have corrected it: ``swept`` maps its name to that ``cam_from_world``, :func:`posecheck.swept_poses`),
    else as it is; the fusion and the consistency pass compare the views this way."""
    if not swept or dm.name not in swept:
        return dm
    c = dm.camera
    return dataclasses.replace(dm, camera=Camera(c.K, swept[dm.name], c.width, c.height))


CONSISTENCY_SCALE = 0.05  # relative depth disagreement at which the confidence falls to 1/e


CONSISTENCY_CHUNK = 25  # views per Ray task of the consistency pass (each task reads a map once)
CONSISTENCY_MIN_PER_THREAD = 4  # fewer views than this per thread: one thread (the pool costs more)


def consistency_plan(ws: Workspace, names: list[str], num_neighbors: int) -> list[tuple[str, list[str]]]:
    """The maps whose confidence :func:`update_consistency` rewrites for ``names``: each (view, its
    first ``num_neighbors`` neighbours that have maps), for the views of ``names`` and the views that
    have one of them as a neighbour; maps without any neighbour map are left out. Sorted by name."""
    views = load_views(ws)
    nbrs = {e.name: e.neighbor_names(num_neighbors) for e in views}
    touched = set(names) | {n for n, nb in nbrs.items() if set(nb) & set(names)}
    plan = []
    for name in sorted(touched):
        others = [n for n in nbrs.get(name, []) if ws.depth_path(n).exists()]
        if ws.depth_path(name).exists() and others:
            plan.append((name, others))
    return plan


def apply_consistency(ws: Workspace, plan: list[tuple[str, list[str]]]) -> list[str]:
    """Fold the consistency into the maps of ``plan`` (:func:`consistency_plan`), each map read once
    however many of the views have it as a neighbour. Each view's update depends only on the
    disparities (which it never changes), so parts of a plan may run in parallel (the Ray path).
    Returns the names updated."""
    from .posecheck import swept_poses

    maps: dict[str, DepthMap] = {}

    def load(n: str) -> DepthMap:
        if n not in maps:
            maps[n] = DepthMap.load(ws.depth_path(n))
        return maps[n]

    done = []
    for name, others in plan:
        path = ws.depth_path(name)
        arrays = read_arrays(path)
        fixed = swept_poses(meta_of(arrays).get("pose_check", {}))
        # a neighbour swept with a corrected pose is compared at that pose (its map's camera is the given one)
        rel = depth_disagreement(load(name), [at_swept_pose(load(n), fixed) for n in others])
        photo = arrays.get(CONFIDENCE_PHOTOMETRIC, arrays[CONFIDENCE]).astype(np.float32)
        arrays[CONFIDENCE_PHOTOMETRIC] = photo
        arrays[CONFIDENCE] = (photo * np.exp(-rel / CONSISTENCY_SCALE)).astype(np.float32)
        arrays[DISAGREEMENT] = rel.astype(np.float32)
        meta = meta_of(arrays)
        meta["consistency_with"] = others
        arrays[META] = np.str_(json.dumps(meta))
        write_arrays(path, arrays)
        done.append(name)
    return done


def update_consistency(
    ws: Workspace, names: list[str], num_neighbors: int, options: DepthOptions | None = None
) -> list[str]:
    """Fold multi-view consistency into the confidence of the maps of ``names`` and of the maps that
    have one of them as a neighbour: confidence = photometric confidence x exp(-disagreement / 0.05),
    the disagreement being :func:`depth_disagreement` against the view's first
    ``num_neighbors`` neighbours that have maps. The photometric confidence is kept as
    ``confidence_photometric`` (so this is idempotent) and the disagreement as ``disagreement``.
    Maps without any neighbour map keep their confidence. Returns the names updated. With
    ``options.ray`` the views are split into contiguous chunks run as Ray tasks (the same result).

    On the DeMoN dev samples this halves the gap to an honest confidence: the most confident half of
    the pixels has 0.66x the abs_rel of all pixels, against 0.86x for the CRF marginal alone.
    """
    plan = consistency_plan(ws, names, num_neighbors)
    fn = functools.partial(apply_consistency, ws)
    if options is None or not options.ray or len(plan) < 2:
        # the per-view work is numpy / OpenCV that releases the GIL: contiguous halves on two threads
        # where depth computes two views at once (each half reads the maps it needs; the same result)
        jobs = 1 if options is None else (options.jobs or (2 if torch.get_num_threads() >= 2 else 1))
        if jobs < 2 or len(plan) < 2 * CONSISTENCY_MIN_PER_THREAD:
            return fn(plan)
        from concurrent.futures import ThreadPoolExecutor

        parts = [plan[r.start : r.stop] for r in contiguous_chunks(len(plan), min(jobs, 2))]
        with ThreadPoolExecutor(len(parts)) as pool:
            return sorted(n for part in pool.map(fn, parts) for n in part)
    from .distributed import map_on_ray

    n = min(len(plan), max(2, math.ceil(len(plan) / CONSISTENCY_CHUNK)))
    chunks = [plan[r.start : r.stop] for r in contiguous_chunks(len(plan), n)]
    done: list[str] = []
    for part in map_on_ray(fn, chunks, options.ray, options.ray_cpus, 0.0, "consistency"):
        done += part
    return sorted(done)
