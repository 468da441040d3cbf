"""The sparse-point prior (``depth --prior``): where the photometric evidence is flat the answer
takes the points' planes, where it is peaked the evidence keeps its answer; no points, no change."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.settings import DepthOptions, PriorOptions, SelectOptions
from deepmvs_cli.io.colmap_model import SparseModel, View
from deepmvs_cli.mvs.prior import (
    apply_prior,
    apply_prior_arrays,
    calibrated_weight,
    domain_transform,
    plane_prior,
    view_points,
)
from deepmvs_cli.mvs.stages import run_depth
from deepmvs_cli.sfm.select import run_select
from helpers import pinhole

D = 50
MAX_DISP = 1.0
H, W = 60, 80


def _plane(disp: float) -> int:
    return int(round(disp * (D - 1) / MAX_DISP))


def _grid_points(
    disp: float, x0: float = 0.0, x1: float = W - 1, n: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(x0, x1, n), np.linspace(0, H - 1, n))
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
    return uv, np.full(len(uv), disp, np.float32)


def _evidence(flat_cols: slice, peak: int) -> torch.Tensor:
    """(D, H, W) log-probabilities: uniform in ``flat_cols``, sharply peaked at ``peak`` elsewhere."""
    scores = torch.zeros(D, H, W)
    scores[peak] = 20.0  # 20 nats above every other plane
    scores[:, :, flat_cols] = 0.0
    return torch.log_softmax(scores, 0)


def test_the_prior_is_a_distribution_peaked_at_the_points_plane():
    uv, disp = _grid_points(0.6)
    logp, strength = plane_prior(uv, disp, (H, W), (H // 2, W // 2), MAX_DISP, D, PriorOptions())
    assert logp.shape == (D, H // 2, W // 2) and strength.shape == (H // 2, W // 2)
    assert np.allclose(np.exp(logp).sum(0), 1.0, atol=1e-4)
    assert (logp.argmax(0) == _plane(0.6)).all()
    assert np.isfinite(logp).all() and logp.min() > np.log(0.05 / D) - 1e-3  # the uniform floor


def test_flat_evidence_takes_the_points_depth_and_strong_evidence_keeps_its_answer():
    lp = _evidence(slice(0, W // 2), peak=10)
    uv, disp = _grid_points(0.6)  # points all over the image, at plane 29
    out = apply_prior_arrays(lp, uv, disp, (H, W), MAX_DISP, PriorOptions(weight=1.0, calibrate=False))
    lab = out.argmax(0).numpy()
    assert (lab[:, : W // 2] == _plane(0.6)).all()  # flat: the points' plane
    assert (lab[:, W // 2 :] == 10).all()  # peaked: the evidence wins
    assert torch.allclose(out.exp().sum(0), torch.ones(H, W), atol=1e-4)
    # and without the prior the flat half has no answer of its own (a tie, plane 0)
    assert (lp.argmax(0).numpy()[:, : W // 2] == 0).all()


def test_half_mass_keeps_the_prior_near_the_points():
    uv, disp = _grid_points(0.6, x0=0, x1=10, n=4)  # points only at the left edge
    opts = PriorOptions(weight=1.0, sigma_px=5.0, half_mass=1.0, global_weight=0.0)
    logp, strength = plane_prior(uv, disp, (H, W), (H, W), MAX_DISP, D, opts)
    assert strength[:, :8].min() > 0.4 and strength[:, -10:].max() < 0.01


def test_edge_aware_votes_stay_on_their_side_of_an_edge():
    guide = np.zeros((40, 40, 3), np.float32)
    guide[:, 20:] = 255.0
    x = np.zeros((1, 40, 40), np.float32)
    x[0, 20, 10] = 1.0
    plain = domain_transform(x, np.zeros_like(guide), 8.0, 10.0)
    edged = domain_transform(x, guide, 8.0, 10.0)
    assert plain[0, 20, 25] > 0.1 * plain[0, 20, 10]  # without the edge the vote reaches across
    assert edged[0, 20, 25] < 1e-3 * plain[0, 20, 25]
    assert edged[0, 20, 15] > 0.5 * plain[0, 20, 15]  # on its own side it spreads as before


def test_calibration_trusts_evidence_that_agrees_with_the_points():
    uv, disp = _grid_points(0.6, n=8)
    rng = np.random.default_rng(0)
    agree = torch.log_softmax(
        20.0 * (torch.arange(D) == _plane(0.6)).float()[:, None, None].expand(D, H, W), 0
    )
    noise = torch.log_softmax(torch.from_numpy(rng.normal(0, 3, (D, H, W))).float(), 0)
    opts = PriorOptions(weight=2.0, calibrate=True)
    w_agree = calibrated_weight(agree, uv, disp, (H, W), MAX_DISP, opts)
    w_noise = calibrated_weight(noise, uv, disp, (H, W), MAX_DISP, opts)
    assert w_noise > 0 and w_noise >= w_agree


def _model(cam: Camera, points: np.ndarray) -> SparseModel:
    ids = np.arange(1, len(points) + 1, dtype=np.int64)
    return SparseModel([View(1, "a.png", cam, ids)], ids, points)


def test_view_points_projects_what_the_reference_sees():
    cam = Camera(pinhole(W, H, 70.0), np.c_[np.eye(3), np.zeros(3)], W, H)
    pts = np.array([[0.0, 0.0, 2.0], [0.1, -0.1, 4.0], [0.0, 0.0, -1.0], [50.0, 0.0, 1.0]])
    uv, disp = view_points(_model(cam, pts), SimpleNamespace(id=1, name="a.png"), cam)
    assert len(disp) == 2  # behind and outside are dropped
    assert np.allclose(disp, [0.5, 0.25]) and np.allclose(uv[0], [(W - 1) / 2, (H - 1) / 2])


def test_the_hook_without_points_changes_nothing_and_says_why(capsys):
    cam = Camera(pinhole(W, H, 70.0), np.c_[np.eye(3), np.zeros(3)], W, H)
    sweep = SimpleNamespace(
        ref_camera=cam, hw=(H, W), max_disparity=MAX_DISP, ref_rgb=np.zeros((H, W, 3), np.uint8)
    )
    entry = SimpleNamespace(id=1, name="a.png")
    lp = _evidence(slice(0, W), peak=0)
    assert apply_prior(lp, _model(cam, np.zeros((0, 3))), entry, sweep, DepthOptions()) is lp  # off
    meta: dict = {}
    out = apply_prior(lp, _model(cam, np.zeros((0, 3))), entry, sweep, DepthOptions(prior=True), meta)
    assert out is lp and "fewer than" in meta["prior_skipped"]
    assert "no sparse-point prior" in capsys.readouterr().err
    # with points in view it acts, and says how many
    pts = np.array([[x, y, 2.0] for x in (-0.5, 0.0, 0.5) for y in (-0.3, 0.0, 0.3)])
    out = apply_prior(lp, _model(cam, pts), entry, sweep, DepthOptions(prior=True), meta)
    assert meta["prior_points"] == 9 and (out.argmax(0) == _plane(0.5)).float().mean() > 0.9


def _add_points(ws, points: np.ndarray) -> None:
    """Give the posed workspace's model sparse points seen by every image (exact projections)."""
    import pycolmap

    from deepmvs_cli.io.colmap_model import read_model

    model = read_model(ws.sparse_dir)
    rec = pycolmap.Reconstruction(str(ws.sparse_dir))
    for v in model.views:
        uv, _ = v.camera.project(points)
        rec.image(v.image_id).points2D = pycolmap.Point2DList(
            [pycolmap.Point2D(np.asarray(p, np.float64) + 0.5) for p in uv]  # COLMAP: centres at +0.5
        )
    for k, x in enumerate(points):
        track = pycolmap.Track()
        for v in model.views:
            track.add_element(v.image_id, k)
        rec.add_point3D(x, track)
    rec.write_binary(str(ws.sparse_dir))


