"""Cost aggregation over the plane-sweep volume: semi-global matching and guided cost filtering.

Both take a (D, H, W) matching cost (low = good) on the reference grid and return an aggregated
(D, H, W) cost, so any matcher's output can be aggregated by them (``--aggregate sgm|guided``) before
the DenseCRF or argmax.

- :func:`semi_global` is Hirschmueller's SGM (PAMI 2008) on the D planes: for each of 8 (or 16)
  directions r, L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d+-1) + P1, min_k L_r(p-r, k) + P2)
  - min_k L_r(p-r, k), summed over r. P2 shrinks across image edges (edge-aware), so textureless
  regions fill from their borders without bleeding over object boundaries.
- :func:`guided_filter_cost` is cost-volume filtering (Hosni et al., PAMI 2013): each plane's cost is
  smoothed by a guided filter (He et al.) with the reference image as guide.

Written by hand: OpenCV's StereoSGBM computes its own cost from a rectified pair (it cannot take a
plane-sweep volume), and the guided filter is only in opencv-contrib (``ximgproc``), not in the
headless wheel this project uses. SGM is a few vectorised torch operations per scan line, the guided
filter a few OpenCV box filters per plane.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..matchers.classical import LUMA, upsample_planes


@dataclass(frozen=True)
class SGMOptions:
    """Penalties are in cost units (the classical cost is 1 - ZNCC, in [0, 2]).

    Attributes:
        p1: penalty of a one-plane step between neighbouring pixels (slanted surfaces).
        p2: penalty of a larger jump, inside uniform regions.
        p2_min: the jump penalty across a strong image edge (``p2`` fades to it as the colour
            difference grows past ``edge_sigma``, on 0-255 intensities).
        paths: 8 or 16 directions.
    """

    p1: float = 0.05
    p2: float = 0.6
    p2_min: float = 0.1
    edge_sigma: float = 8.0
    paths: int = 8


def _scan(x: torch.Tensor, g: torch.Tensor, step: int, shift: int, options: SGMOptions) -> None:
    """In place: x (B, n, D, M) costs -> L_r for the direction "``step`` lines forward, ``shift``
    along the line", scanning the n lines in order; g (B, n, M) the guide intensities.

    The predecessor of (line i, position m) is (i - step, m - shift); pixels without one (the first
    ``step`` lines, the first ``shift`` positions) keep L = C, a fresh start.
    """
    M = x.shape[-1]
    s = shift
    for i in range(step, x.shape[1]):
        prev = x[:, i - step, :, : M - s]  # (B, D, M - s), already L
        cur = x[:, i, :, s:]  # the cost, overwritten by L
        mn = prev.amin(1, keepdim=True)
        diff = (g[:, i, s:] - g[:, i - step, : M - s]).abs()[:, None]
        p2 = options.p2_min + (options.p2 - options.p2_min) * torch.exp(-diff / options.edge_sigma)
        nb = prev.clone()
        torch.minimum(nb[:, :-1], prev[:, 1:], out=nb[:, :-1])
        torch.minimum(nb[:, 1:], prev[:, :-1], out=nb[:, 1:])
        best = torch.minimum(torch.minimum(prev, nb + options.p1), mn + p2)
        cur += best - mn


def _group(
    cost: torch.Tensor,
    guide: torch.Tensor,
    flips: list[tuple[int, ...]],
    step: int,
    shift: int,
    options: SGMOptions,
    out: torch.Tensor,
) -> None:
    """Scan ``cost`` (n, D, M: lines first) flipped each way in ``flips`` (dims of (n, M) to reverse,
    as 0 and 2) as one batch and add the L's, flipped back, to ``out`` (n, D, M)."""
    x = torch.stack([cost.flip(f) if f else cost for f in flips]).contiguous()
    g = torch.stack([guide.flip([d if d == 0 else 1 for d in f]) if f else guide for f in flips]).contiguous()
    _scan(x, g, step, shift, options)
    for b, f in enumerate(flips):
        out += x[b].flip(f) if f else x[b]


