"""The matcher slot: plane-sweep volume -> per-pixel log-probabilities over the D planes.

A matcher is any callable ``matcher(sweep) -> (D, H, W) log-probabilities`` (float32 tensor) that
treats its neighbours as an unordered set. ``classical`` (here) is a photometric ZNCC matcher; the
DeepMVS network plugs into the same slot (:func:`deepmvs_cli.mvs.matchers.get_matcher` picks one by name).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ...core.errors import InputError
from ...core.settings import MATCH_STRIDE
from ..sweep import PlaneSweep, warp_planes

LUMA = (0.299, 0.587, 0.114)  # RGB -> luma weights of every ZNCC here


def luma(images: torch.Tensor) -> torch.Tensor:
    """(M, 3, H, W) RGB -> (M, 1, H, W) luma."""
    w = torch.tensor(LUMA, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
    return (images * w).sum(1, keepdim=True)


class Matcher(Protocol):
    name: str

    def __call__(self, sweep: PlaneSweep) -> torch.Tensor:
        """Return (D, H, W) float32 log-probabilities over the sweep planes."""
        ...


def box_mean(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k window (zero padded), (P, C, H, W) -> same shape.

    On the CPU this uses OpenCV's box filter per plane (about 2x faster than torch's pooling here);
    elsewhere a separable ``avg_pool2d``.
    """
    if x.device.type == "cpu" and x.dtype == torch.float32:
        a = x.contiguous().numpy()
        out = np.empty_like(a)
        for i in range(a.shape[0]):
            for c in range(a.shape[1]):
                cv2.boxFilter(
                    a[i, c], -1, (k, k), dst=out[i, c], normalize=True, borderType=cv2.BORDER_CONSTANT
                )
        return torch.from_numpy(out)
    p = k // 2
    x = F.avg_pool2d(x, (k, 1), stride=1, padding=(p, 0), count_include_pad=True)
    return F.avg_pool2d(x, (1, k), stride=1, padding=(0, p), count_include_pad=True)


def masked_zncc(
    ref: torch.Tensor,
    warped: torch.Tensor,
    valid: torch.Tensor,
    window: int,
    min_valid: float = 0.5,
    var_floor: float = 1e-4,
) -> torch.Tensor:
    """Windowed ZNCC over the valid samples only: ref (1 or P, 1, H, W), warped and valid (P, 1, H, W)
    -> (P, H, W), NaN where less than ``min_valid`` of the ``window`` x ``window`` box is valid. The
    classical matcher's score and lite2's ZNCC evidence."""
    m = valid.to(warped.dtype)
    r = ref.expand_as(warped)
    mr, mw = m * r, m * warped
    st = box_mean(torch.cat([m, mr, mw, mr * r, mw * warped, mr * warped], dim=1), window)
    sm, sr, sw, srr, sww, srw = st.unbind(1)
    den = sm.clamp_min(1e-6)
    er, ew = sr / den, sw / den
    vr = (srr / den - er * er).clamp_min(0)
    vw = (sww / den - ew * ew).clamp_min(0)
    z = (srw / den - er * ew) / torch.sqrt((vr + var_floor) * (vw + var_floor))
    return torch.where(sm >= min_valid, z, torch.full_like(z, float("nan")))


SMALL_GRID = 16384  # matching grids of fewer pixels score on one thread (measured at 80 x 60)


def grid_size(hw: tuple[int, int], stride: int) -> tuple[int, int]:
    """(h, w) of the stride-``stride`` matching grid of an (H, W) image (at least 1 x 1)."""
    return max(1, round(hw[0] / stride)), max(1, round(hw[1] / stride))


