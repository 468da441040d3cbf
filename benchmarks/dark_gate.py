"""Calibrate the residual correction's dark gate on held-out training data, after the CRF.

Usage: .venv/bin/python benchmarks/dark_gate.py [WEIGHTS] [--gates off,0:0.1,0.05:0.15,0.1:0.2]
       [--samples 20] [--synth 16] [--write WEIGHTS]

In shadows and unlit corners the shipped correction did worse than the classical evidence (the
darkest 3.7 % of the held-out pixels: 0.2630 against 0.2482 after the CRF; ``benchmarks/brightness.py``)
while it did better at every other brightness. ``res_dark_lo`` / ``res_dark_hi`` fade the correction
out where the mean grey of a cell of its pooled grid falls below ``hi`` (to nothing below ``lo``;
:func:`deepmvs_cli.learning.residual.dark_gate`). Each gate ``lo:hi`` (``off``: none) is scored on the
three held-out sets of ``benchmarks/correction_scale.py`` (training data, never evaluation data):
``real-best`` (the ``residual`` preset's held-out sequences, ``--samples`` whole frames each, the best
neighbours), ``real-wide`` (the same with neighbours from every overlapping frame) and ``synthetic``
(``--synth`` fixed scenes of the validation seeds), each after the product's guided aggregation and
CRF (:func:`validate_refined`), with the dark pixels' score beside it. The rule, as for the scale:
the gate with the lowest mean over the three sets of abs_rel relative to ``off``. WEIGHTS (default:
the shipped ``residual``) keep their other settings (their correction scale). ``--write`` exports the
weights with the chosen gate. Skips with a reason when ../shared/data/train is absent.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

from deepmvs_cli.learning.checkpoints import export_weights
from deepmvs_cli.learning.streams import validation_batches
from deepmvs_cli.learning.train_config import TRAIN_PRESETS
from deepmvs_cli.learning.validation import config_holdout_batches, validate_refined
from deepmvs_cli.learning.weights import load_weights
from deepmvs_cli.mvs.matchers.learned import shipped_weights

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"


def parse_gate(text: str) -> tuple[float, float]:
    if text == "off":
        return (0.0, 0.0)
    lo, hi = text.split(":")
    return (float(lo), float(hi))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("weights", type=Path, nargs="?", default=None)
    ap.add_argument("--gates", default="off,0:0.1,0.05:0.15,0.1:0.2")
    ap.add_argument("--samples", type=int, default=20, help="fixed frames per held-out sequence")
    ap.add_argument("--synth", type=int, default=16, help="fixed synthetic scenes")
    ap.add_argument("--write", type=Path, default=None, help="export the weights with the chosen gate")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    torch.set_num_threads(1)
    gates = [parse_gate(g) for g in args.gates.split(",")]
    if (0.0, 0.0) not in gates:
        gates = [(0.0, 0.0), *gates]
    cfg = dataclasses.replace(
        TRAIN_PRESETS["residual"], data=(f"posed-rgbd:{DATA}",), holdout_samples=args.samples
    )
    weights = args.weights or shipped_weights("residual")
    model, meta = load_weights(weights)
    model.eval()
    base = model.config
    # neither the classical evidence nor the correction depends on the gate (it scales the pooled
    # correction after the network): both computed once per sample, not per gate (validate_refined
    # gets the same tensor objects on the CPU each time it reads a batch)
    evidence, correction, seen = model.evidence, model.pooled_correction, {}

    def evidence_once(ref, nbrs, homographies):  # noqa: ANN001, ANN202
        key = ("e", id(ref))
        if key not in seen:
            seen[key] = (ref, evidence(ref, nbrs, homographies))  # ref kept: its id stays unique
        return seen[key][1]

    def correction_once(ref, scores, extra=None, logits=None):  # noqa: ANN001, ANN202
        key = ("c", id(ref))
        if key not in seen:
            seen[key] = (ref, correction(ref, scores, extra, logits))
        return seen[key][1]

    model.evidence = evidence_once
    model.pooled_correction = correction_once
    dev = torch.device("cpu")
    sets = {
        "real-best": config_holdout_batches(cfg, cfg.sample_options()),
        "real-wide": config_holdout_batches(cfg, cfg.sample_options(), wide=True),
        "synthetic": validation_batches(
            cfg.sample_options(), cfg.synth_options(), args.synth, patch=tuple(cfg.synth_size)
        ),
    }
    names = ["off" if g == (0.0, 0.0) else f"{g[0]:g}:{g[1]:g}" for g in gates]
    print(f"{weights} (correction scale {base.res_correction_scale:g}); held-out {cfg.holdout}")
    print("| set | classical | " + " | ".join(names) + " |")
    print("|---" * (2 + len(gates)) + "|")
    rel: dict[tuple[float, float], list[float]] = {g: [] for g in gates}
    for name, batches in sets.items():
        cls = validate_refined(model, batches, dev, classical=True)
        got = {}
        for g in gates:
            model.config = dataclasses.replace(base, res_dark_lo=g[0], res_dark_hi=g[1])
            got[g] = validate_refined(model, batches, dev)
        for g in gates:
            rel[g].append(got[g]["abs_rel"] / got[(0.0, 0.0)]["abs_rel"] - 1.0)
        cells = [f"{cls['abs_rel']:.4f}", *(f"{got[g]['abs_rel']:.4f}" for g in gates)]
        print(f"| {name} ({len(batches)}) | " + " | ".join(cells) + " |")
        if cls.get("dark_abs_rel") is not None:
            cells = [f"{cls['dark_abs_rel']:.4f}", *(f"{got[g]['dark_abs_rel']:.4f}" for g in gates)]
            print(f"| {name}, dark pixels ({100 * cls['dark']:.1f} %) | " + " | ".join(cells) + " |")
    mean = {g: sum(v) / len(v) for g, v in rel.items()}
    print("| mean change vs off | | " + " | ".join(f"{100 * mean[g]:+.2f} %" for g in gates) + " |")
    best = min(gates, key=lambda g: (mean[g], g[1]))
    print(f"chosen: {names[gates.index(best)]}")
    if args.write is not None:
        model.evidence, model.pooled_correction = evidence, correction
        model.config = dataclasses.replace(base, res_dark_lo=best[0], res_dark_hi=best[1])
        meta = {
            **meta,
            "dark_gate": {
                "chosen": list(best),
                "mean_change": {names[i]: mean[g] for i, g in enumerate(gates)},
                "rule": "benchmarks/dark_gate.py",
            },
        }
        export_weights(model, args.write, meta)
        print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
