"""Does error get worse from N = 1 to more neighbours? Multi-view sets with GT depth, given poses.

Usage: .venv/bin/python benchmarks/multiview.py [--method classical] [--model PATH] [--image-height 480]
       [--aggregate none|sgm|guided]
Sets: ../shared/data/mvs2d_scannet_scene0708 (3 frames: N = 1, 2), slambook2_rgbd5/kinect_ch5 (5 frames:
N = 1, 2, 4; first frame = reference), and a synthetic scene (seed 11, 6 views at 320 x 240: N = 1, 2, 4;
every view a reference). Max disparity 2 (min depth 0.5) for the real sets, the sparse-point rule
for the synthetic one; GT masked to [0.5, 10] m for the real sets.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import EvalOptions, evaluate_workspace, summarise
from deepmvs_cli.evaluation.samples import (
    PosedSample,
    load_scannet_mvs2d,
    load_tum_style_rgbd,
    write_posed_workspace,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _sets(tmp: Path) -> list[tuple[str, PosedSample, list[int], dict]]:
    out = []
    if (DATA / "mvs2d_scannet_scene0708").is_dir():
        out.append(
            (
                "scannet0708",
                load_scannet_mvs2d(DATA / "mvs2d_scannet_scene0708"),
                [1, 2],
                {"max_disparity": 2.0, "min_depth": 0.5, "max_depth": 10.0},
            )
        )
    if (DATA / "slambook2_rgbd5" / "kinect_ch5").is_dir():
        K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
        s = load_tum_style_rgbd(DATA / "slambook2_rgbd5" / "kinect_ch5", K, 1000.0, ".pgm")
        s.depths = [s.depths[0]] + [None] * (len(s.depths) - 1)
        out.append(("kinect_ch5", s, [1, 2, 4], {"max_disparity": 2.0, "min_depth": 0.5, "max_depth": 10.0}))
    from deepmvs_cli.evaluation.synthetic import make_scene

    sc = make_scene(seed=11, num_views=6, width=320, height=240)
    s = PosedSample(
        [v.name for v in sc.views],
        [v.image for v in sc.views],
        [v.camera for v in sc.views],
        [v.depth for v in sc.views],
    )
    top = float(max(np.quantile(1 / v.depth[v.depth > 0], 0.99) for v in sc.views)) * 1.333333
    out.append(("synthetic", s, [1, 2, 4], {"max_disparity": top, "min_depth": None, "max_depth": None}))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="classical")
    ap.add_argument("--model", default=None)
    ap.add_argument("--image-height", type=int, default=480)
    ap.add_argument("--num-disparities", type=int, default=None, help="sweep planes D (default: depth's)")
    ap.add_argument("--aggregate", default="guided", choices=["none", "sgm", "guided"])
    args = ap.parse_args()
    print(f"method {args.method} {args.model or ''} aggregate {args.aggregate}")
    print(f"{'set':12s} {'N':>3s} {'abs_rel':>8s} {'geo':>8s} {'a1':>6s} {'images':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name, sample, ns, rng in _sets(Path(tmp)):
            ws = Workspace(Path(tmp) / name / "ws")
            write_posed_workspace(ws, sample)
            gt = Path(tmp) / name / "gt"
            gt.mkdir()
            for n, d in zip(sample.names, sample.depths, strict=True):
                if d is not None:
                    np.save(gt / f"{n}.npy", d)
            for N in ns:
                depth = DepthOptions(
                    method=args.method,
                    image_height=min(args.image_height, sample.images[0].shape[0]),
                    num_neighbors=N,
                    num_disparities=args.num_disparities,  # None: the matcher's own count
                    max_disparity=rng["max_disparity"],
                    aggregate=args.aggregate,
                )
                if args.model:
                    depth = dataclasses.replace(depth, method_options={"model": args.model})
                opts = EvalOptions(
                    methods=(args.method,),
                    models=(args.model,) if args.model else (),
                    depth=depth,
                    min_depth=rng["min_depth"],
                    max_depth=rng["max_depth"],
                    rephoto=False,
                )
                rows = evaluate_workspace(ws, gt, Path(tmp) / name / f"work{N}", opts, (args.method,))
                m = next(iter(summarise(rows, opts.thresholds)["mean"].values()))
                print(
                    f"{name:12s} {N:3d} {m['abs_rel']:8.3f} {m['geo']:8.4f} {m['a1']:6.3f} {m['images']:6d}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
