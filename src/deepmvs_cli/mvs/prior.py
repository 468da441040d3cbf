"""A prior from the SfM sparse points over the D planes (``depth --prior``, beyond the paper; off by
default: it wins on the training pairs and on DeMoN mvs / rgbd, loses on sun3d / scenes11 and on
kinect_ch5, see docs/benchmarks.md).

The reference's sparse points (``WS/sparse``; with ``sfm --known-poses`` two-view tracks are
triangulated) vote for their planes (:func:`plane_prior`): each point is splatted at its pixel and
(fractional) plane, the votes spread by a Gaussian over the image (``sigma_px``, or edge-aware with
``edge_sigma``) and over the planes (``sigma_planes``); each pixel's vote histogram, mixed with a
little of the image-wide one (``global_weight``) and a uniform floor, is a distribution over the
planes. Its log is added to the matcher's grid log-probabilities before the aggregation with a
per-pixel weight:

- ``weight``, or with ``calibrate`` the weight (of ``weight`` x 0 ... 1) under which the locally
  averaged evidence plus the leave-one-out prior best predicts each point's plane
  (:func:`calibrated_weight`);
- x m / (m + ``half_mass``), m the vote mass (about the points within ``sigma_px``): far from every
  point the prior fades;
- x min(1, e / ``error_gate``), e the local rate at which the matcher's own evidence contradicts the
  points (:func:`evidence_error`): where the nearby points show the matcher right, it keeps its
  answer; where they show it wrong (tiny baselines, textureless walls), the points' geometry takes
  over.

The confidence stays the refinement's marginal of the combined evidence (nothing is added after the
refinement).

Convention: ``uv`` are array-index pixels (top-left pixel centre at (0, 0)) of the sweep-resolution
reference, ``disp`` inverse depths in model units; planes d_k = k max / (D - 1).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import torch

from ..core import console
from ..core.camera import Camera
from ..core.settings import DepthOptions, PriorOptions
from ..io.colmap_model import SparseModel

DEFAULT_PRIOR = PriorOptions()

__all__ = [
    "PriorOptions",
    "apply_prior",
    "apply_prior_arrays",
    "calibrated_weight",
    "domain_transform",
    "evidence_at",
    "evidence_error",
    "plane_prior",
    "view_points",
]


def view_points(model: SparseModel, entry: Any, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The sparse points the reference ``entry`` observes, projected by ``camera`` (the reference at
    the sweep resolution): (K, 2) float32 pixels and (K,) float32 disparities, only the points in
    front of the camera and inside the image."""
    pts = model.points_of(model.view(int(entry.id)))
    if len(pts) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    uv, z = camera.project(pts)
    ok = camera.sees(pts) & np.isfinite(z) & (z > 0)
    return uv[ok].astype(np.float32), (1.0 / z[ok]).astype(np.float32)


def _plane_coords(disp: np.ndarray, max_disparity: float, num_planes: int) -> np.ndarray:
    """Fractional plane index of each disparity, clipped to the range."""
    return np.clip(np.asarray(disp, np.float64) * (num_planes - 1) / max_disparity, 0.0, num_planes - 1)


