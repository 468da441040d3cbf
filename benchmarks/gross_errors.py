"""Where are the gross errors? Pixels off by more than 50 %, split by whether the true 3D point lies
inside any used neighbour's view (frustum only; occlusion is not modelled). The used neighbours are
the ones ``select`` chose (read back from the run's views.json), not the first N frames.

Usage: .venv/bin/python benchmarks/gross_errors.py [--model CK ...] [--sets scannet0708,kinect_ch5]
Each model runs as ``--method deepmvs --model CK`` next to ``--method classical``, on the real sets of
benchmarks/multiview.py (same ranges and GT masks), at N = 1 and 2. Columns: abs_rel, gross share of the
valid GT pixels, the share of those whose true point no neighbour sees ("out of view"), and the gross
share among the out-of-view and among the in-view pixels; too far = predicted depth > 1.5 x GT.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import cv2
import numpy as np
from multiview import _sets

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import EvalOptions, evaluate_workspace
from deepmvs_cli.evaluation.samples import write_posed_workspace
from deepmvs_cli.io import depthmap as dm
from deepmvs_cli.io.views import load_views


def in_view(gt: np.ndarray, ref: Camera, nbrs: list[Camera]) -> np.ndarray:
    """(H, W) bool: the GT point of each pixel projects inside at least one neighbour (in front of it).
    Cameras are ``cam_from_world`` with array-index pixel centres (deepmvs_cli.core.camera)."""
    H, W = gt.shape
    v, u = np.mgrid[0:H, 0:W]
    rays = np.linalg.inv(ref.K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    X_cam = rays * gt.ravel()
    R0, t0 = ref.cam_from_world[:, :3], ref.cam_from_world[:, 3:]
    X = R0.T @ (X_cam - t0)
    seen = np.zeros(H * W, bool)
    for c in nbrs:
        Y = c.cam_from_world[:, :3] @ X + c.cam_from_world[:, 3:]
        p = c.K @ Y
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = p[0] / p[2], p[1] / p[2]
        seen |= (p[2] > 0) & (x >= 0) & (x <= c.width - 1) & (y >= 0) & (y <= c.height - 1)
    return seen.reshape(H, W)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", action="append", default=[])
    ap.add_argument("--sets", default="scannet0708,kinect_ch5")
    args = ap.parse_args()
    wanted = set(args.sets.split(","))
    runs: list[tuple[str, str | None]] = [("classical", None)] + [(m, m) for m in args.model]
    print(
        f"{'set':12s} {'N':>2s} {'method':28s} {'abs_rel':>7s} {'gross':>6s} {'of them out of view':>19s} "
        f"{'gross | out':>11s} {'gross | in':>10s} {'too far':>7s}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for name, sample, ns, rng in _sets(Path(tmp)):
            if name not in wanted:
                continue
            root = Path(tmp) / name
            ws = Workspace(root / "ws")
            write_posed_workspace(ws, sample)
            gt_dir = root / "gt"
            gt_dir.mkdir()
            for n, d in zip(sample.names, sample.depths, strict=True):
                if d is not None:
                    np.save(gt_dir / f"{n}.npy", d)
            gt = sample.depths[0]
            valid = (gt > rng["min_depth"]) & (gt < rng["max_depth"])
            for N in ns[:2]:
                for label, model in runs:
                    meth = "classical" if model is None else "deepmvs"
                    depth = DepthOptions(
                        method=meth,
                        image_height=min(480, sample.images[0].shape[0]),
                        num_neighbors=N,
                        max_disparity=rng["max_disparity"],
                        aggregate="guided",
                    )
                    if model:
                        depth = dataclasses.replace(depth, method_options={"model": model})
                    opts = EvalOptions(
                        methods=(meth,),
                        models=(model,) if model else (),
                        depth=depth,
                        min_depth=rng["min_depth"],
                        max_depth=rng["max_depth"],
                        rephoto=False,
                    )
                    work = root / f"work_{N}_{len(label)}_{abs(hash(label))}"
                    rows = evaluate_workspace(ws, gt_dir, work, opts, (meth,))
                    out_ws = Workspace(next(p for p in work.iterdir() if p.is_dir()))
                    # the neighbours the depth stage used: select's choice, not the first N frames
                    used = load_views(out_ws).by_name()[sample.names[0]].neighbor_names(N)
                    cams = dict(zip(sample.names, sample.cameras, strict=True))
                    seen = in_view(gt, sample.cameras[0], [cams[n] for n in used])
                    disp = dm.read_arrays(out_ws.depth_path(sample.names[0]), (dm.DISPARITY,))[dm.DISPARITY]
                    d = cv2.resize(disp.astype(np.float32), gt.shape[::-1], interpolation=cv2.INTER_NEAREST)
                    with np.errstate(divide="ignore"):
                        pred = np.where(d > 0, 1.0 / d, np.inf)
                    rel = np.abs(pred - gt) / np.maximum(gt, 1e-6)
                    gross = valid & (rel > 0.5)
                    far = valid & (pred > 1.5 * gt)
                    out_v, in_v = valid & ~seen, valid & seen
                    of_gross = (gross & ~seen).sum() / max(gross.sum(), 1)
                    print(
                        f"{name:12s} {N:2d} {label[-28:]:28s} {rows[0]['metrics']['abs_rel']:7.3f} "
                        f"{gross.sum() / valid.sum():6.3f} {of_gross:19.3f} "
                        f"{(gross & out_v).sum() / max(out_v.sum(), 1):11.3f} "
                        f"{(gross & in_v).sum() / max(in_v.sum(), 1):10.3f} {far.sum() / valid.sum():7.3f}",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
