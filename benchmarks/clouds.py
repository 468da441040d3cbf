"""Fused clouds of the bundled photo sets: time, completeness and floating points, with renders.

Usage: .venv/bin/python benchmarks/clouds.py [--sets ET,kermit] [--src DIR] [--label now]
       [--method M] [--run-args "MORE RUN OPTIONS"] [--renders docs/img/clouds]

For each set of ``../shared/data/bundler_examples``: ``deepmvs run SET`` (SfM to fused cloud, default
settings) in a temporary workspace, timed; then, on the fused cloud:

- ``points``: the fused points;
- ``floaters``: the fraction open3d's statistical outlier test (20 neighbours, 2 standard deviations)
  removes -- points far from the surface the others lie on, i.e. floating points;
- ``coverage``: the fraction of the reference pixels of the first view that the cloud covers when
  rendered from that view (``deepmvs preview --view``'s coverage), i.e. completeness as a user sees it;
- a render from the first camera and one from above-behind the cameras, written to
  ``--renders/<set>-<label>-{view,orbit}.png``.

``--src DIR`` runs the deepmvs of another checkout (``DIR/src`` on PYTHONPATH, this venv), so before
and after can be compared on the same machine back to back. The load average at the start is printed:
wall times taken while other processes use the cores are not comparable.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.io.views import load_views

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bundler_examples"


def deepmvs(args: list[str], src: Path | None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src / "src")
    return subprocess.run(
        [sys.executable, "-m", "deepmvs_cli", *args], env=env, check=True, capture_output=True, text=True
    )


def floaters(path: Path) -> tuple[int, float]:
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    n = len(pcd.points)
    if n < 30:
        return n, float("nan")
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    return n, 1.0 - len(kept) / n


def first_view_coverage(cloud: Path, ws: Path, render: Path) -> tuple[str, float]:
    """(name, coverage) of the workspace's first view: ``deepmvs preview --view``'s share of its pixels
    the cloud covers (this checkout's renderer), its render written to ``render``."""
    first = sorted(e.name for e in load_views(Workspace(ws)))[0]
    summary = deepmvs(
        ["preview", str(cloud), "-w", str(ws), "--view", first, "-o", str(render), "--json"], None
    )
    return first, json.loads(summary.stdout).get("coverage", float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="ET,kermit")
    ap.add_argument("--src", type=Path, default=None, help="run the deepmvs of this checkout")
    ap.add_argument("--label", default="now")
    ap.add_argument("--method", default=None, help="`run --method` (default: the checkout's default matcher)")
    ap.add_argument("--run-args", default="", help='more `run` options, e.g. "--num-disparities 80"')
    ap.add_argument("--renders", type=Path, default=Path("docs/img/clouds"))
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    args.renders.mkdir(parents=True, exist_ok=True)
    print(f"# {os.cpu_count()} CPUs, load average at start {os.getloadavg()[0]:.2f}, label {args.label}")
    print(f"{'set':8s} {'seconds':>8s} {'points':>9s} {'floaters':>9s} {'coverage':>9s}")
    for name in args.sets.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            ws, cloud = Path(tmp) / "ws", Path(tmp) / "cloud.ply"
            t0 = time.perf_counter()
            extra = (["--method", args.method] if args.method else []) + args.run_args.split()
            deepmvs(["-q", "run", str(DATA / name), "-w", str(ws), "-o", str(cloud), *extra], args.src)
            seconds = time.perf_counter() - t0
            n, fl = floaters(cloud)
            out = args.renders / f"{name}-{args.label}"
            # renders with this checkout's preview (the same renderer for before and after)
            _, cov = first_view_coverage(cloud, ws, Path(f"{out}-view.png"))
            deepmvs(["preview", str(cloud), "-w", str(ws), "-o", f"{out}-orbit.png", "--width", "800"], None)
        print(f"{name:8s} {seconds:8.1f} {n:9d} {fl:9.3f} {np.float64(cov):9.3f}", flush=True)


if __name__ == "__main__":
    main()
