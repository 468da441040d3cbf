"""Indoor pixels answered at infinity: on the DeMoN dev samples (every group is indoor or a close-range
scene, GT in [0.5, 10] m), the fraction of GT pixels whose disparity is below half a plane step (the
plane at infinity), per sample and per group, with the sample's abs_rel.

Usage: .venv/bin/python benchmarks/indoor_infinity.py [--aggregate guided|sgm|none]
Skips with a reason when ../shared/data/demon_test_dev is absent.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import group_of, score_posed_sample
from deepmvs_cli.evaluation.samples import load_demon_sample
from deepmvs_cli.io import depthmap as dm

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "demon_test_dev"
MIN_DEPTH, MAX_DEPTH, D = 0.5, 10.0, 100


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--aggregate", default="guided")
    args = ap.parse_args()
    if not DATA.is_dir():
        print(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
        return
    opts = DepthOptions(image_height=480, aggregate=args.aggregate, num_disparities=D)
    step = (1.0 / MIN_DEPTH) / (D - 1)
    groups: dict[str, list[tuple[float, float]]] = {}
    print("| sample | at infinity | abs_rel |\n|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for sd in sorted(p for p in DATA.iterdir() if p.is_dir()):
            sample = load_demon_sample(sd)
            ws = Workspace(Path(tmp) / sd.name)
            m = score_posed_sample(sample, ws, opts, MIN_DEPTH, MAX_DEPTH)
            disp = dm.read_arrays(ws.depth_path(sample.names[0]), (dm.DISPARITY,))[dm.DISPARITY]
            gt = sample.depths[0]
            disp = cv2.resize(disp, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
            valid = np.isfinite(gt) & (gt > MIN_DEPTH) & (gt < MAX_DEPTH)
            frac = float(((disp < 0.5 * step) & valid).sum() / max(int(valid.sum()), 1))
            groups.setdefault(group_of(sd.name), []).append((frac, m["abs_rel"]))
            print(f"| {sd.name} | {frac:.3f} | {m['abs_rel']:.3f} |", flush=True)
    print("\n| group | mean fraction at infinity | mean abs_rel |\n|---|---|---|")
    for g, v in groups.items():
        print(f"| {g} | {np.mean([f for f, _ in v]):.3f} | {np.mean([a for _, a in v]):.3f} |")


if __name__ == "__main__":
    main()
