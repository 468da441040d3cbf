"""Seconds per stage of ``deepmvs depth`` for one 640x480 reference with 4 neighbours, D = 100 planes
(synthetic scene, CPU by default), classical matcher with its default refinement.

Usage: .venv/bin/python benchmarks/stages.py [--device cpu|cuda] [--repeats 3] [--model lite] [--et]

Prints:
- the stages as ``run_depth`` runs them (``prepare_sweep`` = reading the images and setting up the
  sweep, the matcher on its grid, the guided aggregation + DenseCRF + sub-plane refinement as the one
  pass ``crf.aggregate_and_refine`` runs, writing the map), each the best of ``--repeats``, plus
  the end-to-end wall time of ``run_depth`` for the one reference (``deepmvs depth --ref
  view_002.png``, consistency off: no neighbour has a map);
- a single-thread profile of the CPU matcher's pieces (OpenCV warps and validity masks, the integer
  box sums, the ZNCC arithmetic, the top-k over neighbours), from cProfile (CPU seconds, one thread);
- the same reference with ``--method deepmvs --model MODEL`` (the step's own timings: sweep setup,
  network, aggregation, CRF, write);
- with ``--et``: ``deepmvs run`` on bundler ET (SfM to fused cloud, default settings): seconds and
  fused points, so regressions of the whole pipeline show.

The machine line gives the CPU count and the load average at the start: numbers taken while another
process uses the cores are not comparable.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from deepmvs_cli.core.settings import DepthOptions, SfmOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.synthetic import make_scene, write_scene
from deepmvs_cli.io.colmap_model import read_model
from deepmvs_cli.io.depthmap import write_depth
from deepmvs_cli.io.views import load_views
from deepmvs_cli.mvs.matchers.classical import ClassicalMatcher
from deepmvs_cli.mvs.refine.crf import aggregate_and_refine
from deepmvs_cli.mvs.stages import prepare_sweep, run_depth
from deepmvs_cli.sfm.reconstruction import run_sfm
from deepmvs_cli.sfm.select import run_select

# cProfile rows (C functions called from Python) -> matcher pieces
PIECES = {
    "warpPerspective": "warps (cv2.warpPerspective)",
    "valid_bounds": "validity masks",
    "fill_mask": "validity masks",
    "boxFilter": "ZNCC box sums (integer)",
    "multiply": "ZNCC arithmetic",
    "subtract": "ZNCC arithmetic",
    "add": "ZNCC arithmetic",
    "divide": "ZNCC arithmetic",
    "sqrt": "ZNCC arithmetic",
    "max": "ZNCC arithmetic",
    "compare": "ZNCC arithmetic",
    "copyTo": "ZNCC arithmetic",
    "_insert_top": "top-k over neighbours",
    "_top_mean": "top-k over neighbours",
}


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def matcher_profile(sweep, matcher: ClassicalMatcher) -> dict[str, float]:  # noqa: ANN001
    """CPU seconds per matcher piece, one thread (cProfile sees the calling thread only)."""
    prof = cProfile.Profile()
    prof.enable()
    replace(matcher, threads=1).grid_scores(sweep)
    prof.disable()
    st = pstats.Stats(prof)
    out: dict[str, float] = {}
    total = 0.0
    for (_, _, fn), (_, _, tt, ct, _) in st.stats.items():  # type: ignore[attr-defined]
        key = next((v for k, v in PIECES.items() if fn == k or fn.endswith(f"'{k}'>") or k in fn), None)
        if key is None:
            continue
        # Python helpers: their own time plus the numpy calls inside them (cumulative)
        t = ct if fn in ("_insert_top", "_top_mean", "valid_bounds", "fill_mask") else tt
        out[key] = out.get(key, 0.0) + t
        total += t
    out["total (one thread, profiled)"] = sum(
        v for (_, _, fn), (_, _, tt, ct, _) in st.stats.items() if fn == "grid_scores" for v in [ct]
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--model", default="lite", help="deepmvs preset of the network line (default lite)")
    ap.add_argument(
        "--et", action="store_true", help="also `deepmvs run` on ../shared/data/bundler_examples/ET"
    )
    args = ap.parse_args()
    dev = torch.device(args.device)
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        scene_dir = Path(tmp) / "scene"
        write_scene(make_scene(seed=0, num_views=5, width=640, height=480), scene_dir)
        ws = Workspace(Path(tmp) / "ws")
        t0 = time.perf_counter()
        run_sfm(scene_dir / "images", ws, SfmOptions(camera_model="PINHOLE", single_camera=True))
        t_sfm = time.perf_counter() - t0
        run_select(ws)
        entry = load_views(ws).by_name()["view_002.png"]
        model = read_model(ws.sparse_dir)
        opts = DepthOptions(
            image_height=480, device=args.device, num_neighbors=4, num_disparities=100, consistency=False
        )
        matcher = ClassicalMatcher()
        t: dict[str, list[float]] = {}

        def add(k: str, v: float) -> None:
            t.setdefault(k, []).append(v)

        for _ in range(args.repeats):
            t0 = time.perf_counter()
            sweep = prepare_sweep(ws, model, entry, opts)
            _sync(dev)
            t1 = time.perf_counter()
            lp = matcher.grid_log_probs(sweep)
            _sync(dev)
            t2 = time.perf_counter()
            res, _ = aggregate_and_refine(lp, sweep.ref_rgb, sweep.max_disparity, opts)
            t4 = time.perf_counter()
            write_depth(ws, entry, sweep.ref_camera, res, {"max_disparity": sweep.max_disparity})
            t5 = time.perf_counter()
            add("I/O: read images + sweep setup", t1 - t0)
            add("matcher (warp + ZNCC + top-k)", t2 - t1)
            add("guided aggregation + DenseCRF + sub-plane (one pass)", t4 - t2)
            add("I/O: write map + preview", t5 - t4)
            add("sum of the stages", t5 - t0)
            del sweep, lp, res
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            run_depth(ws, ["view_002.png"], False, replace(opts, overwrite=True))
            add("run_depth, end to end", time.perf_counter() - t0)
        net = replace(opts, overwrite=True, method="deepmvs", model=args.model)
        run_depth(ws, ["view_002.png"], False, net)  # loads the weights once
        for _ in range(args.repeats):
            rep = run_depth(ws, ["view_002.png"], False, net)
            for k, v in rep.timings.items():
                add(f"deepmvs ({args.model}): {k}", v)
            add(f"deepmvs ({args.model}): run_depth, end to end", sum(rep.timings.values()))
        prof = matcher_profile(prepare_sweep(ws, model, entry, opts), matcher) if dev.type == "cpu" else {}
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, torch threads {torch.get_num_threads()}, device {args.device}, "
        f"load average at start {load:.2f}"
    )
    print(f"sfm (5 images, once): {t_sfm:.2f} s")
    print(f"{'stage':52s} {'seconds (best of ' + str(args.repeats) + ')':>24s}")
    for k, v in t.items():
        print(f"{k:52s} {min(v):24.2f}")
    if prof:
        print(f"\n{'matcher piece (one thread, cProfile)':52s} {'CPU seconds':>24s}")
        for k, v in prof.items():
            print(f"{k:52s} {v:24.2f}")
    if args.et:
        et_run()


def et_run() -> None:
    """`deepmvs run` on bundler ET (SfM to fused cloud, default settings): wall seconds, fused points."""
    et = Path(__file__).resolve().parents[2] / "shared" / "data" / "bundler_examples" / "ET"
    if not et.is_dir():
        print(f"\nET: skipped ({et} not found; see ../shared/data/INDEX.md)")
        return
    exe = Path(sys.executable).parent / "deepmvs"
    with tempfile.TemporaryDirectory() as tmp:
        ws, cloud = Path(tmp) / "ws", Path(tmp) / "cloud.ply"
        t0 = time.perf_counter()
        subprocess.run(
            [str(exe), "-q", "run", str(et), "-w", str(ws), "-o", str(cloud)],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        seconds = time.perf_counter() - t0
        with open(cloud, "rb") as f:
            head = f.read(2000).split(b"end_header")[0].decode("ascii", "replace")
        points = next(int(ln.split()[-1]) for ln in head.splitlines() if ln.startswith("element vertex"))
    print(f"\ndeepmvs run ET (9 photos, SfM to fused cloud): {seconds:.1f} s, {points:,} fused points")


if __name__ == "__main__":
    main()
