"""`depth` defaults on photo sets: one SfM per set, then `depth --all` + `fuse` per variant.

Usage: .venv/bin/python benchmarks/depth_defaults.py [--sets ET,kermit] [--phone-crops] [--standin]
       --variant NAME="DEPTH ARGS" [--variant ...] [--jobs 1]

For each set (``../shared/data/bundler_examples/<set>``, or any folder of photos given as a path; with
``--phone-crops`` / ``--standin`` the phone-sized sets of ``run_before_after.py``): ``deepmvs sfm`` and
``select`` once (default options), then per variant a copy of that workspace gets ``deepmvs depth --all
ARGS`` and ``deepmvs fuse``. Printed per set and variant: the wall seconds of `depth` (process start-up
included) and of `fuse`, the map size of the first view, and ``clouds.py``'s measures of the fused
cloud (points, floaters: the share open3d's statistical outlier test removes, coverage: the share of the
first view's pixels the cloud covers rendered from that view). Every variant of a set sweeps the same
SfM model, so the rows of a set differ only by the depth options. Skips with a reason when
../shared/data is absent.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from clouds import DATA, deepmvs, first_view_coverage, floaters
from run_before_after import upscaled

from deepmvs_cli.core.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="ET,kermit")
    ap.add_argument(
        "--phone-crops", action="store_true", help="add the 1920x1080 and 1080x1920 crops of sceaux"
    )
    ap.add_argument("--standin", action="store_true", help="add tabletop50 upscaled 3x (1920 x 1440)")
    ap.add_argument("--variant", action="append", required=True, help='NAME="depth args" (repeatable)')
    ap.add_argument("--jobs", default="0", help="depth --jobs (default 0: auto)")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    variants = [v.partition("=")[::2] for v in args.variant]
    print(f"# {os.cpu_count()} CPUs, load average at start {os.getloadavg()[0]:.2f}")
    print("| set | variant | depth s | fuse s | map | points | floaters | coverage |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        sets = {
            name: (DATA / name if (DATA / name).is_dir() else Path(name))
            for name in args.sets.split(",")
            if name
        }
        if args.phone_crops:
            from first_octave import phone_sets

            sets.update({name: folder for name, (folder, _, _) in phone_sets(Path(tmp)).items()})
        if args.standin:
            from sfm_mapping import ALL_SETS

            sets["tabletop50_up3"] = upscaled(ALL_SETS["tabletop50"], Path(tmp) / "tabletop50_up3", 3)
        for name, images in sets.items():
            base = Path(tmp) / name / "base"
            deepmvs(["-q", "sfm", str(images), "-w", str(base)], None)
            deepmvs(["-q", "select", "-w", str(base)], None)
            for label, extra in variants:
                ws = Path(tmp) / name / "ws"
                shutil.rmtree(ws, ignore_errors=True)
                shutil.copytree(base, ws, symlinks=True)
                t0 = time.perf_counter()
                deepmvs(["-q", "depth", "--all", "-w", str(ws), "--jobs", args.jobs, *extra.split()], None)
                t_depth = time.perf_counter() - t0
                t0 = time.perf_counter()
                deepmvs(["-q", "fuse", "-w", str(ws), "-o", str(ws / "cloud.ply")], None)
                t_fuse = time.perf_counter() - t0
                n, fl = floaters(ws / "cloud.ply")
                first, cov = first_view_coverage(ws / "cloud.ply", ws, ws / "v.png")
                with np.load(Workspace(ws).depth_path(first)) as z:
                    h, w = z["disparity"].shape[:2]
                print(
                    f"| {name} | {label} | {t_depth:.1f} | {t_fuse:.1f} | {w} x {h} | {n:,} | "
                    f"{100 * fl:.1f} % | {cov:.3f} |",
                    flush=True,
                )
            shutil.rmtree(Path(tmp) / name, ignore_errors=True)


if __name__ == "__main__":
    main()
