"""The posed pairs of ``../shared/data/train`` the benchmarks score (confidence.py, floaters.py,
pose_check.py): a fixed number of pairs per sequence, drawn by a fixed rule, as DeMoN-format samples."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.images import read_rgb, read_unchanged
from deepmvs_cli.evaluation.samples import PosedSample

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


def depth_m(path: Path) -> np.ndarray:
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
            d = depth_m(depth[i])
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
    return PosedSample(["0000.png", "0001.png"], images, cams, [depth_m(depth[i]), depth_m(depth[j])])
