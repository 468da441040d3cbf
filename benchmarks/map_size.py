"""Depth-map size rules on a photo set: time of `depth` per view and what the fused cloud gets.

Usage: .venv/bin/python benchmarks/map_size.py IMAGES [--rules before,h540,0.52,1.0] [--src DIR]
       [--ws DIR]

``deepmvs sfm IMAGES`` and ``select`` once (in ``--ws``, reused when it has a model), then per rule, in
a copy of that workspace: ``deepmvs depth --all`` (timed) and ``deepmvs fuse``. A rule is ``h540``
(``--image-height 540``), a number (``--max-megapixels N``) or ``before`` (the defaults of the
checkout ``--src``, e.g. a worktree of main). Printed per rule: seconds of `depth` per view, the map
sizes (mean megapixels of the portrait and of the landscape views), the fused points, the fraction
open3d's statistical outlier test removes (floaters, as in ``benchmarks/clouds.py``) and the coverage
of the first view (``deepmvs preview --view``: the fraction of its pixels the cloud covers). The load
average is printed with each row: wall times taken while other processes use the cores are not
comparable.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from clouds import floaters

from deepmvs_cli.core.workspace import Workspace


def deepmvs(args: list[str], src: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src / "src")
    return subprocess.run(
        [sys.executable, "-m", "deepmvs_cli", *args], env=env, check=True, capture_output=True, text=True
    )


def rule_args(rule: str) -> list[str]:
    if rule == "before":
        return []
    if rule.startswith("h"):
        return ["--image-height", rule[1:]]
    return ["--max-megapixels", rule]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images", type=Path)
    ap.add_argument("--rules", default="before,h540,0.52,1.0")
    ap.add_argument("--src", type=Path, default=None, help="the checkout the 'before' rule runs")
    ap.add_argument("--ws", type=Path, default=None, help="the SfM workspace (made when absent)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = args.ws or Path(tmp) / "sfm"
        if not Workspace(base).has_model():
            t0 = time.perf_counter()
            deepmvs(["-q", "sfm", str(args.images), "-w", str(base)])
            print(f"# sfm {time.perf_counter() - t0:.1f} s")
        if not Workspace(base).views_path.is_file():
            deepmvs(["-q", "select", "-w", str(base)])
        print(
            f"{'rule':8s} {'s/view':>7s} {'MP port':>8s} {'MP land':>8s} {'points':>8s} "
            f"{'floaters':>8s} {'coverage':>8s} {'load':>5s}"
        )
        for rule in args.rules.split(","):
            ws = Path(tmp) / f"ws-{rule}"
            shutil.rmtree(ws, ignore_errors=True)
            shutil.copytree(base, ws, ignore=shutil.ignore_patterns("depth", "fused.ply", "report", "logs"))
            load = os.getloadavg()[0]
            src = args.src if rule == "before" else None
            t0 = time.perf_counter()
            deepmvs(["-q", "depth", "--all", "-w", str(ws), *rule_args(rule)], src)
            seconds = time.perf_counter() - t0
            w = Workspace(ws)
            names = w.depth_names()
            port, land = [], []
            for n in names:
                h, wd = np.load(w.depth_path(n))["disparity"].shape
                (port if h > wd else land).append(h * wd / 1e6)
            cloud = ws / "cloud.ply"
            deepmvs(["-q", "fuse", "-w", str(ws), "-o", str(cloud)], src)
            points, fl = floaters(cloud)
            first = sorted(names)[0]
            shot = Path(tmp) / f"{rule}.png"
            summary = deepmvs(
                ["preview", str(cloud), "-w", str(ws), "--view", first, "-o", str(shot), "--json"]
            )
            cov = json.loads(summary.stdout).get("coverage", float("nan"))
            mp = lambda v: f"{np.mean(v):8.3f}" if v else f"{'-':>8s}"  # noqa: E731
            print(
                f"{rule:8s} {seconds / len(names):7.2f} {mp(port)} {mp(land)} {points:8d} {fl:8.3f} "
                f"{np.float64(cov):8.3f} {load:5.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
