"""Plain ``deepmvs run`` end to end, this checkout against another (``--src``), back to back per set.

Usage: cd benchmarks && ../.venv/bin/python run_before_after.py --src OTHER_CHECKOUT
       [--sets tabletop50,sceaux,sacre_coeur,ET,kermit]

Prints per set and checkout: the wall time of ``deepmvs -q run``, SfM's stages (from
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
from sfm_mapping import ALL_SETS
from sfm_options import DATA

from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.io.views import load_views


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="tabletop50,sceaux,sacre_coeur,ET,kermit")
    ap.add_argument("--src", type=Path, required=True, help="the other checkout ('before')")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    print(f"# {os.cpu_count()} CPUs")
    cols = "set checkout pairing wall extract match map undistort depth fuse registered points3D reproj fused"
    cols += " floaters"
    print(" | ".join([*cols.split(), "coverage", "load"]))
    for name in args.sets.split(","):
        for label, src in (("before", args.src), ("this", None)):
            with tempfile.TemporaryDirectory() as tmp:
                ws, cloud = Path(tmp) / "ws", Path(tmp) / "cloud.ply"
                load = os.getloadavg()[0]
                t0 = time.perf_counter()
                deepmvs(["-q", "run", str(ALL_SETS[name]), "-w", str(ws), "-o", str(cloud)], src)
                wall = time.perf_counter() - t0
                sfm = json.loads((ws / "logs" / "sfm.json").read_text())
                t, r = sfm["timings_s"], sfm["result"]
                dep = json.loads((ws / "logs" / "depth.json").read_text())["timings_s"]
                fus = json.loads((ws / "logs" / "fuse.json").read_text())["timings_s"]
                n, fl = floaters(cloud)
                first = sorted(e.name for e in load_views(Workspace(ws)))[0]
                png = Path(tmp) / "view.png"
                view = ["preview", str(cloud), "-w", str(ws), "--view", first, "-o", str(png), "--json"]
                summary = deepmvs(view, None)
                t["match"] = t.get("match", 0.0) + t.get("match_fallback", 0.0)
                t["map"] = t.get("map", 0.0) + t.get("map_fallback", 0.0)
                cov = json.loads(summary.stdout).get("coverage", float("nan"))
            row = [
                name,
                label,
                r.get("pairing") or "exhaustive",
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
            print(" | ".join(row), flush=True)


if __name__ == "__main__":
    main()
