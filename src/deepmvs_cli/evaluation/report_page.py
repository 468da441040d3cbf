"""The report's HTML: the stylesheet, escaping and number formatting, thumbnails and the page template."""

from __future__ import annotations

import html
import math
import os
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import __version__
from ..core.workspace import Workspace


def thumb(img: np.ndarray, width: int, interp: int = cv2.INTER_AREA) -> np.ndarray:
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


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def fmt_num(x: Any, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "—"
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:,.0f}"
    if isinstance(x, int):
        return f"{x:,}"
    return str(x)


def fmt_seconds(s: float) -> str:
    if s < 1:
        return f"{1000 * s:.0f} ms"
    if s < 120:
        return f"{s:.1f} s"
    return f"{s / 60:.1f} min"


def rel_href(target: Path, base: Path) -> str:
    return urllib.parse.quote(Path(os.path.relpath(target, base)).as_posix())


def _stat(value: str, key: str) -> str:
    return f'<div class="stat"><div class="v">{value}</div><div class="k">{esc(key)}</div></div>'


@dataclass
class PageParts:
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


def page_html(parts: PageParts) -> str:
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
            f"{fmt_num(reg)}" + (f' <span class="muted">/ {fmt_num(n_in)}</span>' if n_in else ""),
            "registered images",
        ),
        _stat(fmt_num((mstats or {}).get("points", result.get("num_points3D"))), "sparse points"),
        _stat(
            fmt_num(reproj, 3) + (" px" if isinstance(reproj, float) and math.isfinite(reproj) else ""),
            "mean reproj. error",
        ),
        _stat(fmt_num(len(depth_names)), "depth maps"),
        _stat(fmt_num(fused_points), "fused points"),
        _stat(fmt_seconds(total) if steps else "—", "pipeline time"),
    ]
    # SfM table
    sfm_rows = []
    if mstats and "error" in mstats:
        sfm_rows.append(("model", f'<span class="warn">{esc(mstats["error"])}</span>'))
    elif mstats:
        sfm_rows += [
            ("registered images (model)", fmt_num(mstats["registered_images"])),
            ("cameras", fmt_num(mstats.get("cameras"))),
            ("sparse points", fmt_num(mstats["points"])),
            (
                "mean reprojection error",
                fmt_num(mstats.get("mean_reproj_error_px")) + " px"
                if "mean_reproj_error_px" in mstats
                else "—",
            ),
            ("mean track length", fmt_num(mstats.get("mean_track_length"))),
            ("mean observations / image", fmt_num(mstats.get("mean_observations_per_image"))),
        ]
    else:
        sfm_rows.append(("model", f'<span class="muted">none in {esc(ws.sparse_dir)}</span>'))
    if sfm_log:
        sfm_rows += [
            ("input images (sfm log)", fmt_num(result.get("num_input_images"))),
            ("registered (sfm log)", fmt_num(result.get("num_registered"))),
            ("skipped images", esc(", ".join(result.get("skipped_images") or []) or "none")),
            (
                "matcher / camera model",
                esc(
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
            f'<tr><td class="muted" style="width:260px">{esc(k)}</td><td>{v}</td></tr>' for k, v in sfm_rows
        )
        + "</table>"
    )
    # timings
    if steps:
        longest = max(r["total_s"] for r in steps) or 1.0
        trs = []
        for r in steps:
            parts = ", ".join(f"{esc(k)} {fmt_seconds(v)}" for k, v in r["timings_s"].items() if k != "total")
            w = max(0.5, 100 * r["total_s"] / longest)
            trs.append(
                f'<tr><td><b>{esc(r["step"])}</b></td><td class="muted">{esc(r["finished"])}</td>'
                f'<td class="num">{fmt_seconds(r["total_s"])}</td><td style="width:28%">'
                f'<div class="bar" style="width:{w:.1f}%"></div></td><td class="muted">{parts}</td></tr>'
            )
        time_html = (
            '<table><tr><th>step</th><th>finished</th><th class="num">total</th><th></th>'
            f"<th>parts</th></tr>{''.join(trs)}</table>"
        )
    else:
        time_html = f'<p class="muted">No step logs in <code>{esc(ws.logs_dir)}</code>.</p>'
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
<title>DeepMVS report — {esc(ws.root.resolve().name)}</title>
<style>{CSS}</style></head>
<body>
<header><h1>DeepMVS report — {esc(ws.root.resolve().name)}</h1>
<div class="sub">{esc(ws.root.resolve())} · generated {generated} · deepmvs {__version__}</div></header>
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
