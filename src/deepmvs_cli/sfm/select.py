"""Neighbour and disparity-range selection (REFERENCE sections 1.2-1.3) -> ``views.json``.

Neighbours are ranked by the number of sparse points they share with the reference (none-sharing
views dropped, at most ``max_neighbors``, no triangulation-angle filtering). Where the sparse points
are too few to rank (fewer than ``min_shared`` shared points with every other view), a pose-based rule
ranks the views by viewing-direction overlap instead, and ``views.json`` records which rule was used.
The maximum disparity is the ``quantile`` of the reference's sparse-point disparities (1 / z, points
in front of the camera) times ``stretch``; the minimum is always 0.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import numpy as np

from ..core import console
from ..core.camera import Camera
from ..core.errors import InputError, WorkspaceError
from ..core.settings import SelectOptions
from ..core.workspace import Workspace, locked, write_json
from ..io.colmap_model import SparseModel, View, read_model
from ..io.views import VIEWS_FORMAT


def max_disparity_from_depths(
    z: np.ndarray, quantile: float = 0.99, stretch: float = 1.333333
) -> float | None:
    """The range rule on point depths ``z`` in the reference camera: ``quantile`` of 1 / z (points in
    front) times ``stretch``; None when no point is in front. Training uses the same rule
    (:mod:`deepmvs_cli.learning.sources`)."""
    z = np.asarray(z, np.float64)
    z = z[z > 1e-9]
    if len(z) == 0:
        return None
    return float(np.quantile(1.0 / z, quantile) * stretch)


# Fallback range when a view has too few sparse points: nothing nearer than this many baselines (median
# distance to the neighbours used). On the DeMoN dev pairs the 5th-percentile GT depth is 1.5 to 33
# baselines, so 1 covers them all (at the cost of planes when the scene is far; --two-pass-range narrows).
FALLBACK_MIN_DEPTH_BASELINES = 1.0


def max_disparity_from_baseline(ref: Camera, neighbors: list[Camera]) -> float | None:
    """The pose rule's range: 1 / (FALLBACK_MIN_DEPTH_BASELINES x the median distance from the
    reference's centre to the neighbours' centres); None when all centres coincide."""
    if not neighbors:
        return None
    b = float(np.median([np.linalg.norm(c.center - ref.center) for c in neighbors]))
    if not np.isfinite(b) or b <= 1e-12:
        return None
    return 1.0 / (FALLBACK_MIN_DEPTH_BASELINES * b)


def max_disparity_from_points(
    view: View, points: np.ndarray, quantile: float = 0.99, stretch: float = 1.333333
) -> tuple[float | None, int]:
    """(max disparity or None, number of points used) from the view's sparse points in front of it."""
    z = view.camera.to_cam(points)[:, 2] if len(points) else np.zeros(0)
    return max_disparity_from_depths(z, quantile, stretch), int((z > 1e-9).sum())


def rank_by_shared_points(ref: View, others: list[View]) -> list[tuple[View, int]]:
    """Other views sharing at least one sparse point with ``ref``, most shared first (ties: by id)."""
    return SharedPoints([ref, *others]).ranked(ref)


class SharedPoints:
    """How many sparse points each pair of views shares, from one inverted index (point -> the views
    that observe it): ranking a view costs its observations, not the number of views, so selecting
    neighbours for N views grows with the observations (linearly in N), not as N^2 set intersections."""

    def __init__(self, views: list[View]) -> None:
        self.views = views
        self.index = {v.image_id: i for i, v in enumerate(views)}
        self.image_ids = np.array([v.image_id for v in views], np.int64)
        ids = [np.asarray(v.point3D_ids, np.int64) for v in views]
        pts = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        owner = np.repeat(np.arange(len(views)), [len(a) for a in ids])
        order = np.argsort(pts, kind="stable")
        self.pts, self.owner = pts[order], owner[order]

    def counts(self, ref: View) -> np.ndarray:
        """Points ``ref`` shares with each view (in the order given; 0 for itself)."""
        p = np.asarray(ref.point3D_ids, np.int64)
        counts = np.zeros(len(self.views), np.int64)
        if len(p):
            lo = np.searchsorted(self.pts, p, side="left")
            n = np.searchsorted(self.pts, p, side="right") - lo
            start = np.repeat(lo - (np.cumsum(n) - n), n)  # rows of the index entries of ref's points
            counts = np.bincount(self.owner[start + np.arange(int(n.sum()))], minlength=len(self.views))
        counts[self.index[ref.image_id]] = 0
        return counts

    def ranked(
        self, ref: View, limit: int | None = None, counts: np.ndarray | None = None
    ) -> list[tuple[View, int]]:
        """Views sharing points with ``ref``, most first (ties: by id); the first ``limit`` only
        (``counts``: :meth:`counts` of ``ref`` when the caller has them already)."""
        counts = self.counts(ref) if counts is None else counts
        nz = np.flatnonzero(counts)
        order = nz[np.lexsort((self.image_ids[nz], -counts[nz]))][:limit]
        return [(self.views[j], int(counts[j])) for j in order]


