"""SfM options on the photo sets: time per COLMAP stage against registration and reprojection error.

Usage: .venv/bin/python benchmarks/sfm_options.py [--sets sceaux,sacre_coeur,ET,kermit]
       [--variants 2000:8192,2000:4096,1600:4096] [--src DIR]

For each set and each variant ``SIZE:FEATURES`` (``--max-image-size SIZE --max-num-features FEATURES``;
``before``: the defaults of the checkout ``--src``): ``deepmvs sfm SET`` in a temporary workspace, then
from its ``logs/sfm.json``: seconds of feature extraction, matching, mapping and undistortion, images
registered of the input, 3D points and the mean reprojection error. The load average is printed with
each row: wall times taken while other processes use the cores are not comparable.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SETS = {
    "sceaux": DATA / "openmvg_sceaux_castle" / "images",
    "sacre_coeur": DATA / "hloc_sacre_coeur" / "mapping",
    "ET": DATA / "bundler_examples" / "ET",
    "kermit": DATA / "bundler_examples" / "kermit",
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="sceaux,sacre_coeur,ET,kermit")
    ap.add_argument("--variants", default="2000:8192,2000:4096,1600:4096")
    ap.add_argument("--src", type=Path, default=None, help="the checkout the 'before' variant runs")
    args = ap.parse_args()
    print(
        f"{'set':12s} {'variant':10s} {'extract':>7s} {'match':>6s} {'map':>6s} {'undist':>6s} "
        f"{'total':>6s} {'reg':>6s} {'points':>6s} {'reproj':>6s} {'load':>5s}"
    )
    for name in args.sets.split(","):
        for variant in args.variants.split(","):
            env, extra = dict(os.environ), []
            if variant == "before":
                if args.src is not None:
                    env["PYTHONPATH"] = str(args.src / "src")
            else:
                size, feats = variant.split(":")
                extra = ["--max-image-size", size, "--max-num-features", feats]
            load = os.getloadavg()[0]
            with tempfile.TemporaryDirectory() as tmp:
                ws = Path(tmp) / "ws"
                cmd = [
                    sys.executable,
                    "-m",
                    "deepmvs_cli",
                    "-q",
                    "sfm",
                    str(SETS[name]),
                    "-w",
                    str(ws),
                    *extra,
                ]
                subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
                doc = json.loads((ws / "logs" / "sfm.json").read_text())
            t, r = doc["timings_s"], doc["result"]
            reg = f"{r['num_registered']}/{r['num_input_images']}"
            print(
                f"{name:12s} {variant:10s} {t['extract']:7.1f} {t['match']:6.1f} {t['map']:6.1f} "
                f"{t['undistort']:6.1f} {t['total']:6.1f} {reg:>6s} {r['num_points3D']:6d} "
                f"{r['mean_reproj_error']:6.3f} {load:5.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
