"""Tune the sparse-point prior (``--prior``) on posed two-view pairs from ``../shared/data/train``.

Usage: .venv/bin/python benchmarks/tune_prior.py [--cache DIR] [--grid JSON] [--per-pair]
       .venv/bin/python benchmarks/tune_prior.py --timing REPEATS

The DeMoN dev protocol on training data: each pair (reference, one neighbour) is written as a posed
workspace, ``sfm --known-poses`` triangulates its points (two-view tracks, as for a user's posed pair),
the classical matcher's grid log-probabilities are computed once (max disparity 2, height 480) and
cached; then every prior setting of the grid is applied to the cached volume, followed by the default
aggregation + DenseCRF + sub-plane, and scored against the sensor depth in [0.5, 10] m (abs_rel, and
the abs_rel of the most confident half of the pixels, photometric confidence).

Pairs are drawn by a fixed rule (no look at any evaluation sample): indoor sequences only, frames
(i, j) whose camera motion is f * baseline / median depth of 10 to 150 px and whose rotation is under
25 degrees, spread over that range in log steps, a fixed number per sequence. Nothing here reads
``demon_test_dev`` or any other evaluation folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.images import read_rgb, read_unchanged
from deepmvs_cli.core.settings import DepthOptions, PriorOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import image_metrics
from deepmvs_cli.evaluation.samples import PosedSample, triangulate_posed_workspace
from deepmvs_cli.io.colmap_model import read_model
from deepmvs_cli.io.views import load_views
from deepmvs_cli.mvs.matchers import get_matcher
from deepmvs_cli.mvs.prior import apply_prior_arrays, calibrated_weight, view_points
from deepmvs_cli.mvs.refine.crf import aggregate_and_refine
from deepmvs_cli.mvs.stages import _infer, prepare_sweep

TRAIN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"
# indoor sequences and the number of pairs drawn from each. Left out: KITTI (outdoor LiDAR, mostly
# beyond 10 m), tsdf_tabletop (GT mostly nearer than 0.5 m), ScanNet 0707 (its 3 frames move < 5 px).
PAIRS_PER_SEQUENCE = {
    "7scenes_redkitchen": 5,
    "sun3d_studyroom_a": 4,
    "sun3d_studyroom_b": 4,
    "tartanair_hospital": 4,
    "replica_office0": 2,
}
MIN_DEPTH, MAX_DEPTH = 0.5, 10.0


def load_sequence(seq: Path) -> tuple[list[Path], list[Path], np.ndarray, np.ndarray]:
    rgb = sorted(p for p in (seq / "rgb").iterdir() if p.suffix.lower() in (".jpg", ".png"))
    depth = [seq / "depth" / f"{p.stem}.png" for p in rgb]
    K = np.loadtxt(seq / "K.txt").reshape(3, 3)
    poses = np.loadtxt(seq / "cam_from_world.txt", ndmin=2).reshape(-1, 3, 4)
    return rgb, depth, K, poses


def _depth_m(path: Path) -> np.ndarray:
    return read_unchanged(path).astype(np.float32) / 1000.0


def draw_pairs(seq: Path, count: int) -> list[tuple[int, int, float]]:
    """(i, j, motion px) pairs of ``seq`` by the rule of the module docstring."""
    rgb, depth, K, poses = load_sequence(seq)
    n = len(rgb)
    med = {}
    cand = []
    for i, j in itertools.combinations(range(n), 2):
        if j - i > 30:
            continue
        Ri, Rj = poses[i][:, :3], poses[j][:, :3]
        ci, cj = -Ri.T @ poses[i][:, 3], -Rj.T @ poses[j][:, 3]
        rot = np.degrees(np.arccos(np.clip((np.trace(Rj @ Ri.T) - 1) / 2, -1, 1)))
        if rot > 25:
            continue
        if i not in med:
            d = _depth_m(depth[i])
            ok = (d > MIN_DEPTH) & (d < MAX_DEPTH)
            med[i] = float(np.median(d[ok])) if ok.mean() > 0.3 else np.nan
        if not np.isfinite(med[i]):
            continue
        motion = K[0, 0] * float(np.linalg.norm(ci - cj)) / med[i]
        if 10 <= motion <= 150:
            cand.append((i, j, motion))
    if not cand:
        return []
    # spread over log(motion): one pair nearest to each of `count` log-spaced targets, distinct frames
    targets = np.geomspace(12, 120, count)
    out: list[tuple[int, int, float]] = []
    used: set[int] = set()
    for t in targets:
        best = min(
            (c for c in cand if c[0] not in used and c[1] not in used),
            key=lambda c: abs(np.log(c[2] / t)),
            default=None,
        )
        if best is not None:
            out.append(best)
            used.update(best[:2])
    return out


def train_pairs() -> list[tuple[str, int, int, float]]:
    """(sequence name, i, j, motion px) of every pair the rule draws, in order (the tuning set of
    this script, ``pose_check.py --train`` and ``confidence.py --train``); absent sequences skipped."""
    return [
        (name, i, j, motion)
        for name, count in PAIRS_PER_SEQUENCE.items()
        if (TRAIN / name).is_dir()
        for i, j, motion in draw_pairs(TRAIN / name, count)
    ]


def pair_sample(seq: Path, i: int, j: int) -> PosedSample:
    rgb, depth, K, poses = load_sequence(seq)
    images = [read_rgb(rgb[k]) for k in (i, j)]
    cams = [Camera(K, poses[k], im.shape[1], im.shape[0]) for k, im in zip((i, j), images, strict=True)]
    return PosedSample(["0000.png", "0001.png"], images, cams, [_depth_m(depth[i]), _depth_m(depth[j])])


def build_cache(cache: Path, options: DepthOptions) -> list[Path]:
    """One npz per pair: the matcher's grid log-probabilities, the reference, its camera, the sparse
    points' pixels and disparities (at the sweep resolution) and the GT depth."""
    cache.mkdir(parents=True, exist_ok=True)
    matcher = get_matcher(options.method, **options.matcher_kwargs())
    out = []
    for name, i, j, motion in train_pairs():
        seq = TRAIN / name
        path = cache / f"{name}_{i:04d}_{j:04d}.npz"
        out.append(path)
        if path.exists():
            continue
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            ws = Workspace(Path(tmp) / "ws")
            n_pts = triangulate_posed_workspace(ws, pair_sample(seq, i, j))
            model = read_model(ws.sparse_dir)
            entry = next(e for e in load_views(ws) if e.name == "0000.png")
            sweep = prepare_sweep(ws, model, entry, options)
            lp = _infer(matcher, sweep)
            uv, disp = view_points(model, entry, sweep.ref_camera)
        gt = _depth_m(load_sequence(seq)[1][i])
        np.savez_compressed(
            path,
            log_probs=lp.numpy().astype(np.float16),
            ref_rgb=sweep.ref_rgb,
            max_disparity=sweep.max_disparity,
            uv=uv,
            disp=disp,
            gt=gt,
            motion=motion,
        )
        print(
            f"cached {path.name}: motion {motion:.0f} px, {n_pts} points, {len(disp)} seen "
            f"({time.perf_counter() - t0:.1f} s)",
            flush=True,
        )
    return out


