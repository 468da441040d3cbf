"""``deepmvs export``, ``deepmvs mesh`` and ``deepmvs import-poses``: results for other tools."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import click

from ..core import console
from ..core.errors import InputError
from ..core.settings import ExportOptions, FuseOptions, MeshOptions
from ..core.workspace import Workspace
from .base import command, emit
from .options import cloud_output_option, json_option, settings_options, to_settings, workspace_option


@command("export")
@workspace_option
@click.option(
    "-f",
    "--format",
    "formats",
    multiple=True,
    required=True,
    help="colmap, pfm, png16, npy, mvsnet; repeatable or comma-separated.",
)
@settings_options(ExportOptions)
@click.option(
    "--fuse", "do_fuse", is_flag=True, help="Then fuse the COLMAP maps with pycolmap.stereo_fusion."
)
@cloud_output_option
@settings_options(FuseOptions, group=None)
@json_option
def export_cmd(
    workspace: Path, formats: tuple[str, ...], do_fuse: bool, output: Path | None, as_json: bool, **kw: Any
) -> None:
    """Export depth maps (and cameras) for COLMAP / OpenMVS, MVSNet-family networks, or as PFM/PNG16/NPY.

    \b
    Examples:
      deepmvs export -w ws --format colmap              (WS/stereo/, for colmap stereo_fusion, OpenMVS)
      deepmvs export -w ws --format pfm,png16 --format npy
      deepmvs export -w ws --format mvsnet              (WS/export/mvsnet: cams/, images/, pair.txt)
      deepmvs export -w ws --format colmap --fuse -o colmap_fused.ply --min-views 2
    """
    from ..fusion.colmap_backend import fuse_colmap
    from ..io.export import parse_formats, run_export

    ws = Workspace(workspace)
    fmts = parse_formats(formats)
    if do_fuse and "colmap" not in fmts:
        raise InputError("--fuse fuses the COLMAP maps: add --format colmap")
    fopts = to_settings(FuseOptions, kw)
    opts = to_settings(ExportOptions, kw, min_confidence=fopts.min_confidence)
    rep = run_export(ws, fmts, opts)
    console.info(f"export: {rep.num_views} views to {', '.join(rep.formats)}")
    payload: dict[str, Any] = asdict(rep)
    lines = list(rep.outputs.values())
    if do_fuse:
        frep = fuse_colmap(
            ws,
            output,
            fopts,
            max_normal_error=fopts.max_normal_error,
            export=False,
            export_options=opts,
        )
        console.info(f"fuse (COLMAP): {frep.num_points} points from {frep.num_views} depth maps")
        payload["fuse"] = asdict(frep)
        lines.append(frep.output)
    emit(as_json, payload, lines)


@command("mesh")
@workspace_option
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Output PLY (default WS/mesh.ply).",
)
@settings_options(MeshOptions)
@json_option
def mesh_cmd(workspace: Path, output: Path | None, as_json: bool, **kw: Any) -> None:
    """Build a triangle mesh: TSDF fusion of the depth maps, or Poisson reconstruction of the fused cloud.

    \b
    Examples:
      deepmvs mesh -w ws -o mesh.ply
      deepmvs mesh -w ws -o mesh.ply --method poisson --density-quantile 0.1
      deepmvs mesh -w ws --voxel-size 0.01 --min-confidence 0.3
    """
    from ..fusion.mesh import run_mesh

    opts = to_settings(MeshOptions, kw)
    rep = run_mesh(Workspace(workspace), output, opts)
    console.info(
        f"mesh ({rep.method}): {rep.num_vertices} vertices, {rep.num_triangles} triangles, "
        f"voxel {rep.voxel_size:.4g}"
    )
    emit(as_json, asdict(rep), [rep.output])


@command("import-poses")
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
    from ..io.pose_import import detect_pose_format, known_poses_to_model

    fmt = detect_pose_format(source)
    path = known_poses_to_model(source, out, images_dir)
    console.info(f"import-poses: {fmt} -> {path}")
    click.echo(str(path))


COMMANDS = [export_cmd, mesh_cmd, import_poses_cmd]
