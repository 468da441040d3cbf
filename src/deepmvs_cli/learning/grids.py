"""Feature-grid geometry shared by the networks: stride and crop matrices for homographies, resampling between
grids and the windowed ZNCC on the feature grid."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ..mvs.matchers.classical import luma, masked_zncc
from ..mvs.sweep import warp_stack


# --- geometry helpers ------------------------------------------------------------------------------
def stride_matrix(stride: float, dtype: torch.dtype = torch.float64, device: Any = None) -> Tensor:
    """(3, 3) S mapping a full-resolution pixel to the stride-``s`` grid: u' = (u + 0.5) / s - 0.5.

    A homography H (reference pixel -> neighbour pixel) becomes ``S @ H @ S^-1`` on that grid.
    """
    s = float(stride)
    o = 0.5 / s - 0.5
    return torch.tensor([[1 / s, 0.0, o], [0.0, 1 / s, o], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def translation_matrix(
    dx: float, dy: float, dtype: torch.dtype = torch.float64, device: Any = None
) -> Tensor:
    """(3, 3) pixel translation (u, v) -> (u + dx, v + dy); ``H @ T(x0, y0)`` is H for a crop at (x0, y0)."""
    return torch.tensor([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def crop_neighbors(
    nbrs: Tensor, homographies: Tensor, ref_hw: tuple[int, int], margin: int = 16, align: int = 4
) -> tuple[Tensor, Tensor, Tensor]:
    """Crop each neighbour to the region the reference (crop) can warp from, over all planes (training aid).

    The lite network extracts features from the whole neighbour images it is given; for a small training
    patch most of a full neighbour image is never sampled, so cropping makes a step several times cheaper
    without changing what is sampled (up to the zero padding of the feature CNN more than ``margin``
    pixels beyond the sampled region).

    Args:
        nbrs: (B, N, 3, Hn, Wn) neighbour images.
        homographies: (B, N, D, 3, 3) reference(-crop) pixel -> neighbour pixel (array-index).
        ref_hw: (h, w) of the reference (crop) the homographies start from.
        margin: pixels added around the bounding box of the warped reference corners.
        align: crop offsets and sizes are multiples of this (4 keeps the lite's 1/4 grid aligned).
    Returns:
        (crops (B, N, 3, hc, wc), homographies mapping to crop pixels (B, N, D, 3, 3) = T(-x0, -y0) @ H,
        offsets (B, N, 2) = (x0, y0) of each crop). One size for the batch (the largest box); a plane
        that puts a corner behind the neighbour makes its box the whole image.
    """
    B, N, _, Hn, Wn = nbrs.shape
    h, w = ref_hw
    corners = torch.tensor(
        [[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], dtype=torch.float64, device=nbrs.device
    ).T
    q = homographies.to(torch.float64) @ corners  # (B, N, D, 3, 4)
    z = q[..., 2, :]
    behind = (z <= 1e-9).flatten(2).any(-1)  # (B, N)
    zs = torch.where(z > 1e-9, z, torch.ones_like(z))
    x, y = (q[..., 0, :] / zs).flatten(2), (q[..., 1, :] / zs).flatten(2)
    big = 1e9
    x0 = torch.where(behind, -big, x.clamp(-big, big).amin(-1)) - margin
    x1 = torch.where(behind, big, x.clamp(-big, big).amax(-1)) + margin
    y0 = torch.where(behind, -big, y.clamp(-big, big).amin(-1)) - margin
    y1 = torch.where(behind, big, y.clamp(-big, big).amax(-1)) + margin
    x0 = x0.clamp(0, Wn - 1).floor()
    y0 = y0.clamp(0, Hn - 1).floor()
    x1 = x1.clamp(0, Wn - 1).ceil()
    y1 = y1.clamp(0, Hn - 1).ceil()
    x0, y0 = (x0 // align) * align, (y0 // align) * align

    def size(lo: Tensor, hi: Tensor, full: int) -> int:
        s = int((hi - lo + 1).max().item())
        s = -(-s // align) * align
        return min(max(s, align), full)

    wc, hc = size(x0, x1, Wn), size(y0, y1, Hn)
    x0 = torch.minimum(x0, torch.full_like(x0, Wn - wc)).long()
    y0 = torch.minimum(y0, torch.full_like(y0, Hn - hc)).long()
    crops = nbrs.new_empty(B, N, nbrs.shape[2], hc, wc)
    for b in range(B):
        for n in range(N):
            xb, yb = int(x0[b, n]), int(y0[b, n])
            crops[b, n] = nbrs[b, n, :, yb : yb + hc, xb : xb + wc]
    T = torch.eye(3, dtype=homographies.dtype, device=homographies.device).repeat(B, N, 1, 1)
    T[..., 0, 2] = -x0.to(homographies.dtype)
    T[..., 1, 2] = -y0.to(homographies.dtype)
    return crops, T[:, :, None] @ homographies, torch.stack([x0, y0], dim=-1)


def upsample_to(x: Tensor, stride: int, out_hw: tuple[int, int]) -> Tensor:
    """Bilinear resampling of a stride-``s`` map (B, C, h', w') to full resolution (B, C, H, W).

    Exact pixel-centre mapping u' = (u + 0.5) / s - 0.5 (border values are extended), for any H, W.
    """
    H, W = out_hw
    hs, ws = x.shape[-2:]
    dev, dt = x.device, x.dtype
    uf = (torch.arange(W, device=dev, dtype=dt) + 0.5) / stride - 0.5
    vf = (torch.arange(H, device=dev, dtype=dt) + 0.5) / stride - 0.5
    gx = (2.0 * uf + 1.0) / ws - 1.0  # align_corners=False normalisation of feature pixel uf
    gy = (2.0 * vf + 1.0) / hs - 1.0
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)
    grid = grid[None].expand(x.shape[0], -1, -1, -1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def regrid(x: Tensor, out_hw: tuple[int, int], scale: float, offset: float) -> Tensor:
    """Bilinear samples of (M, C, h, w) at index positions ``scale * j + offset`` (both axes, border
    values extended) -> (M, C, *out_hw). Aligns feature grids whose pixel centres differ."""
    H, W = out_hw
    h, w = x.shape[-2:]
    dev, dt = x.device, x.dtype
    px = torch.arange(W, device=dev, dtype=dt) * scale + offset
    py = torch.arange(H, device=dev, dtype=dt) * scale + offset
    gx = 2.0 * px / max(w - 1, 1) - 1.0
    gy = 2.0 * py / max(h - 1, 1) - 1.0
    grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)
    grid = grid[None].expand(x.shape[0], -1, -1, -1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=True)


def luma_grid(images: Tensor, stride: int) -> Tensor:
    """(M, 3, h, w) RGB -> (M, 1, h // s, w // s) luma, s x s means (pixel j centred on input
    s j + (s - 1) / 2, the :func:`stride_matrix` grid)."""
    return F.avg_pool2d(luma(images), stride)


def plane_zncc(
    ref: Tensor, nbr: Tensor, hom: Tensor, window: int, min_valid: float = 0.5, var_floor: float = 1e-4
) -> Tensor:
    """Windowed ZNCC of the reference with each warped neighbour, the classical matcher's score
    (:class:`mvs.matchers.classical.ClassicalMatcher`: only samples inside the neighbour count, a score
    needs ``min_valid`` of the window valid).

    Args:
        ref: (M, 1, h, w) reference luma; nbr: (M, 1, Hn, Wn) neighbour luma (same grid convention);
        hom: (M, P, 3, 3) reference pixel -> neighbour pixel on these grids.
    Returns:
        (M, 1, P, h, w) scores in [-1, 1], 0 where not scored. Not differentiated (fixed evidence).
    """
    with torch.no_grad():
        M, P = hom.shape[:2]
        h, w = ref.shape[-2:]
        warped, valid = warp_stack(nbr, hom, (h, w))  # (M, 1, P, h, w)
        wv = warped.transpose(1, 2).reshape(M * P, 1, h, w)
        m = valid.transpose(1, 2).reshape(M * P, 1, h, w)
        r = ref[:, None].expand(M, P, 1, h, w).reshape(M * P, 1, h, w)
        z = masked_zncc(r, wv, m, window, min_valid, var_floor)
        z = torch.nan_to_num(z.clamp(-1, 1), nan=0.0)
        return z.reshape(M, P, h, w)[:, None]


def quarter_grid(z: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """(M, 1, P, h2, w2) half-resolution maps -> (M, 1, P, *out_hw) 2x2 means on the 1/4 grid."""
    M, _, P, h2, w2 = z.shape
    q = F.avg_pool2d(z.reshape(M * P, 1, h2, w2), 2)
    H, W = out_hw
    q = q[..., :H, :W]
    if q.shape[-2:] != (H, W):
        q = F.pad(q, (0, W - q.shape[-1], 0, H - q.shape[-2]))
    return q.reshape(M, 1, P, H, W)
