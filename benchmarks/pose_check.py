"""How far the given poses of the DeMoN dev pairs miss their own images (``depth --pose-check``).

Usage: .venv/bin/python benchmarks/pose_check.py [--train | --gt-fit]

For each sample (view 0 = reference, view 1 its neighbour, given poses, full resolution): the
pose check of ``deepmvs_cli.mvs.posecheck.check_pair`` -- RANSAC inliers, the median Sampson distance (px)
of the given and of the re-estimated relative pose, the change in rotation and translation direction,
and whether ``depth`` would sweep with the re-estimated pose. With ``../shared/data`` absent it says
so and stops.

``--gt-fit``: a diagnosis of the data, not of deepmvs (it reads the GT depth): OpenCV SIFT matches
(ratio 0.8; the RANSAC inliers of a fundamental matrix at 1 px) of view 0 lifted with view 0's GT depth
and projected into view 1 with the given relative pose, its translation scaled by s: the median distance
to the match at s = 1 and at the best s in [0.2, 5]. A pose that fits its own GT depth gives about a
pixel at s = 1.

``--train``: the tuning set instead (no evaluation data): the 19 posed RGB-D pairs that
``benchmarks/train_pairs.py`` draws from ``../shared/data/train`` by its fixed rule, each scored as a
DeMoN-style pair (max disparity 2, height 480, GT in [0.5, 10] m) with ``--no-pose-check`` and with
the check: abs_rel per pair and the mean.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deepmvs_cli.evaluation.samples import load_demon_sample
from deepmvs_cli.mvs.posecheck import check_pair

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "demon_test_dev"


def train() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import train_pairs as tp

    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.core.workspace import Workspace
    from deepmvs_cli.evaluation.runs import score_posed_sample

    if not tp.TRAIN.is_dir():
        sys.exit(f"skipped: {tp.TRAIN} not found")
    rows = []
    print(f"{'sequence':20s} {'i':>3s} {'j':>3s} {'motion px':>9s} {'off':>6s} {'on':>6s}  check")
    for seq_name, i, j, motion in tp.train_pairs():
        seq = tp.TRAIN / seq_name
        s = tp.pair_sample(seq, i, j)
        c = check_pair(s.images[0], s.cameras[0], s.images[1], s.cameras[1])
        res = []
        for on in (False, True):
            with tempfile.TemporaryDirectory() as tmp:
                opts = DepthOptions(image_height=480, pose_check=on)
                res.append(score_posed_sample(s, Workspace(Path(tmp) / "ws"), opts, 0.5, 10.0)["abs_rel"])
        info = "-" if c is None else f"{c.inliers} inliers, {c.given_px:.2f} -> {c.fitted_px:.2f} px"
        if c is not None and c.corrected is not None:
            info += f", corrected ({c.rotation_change:.2f} / {c.direction_change:.1f} deg)"
        row = f"{seq_name:20s} {i:3d} {j:3d} {motion:9.1f} {res[0]:6.3f} {res[1]:6.3f}"
        print(f"{row}  {info}", flush=True)
        rows.append(res)
    r = np.array(rows)
    off, on = r[:, 0].mean(), r[:, 1].mean()
    print(f"mean abs_rel: --no-pose-check {off:.3f}, --pose-check {on:.3f} ({len(r)} pairs)")


def gt_fit(s) -> tuple[int, float, float, float]:  # noqa: ANN001 (a PosedSample)
    """(inlier matches with GT depth, median px at the given translation, best scale, median px there)."""
    import cv2

    sift = cv2.SIFT_create(4000)
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in s.images]
    (k0, d0), (k1, d1) = (sift.detectAndCompute(g, None) for g in gray)
    good = [a for a, b in cv2.BFMatcher().knnMatch(d0, d1, k=2) if a.distance < 0.8 * b.distance]
    p0 = np.array([k0[a.queryIdx].pt for a in good])
    p1 = np.array([k1[a.trainIdx].pt for a in good])
    z = s.depths[0][np.rint(p0[:, 1]).astype(int), np.rint(p0[:, 0]).astype(int)]
    p0, p1, z = p0[z > 0], p1[z > 0], z[z > 0]
    # only matches that fit one epipolar geometry (RANSAC, 1 px): the outliers would set the median
    _, inl = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.0, 0.999)
    keep = inl.ravel().astype(bool)
    p0, p1, z = p0[keep], p1[keep], z[keep]
    c0, c1 = s.cameras
    R, t = c1.relative_to(c0)  # view 1 from view 0
    X = (np.linalg.inv(c0.K) @ np.c_[p0, np.ones(len(p0))].T) * z

    def px(scale: float) -> float:
        h = c1.K @ (R @ X + scale * t[:, None])
        return float(np.median(np.hypot(h[0] / h[2] - p1[:, 0], h[1] / h[2] - p1[:, 1])))

    scales = np.exp(np.linspace(np.log(0.2), np.log(5.0), 201))
    errs = [px(sc) for sc in scales]
    k = int(np.argmin(errs))
    return len(p0), px(1.0), float(scales[k]), errs[k]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", action="store_true", help="the train pairs, with and without the check")
    ap.add_argument("--gt-fit", action="store_true", help="how well the given poses fit the GT depth")
    args = ap.parse_args()
    if args.train:
        train()
        return
    if args.gt_fit:
        if not DATA.is_dir():
            sys.exit(f"skipped: {DATA} not found")
        print(f"{'sample':22s} {'matches':>7s} {'px at s=1':>9s} {'best s':>6s} {'px there':>8s}")
        for name in (DATA / "samples.txt").read_text().split():
            n, e1, best, eb = gt_fit(load_demon_sample(DATA / name))
            print(f"{name:22s} {n:7d} {e1:9.2f} {best:6.2f} {eb:8.2f}", flush=True)
        return
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found")
    head = f"{'sample':22s} {'inliers':>7s} {'given px':>8s} {'fitted px':>9s} {'rot deg':>7s}"
    head += f" {'dir deg':>7s}"
    print(f"{head}  swept with")
    for name in (DATA / "samples.txt").read_text().split():
        s = load_demon_sample(DATA / name)
        t0 = time.perf_counter()
        c = check_pair(s.images[0], s.cameras[0], s.images[1], s.cameras[1])
        sec = time.perf_counter() - t0
        if c is None:
            print(f"{name:22s} {'-':>7s} {'too few matches to tell':>35s}  given pose ({sec:.2f} s)")
            continue
        used = "re-estimated" if c.corrected is not None else "given"
        print(
            f"{name:22s} {c.inliers:7d} {c.given_px:8.2f} {c.fitted_px:9.2f} {c.rotation_change:7.2f} "
            f"{c.direction_change:7.1f}  {used} pose ({sec:.2f} s)"
        )


if __name__ == "__main__":
    main()
