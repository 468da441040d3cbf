"""The ``residual`` network: a learned correction on top of the classical matcher's own evidence.

logits = classical logits + correction, on the classical matcher's stride-2 grid
(:meth:`mvs.matchers.classical.ClassicalMatcher.grid_scores` / temperature, exactly what ``--method
classical`` feeds the guided aggregation and the CRF). The correction's last convolution starts at
zero, so an untrained model gives ``--method classical``'s maps bit for bit; every trained step can
only add to the classical pipeline.

The correction treats all planes alike: 3D convolutions over plane x height x width (weights shared
along the plane axis, as MVSNet / DPSNet regularise cost volumes), never a layer with per-plane-index
weights, so a plane index carries no depth prior and any plane count D works; with ``res_plane_pad``
"replicate" the plane axis is padded with copies of the end planes, so the range's ends look like its
interior too (zero padding let a trained correction tell them apart and learn a prior there). Its
inputs per voxel of a coarse grid (the matching grid average-pooled by ``res_pool``): the aggregated
ZNCC score, the classical log-probability (how peaked the evidence is there), an indicator of plane 0
(disparity 0 is infinity whatever the range: the sky), with ``res_visibility`` the share of the
neighbours that see the pixel at that plane (:meth:`ClassicalMatcher.grid_evidence`: where none does
the score is a neutral 0 that means "unobserved", not "no match"; most gross errors on real sets fall
where the true depth is outside the neighbours' view), and ImageNet MobileNetV2 features of the
reference broadcast along the planes (what the pixel shows: sky, wall, thin pole); with ``res_mean``
the mean score over every neighbour that sees the voxel (beside the top-k mean: do the neighbours
agree?); with ``res_seen_mass`` the classical posterior's mass on the planes some neighbour sees
(per pooled pixel, from the pooled scores and visible shares, along every plane), which also scales
the correction through a learned gate that starts open. The neighbours enter only through these
symmetric statistics, so the network is order invariant and takes any N >= 1.
Pixel convention: array-index pixel centres (see :mod:`deepmvs_cli.mvs.sweep`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..mvs.matchers.classical import ClassicalMatcher
from ..mvs.sweep import PlaneSweep
from .backbones import MobileNetV2Stem

#: The classical matcher exactly as ``--method classical`` builds it with its defaults (stateless
#: between calls: its thread-local buffers live inside ``grid_scores``).
CLASSICAL = ClassicalMatcher()


def reference_rgb(ref: Tensor) -> np.ndarray:
    """(3, H, W) reference in [-0.5, 0.5] -> (H, W, 3) contiguous uint8 (the CRF guide)."""
    rgb = ((ref.detach().float().cpu().permute(1, 2, 0).numpy() + 0.5) * 255.0).clip(0, 255)
    return np.ascontiguousarray(rgb.astype(np.uint8))


class PlaneConv3d(nn.Conv3d):
    """A 3 x 3 x 3 Conv3d (padding 1) whose padding along the plane axis is ``plane_pad``: "zeros" (as
    ``nn.Conv3d``) or "replicate" (the first and last planes repeated). Zero planes beyond the range
    let a stack of these layers tell how far a voxel is from either end of the range, and the trained
    correction learned a prior there (with flat evidence 6-17 lower at planes 0-10, 2-5 higher at the
    last; docs/experiments.md "Where the gross errors are"): with "replicate" the ends look like the
    interior. Height and width are zero-padded either way. The same parameters as ``nn.Conv3d``."""

    def __init__(self, cin: int, cout: int, stride: int = 1, plane_pad: str = "zeros") -> None:
        if plane_pad not in ("zeros", "replicate"):
            raise ValueError(f"res_plane_pad must be 'zeros' or 'replicate', not {plane_pad!r}")
        super().__init__(cin, cout, 3, stride, 1)
        self.plane_pad = plane_pad

    def forward(self, x: Tensor) -> Tensor:
        if self.plane_pad == "zeros":
            return super().forward(x)
        # the end planes repeated by a concatenation: the same volume as F.pad(mode="replicate"), 8x
        # faster on a channels-last volume (0.35 against 2.6 ms at 16 x 64 x 73 x 40), layout kept
        x = torch.cat([x[:, :, :1], x, x[:, :, -1:]], dim=2)
        return F.conv3d(x, self.weight, self.bias, self.stride, (0, 1, 1))


def _conv3(cin: int, cout: int, stride: int = 1, plane_pad: str = "zeros") -> nn.Sequential:
    # no normalisation layer: statistics over the volume would couple every plane and pixel to the
    # image's size and borders (training crops vs whole images at inference)
    return nn.Sequential(PlaneConv3d(cin, cout, stride, plane_pad), nn.ReLU(True))


class ResidualNet(nn.Module):
    """See the module docstring. ``forward(ref, nbrs, homographies)`` (training batches) returns
    (B, D, H, W) logits at the reference resolution (bilinear from the grid); inference uses
    :meth:`grid_logits` on the classical grid scores of a :class:`PlaneSweep`."""

    def __init__(self, config: Any) -> None:
        super().__init__()
        self.config = config
        c = int(config.res_channels)
        self.mobilenet = MobileNetV2Stem()
        # the reference context enters every plane alike, as a per-pixel bias of the first 3D layer
        self.context = nn.Sequential(nn.Conv2d(24 + 32, c, 1), nn.ReLU(True), nn.Conv2d(c, c, 1))
        pad = str(getattr(config, "res_plane_pad", "zeros"))
        self.inp = PlaneConv3d(self.num_inputs, c, plane_pad=pad)
        self.enc1 = _conv3(c, c, plane_pad=pad)
        self.down = _conv3(c, 2 * c, stride=2, plane_pad=pad)
        self.enc2 = nn.Sequential(_conv3(2 * c, 2 * c, plane_pad=pad), _conv3(2 * c, 2 * c, plane_pad=pad))
        self.up = nn.Conv3d(2 * c, c, 1)  # at the coarse level, then trilinear up and added to the skip
        self.dec = _conv3(c, c, plane_pad=pad)
        self.out = PlaneConv3d(c, 1, plane_pad=pad)
        if self.uses_seen_mass:  # registered last: its parameter follows every older one
            self.seen_gate = SeenGate()
        self.reset_parameters()

    @property
    def num_inputs(self) -> int:
        """Input channels per voxel: score, log-probability, plane-0 indicator (+ visible share, + the
        mean over the seeing neighbours)."""
        return 3 + self.num_extra + int(self.uses_seen_mass)

    @property
    def uses_seen_mass(self) -> bool:
        return bool(self.config.res_seen_mass)

    @property
    def uses_visibility(self) -> bool:
        return bool(self.config.res_visibility)

    @property
    def uses_mean(self) -> bool:
        return bool(self.config.res_mean)

    @property
    def num_extra(self) -> int:
        """Evidence channels beside the scores (:meth:`sweep_evidence`): visible share, mean score (the
        config checks that the mean comes with the share)."""
        return int(self.uses_visibility) + int(self.uses_mean)

    @property
    def classical_temperature(self) -> float:
        return CLASSICAL.temperature

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d)) and m is not self.out:
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        self.mobilenet.reset_parameters()
        nn.init.zeros_(self.out.weight)  # the untrained correction is exactly zero: classical maps
        nn.init.zeros_(self.out.bias)
        if self.uses_seen_mass:
            nn.init.zeros_(self.seen_gate.raw)

    # -- the classical evidence (never differentiated) --------------------------------------------------
    @torch.no_grad()
    def evidence(self, ref: Tensor, nbrs: Tensor, homographies: Tensor) -> tuple[Tensor, Tensor | None]:
        """(B, 3, H, W), (B, N, 3, Hn, Wn), (B, N, D, 3, 3) -> (B, D, h, w) classical grid scores and
        the (B, E, D, h, w) extra evidence of :meth:`sweep_evidence` (None without ``res_visibility``);
        cropping the neighbours does not pay here: the per-plane warps and box sums dominate."""
        got = [
            self.sweep_evidence(sweep_from_batch(ref[b], nbrs[b], homographies[b]))
            for b in range(ref.shape[0])
        ]
        scores = torch.stack([s.to(ref.device) for s, _ in got])
        extra = torch.stack([e.to(ref.device) for _, e in got]) if self.uses_visibility else None
        return scores, extra

    def sweep_evidence(self, sweep: PlaneSweep) -> tuple[Tensor, Tensor | None]:
        """The classical evidence of one sweep this network takes: (D, h, w) grid scores and the
        (E, D, h, w) extra channels (:attr:`num_extra`): with ``res_visibility`` the visible share, with
        ``res_mean`` too the mean score over the seeing neighbours (None when E = 0)."""
        if not self.uses_visibility:
            return CLASSICAL.grid_scores(sweep), None
        return CLASSICAL.grid_stats_stacked(sweep, mean=self.uses_mean)

    # -- the correction ----------------------------------------------------------------------------------
    def correction(self, ref: Tensor, scores: Tensor, extra: Tensor | None = None) -> Tensor:
        """(B, 3, H, W) reference, (B, D, h, w) classical grid scores [and the (B, E, D, h, w) extra
        evidence of :meth:`evidence`] -> (B, D, h, w) correction."""
        return self._upsampled(self.pooled_correction(ref, scores, extra), scores.shape[-2:])

    @staticmethod
    def _upsampled(corr: Tensor, hw: tuple[int, int] | torch.Size) -> Tensor:
        if tuple(corr.shape[-2:]) == tuple(hw):
            return corr
        return F.interpolate(corr, size=tuple(hw), mode="bilinear", align_corners=False)

    def pooled_correction(
        self, ref: Tensor, scores: Tensor, extra: Tensor | None = None, logits: Tensor | None = None
    ) -> Tensor:
        """:meth:`correction` on its own pooled grid (``res_pool`` x coarser), before the bilinear
        upsampling to the scores' grid. ``logits``: ``scores / temperature`` if computed already."""
        B, D, h, w = scores.shape
        got = 0 if extra is None else int(extra.shape[1])
        if got < self.num_extra:
            raise ValueError(
                f"this residual network takes {self.num_extra} evidence channel(s) beside the scores "
                f"(visible share{', mean score' if self.uses_mean else ''}: ClassicalMatcher.grid_stats), "
                f"got {got}"
            )
        p = int(self.config.res_pool)
        hc, wc = max(1, -(-h // p)), max(1, -(-w // p))
        s = F.adaptive_avg_pool2d(scores, (hc, wc))
        # the pooled classical log-posterior, pool(max(log_softmax(scores / T), -30)) / 10, as
        # (pool(scores) / T - pool(logsumexp)) / 10: the pooling is linear and the floor never binds
        # (ZNCC scores lie in [-1, 1], so log_softmax >= -2 / T - log D = -24.9 at D = 128), and no
        # full-grid log-posterior volume is written
        if logits is None:
            logits = scores / CLASSICAL.temperature
        lse = torch.logsumexp(logits, dim=1, keepdim=True)
        q = (s / CLASSICAL.temperature - F.adaptive_avg_pool2d(lse, (hc, wc))) / 10.0
        inf = torch.zeros_like(s)
        inf[:, 0] = 1.0  # plane 0 is disparity 0 (infinity) for any range
        f4, f8 = self.mobilenet(ref)
        feat = torch.cat(
            [
                F.interpolate(f4, size=(hc, wc), mode="bilinear", align_corners=False),
                F.interpolate(f8, size=(hc, wc), mode="bilinear", align_corners=False),
            ],
            dim=1,
        )
        ctx = self.context(feat)  # (B, c, hc, wc)
        chans = [s, q, inf]
        if extra is not None:
            chans += [F.adaptive_avg_pool2d(extra[:, e], (hc, wc)) for e in range(self.num_extra)]
        mass = None
        if self.uses_seen_mass:  # on the pooled grid: the posterior of the pooled scores (a full-grid
            # softmax over every plane cost 0.2 s a view on one core, the pooled one 1 %)
            mass = seen_mass(torch.log_softmax(s / CLASSICAL.temperature, dim=1), chans[3])  # (B, hc, wc)
            chans.append(mass[:, None].expand(-1, D, -1, -1))
        x = torch.relu(conv3d_by_planes(self.inp, torch.stack(chans, dim=1)) + ctx[:, :, None])
        # channels-last 3D convolutions: about 2x faster on CPU (oneDNN), the same arithmetic
        x1 = self.enc1(x.contiguous(memory_format=torch.channels_last_3d))
        x2 = self.enc2(self.down(x1))
        u = F.interpolate(self.up(x2), size=x1.shape[-3:], mode="trilinear", align_corners=False)
        y = self.dec(x1 + u)
        corr = self.out(y)[:, 0].contiguous()  # (B, D, hc, wc)
        if mass is not None:
            corr = self.seen_gate(corr, mass)
        if self.training:  # the pooled correction, for the training loss's ``correction_l2`` penalty
            self.last_correction = corr
        return corr

    def grid_logits(self, ref: Tensor, scores: Tensor, extra: Tensor | None = None) -> Tensor:
        """Classical logits (scores / temperature) + the correction, (B, D, h, w); in eval mode the
        correction times ``res_correction_scale`` and, with ``res_dark_hi`` > 0, times
        :func:`dark_gate` (the calibrations; training always runs without them)."""
        # the classical logits exactly as the classical matcher's (an untrained correction gives its
        # maps bit for bit), the correction added in place (no third full-grid volume)
        logits = scores / CLASSICAL.temperature
        corr = self.pooled_correction(ref, scores, extra, logits)
        if not self.training:  # the calibrations, on the pooled grid (the upsampling is linear)
            scale = float(self.config.res_correction_scale)
            if scale != 1.0:
                corr = corr * scale
            lo, hi = self.config.res_dark_lo, self.config.res_dark_hi
            if hi > 0.0:
                corr = corr * dark_gate(ref, corr.shape[-2:], lo, hi)
        return logits.add_(self._upsampled(corr, scores.shape[-2:]))  # logits: fresh, gradient-free

    def forward(self, ref: Tensor, nbrs: Tensor, homographies: Tensor) -> Tensor:
        scores, extra = self.evidence(ref, nbrs, homographies)
        logits = self.grid_logits(ref, scores, extra)
        return F.interpolate(logits, size=tuple(ref.shape[-2:]), mode="bilinear", align_corners=False)


class SeenGate(nn.Module):
    """correction x (1 - a (1 - mass)) per pixel, ``a = GAIN x raw`` learned from 0: open at first (the
    correction as it is); at a = 1 the correction is scaled by the classical posterior's mass on seen
    planes.

    Adam moves every parameter by about the learning rate per step, whatever its gradient's size: a
    convolution weight needs no more, but this one scalar must travel O(1) to matter, and at the
    residual preset's rates (5e-5 -> 1.5e-5) ``a`` itself crept 0.0016 in 1,000 steps (steps
    21927-22983). The gain gives it the step of ``GAIN`` ordinary weights (the same as a learning rate
    GAIN times higher for this parameter, without a second parameter group)."""

    GAIN = 100.0

    def __init__(self) -> None:
        super().__init__()
        self.raw = nn.Parameter(torch.zeros(()))

    @property
    def slope(self) -> Tensor:
        """The gate's a (``GAIN x raw``)."""
        return self.GAIN * self.raw

    def forward(self, corr: Tensor, mass: Tensor) -> Tensor:
        return corr * (1.0 - self.slope * (1.0 - mass[:, None]))


def dark_gate(ref: Tensor, hw: tuple[int, int] | torch.Size, lo: float, hi: float) -> Tensor:
    """(B, 3, H, W) reference in [-0.5, 0.5] -> (B, 1, h, w) weights clamp((m - lo) / (hi - lo), 0, 1),
    m the mean grey (ITU-R 601 luma, as OpenCV's RGB2GRAY) in [0, 1] over each cell of an h x w grid
    (adaptive average pooling, the cells of the correction's pooled grid): 0 in the dark, 1 from
    ``hi`` up."""
    luma = ref.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    grey = (ref * luma).sum(dim=1, keepdim=True) + 0.5
    m = F.adaptive_avg_pool2d(grey, tuple(hw))
    return ((m - lo) / (hi - lo)).clamp(0.0, 1.0)


def seen_mass(log_probs: Tensor, visible: Tensor) -> Tensor:
    """(B, D, h, w) classical log-probabilities and visible shares -> (B, h, w) the posterior's mass on
    the planes at least one neighbour sees: near 1 where the classical answer rests on observed planes,
    near 0 where it rests on planes no neighbour sees (its score there is the neutral 0)."""
    return (log_probs.exp() * (visible > 0)).sum(dim=1).clamp(0.0, 1.0)


def conv3d_by_planes(conv: nn.Conv3d, x: Tensor) -> Tensor:
    """``conv(x)`` for a 3 x 3 x 3, stride-1, padding-1 Conv3d (a :class:`PlaneConv3d`: its plane
    padding), as three 2D convolutions over the plane slices (one per kernel depth), summed. The same
    sums in another order (float rounding apart); about 3x faster on CPU for the 3-channel input
    layer, where torch's conv3d is slow."""
    B, C, D, H, W = x.shape
    # the planes before the first and after the last: zeros, or copies of the end planes
    mode = "replicate" if getattr(conv, "plane_pad", "zeros") == "replicate" else "constant"
    xp = F.pad(x, (0, 0, 0, 0, 1, 1), mode=mode)
    out = None
    for kd in range(3):
        xs = xp[:, :, kd : kd + D].transpose(1, 2).reshape(B * D, C, H, W)
        y = F.conv2d(xs, conv.weight[:, :, kd], None, padding=1)
        out = y if out is None else out + y
    out = out.reshape(B, D, -1, H, W).transpose(1, 2)
    return out + conv.bias.view(1, -1, 1, 1, 1) if conv.bias is not None else out


def sweep_from_batch(ref: Tensor, nbrs: Tensor, homographies: Tensor) -> PlaneSweep:
    """A :class:`PlaneSweep` of one training sample: ref (3, H, W), nbrs (N, 3, Hn, Wn) in [-0.5, 0.5],
    homographies (N, D, 3, 3) mapping reference-crop pixels to neighbour pixels (plane d at disparity
    d x step; only the homographies and images are used by the classical matcher)."""
    ref = ref.detach().float().cpu()
    D = int(homographies.shape[1])
    return PlaneSweep(
        ref_image=ref,
        ref_rgb=reference_rgb(ref),
        ref_camera=None,  # type: ignore[arg-type] - not used by the classical matcher
        nbr_images=[n.detach().float().cpu() for n in nbrs],
        nbr_cameras=[],
        disparities=np.linspace(0.0, 1.0, D),
        homographies=[h.detach().double().cpu() for h in homographies],
    )