def grid_matrix(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """(3, 3) map of array-index pixels of an (H, W) image to those of its (h, w) resize (pixel centres
    kept: u' = (u + 0.5) w / W - 0.5, OpenCV's ``resize`` convention)."""
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def _grid_window(window: int, stride: int) -> int:
    """The odd window on the stride grid that covers about ``window`` full-resolution pixels."""
    return max(3, 2 * int(round((window / stride - 1) / 2)) + 1)


def _grey_fixed(image: torch.Tensor, hw: tuple[int, int], scale: int) -> np.ndarray:
    """(3, H, W) image in [-0.5, 0.5] -> (h, w) uint16 luma x ``scale`` (INTER_AREA resize to the grid)."""
    rgb = ((image.detach().cpu().float() + 0.5) * 255.0).permute(1, 2, 0).numpy()
    g = np.ascontiguousarray(rgb @ np.array(LUMA, np.float32))
    if g.shape != hw:
        g = cv2.resize(g, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(g * scale), 0, 255 * scale).astype(np.uint16)


def _luma_scale(window: int) -> int:
    """Fixed-point scale of the CPU kernel's luma: a power of two up to 16 (1/16 grey level) such that
    a window sum of squared values (window^2 x (255 scale)^2) stays below 2^31."""
    s = 16
    while s > 1 and window * window * (255 * s) ** 2 >= 2**31:
        s //= 2
    return s


class _PairKernel:
    """Masked ZNCC of one reference against warped neighbours on the CPU, one (plane, neighbour) at
    a time: OpenCV integer box sums of fixed-point luma (exact), the score formula in float32 on
    arrays that stay in cache. The same statistic as :func:`masked_zncc` (window sums over the valid
    samples only), up to the fixed-point luma (1/16 grey level at the default window) and OpenCV's
    1/32-pixel bilinear weights. Not thread-safe (it reuses its buffers): one kernel per thread."""

    def __init__(self, ref: np.ndarray, window: int, min_valid: float, var_floor: float) -> None:
        self.h, self.w = h, w = ref.shape
        self.k = window
        self.r = ref  # uint16 fixed-point luma
        self.min_count = min_valid * window * window
        self.floor = float(var_floor) * (255.0 * _luma_scale(window)) ** 2  # var_floor: [-0.5, 0.5] units
        self.wp = np.zeros((h, w), np.uint16)
        self.mask = np.empty((h, w), np.uint8)
        self.u16 = np.empty((h, w), np.uint16)
        self.s32 = np.empty((h, w), np.int32)
        self.f = [np.empty((h, w), np.float32) for _ in range(9)]
        self.box: tuple[tuple[int, int], tuple[int, int]] | None = None  # of the last score_window

    def _sum(self, x: np.ndarray, dst: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(
            x, cv2.CV_32F, (self.k, self.k), dst=dst, normalize=False, borderType=cv2.BORDER_CONSTANT
        )

    def _sum_sq(self, x: np.ndarray, dst: np.ndarray) -> np.ndarray:
        # the window sums of x^2 straight from the uint16 luma: the same exact sums as a 32-bit product
        # then :meth:`_sum` (both rounded to float32 once), without the product's pass and its slower
        # 32-bit box filter (about 95 against 125 us on the 243 x 432 grid of a 0.42 MP map)
        return cv2.sqrBoxFilter(
            x, cv2.CV_32F, (self.k, self.k), dst=dst, normalize=False, borderType=cv2.BORDER_CONSTANT
        )

    def valid(self) -> np.ndarray:
        """(h, w) bool: the validity mask of the last :meth:`score_window` call on the whole grid."""
        full = np.zeros((self.h, self.w), bool)
        if self.box is not None:
            (v0, v1), (u0, u1) = self.box
            full[v0:v1, u0:u1] = self.mask.reshape(-1)[: (v1 - v0) * (u1 - u0)].reshape(v1 - v0, u1 - u0) > 0
        return full

    def score(
        self,
        nbr: np.ndarray,
        hom: np.ndarray,
        out: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Write into ``out`` (h, w) float32 the ZNCC of the reference with ``nbr`` (uint16 fixed-point luma)
        warped by ``hom`` (reference grid pixel -> neighbour grid pixel); -inf where fewer than
        ``min_valid`` of the window's samples fall inside the neighbour (in front of it). ``bounds``:
        the plane's (lo, width) rows of :func:`valid_bounds`, if computed already."""
        roi = self.score_window(nbr, hom, out, bounds)
        if roi is None:
            out.fill(-np.inf)
            return out
        (v0, v1), (u0, u1) = roi
        out[:v0], out[v1:], out[v0:v1, :u0], out[v0:v1, u1:] = -np.inf, -np.inf, -np.inf, -np.inf
        return out

    def score_window(
        self,
        nbr: np.ndarray,
        hom: np.ndarray,
        out: np.ndarray,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[tuple[int, int], tuple[int, int]] | None:
        """:meth:`score` computed and written only inside the window ``((v0, v1), (u0, u1))`` it returns:
        the box around the valid samples, widened by the window's half-size. Every score outside it is
        -inf (no valid sample within reach), so the box is all there is to compute, with the same sums
        (the masked values are 0 outside the box, as the zero border of the box filters assumes);
        ``out`` outside the box is left as it was. None: no valid sample at all.

        Hand-written because no library computes a masked ZNCC; the box follows the neighbour's
        footprint, so a neighbour that sees 80 % of the reference costs about 80 %."""
        h, w = self.h, self.w
        if bounds is None:
            lo_all, width_all = valid_bounds(np.asarray(hom)[None], (h, w), nbr.shape)
            bounds = (lo_all[0], width_all[0])
        lo, width = bounds
        rows = np.flatnonzero(width > 0)
        self.box = None
        if rows.size == 0:
            return None
        r = self.k // 2
        v0, v1 = max(0, int(rows[0]) - r), min(h, int(rows[-1]) + 1 + r)
        u0 = max(0, int(lo[rows].min()) - r)
        u1 = min(w, int((lo[rows] + width[rows]).max()) + r)
        bh, bw = v1 - v0, u1 - u0

        def buf(a: np.ndarray) -> np.ndarray:  # a contiguous (bh, bw) view of a preallocated buffer
            return a.reshape(-1)[: bh * bw].reshape(bh, bw)

        wp, mask, u16, s32 = buf(self.wp), buf(self.mask), buf(self.u16), buf(self.s32)
        sm, sr, srr, sw, sww, srw, t1, t2, t3 = (buf(f) for f in self.f)
        ref = self.r[v0:v1, u0:u1]
        # the box's pixel (u, v) is the grid's (u + u0, v + v0): the same warp, offset
        shift = np.array([[1.0, 0.0, u0], [0.0, 1.0, v0], [0.0, 0.0, 1.0]])
        cv2.warpPerspective(
            nbr, hom @ shift, (bw, bh), dst=u16, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        )
        fill_mask(lo[v0:v1] - u0, width[v0:v1], out=mask)
        self.box = (v0, v1), (u0, u1)
        wp.fill(0)
        cv2.copyTo(u16, mask, dst=wp)
        self._sum(mask, sm)
        u16.fill(0)
        rm = cv2.copyTo(ref, mask, dst=u16)  # the reference where the neighbour is valid
        self._sum(rm, sr)
        self._sum_sq(rm, srr)
        self._sum(wp, sw)
        self._sum_sq(wp, sww)
        self._sum(cv2.multiply(ref, wp, dst=s32, dtype=cv2.CV_32S), srw)
        # z = (srw sm - sr sw) / sqrt((var_r + f)(var_w + f)), the variances times sm^2
        cv2.multiply(sm, sm, dst=t3, scale=self.floor)
        cv2.subtract(cv2.multiply(srr, sm, dst=t1), cv2.multiply(sr, sr, dst=t2), dst=t1)
        cv2.add(cv2.max(t1, 0.0, dst=t1), t3, dst=t1)  # (var_r + f) sm^2
        cv2.subtract(cv2.multiply(sww, sm, dst=t2), cv2.multiply(sw, sw, dst=srr), dst=t2)
        cv2.add(cv2.max(t2, 0.0, dst=t2), t3, dst=t2)  # (var_w + f) sm^2
        cv2.sqrt(cv2.multiply(t1, t2, dst=t1), dst=t1)
        cv2.subtract(cv2.multiply(srw, sm, dst=t2), cv2.multiply(sr, sw, dst=t3), dst=t2)
        z = cv2.divide(t2, t1, dst=out[v0:v1, u0:u1])  # (OpenCV writes into the strided view)
        z[sm < self.min_count] = -np.inf
        return (v0, v1), (u0, u1)


def valid_bounds(
    homs: np.ndarray, hw: tuple[int, int], src_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The validity of :func:`valid_mask` for a stack of (P, 3, 3) homographies at once, as row
    intervals: (P, h) int32 first column and width (row v of plane p is valid at columns
    ``lo[p, v] <= u < lo[p, v] + width[p, v]``). Vectorised over the planes, so the per-row bounds
    cost a few numpy calls per neighbour instead of per plane."""
    h, w = hw
    Hn, Wn = src_hw[:2]
    H = np.asarray(homs, np.float64).reshape(-1, 3, 3)
    h0, h1, h2 = H[:, 0], H[:, 1], H[:, 2]
    eps = np.array([0.0, 0.0, 1e-9])
    rows = np.stack([h2 - eps, h0, (Wn - 1) * h2 - h0, h1, (Hn - 1) * h2 - h1], 1)  # (P, 5, 3)
    a, b, c = rows[..., 0:1], rows[..., 1:2], rows[..., 2:3]  # a u + b v + c >= 0, one row per bound
    rhs = -(b * np.arange(h, dtype=np.float64) + c)  # (P, 5, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = rhs / a
    lo = np.maximum(np.where(a > 0, q, -np.inf).max(1), 0.0)
    hi = np.minimum(np.where(a < 0, q, np.inf).min(1), w - 1.0)
    hi = np.where(((a == 0) & (rhs > 0)).any(1), -1.0, hi)
    lo_i = np.clip(np.ceil(lo), 0, w).astype(np.int32)
    width = np.clip(np.floor(hi) + 1 - lo_i, 0, w).astype(np.int32)
    return lo_i, width


def fill_mask(lo: np.ndarray, width: np.ndarray, out: np.ndarray) -> np.ndarray:
    """(h, w) uint8 1/0 from one plane's row intervals (:func:`valid_bounds`), into ``out``."""
    # u - lo < width, compared unsigned (u < lo wraps to a large value): two passes over the grid
    col = np.arange(out.shape[1], dtype=np.int32)[None] - lo[:, None]
    np.less(col.view(np.uint32), width.view(np.uint32)[:, None], out=out.view(bool))
    return out


def valid_mask(
    hom: np.ndarray, hw: tuple[int, int], src_hw: tuple[int, int], out: np.ndarray | None = None
) -> np.ndarray:
    """(h, w) uint8 1/0: the reference pixels p whose ``hom @ p`` is in front (w > 1e-9) and inside the
    (Hn, Wn) source, 0 <= x <= Wn - 1 and 0 <= y <= Hn - 1 -- :func:`sweep.warp_planes`' validity.

    In front, each bound is a linear inequality in p, so the set is a convex polygon; it is filled one
    row interval at a time (no per-pixel projection).
    """
    lo, width = valid_bounds(np.asarray(hom)[None], hw, src_hw)
    return fill_mask(lo[0], width[0], np.empty(hw, np.uint8) if out is None else out)


def _insert_top(top: list[np.ndarray], z: np.ndarray, scratch: np.ndarray | None = None) -> None:
    """Insert z into the per-pixel descending top-k lists ``top`` (in place; z is overwritten, and
    ``scratch``, an array of z's shape, too: two in-place passes per level instead of a copy)."""
    if scratch is None:
        scratch = np.empty_like(z)
    a, b = z, scratch
    for t in top[:-1]:
        np.minimum(t, a, out=b)  # the smaller of the two goes on down the list
        np.maximum(t, a, out=t)
        a, b = b, a
    np.maximum(top[-1], a, out=top[-1])


def _top_mean(top: list[np.ndarray] | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Mean of the finite entries of the top-k stack, 0 where there is none."""
    if isinstance(top, torch.Tensor):
        finite = torch.isfinite(top)
        count = finite.sum(0)
        total = torch.where(finite, top, torch.zeros_like(top)).sum(0)
        return torch.where(count > 0, total / count.clamp_min(1), torch.zeros_like(total))
    total = np.zeros_like(top[0])
    count = np.zeros_like(top[0])
    f = np.empty(top[0].shape, bool)
    for t in top:  # OpenCV's masked adds (numpy's ``where`` is about 10x slower)
        m = np.isfinite(t, out=f).view(np.uint8)
        cv2.add(total, t, dst=total, mask=m)
        cv2.add(count, 1.0, dst=count, mask=m)
    return np.divide(total, np.maximum(count, 1.0), out=total)


@dataclass
class ClassicalMatcher:
    """Windowed ZNCC with visibility masks, aggregated over neighbours by the mean of the top-k scores.

    For each neighbour and plane, ZNCC between the reference and the warped neighbour is computed
    over a ``window`` x ``window`` box using only the samples that land inside the neighbour (invisible
    samples never vote); a score needs at least ``min_valid`` of the window valid. Per pixel and plane,
    the best ``k = N - 1`` (at least 1, at most ``top_k``) neighbour scores are averaged -- a rule that
    does not depend on the order of the neighbours and tolerates occlusion in one of them. A plane no
    neighbour can vote on gets the neutral score 0. Scores become a distribution by
    ``log_softmax(score / temperature)``.

    The scores are computed on a grid ``stride`` times coarser than the sweep (luma averaged over
    stride x stride pixels, the window scaled to cover the same ``window`` full-resolution pixels):
    :meth:`grid_log_probs` returns them there, for the guided aggregation to upsample edge-aware
    (:func:`mvs.refine.aggregate.guided_filter_cost`); calling the matcher upsamples them bilinearly
    to the sweep's (D, H, W). On the CPU (``backend="auto"`` or ``"opencv"``) each (plane, neighbour)
    is an OpenCV warp of the 8-bit luma plus integer box sums, spread over two threads; ``"torch"``
    (and any CUDA sweep) runs :func:`masked_zncc` on batches of planes on the sweep's device.
    """

    window: int = 15
    temperature: float = 0.1
    top_k: int = 4
    min_valid: float = 0.5
    var_floor: float = 1e-4
    chunk: int = 10
    stride: int = MATCH_STRIDE
    backend: str = "auto"
    threads: int = 0  # CPU threads of the OpenCV kernel (0: torch's thread count, as a Ray task sets it)
    name: str = "classical"
    #: the plane count when ``--num-disparities`` is not given: with 64 the ZNCC evidence is much worse
    #: (multi-view ScanNet abs_rel 0.235 -> 0.337; docs/benchmarks.md "Planes and map size with the network")
    default_planes: int = 100

    def zncc(self, ref: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """ref (1, 1, H, W), warped (P, 1, H, W), valid (P, 1, H, W) -> (P, H, W), NaN where not scored."""
        return masked_zncc(ref, warped, valid, self.window, self.min_valid, self.var_floor)

    def _k(self, n: int) -> int:
        # all but the worst neighbour, at most top_k (one at N = 1, 2); was ceil(N / 2), which at N = 4
        # averaged the best two: docs/experiments.md "How many neighbours the score averages"
        return max(1, min(self.top_k, n - 1))

    def _use_opencv(self, sweep: PlaneSweep) -> bool:
        if self.backend not in ("auto", "opencv", "torch"):
            raise InputError(f"unknown classical backend {self.backend!r}; choose auto, opencv or torch")
        if sweep.stored is not None or self.backend == "torch":
            return False
        return sweep.ref_image.device.type == "cpu"

    @torch.no_grad()
    def grid_scores(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, h, w) aggregated ZNCC scores on the stride grid (:func:`grid_size` of the sweep)."""
        return self._grid(sweep, False)[0]

    @torch.no_grad()
    def grid_evidence(self, sweep: PlaneSweep) -> tuple[torch.Tensor, torch.Tensor]:
        """(scores, visible), both (D, h, w) on the stride grid: :meth:`grid_scores` and the share of the
        N neighbours that see the pixel at each plane (enough of the window inside the neighbour to be
        scored). Where no neighbour sees a plane its score is the neutral 0, which alone cannot tell
        "unobserved" from "no match"; the visibility can (the residual network's input)."""
        scores, visible, _ = self.grid_stats(sweep, mean=False)
        return scores, visible

    @torch.no_grad()
    def grid_stats(
        self, sweep: PlaneSweep, mean: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(scores, visible, mean), each (D, h, w) on the stride grid: :meth:`grid_evidence` and, with
        ``mean``, the mean score over *every* neighbour that sees the pixel at that plane (0 where none
        does; else None). Next to the top-k mean it tells whether the neighbours agree: at N = 2 the
        top-k is the better one alone, and a spurious match in either neighbour looks like a true one."""
        scores, extra = self.grid_stats_stacked(sweep, mean)
        return scores, extra[0], extra[1] if mean else None

    @torch.no_grad()
    def grid_stats_stacked(self, sweep: PlaneSweep, mean: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`grid_stats` as (scores, extra): extra (E, D, h, w) holds the visible share and, with
        ``mean``, the mean score (E = 2), in one buffer (the residual network's input as it takes it;
        no copy to stack them)."""
        scores, extra = self._grid(sweep, True, mean)
        assert extra is not None
        return scores, extra

    def _grid(
        self, sweep: PlaneSweep, visibility: bool, mean: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(scores, None or the (E, D, h, w) stack of the visible share and, with ``mean``, the mean over
        the seeing neighbours); ``mean`` needs ``visibility`` (the mean divides by the share's count)."""
        assert visibility or not mean
        if sweep.num_neighbors == 0:
            raise InputError("the classical matcher needs at least one neighbour view")
        if self._use_opencv(sweep):
            s, extra = self._scores_opencv(sweep, visibility, mean)
            return torch.from_numpy(s), None if extra is None else torch.from_numpy(extra)
        s, v, m = self._scores_torch(sweep, visibility, mean)
        return s, None if v is None else torch.stack([v] if m is None else [v, m])

    def _scores_opencv(
        self, sweep: PlaneSweep, visibility: bool = False, mean: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        D, N = sweep.num_planes, sweep.num_neighbors
        hw = grid_size(sweep.hw, self.stride)
        win = _grid_window(self.window, self.stride) if self.stride > 1 else self.window
        q = _luma_scale(win)
        ref = _grey_fixed(sweep.ref_image, hw, q)
        local = threading.local()
        Sr = grid_matrix(sweep.hw, hw)
        nbrs, homs = [], []
        for n in range(N):
            nhw = tuple(int(s) for s in sweep.nbr_images[n].shape[-2:])
            ghw = grid_size(nhw, self.stride)
            nbrs.append(_grey_fixed(sweep.nbr_images[n], ghw, q))
            Sn = grid_matrix(nhw, ghw)
            homs.append(Sn[None] @ sweep.homographies[n].double().numpy() @ np.linalg.inv(Sr)[None])
        bounds = [valid_bounds(homs[n], hw, nbrs[n].shape) for n in range(N)]
        k = self._k(N)
        out = np.empty((D, *hw), np.float32)
        extra = np.zeros((1 + mean, D, *hw), np.float32) if visibility else None
        vis = None if extra is None else extra[0]
        avg = None if extra is None or not mean else extra[1]

        def planes(d: int) -> None:
            if not hasattr(local, "kern"):
                local.kern = _PairKernel(ref, win, self.min_valid, self.var_floor)
                local.z = np.empty(hw, np.float32)
                local.scratch = np.empty(hw, np.float32)
                local.top = [np.empty(hw, np.float32) for _ in range(k)]
                local.finite = np.empty(hw, bool)
            for t in local.top:
                t.fill(-np.inf)
            for n in range(N):
                plane = (bounds[n][0][d], bounds[n][1][d])
                box = local.kern.score_window(nbrs[n], homs[n][d], local.z, plane)
                if box is None:  # no neighbour sample: -inf everywhere, which changes nothing below
                    continue
                b = np.s_[box[0][0] : box[0][1], box[1][0] : box[1][1]]  # outside it, z is -inf: no change
                z = local.z[b]
                if vis is not None:  # before _insert_top overwrites z
                    seen = np.isfinite(z, out=local.finite[b]).view(np.uint8)
                    # OpenCV's masked adds: a tenth of the time of numpy's ``where`` (14 against 260 us)
                    cv2.add(vis[d][b], 1.0 / N, dst=vis[d][b], mask=seen)
                    if avg is not None:
                        cv2.add(avg[d][b], z, dst=avg[d][b], mask=seen)
                _insert_top([t[b] for t in local.top], z, local.scratch[b])
            out[d] = _top_mean(local.top)
            if avg is not None and vis is not None:  # the sum over the seeing neighbours / their count
                np.divide(avg[d], np.maximum(np.rint(vis[d] * N), 1.0), out=avg[d])

        threads = max(1, min(self.threads or torch.get_num_threads(), D))
        if not self.threads and hw[0] * hw[1] < SMALL_GRID:
            threads = 1  # tiny planes: the pool costs more than it gains (160x120: 0.33 vs 0.37-0.45 s)
        if threads == 1:
            for d in range(D):
                planes(d)
        else:
            with ThreadPoolExecutor(threads) as pool:  # OpenCV and numpy release the GIL
                list(pool.map(planes, range(D)))
        return out, extra

    def _scores_torch(
        self, sweep: PlaneSweep, visibility: bool = False, mean: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        D = sweep.num_planes
        H, W = sweep.hw
        N = sweep.num_neighbors
        dev = sweep.ref_image.device
        s = self.stride
        hw = grid_size((H, W), s)
        win = _grid_window(self.window, s) if s > 1 else self.window
        ref = _grid_luma(luma(sweep.ref_image[None]), hw)
        k = self._k(N)
        top = torch.full((k, D, *hw), float("-inf"), device=dev)
        vis = torch.zeros((D, *hw), device=dev) if visibility else None
        total = torch.zeros((D, *hw), device=dev) if mean else None
        for n in range(N):
            if sweep.stored is None and s > 1:
                img = sweep.nbr_images[n]
                nhw = tuple(int(x) for x in img.shape[-2:])
                ghw = grid_size(nhw, s)
                nl = _grid_luma(luma(img[None]), ghw)[0]
                Sn = torch.from_numpy(grid_matrix(nhw, ghw))
                Sr_inv = torch.from_numpy(np.linalg.inv(grid_matrix((H, W), hw)))
                hom = Sn[None] @ sweep.homographies[n].double().cpu() @ Sr_inv[None]
            for p0 in range(0, D, self.chunk):
                sl = slice(p0, min(D, p0 + self.chunk))
                if sweep.stored is None and s > 1:
                    wl, valid = warp_planes(nl, hom[sl], hw)
                else:
                    warped, valid = sweep.warp(n, sl)
                    wl = luma(warped)
                    if s > 1:  # a stored volume: average the valid samples onto the grid
                        wl, valid = _grid_masked(wl, valid, hw)
                z = masked_zncc(ref, wl, valid, win, self.min_valid, self.var_floor)
                z = torch.nan_to_num(z, nan=float("-inf"))
                if vis is not None:
                    seen = torch.isfinite(z)
                    vis[sl] += seen.float() / N
                    if total is not None:
                        total[sl] += torch.where(seen, z, torch.zeros_like(z))
                for j in range(k):  # insert into the sorted top-k (cheaper than topk for small k)
                    hi = torch.maximum(top[j, sl], z)
                    z = torch.minimum(top[j, sl], z)
                    top[j, sl] = hi
        avg = None
        if total is not None and vis is not None:
            avg = total / (vis * N).round().clamp_min(1.0)
        return _top_mean(top), vis, avg

    def grid_log_probs(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, h, w) log-probabilities on the stride grid."""
        return torch.log_softmax(self.grid_scores(sweep) / self.temperature, dim=0)

    def scores(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, H, W) aggregated ZNCC scores at the sweep resolution (bilinear from the grid)."""
        return upsample_planes(self.grid_scores(sweep), sweep.hw)

    def __call__(self, sweep: PlaneSweep) -> torch.Tensor:
        return torch.log_softmax(self.scores(sweep) / self.temperature, dim=0)


def _grid_luma(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """(M, 1, H, W) -> (M, 1, h, w) area-averaged (the INTER_AREA resize of the OpenCV path)."""
    if tuple(x.shape[-2:]) == hw:
        return x
    return F.interpolate(x, size=hw, mode="area")


def _grid_masked(
    x: torch.Tensor, valid: torch.Tensor, hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-average valid samples onto the grid; a grid pixel is valid if all its samples are."""
    m = valid.to(x.dtype)
    mm = _grid_luma(m, hw)
    v = mm > 0.999
    return torch.where(v, _grid_luma(x * m, hw) / mm.clamp_min(1e-6), torch.zeros_like(mm)), v


def upsample_planes(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """(D, h, w) -> (D, H, W) bilinear, pixel centres kept (OpenCV ``resize`` / ``align_corners=False``)."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    if x.device.type == "cpu" and x.dtype == torch.float32:
        a = x.contiguous().numpy()
        out = np.empty((a.shape[0], *hw), np.float32)
        for d in range(a.shape[0]):
            cv2.resize(a[d], (hw[1], hw[0]), dst=out[d], interpolation=cv2.INTER_LINEAR)
        return torch.from_numpy(out)
    return F.interpolate(x[None], size=hw, mode="bilinear", align_corners=False)[0]
