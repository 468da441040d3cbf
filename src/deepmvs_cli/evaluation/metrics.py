"""Every metric against ground truth (REFERENCE section 5): depth metrics, the paper's geometric and
photometric errors, the two completeness curves, sparsification, similarity alignment, cloud accuracy.

Evaluation *runs* (datasets, workspaces, tables, plots) live in :mod:`deepmvs_cli.evaluation.runs`.

Conventions: depth maps are z-depth along the optical axis in model units, 0 = invalid/unknown;
disparity = 1 / depth; pixel coordinates are array-index (top-left pixel centre at (0, 0)).
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np

from ..core.camera import Camera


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
    return sparsification_of_errors(np.abs(p - g) / g, confidence[mask], fractions)


def sparsification_of_errors(
    err: np.ndarray, confidence: np.ndarray, fractions: tuple[float, ...] = SPARSIFICATION_FRACTIONS
) -> list[float]:
    """Mean of ``err`` over the most confident ``f`` of the pixels, for each ``f`` (1-D arrays of the
    same pixels; NaN confidence ranks last; ties keep pixel order)."""
    if len(err) == 0:
        return [float("nan")] * len(fractions)
    c = np.nan_to_num(np.asarray(confidence, np.float64), nan=-1.0)
    order = np.argsort(-c, kind="stable")
    cum = np.cumsum(np.asarray(err, np.float64)[order])
    kept = [max(1, int(round(f * len(err)))) for f in fractions]
    return [float(cum[n - 1] / n) for n in kept]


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


def gt_mask(depth_gt: np.ndarray, min_depth: float = 0.0, max_depth: float = np.inf) -> np.ndarray:
    """Pixels with GT in (min_depth, max_depth) -- the mask of :func:`depth_metrics`."""
    g = np.asarray(depth_gt, np.float64)
    return np.isfinite(g) & (g > max(min_depth, 0.0)) & (g < max_depth)


def geometric_error(disp: np.ndarray, disp_gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean |disp - disp_gt| over ``mask`` (NaN when the mask is empty)."""
    if not mask.any():
        return float("nan")
    return float(np.mean(np.abs(disp[mask].astype(np.float64) - disp_gt[mask])))


def fraction_below(err: np.ndarray, thresholds: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """Fraction of ``err`` (1-D; inf = no prediction) strictly below each threshold (NaN when empty)."""
    t = np.asarray(thresholds, np.float64)
    if len(err) == 0:
        return np.full(len(t), np.nan)
    return np.searchsorted(np.sort(np.asarray(err, np.float64)), t, side="left") / len(err)


def disparity_completeness(
    disp: np.ndarray, disp_gt: np.ndarray, mask: np.ndarray, thresholds: tuple[float, ...] | np.ndarray
) -> np.ndarray:
    """The paper's completeness: the fraction of the GT pixels (``mask``) whose absolute disparity error
    |disp - disp_gt| is below each threshold. A pixel without a prediction (NaN / negative disparity)
    never counts as complete. Non-decreasing. (``deepmvs report`` plots a different curve,
    :func:`relative_depth_completeness`.)"""
    d = disp[mask].astype(np.float64)
    err = np.where(np.isfinite(d) & (d >= 0), np.abs(d - disp_gt[mask]), np.inf)
    return fraction_below(err, thresholds)


def relative_depth_completeness(
    pred_depth: np.ndarray, gt_depth: np.ndarray, thresholds: tuple[float, ...] | np.ndarray
) -> np.ndarray:
    """The report's completeness: the fraction of GT pixels (1-D arrays of matching pixels) whose
    relative depth error |pred - gt| / gt is below each threshold; inf predictions never count."""
    return fraction_below(np.abs(pred_depth - gt_depth) / gt_depth, thresholds)


def rephoto(
    ref_camera: Camera,
    disparity: np.ndarray,
    nbr_images: list[np.ndarray],
    nbr_cameras: list[Camera],
) -> tuple[np.ndarray, np.ndarray]:
    """Rephotography of the reference from its neighbours with ``disparity`` (H x W, at the resolution
    of ``ref_camera``; 0 = infinity, negative / NaN = no prediction).

    Returns ((H, W, 3) float32 per-channel median of the valid neighbour samples in [0, 1], NaN where
    no neighbour sees the pixel; (H, W) int count of valid samples).
    """
    H, W = disparity.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    rays = np.linalg.inv(ref_camera.K) @ rays  # (3, HW), camera z = 1
    d = disparity.astype(np.float64).ravel()
    have = np.isfinite(d) & (d >= 0)
    d = np.where(have, d, 0.0)
    samples = np.full((len(nbr_images), H, W, 3), np.nan, np.float32)
    for i, (img, cam) in enumerate(zip(nbr_images, nbr_cameras, strict=True)):
        R, t = cam.relative_to(ref_camera)
        x = R @ rays + t[:, None] * d[None]  # homogeneous point [ray / d, 1] scaled by d >= 0
        z = x[2]
        front = have & (z > 1e-9)
        zs = np.where(front, z, 1.0)
        p = cam.K @ (x / zs)
        mx = np.where(front, p[0], -10.0).reshape(H, W).astype(np.float32)
        my = np.where(front, p[1], -10.0).reshape(H, W).astype(np.float32)
        inside = (mx >= 0) & (mx <= cam.width - 1) & (my >= 0) & (my <= cam.height - 1)
        im = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else 1.0)
        s = cv2.remap(im, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        samples[i][inside] = s[inside]
    count = np.isfinite(samples[..., 0]).sum(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels: no neighbour sees them
        med = np.nanmedian(samples, axis=0) if len(nbr_images) else np.full((H, W, 3), np.nan, np.float32)
    return med.astype(np.float32), count


def photometric_error(
    ref_image: np.ndarray,
    ref_camera: Camera,
    disparity: np.ndarray,
    nbr_images: list[np.ndarray],
    nbr_cameras: list[Camera],
    border: int = 0,
) -> tuple[float, int]:
    """(mean L1 RGB rephotography error in [0, 3], number of pixels scored); see the module docstring.
    ``ref_image`` is (H, W, 3) uint8 at the resolution of ``disparity``."""
    med, count = rephoto(ref_camera, disparity, nbr_images, nbr_cameras)
    ref = ref_image.astype(np.float32) / 255.0
    ok = count > 0
    if border > 0:
        ok[:border] = ok[-border:] = False
        ok[:, :border] = ok[:, -border:] = False
    if not ok.any():
        return float("nan"), 0
    err = np.abs(med - ref).sum(-1)
    return float(err[ok].mean()), int(ok.sum())
