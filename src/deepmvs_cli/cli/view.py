"""``deepmvs preview`` and ``deepmvs report``: looking at results without a display.

Data (output paths, JSON) goes to stdout; logs go to stderr.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from ..core import console
from ..core.errors import InputError
from ..core.workspace import Workspace
from .base import command
from .options import json_option, workspace_option


@command("preview")
@click.argument(
    "input_path", metavar="[INPUT]", required=False, type=click.Path(dir_okay=False, path_type=Path)
)
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Output image (.png or .jpg).",
)
@click.option(
    "-w",
    "--workspace",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    envvar="DEEPMVS_WORKSPACE",
    show_envvar=True,
    help="Workspace: its cameras give --view and the automatic viewpoint; INPUT defaults to WS/fused.ply.",
)
@click.option(
    "--view", "view_name", metavar="IMAGE_NAME", default=None, help="Render from this workspace camera."
)
@click.option(
    "--azimuth",
    type=float,
    default=None,
    help="Degrees about the up axis [default: 0 = behind the average camera, or along the middle axis].",
)
@click.option("--elevation", type=float, default=None, help="Degrees above the horizon [default: 30].")
@click.option(
    "--distance",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="From the target, in model units [default: frame the geometry].",
)
@click.option("--width", type=click.IntRange(16, 8192), default=1024, show_default=True)
@click.option(
    "--height",
    type=click.IntRange(16, 8192),
    default=None,
    help="[default: 3/4 of --width, or the --view aspect]",
)
@click.option(
    "--fov", type=click.FloatRange(5, 150), default=55.0, show_default=True, help="Horizontal degrees."
)
@click.option(
    "--point-size",
    type=click.FloatRange(min=0, min_open=True),
    default=1.0,
    show_default=True,
    help="Splat radius factor.",
)
@click.option("--background", default="white", show_default=True, help="white, black, grey or #rrggbb.")
@click.option("--cameras", "show_cameras", is_flag=True, help="Draw the workspace cameras as red frusta.")
@click.option(
    "--sheet", is_flag=True, help="Contact sheet of WS's depth maps instead: image | disparity | confidence."
)
@click.option(
    "--max-views",
    type=click.IntRange(min=1),
    default=12,
    show_default=True,
    help="Rows of the contact sheet.",
)
@json_option
def preview_cmd(
    input_path: Path | None,
    output: Path,
    workspace: Path | None,
    view_name: str | None,
    sheet: bool,
    max_views: int,
    show_cameras: bool,
    as_json: bool,
    **kw: Any,
) -> None:
    """Render a point cloud or mesh (PLY) to an image, headless; or a contact sheet of depth maps.

    \b
    Examples:
      deepmvs preview -w ws -o cloud.png                    (WS/fused.ply, above-behind the cameras)
      deepmvs preview cloud.ply -o cloud.png --azimuth 90 --elevation 20
      deepmvs preview -w ws --view IMG_0012.jpg -o from_cam.png
      deepmvs preview gt_mesh.ply -o mesh.png --width 1600
      deepmvs preview --sheet -w ws -o sheet.png --max-views 8
    """
    from ..evaluation.contact_sheet import contact_sheet
    from ..evaluation.preview import ViewRequest, parse_color, render_file, write_png
    from ..evaluation.render import RenderOptions

    ws = Workspace(workspace) if workspace is not None else None
    if sheet:
        if ws is None:
            raise InputError("--sheet needs a workspace: deepmvs preview --sheet -w WS -o sheet.png")
        if input_path is not None:
            raise InputError("--sheet shows the workspace's depth maps; it takes no INPUT")
        img, shown = contact_sheet(ws, max_views, kw["width"])
        write_png(output, img)
        summary: dict[str, Any] = {
            "output": str(output),
            "views": shown,
            "size": [img.shape[1], img.shape[0]],
        }
        console.info(f"preview: contact sheet of {len(shown)} view(s)")
    else:
        if input_path is None:
            if ws is None:
                raise InputError(
                    "name the PLY to render (deepmvs preview cloud.ply -o out.png) or pass -w WS"
                )
            input_path = ws.fused_path
        if ws is not None and not ws.has_model():
            if view_name is not None:
                ws.require_model()
            console.warn(f"{ws.root} has no sparse model: choosing the viewpoint from the geometry alone")
            ws = None
        req = ViewRequest(
            view=view_name,
            azimuth=kw["azimuth"],
            elevation=kw["elevation"],
            distance=kw["distance"],
            width=kw["width"],
            height=kw["height"],
            fov_deg=kw["fov"],
        )
        opts = RenderOptions(point_size=kw["point_size"], background=parse_color(kw["background"]))
        summary = render_file(input_path, output, req, ws, opts, show_cameras=show_cameras)
        console.info(
            f"preview: {summary['geometry']} -> {summary['size'][0]}x{summary['size'][1]} "
            f"in {summary['timings_s']['total']:.1f} s"
        )
    click.echo(json.dumps(summary, indent=2, default=str) if as_json else str(output))


@command("report")
@workspace_option
@click.option(
    "--gt",
    "gt_dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="Folder of <image name>.npy GT z-depth maps (0 = unknown), e.g. the depth/ of `deepmvs synth`.",
)
@click.option(
    "--gt-scale",
    type=click.Choice(["median", "none"]),
    default="median",
    show_default=True,
    help="Scale predictions to GT by one global median ratio (SfM scale is arbitrary), or not.",
)
@click.option("--max-views", type=click.IntRange(min=0), default=100, show_default=True, help="Views listed.")
@click.option("--no-cloud", is_flag=True, help="Do not render WS/fused.ply.")
@json_option
def report_cmd(
    workspace: Path, gt_dir: Path | None, gt_scale: str, max_views: int, no_cloud: bool, as_json: bool
) -> None:
    """Write a static HTML report of the workspace to WS/report/index.html (viewable offline).

    Shows SfM statistics, step timings, the fused cloud, per-view image | disparity | confidence with
    neighbours, and (with --gt) the completeness curve against ground-truth depth.

    \b
    Examples:
      deepmvs report -w ws
      deepmvs synth scene/ && ... && deepmvs report -w ws --gt scene/depth
    """
    from ..evaluation.report import ReportOptions, build_report

    ws = Workspace(workspace)
    res = build_report(
        ws, ReportOptions(gt_dir=gt_dir, gt_scale=gt_scale, max_views=max_views, cloud=not no_cloud)
    )
    console.info(f"report: {res.num_views} view(s) in {res.timings['total']:.1f} s")
    if as_json:
        click.echo(json.dumps(vars(res), indent=2, default=str))
    else:
        click.echo(res.path)


COMMANDS = [preview_cmd, report_cmd]
