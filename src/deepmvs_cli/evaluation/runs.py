"""Scoring disparity maps against ground truth (REFERENCE section 5): ``deepmvs eval``.

Metrics per reference image, then averaged over the images (and per group of DeMoN sample names):

* **geometric error**: mean |disp - disp_gt| over pixels with GT (disparity = inverse depth, model units);
* **photometric (rephotography) error**: every neighbour is warped into the reference with the predicted
  disparity; the per-pixel, per-channel median of the valid samples is compared with the reference
  colour; the error is the L1 norm of the RGB difference (colours in [0, 1], summed over the three
  channels, as the authors' ``eval.py``), averaged over the pixels that at least one neighbour sees;
* **completeness**: the fraction of GT pixels whose disparity error is below a threshold, over a range of
  thresholds (also drawn as a PNG);
* the standard depth metrics abs_rel, abs_diff, sq_rel, rmse, rmse_log, a1 / a2 / a3
  (:func:`evaluation.metrics.depth_metrics`; every metric lives in :mod:`deepmvs_cli.evaluation.metrics`,
  every evaluation run here), GT masked to [min_depth, max_depth].

Inputs: a folder of DPSNet/DeMoN-format samples (each run through the dense pipeline with its given
poses; view 0 is the reference, the others its neighbours), or a workspace plus a folder of GT depth
maps ``<image name>.npy`` (its existing depth maps, or fresh ones per ``--method``).

Conventions: GT depth maps are z-depth (0 / NaN = no GT); a prediction is resized (nearest) to the GT
resolution, its camera with it; pixel coordinates are array-index (top-left pixel centre at (0, 0)).
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core import console
from ..core.camera import Camera
from ..core.errors import InputError, WorkspaceError
from ..core.settings import DEFAULT_METHOD, DepthOptions, SelectOptions
from ..core.workspace import Workspace, atomic_path, write_json
from .metrics import (
    SPARSIFICATION_FRACTIONS,
    disparity_completeness,
    geometric_error,
    gt_mask,
    photometric_error,
)

DEFAULT_THRESHOLDS = tuple(float(x) for x in np.round(np.linspace(0.005, 0.2, 40), 4))
HEADLINE_THRESHOLDS = (0.01, 0.05, 0.1)
DEMON_GROUPS = ("mvs", "sun3d", "rgbd", "scenes11")
METRIC_KEYS = (
    "geo",
    "photo",
    "abs_rel",
    "abs_diff",
    "sq_rel",
    "rmse",
    "rmse_log",
    "a1",
    "a2",
    "a3",
)


def image_metrics(
    disparity: np.ndarray,
    depth_gt: np.ndarray,
    *,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
    ref_image: np.ndarray | None = None,
    ref_camera: Camera | None = None,
    nbr_images: list[np.ndarray] | None = None,
    nbr_cameras: list[Camera] | None = None,
    border: int = 0,
    confidence: np.ndarray | None = None,
) -> dict[str, Any]:
    """Every metric of one reference image. ``disparity`` is resized (nearest) to the GT resolution;
    the rephotography runs at that resolution when a reference image, camera and neighbours are given
    (``ref_camera`` at the resolution of ``disparity``). With ``confidence`` (same grid as
    ``disparity``) also the sparsification curve (abs_rel of the most confident 10 % ... 100 %)."""
    from .metrics import depth_metrics, sparsification

    gt = np.asarray(depth_gt, np.float32)
    Hg, Wg = gt.shape
    disp = np.asarray(disparity, np.float32)
    if disp.shape != gt.shape:
        disp = cv2.resize(disp, (Wg, Hg), interpolation=cv2.INTER_NEAREST)
    mask = gt_mask(gt, min_depth, max_depth)
    with np.errstate(divide="ignore", invalid="ignore"):
        disp_gt = np.where(mask, 1.0 / gt.astype(np.float64), 0.0)
        pred_depth = np.where(np.isfinite(disp) & (disp > 0), 1.0 / np.maximum(disp, 1e-12), 0.0)
    m: dict[str, Any] = depth_metrics(pred_depth, gt, min_depth if min_depth > 0 else 1e-6, max_depth)
    if confidence is not None:
        conf = np.asarray(confidence, np.float32)
        if conf.shape != gt.shape:
            conf = cv2.resize(conf, (Wg, Hg), interpolation=cv2.INTER_NEAREST)
        curve_s = sparsification(pred_depth, gt, conf, min_depth if min_depth > 0 else 1e-6, max_depth)
        m["sparsification"] = curve_s
        m["abs_rel@conf50"] = curve_s[4]  # the most confident half
    m["geo"] = geometric_error(disp, disp_gt, mask)
    curve = disparity_completeness(disp, disp_gt, mask, thresholds)
    m["completeness"] = [float(x) for x in curve]
    for t in HEADLINE_THRESHOLDS:
        m[f"compl@{t:g}"] = float(disparity_completeness(disp, disp_gt, mask, (t,))[0])
    m["photo"], m["photo_n"] = float("nan"), 0
    if ref_image is not None and ref_camera is not None and nbr_images:
        cam = ref_camera.resized(Wg, Hg) if (ref_camera.height, ref_camera.width) != (Hg, Wg) else ref_camera
        img = ref_image
        if img.shape[:2] != (Hg, Wg):
            img = cv2.resize(img, (Wg, Hg), interpolation=cv2.INTER_AREA)
        m["photo"], m["photo_n"] = photometric_error(img, cam, disp, nbr_images, nbr_cameras or [], border)
    return m


# --------------------------------------------------------------------------------------------------
# Aggregation and the plot
# --------------------------------------------------------------------------------------------------
def group_of(name: str) -> str:
    """DeMoN sample names -> their test set (mvs, sun3d, rgbd, scenes11); anything else -> "other"."""
    head = name.lower().split("_")[0].split("-")[0]
    return head if head in DEMON_GROUPS else "other"


def _mean(xs: list[float]) -> float:
    a = np.array([x for x in xs if x is not None and np.isfinite(x)], np.float64)
    return float(a.mean()) if len(a) else float("nan")


def summarise(rows: list[dict[str, Any]], thresholds: tuple[float, ...]) -> dict[str, Any]:
    """Means over images per method, and per (group, method); mean completeness curves per method."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    keys = [*METRIC_KEYS, *[f"compl@{t:g}" for t in HEADLINE_THRESHOLDS], "abs_rel@conf50"]
    out: dict[str, Any] = {
        "methods": methods,
        "mean": {},
        "groups": {},
        "completeness": {},
        "sparsification": {},
        "sparsification_fractions": list(SPARSIFICATION_FRACTIONS),
    }
    for meth in methods:
        rs = [r for r in rows if r["method"] == meth]
        out["mean"][meth] = {k: _mean([r["metrics"].get(k) for r in rs]) for k in keys} | {"images": len(rs)}
        curves = np.array([r["metrics"]["completeness"] for r in rs], np.float64)
        out["completeness"][meth] = [float(x) for x in np.nanmean(curves, 0)] if len(rs) else []
        sp = np.array([r["metrics"]["sparsification"] for r in rs if "sparsification" in r["metrics"]])
        if len(sp):
            out["sparsification"][meth] = [float(x) for x in np.nanmean(sp, 0)]
    groups = list(dict.fromkeys(r["group"] for r in rows))
    for g in groups:
        out["groups"][g] = {}
        for meth in methods:
            rs = [r for r in rows if r["method"] == meth and r["group"] == g]
            if rs:
                out["groups"][g][meth] = {k: _mean([r["metrics"].get(k) for r in rs]) for k in keys} | {
                    "images": len(rs)
                }
    out["thresholds"] = list(thresholds)
    return out


