"""Training samples per second per CPU core: lite2 against residual at equal patch size.

Usage: taskset -c 0 .venv/bin/python benchmarks/train_speed.py [--steps 6] [--batch 4] [--patch 96x128]
           [--data posed-rgbd:../shared/data/train] [--presets lite2,residual]

Each preset trains from its own initialisation (ImageNet MobileNetV2 stem) on the same kind of batches
its training draws (its own sample options, the patch forced to ``--patch``, the batch to ``--batch``):
one step = the data-independent part of a training step, i.e. forward (residual: the classical evidence
without gradient, then the correction) + cross-entropy + backward + gradient clip + Adam, exactly as
``deepmvs train`` runs it (``train.forward``, ``train.label_loss``). Batches are drawn before the clock
starts; the first step is a warm-up and not timed. Torch runs one thread: pin the process to one core
(``taskset -c 0``) so the figure is per core. Prints a table (median seconds per step, samples/s/core).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from dataclasses import replace

import torch

from deepmvs_cli.learning.sources import make_source
from deepmvs_cli.learning.streams import TrainStream
from deepmvs_cli.learning.train import build_network
from deepmvs_cli.learning.train_config import TRAIN_PRESETS as PRESETS
from deepmvs_cli.learning.validation import forward, label_loss


def _batches(preset: str, data: list[str], patch: tuple[int, int], batch: int, count: int) -> list:
    cfg = PRESETS[preset].replace(data=tuple(data), batch_size=batch, patch=patch, data_weights=None)
    so = replace(cfg.sample_options(), plane_range=None)  # equal D (100) for both presets
    sources = [make_source(s, so, cfg.synth_options(), 0) for s in cfg.data]
    stream = TrainStream(sources, so, batch, seed=0)
    return [stream.batch(i) for i in range(count)], cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--patch", default="96x128", help="HxW")
    ap.add_argument("--data", action="append", default=None)
    ap.add_argument("--presets", default="lite2,residual")
    a = ap.parse_args()
    torch.set_num_threads(1)
    h, w = (int(x) for x in a.patch.split("x"))
    data = a.data or ["posed-rgbd:../shared/data/train"]
    rows = []
    for preset in a.presets.split(","):
        batches, cfg = _batches(preset, data, (h, w), a.batch, a.steps + 1)
        torch.manual_seed(0)
        model = build_network(cfg).train()
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=1e-4)
        times = []
        for i, b in enumerate(batches):
            t0 = time.perf_counter()
            logits = forward(model, b, crop=cfg.crop_neighbors)
            loss = label_loss(logits, b["label"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            if i:
                times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        rows.append((preset, sum(p.numel() for p in params), med, a.batch / med))
    print(f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, 1 thread")
    print(f"# patch {h}x{w}, batch {a.batch}, D = 100, {a.steps} timed steps, data {' '.join(data)}")
    print("| preset | trainable params | s/step (median) | samples/s/core | vs first |")
    print("|---|---|---|---|---|")
    for preset, n, med, sps in rows:
        print(f"| {preset} | {n:,} | {med:.3f} | {sps:.2f} | {sps / rows[0][3]:.1f}x |")


if __name__ == "__main__":
    main()
