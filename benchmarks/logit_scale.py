"""The residual network's logits softened before the refinement: held-out abs_rel after the CRF per scale.

Usage: .venv/bin/python benchmarks/logit_scale.py CHECKPOINT [--scales 1,0.5,0.3] [--patch 480x640]
       [--samples 10] [--res-pool P]

On the held-out training sequences of the checkpoint's training config (``holdout``; training data,
so this may be tuned on), with ``--samples`` fixed samples per sequence at ``--patch`` (the whole
480 x 640 frame by default; ``deepmvs train`` validates on 192 x 256 crops): each sample's grid logits
times each scale through ``aggregate_and_refine`` with the default options
(:func:`deepmvs_cli.learning.validation.validate_refined` with ``scale``), next to the classical
matcher's score. ``--res-pool P`` runs the same weights with the correction on the matching grid
pooled by P instead of the trained factor (the weights do not depend on the grid size; a larger P is
a cheaper correction).
Skips with a reason when ../shared/data/train is absent.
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--scales", default="1,0.75,0.5,0.3")
    ap.add_argument("--patch", default="480x640")
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--res-pool", type=int, default=None)
    args = ap.parse_args()
    if not DATA.is_dir():
        print(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
        return
    h, w = (int(x) for x in args.patch.split("x"))
    cfg = TrainConfig.from_dict(load_checkpoint(args.checkpoint)["config"])
    cfg = dataclasses.replace(
        cfg, data=(f"posed-rgbd:{DATA}",), val_patch=(h, w), holdout_samples=args.samples
    )
    batches = config_holdout_batches(cfg, cfg.sample_options())
    model, _ = load_weights(args.checkpoint)
    if args.res_pool is not None:
        model.config = dataclasses.replace(model.config, res_pool=args.res_pool)
        print(f"res_pool {args.res_pool} (trained with {cfg.model} defaults / the weights' config)")
    dev = torch.device("cpu")
    print(f"held-out {cfg.holdout}: {len(batches)} samples at {h} x {w}")
    print(f"{'scale':>10s} {'abs_rel':>8s} {'a1':>6s}")
    c = validate_refined(model, batches, dev, classical=True)
    print(f"{'classical':>10s} {c['abs_rel']:8.4f} {c['a1']:6.3f}", flush=True)
    for s in (float(x) for x in args.scales.split(",")):
        r = validate_refined(model, batches, dev, scale=s)
        print(f"{s:10.2f} {r['abs_rel']:8.4f} {r['a1']:6.3f}", flush=True)


if __name__ == "__main__":
    main()
