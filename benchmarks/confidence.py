"""How honest is the confidence? Sparsification on ../shared/data/demon_test_dev (given poses).

Usage: .venv/bin/python benchmarks/confidence.py [--aggregate guided|sgm|none]
       [--train]
Every view of each sample gets a depth map (so each has its neighbour's map for the multi-view
consistency check); view 0 is scored. Prints, per sample and on average, abs_rel of the most confident
50 % of pixels and of all pixels, for the stored confidence (photometric x consistency) and for the
photometric confidence alone (the CRF marginal). Height 480, max disparity 2, GT in [0.5, 10] m.

``--train``: the tuning set instead (no evaluation data): the 19 posed RGB-D pairs that
``benchmarks/train_pairs.py`` draws from ``../shared/data/train`` by its fixed rule, scored the same way.
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from deepmvs_cli.core.settings import DepthOptions, SelectOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.metrics import scored_pixels, sparsification_of_errors
from deepmvs_cli.evaluation.samples import (
    load_demon_sample,
    write_posed_workspace,
)
from deepmvs_cli.io.depthmap import read_arrays
from deepmvs_cli.mvs.stages import run_depth
from deepmvs_cli.sfm.select import run_select

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "demon_test_dev"


def _up(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    return cv2.resize(a.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--aggregate", default="guided", choices=["none", "sgm", "guided"])
    ap.add_argument("--train", action="store_true", help="the train pairs of train_pairs.py instead")
    ap.add_argument("--keep", type=Path, help="keep the workspaces under this folder")
    args = ap.parse_args()
    if args.train:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import train_pairs as tp

        if not tp.TRAIN.is_dir():
            sys.exit(f"skipped: {tp.TRAIN} not found")
        samples = [
            (f"{seq}_{i}_{j}", functools.partial(tp.pair_sample, tp.TRAIN / seq, i, j))
            for seq, i, j, _ in tp.train_pairs()
        ]
    elif not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found")
    else:
        names = (DATA / "samples.txt").read_text().split()
        samples = [(n, functools.partial(load_demon_sample, DATA / n)) for n in names]
    opts = DepthOptions(
        image_height=480,
        max_disparity=2.0,
        aggregate=args.aggregate,
        overwrite=True,
    )
    rows = []
    pooled: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    print(f"{'sample':32s} {'all':>7s} {'conf50':>7s} {'photo50':>8s}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        for name, load in samples:
            s = load()
            ws = Workspace(root / name)
            write_posed_workspace(ws, s, overwrite=True)
            run_select(ws, SelectOptions())
            run_depth(ws, [], True, opts)
            gt = s.depths[0]
            z = read_arrays(ws.depth_path(s.names[0]), ("disparity", "confidence", "confidence_photometric"))
            disp, conf, photo = z["disparity"], z["confidence"], z["confidence_photometric"]

            d = _up(disp, gt.shape)
            pred = np.where(d > 0, 1.0 / np.maximum(d, 1e-12), 0.0)
            mask, p, g = scored_pixels(pred, gt, 0.5, 10.0)  # as metrics.sparsification scores them
            err, c, ph = np.abs(p - g) / g, _up(conf, gt.shape)[mask], _up(photo, gt.shape)[mask]
            sc, sp = sparsification_of_errors(err, c), sparsification_of_errors(err, ph)
            rows.append((sc[-1], sc[4], sp[4]))
            pooled.append((err, c, ph))
            print(f"{name:32s} {sc[-1]:7.3f} {sc[4]:7.3f} {sp[4]:8.3f}", flush=True)
    a = np.array(rows)
    m = a.mean(0)
    print(
        f"\nmean: all {m[0]:.3f}; most confident 50 %: {m[1]:.3f} (ratio {m[1] / m[0]:.2f}) with "
        f"consistency, {m[2]:.3f} (ratio {m[2] / m[0]:.2f}) photometric only"
    )
    # All the samples' pixels ranked together, as one confidence threshold in `fuse` ranks them.
    err, conf, photo = (np.concatenate(c) for c in zip(*pooled, strict=True))
    pc = sparsification_of_errors(err, conf)
    pp = sparsification_of_errors(err, photo)
    print(
        f"pooled: all {pc[-1]:.3f}; most confident 50 %: {pc[4]:.3f} (ratio {pc[4] / pc[-1]:.2f}) with "
        f"consistency, {pp[4]:.3f} (ratio {pp[4] / pp[-1]:.2f}) photometric only"
    )


if __name__ == "__main__":
    main()
