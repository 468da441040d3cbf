"""The disparity range of each view: views.json's matched-feature range, the baseline fallback or
``--max-disparity``, and its narrowing by a first coarse pass."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ..core import console
from ..core.camera import Camera
from ..core.errors import InputError
from ..core.settings import DepthOptions, SelectOptions
from ..io.views import ViewEntry
from ..sfm.select import max_disparity_from_baseline, max_disparity_from_depths

#: A view without a sparse-point range takes one from at least this many triangulated SIFT matches
#: (select's minimum of sparse points), as select's rule takes it from points.
MIN_MATCHED_POINTS = SelectOptions().min_points


def view_max_disparity(
    entry: ViewEntry | dict[str, Any],
    options: DepthOptions,
    ref: Camera,
    nbrs: list[Camera],
    matched: Callable[[], np.ndarray] | None = None,
) -> float:
    """The sweep's maximum disparity: ``--max-disparity``, else views.json's (the sparse-point rule),
    else (no points) the same rule on the depths of the images' own SIFT matches triangulated with
    the neighbours (``matched``: a function giving them), else the baseline rule of
    :func:`..sfm.select.max_disparity_from_baseline`; the last two with a warning."""
    entry = ViewEntry.of(entry)
    if options.max_disparity is not None:
        if not (math.isfinite(options.max_disparity) and options.max_disparity > 0):
            raise InputError(f"--max-disparity must be a finite positive number, got {options.max_disparity}")
        return float(options.max_disparity)
    if entry.max_disparity is None and matched is not None:
        z = matched()
        sel = SelectOptions()
        enough = len(z) >= MIN_MATCHED_POINTS
        top = max_disparity_from_depths(z, sel.quantile, sel.stretch) if enough else None
        if top is not None and math.isfinite(top) and top > 0:
            console.warn(
                f"image {entry.name} (id {entry.id}) sees too few sparse points for its disparity range; "
                f"using {top:.4g} from {len(z)} of its SIFT matches with the neighbours, triangulated at "
                f"their poses (nothing nearer than {1 / top:.4g} model units); pass --max-disparity to set it"
            )
            return top
    if entry.max_disparity is None:
        fallback = max_disparity_from_baseline(ref, nbrs)
        if fallback is None:
            raise InputError(
                f"image {entry.name} (id {entry.id}) sees too few sparse points to estimate its "
                "disparity range and shares its camera centre with its neighbours; pass --max-disparity "
                "(inverse depth in model units)"
            )
        console.warn(
            f"image {entry.name} (id {entry.id}) sees too few sparse points for its disparity range; "
            f"using {fallback:.4g} from the neighbours' baseline (nothing nearer than "
            f"{1 / fallback:.4g} model units); pass --max-disparity to set it, "
            "or --two-pass-range to narrow it"
        )
        return fallback
    v = entry.max_disparity
    try:
        ok = math.isfinite(float(v)) and float(v) > 0 and not isinstance(v, bool)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(
            f"views.json: image {entry.name} has max_disparity {v!r}, not a finite positive number; "
            "rerun `deepmvs select` or pass --max-disparity"
        )
    return float(v)


def narrowed_range(log_probs: torch.Tensor, max_disparity: float, options: DepthOptions) -> float | None:
    """The second-pass max disparity of :attr:`DepthOptions.two_pass_range`, or None to keep the range.

    From the argmax of the first pass: ``margin x`` the ``quantile`` of its non-zero disparities (zero =
    sky / infinity is no evidence of the near end), kept only when below 0.8 x the first range.
    """
    D = log_probs.shape[0]
    labels = log_probs.argmax(0).cpu().numpy()
    pos = labels[labels > 0]
    if pos.size < 0.05 * labels.size:
        return None
    top = float(np.quantile(pos, options.two_pass_quantile)) + 1.0  # the next plane up
    new = min(max_disparity, options.two_pass_margin * top * max_disparity / (D - 1))
    return new if new < 0.8 * max_disparity else None
