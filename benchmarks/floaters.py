"""Floating points of fused clouds, measured against ground truth (posed RGB-D frames).

Usage: .venv/bin/python benchmarks/floaters.py [--train] [--fuse-options JSON ...] [--keep DIR]
       [--only CLIP,...] [--depth-options JSON]

The statistic of ``benchmarks/clouds.py`` (open3d's statistical outlier test) is relative to the cloud's
own spacing and cannot tell a floating point from a sparsely sampled far surface. Here the sensor depth
says where space is empty. Each clip (a few posed frames) becomes a workspace as ``sfm --known-poses``
makes it (points triangulated at the given poses), gets ``depth --all`` (defaults, height 480;
``--depth-options`` overrides), and is fused once per ``--fuse-options`` (``FuseOptions`` fields as
JSON, plus ``"backend": "colmap"`` for ``fuse --backend colmap``; ``{}`` = the defaults). Of the fused
points that some frame's GT depth covers (the point projects inside that frame, in front of it, onto
a valid GT pixel):

- ``float``: the fraction lying in space a GT depth map sees through: nearer than the GT surface by
  more than 5 % of its depth in some frame (points floating in front of the surfaces);
- ``off``: the fraction not within 5 % of the GT depth in any frame that covers it;
- ``acc``: the fraction within 2 % of the GT depth in every covering frame it is not hidden in;
- ``compl``: the fraction of the GT pixels (every frame, 4 x 4 cells) on which some fused point
  lands within 2 % of the GT depth (completeness).

``--train``: clips of ``../shared/data/train`` (for tuning); default: the evaluation set
``slambook2_rgbd5/kinect_ch5`` (5 real Kinect frames).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.images import read_rgb
from deepmvs_cli.core.settings import DepthOptions, FuseOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.samples import PosedSample, triangulate_posed_workspace
from deepmvs_cli.fusion.fuse import run_fuse
from deepmvs_cli.mvs.stages import run_depth

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FLOAT_TOL = 0.05
ACC_TOL = 0.02

# (sequence, first frame, step, count): a short clip of each training sequence with a few cm
# between frames; the rendered ones have exact poses, the real ones (7-Scenes, SUN3D, Redwood
# tabletop) sensor poses
TRAIN_CLIPS = [
    ("7scenes_redkitchen", 0, 3, 8),
    ("sun3d_studyroom_a", 0, 3, 8),
    ("sun3d_studyroom_b", 0, 3, 8),
    ("tsdf_tabletop", 0, 6, 8),
    ("replica_office0", 0, 1, 4),
]


def train_clip(name: str, first: int, step: int, count: int) -> PosedSample:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import train_pairs as tp

    rgb, depth, K, poses = tp.load_sequence(tp.TRAIN / name)
    idx = list(range(first, min(len(rgb), first + step * count), step))
    images = [read_rgb(rgb[k]) for k in idx]
    cams = [Camera(K, poses[k], im.shape[1], im.shape[0]) for k, im in zip(idx, images, strict=True)]
    return PosedSample(
        [f"{k:04d}.png" for k in idx],
        images,
        cams,
        [tp.depth_m(depth[k]) for k in idx],
        [rgb[k] for k in idx],
    )


def eval_sets() -> list[tuple[str, PosedSample]]:
    from deepmvs_cli.evaluation.samples import load_tum_style_rgbd

    out = []
    s5 = SHARED / "slambook2_rgbd5"
    if (s5 / "kinect_ch5").is_dir():
        K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
        out.append(("kinect_ch5", load_tum_style_rgbd(s5 / "kinect_ch5", K, 1000.0, ".pgm")))
    return out


def _project(cam: Camera, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest pixel (column, row) and depth of world points in ``cam`` (Camera.project)."""
    uv, z = cam.project(pts)
    with np.errstate(invalid="ignore"):
        u, v = (np.rint(uv[:, k]).astype(np.int64, copy=False) for k in (0, 1))
    return u, v, z