_COLOURS = [(200, 80, 20), (30, 140, 230), (40, 170, 60), (160, 50, 170), (20, 20, 200), (100, 100, 100)]


def plot_completeness(
    curves: dict[str, list[float]], thresholds: tuple[float, ...] | list[float], path: Path, title: str = ""
) -> Path:
    """Draw completeness-vs-threshold curves (one per method) into a PNG with OpenCV."""
    return plot_lines(curves, thresholds, path, title, "disparity error threshold", "completeness", 1.0)


def plot_sparsification(
    curves: dict[str, list[float]], fractions: tuple[float, ...] | list[float], path: Path, title: str = ""
) -> Path:
    """abs_rel of the most confident fraction of pixels (one curve per method) into a PNG."""
    top = max([y for ys in curves.values() for y in ys if np.isfinite(y)], default=1.0)
    return plot_lines(
        curves,
        fractions,
        path,
        title,
        "fraction of pixels, most confident first",
        "abs_rel",
        1.1 * top,
        legend_low=False,
    )


def plot_lines(
    curves: dict[str, list[float]],
    xs: tuple[float, ...] | list[float],
    path: Path,
    title: str,
    xlabel: str,
    ylabel: str,
    y_max: float,
    legend_low: bool = True,
) -> Path:
    """Line plot of one curve per method over ``xs`` (y from 0 to ``y_max``) into a PNG with OpenCV."""
    W, H = 720, 480
    L, R, T, B = 70, 20, 40, 60
    img = np.full((H, W, 3), 255, np.uint8)
    t = np.asarray(xs, np.float64)
    x_max = float(t.max()) if len(t) else 1.0
    y_max = y_max if np.isfinite(y_max) and y_max > 0 else 1.0

    def px(xv: float, yv: float) -> tuple[int, int]:
        return int(round(L + xv / x_max * (W - L - R))), int(round(H - B - yv / y_max * (H - T - B)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for k in range(6):  # y grid
        y = y_max * k / 5
        cv2.line(img, px(0, y), px(x_max, y), (225, 225, 225), 1)
        cv2.putText(img, f"{y:.2g}", (L - 45, px(0, y)[1] + 5), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for k in range(6):
        x = x_max * k / 5
        cv2.line(img, px(x, 0), px(x, y_max), (225, 225, 225), 1)
        cv2.putText(img, f"{x:.3g}", (px(x, 0)[0] - 14, H - B + 20), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, px(0, y_max), px(x_max, 0), (0, 0, 0), 1)
    cv2.putText(img, xlabel, (W // 2 - 4 * len(xlabel), H - 15), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (5, T - 15), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (W // 2 - 8 * len(title) // 2, T - 15), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for i, ys in enumerate(curves.values()):
        pts = [px(float(x), float(y)) for x, y in zip(t, ys, strict=False) if np.isfinite(y)]
        if len(pts) >= 2:
            cv2.polylines(img, [np.array(pts, np.int32)], False, _COLOURS[i % len(_COLOURS)], 2, cv2.LINE_AA)
    n = len(curves)
    if n:  # legend in the lower right (or upper left), away from the curves' usual end
        lw = 50 + 9 * max(len(k) for k in curves)
        if legend_low:
            x0, y1 = W - R - 10 - lw, H - B - 10
        else:
            x0, y1 = L + 10, T + 10 + 22 * n + 6
        cv2.rectangle(img, (x0, y1 - 22 * n - 6), (x0 + lw, y1), (255, 255, 255), -1)
        cv2.rectangle(img, (x0, y1 - 22 * n - 6), (x0 + lw, y1), (160, 160, 160), 1)
        for i, name in enumerate(curves):
            ly = y1 - 22 * (n - i) + 8
            cv2.line(img, (x0 + 8, ly), (x0 + 38, ly), _COLOURS[i % len(_COLOURS)], 2, cv2.LINE_AA)
            cv2.putText(img, name, (x0 + 46, ly + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise InputError(f"cannot write {path}")
    return path


# --------------------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------------------
@dataclass
class EvalOptions:
    methods: tuple[str, ...] = (DEFAULT_METHOD,)
    models: tuple[str, ...] = ()  # deepmvs: "lite" | "paper" | weights paths (one column each)
    depth: DepthOptions = field(default_factory=DepthOptions)
    min_depth: float | None = None
    max_depth: float | None = None
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    border: int = 0
    rephoto: bool = True
    limit: int | None = None


def method_runs(methods: tuple[str, ...], models: tuple[str, ...]) -> list[tuple[str, str, str | None]]:
    """(label, method, model) per column: ``deepmvs`` once per ``--model`` (labelled
    ``deepmvs:<name>`` when there are several), other methods once."""
    out: list[tuple[str, str, str | None]] = []
    for meth in dict.fromkeys(methods):
        if meth == "deepmvs" and len(models) > 1:
            models = tuple(dict.fromkeys(models))
            names = [Path(m).stem if Path(m).suffix else m for m in models]
            for m, name in zip(models, names, strict=True):
                if names.count(name) > 1:  # runs/a/best.pt and runs/b/best.pt: name them by folder too
                    name = f"{Path(m).parent.name}/{name}"
                out.append((f"deepmvs:{name}", meth, m))
        else:
            out.append((meth, meth, models[0] if meth == "deepmvs" and models else None))
    return out


def depth_options_for(method: str, options: EvalOptions, model: str | None = None) -> DepthOptions:
    """The dense options of ``method`` (``deepmvs`` gets its model)."""
    changes: dict[str, Any] = {"model": model} if method == "deepmvs" and model else {}
    return dataclasses.replace(options.depth, method=method, overwrite=True, **changes)


def demon_samples(root: Path) -> list[Path]:
    root = Path(root)
    if (root / "cam.txt").is_file():
        return [root]
    if not root.is_dir():
        raise InputError(f"{root} is not a folder of DPSNet/DeMoN-format samples")
    out = sorted(p for p in root.iterdir() if (p / "cam.txt").is_file() and (p / "poses.txt").is_file())
    if not out:
        raise InputError(f"{root}: no DPSNet/DeMoN-format samples (folders with cam.txt and poses.txt)")
    return out


def _read_prediction(ws: Workspace, name: str) -> tuple[np.ndarray, Camera, np.ndarray | None]:
    """(disparity, camera, confidence or None when the map has none)."""
    path = ws.depth_path(name)
    if not path.exists():
        raise InputError(f"{path} is missing: no depth map for {name}")
    from ..io import depthmap as dm

    z = dm.read_arrays(path, (dm.DISPARITY, dm.K, dm.CAM_FROM_WORLD, dm.CONFIDENCE))
    if not {dm.DISPARITY, dm.K, dm.CAM_FROM_WORLD} <= z.keys():
        raise WorkspaceError(
            f"{path} is not a deepmvs depth map (no disparity, K or cam_from_world); {dm.FIX}"
        )
    disp = z[dm.DISPARITY].astype(np.float32)
    conf = z[dm.CONFIDENCE].astype(np.float32) if dm.CONFIDENCE in z else None
    return disp, Camera(z[dm.K], z[dm.CAM_FROM_WORLD], disp.shape[1], disp.shape[0]), conf


def evaluate_demon(root: Path, work: Path, options: EvalOptions) -> list[dict[str, Any]]:
    """Run every method on every sample (view 0 = reference, the other views its neighbours, given
    poses; max disparity 1 / min_depth; GT masked to [min_depth, max_depth], default [0.5, 10])."""
    from .samples import GT_FILE_NAMES, load_demon_sample

    min_d = 0.5 if options.min_depth is None else options.min_depth
    max_d = 10.0 if options.max_depth is None else options.max_depth
    if min_d <= 0:
        raise InputError("--min-depth must be positive for DeMoN-format samples (it sets the max disparity)")
    samples = demon_samples(root)[: options.limit or None]
    runs = method_runs(options.methods, options.models)
    rows = []
    with console.progress() as prog:
        task = prog.add_task("eval", total=len(samples) * len(runs))
        for sdir in samples:
            sample = load_demon_sample(sdir)
            if sample.depths[0] is None:
                raise InputError(
                    f"{sdir}: the reference view {sample.names[0]} has no GT depth ({GT_FILE_NAMES})"
                )
            for label, meth, model in runs:
                ws = Workspace(Path(work) / _safe(label) / sdir.name)
                m = score_posed_sample(
                    sample,
                    ws,
                    depth_options_for(meth, options, model),
                    min_d,
                    max_d,
                    thresholds=options.thresholds,
                    rephoto=options.rephoto,
                    border=options.border,
                )
                rows.append({"name": sdir.name, "group": group_of(sdir.name), "method": label, "metrics": m})
                prog.advance(task)
    return rows


def _safe(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label)


def _scratch_workspace(src: Workspace, dst: Workspace) -> None:
    """A workspace sharing ``src``'s images and model (symlinks) with its own depth maps."""
    dst.root.mkdir(parents=True, exist_ok=True)
    for a, b in ((src.images_dir, dst.images_dir), (src.sparse_dir, dst.sparse_dir)):
        if b.is_symlink() or b.exists():
            if b.is_symlink() or b.is_file():
                b.unlink()
            else:
                shutil.rmtree(b)
        b.symlink_to(a.resolve(), target_is_directory=True)
    if src.views_path.exists():
        shutil.copyfile(src.views_path, dst.views_path)


def evaluate_workspace(
    ws: Workspace, gt_dir: Path, work: Path, options: EvalOptions, methods: tuple[str, ...] | None
) -> list[dict[str, Any]]:
    """Score a workspace's depth maps against ``gt_dir/<image name>.npy`` (z-depth, model units).

    ``methods`` None: the depth maps already in the workspace; else each method is run (into
    ``work/<method>``, which shares the workspace's images and model) for the images that have GT.
    Rephotography uses each reference's first ``depth.num_neighbors`` neighbours of ``views.json``.
    """
    from ..core.images import workspace_rgb
    from ..io.colmap_model import read_model
    from ..io.views import load_views
    from ..mvs.stages import run_depth
    from ..sfm.select import run_select
    from .samples import GT_FILE_NAMES, gt_path, read_gt_depth

    ws.require_model()
    model = read_model(ws.sparse_dir)
    names = [v.name for v in model.views if gt_path(gt_dir, v.name) is not None]
    if not names:
        raise InputError(f"{gt_dir}: no GT depth map {GT_FILE_NAMES} for any image of {ws.root}")
    runs: list[tuple[str, Workspace]] = []
    if methods is None:
        names = [n for n in names if ws.depth_path(n).exists()]
        if not names:
            raise InputError(
                f"{ws.depth_dir}: no depth maps for the images with GT; pass --method to compute them"
            )
        runs.append(("workspace", ws))
    else:
        if not ws.views_path.exists():
            run_select(ws)
        for label, meth, model_arg in method_runs(methods, options.models):
            sw = Workspace(Path(work) / _safe(label))
            _scratch_workspace(ws, sw)
            run_depth(sw, names[: options.limit or None], False, depth_options_for(meth, options, model_arg))
            runs.append((label, sw))
    names = names[: options.limit or None]
    nbrs_of = {e.name: e.neighbor_names() for e in load_views(ws)} if ws.views_path.exists() else {}
    min_d = 0.0 if options.min_depth is None else options.min_depth
    max_d = np.inf if options.max_depth is None else options.max_depth
    rows = []
    cache: dict[str, np.ndarray] = {}

    def image(name: str, cam: Camera) -> np.ndarray:
        if name not in cache:
            cache[name] = workspace_rgb(ws, name, cam)
        return cache[name]

    for label, w in runs:
        for name in names:
            disp, cam, conf = _read_prediction(w, name)
            gt = read_gt_depth(gt_dir, name)
            if (
                abs(gt.shape[0] / gt.shape[1] - disp.shape[0] / disp.shape[1])
                > 0.02 * gt.shape[0] / gt.shape[1]
            ):
                raise InputError(
                    f"{gt_path(gt_dir, name)}: GT is {gt.shape[1]} x {gt.shape[0]} but the depth map of "
                    f"{name} is {disp.shape[1]} x {disp.shape[0]} (another aspect ratio): the GT must be "
                    "of the same image"
                )
            nb = nbrs_of.get(name, [])[: options.depth.num_neighbors] if options.rephoto else []
            nviews = [model.by_name(n) for n in nb]
            ref_view = model.by_name(name)
            m = image_metrics(
                disp,
                gt,
                min_depth=min_d,
                max_depth=max_d,
                thresholds=options.thresholds,
                ref_image=image(name, ref_view.camera) if nb else None,
                ref_camera=cam,
                nbr_images=[image(v.name, v.camera) for v in nviews],
                nbr_cameras=[v.camera for v in nviews],
                border=options.border,
                confidence=conf,
            )
            rows.append({"name": name, "group": "all", "method": label, "metrics": m})
    return rows


def write_results(
    out: Path, rows: list[dict[str, Any]], summary: dict[str, Any], title: str
) -> dict[str, str]:
    """``out/results.json`` (per image + summary), ``out/completeness.png`` and, when the maps have a
    confidence, ``out/sparsification.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plot = plot_completeness(summary["completeness"], summary["thresholds"], out / "completeness.png", title)
    files = {"plot": str(plot)}
    if summary.get("sparsification"):
        files["sparsification_plot"] = str(
            plot_sparsification(
                summary["sparsification"],
                summary["sparsification_fractions"],
                out / "sparsification.png",
                title,
            )
        )
    res = out / "results.json"
    write_json(res, clean({"summary": summary, "images": rows}))
    return {"results": str(res), **files}


def clean(obj: Any) -> Any:
    """JSON-safe copy: numpy scalars -> Python, NaN / inf -> None."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


# --------------------------------------------------------------------------------------------------
# Whole-pipeline scoring: the demo scene and one posed sample (benchmarks, tests)
# --------------------------------------------------------------------------------------------------
def evaluate_against_synth(
    ws: Workspace, scene_dir: Path, cloud: Path, tolerance_rel: float = 0.01
) -> dict[str, Any]:
    """Align the workspace model to a synthetic scene's true poses (Sim3 from camera centres) and
    measure the fused cloud against the back-projected GT depth maps.

    ``tolerance_rel`` is a fraction of the scene extent (the GT bounding-box diagonal).
    """
    import open3d as o3d

    from ..io.colmap_model import read_model
    from .metrics import backproject_depth, cloud_accuracy_completeness, sim3_from_centers
    from .samples import read_gt_depth

    est = read_model(ws.sparse_dir)
    gt = read_model(scene_dir / "sparse")
    gt_by_name = {v.name: v for v in gt.views}
    common = [v for v in est.views if v.name in gt_by_name]
    s, R, t = sim3_from_centers(
        np.array([v.camera.center for v in common]),
        np.array([gt_by_name[v.name].camera.center for v in common]),
    )
    pcd = o3d.io.read_point_cloud(str(cloud))
    pts = (s * np.asarray(pcd.points) @ R.T) + t
    gt_pts = np.concatenate(
        [backproject_depth(read_gt_depth(scene_dir / "depth", v.name), v.camera, stride=4) for v in gt.views]
    )
    extent = float(np.linalg.norm(gt_pts.max(0) - gt_pts.min(0)))
    res = cloud_accuracy_completeness(pts, gt_pts, tolerance_rel * extent)
    res.update(scene_extent=extent, registered=len(common), num_views=len(gt.views))
    return res


def evaluate_posed_sample(
    sample_dir: Path,
    ws: Workspace,
    depth_options: DepthOptions,
    min_depth: float = 0.5,
    max_depth: float = 10.0,
    auto_range: bool = False,
) -> dict[str, Any]:
    """Run the dense pipeline on a DeMoN/DPSNet-format sample with its given poses and score view 0.

    The maximum disparity is 1 / ``min_depth`` unless ``depth_options`` sets one; the GT is masked to
    [min_depth, max_depth] as in the published tables on these sets. The prediction is resized
    (nearest) to the GT resolution.
    """
    from .samples import load_demon_sample

    return score_posed_sample(
        load_demon_sample(sample_dir), ws, depth_options, min_depth, max_depth, auto_range=auto_range
    )


def score_posed_sample(
    sample,  # noqa: ANN001 - datasets.PosedSample (view 0 = reference, the others its neighbours)
    ws: Workspace,
    depth_options: DepthOptions,
    min_depth: float,
    max_depth: float,
    *,
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
    rephoto: bool = False,
    border: int = 0,
    auto_range: bool = False,
) -> dict[str, Any]:
    """The one per-sample evaluation (``deepmvs eval --demon`` and the benchmarks): write the sample as
    a posed workspace, select, run ``depth`` on view 0 (max disparity 1 / ``min_depth`` unless the
    options set one) and score it with :func:`image_metrics` (``seconds`` = the depth step).
    ``auto_range``: the product's own range rule instead, as a user with these poses gets it (points
    triangulated as ``sfm --known-poses`` does, ``select``'s range, no ``--max-disparity``)."""
    from ..mvs.stages import run_depth
    from ..sfm.select import run_select
    from .samples import triangulate_posed_workspace, write_posed_workspace

    if auto_range:  # sparse points, as sfm --known-poses triangulates them
        triangulate_posed_workspace(ws, sample)
    else:
        write_posed_workspace(ws, sample, overwrite=True)
        run_select(ws, SelectOptions())
    if depth_options.max_disparity is None and not auto_range:
        depth_options = dataclasses.replace(depth_options, max_disparity=1.0 / min_depth)
    t0 = time.perf_counter()
    run_depth(ws, [sample.names[0]], False, dataclasses.replace(depth_options, overwrite=True))
    seconds = time.perf_counter() - t0
    disp, cam, conf = _read_prediction(ws, sample.names[0])
    m = image_metrics(
        disp,
        sample.depths[0],
        min_depth=min_depth,
        max_depth=max_depth,
        thresholds=thresholds,
        ref_image=sample.images[0] if rephoto else None,
        ref_camera=cam,
        nbr_images=sample.images[1:],
        nbr_cameras=sample.cameras[1:],
        border=border,
        confidence=conf,
    )
    m["seconds"] = seconds
    return m
