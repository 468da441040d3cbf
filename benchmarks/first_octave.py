"""SIFT's first octave end to end: ``deepmvs run`` per photo set with ``--first-octave -1`` (COLMAP's
default: the image is doubled before the first octave) and ``0`` (it starts at the extraction size),
back to back on the same machine.

Usage: .venv/bin/python benchmarks/first_octave.py [--sets sceaux,sacre_coeur,ET,kermit]
       [--octaves -1,0]

Prints per set and octave: the wall time of ``deepmvs -q run``, SfM's stages (from
``WS/logs/sfm.json``), registered images, sparse points, the mean reprojection error (px, at the
photos' resolution), depth and fusion seconds, and the fused cloud's points, floaters and coverage
(as ``benchmarks/clouds.py`` measures them). The load average is printed per row: wall times under
load are comparable only between rows taken back to back. Skips with a reason when ../shared/data is
absent.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from clouds import deepmvs, floaters
from sfm_options import DATA, SETS

from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.io.views import load_views

#: The columns :func:`run_row` measures (after the callers' own leading columns).
RUN_COLUMNS = (
    "wall extract match map undistort depth fuse registered points3D reproj fused floaters coverage load"
)


def run_row(images: Path, extra: list[str], src: Path | None = None) -> tuple[list[str], dict]:
    """``deepmvs -q run IMAGES [EXTRA]`` in a temporary workspace (with the checkout ``src``, default
    this one): the :data:`RUN_COLUMNS` cells and SfM's ``result`` from ``logs/sfm.json``. Matching and
    mapping include an exhaustive fallback's second pass (``--matcher auto``)."""
    with tempfile.TemporaryDirectory() as tmp:
        ws, cloud = Path(tmp) / "ws", Path(tmp) / "cloud.ply"
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        deepmvs(["-q", "run", str(images), "-w", str(ws), "-o", str(cloud), *extra], src)
        wall = time.perf_counter() - t0
        sfm = json.loads((ws / "logs" / "sfm.json").read_text())
        t, r = sfm["timings_s"], sfm["result"]
        t["match"] = t.get("match", 0.0) + t.get("match_fallback", 0.0)
        t["map"] = t.get("map", 0.0) + t.get("map_fallback", 0.0)
        dep = json.loads((ws / "logs" / "depth.json").read_text())["timings_s"]
        fus = json.loads((ws / "logs" / "fuse.json").read_text())["timings_s"]
        n, fl = floaters(cloud)
        first = sorted(e.name for e in load_views(Workspace(ws)))[0]
        png = Path(tmp) / "view.png"
        view = ["preview", str(cloud), "-w", str(ws), "--view", first, "-o", str(png), "--json"]
        cov = json.loads(deepmvs(view, None).stdout).get("coverage", float("nan"))
    cells = [
        f"{wall:.1f}",
        *(f"{t.get(k, float('nan')):.1f}" for k in ("extract", "match", "map", "undistort")),
        f"{sum(dep.values()):.1f}",
        f"{sum(fus.values()):.1f}",
        f"{r['num_registered']}/{r['num_input_images']}",
        str(r["num_points3D"]),
        f"{r['mean_reproj_error']:.3f}",
        str(n),
        f"{fl:.3f}",
        f"{cov:.3f}",
        f"{load:.1f}",
    ]
    return cells, r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="sceaux,sacre_coeur,ET,kermit")
    ap.add_argument("--octaves", default="-1,0")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    print(f"# {os.cpu_count()} CPUs")
    print(" | ".join(["set", "octave", *RUN_COLUMNS.split()]))
    for name in args.sets.split(","):
        for octave in args.octaves.split(","):
            cells, _ = run_row(SETS[name], ["--first-octave", octave])
            print(" | ".join([name, octave, *cells]), flush=True)


if __name__ == "__main__":
    main()
