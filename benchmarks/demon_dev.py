"""abs_rel etc. on ../shared/data/demon_test_dev with the given poses (view 0 = reference).

Usage: .venv/bin/python benchmarks/demon_dev.py [--method classical|deepmvs [--model PATH]]
       [--image-height 480] [--no-crf] [--aggregate none|sgm|guided] [--no-pose-check] [--auto-range]
       [--samples mvs_test_00011,sun3d_test_00004]
Prints one row per sample and the per-group means (GT masked to [0.5, 10] m; max disparity 2, the
protocol range, or with --auto-range the product's own range rule: points triangulated as
``sfm --known-poses`` does, select's range, no --max-disparity).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import evaluate_posed_sample

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "demon_test_dev"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="classical")
    ap.add_argument("--image-height", type=int, default=480)
    ap.add_argument("--no-crf", action="store_true")
    ap.add_argument("--no-subplane", action="store_true")
    ap.add_argument("--aggregate", default="guided", choices=["none", "sgm", "guided"])
    ap.add_argument("--no-pose-check", action="store_true", help="sweep with the given poses as they are")
    ap.add_argument("--model", default=None, help="--method deepmvs: a preset or a weights/checkpoint file")
    ap.add_argument("--auto-range", action="store_true", help="the product's range rule, not 1 / 0.5 m")
    ap.add_argument("--num-disparities", type=int, default=None, help="sweep planes D (default: depth's)")
    ap.add_argument("--samples", default=None, help="comma-separated subset of samples.txt")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found")
    opts = DepthOptions(
        method=args.method,
        image_height=args.image_height,
        num_disparities=args.num_disparities,  # None: the matcher's own count
        use_crf=not args.no_crf,
        subplane=not args.no_subplane,
        aggregate=args.aggregate,
        device="auto",
        pose_check=not args.no_pose_check,
        **({"model": args.model} if args.model else {}),
    )
    rows = []
    print(
        f"{'sample':24s} {'abs_rel':>8s} {'abs_diff':>8s} {'sq_rel':>8s} {'rmse':>8s} {'rmse_log':>8s} "
        f"{'a1':>6s} {'a2':>6s} {'a3':>6s} {'sec':>6s}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        names = (DATA / "samples.txt").read_text().split()
        if args.samples:
            names = [n for n in names if n in args.samples.split(",")]
        for name in names:
            m = evaluate_posed_sample(
                DATA / name, Workspace(Path(tmp) / name), opts, auto_range=args.auto_range
            )
            rows.append((name, m))
            print(
                f"{name:24s} {m['abs_rel']:8.3f} {m['abs_diff']:8.3f} {m['sq_rel']:8.3f} {m['rmse']:8.3f} "
                f"{m['rmse_log']:8.3f} {m['a1']:6.3f} {m['a2']:6.3f} {m['a3']:6.3f} {m['seconds']:6.1f}",
                flush=True,
            )
    print("\ngroup means (abs_rel; abs_rel of the most confident 50 %):")
    for g in ("mvs", "sun3d", "rgbd", "scenes11"):
        vals = [m["abs_rel"] for n, m in rows if n.startswith(g + "_")]
        if not vals:
            continue
        half = [m["abs_rel@conf50"] for n, m in rows if n.startswith(g + "_")]
        print(f"  {g:9s} {np.mean(vals):.3f}  conf50 {np.mean(half):.3f}  (n={len(vals)})")
    groups = [[m["abs_rel"] for n, m in rows if n.startswith(g + "_")] for g in ("mvs", "sun3d", "rgbd")]
    if all(groups):
        print(f"  mean of mvs, sun3d, rgbd: {np.mean([np.mean(v) for v in groups]):.3f}")
    allm = np.mean([m["abs_rel"] for _, m in rows])
    allh = np.mean([m["abs_rel@conf50"] for _, m in rows])
    print(f"  all: abs_rel {allm:.3f}, most confident 50 %: {allh:.3f} (ratio {allh / allm:.2f})")


if __name__ == "__main__":
    main()