def rank_by_viewing_direction(
    ref: View, others: list[View], scene_depth: float | None
) -> list[tuple[View, float]]:
    """Pose rule: views whose optical axis is within 90 deg of the reference's and which see a point
    of the reference's optical axis (inside their image, in front of them), ranked by the cosine of
    the angle between the axes (ties: by id).

    The point is taken at ``scene_depth`` when it is known (median sparse-point depth); otherwise at
    depths from 0.5 to 16 times the median distance to the other cameras, any of which may qualify.
    """
    d_ref = ref.camera.viewing_direction
    if scene_depth and scene_depth > 0:
        depths = np.array([scene_depth])
    else:
        base = (
            np.median([np.linalg.norm(v.camera.center - ref.camera.center) for v in others])
            if others
            else 1.0
        )
        depths = max(float(base), 1e-6) * np.array([0.5, 1.0, 2.0, 4.0, 8.0, 16.0])
    targets = ref.camera.center + depths[:, None] * d_ref
    out = []
    for v in others:
        cos = float(np.dot(d_ref, v.camera.viewing_direction))
        if cos > 0 and v.camera.sees(targets).any():
            out.append((v, cos))
    out.sort(key=lambda x: (-x[1], x[0].image_id))
    return out


#: A neighbour whose camera centre is closer to the reference's than this fraction of the scene depth
#: (median depth of the reference's points, else of the median distance to the other cameras) adds
#: no parallax: a duplicate photo, or a second shot from the same place. It is never a neighbour.
MIN_BASELINE_RATIO = 1e-3


def same_place(ref: View, views: list[View], centers: np.ndarray, pts: np.ndarray) -> set[int]:
    """Ids of the views taken from (nearly) the same place as ``ref`` (``centers``: the views' camera
    centres, (N, 3)), each named in a warning: a duplicate photo shares every point, so it would rank
    first, and adds no parallax."""
    dist = np.linalg.norm(centers - ref.camera.center, axis=1)
    z = ref.camera.to_cam(pts)[:, 2] if len(pts) else np.zeros(0)
    scale = float(np.median(z[z > 0])) if (z > 0).any() else float(np.median(dist))
    out = set()
    for j in np.flatnonzero(~(dist > MIN_BASELINE_RATIO * scale)):  # NaN centres too
        v = views[j]
        if v.image_id == ref.image_id:
            continue
        out.add(v.image_id)
        console.warn(
            f"select: {ref.name}: {v.name} was taken from the same place (baseline {dist[j]:.3g}, scene "
            f"depth {scale:.3g}), a duplicate photo?; it is not used as its neighbour "
            "(remove duplicate photos)"
        )
    return out


def select_views(model: SparseModel, options: SelectOptions = SelectOptions()) -> dict[str, Any]:
    """Build the ``views.json`` document for every registered view of ``model``."""
    if options.max_neighbors < 1:
        raise InputError("--max-neighbors must be at least 1")
    if not 0 < options.quantile <= 1:
        raise InputError("--quantile must be in (0, 1]")
    entries = []
    shared_points = SharedPoints(model.views)
    centers = np.array([v.camera.center for v in model.views], np.float64).reshape(-1, 3)
    for ref in model.views:
        pts = model.points_of(ref)
        max_disp, used = max_disparity_from_points(ref, pts, options.quantile, options.stretch)
        range_rule: str | None = "own_points"
        if used < options.min_points:
            # too few points of its own (its features matched badly): the points the other views
            # triangulated inside its view, else (None) depth's fallbacks (its own triangulated SIFT
            # matches, then the baseline rule)
            max_disp, range_rule = None, None
            seen = model.points[ref.camera.sees(model.points)] if len(model.points) else model.points
            frustum_disp, n_seen = max_disparity_from_points(ref, seen, options.quantile, options.stretch)
            if n_seen >= options.min_points:
                max_disp, used, range_rule = frustum_disp, n_seen, "frustum_points"
        counts = shared_points.counts(ref)
        dup = same_place(ref, model.views, centers, pts)
        ranked = shared_points.ranked(ref, None if dup else options.max_neighbors, counts)
        nbrs = [
            {"id": v.image_id, "name": v.name, "shared_points": n} for v, n in ranked if v.image_id not in dup
        ]
        if nbrs and nbrs[0]["shared_points"] >= options.min_shared:
            rule = "shared_points"
        else:
            rule = "viewing_direction"
            z = ref.camera.to_cam(pts)[:, 2] if len(pts) else np.zeros(0)
            median_depth = float(np.median(z[z > 0])) if (z > 0).any() else None
            nbrs = [
                {
                    "id": v.image_id,
                    "name": v.name,
                    "shared_points": int(counts[shared_points.index[v.image_id]]),
                    "cos_angle": round(c, 6),
                }
                for v, c in rank_by_viewing_direction(
                    ref, [v for v in model.views if v.image_id != ref.image_id], median_depth
                )
                if v.image_id not in dup
            ]
        entries.append(
            {
                "id": ref.image_id,
                "name": ref.name,
                "neighbors": nbrs[: options.max_neighbors],
                "neighbor_rule": rule,
                "max_disparity": max_disp,
                "min_disparity": 0.0,
                "num_points": used,
                "range_rule": range_rule,
            }
        )
    return {"format": VIEWS_FORMAT, "options": asdict(options), "views": entries}


@locked("select")
def run_select(
    ws: Workspace, options: SelectOptions = SelectOptions(), overwrite: bool = True
) -> dict[str, Any]:
    """Read the workspace model, select neighbours and ranges, write ``views.json``; returns its content."""
    t0 = time.perf_counter()
    ws.require_model()
    model = read_model(ws.sparse_dir)
    if len(model.views) < 2:
        raise WorkspaceError(
            f"{ws.sparse_dir} has {len(model.views)} registered image(s); dense steps need 2 or more"
        )
    doc = select_views(model, options)
    write_json(ws.views_path, doc)
    entries = doc["views"]
    ws.write_log(
        "select",
        asdict(options),
        {"select": time.perf_counter() - t0},
        views=len(entries),
        without_range=[e["name"] for e in entries if e["max_disparity"] is None],
        pose_rule=[e["name"] for e in entries if e["neighbor_rule"] != "shared_points"],
    )
    return doc
