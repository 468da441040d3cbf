"""The report's numbers and plots: SfM statistics, step timings, the completeness curve against ground truth
and its plot."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core.errors import InputError
from ..core.workspace import Workspace
from .contact_sheet import load_depth_view
from .metrics import SPARSIFICATION_FRACTIONS, fraction_below, sparsification_of_errors
from .samples import GT_FILE_NAMES, gt_path, load_gt_depth

STEP_ORDER = ["sfm", "select", "sweep", "infer", "refine", "depth", "fuse"]


THRESHOLDS = np.logspace(-3, 0, 61)  # relative depth error, 0.1 % .. 100 %


PALETTE = [  # BGR, tab10
    (180, 119, 31),
    (14, 127, 255),
    (44, 160, 44),
    (40, 39, 214),
    (189, 103, 148),
    (75, 86, 140),
    (194, 119, 227),
    (127, 127, 127),
    (34, 189, 188),
    (207, 190, 23),
]


# --------------------------------------------------------------------------------------------------
# Data gathering
def read_json_or_none(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) else None
    except (OSError, ValueError):
        return None


FUSE_LOGS = ("fuse", "fuse_colmap")  # the steps that write a cloud (own backend, --backend colmap)


def fused_cloud(ws: Workspace) -> tuple[Path, Path | None]:
    """The cloud the last fusion wrote: the ``output`` its log records (``logs/fuse.json`` or
    ``logs/fuse_colmap.json``, the newer one), whatever ``-o`` was; ``WS/fused.ply`` when no log names
    one. Second: the logged path when that file is no longer there (None otherwise)."""
    logs = [ws.log_path(s) for s in FUSE_LOGS if ws.log_path(s).is_file()]
    for log in sorted(logs, key=lambda p: p.stat().st_mtime, reverse=True)[:1]:
        doc = read_json_or_none(log) or {}
        out = doc.get("output") or (doc.get("report") or {}).get("output")
        if isinstance(out, str) and out:
            path = Path(out)
            if path.is_file():
                return path, None
            return ws.fused_path, path
    return ws.fused_path, None


def model_stats(ws: Workspace) -> dict[str, Any] | None:
    """Numbers of the workspace model (registered images, points, errors), or None without a model."""
    if not ws.has_model():
        return None
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(ws.sparse_dir))
    except Exception as exc:  # pycolmap raises plain RuntimeError on corrupt files
        return {"error": str(exc)}
    out: dict[str, Any] = {"registered_images": int(rec.num_reg_images()), "points": int(rec.num_points3D())}
    if out["points"]:
        for key, fn in (
            ("mean_reproj_error_px", "compute_mean_reprojection_error"),
            ("mean_track_length", "compute_mean_track_length"),
            ("mean_observations_per_image", "compute_mean_observations_per_reg_image"),
        ):
            if hasattr(rec, fn):
                with contextlib.suppress(Exception):  # optional statistics
                    out[key] = float(getattr(rec, fn)())
    cams = {int(rec.image(i).camera_id) for i in rec.reg_image_ids()}
    out["cameras"] = len(cams)
    return out


def _order_steps(steps: list[str]) -> list[str]:
    known = [s for s in STEP_ORDER if s in steps]
    return known + [s for s in steps if s not in STEP_ORDER]


def step_timings(ws: Workspace) -> list[dict[str, Any]]:
    """One entry per step log: step, finished, timings (seconds) and their total."""
    rows = []
    for step in _order_steps(ws.log_steps()):
        doc = read_json_or_none(ws.log_path(step))
        if doc is None:
            continue
        t = {k: float(v) for k, v in (doc.get("timings_s") or {}).items() if isinstance(v, int | float)}
        total = t["total"] if "total" in t else sum(t.values())
        rows.append({"step": step, "finished": doc.get("finished", ""), "timings_s": t, "total_s": total})
    return rows


def depth_completeness(
    ws: Workspace, names: list[str], gt_dir: Path, scale_mode: str = "median"
) -> dict[str, Any]:
    """Relative-depth completeness curves (:func:`metrics.relative_depth_completeness`: the fraction of GT
    pixels within a relative depth error) of the depth maps against ``gt_dir`` (see module docstring).

    Raises:
        InputError: no depth map has a GT file, or a GT file is unreadable.
    """
    if scale_mode not in ("median", "none"):
        raise InputError(f"--gt-scale {scale_mode!r}: choose median or none")
    pairs = []
    for name in names:
        gp = gt_path(gt_dir, name)
        if gp is None:
            continue
        gt = load_gt_depth(gp).astype(np.float64)
        dv = load_depth_view(ws, name)
        h, w = dv.disparity.shape
        if gt.shape != (h, w):
            gt = cv2.resize(gt, (w, h), interpolation=cv2.INTER_NEAREST)
        disp = dv.disparity.astype(np.float64)
        pred = np.where(disp > 0, 1.0 / np.maximum(disp, 1e-300), np.inf)
        valid = np.isfinite(gt) & (gt > 0)
        pairs.append((name, gt[valid], pred[valid], dv.confidence[valid]))
    if not pairs:
        raise InputError(f"no GT depth for any depth map in {gt_dir}: expected files named {GT_FILE_NAMES}")
    scale = 1.0
    if scale_mode == "median":
        ratios = np.concatenate([g[np.isfinite(p)] / p[np.isfinite(p)] for _, g, p, _ in pairs])
        if len(ratios):
            scale = float(np.median(ratios))
    curves, errs_all = {}, []
    for name, g, p, _ in pairs:
        err = np.abs(scale * p - g) / g  # inf where no prediction
        errs_all.append(err)
        curves[name] = _fractions(err)
    all_err = np.concatenate(errs_all)
    at = {f"{100 * t:g}%": float(np.mean(all_err < t)) if len(all_err) else 0.0 for t in (0.01, 0.05, 0.1)}
    per_view_at = {
        name: {f"{100 * t:g}%": float(np.mean(e < t)) if len(e) else 0.0 for t in (0.01, 0.05, 0.1)}
        for (name, _, _, _), e in zip(pairs, errs_all, strict=True)
    }
    # sparsification: relative error (capped at 1: a missing answer counts as 100 %) of the most
    # confident fraction of the GT pixels; an honest confidence gives a curve rising to the right
    conf_all = np.concatenate([c for _, _, _, c in pairs])
    spars = sparsification_of_errors(np.minimum(all_err, 1.0), conf_all)
    return {
        "thresholds": [float(t) for t in THRESHOLDS],
        "views": curves,
        "all": _fractions(all_err),
        "scale": scale,
        "scale_mode": scale_mode,
        "gt_pixels": int(len(all_err)),
        "at": at,
        "per_view_at": per_view_at,
        "missing_gt": [n for n in names if n not in curves],
        "sparsification_fractions": list(SPARSIFICATION_FRACTIONS),
        "sparsification": spars,
    }


def _fractions(err: np.ndarray) -> list[float]:
    if len(err) == 0:
        return [0.0] * len(THRESHOLDS)
    return [float(x) for x in fraction_below(err, THRESHOLDS)]


# --------------------------------------------------------------------------------------------------
# Drawing
def plot_curves(
    thresholds: list[float],
    curves: list[tuple[str, list[float], tuple[int, int, int], int]],
    width: int = 900,
    height: int = 440,
) -> np.ndarray:
    """Line plot (BGR) of fraction vs threshold on a log x axis; curves: (label, ys, colour, thickness)."""
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 190, 36, 56
    pw, ph = width - left - right, height - top - bottom
    x0, x1 = math.log10(thresholds[0]), math.log10(thresholds[-1])

    def px(t: float, y: float) -> tuple[int, int]:
        return (int(round(left + (math.log10(t) - x0) / (x1 - x0) * pw)), int(round(top + (1 - y) * ph)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for y in np.linspace(0, 1, 6):
        p = px(thresholds[0], y)
        cv2.line(img, p, (left + pw, p[1]), (225, 225, 225), 1)
        cv2.putText(img, f"{y:.1f}", (left - 40, p[1] + 5), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for e in range(int(math.floor(x0)), int(math.ceil(x1)) + 1):
        for m in (1, 2, 5):
            t = m * 10.0**e
            if t < thresholds[0] * 0.999 or t > thresholds[-1] * 1.001:
                continue
            p = px(t, 0)
            cv2.line(img, (p[0], top), (p[0], top + ph), (225, 225, 225) if m == 1 else (242, 242, 242), 1)
            if m in (1, 5) or e == int(math.floor(x0)):
                label = f"{100 * t:g}%"
                (tw, _), _ = cv2.getTextSize(label, font, 0.45, 1)
                cv2.putText(
                    img, label, (p[0] - tw // 2, top + ph + 20), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA
                )
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (90, 90, 90), 1)
    cv2.putText(
        img,
        "relative depth error threshold (log scale)",
        (left + pw // 2 - 170, height - 10),
        font,
        0.5,
        (30, 30, 30),
        1,
        cv2.LINE_AA,
    )
    cv2.putText(img, "fraction of GT pixels", (left - 40, top - 14), font, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
    for _, ys, colour, thick in sorted(curves, key=lambda c: c[3]):
        pts = np.array([px(t, y) for t, y in zip(thresholds, ys, strict=True)], np.int32)
        cv2.polylines(img, [pts], False, colour, thick, cv2.LINE_AA)
    y = top + 14
    for label, _, colour, thick in curves[:14]:
        cv2.line(img, (left + pw + 14, y - 4), (left + pw + 40, y - 4), colour, max(2, thick), cv2.LINE_AA)
        text = label if len(label) <= 17 else label[:7] + ".." + label[-8:]
        cv2.putText(img, text, (left + pw + 46, y), font, 0.42, (30, 30, 30), 1, cv2.LINE_AA)
        y += 20
    if len(curves) > 14:
        cv2.putText(
            img, f"+{len(curves) - 14} more", (left + pw + 46, y), font, 0.42, (90, 90, 90), 1, cv2.LINE_AA
        )
    return img
