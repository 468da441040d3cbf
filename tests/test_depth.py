"""The depth stage: the two-pass disparity range (``refine_range``)."""

import json

import numpy as np
import torch

from deepmvs_cli.depth import DepthOptions, narrowed_range, run_depth
from deepmvs_cli.select_views import SelectOptions, run_select


def _log_probs(labels: np.ndarray, D: int) -> torch.Tensor:
    lp = torch.full((D, *labels.shape), -10.0)
    lp.scatter_(0, torch.from_numpy(labels)[None], 0.0)
    return lp


def test_narrowed_range_follows_the_answered_planes():
    opt = DepthOptions(refine_range=True)
    D = 100
    labels = np.random.default_rng(0).integers(5, 11, (40, 50))  # the scene in planes 5..10 of 0..99
    labels[:10] = 0  # sky: no evidence of the near end
    new = narrowed_range(_log_probs(labels, D), 2.0, opt)
    assert new is not None and abs(new - 1.25 * 11 * 2.0 / 99) < 1e-9
    labels[0, 0] = 99  # one outlier does not widen the 98 % quantile
    assert abs(narrowed_range(_log_probs(labels, D), 2.0, opt) - new) < 1e-9
    assert narrowed_range(_log_probs(np.full((40, 50), 90), D), 2.0, opt) is None  # already tight
    assert narrowed_range(_log_probs(np.zeros((40, 50), np.int64), D), 2.0, opt) is None  # all sky


def test_refine_range_resweeps_a_wide_range_at_the_finer_step(posed_ws):
    ws = posed_ws
    run_select(ws, SelectOptions())
    errs = {}
    for rr in (False, True):
        opts = DepthOptions(
            method="classical",
            max_disparity=3.0,
            num_disparities=48,
            image_height=0,
            refine_range=rr,
            overwrite=True,
            subplane=False,
        )
        run_depth(ws, ["a.png"], False, opts)
        with np.load(ws.depth_path("a.png")) as z:
            meta = json.loads(str(z["meta"]))
            errs[rr] = float(np.median(np.abs(z["disparity"][20:-20, 20:-20] - 1 / 3.0)))
        if rr:
            assert abs(meta["first_max_disparity"] - 3.0) < 1e-9
            assert 1 / 3.0 < meta["max_disparity"] < 1.0  # narrowed around the plane at disparity 1/3
            assert errs[rr] < 0.5 * meta["max_disparity"] / 47 + 1e-6  # within half a fine plane step
        else:
            assert abs(meta["max_disparity"] - 3.0) < 1e-9
    assert errs[True] < errs[False]