def plane_prior(
    uv: np.ndarray,
    disp: np.ndarray,
    image_hw: tuple[int, int],
    grid_hw: tuple[int, int],
    max_disparity: float,
    num_planes: int,
    options: PriorOptions = DEFAULT_PRIOR,
    image: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The (D, h, w) float32 log-prior over the planes on the (h, w) grid of an (H, W) image, and its
    (h, w) float32 strength in [0, 1].

    Each point votes 1 at its pixel, split linearly between its two nearest planes (points beyond the
    range vote for its last plane); the votes are blurred by a Gaussian of ``sigma_px`` image pixels
    (computed on a grid of about sigma / 4 px, then resized bilinearly) and of ``sigma_planes``
    planes; the per-pixel histogram is (votes + g x global) / (vote mass + g), g = ``global_weight``,
    ``global`` the plane-blurred histogram of all the points; then mixed with ``floor`` of the uniform
    distribution, and its log taken. Every pixel's prior sums to 1 over the planes. The strength is
    m / (m + ``half_mass``), m the vote mass (1 everywhere when ``half_mass`` is 0).
    """
    D = int(num_planes)
    H, W = image_hw
    h, w = grid_hw
    edge = options.edge_sigma > 0 and image is not None
    # image pixels per cell of the vote grid (finer when edge-aware, for the edges' sake)
    step = max(1.0, min(options.sigma_px / 4.0, EDGE_STEP) if edge else options.sigma_px / 4.0)
    ch, cw = max(1, math.ceil(H / step)), max(1, math.ceil(W / step))
    f = _plane_coords(disp, max_disparity, D)
    d0 = np.minimum(np.floor(f).astype(np.int64), D - 2) if D > 1 else np.zeros(len(f), np.int64)
    frac = f - d0
    x = np.clip(np.rint((np.asarray(uv)[:, 0] + 0.5) / step - 0.5).astype(np.int64), 0, cw - 1)
    y = np.clip(np.rint((np.asarray(uv)[:, 1] + 0.5) / step - 0.5).astype(np.int64), 0, ch - 1)
    votes = np.zeros((D, ch, cw), np.float64)
    np.add.at(votes, (d0, y, x), 1.0 - frac)
    if D > 1:
        np.add.at(votes, (np.minimum(d0 + 1, D - 1), y, x), frac)
    # over the planes: a Gaussian of sigma_planes (reflecting at the ends keeps each vote's mass)
    if options.sigma_planes > 0:
        votes = _blur_planes(votes, options.sigma_planes)
    glob = votes.sum((1, 2))
    glob = glob / max(glob.sum(), 1e-12)
    sig = options.sigma_px / step
    v32 = votes.astype(np.float32)
    if edge:
        guide = cv2.resize(np.asarray(image), (cw, ch), interpolation=cv2.INTER_AREA).astype(np.float32)
        v32 = domain_transform(v32, guide, sig, options.edge_sigma)
        impulse = np.zeros((1, 2 * int(3 * sig) + 3, 2 * int(3 * sig) + 3), np.float32)
        c = impulse.shape[1] // 2
        impulse[0, c, c] = 1.0
        flat = np.zeros((*impulse.shape[1:], 3), np.float32)
        v32 /= float(domain_transform(impulse, flat, sig, options.edge_sigma)[0, c, c])
    else:
        for d in range(D):
            cv2.GaussianBlur(v32[d], (0, 0), sig, dst=v32[d], borderType=cv2.BORDER_REFLECT_101)
        v32 *= 2.0 * math.pi * sig * sig  # the blur's kernel sums to 1: this makes one vote's peak about 1
    total = v32.sum(0)
    g = float(options.global_weight)
    hist = (v32 + g * glob[:, None, None].astype(np.float32)) / (total + g + 1e-12)[None]
    prior = (1.0 - options.floor) * hist + options.floor / D
    logp = np.log(np.maximum(prior, 1e-30)).astype(np.float32)
    out = np.empty((D, h, w), np.float32)
    for d in range(D):
        cv2.resize(logp[d], (w, h), dst=out[d], interpolation=cv2.INTER_LINEAR)
    if options.half_mass > 0:
        strength = (total / (total + options.half_mass)).astype(np.float32)
        strength = cv2.resize(strength, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        strength = np.ones((h, w), np.float32)
    return out, strength


EDGE_STEP = 4.0  # image pixels per vote cell when the votes spread edge-aware


def domain_transform(
    x: np.ndarray, guide: np.ndarray, sigma_s: float, sigma_r: float, iterations: int = 3
) -> np.ndarray:
    """Edge-aware smoothing of (C, h, w) channels guided by an (h, w, 3) image: the recursive filter
    of Gastal and Oliveira's domain transform (SIGGRAPH 2011), ``sigma_s`` in pixels, ``sigma_r`` in
    guide units. Each pass is a first-order recursion left-right-left along the rows, then up-down-up
    along the columns, with feedback a^(1 + sigma_s / sigma_r |dI|): across an edge it decays quickly."""
    out = np.array(x, np.float32, copy=True)
    g = np.asarray(guide, np.float32)
    dx = 1.0 + sigma_s / sigma_r * np.abs(np.diff(g, axis=1)).sum(-1)  # (h, w - 1)
    dy = 1.0 + sigma_s / sigma_r * np.abs(np.diff(g, axis=0)).sum(-1)  # (h - 1, w)
    h, w = g.shape[:2]
    for i in range(iterations):
        sig_i = sigma_s * math.sqrt(3.0) * 2.0 ** (iterations - i - 1) / math.sqrt(4.0**iterations - 1)
        a = math.exp(-math.sqrt(2.0) / sig_i)
        vx = (a**dx).astype(np.float32)
        vy = (a**dy).astype(np.float32)
        for c in range(1, w):
            out[:, :, c] += vx[:, c - 1] * (out[:, :, c - 1] - out[:, :, c])
        for c in range(w - 2, -1, -1):
            out[:, :, c] += vx[:, c] * (out[:, :, c + 1] - out[:, :, c])
        for r in range(1, h):
            out[:, r] += vy[r - 1] * (out[:, r - 1] - out[:, r])
        for r in range(h - 2, -1, -1):
            out[:, r] += vy[r] * (out[:, r + 1] - out[:, r])
    return out


def _blur_planes(v: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur along axis 0 (the planes), edges reflected."""
    r = max(1, int(math.ceil(3 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    D = v.shape[0]
    pad = np.pad(v, ((r, r), (0, 0), (0, 0)), mode="symmetric" if r < D else "edge")
    out = np.zeros_like(v)
    for i, kv in enumerate(k):
        out += kv * pad[i : i + D]
    return out


def evidence_at(log_probs: torch.Tensor, uv: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """(K, D) float64 log-probabilities of the matcher's (D, h, w) grid evidence, box-averaged over
    about the guided filter's window (9 image pixels of radius), at the K image pixels ``uv``."""
    D, h, w = log_probs.shape
    H, W = image_hw
    r = max(1, int(round(9 * w / W)))
    lp = log_probs.detach().float().cpu().numpy()
    p = np.asarray(uv, np.float64).reshape(-1, 2)
    gx = np.clip(np.rint((p[:, 0] + 0.5) * w / W - 0.5).astype(np.int64), 0, w - 1)
    gy = np.clip(np.rint((p[:, 1] + 0.5) * h / H - 0.5).astype(np.int64), 0, h - 1)
    ev = np.empty((len(p), D), np.float64)
    for d in range(D):
        m = cv2.boxFilter(lp[d], -1, (2 * r + 1, 2 * r + 1), borderType=cv2.BORDER_REFLECT_101)
        ev[:, d] = m[gy, gx]
    ev -= ev.max(1, keepdims=True)
    ev -= np.log(np.exp(ev).sum(1, keepdims=True))
    return ev


GATE_SIGMA_PX = 80.0  # reach of the points' evidence checks (the gate map), sweep pixels
GATE_GLOBAL = 0.3  # pseudo-count of the view's overall error rate in the gate map


def evidence_error(
    evidence: np.ndarray,
    uv: np.ndarray,
    disp: np.ndarray,
    image_hw: tuple[int, int],
    max_disparity: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Where the matcher contradicts the points: per point, 1 if the box-averaged evidence's best
    plane (``evidence``, (K, D) from :func:`evidence_at`) is more than max(2, 15 %) planes from the
    point's, else 0; and the
    (H, W) float32 map of the local rate, the checks spread by a Gaussian of :data:`GATE_SIGMA_PX`
    and mixed with :data:`GATE_GLOBAL` of the view's overall rate (so regions without points take
    the view's). Returns (per point (K,), map (H, W))."""
    D = evidence.shape[1]
    H, W = image_hw
    f = _plane_coords(disp, max_disparity, D)
    wrong = (np.abs(evidence.argmax(1) - f) > np.maximum(2.0, 0.15 * f)).astype(np.float32)
    step = GATE_SIGMA_PX / 8.0
    ch, cw = max(1, math.ceil(H / step)), max(1, math.ceil(W / step))
    x = np.clip(np.rint((np.asarray(uv)[:, 0] + 0.5) / step - 0.5).astype(np.int64), 0, cw - 1)
    y = np.clip(np.rint((np.asarray(uv)[:, 1] + 0.5) / step - 0.5).astype(np.int64), 0, ch - 1)
    num = np.zeros((ch, cw), np.float32)
    den = np.zeros((ch, cw), np.float32)
    np.add.at(num, (y, x), wrong)
    np.add.at(den, (y, x), 1.0)
    sig = GATE_SIGMA_PX / step
    num = cv2.GaussianBlur(num, (0, 0), sig, borderType=cv2.BORDER_REFLECT_101)
    den = cv2.GaussianBlur(den, (0, 0), sig, borderType=cv2.BORDER_REFLECT_101)
    scale = 2.0 * math.pi * sig * sig
    rate = float(wrong.mean()) if len(wrong) else 0.0
    e = (scale * num + GATE_GLOBAL * rate) / (scale * den + GATE_GLOBAL)
    return wrong, cv2.resize(e.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)


CALIBRATION_STEPS = (0.0, 0.1, 0.2, 0.35, 0.5, 0.7, 1.0)  # fractions of PriorOptions.weight tried
MAX_CALIBRATION_POINTS = 1500


def calibrated_weight(
    log_probs: torch.Tensor,
    uv: np.ndarray,
    disp: np.ndarray,
    image_hw: tuple[int, int],
    max_disparity: float,
    options: PriorOptions = DEFAULT_PRIOR,
    evidence: np.ndarray | None = None,
    error_map: np.ndarray | None = None,
) -> float:
    """The prior weight of this view: of ``weight`` x :data:`CALIBRATION_STEPS`, the one under which
    the locally averaged evidence plus the prior of the *other* points (leave-one-out, the same
    Gaussian votes as :func:`plane_prior`) gives each point's plane the highest likelihood (within
    ``sigma_planes``). Where the matcher already agrees with the points the weight stays small;
    where it contradicts them (tiny baselines, textureless walls) the prior takes over.
    ``evidence`` / ``error_map``: :func:`evidence_at` / :func:`evidence_error`'s map, if computed
    already."""
    D = log_probs.shape[0]
    K = len(disp)
    idx = np.arange(K)
    if K > MAX_CALIBRATION_POINTS:
        idx = np.random.default_rng(0).choice(K, MAX_CALIBRATION_POINTS, replace=False)
    p = np.asarray(uv, np.float64)[idx]
    f = _plane_coords(np.asarray(disp)[idx], max_disparity, D)
    if evidence is None:
        evidence = evidence_at(log_probs, uv, image_hw)
    ev = evidence[idx]
    # leave-one-out prior at each point
    planes = np.arange(D, dtype=np.float64)
    sp = max(options.sigma_planes, 0.5)
    G = np.exp(-0.5 * ((planes[None] - f[:, None]) / sp) ** 2)
    G /= G.sum(1, keepdims=True)
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    Wij = np.exp(-0.5 * d2 / options.sigma_px**2)
    np.fill_diagonal(Wij, 0.0)
    mass = Wij.sum(1)
    glob = G.mean(0)
    g = float(options.global_weight)
    hist = (Wij @ G + g * glob[None]) / (mass + g + 1e-12)[:, None]
    prior = np.log((1.0 - options.floor) * hist + options.floor / D)
    strength = mass / (mass + options.half_mass) if options.half_mass > 0 else np.ones_like(mass)
    if options.error_gate > 0:
        H, W = image_hw
        err = (
            error_map
            if error_map is not None
            else evidence_error(evidence, uv, disp, image_hw, max_disparity)[1]
        )
        u = np.clip(np.rint(p[:, 0]).astype(np.int64), 0, W - 1)
        v = np.clip(np.rint(p[:, 1]).astype(np.int64), 0, H - 1)
        strength = strength * np.minimum(1.0, err[v, u] / options.error_gate)
    target = np.log(np.maximum(G, 1e-300))
    best, best_score = 0.0, -np.inf
    for frac in CALIBRATION_STEPS:
        lam = frac * options.weight
        q = ev + lam * strength[:, None] * prior
        q -= q.max(1, keepdims=True)
        q -= np.log(np.exp(q).sum(1, keepdims=True))
        score = float(np.logaddexp.reduce(q + target, axis=1).sum())
        if score > best_score + 1e-9:
            best, best_score = lam, score
    return best


def apply_prior_arrays(
    log_probs: torch.Tensor,
    uv: np.ndarray,
    disp: np.ndarray,
    image_hw: tuple[int, int],
    max_disparity: float,
    options: PriorOptions = DEFAULT_PRIOR,
    image: np.ndarray | None = None,
) -> torch.Tensor:
    """``log_probs`` (D, h, w) + the weighted :func:`plane_prior`, renormalised over D. The weight is
    ``options.weight`` (or :func:`calibrated_weight`) x the prior's strength x the flatness factor."""
    D, h, w = log_probs.shape
    lp = log_probs.detach().float().cpu()
    weight = options.weight
    ev = evidence_at(lp, uv, image_hw) if options.calibrate or options.error_gate > 0 else None
    err = evidence_error(ev, uv, disp, image_hw, max_disparity)[1] if options.error_gate > 0 else None
    if options.calibrate:
        weight = calibrated_weight(lp, uv, disp, image_hw, max_disparity, options, ev, err)
    if weight <= 0:
        return torch.log_softmax(lp, dim=0)
    prior, strength = plane_prior(uv, disp, image_hw, (h, w), max_disparity, D, options, image)
    if err is not None:  # the prior where nearby points show the evidence wrong
        err = cv2.resize(err, (w, h), interpolation=cv2.INTER_AREA)
        strength = strength * np.minimum(1.0, err / options.error_gate)
    scale = torch.from_numpy(strength) * float(weight)
    if options.flat_power > 0:
        p_max = lp.max(0).values.exp()
        scale = scale * (1.0 - p_max).clamp_min(0.0).pow(options.flat_power)
    out = torch.from_numpy(prior).mul_(scale[None]).add_(lp)  # in place: the prior's own buffer
    return torch.log_softmax(out, dim=0)


def apply_prior(
    log_probs: torch.Tensor,
    model: SparseModel,
    entry: Any,
    sweep: Any,  # sweep.PlaneSweep
    options: DepthOptions,
    meta: dict[str, Any] | None = None,
) -> torch.Tensor:
    """The ``depth`` hook: ``log_probs`` unchanged unless ``options.prior``; then the prior of the
    reference's sparse points (:func:`apply_prior_arrays`), or unchanged with a warning when it sees
    fewer than ``options.prior_options.min_points``. Records ``prior_points`` (or the reason it was
    skipped) in ``meta``."""
    if not options.prior:
        return log_probs
    popt = options.prior_options
    uv, disp = view_points(model, entry, sweep.ref_camera)
    if len(disp) < popt.min_points:
        reason = f"{len(disp)} sparse point(s) in view, fewer than {popt.min_points}"
        console.warn(f"{entry.name}: no sparse-point prior ({reason}); the photometric evidence alone")
        if meta is not None:
            meta["prior_skipped"] = reason
        return log_probs
    if meta is not None:
        meta["prior_points"] = int(len(disp))
        meta["prior_weight"] = float(popt.weight)
    out = apply_prior_arrays(log_probs, uv, disp, sweep.hw, sweep.max_disparity, popt, sweep.ref_rgb)
    return out.to(log_probs.device)
