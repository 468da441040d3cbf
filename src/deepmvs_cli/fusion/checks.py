"""The own backend's per-view checks: each of a view's points against its neighbours' maps (depth and
reprojection agreement, free space), in spans of points on threads, in a fixed order."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..core.camera import Camera
from ..core.settings import FuseOptions
from ..io.depthmap import DepthMap
from ..mvs.consistency import (
    SPAN,
    NeighbourMap,
    agreeing_points,
    at_swept_pose,
    map_pixels,
    pixel_rays,
    world_points,
)


def unpacked(packed: np.ndarray | None, n: int) -> np.ndarray:
    return np.zeros(n, bool) if packed is None else np.unpackbits(packed, count=n).view(bool)


def _spans(n: int) -> list[tuple[int, int]]:
    return [(lo, min(lo + SPAN, n)) for lo in range(0, n, SPAN)]


def _check_span(
    cam: Camera,
    Kinv: np.ndarray,
    pts: np.ndarray,
    ed: np.ndarray,
    span: tuple[int, int],
    part: list[tuple[int, NeighbourMap, bool]],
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
        a[:] = world_points(pixel_rays(cam, Kinv), cam.center, p[0], p[1], p[2])
    out = []
    for j, nb, wanted in part:
        idx, uj, vj, dj, through = agreeing_points(p, e, nb, opts)
        if through is not None:
            seen_through[lo:hi] += through
        X = world_points(nb.rays, nb.center, uj, vj, dj)
        for k in range(3):  # each index once: adds X exactly, faster than a[k][idx] += X[k]
            a[k] += np.bincount(idx, X[k], hi - lo)
        c += np.bincount(idx, minlength=hi - lo).astype(c.dtype)
        if wanted:
            flat = vj.astype(np.int32) * np.int32(nb.disparity.shape[1]) + uj.astype(np.int32)
            out.append((j, (idx + lo).astype(np.int32), flat))
    return out


def _as_swept(
    entry: tuple[DepthMap, np.ndarray], swept: dict[str, np.ndarray] | None
) -> tuple[DepthMap, np.ndarray]:
    """:func:`at_swept_pose` of a :class:`MapCache` entry (map, valid mask)."""
    return at_swept_pose(entry[0], swept), entry[1]


def check_view(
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
    pts = map_pixels(dm, fresh)
    ed = np.float32(options.max_depth_error) * pts[2]
    acc = np.empty((3, len(fresh)))
    count = np.zeros(len(fresh), np.int32)
    seen_through = np.zeros(len(fresh), np.int32)
    spans = _spans(len(fresh))
    hits = []
    Kinv = np.linalg.inv(dm.camera.K)
    for b in range(0, max(len(ids), 1), step):
        part = [
            (j, NeighbourMap.of(dm.camera, *_as_swept(get(j), swept), Kinv), j not in done)
            for j in ids[b : b + step]
        ]
        sizes = {j: nb.valid.size for j, nb, _ in part}

        def check(
            span: tuple[int, int], part: list[tuple[int, NeighbourMap, bool]] = part, init: bool = b == 0
        ) -> list:
            return _check_span(dm.camera, Kinv, pts, ed, span, part, acc, count, seen_through, options, init)

        found = pool.map(check, spans) if pool is not None and len(spans) > 1 else map(check, spans)
        hits += [(j, sizes[j], idx, flat) for span_hits in found for j, idx, flat in span_hits]
    return count, acc, hits, seen_through
