"""Surfaces from the depth maps: TSDF fusion or Poisson reconstruction (``deepmvs mesh``).

``tsdf``
    Every depth map (z = 1 / disparity; disparity 0 = sky is never integrated) is fused into an open3d
    ``VoxelBlockGrid`` (hashed 8^3-voxel blocks, colours from the images) and the mesh is its zero level
    set (marching cubes). open3d allocates the blocks; the TSDF update is done here so that each pixel
    counts with its confidence (``confidence_weights``; open3d's own ``integrate`` has no per-pixel
    weights), and ``min_confidence`` masks pixels out. Voxels whose summed weight is below
    ``min_weight`` are not meshed. Pixels beyond ``max_depth`` are skipped; its default is the depth
    of the first non-zero plane of each map's sweep (``(D - 1) / max_disparity``, from the map's
    ``meta``): farther disparities are not resolved by the sweep.
``poisson``
    Screened Poisson reconstruction of the fused cloud (``WS/fused.ply`` or ``cloud``; without one, the
    built-in fusion runs in memory), vertices whose Poisson density is below the
    ``density_quantile`` of all densities are removed (that trims the surface Poisson invents far from
    the samples) and the mesh is cropped to the cloud's bounding box.

``voxel_size`` defaults to the larger of the scene extent / 512 and the median pixel footprint (median
depth / focal length: finer voxels than pixels leave holes between the pixels' surface samples); the
extent is the diagonal of the 1 %-99 % box of the sparse points (or, with fewer than 50 points, of
back-projected depth pixels). ``sdf_trunc``
defaults to 4 voxels; the Poisson octree depth defaults to ``ceil(log2(extent / voxel_size))``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core import console
from ..core.errors import InputError, PipelineError, WorkspaceError
from ..core.images import try_read_rgb
from ..core.settings import FuseOptions, MeshOptions
from ..core.workspace import Workspace
from ..io.depthmap import DepthMap, load_depth_maps, read_meta
from ..io.ply import write_verified
from .fuse import ply_output

METHODS = ("tsdf", "poisson")


@dataclass
class MeshReport:
    method: str = ""
    num_views: int = 0
    num_vertices: int = 0
    num_triangles: int = 0
    voxel_size: float = 0.0
    sdf_trunc: float = 0.0
    poisson_depth: int = 0
    output: str = ""
    timings: dict[str, float] = field(default_factory=dict)


def _backprojected_sample(maps: list[DepthMap], max_pixels: int = 200_000) -> np.ndarray:
    from .fuse import backproject

    per = max(1, max_pixels // max(len(maps), 1))
    pts = []
    for dm in maps:
        mask = dm.disparity > 0
        n = int(mask.sum())
        if n == 0:
            continue
        stride = max(1, int(math.sqrt(n / per)))
        sub = np.zeros_like(mask)
        sub[::stride, ::stride] = mask[::stride, ::stride]
        pts.append(backproject(dm, sub)[0])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def scene_extent(ws: Workspace, maps: list[DepthMap]) -> float:
    """Diagonal of the 1 %-99 % box of the sparse points (or of back-projected depth pixels)."""
    pts = np.zeros((0, 3))
    if ws.has_model():
        from ..io.colmap_model import read_model

        pts = read_model(ws.sparse_dir).points
    if len(pts) < 50:
        pts = _backprojected_sample(maps)
    if len(pts) < 2:
        raise PipelineError("cannot size the voxels: no sparse points and no finite depth; pass --voxel-size")
    lo, hi = np.quantile(pts, 0.01, axis=0), np.quantile(pts, 0.99, axis=0)
    ext = float(np.linalg.norm(hi - lo))
    if not ext > 0:
        raise PipelineError("the scene has zero extent; pass --voxel-size")
    return ext


def pixel_footprint(maps: list[DepthMap]) -> float:
    """Median over the maps of (median depth / focal length): the size of a pixel on the surface."""
    vals = []
    for dm in maps:
        d = dm.disparity[dm.disparity > 0]
        if d.size:
            vals.append(
                float(np.median(1.0 / d.astype(np.float64))) / float(np.mean(np.diag(dm.camera.K)[:2]))
            )
    return float(np.median(vals)) if vals else 0.0


def _map_max_depth(ws: Workspace, name: str) -> float:
    """Depth of the first non-zero sweep plane of a stored map, or inf when its meta lacks the sweep."""
    try:
        meta = read_meta(ws.depth_path(name))
    except (WorkspaceError, ValueError):
        return math.inf
    md, nd = meta.get("max_disparity"), meta.get("num_disparities")
    if md and nd and nd > 1:
        return (nd - 1) / float(md)
    return math.inf


def _colour_image(ws: Workspace, dm: DepthMap) -> np.ndarray:
    h, w = dm.disparity.shape
    img = try_read_rgb(ws.image_path(dm.name), (w, h))
    return np.full((h, w, 3), 128, np.uint8) if img is None else img


def _tsdf_inputs(ws: Workspace, dm: DepthMap, options: MeshOptions) -> tuple[np.ndarray, np.ndarray]:
    """(z-depth float32 with 0 = skip, weight float32) of one map: sky, low confidence, too far -> 0."""
    ok = (dm.disparity > 0) & (dm.confidence >= options.min_confidence)
    depth = np.zeros(dm.disparity.shape, np.float32)
    depth[ok] = 1.0 / dm.disparity[ok]
    max_depth = options.max_depth if options.max_depth is not None else _map_max_depth(ws, dm.name)
    depth[depth > max_depth] = 0.0
    weight = np.where(depth > 0, dm.confidence if options.confidence_weights else 1.0, 0.0)
    return depth, weight.astype(np.float32)


def tsdf_mesh(ws: Workspace, maps: list[DepthMap], voxel: float, trunc: float, options: MeshOptions):  # noqa: ANN201
    """Confidence-weighted TSDF fusion in an open3d ``VoxelBlockGrid``; returns a legacy triangle mesh.

    open3d allocates the voxel blocks near each map's surface; the update is done here so that each
    pixel counts with its confidence: ``tsdf <- (W tsdf + c d) / (W + c)``, ``W <- W + c`` with the
    truncated signed distance ``d = clip((z_map - z_voxel) / sdf_trunc, -1, 1)``, for voxels with
    ``z_map - z_voxel >= -sdf_trunc`` (the pixel is the voxel's nearest one). Voxels with a total
    weight below ``min_weight`` are not meshed.
    """
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(voxel),
        block_resolution=8,
        block_count=4096,  # grows on demand
        device=dev,
    )
    mult = float(trunc) / float(voxel)
    with console.progress() as prog:
        task = prog.add_task("tsdf", total=len(maps))
        for dm in maps:
            depth, weight = _tsdf_inputs(ws, dm, options)
            prog.advance(task)
            if not np.any(depth > 0):
                continue
            colour = _colour_image(ws, dm).astype(np.float32) / 255.0
            K = dm.camera.K
            E = np.eye(4)
            E[:3] = dm.camera.cam_from_world
            dmax = float(depth.max()) * 1.01
            coords = vbg.compute_unique_block_coordinates(
                o3d.t.geometry.Image(o3c.Tensor(depth[..., None])),
                o3c.Tensor(K, o3c.float64),
                o3c.Tensor(E, o3c.float64),
                1.0,
                dmax,
                mult,
            )
            if coords.shape[0] == 0:
                continue
            hm = vbg.hashmap()
            hm.activate(coords)
            buf, _ = hm.find(coords)
            xyz_t, idx_t = vbg.voxel_coordinates_and_flattened_indices(buf)
            xyz = xyz_t.numpy().astype(np.float64)
            idx = idx_t.numpy()
            pc = np.einsum("nj,ij->ni", xyz, dm.camera.R) + dm.camera.t  # (BLAS matmul: slow, threads)
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.floor(K[0, 0] * pc[:, 0] / z + K[0, 2] + 0.5)
                v = np.floor(K[1, 1] * pc[:, 1] / z + K[1, 2] + 0.5)
            h, w = depth.shape
            inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            sel = np.flatnonzero(inside)
            ui, vi = u[sel].astype(np.int64), v[sel].astype(np.int64)
            dz = depth[vi, ui].astype(np.float64)
            sdf = dz - z[sel]
            keep = (dz > 0) & (sdf >= -trunc)
            sel, ui, vi, sdf = sel[keep], ui[keep], vi[keep], sdf[keep]
            if len(sel) == 0:
                continue
            c = weight[vi, ui].astype(np.float32)
            tsdf_d = np.clip(sdf / trunc, -1.0, 1.0).astype(np.float32)
            vid = idx[sel]
            # CPU tensors share memory with their numpy views (taken after activate(): it may grow them)
            tsdf_a = vbg.attribute("tsdf").numpy().reshape(-1)
            w_a = vbg.attribute("weight").numpy().reshape(-1)
            col_a = vbg.attribute("color").numpy().reshape(-1, 3)
            W0 = w_a[vid]
            W1 = W0 + c
            safe = np.maximum(W1, 1e-12)
            tsdf_a[vid] = (W0 * tsdf_a[vid] + c * tsdf_d) / safe
            col_a[vid] = (W0[:, None] * col_a[vid] + c[:, None] * colour[vi, ui]) / safe[:, None]
            w_a[vid] = W1
    if vbg.hashmap().size() == 0:
        return o3d.geometry.TriangleMesh()
    mesh = vbg.extract_triangle_mesh(weight_threshold=float(options.min_weight)).to_legacy()
    mesh.compute_vertex_normals()
    return mesh


def _input_cloud(ws: Workspace, maps: list[DepthMap], options: MeshOptions):  # noqa: ANN202
    import open3d as o3d

    from .fuse import fuse_maps, make_point_cloud

    path = Path(options.cloud) if options.cloud is not None else ws.fused_path
    if path.is_file():
        pcd = o3d.io.read_point_cloud(str(path))
        if not pcd.has_normals():
            raise InputError(
                f"{path} has no normals; Poisson needs oriented normals (deepmvs fuse writes them)"
            )
        return pcd, str(path)
    if options.cloud is not None:
        raise InputError(f"point cloud {path} does not exist")
    # these are the dense (refined) full-resolution maps: COLMAP's 1 % depth tolerance, not fuse's
    # 2 % for the unrefined maps of the matching grid
    fo = FuseOptions(min_views=options.min_views, min_confidence=options.min_confidence, max_depth_error=0.01)
    P, C, O, rep = fuse_maps(ws, maps, fo)
    if rep.num_points == 0:
        raise PipelineError(rep.why_empty())
    return make_point_cloud(P, C, O, fo), "in-memory fusion"


def poisson_mesh(pcd, depth: int, density_quantile: float):  # noqa: ANN001, ANN201
    """Screened Poisson of an oriented cloud, density-trimmed and cropped to the cloud's box."""
    import open3d as o3d

    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(depth))
    dens = np.asarray(dens)
    if density_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, density_quantile))
    bbox = pcd.get_axis_aligned_bounding_box()
    mesh = mesh.crop(bbox)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def run_mesh(ws: Workspace, output: Path | None = None, options: MeshOptions | None = None) -> MeshReport:
    """Build a triangle mesh from the workspace's depth maps and write it as a binary PLY."""
    import open3d as o3d

    options = options or MeshOptions()
    if options.method not in METHODS:
        raise InputError(f"unknown mesh method {options.method!r}; choose one of {', '.join(METHODS)}")
    if not 0 <= options.density_quantile < 1:
        raise InputError("--density-quantile must be in [0, 1)")
    out = ply_output(ws, output, ws.mesh_path)
    t0 = time.perf_counter()
    maps = load_depth_maps(ws)
    voxel = options.voxel_size
    extent = None
    if voxel is None or (options.method == "poisson" and options.poisson_depth is None):
        extent = scene_extent(ws, maps)
    if voxel is None:
        voxel = max(extent / 512.0, pixel_footprint(maps))
    trunc = options.sdf_trunc if options.sdf_trunc is not None else 4.0 * voxel
    rep = MeshReport(
        method=options.method, num_views=len(maps), voxel_size=float(voxel), sdf_trunc=float(trunc)
    )
    t1 = time.perf_counter()
    if options.method == "tsdf":
        try:
            mesh = tsdf_mesh(ws, maps, voxel, trunc, options)
        except RuntimeError as exc:  # open3d's voxel hash map on degenerate input (e.g. 1 x 1 maps)
            first = (str(exc).splitlines() or [""])[0][:160]
            raise PipelineError(
                f"open3d could not integrate the {len(maps)} depth map(s) ({first}); recompute them at a "
                "larger "
                "--image-height or pass --voxel-size / --sdf-trunc"
            ) from exc
        source = "depth maps"
    else:
        pcd, source = _input_cloud(ws, maps, options)
        if options.poisson_depth is not None:
            depth = int(options.poisson_depth)
        else:
            box = pcd.get_axis_aligned_bounding_box()
            span = float(np.max(box.get_extent())) * 1.1
            depth = int(np.clip(math.ceil(math.log2(max(span / voxel, 2.0))), 6, 12))
        rep.poisson_depth = depth
        mesh = poisson_mesh(pcd, depth, options.density_quantile)
    t2 = time.perf_counter()
    if len(mesh.triangles) == 0:
        raise PipelineError(
            f"the {options.method} mesh of {len(maps)} depth map(s) is empty; try a larger --voxel-size / "
            "--sdf-trunc, a lower --min-confidence or --density-quantile"
        )
    rep.num_vertices, rep.num_triangles = len(mesh.vertices), len(mesh.triangles)
    write_verified(out, lambda t: o3d.io.write_triangle_mesh(t, mesh, write_ascii=False), "mesh")
    t3 = time.perf_counter()
    rep.output = str(out)
    rep.timings = {"load": t1 - t0, options.method: t2 - t1, "write": t3 - t2}
    ws.write_log(
        "mesh",
        {**asdict(options), "voxel_size": voxel, "sdf_trunc": trunc, "source": source},
        rep.timings,
        report={k: v for k, v in asdict(rep).items() if k != "timings"},
    )
    return rep
