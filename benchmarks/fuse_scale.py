"""Fusion at scale: seconds and peak RSS of `run_fuse` against the number of views.

Usage:
    .venv/bin/python benchmarks/fuse_scale.py --views 50,100,200,1000 --size 160x120 [--max-memory MB]
    .venv/bin/python benchmarks/fuse_scale.py --views 100 --size 640x480 --profile

The scene grows with the number of views (so the cloud does too): a textured height field along a
corridor, 0.15 units of path per view, cameras 3 units up looking forward and down; each camera's
16 nearest cameras are its views.json neighbours (what `select` keeps by default). Depth maps are
exact (open3d ray casting, written straight into the workspace: the dense matcher is not run), with
colour images (so that colour reading is part of the cost) and a COLMAP model of the cameras. Each
fusion runs in its own subprocess (`--child`), which reports its wall time and its peak RSS (VmHWM, so
including the Python, numpy and open3d imports, also printed alone as "imports"). ``--profile`` prints
a cProfile of one run. The machine is often shared: the load average is printed before and after, and
"probe" is the seconds of a fixed numpy workload in the same process (compare it between rows and
runs: larger means the run got less CPU), and "cpu" the user + system seconds of the fusion itself (all
its threads; on 2 cores the wall time is at least half of it, whatever else runs). ``PYTHONPATH=<tree>/src``
runs another tree's fusion (a "before" copy) on the same workspaces.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

STEP = 0.15  # path length per view
NEIGHBOURS = 16


def _height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 0.35 * np.sin(0.7 * x) * np.cos(0.5 * y) + 0.15 * np.sin(2.1 * x + 1.3 * y) + 0.05 * np.cos(5 * x)


def _terrain(length: float):  # noqa: ANN202
    import open3d as o3d

    xs = np.arange(-6.0, length + 14.0, 0.1)
    ys = np.arange(-9.0, 9.0, 0.1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.stack([X, Y, _height(X, Y)], -1).reshape(-1, 3)
    nx, ny = X.shape
    i = np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None, :]
    i = i.ravel()
    T = np.concatenate([np.stack([i, i + ny, i + 1], -1), np.stack([i + 1, i + ny, i + ny + 1], -1)])
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(V.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(T.astype(np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def _cameras(n: int, width: int, height: int) -> list:
    from deepmvs_cli.core.camera import Camera
    from deepmvs_cli.evaluation.synthetic import look_at

    rng = np.random.default_rng(0)
    f = 0.9 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    cams = []
    for i in range(n):
        c = np.array([i * STEP, rng.uniform(-0.3, 0.3), 3.0 + rng.uniform(-0.1, 0.1)])
        target = np.array([c[0] + 3.0, rng.uniform(-0.5, 0.5), 0.0])
        cams.append(Camera(K, look_at(c, target), width, height))
    return cams


def make_workspace(root: Path, n: int, width: int, height: int) -> None:
    """Depth maps, images and views.json of ``n`` views of the corridor scene under ``root``."""
    import cv2
    import open3d as o3d

    from deepmvs_cli.core.workspace import Workspace, write_json
    from deepmvs_cli.io.colmap_model import write_model
    from deepmvs_cli.io.depthmap import write_arrays

    ws = Workspace(root)
    ws.depth_dir.mkdir(parents=True, exist_ok=True)
    ws.images_dir.mkdir(parents=True, exist_ok=True)
    scene = _terrain(n * STEP)
    cams = _cameras(n, width, height)
    names = [f"view_{i:04d}.png" for i in range(n)]
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    for i, (cam, name) in enumerate(zip(cams, names, strict=True)):
        M = cam.R.T @ np.linalg.inv(cam.K)  # world direction (camera z = 1) of pixel (u, v)
        d = np.stack([u * M[c, 0] + v * M[c, 1] + M[c, 2] for c in range(3)], -1)
        o = np.broadcast_to(cam.center, d.shape)
        rays = np.concatenate([o, d], -1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)  # = z-depth
        hit = np.isfinite(t)
        X = cam.center + np.where(hit, t, 0)[..., None] * d
        x, y = X[..., 0], X[..., 1]
        rgb = np.stack([np.sin(3 * x), np.sin(3 * y), np.sin(7 * x + 5 * y)], -1)
        rgb = np.where(hit[..., None], 0.5 + 0.45 * rgb, 0.9)
        cv2.imwrite(str(ws.image_path(name)), cv2.cvtColor((rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        disp = np.where(hit, 1.0 / np.where(hit, t, 1.0), 0.0).astype(np.float32)
        write_arrays(
            ws.depth_path(name),
            {
                "disparity": disp,
                "confidence": np.ones_like(disp),
                "K": cam.K,
                "cam_from_world": cam.cam_from_world,
                "image_id": np.int64(i + 1),
                "image_name": np.str_(name),
            },
        )
    ws.sparse_dir.mkdir(parents=True, exist_ok=True)
    write_model(ws.sparse_dir, names, cams)
    centres = np.stack([c.center for c in cams])
    views = []
    for i, name in enumerate(names):
        dist = np.linalg.norm(centres - centres[i], axis=1)
        order = [j for j in np.argsort(dist, kind="stable") if j != i][:NEIGHBOURS]
        views.append(
            {
                "id": i + 1,
                "name": name,
                "neighbors": [{"id": int(j) + 1, "name": names[j]} for j in order],
                "max_disparity": 1.0,
            }
        )
    write_json(ws.views_path, {"format": 1, "views": views})


def _peak_rss_mb() -> float:
    """VmHWM of this process (``ru_maxrss`` would carry the parent's peak over the exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _probe() -> float:
    """Seconds of a fixed numpy workload (how much CPU this run got)."""
    rng = np.random.default_rng(0)
    a = rng.random(2_000_000)
    t0 = time.perf_counter()
    for _ in range(20):
        np.sort(a * 1.0001)
    return time.perf_counter() - t0


def child(root: Path, options: dict, profile: bool) -> None:
    import open3d  # noqa: F401 - counted with the imports

    from deepmvs_cli.core.settings import FuseOptions
    from deepmvs_cli.core.workspace import Workspace
    from deepmvs_cli.fusion.fuse import run_fuse

    rss_imports = _peak_rss_mb()
    probe = _probe()
    opts = FuseOptions(**options)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    if profile:
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
    rep = run_fuse(Workspace(root), root / "fused.ply", opts)
    if profile:
        pr.disable()
        pstats.Stats(pr, stream=sys.stderr).sort_stats("tottime").print_stats(15)
    secs = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = cpu1.ru_utime - cpu0.ru_utime + cpu1.ru_stime - cpu0.ru_stime
    rss = _peak_rss_mb()
    print(
        json.dumps(
            {
                "seconds": secs,
                "cpu": cpu,
                "load": os.getloadavg()[0],
                "peak_rss_mb": rss,
                "imports_rss_mb": rss_imports,
                "points": rep.num_points,
                "normals": rep.normals + (f" ({rep.normal_slabs} slabs)" if rep.normal_slabs else ""),
                "maps_loaded": rep.maps_loaded,
                "probe": probe,
                "timings": rep.timings,
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", default="50,100,200,1000")
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--max-memory", type=float, default=None, help="FuseOptions.max_memory (MB)")
    ap.add_argument("--normals", default=None, help="FuseOptions.normals (auto, cloud, view)")
    ap.add_argument("--options", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="Build the workspaces here (and keep them).")
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child, json.loads(args.options), args.profile)
        return
    options = {k: v for k, v in (("max_memory", args.max_memory), ("normals", args.normals)) if v is not None}
    width, height = (int(s) for s in args.size.lower().split("x"))
    counts = [int(s) for s in args.views.split(",")]
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores; load {os.getloadavg()}")
    print(f"# size {width}x{height}, options {options or 'default'}")
    cols = "views | points | seconds | cpu (s) | peak RSS (MB) | imports RSS (MB)"
    cols += " | scan / fuse / normals+write (s)"
    print(f"| {cols} | normals | probe (s) | load |")
    print("|---:|---:|---:|---:|---:|---:|---|---|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        for n in counts:
            root = base / f"ws_{n}_{width}x{height}"
            if not (root / "views.json").is_file():
                make_workspace(root, n, width, height)
            (root / "fused.ply").unlink(missing_ok=True)
            cmd = [sys.executable, __file__, "--child", str(root), "--options", json.dumps(options)]
            if args.profile:
                cmd.append("--profile")
            res = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if res.returncode != 0:
                print(res.stderr, file=sys.stderr)
                raise SystemExit(f"fusion of {n} views failed")
            if args.profile:
                print(res.stderr, file=sys.stderr)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            tm = r["timings"]
            cells = [
                str(n),
                f"{r['points']:,}",
                f"{r['seconds']:.1f}",
                f"{r.get('cpu', 0):.1f}",
                f"{r['peak_rss_mb']:.0f}",
                f"{r['imports_rss_mb']:.0f}",
                " / ".join(f"{tm.get(k, 0):.1f}" for k in ("load", "fuse", "normals_write")),
                r.get("normals", ""),
                f"{r.get('probe', 0):.2f}",
                f"{r.get('load', 0):.1f}",
            ]
            print("| " + " | ".join(cells) + " |", flush=True)
    print(f"# load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
