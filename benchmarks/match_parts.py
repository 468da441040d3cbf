"""What COLMAP's exhaustive matching spends its time on: descriptor matching against the geometric
verification, on one photo set.

Usage: .venv/bin/python benchmarks/match_parts.py [--set sceaux] [--threads 1]

Extracts SIFT once (``--max-image-size 2000``, 8192 features: ``deepmvs sfm``'s defaults) into a
database in a temporary folder, then runs ``pycolmap.match_exhaustive`` on copies of it: the default,
without the geometric verification (descriptor matching alone), with RANSAC capped at 1000 trials,
with RANSAC on ``--threads`` threads, and the default again (the run-to-run spread). Prints seconds,
verified pairs and inlier matches per variant, with the load average (timings under load are not
comparable between runs). Skips with a reason when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import pycolmap
from sfm_options import SETS


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", default="sceaux", choices=sorted(SETS))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    images = SETS[args.set]
    if not images.is_dir():
        print(f"skipped: {images} not found (see ../shared/data/INDEX.md)")
        return
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base.db"
        ex = pycolmap.FeatureExtractionOptions()
        ex.max_image_size, ex.num_threads = 2000, args.threads
        t0 = time.perf_counter()
        pycolmap.extract_features(base, images, extraction_options=ex, device=pycolmap.Device.cpu)
        print(f"{args.set}: extraction {time.perf_counter() - t0:.1f} s, {args.threads} thread(s)")
        print(f"{'variant':26s} {'seconds':>8s} {'verified pairs':>15s} {'inlier matches':>15s} {'load':>5s}")

        def run(name: str, verification: bool = True, trials: int | None = None, threads: int = 1) -> None:
            db = Path(tmp) / "m.db"
            shutil.copy(base, db)
            m = pycolmap.FeatureMatchingOptions()
            m.num_threads, m.use_gpu, m.skip_geometric_verification = args.threads, False, not verification
            v = pycolmap.TwoViewGeometryOptions()
            v.ransac.num_threads = threads
            if trials is not None:
                v.ransac.max_num_trials = trials
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            pycolmap.match_exhaustive(
                db, matching_options=m, verification_options=v, device=pycolmap.Device.cpu
            )
            dt = time.perf_counter() - t0
            with pycolmap.Database.open(db) as d:
                pairs, inliers = d.num_verified_image_pairs(), d.num_inlier_matches()
            print(f"{name:26s} {dt:8.1f} {pairs:15d} {inliers:15d} {load:5.1f}", flush=True)
            for p in Path(tmp).glob("m.db*"):
                p.unlink()

        run("default")
        run("no verification", verification=False)
        run("RANSAC max 1000 trials", trials=1000)
        run(f"RANSAC on {args.threads} thread(s)", threads=args.threads)
        run("default again")


if __name__ == "__main__":
    main()
