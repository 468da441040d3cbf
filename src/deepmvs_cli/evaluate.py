"""Measuring results against ground truth: depth metrics, similarity alignment, cloud accuracy.

Convention: depth maps are z-depth along the optical axis in model units, 0 = invalid/unknown.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera


def scored_pixels(
    pred: np.ndarray, gt: np.ndarray, min_depth: float, max_depth: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask of the scored pixels, their predictions, their GT) as every metric here scores them: GT
    in (min_depth, max_depth); an unanswered prediction (0, inf, NaN) counts as the far end, and
    predictions are clipped to [min_depth, far]."""
    mask = (gt > min_depth) & (gt < max_depth) & np.isfinite(gt)
    g = gt[mask].astype(np.float64)
    p = pred[mask].astype(np.float64)
    far = max_depth if np.isfinite(max_depth) else float(g.max()) if len(g) else 1.0
    p = np.clip(np.where((p > 0) & np.isfinite(p), p, far), min_depth, far)
    return mask, p, g


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, min_depth: float = 1e-6, max_depth: float = np.inf
) -> dict[str, float]:
    """Standard depth metrics over pixels with GT in [min_depth, max_depth] (pred 0 or inf counts as
    the far end of the range: a method must answer every pixel).

    Returns abs_rel, abs_diff, sq_rel, rmse, rmse_log, a1, a2, a3 and the pixel count.
    """
    mask, p, g = scored_pixels(pred, gt, min_depth, max_depth)
    if len(g) == 0:
        return {"abs_rel": float("nan"), "n": 0}
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "abs_diff": float(np.mean(np.abs(p - g))),
        "sq_rel": float(np.mean((p - g) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(p) - np.log(g)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
        "n": int(mask.sum()),
    }


SPARSIFICATION_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def sparsification(
    pred: np.ndarray,
    gt: np.ndarray,
    confidence: np.ndarray,
    min_depth: float = 1e-6,
    max_depth: float = np.inf,
    fractions: tuple[float, ...] = SPARSIFICATION_FRACTIONS,
) -> list[float]:
    """Sparsification curve: abs_rel of the most confident ``f`` of the GT pixels, for each ``f``.

    Pixels are those :func:`depth_metrics` scores (GT in range; an unanswered pixel counts at the far
    end); ties in confidence are broken by pixel order, so a constant confidence gives a flat curve up
    to sampling. An honest confidence gives a curve that rises towards f = 1 (the full abs_rel).
    """
    mask, p, g = scored_pixels(pred, gt, min_depth, max_depth)
    if len(g) == 0:
        return [float("nan")] * len(fractions)
    err = np.abs(p - g) / g
    c = np.nan_to_num(confidence[mask].astype(np.float64), nan=-1.0)
    order = np.argsort(-c, kind="stable")
    cum = np.cumsum(err[order])
    out = []
    for f in fractions:
        n = max(1, int(round(f * len(g))))
        out.append(float(cum[n - 1] / n))
    return out


def sim3_from_centers(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) with dst ~ s R src + t, from corresponding camera centres (N >= 3).

    Uses pycolmap's estimator (Umeyama) rather than a hand-written one.
    """
    import pycolmap

    sim = pycolmap.estimate_sim3d(np.asarray(src, np.float64), np.asarray(dst, np.float64))
    if sim is None:
        raise ValueError("cannot align: degenerate camera centres")
    M = np.asarray(sim.matrix())
    s = float(np.cbrt(np.linalg.det(M[:, :3])))
    return s, M[:, :3] / s, M[:, 3]


def backproject_depth(depth: np.ndarray, camera: Camera, stride: int = 1) -> np.ndarray:
    """World points (M, 3) of the pixels with depth > 0 (every ``stride``-th pixel)."""
    d = depth[::stride, ::stride]
    v, u = np.nonzero(d > 0)
    return camera.unproject(np.stack([u * stride, v * stride], -1), d[v, u])


def cloud_accuracy_completeness(
    points: np.ndarray, gt_points: np.ndarray, tolerance: float
) -> dict[str, float]:
    """Accuracy: share of ``points`` within ``tolerance`` of the GT points (and their median distance);
    completeness: share of GT points within ``tolerance`` of ``points``."""
    import open3d as o3d

    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(gt_points, np.float64)))
    d_ab = np.asarray(a.compute_point_cloud_distance(b))
    d_ba = np.asarray(b.compute_point_cloud_distance(a))
    return {
        "accuracy": float(np.mean(d_ab <= tolerance)) if len(d_ab) else 0.0,
        "completeness": float(np.mean(d_ba <= tolerance)) if len(d_ba) else 0.0,
        "median_error": float(np.median(d_ab)) if len(d_ab) else float("nan"),
        "tolerance": float(tolerance),
        "num_points": int(len(points)),
        "num_gt_points": int(len(gt_points)),
    }
