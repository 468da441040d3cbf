"""``deepmvs export``, ``deepmvs mesh`` and ``deepmvs import-poses`` (registered on the main group)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import click

from . import console
from .cli import (
    _emit,
    _fuse_options,
    cli,
    cloud_output_option,
    fuse_options,
    json_option,
    max_normal_error_option,
    workspace_option,
)
from .workspace import Workspace


@cli.command("export")
@workspace_option
@click.option(
    "-f",
    "--format",
    "formats",
    multiple=True,
    required=True,
    help="colmap, pfm, png16, npy, mvsnet; repeatable or comma-separated.",
)
@click.option(
    "--interpolation",
    type=click.Choice(["linear", "nearest"]),
    default="linear",
    show_default=True,
    help="Resampling to the image size (colmap, --full-resolution); linear never mixes surfaces.",
)
@click.option(
    "--no-colmap-pixel-shift",
    is_flag=True,
    help="Sample COLMAP maps at pixel centres, not on the rays COLMAP's MVS code uses (half a pixel off).",
)
@click.option("--full-resolution", is_flag=True, help="pfm/png16/npy at the images' size, not the maps'.")
@click.option(
    "--png16-scale",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Model units per PNG16 count (default per image: max depth / 65000).",
)
@click.option("--mvsnet-depth-num", type=click.IntRange(min=2), default=192, show_default=True)
@click.option(
    "--fuse", "do_fuse", is_flag=True, help="Then fuse the COLMAP maps with pycolmap.stereo_fusion."
)
@cloud_output_option
@max_normal_error_option
@fuse_options
@json_option
def export_cmd(
    workspace: Path,
    formats: tuple[str, ...],
    interpolation: str,
    no_colmap_pixel_shift: bool,
    full_resolution: bool,
    png16_scale: float | None,
    mvsnet_depth_num: int,
    do_fuse: bool,
    output: Path | None,
    max_normal_error: float,
    as_json: bool,
    **kw: Any,
) -> None:
    """Export depth maps (and cameras) for COLMAP / OpenMVS, MVSNet-family networks, or as PFM/PNG16/NPY.

    \b
    Examples:
      deepmvs export -w ws --format colmap              (WS/stereo/, for colmap stereo_fusion, OpenMVS)
      deepmvs export -w ws --format pfm,png16 --format npy
      deepmvs export -w ws --format mvsnet              (WS/export/mvsnet: cams/, images/, pair.txt)
      deepmvs export -w ws --format colmap --fuse -o colmap_fused.ply --min-views 2
    """
    from .errors import InputError
    from .export import ExportOptions, fuse_colmap, parse_formats, run_export

    ws = Workspace(workspace)
    fmts = parse_formats(formats)
    if do_fuse and "colmap" not in fmts:
        raise InputError("--fuse fuses the COLMAP maps: add --format colmap")
    opts = ExportOptions(
        min_confidence=kw["min_confidence"],
        interpolation=interpolation,
        colmap_pixel_shift=not no_colmap_pixel_shift,
        full_resolution=full_resolution,
        png16_scale=png16_scale,
        mvsnet_depth_num=mvsnet_depth_num,
    )
    rep = run_export(ws, fmts, opts)
    console.info(f"export: {rep.num_views} views to {', '.join(rep.formats)}")
    payload: dict[str, Any] = asdict(rep)
    lines = list(rep.outputs.values())
    if do_fuse:
        frep = fuse_colmap(
            ws,
            output,
            _fuse_options(kw),
            max_normal_error=max_normal_error,
            export=False,
            export_options=opts,
        )
        console.info(f"fuse (COLMAP): {frep.num_points} points from {frep.num_views} depth maps")
        payload["fuse"] = asdict(frep)
        lines.append(frep.output)
    _emit(as_json, payload, lines)


@cli.command("mesh")
@workspace_option
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Output PLY (default WS/mesh.ply).",
)
@click.option("--method", type=click.Choice(["tsdf", "poisson"]), default="tsdf", show_default=True)
@click.option(
    "--voxel-size",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Default: max(scene extent / 512, median pixel footprint).",
)
@click.option(
    "--sdf-trunc", type=click.FloatRange(min=0, min_open=True), default=None, help="Default: 4 voxels."
)
@click.option("--min-confidence", type=click.FloatRange(0, 1), default=0.0, show_default=True)
@click.option("--no-confidence-weights", is_flag=True, help="TSDF: every pixel weighs 1, not its confidence.")
@click.option(
    "--min-weight",
    type=click.FloatRange(min=0),
    default=1.0,
    show_default=True,
    help="TSDF: voxels with less summed confidence are not meshed.",
)
@click.option(
    "--max-depth",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="TSDF: skip farther pixels (default: each map's first sweep plane, (D-1)/max_disparity).",
)
@click.option(
    "--density-quantile",
    type=click.FloatRange(0, 1, max_open=True),
    default=0.05,
    show_default=True,
    help="Poisson: drop vertices below this quantile of the Poisson density.",
)
@click.option(
    "--poisson-depth", type=click.IntRange(4, 14), default=None, help="Default from the voxel size."
)
@click.option(
    "--cloud",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Poisson input (default WS/fused.ply, else fused in memory).",
)
@click.option(
    "--min-views", type=click.IntRange(min=0), default=2, show_default=True, help="In-memory fusion."
)
@json_option
def mesh_cmd(workspace: Path, output: Path | None, as_json: bool, **kw: Any) -> None:
    """Build a triangle mesh: TSDF fusion of the depth maps, or Poisson reconstruction of the fused cloud.

    \b
    Examples:
      deepmvs mesh -w ws -o mesh.ply
      deepmvs mesh -w ws -o mesh.ply --method poisson --density-quantile 0.1
      deepmvs mesh -w ws --voxel-size 0.01 --min-confidence 0.3
    """
    from .mesh import MeshOptions, run_mesh

    opts = MeshOptions(
        method=kw["method"],
        voxel_size=kw["voxel_size"],
        sdf_trunc=kw["sdf_trunc"],
        min_confidence=kw["min_confidence"],
        confidence_weights=not kw["no_confidence_weights"],
        min_weight=kw["min_weight"],
        max_depth=kw["max_depth"],
        density_quantile=kw["density_quantile"],
        poisson_depth=kw["poisson_depth"],
        min_views=kw["min_views"],
        cloud=kw["cloud"],
    )
    rep = run_mesh(Workspace(workspace), output, opts)
    console.info(
        f"mesh ({rep.method}): {rep.num_vertices} vertices, {rep.num_triangles} triangles, "
        f"voxel {rep.voxel_size:.4g}"
    )
    _emit(as_json, asdict(rep), [rep.output])


@cli.command("import-poses")
@click.argument("source", type=click.Path(exists=True, path_type=Path))
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--images",
    "images_dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="The image folder you will give to `deepmvs sfm` (names in the model are relative to it).",
)
def import_poses_cmd(source: Path, out: Path, images_dir: Path | None) -> None:
    """Convert MVSNet cams/ or a NeRF transforms.json into a COLMAP model folder for --known-poses.

    \b
    Examples:
      deepmvs import-poses scan/cams poses_model/ --images scan/images
      deepmvs import-poses transforms.json poses_model/ --images frames/
      deepmvs sfm frames/ -w ws --known-poses poses_model/
    """
    from .poses_io import detect_pose_format, known_poses_to_model

    fmt = detect_pose_format(source)
    path = known_poses_to_model(source, out, images_dir)
    console.info(f"import-poses: {fmt} -> {path}")
    click.echo(str(path))