@torch.no_grad()
def semi_global(
    cost: torch.Tensor, image: np.ndarray | torch.Tensor, options: SGMOptions = SGMOptions()
) -> torch.Tensor:
    """Semi-global aggregation of a (D, H, W) cost; ``image`` (H, W, 3) uint8 RGB or (H, W) guide.

    Returns the (D, H, W) sum over the paths of L_r (float32, on ``cost``'s device). Each group of
    directions is one batched scan: the four diagonal (and the 16-path knight) directions are the
    down-right scan of the volume flipped in rows and/or columns, the vertical and horizontal ones
    the down scan of the volume and of its transpose, flipped.
    """
    if options.paths not in (8, 16):
        raise ValueError(f"SGM paths must be 8 or 16, got {options.paths}")
    # a float copy of an array (the reference may be a read-only cached image)
    g = image.float() if isinstance(image, torch.Tensor) else torch.from_numpy(np.array(image, np.float32))
    if g.ndim == 3:
        g = g @ torch.tensor(LUMA)
    g = g.to(cost.device)
    rows = cost.float().permute(1, 0, 2)  # (H, D, W): a row is one contiguous line
    out = torch.zeros_like(rows)
    four = [(), (2,), (0,), (0, 2)]
    _group(rows, g, [(), (0,)], 1, 0, options, out)  # down, up
    _group(rows, g, four, 1, 1, options, out)  # the four diagonals
    if options.paths == 16:
        _group(rows, g, four, 2, 1, options, out)
        _group(rows, g, four, 1, 2, options, out)
    cols = cost.float().permute(2, 0, 1)  # (W, D, H)
    out_c = torch.zeros_like(cols)
    _group(cols, g.t(), [(), (0,)], 1, 0, options, out_c)  # right, left
    out += out_c.permute(2, 1, 0)
    return out.permute(1, 0, 2).contiguous()


@dataclass(frozen=True)
class GuidedOptions:
    """Attributes:
    radius: box radius in full-resolution pixels.
    eps: regularisation on [0, 1] intensities.
    subsample: compute the filter's coefficients on a grid this many times coarser (the fast
        guided filter, He and Sun 2015); a cost given on a coarser grid than the image (the classical
        matcher's stride grid) is filtered on its own grid whatever this says.
    """

    radius: int = 9
    eps: float = 1e-3
    subsample: int = 1


def _grey(image: np.ndarray) -> np.ndarray:
    rgb = np.asarray(image, dtype=np.float32)
    return np.ascontiguousarray(rgb @ np.array(LUMA, np.float32) / 255.0)


@torch.no_grad()
def guided_filter_cost(
    cost: torch.Tensor, image: np.ndarray, options: GuidedOptions = GuidedOptions()
) -> torch.Tensor:
    """Filter each plane of a (D, h, w) cost with a grey-level guided filter (guide: the (H, W, 3)
    reference); returns (D, H, W) at the image's resolution.

    With (h, w) = (H, W) and ``subsample`` 1 this is He et al.'s guided filter. Otherwise it is the fast
    guided filter: the coefficients a, b are fitted on the coarse grid (the cost, area-resized there
    if needed, against the guide area-resized to it; radius scaled), their box means upsampled
    bilinearly, and the output a * I + b uses the full-resolution guide I -- so a coarse cost comes
    back at full resolution with the guide's edges. Borders are reflected, so a constant plane stays
    exactly constant. On the CPU each plane is filtered with OpenCV box filters while it is in cache,
    the planes spread over two threads; elsewhere the same formula runs on the device.
    """
    grey = _grey(image)
    H, W = grey.shape
    D, h, w = cost.shape
    if (h, w) == (H, W) and options.subsample > 1:
        h, w = max(1, round(H / options.subsample)), max(1, round(W / options.subsample))
    if cost.device.type != "cpu":
        return guided_filter_torch(cost, grey, options, (h, w))
    out = np.empty((D, H, W), np.float32)
    coarse = (h, w) != (H, W)

    def finish(d: int, ma: np.ndarray, mb: np.ndarray) -> None:
        if coarse:
            ma = cv2.resize(ma, (W, H), interpolation=cv2.INTER_LINEAR)
            mb = cv2.resize(mb, (W, H), interpolation=cv2.INTER_LINEAR)
        cv2.add(cv2.multiply(ma, grey, dst=ma), mb, dst=out[d])

    guided_coefficients(cost, grey, options, (h, w), finish)
    return torch.from_numpy(out)


