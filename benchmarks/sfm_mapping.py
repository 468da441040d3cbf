"""Incremental mapping options on fixed matches: seconds against registration and reprojection error.

Usage: .venv/bin/python benchmarks/sfm_mapping.py [--sets ET,kermit,sacre_coeur,sceaux,tabletop50]
       [--variants colmap,ratio1.3,redundant,deepmvs]

For each set: ``deepmvs sfm SET`` once (features and matches with the defaults), then
``pycolmap.incremental_mapping`` on a copy of its database per variant, so every variant maps the
same matches. Variants: ``colmap`` = COLMAP's defaults (global bundle adjustment each time the model
grows by 10 %), ``ratio1.3`` / ``ratio1.5`` = every 30 / 50 % (``ba_global_frames_ratio`` /
``ba_global_points_ratio``),
``redundant`` = global BA ignoring redundant points (``mapper.ba_global_ignore_redundant_points3D``),
``deepmvs`` = what ``deepmvs sfm`` uses (``sfm.reconstruction.mapping_options``), ``deepmvs+...`` =
that with one change (``VARIANTS``: the local bundle adjustments, the global ones' spacing and
refinements, the colour read-back; ``deepmvs+stop36`` = the options before issue 25's last stop).
Set ``EXTRA_SET=NAME=FOLDER`` to add a photo folder of your own as set NAME.
``tabletop50`` is a 50-frame training sequence, used here only as SfM input. The load average is
printed per row.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sfm_options import SETS

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ALL_SETS = {**SETS, "tabletop50": DATA / "train" / "tsdf_tabletop" / "rgb"}
if os.environ.get("EXTRA_SET"):  # NAME=FOLDER: another photo folder (a stand-in made outside the project)
    _n, _, _p = os.environ["EXTRA_SET"].partition("=")
    ALL_SETS[_n] = Path(_p)
VARIANTS: dict[str, dict[str, object]] = {
    "colmap": {},
    "ratio1.3": {"ba_global_frames_ratio": 1.3, "ba_global_points_ratio": 1.3},
    "ratio1.5": {"ba_global_frames_ratio": 1.5, "ba_global_points_ratio": 1.5},
    "redundant": {"mapper.ba_global_ignore_redundant_points3D": True},
    # on top of deepmvs's options: the local bundle adjustments (COLMAP: the 6 images most connected to
    # the new one, 2 refinements, Ceres's iteration limit)
    "deepmvs+local4": {"mapper.ba_local_num_images": 4},
    "deepmvs+refine1": {"ba_local_max_refinements": 1},
    "deepmvs+iter10": {"ba_local_max_num_iterations": 10},
    # the global adjustments: every 100 % growth instead of 50 %, at most 2 refinements (COLMAP: 5),
    # and no colour read-back of the photos at the end
    "deepmvs+ratio2": {"ba_global_frames_ratio": 2.0, "ba_global_points_ratio": 2.0},
    "deepmvs+grefine2": {"ba_global_max_refinements": 2},
    "deepmvs+nocolor": {"extract_colors": False},
    # what `sfm` used before issue 25's last stop: every 50 % growth, colours read back by the mapper
    "deepmvs+stop36": {"ba_global_frames_ratio": 1.5, "ba_global_points_ratio": 1.5, "extract_colors": True},
}


def _options(name: str):  # noqa: ANN202 - pycolmap.IncrementalPipelineOptions
    import pycolmap

    from deepmvs_cli.sfm.reconstruction import mapping_options

    if name == "deepmvs":
        return mapping_options(num_threads=-1)
    plus = name.startswith("deepmvs+")
    o = mapping_options(num_threads=-1) if plus else pycolmap.IncrementalPipelineOptions()
    for key, value in VARIANTS[name].items():
        obj = o
        *path, last = key.split(".")
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, last, value)
    return o


def main() -> None:
    import pycolmap

    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="ET,kermit,sacre_coeur,sceaux,tabletop50")
    ap.add_argument("--variants", default="colmap,ratio1.3,redundant,deepmvs")
    args = ap.parse_args()
    print(f"{'set':12s} {'variant':10s} {'map s':>6s} {'reg':>7s} {'points':>7s} {'reproj':>6s} {'load':>5s}")
    for name in args.sets.split(","):
        src = ALL_SETS[name]
        if not src.is_dir():
            print(f"{name}: skipped ({src} not found)")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            ws = Path(tmp) / "ws"
            subprocess.run(
                [sys.executable, "-m", "deepmvs_cli", "-q", "sfm", str(src), "-w", str(ws)],
                check=True,
                stdout=subprocess.DEVNULL,  # the workspace path
            )
            with pycolmap.Database.open(ws / "database.db") as db:
                n = db.num_images()
            for i, variant in enumerate(args.variants.split(",")):  # a variant may come twice
                run = Path(tmp) / f"{i}-{variant}"
                run.mkdir()
                shutil.copy(ws / "database.db", run / "db.db")
                t0 = time.perf_counter()
                models = pycolmap.incremental_mapping(
                    run / "db.db", src, run / "out", options=_options(variant)
                )
                dt = time.perf_counter() - t0
                rec = max(models.values(), key=lambda r: r.num_reg_images())
                print(
                    f"{name:12s} {variant:10s} {dt:6.1f} {rec.num_reg_images():3d}/{n:<3d} "
                    f"{rec.num_points3D():7d} "
                    f"{rec.compute_mean_reprojection_error():6.3f} {os.getloadavg()[0]:5.2f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
