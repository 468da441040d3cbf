"""The pipeline commands: ``sfm``, ``select``, ``sweep``/``infer``/``refine``/``depth``, ``fuse``,
``run``, plus ``synth`` and ``demo``. Each one parses, calls one stage function, prints its data."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ..core import console
from ..core.settings import DepthOptions, FuseOptions, SelectOptions, SfmOptions
from ..core.workspace import Workspace
from .base import command, emit, read_refs
from .options import (
    cloud_output_option,
    json_option,
    overwrite_option,
    ref_options,
    settings_options,
    to_settings,
    workspace_option,
)


@command("sfm")
@click.argument("images", type=click.Path(path_type=Path))
@workspace_option
@settings_options(SfmOptions)
@overwrite_option
@json_option
def sfm(images: Path, workspace: Path, overwrite: bool, as_json: bool, **kw: Any) -> None:
    """Structure from motion with pycolmap: features, matching, mapping, undistortion.

    \b
    Examples:
      deepmvs sfm photos/ -w ws
      deepmvs sfm frames/ -w ws --matcher sequential --single-camera
      deepmvs sfm photos/ -w ws --known-poses poses_model/
    """
    from ..sfm.reconstruction import run_sfm

    ws = Workspace(workspace)
    res = run_sfm(images, ws, to_settings(SfmOptions, kw, overwrite=overwrite))
    emit(as_json, {"workspace": str(ws.root), **vars(res)}, [str(ws.sparse_dir)])


@command("select")
@workspace_option
@settings_options(SelectOptions)
@json_option
def select(workspace: Path, as_json: bool, **kw: Any) -> None:
    """Rank neighbours by shared sparse points and estimate each view's disparity range -> views.json.

    \b
    Example:
      deepmvs select -w ws --max-neighbors 8
    """
    from ..sfm.select import run_select

    ws = Workspace(workspace)
    doc = run_select(ws, to_settings(SelectOptions, kw))
    n_fb = sum(v["neighbor_rule"] != "shared_points" for v in doc["views"])
    n_nr = sum(v["max_disparity"] is None for v in doc["views"])
    n_fr = sum(v.get("range_rule") == "frustum_points" for v in doc["views"])
    console.info(
        f"select: {len(doc['views'])} views; pose-rule fallback for {n_fb}; range from other views' "
        f"points for {n_fr}; no disparity range for {n_nr}"
    )
    emit(as_json, doc, [str(ws.views_path)])


def _dense_command(step: str, doc: str, groups: tuple[str, ...]) -> click.Command:
    """``sweep``, ``infer``, ``refine`` and ``depth``: the same options (DepthOptions), one runner each."""

    def cmd(
        workspace: Path, refs: tuple[str, ...], all_views: bool, overwrite: bool, as_json: bool, **kw: Any
    ) -> None:
        from ..mvs import stages as depth

        runner = {
            "sweep": depth.run_sweep,
            "infer": depth.run_infer,
            "refine": depth.run_refine,
            "depth": depth.run_depth,
        }[step]
        ws = Workspace(workspace)
        names = read_refs(refs)
        if "-" in refs and not names and not all_views:  # `deepmvs status | deepmvs depth --ref -`: all done
            console.info(f"{step}: no references on stdin: nothing to do")
            emit(as_json, {"done": [], "skipped": [], "timings_s": {}, "outputs": []}, [])
            return
        rep = runner(ws, names, all_views, to_settings(DepthOptions, kw, overwrite=overwrite))
        path_of = {"sweep": ws.sweep_path, "infer": ws.probs_path}.get(step, ws.depth_path)
        outputs = [str(path_of(n)) for n in rep.done + rep.skipped]
        emit(
            as_json,
            {"done": rep.done, "skipped": rep.skipped, "timings_s": rep.timings, "outputs": outputs},
            outputs,
        )

    cmd.__doc__ = doc
    f: Callable = json_option(overwrite_option(cmd))
    for g in reversed((*groups, "shard")):
        f = settings_options(DepthOptions, group=g)(f)
    f = settings_options(DepthOptions)(f)
    return command(step)(ref_options(workspace_option(f)))


sweep = _dense_command(
    "sweep",
    """Compute and store plane-sweep volumes (uint8) in WS/sweep.

    \b
    Example:
      deepmvs sweep --ref 3 -w ws
    """,
    (),
)
infer = _dense_command(
    "infer",
    """Run the matcher: per-plane log-probabilities in WS/probs.

    \b
    Example:
      deepmvs infer --ref 3 -w ws --method classical
    """,
    (),
)
refine = _dense_command(
    "refine",
    """Cost aggregation and DenseCRF refinement of WS/probs into WS/depth (--no-crf: argmax).

    \b
    Example:
      deepmvs refine --ref 3 -w ws
    """,
    ("refine",),
)
depth = _dense_command(
    "depth",
    """Sweep, infer and refine in one process (no stored intermediates).

    \b
    Examples:
      deepmvs depth --ref 12 -w ws
      deepmvs depth --all -w ws --neighbors 8
      deepmvs depth --ref IMG_0012.jpg --max-disparity 0.5 -w ws
    """,
    ("refine", "range", "ray"),
)


@command("fuse")
@workspace_option
@cloud_output_option
@settings_options(FuseOptions)
@click.option(
    "--backend",
    type=click.Choice(["own", "colmap"]),
    default="own",
    show_default=True,
    help="own: built-in fusion; colmap: pycolmap.stereo_fusion on exported maps (CPU).",
)
@settings_options(FuseOptions, group="colmap")
@json_option
def fuse(workspace: Path, output: Path | None, backend: str, as_json: bool, **kw: Any) -> None:
    """Fuse the depth maps into one point cloud (binary PLY with colours and normals).

    \b
    Examples:
      deepmvs fuse -w ws -o cloud.ply --min-views 2
      deepmvs fuse -w ws -o cloud.ply --backend colmap
    """
    from ..fusion.fuse import run_fuse

    rep = run_fuse(Workspace(workspace), output, to_settings(FuseOptions, kw), backend=backend)
    console.info(f"fuse ({backend}): {rep.num_points} points from {rep.num_views} depth maps")
    emit(as_json, vars(rep), [rep.output])


@command("run")
@click.argument("images", type=click.Path(path_type=Path))
@workspace_option
@cloud_output_option
@settings_options(SfmOptions)
@settings_options(SelectOptions)
@settings_options(DepthOptions)
@settings_options(DepthOptions, group="refine")
@settings_options(DepthOptions, group="range")
@settings_options(DepthOptions, group="ray")
@settings_options(FuseOptions)
@overwrite_option
@json_option
def run(
    images: Path, workspace: Path, output: Path | None, overwrite: bool, as_json: bool, **kw: Any
) -> None:
    """All steps in order (sfm, select, depth --all, fuse), resuming whatever is already done.

    \b
    Example:
      deepmvs run photos/ -w ws -o cloud.ply
    """
    from ..pipeline import run_pipeline

    res = run_pipeline(
        images,
        Workspace(workspace),
        output,
        to_settings(SfmOptions, kw, overwrite=overwrite),
        to_settings(SelectOptions, kw),
        to_settings(DepthOptions, kw, overwrite=overwrite),
        to_settings(FuseOptions, kw),
        overwrite,
    )
    emit(as_json, res, [res["cloud"]])


@command("status")
@workspace_option
@settings_options(DepthOptions, only=("shard",))
@json_option
def status(workspace: Path, shard: str | None, as_json: bool) -> None:
    """Which views have a depth map, which are missing or failed (exit 0 either way).

    Prints the missing and failed view names on stdout, so a scheduler can rerun just those.

    \b
    Examples:
      deepmvs status -w ws
      deepmvs status -w ws | deepmvs depth --ref - -w ws        (finish what is left)
      deepmvs status -w ws --shard 3/8 --json
    """
    from ..mvs.status import workspace_status

    st = workspace_status(Workspace(workspace), shard)
    console.info(
        f"status: {len(st.done)} of {st.views} views done, {len(st.missing)} missing, {len(st.failed)} failed"
        + (f"; consistency pending for {len(st.consistency_pending)}" if st.consistency_pending else "")
    )
    emit(as_json, {**vars(st), "complete": st.complete}, st.missing + st.failed)


@command("synth")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--views", "num_views", type=click.IntRange(min=2), default=8, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--width", type=click.IntRange(min=16), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16), default=480, show_default=True)
@click.option("--kind", type=click.Choice(["outdoor", "room"]), default="outdoor", show_default=True)
def synth(out: Path, num_views: int, seed: int, width: int, height: int, kind: str) -> None:
    """Render a synthetic scene: images, exact depth, true poses (COLMAP model), GT mesh.

    \b
    Example:
      deepmvs synth scene/ --views 8 --seed 3 && deepmvs sfm scene/images -w ws
    """
    from ..evaluation.synthetic import make_scene, write_scene

    t0 = time.perf_counter()
    scene = make_scene(seed=seed, num_views=num_views, width=width, height=height, kind=kind)
    write_scene(scene, out)
    console.info(f"synth: {num_views} views in {time.perf_counter() - t0:.1f} s")
    click.echo(str(out))


@command("demo")
@click.option(
    "-o",
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("deepmvs-demo"),
    show_default=True,
    help="Folder for the demo scene and workspace.",
)
@settings_options(DepthOptions, only=("device",))
@overwrite_option
def demo(out: Path, device: str, overwrite: bool) -> None:
    """Run the whole pipeline on a generated synthetic scene and report where the results are."""
    from ..pipeline import run_demo

    res = run_demo(out, device=device, overwrite=overwrite)
    console.info(
        f"\n[bold green]demo finished[/bold green] in {res['seconds']:.0f} s\n"
        f"  point cloud:     {res['cloud']}\n  depth previews:  {res['depth_dir']}/*.png\n"
        f"  logs:            {res['logs_dir']}\n  accuracy vs GT:  {res['evaluation']}"
    )
    click.echo(res["cloud"])


COMMANDS = [sfm, select, sweep, infer, refine, depth, fuse, run, status, synth, demo]
