"""``deepmvs report``: a static HTML page summarising a workspace, viewable offline.

``WS/report/index.html`` with inline CSS and relative links to images in ``WS/report/assets/``
(thumbnails, depth and confidence previews, fused-cloud renders, the completeness plot); no script,
no network. The whole folder is built beside its destination and renamed into place.

Contents: summary numbers, the fused cloud (rendered with :mod:`evaluation.preview`), SfM statistics
(``logs/sfm.json`` and the model), step timings (``timings_s`` of every ``logs/<step>.json``), the
completeness curve against ground truth (``--gt DIR`` of ``<image name>.npy`` z-depth maps, 0 =
unknown), and one row per view: image | disparity | confidence, numbers and neighbours (views.json).

Completeness: for each GT pixel with depth > 0, the relative error ``|s z_pred - z_gt| / z_gt`` (a
pixel without a finite prediction counts as wrong); the curve is the fraction of GT pixels under each
threshold. ``s`` is one global median ratio ``z_gt / z_pred`` (``gt_scale="median"``, since an SfM
model's scale is arbitrary) or 1 (``"none"``).
"""

from __future__ import annotations

import contextlib
import html
import json
import math
import os
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import __version__
from ..core import console
from ..core.errors import DeepMVSError, InputError
from ..core.images import try_read_rgb
from ..core.workspace import Workspace, atomic_dir
from ..io.depthmap import disparity_preview
from .metrics import SPARSIFICATION_FRACTIONS, fraction_below, sparsification_of_errors
from .preview import (
    DepthView,
    RenderOptions,
    ViewRequest,
    camera_for,
    confidence_preview,
    draw_cameras,
    frustum_size,
    load_depth_view,
    load_geometry,
    ply_element_counts,
    render,
)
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


@dataclass(frozen=True)
class ReportOptions:
    gt_dir: Path | None = None
    gt_scale: str = "median"  # "median" or "none"
    max_views: int = 100
    thumb_width: int = 256
    cloud: bool = True  # render WS/fused.ply
    cloud_width: int = 960


@dataclass
class ReportResult:
    path: str
    num_views: int
    cloud_rendered: bool
    completeness: dict[str, Any] | None = None
    timings: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# Data gathering
def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) else None
    except (OSError, ValueError):
        return None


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
        doc = _read_json(ws.log_path(step))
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


def _thumb(img: np.ndarray, width: int, interp: int = cv2.INTER_AREA) -> np.ndarray:
    h, w = img.shape[:2]
    if w == width:
        return img
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=interp)


