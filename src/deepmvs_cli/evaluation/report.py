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

import json
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core import console
from ..core.errors import DeepMVSError, InputError
from ..core.images import try_read_rgb
from ..core.workspace import Workspace, atomic_dir
from ..io.depthmap import disparity_preview
from .contact_sheet import DepthView, confidence_preview, load_depth_view
from .preview import ViewRequest, camera_for, draw_cameras, frustum_size, load_geometry, ply_element_counts
from .render import RenderOptions, render
from .report_page import PageParts, esc, fmt_num, fmt_seconds, page_html, rel_href, thumb
from .report_stats import (
    PALETTE,
    depth_completeness,
    fused_cloud,
    model_stats,
    plot_curves,
    read_json_or_none,
    step_timings,
)


@dataclass(frozen=True)
class ReportOptions:
    gt_dir: Path | None = None
    gt_scale: str = "median"  # "median" or "none"
    max_views: int = 100
    thumb_width: int = 256
    cloud: bool = True  # render the cloud the last fusion wrote (its log's output; else WS/fused.ply)
    cloud_width: int = 960


@dataclass
class ReportResult:
    path: str
    num_views: int
    cloud_rendered: bool
    completeness: dict[str, Any] | None = None
    timings: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
def build_report(ws: Workspace, options: ReportOptions = ReportOptions()) -> ReportResult:
    """Write ``WS/report/index.html`` and its assets. Returns where it is and what went in."""
    ws.require_workspace()
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    views_doc = read_json_or_none(ws.views_path) if ws.views_path.is_file() else None
    views_by_name = {v["name"]: v for v in (views_doc or {}).get("views", [])}
    sfm_log = read_json_or_none(ws.log_path("sfm")) if ws.log_path("sfm").is_file() else None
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

        page = page_html(
            PageParts(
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
    cloud, gone = fused_cloud(ws)
    if not cloud.is_file():
        if gone is not None:
            return (
                f'<p class="warn">The last fusion wrote <code>{esc(gone)}</code>, which is no longer there: '
                f"run <code>deepmvs fuse -w {esc(ws.root)}</code> again.</p>",
                False,
                None,
            )
        return (
            f'<p class="muted">No fused cloud yet (<code>{esc(ws.fused_path.name)}</code>): run '
            f"<code>deepmvs fuse -w {esc(ws.root)}</code>.</p>",
            False,
            None,
        )
    counts = ply_element_counts(cloud) or {}
    n_points = counts.get("vertex")
    if not options.cloud:
        return '<p class="muted">Cloud rendering skipped (<code>--no-cloud</code>).</p>', False, n_points
    try:
        geom = load_geometry(cloud)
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
                f'<figure><img src="{href}" alt="fused cloud {k}"><figcaption>{esc(cap)}; '
                f"rendered in {fmt_seconds(res.seconds)}</figcaption></figure>"
            )
        link = rel_href(cloud, ws.report_dir)
        inside = cloud.resolve().parent == ws.root.resolve()
        shown_as = cloud.name if inside else str(cloud)
        body = (
            f'<div class="renders">{"".join(figs)}</div><p class="muted">{esc(geom.describe())} in '
            f'<a href="{link}"><code>{esc(shown_as)}</code></a>'
            + ("; red frusta are the cameras (thick edge: image top)" if cams else "")
            + ".</p>"
        )
        return body, True, n_points or len(geom.points)
    except DeepMVSError as exc:
        return f'<p class="warn">Could not render {esc(cloud)}: {esc(exc)}</p>', False, n_points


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
        href = save(f"view{i:04d}_image.jpg", cv2.cvtColor(thumb(img, tw), cv2.COLOR_RGB2BGR))
        cells.append(
            f'<figure><a href="{rel_href(ws.image_path(name), ws.report_dir)}"><img src="{href}" '
            f'alt="{esc(name)}"></a></figure>'
        )
    else:
        cells.append('<figure><p class="muted">image missing</p></figure>')
    meta_rows: list[tuple[str, str]] = []
    dv: DepthView | None = None
    if has_depth:
        try:
            dv = load_depth_view(ws, name)
        except DeepMVSError as exc:
            meta_rows.append(("depth", f'<span class="warn">{esc(exc)}</span>'))
    if dv is not None:
        small_d = thumb(dv.disparity, tw, cv2.INTER_NEAREST)
        small_c = thumb(dv.confidence, tw, cv2.INTER_AREA)
        hd = save(f"view{i:04d}_disparity.png", disparity_preview(small_d, dv.max_disparity))
        hc = save(f"view{i:04d}_confidence.png", confidence_preview(small_c))
        dlink = (
            rel_href(ws.depth_preview_path(name), ws.report_dir)
            if ws.depth_preview_path(name).is_file()
            else hd
        )
        cells.append(f'<figure><a href="{dlink}"><img src="{hd}" alt="disparity"></a></figure>')
        cells.append(f'<figure><img src="{hc}" alt="confidence"></figure>')
        finite = dv.disparity > 0
        depth = 1.0 / dv.disparity[finite] if finite.any() else np.zeros(0)
        meta_rows += [
            ("resolution", f"{dv.disparity.shape[1]} × {dv.disparity.shape[0]}"),
            ("max disparity", fmt_num(dv.max_disparity)),
            ("finite depth", f"{100 * float(finite.mean()):.1f} %"),
            ("median depth", fmt_num(float(np.median(depth))) if len(depth) else "—"),
            ("mean confidence", fmt_num(float(dv.confidence.mean()), 2)),
        ]
        if dv.meta.get("method"):
            meta_rows.append(("method", esc(dv.meta["method"]) + (" + CRF" if dv.meta.get("crf") else "")))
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
                extra = f"{fmt_num(n.get('shared_points'))} shared points"
            elif "cos_angle" in n:
                extra = f"cos {n['cos_angle']:.3f}"
            else:
                extra = ""
            items.append(f'<li>{esc(n["name"])} <span class="muted">{extra}</span></li>')
        nb_html = (
            f'<div class="muted" style="margin-top:6px">neighbours ({esc(rule.replace("_", " "))})</div>'
            f"<ol>{''.join(items)}</ol>"
            if items
            else '<p class="muted">no neighbours</p>'
        )
        if entry.get("max_disparity") is None:
            meta_rows.append(("disparity range", '<span class="warn">unknown (too few sparse points)</span>'))
        elif entry.get("range_rule") == "frustum_points":
            meta_rows.append(("disparity range", "from the other views' points inside this view"))
    id_html = f' <span class="muted">id {image_id}</span>' if image_id is not None else ""
    meta = "".join(f'<tr><td class="muted">{esc(k)}</td><td>{v}</td></tr>' for k, v in meta_rows)
    return (
        f'<div class="view">{"".join(cells)}<div><h3>{esc(name)}{id_html}</h3>'
        f'<table class="meta">{meta}</table>{nb_html}</div></div>'
    )


def _pose_check_rows(pose_check: dict[str, Any]) -> list[tuple[str, str]]:
    """One row per neighbour ``depth --pose-check`` corrected, or found off with no small correction."""
    rows = []
    for nbr, rec in sorted(pose_check.items()):
        if not isinstance(rec, dict):
            continue
        px = f"{fmt_num(rec.get('given_px'))} px, {fmt_num(rec.get('inliers'))} inliers"
        if rec.get("corrected") is False:
            text = f'<span class="warn">given pose misses by {px}; kept (no small correction fits)</span>'
        else:
            text = f"corrected: {px} → {fmt_num(rec.get('fitted_px'))} px"
        rows.append((f"pose of {nbr}", text))
    return rows


def _completeness_section(comp: dict, href: str, options: ReportOptions) -> str:
    at = comp["at"]
    cells = "".join(f'<td class="num">{100 * v:.1f} %</td>' for v in at.values())
    heads = "".join(f'<th class="num">&lt; {esc(k)}</th>' for k in at)
    rows = "".join(
        f"<tr><td>{esc(n)}</td>{''.join(f'<td class=num>{100 * v:.1f} %</td>' for v in a.values())}</tr>"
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
            f"<code>{esc(options.gt_dir)}</code>, e.g. {esc(comp['missing_gt'][0])}.</p>"
        )
    return (
        f'<p class="muted">Fraction of the {comp["gt_pixels"]:,} GT pixels (depth &gt; 0) whose '
        "relative depth error is under the threshold; pixels without a prediction count as wrong; "
        f"{esc(scale)}.</p>"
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