def guided_coefficients(
    cost: torch.Tensor,
    grey: np.ndarray,
    options: GuidedOptions,
    hw: tuple[int, int],
    emit: Callable[[int, np.ndarray, np.ndarray], None],
    out: tuple[np.ndarray, np.ndarray] | None = None,
    threads: int = 0,
) -> None:
    """The guided filter's box-mean coefficients per plane on the (h, w) grid ``hw`` (CPU): for each
    plane d of the (D, h', w') ``cost`` (area-resized to ``hw`` if needed), ``emit(d, mean_a, mean_b)``
    with (h, w) float32 arrays such that the filtered plane is ``up(mean_a) * grey + up(mean_b)``
    (``grey``: the (H, W) full-resolution guide in [0, 1]; ``up``: bilinear, pixel centres kept).
    The planes are spread over torch's thread count (a Ray task with --ray-cpus 1 sets 1); ``emit``
    runs on those threads, one plane at a time, and may keep or overwrite the arrays it is given.
    ``out``: two (D, h, w) float32 arrays the coefficients are written into (``emit`` then gets
    their planes). ``threads``: at most this many (0: torch's count)."""
    H, W = grey.shape
    h, w = hw
    D = cost.shape[0]
    r = options.radius if (h, w) == (H, W) else max(1, int(options.radius * w / W + 0.5))
    k = 2 * r + 1

    def mean(x: np.ndarray, dst: np.ndarray | None = None) -> np.ndarray:
        return cv2.boxFilter(x, -1, (k, k), dst=dst, normalize=True, borderType=cv2.BORDER_REFLECT_101)

    g = grey if (h, w) == (H, W) else cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA)
    mg = mean(g)
    vg_eps = mean(g * g) - mg * mg + options.eps
    c = cost.float().contiguous().numpy()

    def plane(d: int) -> None:
        p = c[d]
        if p.shape != (h, w):
            p = cv2.resize(p, (w, h), interpolation=cv2.INTER_AREA)
        mp = mean(p)
        a = cv2.divide(cv2.subtract(mean(cv2.multiply(p, g)), cv2.multiply(mp, mg)), vg_eps)
        b = cv2.subtract(mp, cv2.multiply(a, mg))
        if out is None:
            emit(d, mean(a, a), mean(b, b))
        else:
            emit(d, mean(a, out[0][d]), mean(b, out[1][d]))

    threads = max(1, min(threads or torch.get_num_threads(), D))
    if threads == 1:
        for d in range(D):
            plane(d)
        return
    with ThreadPoolExecutor(threads) as pool:  # OpenCV releases the GIL
        list(pool.map(plane, range(D)))


def guided_filter_torch(
    cost: torch.Tensor, grey: np.ndarray, options: GuidedOptions, hw: tuple[int, int] | None = None
) -> torch.Tensor:
    """The guided filter of :func:`guided_filter_cost` as whole-volume torch operations (GPU path),
    the coefficients on the (h, w) grid ``hw`` (default: the guide's)."""
    H, W = grey.shape
    h, w = hw or (H, W)
    coarse = (h, w) != (H, W)
    r = options.radius if not coarse else max(1, int(options.radius * w / W + 0.5))
    k = 2 * r + 1
    G = torch.from_numpy(grey).to(cost.device)[None, None]
    g = F.interpolate(G, size=(h, w), mode="area") if coarse else G

    def tmean(x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, (r,) * 4, mode="reflect")
        return F.avg_pool2d(x, k, stride=1)

    mg_t = tmean(g)
    vg_t = tmean(g * g) - mg_t * mg_t
    pc = cost.float()[:, None]
    if tuple(pc.shape[-2:]) != (h, w):
        pc = F.interpolate(pc, size=(h, w), mode="area")
    mp_t = tmean(pc)
    a_t = (tmean(pc * g) - mp_t * mg_t) / (vg_t + options.eps)
    b_t = mp_t - a_t * mg_t
    ma, mb = tmean(a_t), tmean(b_t)
    if coarse:
        ma = F.interpolate(ma, size=(H, W), mode="bilinear", align_corners=False)
        mb = F.interpolate(mb, size=(H, W), mode="bilinear", align_corners=False)
    return (ma * G + mb)[:, 0]


from ...core.settings import AGGREGATIONS  # noqa: E402 - the choices live with the options

# SGM penalties for log-probability costs (nats): the classical matcher's log-probs are ZNCC / 0.1, so
# these are SGMOptions' ZNCC-unit defaults x 10 (p1 = 0.1, p2 = 1.5, p2_min = 0.3 in 1 - ZNCC units).
SGM_LOGPROB = SGMOptions(p1=1.0, p2=15.0, p2_min=3.0, edge_sigma=8.0, paths=8)


def aggregate_log_probs(
    log_probs: torch.Tensor,
    image: np.ndarray,
    method: str,
    sgm: SGMOptions = SGM_LOGPROB,
    guided: GuidedOptions = GuidedOptions(),
) -> torch.Tensor:
    """Aggregate a matcher's (D, h, w) log-probabilities; returns (D, H, W) log-probabilities at the
    resolution of the (H, W, 3) ``image``.

    ``sgm``: the cost is -log p, the result log_softmax(-sum_r L_r / paths) (the mean path cost);
    ``guided``: each plane of log p guided-filtered, then renormalised. ``none`` returns the input.
    A coarser (h, w) (the classical matcher's grid) is upsampled edge-aware by the guided filter, and
    bilinearly (then renormalised) before ``sgm`` or ``none``.
    """
    if method not in AGGREGATIONS:
        raise ValueError(f"unknown aggregation {method!r}; choose one of: {', '.join(AGGREGATIONS)}")
    if method == "guided":
        return torch.log_softmax(guided_filter_cost(log_probs.float(), image, guided), dim=0)
    hw = np.asarray(image).shape[:2]
    if tuple(log_probs.shape[-2:]) != tuple(hw):
        log_probs = torch.log_softmax(upsample_planes(log_probs.float(), hw), dim=0)
    if method == "none":
        return log_probs
    s = semi_global(-log_probs.float(), image, sgm)
    return torch.log_softmax(-s / sgm.paths, dim=0)
