"""Whole-pipeline runs: ``deepmvs run`` (resumable) and ``deepmvs demo``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from . import console
from .depth import DepthOptions, run_depth
from .fuse import FuseOptions, run_fuse
from .select_views import SelectOptions, run_select
from .workspace import Workspace


def run_pipeline(
    images: Path,
    ws: Workspace,
    output: Path | None,
    sfm_options,  # noqa: ANN001 - sfm.SfmOptions (imported lazily: pycolmap start-up)
    select_options: SelectOptions,
    depth_options: DepthOptions,
    fuse_options: FuseOptions,
    overwrite: bool = False,
) -> dict[str, Any]:
    """sfm -> select -> depth --all -> fuse, each step skipped where its output exists (unless overwrite)."""
    from .sfm import run_sfm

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


def evaluate_against_synth(
    ws: Workspace, scene_dir: Path, cloud: Path, tolerance_rel: float = 0.01
) -> dict[str, Any]:
    """Align the workspace model to a synthetic scene's true poses (Sim3 from camera centres) and
    measure the fused cloud against the back-projected GT depth maps.

    ``tolerance_rel`` is a fraction of the scene extent (the GT bounding-box diagonal).
    """
    import open3d as o3d

    from .evaluate import backproject_depth, cloud_accuracy_completeness, sim3_from_centers
    from .sparse import read_model

    est = read_model(ws.sparse_dir)
    gt = read_model(scene_dir / "sparse")
    gt_by_name = {v.name: v for v in gt.views}
    common = [v for v in est.views if v.name in gt_by_name]
    s, R, t = sim3_from_centers(
        np.array([v.camera.center for v in common]),
        np.array([gt_by_name[v.name].camera.center for v in common]),
    )
    pcd = o3d.io.read_point_cloud(str(cloud))
    pts = (s * np.asarray(pcd.points) @ R.T) + t
    gt_pts = np.concatenate(
        [
            backproject_depth(np.load(scene_dir / "depth" / f"{v.name}.npy"), v.camera, stride=4)
            for v in gt.views
        ]
    )
    extent = float(np.linalg.norm(gt_pts.max(0) - gt_pts.min(0)))
    res = cloud_accuracy_completeness(pts, gt_pts, tolerance_rel * extent)
    res.update(scene_extent=extent, registered=len(common), num_views=len(gt.views))
    return res


def run_demo(
    out: Path, device: str = "auto", overwrite: bool = False, num_views: int = 8, seed: int = 0
) -> dict[str, Any]:
    """Generate the default synthetic scene, run the whole pipeline on its photos, evaluate against GT."""
    from .sfm import SfmOptions
    from .synth import make_scene, write_scene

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


def evaluate_posed_sample(
    sample_dir: Path,
    ws: Workspace,
    depth_options: DepthOptions,
    min_depth: float = 0.5,
    max_depth: float = 10.0,
) -> dict[str, Any]:
    """Run the dense pipeline on a DeMoN/DPSNet-format sample with its given poses and score view 0.

    The maximum disparity is 1 / ``min_depth`` unless ``depth_options`` sets one; the GT is masked to
    [min_depth, max_depth] as in the published tables on these sets. The prediction is resized
    (nearest) to the GT resolution.
    """
    import dataclasses

    from .datasets import load_demon_sample, write_posed_workspace
    from .eval import image_metrics

    sample = load_demon_sample(sample_dir)
    write_posed_workspace(ws, sample, overwrite=True)
    run_select(ws, SelectOptions())
    if depth_options.max_disparity is None:
        depth_options = dataclasses.replace(depth_options, max_disparity=1.0 / min_depth)
    t0 = time.perf_counter()
    run_depth(ws, [sample.names[0]], False, dataclasses.replace(depth_options, overwrite=True))
    seconds = time.perf_counter() - t0
    with np.load(ws.depth_path(sample.names[0])) as z:
        disp, conf = z["disparity"], z["confidence"]
    m = image_metrics(disp, sample.depths[0], min_depth=min_depth, max_depth=max_depth, confidence=conf)
    m["seconds"] = seconds
    return m
