"""Depth maps as images: the disparity and confidence previews of one view and the contact sheet of many
(``deepmvs preview --depth``, the report)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..core.errors import WorkspaceError
from ..core.images import try_read_rgb
from ..core.workspace import Workspace
from ..io import depthmap as dm
from .preview import DEFAULT_WIDTH


# --------------------------------------------------------------------------------------------------
# Contact sheets
def confidence_preview(confidence: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR viridis colour map of a confidence map in [0, 1] (dark = unsure, yellow = sure)."""
    x = np.clip(np.nan_to_num(confidence, nan=0.0), 0, 1)
    return cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


@dataclass
class DepthView:
    """A stored depth map with what the previews need."""

    name: str
    image_id: int
    disparity: np.ndarray
    confidence: np.ndarray
    max_disparity: float
    meta: dict[str, Any]


def load_depth_view(ws: Workspace, name: str) -> DepthView:
    path = ws.depth_path(name)
    try:
        z = dm.read_arrays(path, (dm.DISPARITY, dm.CONFIDENCE, dm.META, dm.IMAGE_ID))
        disp = z[dm.DISPARITY].astype(np.float32)
        conf = z[dm.CONFIDENCE].astype(np.float32) if dm.CONFIDENCE in z else np.ones_like(disp)
        meta = dm.meta_of(z)
        image_id = int(z[dm.IMAGE_ID]) if dm.IMAGE_ID in z else -1
    except (KeyError, ValueError) as exc:
        raise WorkspaceError(
            f"{path} is not a deepmvs depth map ({exc}); rerun `deepmvs depth --overwrite`"
        ) from exc
    max_disp = meta.get("max_disparity")
    if not max_disp:
        pos = disp[disp > 0]
        max_disp = float(np.percentile(pos, 99)) if len(pos) else 1.0
    return DepthView(name, image_id, disp, conf, float(max_disp), meta)


def fit(img: np.ndarray, width: int, height: int, background: int = 235) -> np.ndarray:
    """Resize keeping the aspect ratio and centre on a ``width`` x ``height`` canvas."""
    h, w = img.shape[:2]
    s = min(width / w, height / h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    small = cv2.resize(img, (nw, nh), interpolation=interp)
    canvas = np.full((height, width, 3), background, np.uint8)
    y0, x0 = (height - nh) // 2, (width - nw) // 2
    canvas[y0 : y0 + nh, x0 : x0 + nw] = small
    return canvas


def _text(
    img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5, colour=(30, 30, 30), thick: int = 1
) -> None:  # noqa: ANN001
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _ellipsize(text: str, max_px: int, scale: float) -> str:
    def width(t: str) -> int:
        return cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]

    if width(text) <= max_px:
        return text
    while len(text) > 4 and width("..." + text) > max_px:
        text = text[1:]
    return "..." + text


def contact_sheet(
    ws: Workspace, max_views: int = 12, width: int = DEFAULT_WIDTH
) -> tuple[np.ndarray, list[str]]:
    """One row per depth map: image | disparity colour map | confidence map, labelled.

    Returns (RGB sheet, names shown). Raises WorkspaceError when the workspace has no depth maps.
    """
    ws.require_exists()
    names = ws.depth_names()
    if not names:
        raise WorkspaceError(f"no depth maps in {ws.depth_dir}: run `deepmvs depth --all -w {ws.root}` first")
    shown = names[: max(1, max_views)]
    first = load_depth_view(ws, shown[0])
    aspect = first.disparity.shape[0] / first.disparity.shape[1]
    gap = 6
    cell_w = (width - 4 * gap) // 3
    cell_h = max(16, round(cell_w * aspect))
    label_h, header_h = 24, 34
    row_h = label_h + cell_h + gap
    footer_h = 26 if len(names) > len(shown) else 0
    sheet = np.full((header_h + row_h * len(shown) + gap + footer_h, width, 3), 255, np.uint8)
    heads = ["image", "disparity (red near, blue far)", "confidence (dark 0 .. yellow 1)"]
    for c, head in enumerate(heads):
        _text(sheet, head, (gap + c * (cell_w + gap) + 4, 22), 0.55, (20, 20, 20), 1)
    cv2.line(sheet, (0, header_h - 4), (width, header_h - 4), (200, 200, 200), 1)
    for r, name in enumerate(shown):
        dv = first if r == 0 else load_depth_view(ws, name)
        y = header_h + r * row_h
        valid = float((dv.disparity > 0).mean())
        label = (
            f"{name}  (id {dv.image_id})   max disparity {dv.max_disparity:.3g}   "
            f"finite {100 * valid:.0f}%   mean confidence {float(dv.confidence.mean()):.2f}"
        )
        _text(sheet, _ellipsize(label, width - 2 * gap, 0.45), (gap + 2, y + 17), 0.45, (40, 40, 40))
        img = try_read_rgb(ws.image_path(name))
        if img is None:
            img = np.full((*dv.disparity.shape, 3), 200, np.uint8)
            _text(img, "image missing", (8, 24), 0.6, (120, 0, 0))
        disp = cv2.cvtColor(_depth_to_rgb(dv), cv2.COLOR_BGR2RGB)
        conf = cv2.cvtColor(confidence_preview(dv.confidence), cv2.COLOR_BGR2RGB)
        for c, cell in enumerate((img, disp, conf)):
            x = gap + c * (cell_w + gap)
            sheet[y + label_h : y + label_h + cell_h, x : x + cell_w] = fit(cell, cell_w, cell_h)
    if footer_h:
        note = f"{len(shown)} of {len(names)} depth maps shown (raise --max-views for more)"
        _text(sheet, note, (gap + 2, sheet.shape[0] - 9), 0.45, (110, 110, 110))
    return sheet, shown


def _depth_to_rgb(dv: DepthView) -> np.ndarray:
    return dm.disparity_preview(dv.disparity, dv.max_disparity)
