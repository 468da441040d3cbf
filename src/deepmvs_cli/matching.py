"""The matcher slot: plane-sweep volume -> per-pixel log-probabilities over the D planes.

A matcher is any callable ``matcher(sweep) -> (D, H, W) log-probabilities`` (float32 tensor) that
treats its neighbours as an unordered set. ``classical`` (here) is a photometric ZNCC matcher; the
DeepMVS network plugs into the same slot (``get_matcher("deepmvs", ...)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .errors import InputError
from .sweep import PlaneSweep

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


@dataclass
class ClassicalMatcher:
    """Windowed ZNCC with visibility masks, aggregated over neighbours by the mean of the top-k scores.

    For each neighbour and plane, ZNCC between the reference and the warped neighbour is computed
    over a ``window`` x ``window`` box using only the samples that land inside the neighbour (invisible
    samples never vote); a score needs at least ``min_valid`` of the window valid. Per pixel and plane,
    the best ``k = ceil(N / 2)`` (at most ``top_k``) neighbour scores are averaged -- a rule that does
    not depend on the order of the neighbours and tolerates occlusion in the others. A plane no
    neighbour can vote on gets the neutral score 0. Scores become a distribution by
    ``log_softmax(score / temperature)``.
    """

    window: int = 15
    temperature: float = 0.1
    top_k: int = 4
    min_valid: float = 0.5
    var_floor: float = 1e-4
    chunk: int = 10
    name: str = "classical"

    def zncc(self, ref: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """ref (1, 1, H, W), warped (P, 1, H, W), valid (P, 1, H, W) -> (P, H, W), NaN where not scored."""
        return masked_zncc(ref, warped, valid, self.window, self.min_valid, self.var_floor)

    @torch.no_grad()
    def scores(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, H, W) aggregated ZNCC scores."""
        D = sweep.num_planes
        H, W = sweep.hw
        N = sweep.num_neighbors
        if N == 0:
            raise InputError("the classical matcher needs at least one neighbour view")
        dev = sweep.ref_image.device
        ref = luma(sweep.ref_image[None])
        k = max(1, min(self.top_k, (N + 1) // 2))
        top = torch.full((k, D, H, W), float("-inf"), device=dev)
        for n in range(N):
            for p0 in range(0, D, self.chunk):
                sl = slice(p0, min(D, p0 + self.chunk))
                warped, valid = sweep.warp(n, sl)
                z = self.zncc(ref, luma(warped), valid)
                z = torch.nan_to_num(z, nan=float("-inf"))
                for j in range(k):  # insert into the sorted top-k (cheaper than topk for small k)
                    hi = torch.maximum(top[j, sl], z)
                    z = torch.minimum(top[j, sl], z)
                    top[j, sl] = hi
        finite = torch.isfinite(top)
        count = finite.sum(0)
        total = torch.where(finite, top, torch.zeros_like(top)).sum(0)
        return torch.where(count > 0, total / count.clamp_min(1), torch.zeros_like(total))

    def __call__(self, sweep: PlaneSweep) -> torch.Tensor:
        return torch.log_softmax(self.scores(sweep) / self.temperature, dim=0)


METHODS = ("classical", "deepmvs")


def get_matcher(method: str, **options: object) -> Matcher:
    """Look up a matcher by name. Unknown names raise :class:`InputError` listing the known ones."""
    if method == "classical":
        return ClassicalMatcher(**options)  # type: ignore[arg-type]
    if method == "deepmvs":  # lazy: the network code is only imported when asked for
        from .deep_matcher import DeepMVSMatcher

        return DeepMVSMatcher(**options)  # type: ignore[arg-type]
    raise InputError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