def measure(sample: PosedSample, cloud: np.ndarray) -> dict[str, float]:
    n = len(cloud)
    covered = np.zeros(n, bool)
    floating = np.zeros(n, bool)
    near_any = np.zeros(n, bool)  # within FLOAT_TOL of some covering GT surface
    bad_acc = np.zeros(n, bool)
    good_acc = np.zeros(n, bool)
    gt_hit, gt_total = 0, 0
    for cam, gt in zip(sample.cameras, sample.depths, strict=True):
        H, W = gt.shape
        u, v, z = _project(cam, cloud)
        inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        g = np.zeros(n)
        g[inside] = gt[v[inside], u[inside]]
        cov = inside & (g > 0)
        rel = np.full(n, np.inf)
        rel[cov] = (z[cov] - g[cov]) / g[cov]
        covered |= cov
        floating |= cov & (rel < -FLOAT_TOL)
        near_any |= cov & (np.abs(rel) <= FLOAT_TOL)
        visible = cov & (rel <= FLOAT_TOL)  # not hidden behind the GT surface
        bad_acc |= visible & (np.abs(rel) > ACC_TOL)
        good_acc |= visible & (np.abs(rel) <= ACC_TOL)
        # completeness: GT pixels (stride 4) with a fused point within ACC_TOL of depth on them
        sel = cov & (np.abs(rel) <= ACC_TOL)
        gs = gt[::4, ::4] > 0
        gt_total += int(gs.sum())
        # a point lands within the 4 x 4 cell of the sampled pixel
        hit = np.zeros_like(gs)
        hv, hu = v[sel] // 4, u[sel] // 4
        ok = (hv < gs.shape[0]) & (hu < gs.shape[1])
        hit[hv[ok], hu[ok]] = True
        gt_hit += int((hit & gs).sum())
    m = max(1, int(covered.sum()))
    return {
        "points": n,
        "covered": covered.sum() / max(1, n),
        "float": (floating & covered).sum() / m,
        "off": (covered & ~near_any).sum() / m,
        "acc": (good_acc & ~bad_acc).sum() / m,
        "compl": gt_hit / max(1, gt_total),
    }


def _points(path: Path) -> np.ndarray:
    import open3d as o3d

    return np.asarray(o3d.io.read_point_cloud(str(path)).points)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--fuse-options", nargs="*", default=["{}"])
    ap.add_argument("--keep", type=Path)
    ap.add_argument("--depth-options", default="{}", help="DepthOptions fields as JSON")
    ap.add_argument("--only", help="comma-separated clip names")
    args = ap.parse_args()
    if args.train:
        if not (SHARED / "train").is_dir():
            sys.exit(f"skipped: {SHARED / 'train'} not found")
        clips = [(c[0], lambda c=c: train_clip(*c)) for c in TRAIN_CLIPS]
    else:
        if not SHARED.is_dir():
            sys.exit(f"skipped: {SHARED} not found")
        clips = [(n, lambda s=s: s) for n, s in eval_sets()]
    if args.only:
        keep = set(args.only.split(","))
        clips = [c for c in clips if c[0] in keep]
    variants = [json.loads(v) for v in args.fuse_options]
    print(
        f"{'clip':22s} {'fuse options':36s} {'points':>8s} {'covered':>8s} {'float':>7s} {'off':>7s} "
        f"{'acc':>6s} {'compl':>6s}"
    )
    sums: dict[int, list[dict[str, float]]] = {i: [] for i in range(len(variants))}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        for name, load in clips:
            s = load()
            ws = Workspace(root / name)
            if not ws.depth_names():
                triangulate_posed_workspace(ws, s)
                opts = DepthOptions(**{"image_height": 480, **json.loads(args.depth_options)})
                run_depth(ws, [], True, opts)
            for i, v in enumerate(variants):
                out = ws.root / f"fused-{i}.ply"
                fields = dict(v)
                backend = fields.pop("backend", "own")  # {"backend": "colmap"}: pycolmap.stereo_fusion
                run_fuse(ws, out, FuseOptions(**fields), backend=backend)
                r = measure(s, _points(out))
                sums[i].append(r)
                print(
                    f"{name:22s} {json.dumps(v):36s} {r['points']:8d} {r['covered']:8.3f} {r['float']:7.4f} "
                    f"{r['off']:7.4f} {r['acc']:6.3f} {r['compl']:6.4f}",
                    flush=True,
                )
    print()
    for i, v in enumerate(variants):
        rs = sums[i]
        if rs:
            mean = {k: float(np.mean([r[k] for r in rs])) for k in ("float", "off", "acc", "compl")}
            print(
                f"mean {json.dumps(v):36s} float {mean['float']:.4f} off {mean['off']:.4f} "
                f"acc {mean['acc']:.3f} compl {mean['compl']:.4f}"
            )


if __name__ == "__main__":
    main()
