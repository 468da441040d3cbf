"""Scale: seconds and peak RSS per stage against the number of views; serial vs Ray.

Usage:
    .venv/bin/python benchmarks/scale.py --views 50,200,1000 --size 160x120
        [--num-disparities 100] [--out docs/img/scale.png] [--keep DIR] [--no-ray]

For each N: a synthetic outdoor scene of N views (``evaluation.synthetic``, true poses), then as a user
with known poses would run it, each stage as its own ``deepmvs`` process timed by ``/usr/bin/time``
(wall seconds, peak RSS of that process):

    deepmvs sfm SCENE/images -w WS --known-poses SCENE/sparse --matcher spatial --overlap 8
    deepmvs select -w WS
    deepmvs depth --all -w WS                                    (one process, all its threads)
    deepmvs depth --all -w WS2 --ray auto --ray-cpus 1           (a local Ray: one worker per core)
    deepmvs fuse -w WS

The Ray run's RSS is the driver's only (the workers are separate processes). Prints a markdown table
and draws time and memory against N into ``--out`` (two PNGs: ``*-time.png``, ``*-memory.png``).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent / "deepmvs"


def timed(args: list[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB) of one deepmvs process."""
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        t0 = time.perf_counter()
        subprocess.run(
            ["/usr/bin/time", "-q", "-f", "%e %M", "-o", tf.name, str(BIN), "-q", *args],
            check=True,
            stdout=subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
        )
        wall = time.perf_counter() - t0
        _, rss_kb = tf.read().split()[-2:]
    return wall, int(rss_kb) / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", default="50,200,1000")
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--num-disparities", type=int, default=100)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("docs/img/scale.png"))
    ap.add_argument("--keep", type=Path, default=None, help="keep the scenes and workspaces here")
    args = ap.parse_args()
    from deepmvs_cli.evaluation.runs import plot_lines
    from deepmvs_cli.evaluation.synthetic import make_scene, write_scene

    w, h = (int(x) for x in args.size.split("x"))
    sizes = [int(x) for x in args.views.split(",")]
    root = Path(args.keep or tempfile.mkdtemp(prefix="deepmvs-scale-"))
    rows = []
    print(
        f"# {platform.machine()}, {os.cpu_count()} CPUs; {args.size}, D = {args.num_disparities}", flush=True
    )
    for n in sizes:
        scene, ws, ws2 = root / f"scene-{n}", root / f"ws-{n}", root / f"ws-{n}-ray"
        for p in (ws, ws2):
            shutil.rmtree(p, ignore_errors=True)
        if not (scene / "sparse").exists():
            t0 = time.perf_counter()
            write_scene(make_scene(seed=0, num_views=n, width=w, height=h, supersample=1), scene)
            print(f"rendered {n} views in {time.perf_counter() - t0:.0f} s", flush=True)
        row: dict[str, float] = {"views": n}
        row["sfm_s"], row["sfm_mb"] = timed(
            [
                "sfm",
                str(scene / "images"),
                "-w",
                str(ws),
                "--known-poses",
                str(scene / "sparse"),
                "--matcher",
                "spatial",
                "--overlap",
                "8",
                "--camera-model",
                "PINHOLE",
            ]
        )
        row["select_s"], row["select_mb"] = timed(["select", "-w", str(ws)])
        if not args.no_ray:
            shutil.copytree(ws, ws2)
        dense = ["--all", "--num-disparities", str(args.num_disparities)]
        row["depth_s"], row["depth_mb"] = timed(["depth", "-w", str(ws), *dense])
        if not args.no_ray:
            row["ray_s"], row["ray_mb"] = timed(
                ["depth", "-w", str(ws2), *dense, "--ray", "auto", "--ray-cpus", "1"]
            )
        row["fuse_s"], row["fuse_mb"] = timed(["fuse", "-w", str(ws)])
        rows.append(row)
        print(row, flush=True)
    cols = ["sfm", "select", "depth", "ray", "fuse"]
    print("\n| views | " + " | ".join(f"{c} s | {c} MiB" for c in cols) + " | depth s/view | ray speed-up |")
    print("|---" * (2 + 2 * len(cols) + 1) + "|")
    for r in rows:
        cells = [f"{r.get(f'{c}_s', float('nan')):.1f} | {r.get(f'{c}_mb', float('nan')):.0f}" for c in cols]
        speed = r["depth_s"] / r["ray_s"] if "ray_s" in r else float("nan")
        print(
            f"| {r['views']} | " + " | ".join(cells) + f" | {r['depth_s'] / r['views']:.3f} | {speed:.2f}x |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    xs = [r["views"] for r in rows]
    have = [c for c in cols if all(f"{c}_s" in r for r in rows)]
    t_curves = {c: [r[f"{c}_s"] for r in rows] for c in have}
    m_curves = {c: [r[f"{c}_mb"] for r in rows] for c in have if c != "ray"}
    stem = args.out.with_suffix("")
    plot_lines(
        t_curves,
        xs,
        Path(f"{stem}-time.png"),
        "seconds per stage",
        "views",
        "s",
        max(max(v) for v in t_curves.values()) * 1.1,
    )
    plot_lines(
        m_curves,
        xs,
        Path(f"{stem}-memory.png"),
        "peak RSS per stage",
        "views",
        "MiB",
        max(max(v) for v in m_curves.values()) * 1.1,
    )
    print(f"plots: {stem}-time.png, {stem}-memory.png")
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
