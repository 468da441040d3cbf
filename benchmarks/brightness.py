"""Held-out depth error by the reference's brightness: classical against residual weights.

Usage: .venv/bin/python benchmarks/brightness.py [WEIGHTS ...] [--edges 0,0.1,0.2,0.35,0.6,1]

The 40 fixed held-out samples of the ``residual`` preset (whole 480 x 640 frames of its two held-out
training sequences, the best neighbours; training data held out of the training draws), each through
the product's guided aggregation and CRF (as :func:`deepmvs_cli.learning.validation.validate_refined`).
The scored pixels (finite GT depth) are split by the 7 x 7 mean grey of the reference, in [0, 1]; per
bin: the share of the pixels, the pooled relative depth error |z - z_gt| / z_gt (an answer at
infinity counts 10) and the share off by more than 50 %, for classical and for each weights file
(default: the shipped ``residual``; a ``deepmvs train`` checkpoint works too, at scale 1). The
lowest bin is the validation's ``dark_*`` score. One thread. Skips with a reason when
../shared/data/train is absent.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.learning.residual import reference_rgb
from deepmvs_cli.learning.train_config import TRAIN_PRESETS
from deepmvs_cli.learning.validation import config_holdout_batches, depth_errors
from deepmvs_cli.learning.weights import load_weights
from deepmvs_cli.mvs.matchers.learned import shipped_weights
from deepmvs_cli.mvs.refine.crf import aggregate_and_refine

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("weights", type=Path, nargs="*")
    ap.add_argument("--edges", default="0,0.1,0.2,0.35,0.6,1")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    torch.set_num_threads(1)
    edges = [float(e) for e in args.edges.split(",")]
    edges[-1] += 1e-6
    cfg = dataclasses.replace(TRAIN_PRESETS["residual"], data=(f"posed-rgbd:{DATA}", "synth"))
    batches = config_holdout_batches(cfg, cfg.sample_options())
    files = args.weights or [shipped_weights("residual")]
    errors: dict[str, list[list[np.ndarray]]] = {}
    grey_of: list[np.ndarray] = []
    opts = DepthOptions()
    with torch.no_grad():
        for n, w in enumerate(files):
            model, _ = load_weights(w)
            model.eval()
            names = (["classical"] if n == 0 else []) + [str(w)]
            for name in names:
                errors[name] = [[] for _ in edges[:-1]]
            for b in batches:
                scores, visible = model.evidence(b["ref"], b["nbrs"], b["homographies"])
                gt, valid = b["disparity"][0].numpy(), b["valid"][0].numpy()
                rgb = reference_rgb(b["ref"][0])
                grey = cv2.blur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0, (7, 7))
                scored = valid & (gt > 0)
                if n == 0:
                    grey_of.append(grey[scored])
                logits = {str(w): model.grid_logits(b["ref"], scores, visible)}
                if n == 0:
                    logits["classical"] = scores / model.classical_temperature
                for name, lg in logits.items():
                    lp = torch.log_softmax(lg[0].float(), dim=0)
                    res, _ = aggregate_and_refine(lp, rgb, float(b["max_disparity"][0]), opts)
                    e = depth_errors(res.disparity[scored], gt[scored])
                    for i in range(len(edges) - 1):
                        sel = (grey[scored] >= edges[i]) & (grey[scored] < edges[i + 1])
                        errors[name][i].append(e[sel])
    total = sum(g.size for g in grey_of)
    head = " | ".join(f"{k} abs_rel | {k} gross" for k in errors)
    print(f"| mean grey | share | {head} |")
    print("|---" * (2 + 2 * len(errors)) + "|")
    for i in range(len(edges) - 1):
        share = sum(int(((g >= edges[i]) & (g < edges[i + 1])).sum()) for g in grey_of) / total
        cells = []
        for k in errors:
            e = np.concatenate(errors[k][i])
            cells += [f"{np.minimum(e, 10.0).mean():.4f}", f"{(e > 0.5).mean():.3f}"] if e.size else ["", ""]
        print(f"| {edges[i]:.2f}-{min(edges[i + 1], 1.0):.2f} | {share:.3f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
