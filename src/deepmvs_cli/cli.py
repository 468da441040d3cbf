"""The ``deepmvs`` command line: a thin click layer over the stage functions.

Data (paths, JSON) goes to stdout; logs and progress go to stderr. Exit codes: 0 ok, 1 a step
failed, 2 usage or bad input. Library errors (:mod:`deepmvs_cli.errors`) become one red line here.
"""

from __future__ import annotations

import errno
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
from rich.markup import escape

from . import __version__, console
from .constants import DEFAULT_METHOD
from .errors import DeepMVSError, InputError
from .workspace import DEFAULT_WORKSPACE, Workspace


class DeepMVSGroup(click.Group):
    """Maps :class:`DeepMVSError` to a one-line message and its exit code."""

    command_class = None  # set below, once DeepMVSCommand exists

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except DeepMVSError as exc:
            console.console.print(f"[bold red]error:[/bold red] {escape(str(exc))}")
            ctx.exit(exc.exit_code)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
                raise
            where = exc.filename or "the workspace"
            why = "the disk is full" if exc.errno != errno.EROFS else "the file system is read-only"
            console.console.print(
                f"[bold red]error:[/bold red] {escape(f'cannot write {where}: {why}')} "
                "(finished files are complete; free space or choose another -w, then rerun)"
            )
            ctx.exit(1)
        except Terminated:
            console.console.print(
                "[bold red]terminated[/bold red] (SIGTERM; finished files are complete; rerun to resume)"
            )
            ctx.exit(143)
        except KeyboardInterrupt:
            console.console.print(
                "[bold red]interrupted[/bold red] (finished files are complete; rerun to resume)"
            )
            ctx.exit(130)


class Terminated(KeyboardInterrupt):
    """SIGTERM, unwound like Ctrl-C (temporary files removed, nothing half-written), exit code 143."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated()


CONFIG_NAME = "deepmvs.toml"


def _find_workspace(args: list[str]) -> Path:
    """The workspace a command line names (before click parses it), for ``WS/deepmvs.toml``."""
    for i, a in enumerate(args):
        if a in ("-w", "--workspace") and i + 1 < len(args):
            return Path(args[i + 1])
        if a.startswith("--workspace="):
            return Path(a.split("=", 1)[1])
        if a.startswith("-w") and len(a) > 2:
            return Path(a[2:])
    return Path(os.environ.get("DEEPMVS_WORKSPACE", DEFAULT_WORKSPACE))


def _load_toml(path: Path) -> dict[str, Any]:
    import tomllib

    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"config file {path} is not UTF-8 text ({exc.reason}); save it as UTF-8") from exc
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"cannot read config file {path}: {exc}") from exc


class DeepMVSCommand(click.Command):
    """A command whose defaults come from config files: ``--config FILE`` (global option) over
    ``WS/deepmvs.toml``; flags override both. Tables are command names, keys are option names
    (``[depth] neighbors = 8``; dashes or underscores). Unknown keys are errors."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if not any(a in ("-h", "--help") for a in args):
            merged: dict[str, Any] = {}
            ws_root = _find_workspace(args)
            sources = [ws_root / CONFIG_NAME]
            cfg = (ctx.find_root().obj or {}).get("config")
            if cfg is not None:
                sources.append(cfg)
            for i, src in enumerate(sources):
                if src.is_file():
                    section = self._section(src, _load_toml(src))
                    if i == 0:  # the workspace's own config may not point outside the workspace
                        section = self._inside_workspace(src, ws_root, section)
                    merged.update(section)
            if merged:
                ctx.default_map = {**(ctx.default_map or {}), **merged}
                ctx.meta["deepmvs.config"] = merged
        return super().parse_args(ctx, args)

    def _inside_workspace(self, src: Path, ws_root: Path, section: dict[str, Any]) -> dict[str, Any]:
        """Path options of ``WS/deepmvs.toml``: relative values are taken inside the workspace, and a
        value that resolves outside it is refused (a workspace someone else made must not write over
        the user's files); paths outside are for the command line or ``--config FILE``."""
        paths = {
            p.name for p in self.params if isinstance(p, click.Option) and isinstance(p.type, click.Path)
        }
        out = dict(section)
        for name, value in section.items():
            if name not in paths or not isinstance(value, str):
                continue
            p = Path(value).expanduser()
            p = p if p.is_absolute() else ws_root / p
            if not Workspace(ws_root).contains(p):
                raise InputError(
                    f"{src}: [{self.name}] {name} = {value!r} points outside the workspace {ws_root}; a "
                    "workspace's deepmvs.toml may only name paths inside it (give the path on the command "
                    "line instead)"
                )
            out[name] = str(p)
        return out

    def _section(self, src: Path, doc: dict[str, Any]) -> dict[str, Any]:
        known = set(getattr(click.get_current_context().find_root().command, "commands", {}) or ())
        unknown = sorted(k for k in doc if known and k not in known)
        if unknown:
            raise InputError(
                f"{src}: unknown table [{unknown[0]}]; tables are command names ({', '.join(sorted(known))})"
            )
        table = doc.get(self.name or "", {})
        if not isinstance(table, dict):
            raise InputError(f"{src}: [{self.name}] must be a table of option = value")
        names: dict[str, str] = {}
        for p in self.params:
            if isinstance(p, click.Option) and p.name:
                names[p.name] = p.name
                for o in p.opts + p.secondary_opts:
                    names[o.lstrip("-").replace("-", "_")] = p.name
        out = {}
        for key, value in table.items():
            name = names.get(key.replace("-", "_"))
            if name is None:
                raise InputError(
                    f"{src}: [{self.name}] has no option {key!r}; see `deepmvs {self.name} --help`"
                )
            param = next(p for p in self.params if p.name == name)
            if isinstance(param.type, click.types.IntParamType) and not (
                isinstance(value, int) and not isinstance(value, bool)
            ):
                raise InputError(f"{src}: [{self.name}] {key} = {value!r} must be a whole number")
            out[name] = value
        return out


