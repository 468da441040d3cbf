"""``deepmvs eval``: scoring depth maps against ground truth (runs in :mod:`..eval`, metrics in
:mod:`..metrics`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from ..core import console
from ..core.errors import InputError
from ..core.settings import DEFAULT_METHOD, DepthOptions
from .base import command
from .options import settings_options, to_settings


@command("eval")
@click.option(
    "--demon",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="A DPSNet/DeMoN-format sample, or a folder of them (view 0 = reference, given poses).",
)
@click.option(
    "-w",
    "--workspace",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="A workspace to score (with --gt).",
)
@click.option(
    "--gt",
    "gt_dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="Folder of GT z-depth maps <image name>.npy (model units, 0 = none) for --workspace.",
)
@click.option(
    "--method",
    "methods",
    multiple=True,
    help="classical | deepmvs, repeatable (side by side). Workspace default: its existing depth maps.",
)
@click.option(
    "--model",
    "models",
    multiple=True,
    help="deepmvs: lite | paper | a weights file; repeatable (one column each).",
)
@click.option(
    "--min-depth", type=click.FloatRange(min=0), default=None, help="DeMoN default 0.5 (max disparity 2)."
)
@click.option(
    "--max-depth", type=click.FloatRange(min=0, min_open=True), default=None, help="DeMoN default 10."
)
@settings_options(
    DepthOptions,
    only=(
        "num_disparities",
        "max_megapixels",
        "image_height",
        "max_disparity",
        "num_neighbors",
        "device",
        "aggregate",
        "use_crf",
        "subplane",
        "two_pass_range",
        "match_stride",
        "crf_stride",
    ),
)
@click.option(
    "--thresholds",
    default=None,
    help="Comma-separated disparity-error thresholds of the completeness curve (default 0.005 .. 0.2).",
)
@click.option(
    "--border", type=click.IntRange(min=0), default=0, show_default=True, help="Ignore this many pixels."
)
@click.option("--no-rephoto", is_flag=True, help="Skip the photometric error.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Only the first N samples / images.")
@click.option(
    "-o",
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("deepmvs-eval"),
    show_default=True,
    help="Folder for results.json, completeness.png and the working workspaces.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout (no table).")
def eval_cmd(
    demon: Path | None,
    workspace: Path | None,
    gt_dir: Path | None,
    methods: tuple[str, ...],
    models: tuple[str, ...],
    out: Path,
    as_json: bool,
    **kw: Any,
) -> None:
    """Score depth maps: geometric, photometric (rephotography) and completeness errors (the paper's)
    plus abs_rel, abs_diff, sq_rel, rmse, rmse_log, a1/a2/a3; per image, then averaged.

    \b
    Examples:
      deepmvs eval --demon samples/ --method classical --method deepmvs --model runs/lite/final.pt
      deepmvs eval --demon samples/ --method deepmvs --model runs/lite/best.pt --model runs/lite/final.pt
      deepmvs eval -w ws --gt gt_depth/
      deepmvs eval -w ws --gt gt_depth/ --method classical --json
    """
    from ..core.workspace import Workspace
    from ..evaluation.runs import (
        DEFAULT_THRESHOLDS,
        EvalOptions,
        evaluate_demon,
        evaluate_workspace,
        summarise,
        write_results,
    )

    if (demon is None) == (workspace is None):
        raise InputError("give either --demon DIR or --workspace WS with --gt DIR")
    if workspace is not None and gt_dir is None:
        raise InputError("--workspace needs --gt DIR (GT depth maps <image name>.npy)")
    thresholds = DEFAULT_THRESHOLDS
    if kw["thresholds"]:
        try:
            thresholds = tuple(sorted(float(x) for x in kw["thresholds"].split(",") if x.strip()))
        except ValueError as exc:
            raise InputError(f"--thresholds {kw['thresholds']!r}: comma-separated numbers") from exc
        if not thresholds:
            raise InputError("--thresholds needs at least one value")
    dopt = to_settings(DepthOptions, kw)
    opts = EvalOptions(
        methods=tuple(methods) or (DEFAULT_METHOD,),
        models=tuple(models),
        depth=dopt,
        min_depth=kw["min_depth"],
        max_depth=kw["max_depth"],
        thresholds=thresholds,
        border=kw["border"],
        rephoto=not kw["no_rephoto"],
        limit=kw["limit"],
    )
    work = out / "work"
    if demon is not None:
        rows = evaluate_demon(demon, work, opts)
        title = f"{demon.name}"
    else:
        assert workspace is not None and gt_dir is not None
        rows = evaluate_workspace(Workspace(workspace), gt_dir, work, opts, tuple(methods) or None)
        title = f"{workspace.name}"
    summary = summarise(rows, thresholds)
    files = write_results(out, rows, summary, title)
    if as_json:
        from ..evaluation.runs import clean

        click.echo(json.dumps(clean({"summary": summary, "images": rows, **files}), indent=2))
        return
    _print_tables(summary)
    plots = ", ".join(v for k, v in files.items() if k != "results")
    console.info(f"eval: {files['results']}, plots {plots}")


def _print_tables(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    from ..evaluation.runs import HEADLINE_THRESHOLDS, METRIC_KEYS

    out = Console(file=sys.stdout, soft_wrap=False)
    methods = summary["methods"]
    t = Table(title="mean over images")
    t.add_column("metric")
    for m in methods:
        t.add_column(m, justify="right")
    for k in [*METRIC_KEYS, *[f"compl@{x:g}" for x in HEADLINE_THRESHOLDS], "abs_rel@conf50", "images"]:
        t.add_row(k, *[_f(summary["mean"][m].get(k)) for m in methods])
    out.print(t)
    if summary.get("sparsification"):
        fr = summary["sparsification_fractions"]
        s_t = Table(title="sparsification: abs_rel of the most confident fraction of pixels")
        s_t.add_column("method")
        for f in fr:
            s_t.add_column(f"{f:.0%}", justify="right")
        for m, ys in summary["sparsification"].items():
            s_t.add_row(m, *[_f(y) for y in ys])
        out.print(s_t)
    groups = [g for g in summary["groups"] if g != "all"]
    if len(groups) > 1 or (groups and groups[0] != "other"):
        g_t = Table(title="per group (abs_rel / geo / photo)")
        g_t.add_column("group")
        for m in methods:
            g_t.add_column(m, justify="right")
        for g in groups:
            cells = []
            for m in methods:
                r = summary["groups"][g].get(m)
                cells.append("-" if r is None else f"{_f(r['abs_rel'])} / {_f(r['geo'])} / {_f(r['photo'])}")
            n = max((r["images"] for r in summary["groups"][g].values()), default=0)
            g_t.add_row(f"{g} ({n})", *cells)
        out.print(g_t)


def _f(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, int):
        return str(v)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "nan" if x != x else f"{x:.4f}"


COMMANDS = [eval_cmd]