def score(path: Path, prior: PriorOptions | None, options: DepthOptions) -> dict[str, float]:
    with np.load(path) as z:
        lp = torch.from_numpy(z["log_probs"].astype(np.float32))
        rgb, max_disp, uv, disp, gt = z["ref_rgb"], float(z["max_disparity"]), z["uv"], z["disp"], z["gt"]
    hw = rgb.shape[:2]
    weight = float("nan")
    if prior is not None and len(disp) >= prior.min_points:
        weight = calibrated_weight(lp, uv, disp, hw, max_disp, prior) if prior.calibrate else prior.weight
        lp = apply_prior_arrays(
            lp, uv, disp, hw, max_disp, dataclasses.replace(prior, weight=weight, calibrate=False), rgb
        )
    res, _ = aggregate_and_refine(lp, rgb, max_disp, options)
    conf = res.confidence
    if res.disparity.shape != gt.shape:
        conf = cv2.resize(conf, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
    m = image_metrics(res.disparity, gt, min_depth=MIN_DEPTH, max_depth=MAX_DEPTH, confidence=conf)
    return {
        "abs_rel": m["abs_rel"],
        "conf50": m["abs_rel@conf50"],
        "a1": m["a1"],
        "weight": weight,
    }


GRIDS = {
    "none": [None],
}


def timing(repeats: int) -> None:
    """Seconds of ``run_depth`` for one reference with the prior off and on, back to back (the scene
    of benchmarks/stages.py: synthetic, 640 x 480, 4 neighbours, D = 100, SfM points), best of
    ``repeats``, with the load average."""
    import os

    from deepmvs_cli.core.settings import SfmOptions
    from deepmvs_cli.evaluation.synthetic import make_scene, write_scene
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.reconstruction import run_sfm
    from deepmvs_cli.sfm.select import run_select

    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        scene_dir = Path(tmp) / "scene"
        write_scene(make_scene(seed=0, num_views=5, width=640, height=480), scene_dir)
        ws = Workspace(Path(tmp) / "ws")
        run_sfm(scene_dir / "images", ws, SfmOptions(camera_model="PINHOLE", single_camera=True))
        run_select(ws)
        base = DepthOptions(image_height=480, num_neighbors=4, consistency=False, overwrite=True)
        t: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(repeats):
            for prior in (False, True):
                t0 = time.perf_counter()
                run_depth(ws, ["view_002.png"], False, dataclasses.replace(base, prior=prior))
                t[prior].append(time.perf_counter() - t0)
        n = len(read_model(ws.sparse_dir).points)
    print(
        f"load average at start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}, "
        f"at the end {os.getloadavg()[0]:.2f}"
    )
    print(f"run_depth, one 640 x 480 reference, 4 neighbours, {n} sparse points (best of {repeats}):")
    print(
        f"  without the prior {min(t[False]):.2f} s, with it {min(t[True]):.2f} s "
        f"({100 * (min(t[True]) / min(t[False]) - 1):+.0f} %)"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "deepmvs_tune_prior")
    ap.add_argument("--grid", default="none", help="a key of GRIDS, or JSON: PriorOptions fields (see main)")
    ap.add_argument("--only-cache", action="store_true")
    ap.add_argument("--per-pair", action="store_true", help="print every pair's abs_rel too")
    ap.add_argument("--timing", type=int, default=0, metavar="REPEATS", help="only time depth with/without")
    args = ap.parse_args()
    if args.timing:
        timing(args.timing)
        return
    if not TRAIN.is_dir():
        sys.exit(f"skipped: {TRAIN} not found")
    options = DepthOptions(image_height=480, max_disparity=2.0, num_neighbors=1, device="cpu")
    paths = build_cache(args.cache, options)
    if args.only_cache:
        return
    if args.grid in GRIDS:
        settings = GRIDS[args.grid]
    else:
        settings = []
        for grid in (lambda g: g if isinstance(g, list) else [g])(json.loads(args.grid)):
            keys = list(grid)  # a dict of values or lists of values (their product); a list of such dicts
            settings += [
                PriorOptions(**dict(zip(keys, vals, strict=True)))
                for vals in itertools.product(*[v if isinstance(v, list) else [v] for v in grid.values()])
            ]
    base = [score(p, None, options) for p in paths]
    b_all, b_half = np.mean([b["abs_rel"] for b in base]), np.mean([b["conf50"] for b in base])
    print(f"{'setting':60s} abs_rel conf50 ratio  wins")
    print(f"{'no prior':60s} {b_all:.3f}   {b_half:.3f}  {b_half / b_all:.2f}")
    for s in settings:
        if s is None:
            continue
        rows = [score(p, s, options) for p in paths]
        a_all, a_half = np.mean([r["abs_rel"] for r in rows]), np.mean([r["conf50"] for r in rows])
        wins = sum(r["abs_rel"] < b["abs_rel"] for r, b in zip(rows, base, strict=True))
        changed = {
            f.name: getattr(s, f.name)
            for f in dataclasses.fields(s)
            if getattr(s, f.name) != getattr(PriorOptions(), f.name)
        }
        print(
            f"{json.dumps(changed):60s} {a_all:.3f}   {a_half:.3f}  {a_half / a_all:.2f}  {wins}/{len(rows)}"
        )
        if args.per_pair:
            for p, r, b in zip(paths, rows, base, strict=True):
                print(
                    f"    {p.stem:34s} {b['abs_rel']:.3f} -> {r['abs_rel']:.3f}  (weight {r['weight']:.2f})"
                )
        sys.stdout.flush()


if __name__ == "__main__":
    main()