DeepMVSGroup.command_class = DeepMVSCommand


def workspace_option(f: Callable) -> Callable:
    return click.option(
        "-w",
        "--workspace",
        type=click.Path(file_okay=False, path_type=Path),
        default=DEFAULT_WORKSPACE,
        show_default=True,
        envvar="DEEPMVS_WORKSPACE",
        show_envvar=True,
        help="Workspace folder (COLMAP-compatible layout).",
    )(f)


def overwrite_option(f: Callable) -> Callable:
    return click.option("--overwrite", is_flag=True, help="Redo outputs that already exist.")(f)


def json_option(f: Callable) -> Callable:
    return click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")(f)


def sfm_options(f: Callable) -> Callable:
    for opt in reversed(
        [
            click.option(
                "--matcher",
                type=click.Choice(["exhaustive", "sequential"]),
                default="exhaustive",
                show_default=True,
            ),
            click.option(
                "--camera-model",
                default="SIMPLE_RADIAL",
                show_default=True,
                help="COLMAP camera model for SfM.",
            ),
            click.option("--single-camera", is_flag=True, help="All images share one camera."),
            click.option("--max-image-size", type=click.IntRange(min=100), default=2000, show_default=True),
            click.option(
                "--known-poses",
                type=click.Path(exists=True, path_type=Path),
                default=None,
                help="Trusted poses (COLMAP model folder, MVSNet cams/ folder or transforms.json): "
                "triangulate instead of mapping.",
            ),
        ]
    ):
        f = opt(f)
    return f


def select_options(f: Callable) -> Callable:
    for opt in reversed(
        [
            click.option("--max-neighbors", type=click.IntRange(min=1), default=16, show_default=True),
            click.option(
                "--quantile", type=click.FloatRange(0, 1, min_open=True), default=0.99, show_default=True
            ),
            click.option(
                "--stretch", type=click.FloatRange(min=0, min_open=True), default=1.333333, show_default=True
            ),
        ]
    ):
        f = opt(f)
    return f


def ref_options(f: Callable) -> Callable:
    f = click.option("--all", "all_views", is_flag=True, help="Every registered image.")(f)
    return click.option(
        "--ref",
        "refs",
        multiple=True,
        help="Reference image id or name; repeatable; '-' reads ids/names from stdin.",
    )(f)


