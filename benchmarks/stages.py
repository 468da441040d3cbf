"""Seconds per stage for one 640x480 reference with 4 neighbours (synthetic scene, CPU by default).

Usage: .venv/bin/python benchmarks/stages.py [--device cpu|cuda] [--repeats 2]
Stages: sfm (pycolmap on the 5 images), sweep (warping all N x D planes), infer (the classical
matcher on the materialised volumes), aggregate (guided cost filter), refine (DenseCRF, D = 100),
fuse (the 5 views' depth maps).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from deepmvs_cli.aggregate import aggregate_log_probs
from deepmvs_cli.crf import refine
from deepmvs_cli.depth import DepthOptions, prepare_sweep, run_depth
from deepmvs_cli.fuse import FuseOptions, run_fuse
from deepmvs_cli.matching import ClassicalMatcher
from deepmvs_cli.select_views import run_select
from deepmvs_cli.sfm import SfmOptions, run_sfm
from deepmvs_cli.sparse import read_model
from deepmvs_cli.synth import make_scene, write_scene
from deepmvs_cli.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    dev = torch.device(args.device)
    with tempfile.TemporaryDirectory() as tmp:
        scene_dir = Path(tmp) / "scene"
        write_scene(make_scene(seed=0, num_views=5, width=640, height=480), scene_dir)
        ws = Workspace(Path(tmp) / "ws")
        t = {}
        t0 = time.perf_counter()
        run_sfm(scene_dir / "images", ws, SfmOptions(camera_model="PINHOLE", single_camera=True))
        t["sfm (5 images)"] = [time.perf_counter() - t0]
        doc = run_select(ws)
        entry = next(e for e in doc["views"] if e["name"] == "view_002.png")
        model = read_model(ws.sparse_dir)
        opts = DepthOptions(image_height=480, device=args.device, num_neighbors=4)
        matcher = ClassicalMatcher()
        for _ in range(args.repeats):
            sweep = prepare_sweep(ws, model, entry, opts)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            sweep.stored = [sweep.warp(n) for n in range(sweep.num_neighbors)]
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t1 = time.perf_counter()
            lp = matcher(sweep)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t2 = time.perf_counter()
            lpa = aggregate_log_probs(lp, sweep.ref_rgb, "guided")
            if dev.type == "cuda":
                torch.cuda.synchronize()
            ta = time.perf_counter()
            refine(lpa, sweep.ref_rgb, sweep.max_disparity)
            t3 = time.perf_counter()
            t.setdefault("sweep (4 nbrs x 100 planes)", []).append(t1 - t0)
            t.setdefault("infer (classical)", []).append(t2 - t1)
            t.setdefault("aggregate (guided filter)", []).append(ta - t2)
            t.setdefault("refine (DenseCRF)", []).append(t3 - ta)
            del sweep
        run_depth(ws, [], True, opts)
        t0 = time.perf_counter()
        run_fuse(ws, None, FuseOptions())
        t["fuse (5 depth maps)"] = [time.perf_counter() - t0]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}, device {args.device}"
    )
    print(f"{'stage':32s} {'seconds (best of runs)':>24s}")
    for k, v in t.items():
        print(f"{k:32s} {min(v):24.2f}")


if __name__ == "__main__":
    main()
