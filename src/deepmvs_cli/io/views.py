"""``views.json``, the selection's output: each view's neighbours and disparity range (``ViewEntry``,
``Views``), loading, ``--ref`` resolution and the ``--shard`` split."""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..core.errors import InputError, WorkspaceError
from ..core.workspace import Workspace

if TYPE_CHECKING:
    from .colmap_model import SparseModel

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


#: The disparity ranges (1 / model units) views.json may give: beyond them a sweep is meaningless
#: (1e30: every plane nearer than the camera's own size; 1e-30: all planes at infinity).
MIN_RANGE, MAX_RANGE = 1e-12, 1e12


def check_views(ws: Workspace, views: Views, model: SparseModel) -> None:
    """Cross-check ``views.json`` with the workspace model: every view and neighbour is a registered
    image of that id and name, no view is its own neighbour, none is listed twice; else one
    WorkspaceError naming the entry (a swapped id would sweep a view at another view's pose)."""
    names = {v.image_id: v.name for v in model.views}
    fix = f"rerun `deepmvs select -w {ws.root}`"

    def check(what: str, e: Any) -> None:
        if e.id not in names:
            raise WorkspaceError(
                f"{ws.views_path}: {what}: image id {e.id} is not in the model {ws.sparse_dir}; {fix}"
            )
        if names[e.id] != e.name:
            raise WorkspaceError(
                f"{ws.views_path}: {what}: image id {e.id} is {names[e.id]!r} in the model, not {e.name!r}; "
                + fix
            )

    seen: set[int] = set()
    for i, e in enumerate(views):
        check(f"views[{i}] ({e.name})", e)
        if e.id in seen:
            raise WorkspaceError(f"{ws.views_path}: views[{i}] ({e.name}) is listed twice; {fix}")
        seen.add(e.id)
        ids = [n.id for n in e.neighbors]
        for n in e.neighbors:
            check(f"views[{i}] ({e.name}), neighbour {n.name}", n)
        if e.id in ids:
            raise WorkspaceError(f"{ws.views_path}: views[{i}] ({e.name}) lists itself as a neighbour; {fix}")
        if len(set(ids)) != len(ids):
            raise WorkspaceError(f"{ws.views_path}: views[{i}] ({e.name}) lists a neighbour twice; {fix}")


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
        if md is not None and (
            isinstance(md, bool) or not isinstance(md, (int, float)) or not MIN_RANGE <= md <= MAX_RANGE
        ):
            raise bad(
                f'views[{i}] ({e["name"]}): "max_disparity" is {md!r}, not a finite positive number '
                f"between {MIN_RANGE:g} and {MAX_RANGE:g} (or null)"
            )
        lo = e.get("min_disparity", 0.0)
        if isinstance(lo, bool) or not isinstance(lo, (int, float)) or not 0 <= lo < (md or MAX_RANGE):
            raise bad(f'views[{i}] ({e["name"]}): "min_disparity" is {lo!r}, not in [0, max_disparity)')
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
