"""Plain ``deepmvs run`` end to end, this checkout against another (``--src``), back to back per set.

Usage: cd benchmarks && ../.venv/bin/python run_before_after.py --src OTHER_CHECKOUT
       [--sets tabletop50,sceaux,sacre_coeur,ET,kermit] [--phone-crops] [--standin]

``--phone-crops`` adds the two phone-sized sets of ``first_octave.py --phone-crops`` (sceaux's photos
cropped and resized to 1920 x 1080 and 1080 x 1920, in a temporary folder). ``--standin`` adds the
50-photo stand-in for a phone set: tabletop50's frames upscaled 3x to 1920 x 1440 (bicubic, JPEG 95;
a training sequence, used here only as SfM input).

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


def upscaled(src: Path, dst: Path, factor: int) -> Path:
    """Every JPEG of ``src`` resized ``factor``x (bicubic) into ``dst`` as JPEG 95."""
    import cv2

    dst.mkdir(parents=True)
    for f in sorted(src.glob("*.jpg")):
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        big = cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(dst / f.name), big, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return dst


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="tabletop50,sceaux,sacre_coeur,ET,kermit")
    ap.add_argument("--src", type=Path, required=True, help="the other checkout ('before')")
    ap.add_argument("--phone-crops", action="store_true", help="add 1920x1080 and 1080x1920 crops of sceaux")
    ap.add_argument("--standin", action="store_true", help="add tabletop50 upscaled 3x (1920 x 1440)")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    print(f"# {os.cpu_count()} CPUs")
    print(" | ".join(["set", "checkout", "pairing", *RUN_COLUMNS.split()]))
    with tempfile.TemporaryDirectory() as tmp:
        sets = {name: ALL_SETS[name] for name in args.sets.split(",") if name}
        if args.phone_crops:
            sets.update({name: folder for name, (folder, _, _) in phone_sets(Path(tmp)).items()})
        if args.standin:
            sets["tabletop50_up3"] = upscaled(ALL_SETS["tabletop50"], Path(tmp) / "tabletop50_up3", 3)
        for name, images in sets.items():
            for label, src in (("before", args.src), ("this", None)):
                cells, result = run_row(images, [], src)
                print(" | ".join([name, label, result.get("pairing") or "exhaustive", *cells]), flush=True)


if __name__ == "__main__":
    main()
