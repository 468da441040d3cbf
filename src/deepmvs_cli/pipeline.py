"""Whole-pipeline runs: ``deepmvs run`` (resumable) and ``deepmvs demo`` (scored: :mod:`.evaluation.runs`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from .core import console
from .core.settings import DepthOptions, FuseOptions, SelectOptions, SfmOptions
from .core.workspace import Workspace, workspace_lock
from .fusion.fuse import run_fuse
from .mvs.stages import run_depth
from .sfm.select import run_select


def run_pipeline(
    images: Path,
    ws: Workspace,
    output: Path | None,
    sfm_options: SfmOptions,
    select_options: SelectOptions,
    depth_options: DepthOptions,
    fuse_options: FuseOptions,
    overwrite: bool = False,
) -> dict[str, Any]:
    """sfm -> select -> depth --all -> fuse, each step skipped where its output exists (unless overwrite)."""
    from .sfm.reconstruction import run_sfm

    t: dict[str, float] = {}

    def step(i: int, name: str, fn):  # noqa: ANN001, ANN202 - a timed pipeline step
        console.info(f"[bold]{i}/4 {name}[/bold]")
        t0 = time.perf_counter()
        out = fn()
        t[name] = time.perf_counter() - t0
        return out

    def select() -> None:
        if overwrite or not ws.views_path.exists():
            run_select(ws, select_options)
        else:
            console.info("select: views.json exists (use --overwrite to redo)")

    # one lock across the steps (each step's own lock is re-entrant): no other writer slips in between
    with workspace_lock(ws.root, "run", create=True):
        step(1, "sfm", lambda: run_sfm(images, ws, sfm_options))
        step(2, "select", select)
        rep = step(3, "depth", lambda: run_depth(ws, [], True, depth_options))
        frep = step(4, "fuse", lambda: run_fuse(ws, output, fuse_options))
    return {
        "cloud": frep.output,
        "num_points": frep.num_points,
        "depth_maps": rep.done + rep.skipped,
        "workspace": str(ws.root),
        "timings_s": t,
    }


def run_demo(
    out: Path, device: str = "auto", overwrite: bool = False, num_views: int = 8, seed: int = 0
) -> dict[str, Any]:
    """Generate the default synthetic scene, run the whole pipeline on its photos, evaluate against GT."""
    from .evaluation.synthetic import make_scene, write_scene

    t0 = time.perf_counter()
    out = Path(out)
    scene_dir = out / "scene"
    if overwrite or not (scene_dir / "sparse").exists():
        console.info(f"demo: rendering a synthetic scene ({num_views} views, seed {seed}) into {scene_dir}")
        write_scene(make_scene(seed=seed, num_views=num_views), scene_dir)
    ws = Workspace(out / "ws")
    res = run_pipeline(
        scene_dir / "images",
        ws,
        None,
        SfmOptions(matcher="exhaustive", single_camera=True, camera_model="PINHOLE", overwrite=overwrite),
        SelectOptions(),
        DepthOptions(device=device, image_height=480, overwrite=overwrite),
        FuseOptions(),
        overwrite,
    )
    from .evaluation.runs import evaluate_against_synth

    ev = evaluate_against_synth(ws, scene_dir, Path(res["cloud"]))
    res.update(
        seconds=time.perf_counter() - t0,
        depth_dir=str(ws.depth_dir),
        logs_dir=str(ws.logs_dir),
        evaluation=(
            f"accuracy {ev['accuracy']:.1%}, completeness {ev['completeness']:.1%} "
            f"at {ev['tolerance']:.3g} units (1% of the scene extent)"
        ),
        metrics=ev,
    )
    return res