def dense_options(f: Callable) -> Callable:
    for opt in reversed(
        [
            click.option(
                "--method",
                type=click.Choice(["classical", "deepmvs"]),
                default=DEFAULT_METHOD,
                show_default=True,
                help="Matcher: the DeepMVS network or classical ZNCC.",
            ),
            click.option(
                "--model",
                default="lite",
                show_default=True,
                help="deepmvs: preset (lite, paper, paper-stage1) or a weights file PATH.",
            ),
            click.option(
                "--mode",
                type=click.Choice(["full", "tiled"]),
                default="full",
                show_default=True,
                help="deepmvs paper presets: whole-image patch matching, or the paper's 128/64 tiles.",
            ),
            click.option(
                "--vgg-weights",
                type=click.Path(exists=True, dir_okay=False, path_type=Path),
                default=None,
                help="deepmvs paper preset: torchvision VGG-19 weights file (default: the torch hub cache).",
            ),
            click.option(
                "--vgg-input",
                type=click.Choice(["imagenet", "raw"]),
                default=None,
                help="deepmvs: VGG input normalisation (raw for the authors' released checkpoint).",
            ),
            click.option("--num-disparities", type=click.IntRange(min=2), default=100, show_default=True),
            click.option(
                "--image-height",
                type=click.IntRange(min=0),
                default=540,
                show_default=True,
                help="Shrink taller images to this height (never enlarges; 0: keep), intrinsics scaled.",
            ),
            click.option(
                "--max-disparity",
                type=float,
                default=None,
                help="Override the estimated maximum disparity (1/depth).",
            ),
            click.option(
                "--neighbors",
                "num_neighbors",
                type=click.IntRange(1, 16),
                default=4,
                show_default=True,
                help="Neighbours used per reference (best ranked first).",
            ),
            click.option(
                "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True
            ),
        ]
    ):
        f = opt(f)
    return f


def refine_options(f: Callable) -> Callable:
    f = click.option("--no-crf", is_flag=True, help="Skip DenseCRF: take the argmax of the posterior.")(f)
    f = click.option(
        "--aggregate",
        type=click.Choice(["none", "sgm", "guided"]),
        default="guided",
        show_default=True,
        help="Cost aggregation before the CRF/argmax: guided cost filtering, semi-global (8 paths) or none.",
    )(f)
    return click.option("--no-subplane", is_flag=True, help="Keep plane-quantised disparities only.")(f)


def range_option(f: Callable) -> Callable:
    from .depth import DepthOptions

    return click.option(
        "--refine-range/--no-refine-range",
        default=DepthOptions.refine_range,
        show_default=True,
        help="Second pass over the disparity range the first pass answered (when much narrower).",
    )(f)


def fuse_options(f: Callable) -> Callable:
    for opt in reversed(
        [
            click.option(
                "--min-views",
                type=click.IntRange(min=0),
                default=2,
                show_default=True,
                help="Other views that must agree with a point.",
            ),
            click.option("--max-reproj-error", type=click.FloatRange(min=0), default=2.0, show_default=True),
            click.option(
                "--max-depth-error",
                type=click.FloatRange(min=0),
                default=0.01,
                show_default=True,
                help="Relative depth error.",
            ),
            click.option("--min-confidence", type=click.FloatRange(0, 1), default=0.0, show_default=True),
            click.option("--voxel-size", type=click.FloatRange(min=0, min_open=True), default=None),
        ]
    ):
        f = opt(f)
    return f


def cloud_output_option(f: Callable) -> Callable:
    return click.option(
        "-o",
        "--output",
        type=click.Path(dir_okay=False, path_type=Path),
        default=None,
        help="Output PLY of the fused cloud (default WS/fused.ply).",
    )(f)


def max_normal_error_option(f: Callable) -> Callable:
    return click.option(
        "--max-normal-error",
        type=click.FloatRange(min=0),
        default=10.0,
        show_default=True,
        help="COLMAP fusion (--backend colmap / export --fuse): normal consistency in degrees.",
    )(f)


def _read_refs(refs: tuple[str, ...]) -> list[str]:
    out: list[str] = []
    for r in refs:
        if r == "-":
            out.extend(tok for line in sys.stdin for tok in line.split())
        else:
            out.append(r)
    return out


def _depth_options(kw: dict[str, Any], overwrite: bool):  # noqa: ANN202
    from .depth import DepthOptions

    method_options: dict[str, Any] = {}
    if kw["method"] == "deepmvs":
        method_options = {
            "model": kw["model"],
            "mode": kw["mode"],
            "vgg_weights": kw["vgg_weights"],
            "vgg_input": kw["vgg_input"],
            "device": kw["device"],
        }
    return DepthOptions(
        method=kw["method"],
        method_options=method_options,
        num_disparities=kw["num_disparities"],
        image_height=kw["image_height"] or None,
        max_disparity=kw["max_disparity"],
        num_neighbors=kw["num_neighbors"],
        use_crf=not kw.get("no_crf", False),
        aggregate=kw.get("aggregate", "guided"),
        subplane=not kw.get("no_subplane", False),
        device=kw["device"],
        overwrite=overwrite,
        refine_range=kw.get("refine_range", DepthOptions.refine_range),
    )


