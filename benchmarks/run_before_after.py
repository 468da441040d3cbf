"""Plain ``deepmvs run`` end to end, this checkout against another (``--src``), back to back per set.

Usage: cd benchmarks && ../.venv/bin/python run_before_after.py --src OTHER_CHECKOUT
       [--sets tabletop50,sceaux,sacre_coeur,ET,kermit] [--phone-crops]

``--phone-crops`` adds the two phone-sized sets of ``first_octave.py --phone-crops`` (sceaux's photos
cropped and resized to 1920 x 1080 and 1080 x 1920, in a temporary folder).

Prints per set and checkout the pair strategy SfM used and the columns of
``first_octave.run_row`` (wall time, SfM's stages, registration, reprojection error, depth and fusion
seconds, the fused cloud's points, floaters and coverage, the load average: wall times under load are
comparable only between rows taken back to back). Skips with a reason when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from first_octave import RUN_COLUMNS, phone_sets, run_row
from sfm_mapping import ALL_SETS
from sfm_options import DATA


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="tabletop50,sceaux,sacre_coeur,ET,kermit")
    ap.add_argument("--src", type=Path, required=True, help="the other checkout ('before')")
    ap.add_argument("--phone-crops", action="store_true", help="add 1920x1080 and 1080x1920 crops of sceaux")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    print(f"# {os.cpu_count()} CPUs")
    print(" | ".join(["set", "checkout", "pairing", *RUN_COLUMNS.split()]))
    with tempfile.TemporaryDirectory() as tmp:
        sets = {name: ALL_SETS[name] for name in args.sets.split(",") if name}
        if args.phone_crops:
            sets.update({name: folder for name, (folder, _, _) in phone_sets(Path(tmp)).items()})
        for name, images in sets.items():
            for label, src in (("before", args.src), ("this", None)):
                cells, result = run_row(images, [], src)
                print(" | ".join([name, label, result.get("pairing") or "exhaustive", *cells]), flush=True)


if __name__ == "__main__":
    main()