@pytest.mark.parametrize("with_points", [False, True])
def test_depth_with_prior_on_a_posed_workspace(posed_ws, with_points, capsys):
    """End to end through ``run_depth``: no points -> the same map as without the prior (and a
    warning); points on the true plane -> the map keeps the plane and records the prior."""
    ws = posed_ws
    if with_points:
        xs = np.linspace(-0.8, 0.8, 6)
        _add_points(ws, np.array([[x, y, 3.0] for x in xs for y in xs * 0.7]))
    run_select(ws, SelectOptions())
    base = DepthOptions(
        method="classical", max_disparity=1.0, num_disparities=48, image_height=0, overwrite=True
    )
    maps = {}
    for prior in (False, True):
        run_depth(ws, ["a.png"], False, dataclasses.replace(base, prior=prior))
        with np.load(ws.depth_path("a.png")) as z:
            maps[prior] = (z["disparity"].copy(), json.loads(str(z["meta"])))
    err = capsys.readouterr().err
    disp, meta = maps[True]
    assert np.median(np.abs(disp[20:-20, 20:-20] - 1 / 3.0)) < 1.0 / 47
    if with_points:
        assert meta["prior_points"] == 36
    else:
        assert "no sparse-point prior" in err and "prior_skipped" in meta
        assert np.array_equal(maps[False][0], disp)
