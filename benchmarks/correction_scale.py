"""Calibrate the residual correction's inference scale on held-out training data, after the CRF.

Usage: .venv/bin/python benchmarks/correction_scale.py CHECKPOINT [--scales 1,0.7,0.5,0.3,0.2]
       [--samples 20] [--synth 16] [--write WEIGHTS]

The label loss rewards a peaked correction: at step 28000 its range over the planes is about 28
logits per pixel against the classical logits' 4-10, so where it is wrong the CRF cannot smooth it
away (docs/experiments.md "The correction's scale"). ``res_correction_scale`` multiplies the
correction at inference. This script scores each scale on three held-out sets that are training
data, never evaluation data, so the choice may rest on them:

- ``real-best``: the checkpoint's held-out posed-RGB-D sequences (``holdout``), ``--samples`` fixed
  whole frames each with the best neighbours by ``select``'s rules (``deepmvs train``'s validation);
- ``real-wide``: the same sequences with neighbours drawn from every overlapping frame
  (:func:`deepmvs_cli.learning.streams.holdout_batches` ``wide``);
- ``synthetic``: ``--synth`` fixed synthetic scenes of the validation seeds (never drawn in training)
  at the training's synthetic size.

Each after the product's guided aggregation and CRF (:func:`validate_refined`); the rule: the scale
with the lowest mean over the three sets of abs_rel relative to scale 1 (each set counts alike).
``--write`` exports the checkpoint's weights (the moving average where it has one) with that scale
in their config. Skips with a reason when ../shared/data/train is absent.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from deepmvs_cli.learning.checkpoints import export_weights, load_checkpoint
from deepmvs_cli.learning.streams import validation_batches
from deepmvs_cli.learning.train_config import TrainConfig
from deepmvs_cli.learning.validation import config_holdout_batches, validate_refined
from deepmvs_cli.learning.weights import load_weights

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--scales", default="1,0.7,0.5,0.3,0.2")
    ap.add_argument("--samples", type=int, default=20, help="fixed frames per held-out sequence")
    ap.add_argument("--synth", type=int, default=16, help="fixed synthetic scenes")
    ap.add_argument("--write", type=Path, default=None, help="export the weights with the chosen scale")
    args = ap.parse_args()
    if not DATA.is_dir():
        print(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
        return
    scales = [float(x) for x in args.scales.split(",")]
    if 1.0 not in scales:
        scales = [1.0, *scales]
    cfg = TrainConfig.from_dict(load_checkpoint(args.checkpoint)["config"])
    cfg = dataclasses.replace(cfg, data=(f"posed-rgbd:{DATA}",), holdout_samples=args.samples)
    model, meta = load_weights(args.checkpoint)
    base = model.config
    # the classical evidence does not depend on the scale: computed once per sample, not per scale
    # (validate_refined gets the same tensor objects on the CPU each time it reads a batch)
    evidence, seen = model.evidence, {}

    def evidence_once(ref, nbrs, homographies):  # noqa: ANN001, ANN202
        if id(ref) not in seen:
            seen[id(ref)] = (ref, evidence(ref, nbrs, homographies))  # ref kept: its id stays unique
        return seen[id(ref)][1]

    model.evidence = evidence_once
    dev = torch.device("cpu")
    sets = {
        "real-best": config_holdout_batches(cfg, cfg.sample_options()),
        "real-wide": config_holdout_batches(cfg, cfg.sample_options(), wide=True),
        "synthetic": validation_batches(
            cfg.sample_options(), cfg.synth_options(), args.synth, patch=tuple(cfg.synth_size)
        ),
    }
    print(
        f"held-out {cfg.holdout} ({args.samples} frames each, best and wide neighbours), "
        f"{args.synth} synthetic"
    )
    print(" | ".join(["set", "classical", *(f"s = {s:g}" for s in scales)]))
    rel: dict[float, list[float]] = {s: [] for s in scales}
    for name, batches in sets.items():
        row = [validate_refined(model, batches, dev, classical=True)["abs_rel"]]
        got = {}
        for s in scales:
            model.config = dataclasses.replace(base, res_correction_scale=s)
            got[s] = validate_refined(model, batches, dev)["abs_rel"]
        for s in scales:
            rel[s].append(got[s] / got[1.0] - 1.0)
        print(" | ".join([f"{name} ({len(batches)})", *(f"{v:.4f}" for v in row + [got[s] for s in scales])]))
    mean = {s: sum(v) / len(v) for s, v in rel.items()}
    print(" | ".join(["mean change vs s = 1", "", *(f"{100 * mean[s]:+.1f} %" for s in scales)]))
    best = min(scales, key=lambda s: (mean[s], -s))
    print(f"chosen: s = {best:g}")
    if args.write is not None:
        model.config = dataclasses.replace(base, res_correction_scale=best)
        meta = {
            **meta,
            "correction_scale": {
                "chosen": best,
                "mean_change": mean,
                "rule": "benchmarks/correction_scale.py",
            },
        }
        export_weights(model, args.write, meta)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
