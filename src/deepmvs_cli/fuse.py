"""Fusion of per-view disparity maps into one point cloud (COLMAP-style multi-view consistency).

For each view (in image-id order) every pixel with a finite depth (disparity > 0) and enough
confidence is back-projected; each other view that the selection lists as a neighbour (all views when
``views.json`` is absent) checks it: the point projects inside that view in front of it, the
relative depth error against that view's map is <= ``max_depth_error``, and the point that view's
map gives there reprojects into the first view within ``max_reproj_error`` pixels. Points with at
least ``min_views`` agreeing other views are kept, averaged with the agreeing views' points, and
the agreeing pixels are marked consumed so the same surface is not emitted again by a later view.

Memory: all depth maps (N x H x W) plus the output points; nothing grows with N^2.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import console
from .camera import Camera
from .depthmap import DepthMap, load_depth_maps  # DepthMap, load_depth_maps: re-exported (old home)
from .errors import InputError, PipelineError
from .images import try_read_rgb
from .plyfile import write_verified
from .select_views import load_views
from .settings import FuseOptions
from .workspace import Workspace, locked


@dataclass
class FuseReport:
    num_views: int = 0
    candidates: int = 0
    removed_no_depth: int = 0
    removed_low_confidence: int = 0
    removed_consumed: int = 0
    removed_inconsistent: int = 0
    num_points: int = 0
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


def _check_view(
    Xw: np.ndarray,
    uv_i: np.ndarray,
    cam_i: Camera,
    other: DepthMap,
    valid_other: np.ndarray,
    opts: FuseOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which points ``other`` confirms. Returns (agree mask, other's points, their pixel rows, cols)."""
    idx, uj_i, vj_i, z = _lookup(other, Xw)
    good = valid_other[vj_i, uj_i]
    idx, uj_i, vj_i = idx[good], uj_i[good], vj_i[good]
    z_map = 1.0 / other.disparity[vj_i, uj_i].astype(np.float64)
    depth_ok = np.abs(z[idx] - z_map) <= opts.max_depth_error * z_map
    idx, uj_i, vj_i, z_map = idx[depth_ok], uj_i[depth_ok], vj_i[depth_ok], z_map[depth_ok]
    Xo = other.camera.unproject(np.stack([uj_i, vj_i], -1), z_map)
    back, zb = cam_i.project(Xo)
    err = np.linalg.norm(back - uv_i[idx], axis=1)
    reproj_ok = (zb > 0) & (err <= opts.max_reproj_error)
    agree = np.zeros(len(Xw), dtype=bool)
    agree[idx[reproj_ok]] = True
    pts = np.zeros_like(Xw)
    pts[idx[reproj_ok]] = Xo[reproj_ok]
    rows = np.full(len(Xw), -1, np.int64)
    cols = np.full(len(Xw), -1, np.int64)
    rows[idx[reproj_ok]] = vj_i[reproj_ok]
    cols[idx[reproj_ok]] = uj_i[reproj_ok]
    return agree, pts, rows, cols


def _neighbor_ids(ws: Workspace, maps: list[DepthMap]) -> dict[int, list[int]]:
    ids = [m.image_id for m in maps]
    if ws.views_path.is_file():
        doc = load_views(ws)
        have = set(ids)
        out = {e["id"]: [n["id"] for n in e["neighbors"] if n["id"] in have] for e in doc["views"]}
        return {i: out.get(i, [j for j in ids if j != i]) for i in ids}
    return {i: [j for j in ids if j != i] for i in ids}


def _colors(ws: Workspace, dm: DepthMap) -> np.ndarray:
    img = try_read_rgb(ws.image_path(dm.name), (dm.disparity.shape[1], dm.disparity.shape[0]))
    if img is None:
        return np.full((*dm.disparity.shape, 3), 0.5)
    return img.astype(np.float64) / 255.0


def fuse_maps(
    ws: Workspace, maps: list[DepthMap], options: FuseOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray, FuseReport]:
    """Fuse depth maps. Returns (points (M, 3), colours (M, 3) in [0, 1], camera centres (M, 3), report)."""
    if options.min_views < 0:
        raise InputError("--min-views must be >= 0")
    rep = FuseReport(num_views=len(maps))
    by_id = {m.image_id: m for m in maps}
    nbrs = _neighbor_ids(ws, maps)
    base_valid = {m.image_id: (m.disparity > 0) & (m.confidence >= options.min_confidence) for m in maps}
    consumed = {m.image_id: np.zeros(m.disparity.shape, bool) for m in maps}
    pts_all, col_all, cen_all = [], [], []
    with console.progress() as prog:
        task = prog.add_task("fuse", total=len(maps))
        for dm in sorted(maps, key=lambda m: m.image_id):
            i = dm.image_id
            finite = dm.disparity > 0
            rep.candidates += finite.size
            rep.removed_no_depth += int((~finite).sum())
            rep.removed_low_confidence += int((finite & ~base_valid[i]).sum())
            rep.removed_consumed += int((base_valid[i] & consumed[i]).sum())
            mask = base_valid[i] & ~consumed[i]
            Xw, uv = backproject(dm, mask)
            count = np.zeros(len(Xw), np.int64)
            acc = Xw.copy()
            hits = []
            for j in nbrs[i]:
                agree, pts, rows, cols = _check_view(Xw, uv, dm.camera, by_id[j], base_valid[j], options)
                count += agree
                acc[agree] += pts[agree]
                hits.append((j, agree, rows, cols))
            keep = count >= options.min_views
            rep.removed_inconsistent += int((~keep).sum())
            for j, agree, rows, cols in hits:
                sel = agree & keep
                consumed[j][rows[sel], cols[sel]] = True
            pts_all.append(acc[keep] / (count[keep, None] + 1))
            cols_rgb = _colors(ws, dm)
            col_all.append(cols_rgb[uv[keep, 1].astype(int), uv[keep, 0].astype(int)])
            cen_all.append(np.repeat(dm.camera.center[None], int(keep.sum()), 0))
            prog.advance(task)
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
        from .export import fuse_colmap

        return fuse_colmap(ws, output, options, max_normal_error=options.max_normal_error)
    if backend != "own":
        raise InputError(f"unknown fusion backend {backend!r}: own or colmap")
    import open3d as o3d

    out = ply_output(ws, output, ws.fused_path)
    t0 = time.perf_counter()
    maps = load_depth_maps(ws)
    if ws.views_path.is_file():
        have = {m.name for m in maps}
        missing = [e["name"] for e in load_views(ws)["views"] if e["name"] not in have]
        if missing:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            console.warn(
                f"fusing {len(maps)} of {len(maps) + len(missing)} views: no depth map for {shown} "
                f"(`deepmvs depth --all -w {ws.root}` computes the missing ones)"
            )
    t1 = time.perf_counter()
    P, C, O, rep = fuse_maps(ws, maps, options)
    t2 = time.perf_counter()
    if rep.num_points == 0:
        raise PipelineError(rep.why_empty())
    pcd = make_point_cloud(P, C, O, options)
    rep.num_points = len(pcd.points)
    write_verified(out, lambda t: o3d.io.write_point_cloud(t, pcd, write_ascii=False), "fused cloud")
    t3 = time.perf_counter()
    rep.output = str(out)
    rep.timings = {"load": t1 - t0, "fuse": t2 - t1, "normals_write": t3 - t2}
    ws.write_log(
        "fuse", asdict(options), rep.timings, report={k: v for k, v in asdict(rep).items() if k != "timings"}
    )
    return rep
