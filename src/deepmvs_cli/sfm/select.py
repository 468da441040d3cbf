"""Neighbour and disparity-range selection (REFERENCE sections 1.2-1.3) -> ``views.json``.

Neighbours are ranked by the number of sparse points they share with the reference (none-sharing
views dropped, at most ``max_neighbors``, no triangulation-angle filtering). Where the sparse points
are too few to rank (fewer than ``min_shared`` shared points with every other view), a pose-based rule
ranks the views by viewing-direction overlap instead, and ``views.json`` records which rule was used.
The maximum disparity is the ``quantile`` of the reference's sparse-point disparities (1 / z, points
in front of the camera) times ``stretch``; the minimum is always 0.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..core.camera import Camera
from ..core.errors import InputError, WorkspaceError
from ..core.settings import SelectOptions
from ..core.workspace import Workspace, locked, write_json
from ..io.colmap_model import SparseModel, View, read_model

VIEWS_FORMAT = 1


@dataclass(frozen=True)
class Neighbor:
    """One neighbour of a ``views.json`` entry (``shared_points`` 0 and ``cos_angle`` None where the
    file has none)."""

    id: int
    name: str
    shared_points: int = 0
    cos_angle: float | None = None


@dataclass(frozen=True)
class ViewEntry:
    """One entry of ``WS/views.json``: a reference view, its ranked neighbours and disparity range."""

    id: int
    name: str
    neighbors: tuple[Neighbor, ...] = ()
    max_disparity: float | None = None
    min_disparity: float = 0.0
    neighbor_rule: str = "shared_points"
    num_points: int | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ViewEntry:
        """From a raw (checked) entry; unknown keys are ignored."""
        nbrs = tuple(
            Neighbor(int(n["id"]), str(n["name"]), int(n.get("shared_points") or 0), n.get("cos_angle"))
            for n in d.get("neighbors", [])
        )
        return cls(
            id=int(d["id"]),
            name=str(d["name"]),
            neighbors=nbrs,
            max_disparity=d.get("max_disparity"),
            min_disparity=float(d.get("min_disparity") or 0.0),
            neighbor_rule=str(d.get("neighbor_rule", "shared_points")),
            num_points=d.get("num_points"),
        )

    @classmethod
    def of(cls, entry: ViewEntry | Mapping[str, Any]) -> ViewEntry:
        """``entry`` itself, or the entry of a raw dict (e.g. from :func:`run_select`'s document)."""
        return entry if isinstance(entry, ViewEntry) else cls.from_dict(entry)

    def neighbor_names(self, limit: int | None = None) -> list[str]:
        """The names of the first ``limit`` (all when None) neighbours, best first."""
        return [n.name for n in self.neighbors[:limit]]


@dataclass(frozen=True)
class Views:
    """``WS/views.json``: its entries (in file order), the selection options and the format number."""

    entries: tuple[ViewEntry, ...] = ()
    options: dict[str, Any] = field(default_factory=dict, hash=False)
    format: int = VIEWS_FORMAT

    def __iter__(self) -> Iterator[ViewEntry]:
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def by_name(self) -> dict[str, ViewEntry]:
        return {e.name: e for e in self.entries}

    def by_id(self) -> dict[int, ViewEntry]:
        return {e.id: e for e in self.entries}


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


def select_views(model: SparseModel, options: SelectOptions = SelectOptions()) -> dict[str, Any]:
    """Build the ``views.json`` document for every registered view of ``model``."""
    if options.max_neighbors < 1:
        raise InputError("--max-neighbors must be at least 1")
    if not 0 < options.quantile <= 1:
        raise InputError("--quantile must be in (0, 1]")
    entries = []
    shared_points = SharedPoints(model.views)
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
        ranked = shared_points.ranked(ref, options.max_neighbors, counts)
        if ranked and ranked[0][1] >= options.min_shared:
            rule = "shared_points"
            nbrs = [{"id": v.image_id, "name": v.name, "shared_points": n} for v, n in ranked]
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


def load_views(ws: Workspace) -> Views:
    """``views.json``, checked (every entry has an integer ``id``, a string ``name``, a list of
    ``neighbors`` (each with ``id`` and ``name``) and a ``max_disparity`` that is a number or null) and
    typed: a :class:`Views` of :class:`ViewEntry`."""
    ws.require_views()
    fix = f"rerun `deepmvs select -w {ws.root}`"
    try:
        doc = json.loads(ws.views_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WorkspaceError(f"{ws.views_path} is unreadable ({exc}); {fix}") from exc

    def bad(what: str) -> WorkspaceError:
        return WorkspaceError(f"{ws.views_path}: {what}; {fix}")

    if not isinstance(doc, dict) or not isinstance(doc.get("views"), list):
        raise bad('expected an object with a "views" list')
    for i, e in enumerate(doc["views"]):
        if not isinstance(e, dict):
            raise bad(f"views[{i}] is not an object")
        if (
            not isinstance(e.get("id"), int)
            or isinstance(e.get("id"), bool)
            or not isinstance(e.get("name"), str)
        ):
            raise bad(f'views[{i}] needs an integer "id" and a string "name"')
        nb = e.get("neighbors", [])
        if not isinstance(nb, list) or not all(
            isinstance(n, dict) and isinstance(n.get("id"), int) and isinstance(n.get("name"), str)
            for n in nb
        ):
            raise bad(f'views[{i}] ({e["name"]}): "neighbors" must be a list of objects with "id" and "name"')
        md = e.get("max_disparity")
        if md is not None and (isinstance(md, bool) or not isinstance(md, (int, float))):
            raise bad(
                f'views[{i}] ({e["name"]}): "max_disparity" is {md!r}, not a finite positive number (or null)'
            )
    options = doc.get("options")
    return Views(
        tuple(ViewEntry.from_dict(e) for e in doc["views"]),
        dict(options) if isinstance(options, dict) else {},
        doc.get("format", VIEWS_FORMAT),
    )


def resolve_refs(views: Views, refs: list[str], all_views: bool) -> list[ViewEntry]:
    """Map ``--ref`` tokens (image ids or names) to ``views.json`` entries, in the given order."""
    entries = list(views)
    if all_views:
        return entries
    if not refs:
        raise InputError("name at least one reference with --ref ID|NAME, or pass --all")
    by_id = {str(e.id): e for e in entries}
    by_name = {e.name: e for e in entries}
    out = []
    for tok in refs:
        e = by_name.get(tok) or by_id.get(tok.strip())
        if e is None:
            sample = ", ".join(f"{x.id} ({x.name})" for x in entries[:3])
            raise InputError(f"--ref {tok!r} is neither a registered image id nor a name (e.g. {sample})")
        if e not in out:
            out.append(e)
    return out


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


def parse_shard(spec: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N: part I of N (0-based, like ``$SLURM_ARRAY_TASK_ID``)."""
    i_s, sep, n_s = str(spec).partition("/")
    try:
        i, n = int(i_s), int(n_s)
    except ValueError:
        i, n = -1, 0
    if not sep or n < 1 or not 0 <= i < n:
        raise InputError(
            f"--shard {spec!r}: write I/N with 0 <= I < N (part I of N, e.g. $SLURM_ARRAY_TASK_ID/8)"
        )
    return i, n


def shard_entries(entries: list[Any], shard: tuple[int, int] | None) -> list[Any]:
    """The views of part ``shard = (I, N)``: ordered by image id, every N-th from the I-th, so the parts
    are disjoint, cover every view, differ in size by at most one, and do not depend on which views
    are already done (a rerun of part I redoes exactly part I)."""
    if shard is None:
        return list(entries)
    i, n = shard

    def key(e: Any) -> int:
        return int(e["id"] if isinstance(e, dict) else e.id)

    return [e for k, e in enumerate(sorted(entries, key=key)) if k % n == i]


def load_views_if_any(ws: Workspace) -> Views | None:
    """``views.json`` when the workspace has one (:func:`load_views`), else None."""
    return load_views(ws) if ws.views_path.is_file() else None


def neighbor_names(views: Views | None, names: Sequence[str]) -> dict[str, list[str]]:
    """Neighbours per image from views.json (restricted to ``names``), else every other image."""
    have = set(names)
    if views is None:
        return {n: [m for m in names if m != n] for n in names}
    by_name = {e.name: [x.name for x in e.neighbors if x.name in have] for e in views}
    return {n: by_name.get(n, [m for m in names if m != n]) for n in names}