def _fuse_options(kw: dict[str, Any]):  # noqa: ANN202
    from .fuse import FuseOptions

    return FuseOptions(
        min_views=kw["min_views"],
        max_reproj_error=kw["max_reproj_error"],
        max_depth_error=kw["max_depth_error"],
        min_confidence=kw["min_confidence"],
        voxel_size=kw["voxel_size"],
    )


def _sfm_options(kw: dict[str, Any], overwrite: bool):  # noqa: ANN202
    from .sfm import SfmOptions

    return SfmOptions(
        matcher=kw["matcher"],
        camera_model=kw["camera_model"],
        single_camera=kw["single_camera"],
        max_image_size=kw["max_image_size"],
        known_poses=kw["known_poses"],
        overwrite=overwrite,
    )


def _select_options(kw: dict[str, Any]):  # noqa: ANN202
    from .select_views import SelectOptions

    return SelectOptions(max_neighbors=kw["max_neighbors"], quantile=kw["quantile"], stretch=kw["stretch"])


def _emit(as_json: bool, payload: dict[str, Any], lines: list[str]) -> None:
    if as_json:
        click.echo(json.dumps(payload, indent=2, default=str))
    else:
        for line in lines:
            click.echo(line)


@click.group(
    cls=DeepMVSGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}
)
@click.version_option(__version__, prog_name="deepmvs")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
@click.option("-v", "--verbose", is_flag=True, help="More detail on stderr.")
@click.option(
    "--config",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help=f"TOML file of option defaults per command (over WS/{CONFIG_NAME}; flags override both).",
)
@click.pass_context
def cli(ctx: click.Context, quiet: bool, verbose: bool, config: Path | None) -> None:
    """DeepMVS multi-view stereo: photos -> SfM -> disparity maps -> fused point cloud.

    \b
    Typical use:
      deepmvs sfm photos/ -w ws
      deepmvs select -w ws
      deepmvs depth --all -w ws          (or --ref 12, --ref IMG_0012.jpg)
      deepmvs fuse -w ws -o cloud.ply
    or all at once:  deepmvs run photos/ -w ws -o cloud.ply
    """
    console.set_verbosity(0 if quiet else 2 if verbose else 1)
    ctx.obj = {"config": config}


@cli.command()
@click.argument("images", type=click.Path(path_type=Path))
@workspace_option
@sfm_options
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
    from .sfm import run_sfm

    ws = Workspace(workspace)
    res = run_sfm(images, ws, _sfm_options(kw, overwrite))
    _emit(as_json, {"workspace": str(ws.root), **vars(res)}, [str(ws.sparse_dir)])


@cli.command("select")
@workspace_option
@select_options
@json_option
def select_cmd(workspace: Path, as_json: bool, **kw: Any) -> None:
    """Rank neighbours by shared sparse points and estimate each view's disparity range -> views.json.

    \b
    Example:
      deepmvs select -w ws --max-neighbors 8
    """
    from .select_views import run_select

    ws = Workspace(workspace)
    doc = run_select(ws, _select_options(kw))
    n_fb = sum(v["neighbor_rule"] != "shared_points" for v in doc["views"])
    n_nr = sum(v["max_disparity"] is None for v in doc["views"])
    console.info(
        f"select: {len(doc['views'])} views; pose-rule fallback for {n_fb}; no disparity range for {n_nr}"
    )
    _emit(as_json, doc, [str(ws.views_path)])


def _dense_command(
    step: str, runner_name: str, doc: str, with_refine: bool, with_range: bool = False
) -> None:
    def command(
        workspace: Path, refs: tuple[str, ...], all_views: bool, overwrite: bool, as_json: bool, **kw: Any
    ) -> None:
        from . import depth as depth_mod

        ws = Workspace(workspace)
        rep = getattr(depth_mod, runner_name)(ws, _read_refs(refs), all_views, _depth_options(kw, overwrite))
        path_of = {"sweep": ws.sweep_path, "infer": ws.probs_path}.get(step, ws.depth_path)
        names = rep.done + rep.skipped
        _emit(
            as_json,
            {
                "done": rep.done,
                "skipped": rep.skipped,
                "timings_s": rep.timings,
                "outputs": [str(path_of(n)) for n in names],
            },
            [str(path_of(n)) for n in names],
        )

    command.__doc__ = doc
    f: Callable = command
    f = json_option(f)
    f = overwrite_option(f)
    if with_refine:
        f = refine_options(f)
    if with_range:
        f = range_option(f)
    f = dense_options(f)
    f = ref_options(f)
    f = workspace_option(f)
    cli.command(step)(f)


