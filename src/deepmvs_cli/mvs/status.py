"""``deepmvs status``: which views of a workspace have a depth map, which are missing or failed.

For schedulers and job arrays: a view is **done** when ``WS/depth/<name>.npz`` is a finished map of
that view (:func:`depthmap.map_problem`, the check ``depth`` uses to skip it),
**failed** when the last ``depth`` run of its shard (``WS/logs/depth*.json``) listed it as failed and
it still has no map, and **missing** otherwise. ``consistency_pending`` lists done maps whose
multi-view consistency has not seen every neighbour map that now exists (a job array's shards write
maps without it; one final ``deepmvs depth --all`` folds it in, see docs/usage.md "Large scenes").
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from ..core.errors import WorkspaceError
from ..core.workspace import Workspace
from ..io.views import load_views, parse_shard, shard_entries


@dataclass
class WorkspaceStatus:
    views: int = 0
    done: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    consistency_pending: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not self.missing and not self.failed


def _failed_names(ws: Workspace) -> set[str]:
    out: set[str] = set()
    for path in sorted(ws.logs_dir.glob("depth*.json")) if ws.logs_dir.is_dir() else []:
        try:
            out.update(json.loads(path.read_text(encoding="utf-8")).get("failed") or [])
        except (OSError, ValueError):
            continue  # a log being written or damaged says nothing about the maps
    return out


def _pending(ws: Workspace, meta: dict) -> bool:
    # the neighbours the map used, those with a map now
    nbrs = [n for n in meta.get("neighbors") or [] if ws.depth_path(n).is_file()]
    return bool(nbrs) and list(meta.get("consistency_with") or []) != nbrs


def consistency_pending(ws: Workspace, names: list[str]) -> list[str]:
    """The maps of ``names`` whose consistency pass has not seen all of their neighbours' maps that
    exist now (maps written by job-array shards, or before a neighbour was computed)."""
    from ..io.depthmap import read_meta

    out = []
    for name in names:
        try:
            meta = read_meta(ws.depth_path(name))
        except WorkspaceError:
            continue
        if _pending(ws, meta):
            out.append(name)
    return out


def workspace_status(ws: Workspace, shard: str | None = None) -> WorkspaceStatus:
    """The state of every view (of shard ``I/N`` when given) of the workspace's ``views.json``."""
    from ..io.depthmap import map_problem, read_meta

    entries = list(load_views(ws))
    if shard is not None:
        entries = shard_entries(entries, parse_shard(shard))
    failed = _failed_names(ws)
    st = WorkspaceStatus(views=len(entries))
    for e in entries:
        name = e.name
        if not ws.depth_path(name).is_file():
            (st.failed if name in failed else st.missing).append(name)
            continue
        if map_problem(ws, name) is not None:
            st.missing.append(name)  # not a finished map: `depth --ref NAME` recomputes it
            continue
        meta = read_meta(ws.depth_path(name))
        st.done.append(name)
        if _pending(ws, meta):
            st.consistency_pending.append(name)
    return st
