"""Residual checkpoints on the held-out training sequences, with the best neighbours and with wide ones.

Usage: .venv/bin/python benchmarks/holdout_wide.py CHECKPOINT [CHECKPOINT ...] [--samples 20]
       [--modes best,wide]

``deepmvs train`` validates on its held-out sequences (the first checkpoint's ``holdout``; training
data, held out of the training draws, so decisions may rest on it) with the best N neighbours by
``select``'s rules: there, under 1 % of the pixels have a true point no neighbour sees, against
20-50 % on the multi-view sets' references, where most gross errors fall. ``wide`` cuts the same
number of fixed samples with the neighbours drawn from every frame that passes the overlap rule (as
the residual preset trains), so that failure can be read off training data. Per mode: classical and
each checkpoint after the product's guided aggregation and CRF
(:func:`deepmvs_cli.learning.validation.validate_refined`): abs_rel, a1, the gross share (off by
more than 50 % in depth), the share of pixels no neighbour sees and the gross share among them.
Whole 480 x 640 frames, on the CPU. Skips with a reason when ../shared/data/train is absent.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from deepmvs_cli.learning.checkpoints import load_checkpoint
from deepmvs_cli.learning.train_config import TrainConfig
from deepmvs_cli.learning.validation import config_holdout_batches, validate_refined
from deepmvs_cli.learning.weights import load_weights

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"
COLUMNS = ("abs_rel", "a1", "gross", "unseen", "gross_unseen")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", type=Path, nargs="+")
    ap.add_argument("--samples", type=int, default=20, help="fixed samples per held-out sequence")
    ap.add_argument("--modes", default="best,wide")
    args = ap.parse_args()
    if not DATA.is_dir():
        print(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
        return
    cfg = TrainConfig.from_dict(load_checkpoint(args.checkpoints[0])["config"])
    cfg = dataclasses.replace(cfg, data=(f"posed-rgbd:{DATA}",), holdout_samples=args.samples)
    models = [(str(ck), load_weights(ck)[0]) for ck in args.checkpoints]
    dev = torch.device("cpu")
    print(f"held-out {cfg.holdout}, {args.samples} samples each, patch {cfg.holdout_patch or cfg.val_patch}")
    print(" | ".join(["neighbours", "matcher", *COLUMNS]))
    for mode in args.modes.split(","):
        batches = config_holdout_batches(cfg, cfg.sample_options(), wide=mode == "wide")
        rows = [("classical", validate_refined(models[0][1], batches, dev, classical=True))]
        rows += [(name, validate_refined(model, batches, dev)) for name, model in models]
        for name, r in rows:
            vals = [f"{r.get(c, float('nan')):.4f}" for c in COLUMNS]
            print(" | ".join([f"{mode} ({len(batches)})", name, *vals]), flush=True)


if __name__ == "__main__":
    main()
