"""Sky and scene error on synthetic outdoor scenes: how often is sky labelled "infinity" (disparity 0)?

Usage: .venv/bin/python benchmarks/sky.py [--model PATH] [--seeds 11,12,13]
Each seed: an outdoor scene (make_scene, 5 views at 320 x 240), reference view 2 with 4 neighbours,
max disparity from the sparse-point rule of `deepmvs select` replaced by 1.33 x the 99th percentile
of the true disparity (as benchmarks/multiview.py). Prints, per method: the fraction of sky pixels whose
refined disparity is exactly 0, the fraction of scene pixels wrongly set to 0, and abs_rel / a1 on the
scene pixels (prediction 0 counts as the far end, like `deepmvs eval`).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from deepmvs_cli.core.settings import DepthOptions, SelectOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import image_metrics
from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
from deepmvs_cli.evaluation.synthetic import make_scene
from deepmvs_cli.io.depthmap import DepthMap
from deepmvs_cli.mvs.stages import run_depth
from deepmvs_cli.sfm.select import run_select


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None, help="deepmvs weights (default: the shipped residual)")
    ap.add_argument("--seeds", default="11,12,13")
    args = ap.parse_args()
    print(f"{'seed':>4s} {'method':9s} {'sky->0':>7s} {'scene->0':>8s} {'abs_rel':>8s} {'a1':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        for seed in (int(s) for s in args.seeds.split(",")):
            sc = make_scene(seed=seed, num_views=5, width=320, height=240)
            views = [sc.views[2]] + [v for i, v in enumerate(sc.views) if i != 2]
            sample = PosedSample(
                [v.name for v in views],
                [v.image for v in views],
                [v.camera for v in views],
                [v.depth for v in views],
            )
            depth = views[0].depth
            top = float(max(np.quantile(1 / v.depth[v.depth > 0], 0.99) for v in views)) * 1.333333
            for method in ("classical", "deepmvs"):
                ws = Workspace(Path(tmp) / f"{seed}-{method}")
                write_posed_workspace(ws, sample)
                run_select(ws, SelectOptions())
                opts = DepthOptions(method=method, image_height=240, max_disparity=top, num_neighbors=4)
                if method == "deepmvs" and args.model:
                    opts.method_options["model"] = args.model
                run_depth(ws, [views[0].name], False, opts)
                disp = DepthMap.load(ws.depth_path(views[0].name)).disparity
                sky, scene = depth == 0, depth > 0
                m = image_metrics(disp, depth, min_depth=1e-6, max_depth=float(depth.max()))
                print(
                    f"{seed:4d} {method:9s} {np.mean(disp[sky] == 0) if sky.any() else float('nan'):7.3f} "
                    f"{np.mean(disp[scene] == 0):8.3f} {m['abs_rel']:8.3f} {m['a1']:6.3f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