# --------------------------------------------------------------------------------------------------
# HTML
CSS = """
*{box-sizing:border-box}
body{margin:0;font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
 color:#1f2328;background:#f4f5f7}
header{background:#1f2937;color:#f9fafb;padding:18px 32px}
header h1{margin:0;font-size:22px;font-weight:600}
header .sub{color:#cbd5e1;font-size:13px;margin-top:4px;word-break:break-all}
main{max-width:1240px;margin:0 auto;padding:20px 24px 40px}
section.card{background:#fff;border:1px solid #e1e4e8;border-radius:8px;padding:16px 20px;margin:18px 0}
h2{font-size:17px;margin:0 0 12px;font-weight:600}
.stats{display:grid;grid-template-columns:repeat(auto-fill,minmax(170px,1fr));gap:12px}
.stat{background:#fff;border:1px solid #e1e4e8;border-radius:8px;padding:12px 14px}
.stat .v{font-size:22px;font-weight:600}
.stat .k{color:#57606a;font-size:12px;text-transform:uppercase;letter-spacing:.04em}
table{border-collapse:collapse;width:100%}
th,td{text-align:left;padding:5px 8px;border-bottom:1px solid #eaeef2;vertical-align:top}
th{color:#57606a;font-weight:600;font-size:12px;text-transform:uppercase;letter-spacing:.03em}
td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
.bar{height:10px;background:#3b82f6;border-radius:3px;min-width:2px}
.muted{color:#6e7781}
.warn{color:#9a6700}
.renders{display:flex;flex-wrap:wrap;gap:12px}
.renders figure{margin:0;flex:1 1 460px}
.renders img{width:100%;border:1px solid #e1e4e8;border-radius:6px;background:#fff}
figcaption{color:#57606a;font-size:12px;margin-top:3px}
.view{display:grid;grid-template-columns:repeat(3,minmax(0,1fr)) 330px;gap:10px;padding:12px 0;
 border-top:1px solid #eaeef2}
.view:first-of-type{border-top:none}
.view figure{margin:0}
.view img{width:100%;display:block;border-radius:4px;border:1px solid #e1e4e8}
.view h3{margin:0 0 6px;font-size:14px;word-break:break-all}
.view .meta td{padding:2px 6px 2px 0;border:none;font-size:13px}
.view .meta td:first-child{white-space:nowrap}
.view ol{margin:4px 0 0;padding-left:22px;font-size:13px;max-height:150px;overflow:auto}
.legend{display:flex;gap:28px;flex-wrap:wrap;color:#57606a;font-size:12px;margin-bottom:4px}
.ramp{display:inline-block;width:120px;height:10px;border-radius:2px;vertical-align:middle;margin:0 6px}
.turbo{background:linear-gradient(90deg,#30123b,#4686fb,#1ae4b6,#a2fc3c,#fabb39,#e4460a,#7a0403)}
.viridis{background:linear-gradient(90deg,#440154,#3b528b,#21918c,#5ec962,#fde725)}
code{background:#f0f2f4;padding:1px 4px;border-radius:4px;font-size:12px}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "—"
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:,.0f}"
    if isinstance(x, int):
        return f"{x:,}"
    return str(x)


def _seconds(s: float) -> str:
    if s < 1:
        return f"{1000 * s:.0f} ms"
    if s < 120:
        return f"{s:.1f} s"
    return f"{s / 60:.1f} min"


def _href(target: Path, base: Path) -> str:
    return urllib.parse.quote(Path(os.path.relpath(target, base)).as_posix())


def _stat(value: str, key: str) -> str:
    return f'<div class="stat"><div class="v">{value}</div><div class="k">{_e(key)}</div></div>'


# --------------------------------------------------------------------------------------------------
def build_report(ws: Workspace, options: ReportOptions = ReportOptions()) -> ReportResult:
    """Write ``WS/report/index.html`` and its assets. Returns where it is and what went in."""
    ws.require_workspace()
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    views_doc = _read_json(ws.views_path) if ws.views_path.is_file() else None
    views_by_name = {v["name"]: v for v in (views_doc or {}).get("views", [])}
    sfm_log = _read_json(ws.log_path("sfm")) if ws.log_path("sfm").is_file() else None
    mstats = model_stats(ws)
    model_views = []
    if ws.has_model():
        from ..io.colmap_model import read_model

        try:
            model_views = read_model(ws.sparse_dir).views
        except DeepMVSError as exc:
            console.warn(f"report: {exc}")
    depth_names = ws.depth_names()
    names = [v.name for v in model_views] or list(views_by_name) or depth_names
    names += [n for n in depth_names if n not in names]
    ids = {v.name: v.image_id for v in model_views}
    shown = names[: max(0, options.max_views)]
    steps = step_timings(ws)
    comp = None
    if options.gt_dir is not None:
        comp = depth_completeness(ws, [n for n in depth_names], options.gt_dir, options.gt_scale)
    timings["gather"] = time.perf_counter() - t0

    with atomic_dir(ws.report_dir) as tmp:

        def asset(name: str) -> tuple[Path, str]:
            final = ws.report_asset_path(name)
            rel = final.relative_to(ws.report_dir)
            out = tmp / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            return out, urllib.parse.quote(rel.as_posix())

        def save(name: str, bgr: np.ndarray) -> str:
            path, href = asset(name)
            params = [cv2.IMWRITE_JPEG_QUALITY, 88] if name.endswith(".jpg") else []
            if not cv2.imwrite(str(path), bgr, params):
                raise InputError(f"cannot write {path}")
            return href

        # fused cloud
        t1 = time.perf_counter()
        cloud_html, cloud_ok, fused_points = _cloud_section(ws, options, save, model_views)
        timings["cloud"] = time.perf_counter() - t1

        # views
        t2 = time.perf_counter()
        view_rows = []
        depth_stats: dict[str, dict[str, float]] = {}
        for i, name in enumerate(shown):
            view_rows.append(
                _view_row(
                    ws,
                    i,
                    name,
                    ids.get(name),
                    views_by_name.get(name),
                    name in depth_names,
                    comp,
                    options,
                    save,
                    depth_stats,
                )
            )
        timings["views"] = time.perf_counter() - t2

        comp_html = ""
        if comp is not None:
            curves = []
            many = len(comp["views"]) > len(PALETTE)
            for j, (n, ys) in enumerate(comp["views"].items()):
                colour = (200, 200, 200) if many else PALETTE[j % len(PALETTE)]
                curves.append((n, ys, colour, 1))
            curves.insert(0, ("all views", comp["all"], (20, 20, 20), 3))
            href = save("completeness.png", plot_curves(comp["thresholds"], curves))
            path, _ = asset("completeness.json")
            path.write_text(json.dumps(comp, indent=1) + "\n")
            from .runs import plot_lines

            fr = comp["sparsification_fractions"]
            sp_path, sp_href = asset("sparsification.png")
            plot_lines(
                {"most confident pixels": comp["sparsification"]},
                fr,
                sp_path,
                "sparsification: error of the most confident pixels",
                "fraction of pixels kept (most confident first)",
                "mean relative depth error (capped at 1)",
                max(max(comp["sparsification"]) * 1.15, 1e-3),
            )
            comp_html = _completeness_section(comp, href, options) + _sparsification_section(comp, sp_href)

        page = _page(
            _PageParts(
                ws=ws,
                model_stats=mstats,
                sfm_log=sfm_log,
                steps=steps,
                cloud_html=cloud_html,
                completeness_html=comp_html,
                view_rows=view_rows,
                names=names,
                shown=shown,
                depth_names=depth_names,
                fused_points=fused_points,
                has_views=views_doc is not None,
            )
        )
        (tmp / ws.report_index_path.relative_to(ws.report_dir)).write_text(page, encoding="utf-8")
    timings["total"] = time.perf_counter() - t0
    ws.write_log(
        "report",
        {
            "gt_dir": options.gt_dir,
            "gt_scale": options.gt_scale,
            "max_views": options.max_views,
            "cloud": options.cloud,
        },
        timings,
        output=str(ws.report_index_path),
    )
    return ReportResult(
        str(ws.report_index_path),
        len(shown),
        cloud_ok,
        None if comp is None else {"at": comp["at"], "scale": comp["scale"]},
        timings,
    )


def _cloud_section(ws: Workspace, options: ReportOptions, save, model_views) -> tuple[str, bool, int | None]:  # noqa: ANN001
    if not ws.fused_path.is_file():
        return (
            f'<p class="muted">No fused cloud yet (<code>{_e(ws.fused_path.name)}</code>): run '
            f"<code>deepmvs fuse -w {_e(ws.root)}</code>.</p>",
            False,
            None,
        )
    counts = ply_element_counts(ws.fused_path) or {}
    n_points = counts.get("vertex")
    if not options.cloud:
        return '<p class="muted">Cloud rendering skipped (<code>--no-cloud</code>).</p>', False, n_points
    try:
        geom = load_geometry(ws.fused_path)
        cams = {v.name: v.camera for v in model_views} or None
        figs = []
        size = frustum_size(geom, list(cams.values())) if cams else 0.0
        for k, (az, el, cap) in enumerate(
            [(0.0, 30.0, "from above and behind the cameras"), (0.0, 80.0, "from above, with the cameras")]
        ):
            req = ViewRequest(
                azimuth=az, elevation=el, width=options.cloud_width, height=round(options.cloud_width * 0.62)
            )
            cam, _ = camera_for(geom, req, cams, frame_cameras=k == 1)
            res = render(geom, cam, RenderOptions())
            img = res.image
            if cams and k == 1:  # the first viewpoint has the cameras behind it
                img = draw_cameras(img, cam, list(cams.values()), size)
            href = save(f"cloud_{k}.jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            figs.append(
                f'<figure><img src="{href}" alt="fused cloud {k}"><figcaption>{_e(cap)}; '
                f"rendered in {_seconds(res.seconds)}</figcaption></figure>"
            )
        link = _href(ws.fused_path, ws.report_dir)
        body = (
            f'<div class="renders">{"".join(figs)}</div><p class="muted">{_e(geom.describe())} in '
            f'<a href="{link}"><code>{_e(ws.fused_path.name)}</code></a>'
            + ("; red frusta are the cameras (thick edge: image top)" if cams else "")
            + ".</p>"
        )
        return body, True, n_points or len(geom.points)
    except DeepMVSError as exc:
        return f'<p class="warn">Could not render {_e(ws.fused_path)}: {_e(exc)}</p>', False, n_points


def _view_row(
    ws: Workspace,
    i: int,
    name: str,
    image_id: int | None,
    entry: dict | None,
    has_depth: bool,
    comp: dict | None,
    options: ReportOptions,
    save,
    depth_stats: dict,
) -> str:  # noqa: ANN001
    tw = options.thumb_width
    cells = []
    img = try_read_rgb(ws.image_path(name))
    if img is not None:
        href = save(f"view{i:04d}_image.jpg", cv2.cvtColor(_thumb(img, tw), cv2.COLOR_RGB2BGR))
        cells.append(
            f'<figure><a href="{_href(ws.image_path(name), ws.report_dir)}"><img src="{href}" '
            f'alt="{_e(name)}"></a></figure>'
        )
    else:
        cells.append('<figure><p class="muted">image missing</p></figure>')
    meta_rows: list[tuple[str, str]] = []
    dv: DepthView | None = None
    if has_depth:
        try:
            dv = load_depth_view(ws, name)
        except DeepMVSError as exc:
            meta_rows.append(("depth", f'<span class="warn">{_e(exc)}</span>'))
    if dv is not None:
        small_d = _thumb(dv.disparity, tw, cv2.INTER_NEAREST)
        small_c = _thumb(dv.confidence, tw, cv2.INTER_AREA)
        hd = save(f"view{i:04d}_disparity.png", disparity_preview(small_d, dv.max_disparity))
        hc = save(f"view{i:04d}_confidence.png", confidence_preview(small_c))
        dlink = (
            _href(ws.depth_preview_path(name), ws.report_dir) if ws.depth_preview_path(name).is_file() else hd
        )
        cells.append(f'<figure><a href="{dlink}"><img src="{hd}" alt="disparity"></a></figure>')
        cells.append(f'<figure><img src="{hc}" alt="confidence"></figure>')
        finite = dv.disparity > 0
        depth = 1.0 / dv.disparity[finite] if finite.any() else np.zeros(0)
        meta_rows += [
            ("resolution", f"{dv.disparity.shape[1]} × {dv.disparity.shape[0]}"),
            ("max disparity", _fmt(dv.max_disparity)),
            ("finite depth", f"{100 * float(finite.mean()):.1f} %"),
            ("median depth", _fmt(float(np.median(depth))) if len(depth) else "—"),
            ("mean confidence", _fmt(float(dv.confidence.mean()), 2)),
        ]
        if dv.meta.get("method"):
            meta_rows.append(("method", _e(dv.meta["method"]) + (" + CRF" if dv.meta.get("crf") else "")))
        meta_rows += _pose_check_rows(dv.meta.get("pose_check") or {})
        if comp is not None and name in comp["per_view_at"]:
            at = comp["per_view_at"][name]
            meta_rows.append(
                (
                    "GT completeness",
                    " / ".join(f"{100 * v:.0f}%" for v in at.values())
                    + ' <span class="muted">@1/5/10%</span>',
                )
            )
    else:
        cells.append('<figure><p class="muted">no depth map</p></figure>')
        cells.append("<figure></figure>")
    nb_html = ""
    if entry is not None:
        rule = entry.get("neighbor_rule", "")
        items = []
        for n in entry.get("neighbors", [])[:16]:
            if rule == "shared_points":
                extra = f"{_fmt(n.get('shared_points'))} shared points"
            elif "cos_angle" in n:
                extra = f"cos {n['cos_angle']:.3f}"
            else:
                extra = ""
            items.append(f'<li>{_e(n["name"])} <span class="muted">{extra}</span></li>')
        nb_html = (
            f'<div class="muted" style="margin-top:6px">neighbours ({_e(rule.replace("_", " "))})</div>'
            f"<ol>{''.join(items)}</ol>"
            if items
            else '<p class="muted">no neighbours</p>'
        )
        if entry.get("max_disparity") is None:
            meta_rows.append(("disparity range", '<span class="warn">unknown (too few sparse points)</span>'))
        elif entry.get("range_rule") == "frustum_points":
            meta_rows.append(("disparity range", "from the other views' points inside this view"))
    id_html = f' <span class="muted">id {image_id}</span>' if image_id is not None else ""
    meta = "".join(f'<tr><td class="muted">{_e(k)}</td><td>{v}</td></tr>' for k, v in meta_rows)
    return (
        f'<div class="view">{"".join(cells)}<div><h3>{_e(name)}{id_html}</h3>'
        f'<table class="meta">{meta}</table>{nb_html}</div></div>'
    )


def _pose_check_rows(pose_check: dict[str, Any]) -> list[tuple[str, str]]:
    """One row per neighbour ``depth --pose-check`` corrected, or found off with no small correction."""
    rows = []
    for nbr, rec in sorted(pose_check.items()):
        if not isinstance(rec, dict):
            continue
        px = f"{_fmt(rec.get('given_px'))} px, {_fmt(rec.get('inliers'))} inliers"
        if rec.get("corrected") is False:
            text = f'<span class="warn">given pose misses by {px}; kept (no small correction fits)</span>'
        else:
            text = f"corrected: {px} → {_fmt(rec.get('fitted_px'))} px"
        rows.append((f"pose of {nbr}", text))
    return rows


def _completeness_section(comp: dict, href: str, options: ReportOptions) -> str:
    at = comp["at"]
    cells = "".join(f'<td class="num">{100 * v:.1f} %</td>' for v in at.values())
    heads = "".join(f'<th class="num">&lt; {_e(k)}</th>' for k in at)
    rows = "".join(
        f"<tr><td>{_e(n)}</td>{''.join(f'<td class=num>{100 * v:.1f} %</td>' for v in a.values())}</tr>"
        for n, a in comp["per_view_at"].items()
    )
    scale = (
        "no scale alignment"
        if comp["scale_mode"] == "none"
        else f"predicted depth scaled by the global median ratio s = {comp['scale']:.4g}"
    )
    missing = ""
    if comp["missing_gt"]:
        missing = (
            f'<p class="warn">{len(comp["missing_gt"])} depth map(s) without GT in '
            f"<code>{_e(options.gt_dir)}</code>, e.g. {_e(comp['missing_gt'][0])}.</p>"
        )
    return (
        f'<p class="muted">Fraction of the {comp["gt_pixels"]:,} GT pixels (depth &gt; 0) whose '
        "relative depth error is under the threshold; pixels without a prediction count as wrong; "
        f"{_e(scale)}.</p>"
        f'<img src="{href}" alt="completeness curve" style="max-width:100%;width:900px">'
        f'<table style="margin-top:8px"><tr><th>view</th>{heads}</tr>'
        f"<tr><td><b>all views</b></td>{cells}</tr>{rows}</table>{missing}"
    )


def _sparsification_section(comp: dict, href: str) -> str:
    fr, ys = comp["sparsification_fractions"], comp["sparsification"]
    heads = "".join(f'<th class="num">{100 * f:.0f} %</th>' for f in fr)
    cells = "".join(f'<td class="num">{y:.3f}</td>' for y in ys)
    ratio = ys[fr.index(0.5)] / ys[-1] if 0.5 in fr and ys[-1] > 0 else float("nan")
    return (
        '<h3>Is the confidence honest?</h3><p class="muted">Mean relative depth error of the most '
        "confident fraction of the GT pixels (a missing answer counts as 100 %): an honest confidence "
        f"gives a curve that rises to the right. The most confident half has {ratio:.2f}x the error of "
        "all pixels.</p>"
        f'<img src="{href}" alt="sparsification curve" style="max-width:100%;width:720px">'
        f'<table style="margin-top:8px"><tr><th>kept</th>{heads}</tr><tr><td>error</td>{cells}</tr></table>'
    )


@dataclass
class _PageParts:
    """What the report page is made of (computed by :func:`build_report`)."""

    ws: Workspace
    model_stats: dict[str, Any] | None  # sparse model statistics, or {"error": ...}
    sfm_log: dict[str, Any] | None  # WS/logs/sfm.json
    steps: list[dict[str, Any]]  # per-step timings
    cloud_html: str
    completeness_html: str
    view_rows: list[str]
    names: list[str]  # every view
    shown: list[str]  # the views listed
    depth_names: list[str]  # views with a depth map
    fused_points: int | None
    has_views: bool  # WS/views.json exists


def _page(parts: _PageParts) -> str:
    ws, mstats, sfm_log, steps = parts.ws, parts.model_stats, parts.sfm_log, parts.steps
    cloud_html, comp_html, view_rows = parts.cloud_html, parts.completeness_html, parts.view_rows
    names, shown, depth_names = parts.names, parts.shown, parts.depth_names
    fused_points, has_views = parts.fused_points, parts.has_views
    result = (sfm_log or {}).get("result") or {}
    reg = (mstats or {}).get("registered_images", result.get("num_registered"))
    n_in = result.get("num_input_images")
    reproj = (mstats or {}).get("mean_reproj_error_px", result.get("mean_reproj_error"))
    total = sum(r["total_s"] for r in steps if r["step"] != "report")
    stats = [
        _stat(
            f"{_fmt(reg)}" + (f' <span class="muted">/ {_fmt(n_in)}</span>' if n_in else ""),
            "registered images",
        ),
        _stat(_fmt((mstats or {}).get("points", result.get("num_points3D"))), "sparse points"),
        _stat(
            _fmt(reproj, 3) + (" px" if isinstance(reproj, float) and math.isfinite(reproj) else ""),
            "mean reproj. error",
        ),
        _stat(_fmt(len(depth_names)), "depth maps"),
        _stat(_fmt(fused_points), "fused points"),
        _stat(_seconds(total) if steps else "—", "pipeline time"),
    ]
    # SfM table
    sfm_rows = []
    if mstats and "error" in mstats:
        sfm_rows.append(("model", f'<span class="warn">{_e(mstats["error"])}</span>'))
    elif mstats:
        sfm_rows += [
            ("registered images (model)", _fmt(mstats["registered_images"])),
            ("cameras", _fmt(mstats.get("cameras"))),
            ("sparse points", _fmt(mstats["points"])),
            (
                "mean reprojection error",
                _fmt(mstats.get("mean_reproj_error_px")) + " px" if "mean_reproj_error_px" in mstats else "—",
            ),
            ("mean track length", _fmt(mstats.get("mean_track_length"))),
            ("mean observations / image", _fmt(mstats.get("mean_observations_per_image"))),
        ]
    else:
        sfm_rows.append(("model", f'<span class="muted">none in {_e(ws.sparse_dir)}</span>'))
    if sfm_log:
        sfm_rows += [
            ("input images (sfm log)", _fmt(result.get("num_input_images"))),
            ("registered (sfm log)", _fmt(result.get("num_registered"))),
            ("skipped images", _e(", ".join(result.get("skipped_images") or []) or "none")),
            (
                "matcher / camera model",
                _e(
                    f"{(sfm_log.get('options') or {}).get('matcher', '—')} / "
                    f"{(sfm_log.get('options') or {}).get('camera_model', '—')}"
                ),
            ),
        ]
    else:
        sfm_rows.append(("sfm log", '<span class="muted">none (poses imported, or sfm not run here)</span>'))
    sfm_html = (
        "<table>"
        + "".join(
            f'<tr><td class="muted" style="width:260px">{_e(k)}</td><td>{v}</td></tr>' for k, v in sfm_rows
        )
        + "</table>"
    )
    # timings
    if steps:
        longest = max(r["total_s"] for r in steps) or 1.0
        trs = []
        for r in steps:
            parts = ", ".join(f"{_e(k)} {_seconds(v)}" for k, v in r["timings_s"].items() if k != "total")
            w = max(0.5, 100 * r["total_s"] / longest)
            trs.append(
                f'<tr><td><b>{_e(r["step"])}</b></td><td class="muted">{_e(r["finished"])}</td>'
                f'<td class="num">{_seconds(r["total_s"])}</td><td style="width:28%">'
                f'<div class="bar" style="width:{w:.1f}%"></div></td><td class="muted">{parts}</td></tr>'
            )
        time_html = (
            '<table><tr><th>step</th><th>finished</th><th class="num">total</th><th></th>'
            f"<th>parts</th></tr>{''.join(trs)}</table>"
        )
    else:
        time_html = f'<p class="muted">No step logs in <code>{_e(ws.logs_dir)}</code>.</p>'
    more = ""
    if len(names) > len(shown):
        more = (
            f'<p class="muted">Showing {len(shown)} of {len(names)} views '
            "(raise <code>--max-views</code>).</p>"
        )
    legend = (
        '<div class="legend"><span>image</span><span>disparity: far<span class="ramp turbo"></span>near'
        '</span><span>confidence: 0<span class="ramp viridis"></span>1</span></div>'
    )
    no_views = (
        ""
        if has_views
        else '<p class="muted">No <code>views.json</code> (run <code>deepmvs select</code>).</p>'
    )
    comp_card = (
        f'<section class="card"><h2>Completeness against ground truth</h2>{comp_html}</section>'
        if comp_html
        else ""
    )
    generated = time.strftime("%Y-%m-%d %H:%M:%S")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width,initial-scale=1">
<title>DeepMVS report — {_e(ws.root.resolve().name)}</title>
<style>{CSS}</style></head>
<body>
<header><h1>DeepMVS report — {_e(ws.root.resolve().name)}</h1>
<div class="sub">{_e(ws.root.resolve())} · generated {generated} · deepmvs {__version__}</div></header>
<main>
<div class="stats">{"".join(stats)}</div>
<section class="card"><h2>Fused point cloud</h2>{cloud_html}</section>
<section class="card"><h2>Structure from motion</h2>{sfm_html}</section>
<section class="card"><h2>Timings</h2>{time_html}</section>
{comp_card}
<section class="card"><h2>Views</h2>{legend}{no_views}{"".join(view_rows) or '<p class="muted">No views.</p>'}
{more}</section>
</main></body></html>
"""
