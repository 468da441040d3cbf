"""``deepmvs fuse --backend colmap``: the maps exported as a COLMAP dense workspace and fused by
pycolmap's stereo fusion."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import InputError, PipelineError, WorkspaceError
from ..core.settings import ExportOptions, FuseOptions
from ..core.workspace import Workspace, atomic_path
from ..io.colmap_model import add_camera_copy
from ..io.depthmap import load_depth_maps
from ..io.ply import check_complete
from ..io.views import load_views_if_any, neighbor_names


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
            when exporting the maps), ``disparity`` (which of each map's disparities is exported, as
            for the built-in fusion). ``voxel_size`` down-samples the result like the built-in fusion.
        neighbors: ``views``: candidate views from ``views.json`` (every other view without it), passed
            to COLMAP through a scratch workspace whose sparse model encodes that graph; ``sparse``:
            COLMAP's own rule (images sharing sparse points) on the workspace itself.
        max_normal_error: COLMAP's normal-consistency threshold in degrees (default
            ``options.max_normal_error``; our normals are estimated
            from the depth maps).
        export: (re)write the COLMAP maps first (with ``options.min_confidence``).
    """
    import pycolmap

    from ..io.export import export_colmap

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
        names = export_colmap(ws, load_depth_maps(ws, options.disparity == "unrefined"), eo)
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
    from ..sfm.colmap_log import colmap_output_to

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
        output=str(out.resolve()),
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
        output=rep.output,  # absolute: `deepmvs report` shows this cloud, wherever -o put it
        report={"num_points": n, "num_views": len(names), "output": rep.output},
    )
    return rep


def _read_ply_points(path: Path):  # noqa: ANN202 - open3d cloud
    import open3d as o3d

    return o3d.io.read_point_cloud(str(path))