_dense_command(
    "sweep",
    "run_sweep",
    """Compute and store plane-sweep volumes (uint8) in WS/sweep.

    \b
    Example:
      deepmvs sweep --ref 3 -w ws
    """,
    False,
)
_dense_command(
    "infer",
    "run_infer",
    """Run the matcher: per-plane log-probabilities in WS/probs.

    \b
    Example:
      deepmvs infer --ref 3 -w ws --method classical
    """,
    False,
)
_dense_command(
    "refine",
    "run_refine",
    """DenseCRF refinement of WS/probs into WS/depth (--no-crf: argmax).

    \b
    Example:
      deepmvs refine --ref 3 -w ws
    """,
    True,
)
_dense_command(
    "depth",
    "run_depth",
    """Sweep, infer and refine in one process (no stored intermediates).

    \b
    Examples:
      deepmvs depth --ref 12 -w ws
      deepmvs depth --all -w ws --neighbors 8
      deepmvs depth --ref IMG_0012.jpg --max-disparity 0.5 -w ws
    """,
    True,
    True,
)


@cli.command()
@workspace_option
@cloud_output_option
@fuse_options
@click.option(
    "--backend",
    type=click.Choice(["own", "colmap"]),
    default="own",
    show_default=True,
    help="own: built-in fusion; colmap: pycolmap.stereo_fusion on exported maps (CPU).",
)
@max_normal_error_option
@json_option
def fuse(
    workspace: Path, output: Path | None, backend: str, max_normal_error: float, as_json: bool, **kw: Any
) -> None:
    """Fuse the depth maps into one point cloud (binary PLY with colours and normals).

    \b
    Examples:
      deepmvs fuse -w ws -o cloud.ply --min-views 2
      deepmvs fuse -w ws -o cloud.ply --backend colmap
    """
    if backend == "colmap":
        from .export import fuse_colmap

        rep = fuse_colmap(Workspace(workspace), output, _fuse_options(kw), max_normal_error=max_normal_error)
    else:
        from .fuse import run_fuse

        rep = run_fuse(Workspace(workspace), output, _fuse_options(kw))
    console.info(f"fuse ({backend}): {rep.num_points} points from {rep.num_views} depth maps")
    _emit(as_json, vars(rep), [rep.output])


@cli.command()
@click.argument("images", type=click.Path(path_type=Path))
@workspace_option
@cloud_output_option
@sfm_options
@select_options
@dense_options
@refine_options
@range_option
@fuse_options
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
    from .pipeline import run_pipeline

    res = run_pipeline(
        images,
        Workspace(workspace),
        output,
        _sfm_options(kw, overwrite),
        _select_options(kw),
        _depth_options(kw, overwrite),
        _fuse_options(kw),
        overwrite,
    )
    _emit(as_json, res, [res["cloud"]])


@cli.command()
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
    from .synth import make_scene, write_scene

    t0 = time.perf_counter()
    scene = make_scene(seed=seed, num_views=num_views, width=width, height=height, kind=kind)
    write_scene(scene, out)
    console.info(f"synth: {num_views} views in {time.perf_counter() - t0:.1f} s")
    click.echo(str(out))


@cli.command()
@click.option(
    "-o",
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("deepmvs-demo"),
    show_default=True,
    help="Folder for the demo scene and workspace.",
)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@overwrite_option
def demo(out: Path, device: str, overwrite: bool) -> None:
    """Run the whole pipeline on a generated synthetic scene and report where the results are."""
    from .pipeline import run_demo

    res = run_demo(out, device=device, overwrite=overwrite)
    console.info(
        f"\n[bold green]demo finished[/bold green] in {res['seconds']:.0f} s\n"
        f"  point cloud:     {res['cloud']}\n  depth previews:  {res['depth_dir']}/*.png\n"
        f"  logs:            {res['logs_dir']}\n  accuracy vs GT:  {res['evaluation']}"
    )
    click.echo(res["cloud"])


def main() -> None:
    import signal

    signal.signal(signal.SIGTERM, _on_sigterm)
    cli(prog_name="deepmvs")


if __name__ == "__main__":
    main()

# Commands defined in their own modules register themselves on ``cli``.
from . import cli_export, cli_train, cli_view  # noqa: E402,F401
