"""The DeepMVS network (REFERENCE section 2) and a CPU-sized variant ("lite").

Architecture only: weight files, VGG-19 loading and the authors' checkpoint live in
:mod:`deepmvs_cli.learning.weights`; tiled / whole-image inference in :mod:`deepmvs_cli.mvs.matchers.learned`.

Conventions (all of this module):
    * Images are RGB in [-0.5, 0.5], shape (B, 3, h, w); a sample outside (or behind) a neighbour is
      exactly 0, and every warp also yields an explicit validity mask.
    * Pixel coordinates use the **array-index** convention (centre of the top-left pixel at (0, 0)),
      as in :mod:`deepmvs_cli.mvs.sweep`. ``homographies`` (B, N, D, 3, 3) map a homogeneous pixel
      (u, v, 1) of the reference -- of the *crop* when ``ref`` is a crop, i.e. (0, 0) is the crop's
      top-left pixel -- to a pixel of the neighbour image, one matrix per sweep plane.
    * A feature map at stride s (pixel i covers input pixels s*i .. s*i + s - 1) has its pixel centres
      at ``u = s * (u' + 0.5) - 0.5``, i.e. ``u' = (u + 0.5) / s - 0.5``; homographies are rescaled with
      :func:`stride_matrix` so the lite model warps features exactly where the image pixels are.
    * Output: logits (B, D, h, w) over the D sweep planes (plane k = disparity k * max / (D - 1)).

Two families (``ModelConfig.arch``):

``paper``
    Siamese patch matching on every (reference, warped neighbour) pair at full resolution
    (``layer_0`` 5x5 3->64 on each image, concat 128, ``layer_1`` 5x5 128->96->32->4; the D planes x 4
    channels are stacked to a 4D-channel volume, channel = 4 d + c), a per-neighbour U-Net
    (``layer_2_*``) with 1x1 "buffer" convs (``layer_b*``) on frozen VGG-19 features of the reference,
    element-wise max over the neighbours and ``layer_3`` (3x3 800->400, 3x3 400->D). SELU after every
    convolution but the last. The stage-1 variant (``aggregation="plain"``) replaces the U-Net and VGG
    by ``layer_PT`` (3x3 400->400, 3x3 400->800). Module names are the authors' (phuang17/DeepMVS
    ``model.py``), so their state_dict keys (``layer_2_e1x.0.weight`` ...) are ours too.

``lite``
    The same three parts, sized for a CPU: a small strided CNN computes siamese features once per
    image at 1/4 resolution; neighbour *features* are warped with the plane homographies rescaled to
    that grid; a per-plane pointwise MLP on [warped, ref * warped, validity] (plus a reference term)
    gives 3 evidence channels that are multiplied by the validity (invisible samples carry no evidence)
    plus the validity itself -> a 4D-channel volume per neighbour (channel = c * D + d); a 3-level
    U-Net per volume; max over the neighbours that see the pixel at some plane; a 3x3 head on
    [max, reference context] to D logits at 1/4 resolution, bilinearly upsampled (pixel-centre exact)
    to the input size.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..mvs.sweep import warp_stack
from .backbones import MobileNetV2Stem, VGG19Features
from .grids import luma_grid, plane_zncc, quarter_grid, regrid, stride_matrix, upsample_to
from .model_config import IMAGENET_MEAN, IMAGENET_STD, VGG19_CHANNELS, ModelConfig, get_config


def build_model(config: str | ModelConfig, **overrides: Any) -> DeepMVSNet:
    """A randomly initialised network (Xavier-normal weights, zero biases; VGG unloaded).

    Load VGG-19 ImageNet weights with :func:`learning.weights.load_vgg19` (paper stage 2) and trained
    weights with :func:`deepmvs_cli.learning.weights.load_weights` / ``load_authors_checkpoint``.
    """
    cfg = get_config(config, **overrides)
    if cfg.arch == "residual":
        from .residual import ResidualNet

        return ResidualNet(cfg)  # type: ignore[return-value] - same slot: config, state_dict, forward
    return DeepMVSNet(cfg)


def _up2(x: Tensor, like: Tensor) -> Tensor:
    """Bilinear x2 upsampling with ``align_corners=True`` (the paper), to ``like``'s spatial size."""
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=True)


def _conv(cin: int, cout: int, k: int, stride: int = 1, pad: int | None = None, act: bool = True) -> list:
    p = (k // 2) if pad is None else pad
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride=stride, padding=p)]
    if act:
        layers.append(nn.SELU())
    return layers


def _seq(*blocks: list) -> nn.Sequential:
    return nn.Sequential(*[m for b in blocks for m in b])


# --- the network --------------------------------------------------------------------------------------
class DeepMVSNet(nn.Module):
    """DeepMVS (``arch="paper"``, stage 1 or 2) or the CPU-sized ``lite`` variant; see the module docstring.

    The forward pass is split so inference can stream over neighbours (running max, memory independent
    of N) and tiles:

        ctx = model.reference_context(ref, ref_full, crop_offset)          # once per reference (crop)
        f_n = model.neighbor_features(ctx, ref, nbrs[:, n:n+1], H[:, n:n+1])  # (B, 1, F, h', w')
        agg = max over n of f_n (``model.aggregate``)                          # (B, F, h', w')
        logits = model.predict(agg, ctx, (h, w))                            # (B, D, h, w)

    For the paper arch h' = h (full resolution); for the lite h' = ceil-ish(h / 4) (see ``feature_hw``).
    The paper arch can also take precomputed warped pairs (stored sweep volumes): see
    ``match_pairs`` / ``aggregate_volume``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        D = c.num_planes
        if c.arch == "paper":
            k = c.match_kernel
            self.layer_0 = _seq(_conv(3, c.pair_channels, k))
            widths = (2 * c.pair_channels, *c.match_channels, c.plane_channels)
            self.layer_1 = _seq(*[_conv(a, b, k) for a, b in zip(widths[:-1], widths[1:], strict=True)])
            vol = c.plane_channels * D
            if c.aggregation == "plain":
                self.layer_PT = _seq(_conv(vol, c.dec_channels[0], 3), _conv(*c.dec_channels, 3))
            else:
                self._build_paper_unet(vol)
            self.layer_3 = _seq(
                _conv(c.dec_channels[1], c.head_channels, 3), _conv(c.head_channels, D, 3, act=False)
            )
        else:
            self._build_lite()
        self.vgg: VGG19Features | None = VGG19Features() if c.uses_vgg else None
        self.reset_parameters()

    # -- construction -----------------------------------------------------------------------------------
    def _build_paper_unet(self, vol: int) -> None:
        c = self.config
        U, L = c.unet_channels, c.unet_levels
        e0, e1 = c.enc_channels
        self.layer_2_e1x = _seq(_conv(vol, e0, 3), _conv(e0, e1, 3))
        for lvl in range(1, L + 1):
            cin = e1 if lvl == 1 else U
            setattr(self, f"layer_2_e{2**lvl}x", _seq(_conv(cin, U, 2, stride=2, pad=0), _conv(U, U, 3)))
        vb = c.vgg_buffer if c.use_vgg else (0,) * (L + 1)
        if c.use_vgg:
            for lvl in range(L + 1):
                setattr(self, f"layer_b{2**lvl}x", _seq(_conv(VGG19_CHANNELS[lvl], vb[lvl], 1)))
        for lvl in range(L, 0, -1):
            cin = U + vb[lvl] + (0 if lvl == L else U)
            setattr(self, f"layer_2_d{2**lvl}x", _seq(_conv(cin, U, 3), _conv(U, U, 3)))
        d0, d1 = c.dec_channels
        self.layer_2_d1x = _seq(_conv(e1 + U + vb[0], d0, 3), _conv(d0, d1, 3))

    def _build_lite(self) -> None:
        c = self.config
        D = c.num_planes
        f1, f2, f4 = c.feature_channels
        if c.backbone == "mobilenet_v2":
            self.mobilenet = MobileNetV2Stem()
            # strides 4 (24 ch) and 8 (32 ch), both resampled onto the 1/4 grid, fused to f4 channels
            self.features_fuse = _seq(_conv(24 + 32, f4, 3), _conv(f4, f4, 3))
        else:
            self.features = _seq(
                _conv(3, f1, 3),  # full resolution
                _conv(f1, f2, 4, stride=2, pad=1),  # 1/2: output pixel i centred on input 2i + 0.5
                _conv(f2, f2, 3),
                _conv(f2, f4, 4, stride=2, pad=1),  # 1/4
                _conv(f4, f4, 3),
                _conv(f4, f4, 3),
            )
        self.match_proj = nn.Conv2d(f4, c.match_features, 1)  # linear matching features
        C = c.match_features
        Mh = c.match_channels[0]
        # per-plane pointwise MLP == a 1x1 conv on [ref (C), warped (C), ref*warped (C), valid (1)]
        # (+ the ZNCC score of the plane when ``zncc``)
        z = int(c.zncc)
        self.match_in = nn.Conv2d(3 * C + 1 + z, Mh, 1)
        self.match_out = nn.Conv2d(Mh, c.plane_channels - 1, 1)
        vol = (c.plane_channels + z) * D
        e0, e1 = c.enc_channels
        U, L = c.unet_channels, c.unet_levels
        self.enc_1 = _seq(_conv(vol, e0, 1), _conv(e0, e1, 3))
        self.enc = nn.ModuleList(
            [_seq(_conv(e1 if i == 0 else U, U, 2, stride=2, pad=0), _conv(U, U, 3)) for i in range(L)]
        )
        self.dec = nn.ModuleList([_seq(_conv(U if i == L - 1 else 2 * U, U, 3)) for i in range(L)])
        self.dec_1 = _seq(_conv(e1 + U, c.dec_channels[0], 3), _conv(*c.dec_channels, 3))
        self.head = _seq(
            _conv(c.dec_channels[1] + f4, c.head_channels, 3), _conv(c.head_channels, D, 3, act=False)
        )
        if c.zncc_skip:
            self.zncc_gain = nn.Parameter(torch.tensor(10.0))

    def reset_parameters(self) -> None:
        """Xavier-normal weights and zero biases for every trainable conv (the authors' ``weights_init``);
        the MobileNetV2 stem keeps torchvision's layout (bias-free convs + batch norm at identity)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d) and isinstance(m.weight, nn.Parameter) and m.bias is not None:
                nn.init.xavier_normal_(m.weight)
                nn.init.zeros_(m.bias)
        if getattr(self, "mobilenet", None) is not None:
            self.mobilenet.reset_parameters()

    def lite_features(self, images: Tensor) -> Tensor:
        """(M, 3, h, w) images in [-0.5, 0.5] -> (M, f4, h // 4, w // 4) features on the 1/4 grid
        (pixel i centred on input pixel 4 i + 1.5)."""
        if self.config.backbone == "cnn":
            return self.features(images)
        h4, w4 = images.shape[-2] // 4, images.shape[-1] // 4
        f4, f8 = self.mobilenet(images)
        # MobileNetV2's 3x3/s2/p1 convs centre stride-s pixel i on input pixel s * i: resample onto the
        # 1/4 grid (4 j + 1.5), i.e. at i = j + 3/8 (stride 4) and i = j / 2 + 3/16 (stride 8)
        f4 = regrid(f4, (h4, w4), 1.0, 0.375)
        f8 = regrid(f8, (h4, w4), 0.5, 0.1875)
        return self.features_fuse(torch.cat([f4, f8], dim=1))

    def num_trainable(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    # -- shared pieces ----------------------------------------------------------------------------------
    def feature_hw(self, hw: tuple[int, int]) -> tuple[int, int]:
        """Spatial size of the neighbour features / aggregated map for a (h, w) reference."""
        if self.config.arch == "paper":
            return hw
        h, w = hw
        return h // 2 // 2, w // 2 // 2  # two 4x4/s2/p1 convs: floor(h / 2) twice

    def check_input(self, ref: Tensor, nbrs: Tensor, homographies: Tensor) -> None:
        """Raise ValueError on inconsistent shapes (see :meth:`forward`)."""
        if ref.dim() != 4 or ref.shape[1] != 3:
            raise ValueError(f"ref must be (B, 3, h, w), got {tuple(ref.shape)}")
        if nbrs.dim() != 5 or nbrs.shape[2] != 3 or nbrs.shape[0] != ref.shape[0]:
            raise ValueError(
                f"nbrs must be (B, N, 3, Hn, Wn) with B = {ref.shape[0]}, got {tuple(nbrs.shape)}"
            )
        B, N = nbrs.shape[:2]
        D = self.config.num_planes
        if tuple(homographies.shape) != (B, N, D, 3, 3):
            raise ValueError(
                f"homographies must be (B, N, D, 3, 3) = {(B, N, D, 3, 3)}, got {tuple(homographies.shape)}"
            )
        m = self.config.size_multiple
        if ref.shape[-2] % m or ref.shape[-1] % m:
            raise ValueError(
                f"the {self.config.name} network needs h and w divisible by {m}, got {tuple(ref.shape[-2:])}"
            )
        if self.config.arch == "lite" and min(ref.shape[-2:]) < 4 * 2**self.config.unet_levels:
            raise ValueError(f"the lite network needs h, w >= {4 * 2**self.config.unet_levels}")

    def reference_context(
        self, ref: Tensor, ref_full: Tensor | None = None, crop_offset: tuple[int, int] | None = None
    ) -> dict[str, Any]:
        """Per-reference tensors shared by all neighbours.

        Args:
            ref: (B, 3, h, w) reference (crop) in [-0.5, 0.5].
            ref_full: (B, 3, H, W) whole reference for the VGG features (paper stage 2); default ``ref``.
            crop_offset: (top, left) of ``ref`` inside ``ref_full`` in pixels (default (0, 0)); VGG maps
                are cropped at offset // 2^level (floor, as the authors' test code).
        Returns:
            paper: {"ref_l0": (B, 64, h, w) ``layer_0`` of the reference, "vgg": [5 x (B, c_l, h/2^l, w/2^l)]
            (x vgg_scale, cropped) or None}; lite: {"feat": (B, C, h/4, w/4) matching features,
            "ctx": (B, f4, h/4, w/4) reference context for the head, "ref_term": (B, Mh, h/4, w/4)}.
        """
        c = self.config
        if c.arch == "paper":
            out: dict[str, Any] = {"ref_l0": self.layer_0(ref), "vgg": None}
            if c.uses_vgg:
                out["vgg"] = self.vgg_features(
                    ref if ref_full is None else ref_full, ref.shape[-2:], crop_offset
                )
            return out
        f4 = self.lite_features(ref)
        feat = self.match_proj(f4)
        C = c.match_features
        w_ref = self.match_in.weight[:, :C]
        ref_term = F.conv2d(feat, w_ref, self.match_in.bias)
        out = {"feat": feat, "ctx": f4, "ref_term": ref_term}
        if c.zncc:
            out["luma"] = luma_grid(ref, c.zncc_stride)
        return out

    def vgg_features(
        self, ref_full: Tensor, crop_hw: tuple[int, int], crop_offset: tuple[int, int] | None
    ) -> list[Tensor]:
        """VGG-19 relu{1..5}_2 of the whole reference x vgg_scale, cropped to the (crop_hw) patch.

        ref_full (B, 3, H, W) in [-0.5, 0.5] -> list of (B, c_l, h / 2^l, w / 2^l), l = 0..unet_levels.
        """
        assert self.vgg is not None
        if not self.vgg.loaded and not self.vgg.warned:
            self.vgg.warned = True
            warnings.warn(
                "VGG-19 ImageNet weights are not loaded: the VGG branch sees random features; call "
                "deepmvs_cli.learning.weights.load_vgg19(model, path) first (or set model.vgg.loaded = True)",
                RuntimeWarning,
                stacklevel=2,
            )
        x = ref_full + 0.5  # [0, 1] RGB
        if self.config.vgg_input == "imagenet":
            mean = torch.tensor(IMAGENET_MEAN, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
            std = torch.tensor(IMAGENET_STD, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
            x = (x - mean) / std
        feats = self.vgg(x)
        top, left = crop_offset if crop_offset is not None else (0, 0)
        h, w = crop_hw
        out = []
        for lvl in range(self.config.unet_levels + 1):
            s = 2**lvl
            f = feats[lvl][..., top // s : top // s + h // s, left // s : left // s + w // s]
            if f.shape[-2:] != (h // s, w // s):
                raise ValueError(f"crop {(top, left, h, w)} falls outside the VGG map at 1/{s}")
            out.append(f * self.config.vgg_scale)
        return out

    # -- paper arch -------------------------------------------------------------------------------------
    def match_pairs(self, ref_l0: Tensor, warped: Tensor) -> Tensor:
        """Siamese patch matching for one neighbour volume per batch item.

        Args:
            ref_l0: (M, 64, h, w) ``layer_0`` of the reference (computed once: independent of the plane).
            warped: (M, P, 3, h, w) the neighbour warped onto P planes (zeros outside).
        Returns:
            (M, 4 P, h, w), channel = 4 p + c (the authors' stacking).
        """
        M, P = warped.shape[:2]
        h, w = warped.shape[-2:]
        w0 = self.layer_0(warped.reshape(M * P, 3, h, w))
        r0 = ref_l0[:, None].expand(M, P, *ref_l0.shape[1:]).reshape(M * P, -1, h, w)
        out = self.layer_1(torch.cat([r0, w0], dim=1))  # (M P, 4, h, w)
        return out.reshape(M, P * out.shape[1], h, w)

    def aggregate_volume(self, vol: Tensor, vgg: list[Tensor] | None) -> Tensor:
        """Intra-volume aggregation: (M, 4D, h, w) matching volume -> (M, F = dec_channels[-1], h, w).

        ``vgg``: the reference's cropped VGG maps [(B, c_l, h/2^l, w/2^l)], B = 1 or M (broadcast).
        """
        c = self.config
        if c.aggregation == "plain":
            return self.layer_PT(vol)
        L = c.unet_levels
        enc = [self.layer_2_e1x(vol)]
        for lvl in range(1, L + 1):
            enc.append(getattr(self, f"layer_2_e{2**lvl}x")(enc[-1]))
        buf: list[Tensor | None] = [None] * (L + 1)
        if c.use_vgg:
            if vgg is None:
                raise ValueError("the paper stage-2 network needs the reference's VGG features")
            M = vol.shape[0]
            buf = [getattr(self, f"layer_b{2**lvl}x")(vgg[lvl]).expand(M, -1, -1, -1) for lvl in range(L + 1)]
        x: Tensor | None = None
        for lvl in range(L, -1, -1):
            parts = [enc[lvl]]
            if x is not None:
                parts.append(_up2(x, enc[lvl]))
            if buf[lvl] is not None:
                parts.append(buf[lvl])  # type: ignore[arg-type]
            x = getattr(self, f"layer_2_d{2**lvl}x")(torch.cat(parts, dim=1))
        assert x is not None
        return x

    # -- lite arch --------------------------------------------------------------------------------------
    def lite_plane_volume(
        self,
        ctx: dict[str, Any],
        nbr_feat: Tensor,
        hom: Tensor,
        nbr_luma: Tensor | None = None,
        hom_half: Tensor | None = None,
    ) -> Tensor:
        """Per-plane matching for M = B x N neighbour feature maps.

        Args:
            ctx: :meth:`reference_context` (lite), batch B.
            nbr_feat: (B, N, C, hn, wn) neighbour matching features at 1/4 resolution.
            hom: (B, N, P, 3, 3) homographies already on the 1/4 grid (S H S^-1).
            nbr_luma, hom_half: ``zncc`` only: (B, N, 1, Hn // s, Wn // s) neighbour luma on the ZNCC grid
                (``zncc_stride`` s) and the homographies on that grid.
        Returns:
            (B, N, plane_channels (+1 with zncc), P, h', w'): channels c < plane_channels - 1 are
            validity x evidence, then the ZNCC score (0 where not scored), the last is the validity itself
            (flattened to the volume's channel = c * D + d by the caller).
        """
        B, N, C = nbr_feat.shape[:3]
        P = hom.shape[2]
        h, w = ctx["feat"].shape[-2:]
        warped, valid = warp_stack(nbr_feat.flatten(0, 1), hom.flatten(0, 1), (h, w))  # (BN,C,P,h,w)
        ref = ctx["feat"][:, None].expand(B, N, -1, -1, -1).reshape(B * N, C, 1, h, w)
        Wt = self.match_in.weight[:, :, 0, 0]  # (Mh, 3C + 1 [+ 1])
        parts = [warped, ref * warped, valid]
        if self.config.zncc:
            assert nbr_luma is not None and hom_half is not None
            rl = ctx["luma"][:, None].expand(B, N, -1, -1, -1).flatten(0, 1)
            z = plane_zncc(rl, nbr_luma.flatten(0, 1), hom_half.flatten(0, 1), self.config.zncc_window)
            if self.config.zncc_stride == 2:
                z = quarter_grid(z, (h, w))
            z = z * valid
            parts.append(z)
        x = torch.cat(parts, dim=1)  # (BN, 2C + 1 [+ 1], P, h, w)
        hid = torch.einsum("mc,ncphw->nmphw", Wt[:, C:], x)
        hid = hid + ctx["ref_term"][:, None, :, None].expand(B, N, -1, 1, -1, -1).reshape(B * N, -1, 1, h, w)
        hid = F.selu(hid)
        Wo = self.match_out.weight[:, :, 0, 0]
        ev = torch.einsum("mc,ncphw->nmphw", Wo, hid) + self.match_out.bias.view(1, -1, 1, 1, 1)
        vol = torch.cat([ev * valid, *parts[3:], valid], dim=1)  # (BN, plane_channels [+ 1], P, h, w)
        return vol.reshape(B, N, -1, P, h, w)

    def lite_unet(self, vol: Tensor) -> Tensor:
        """(M, 4D, h', w') volume -> (M, F, h', w') per-neighbour features."""
        e1 = self.enc_1(vol)
        enc = [e1]
        for m in self.enc:
            enc.append(m(enc[-1]))
        L = len(self.enc)
        x = self.dec[L - 1](enc[L])
        for i in range(L - 2, -1, -1):
            x = self.dec[i](torch.cat([enc[i + 1], _up2(x, enc[i + 1])], dim=1))
        return self.dec_1(torch.cat([e1, _up2(x, e1)], dim=1))

    # -- the pipeline pieces ------------------------------------------------------------------------------
    def neighbor_features(
        self,
        ctx: dict[str, Any],
        ref: Tensor,
        nbrs: Tensor,
        homographies: Tensor,
        plane_chunk: int | None = None,
        evidence: list[Tensor] | None = None,
    ) -> Tensor:
        """Per-neighbour aggregated features.

        Args:
            ctx: :meth:`reference_context` of ``ref``.
            ref: (B, 3, h, w) reference (crop) in [-0.5, 0.5].
            nbrs: (B, N, 3, Hn, Wn) neighbour images in [-0.5, 0.5].
            homographies: (B, N, D, 3, 3) reference(-crop) pixel -> neighbour pixel (array-index).
            plane_chunk: lite: build the per-plane matching volume this many planes at a time (memory).
            evidence: ``zncc_skip`` only: a list that receives the (B, N, D, h', w') ZNCC volume (0 where
                not scored), for :meth:`predict`.
        Returns:
            (B, N, F, h', w') with (h', w') = :meth:`feature_hw` ((h, w) for the paper arch); for the lite
            a neighbour that sees a pixel at no plane has -inf there when ``mask_invisible``.
        """
        B, N = nbrs.shape[:2]
        h, w = ref.shape[-2:]
        if self.config.arch == "paper":
            warped, _ = warp_stack(nbrs.flatten(0, 1), homographies.flatten(0, 1), (h, w))  # (BN,3,D,h,w)
            warped = warped.transpose(1, 2)  # (BN, D, 3, h, w)
            ref_l0 = ctx["ref_l0"][:, None].expand(B, N, *ctx["ref_l0"].shape[1:]).flatten(0, 1)
            vol = self.match_pairs(ref_l0, warped)
            vgg = None
            if ctx["vgg"] is not None:  # (B, c, ...) -> (B N, c, ...)
                vgg = [v[:, None].expand(B, N, *v.shape[1:]).flatten(0, 1) for v in ctx["vgg"]]
            f = self.aggregate_volume(vol, vgg)
            return f.reshape(B, N, *f.shape[1:])
        s = self.config.feature_stride
        nf = self.match_proj(self.lite_features(nbrs.flatten(0, 1)))
        nf = nf.reshape(B, N, *nf.shape[1:])
        S = stride_matrix(s, dtype=homographies.dtype, device=homographies.device)
        hom = S @ homographies @ torch.linalg.inv(S)
        nl, hh = None, None
        if self.config.zncc:
            zs = self.config.zncc_stride
            nl = luma_grid(nbrs.flatten(0, 1), zs)
            nl = nl.reshape(B, N, 1, *nl.shape[-2:])
            Sz = stride_matrix(zs, dtype=homographies.dtype, device=homographies.device)
            hh = Sz @ homographies @ torch.linalg.inv(Sz)
        D = self.config.num_planes
        step = D if not plane_chunk else max(1, int(plane_chunk))
        vol = torch.cat(
            [
                self.lite_plane_volume(
                    ctx,
                    nf,
                    hom[:, :, p : p + step],
                    nl,
                    None if hh is None else hh[:, :, p : p + step],
                )
                for p in range(0, D, step)
            ],
            3,
        )
        vol = vol.flatten(2, 3)  # (B, N, 4D, h', w'), channel = c * D + d
        if evidence is not None and self.config.zncc_skip:
            zc = self.config.plane_channels - 1  # channels: evidence..., ZNCC, validity
            evidence.append(vol[:, :, zc * D : (zc + 1) * D])
        f = self.lite_unet(vol.flatten(0, 1))
        f = f.reshape(B, N, *f.shape[1:])
        if self.config.mask_invisible:
            seen = vol[:, :, -D:].amax(dim=2, keepdim=True) > 0  # (B, N, 1, h', w')
            f = torch.where(seen, f, torch.full_like(f, float("-inf")))
        return f

    @staticmethod
    def aggregate(features: Tensor) -> Tensor:
        """Inter-volume aggregation: (B, N, F, h', w') -> element-wise max over N (B, F, h', w').

        -inf entries (neighbours that see nothing there) are ignored; where every neighbour is -inf the
        result is 0 (no evidence).
        """
        agg = features.amax(dim=1)
        return torch.where(torch.isfinite(agg), agg, torch.zeros_like(agg))

    def predict(
        self,
        agg: Tensor,
        ctx: dict[str, Any],
        out_hw: tuple[int, int],
        zncc: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """(B, F, h', w') aggregated features -> (B, D, h, w) logits (lite: head at 1/4, then upsampled).

        ``zncc`` (``zncc_skip``): (sum over neighbours of the ZNCC volume, number of neighbours that scored
        each plane), both (B, D, h', w'); their ratio times the learned gain is added to the logits."""
        if self.config.arch == "paper":
            return self.layer_3(agg)
        logits = self.head(torch.cat([agg, ctx["ctx"]], dim=1))
        if self.config.zncc_skip:
            if zncc is None:
                raise ValueError("the lite2 network's predict needs the ZNCC evidence (zncc=(sum, count))")
            zsum, zcnt = zncc
            logits = logits + self.zncc_gain * (zsum / zcnt.clamp_min(1.0))
        return upsample_to(logits, self.config.feature_stride, out_hw)

    @staticmethod
    def zncc_totals(z: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N, D, h', w') ZNCC volume -> (sum over N, count of scored entries over N)."""
        return z.sum(1), (z != 0).sum(1).to(z.dtype)

    def forward(
        self,
        ref: Tensor,
        nbrs: Tensor,
        homographies: Tensor,
        ref_full: Tensor | None = None,
        crop_offset: tuple[int, int] | None = None,
    ) -> Tensor:
        """Logits over the D sweep planes.

        Args:
            ref: (B, 3, h, w) reference (or a crop of it) in [-0.5, 0.5]. Paper stage 2: h, w divisible
                by 16 (``config.size_multiple``); the lite takes any size >= 16 (multiples of 16 keep the
                1/4 grid and the U-Net levels exact).
            nbrs: (B, N, 3, Hn, Wn) neighbour images in [-0.5, 0.5] (the same N within a batch, N >= 1).
            homographies: (B, N, D, 3, 3) float: reference(-crop) pixel (array-index) -> neighbour pixel, one
                per plane. The model warps internally (differentiable ``grid_sample``, zeros + validity
                outside / behind, like :func:`deepmvs_cli.mvs.sweep.warp_planes`).
            ref_full: (B, 3, H, W) whole reference for the VGG features (paper stage 2); default ``ref``.
            crop_offset: (top, left) of ``ref`` in ``ref_full`` (pixels); VGG maps are cropped at
                offset // 2^l.
        Returns:
            (B, D, h, w) logits; order-invariant over the neighbours (max over N).
        """
        self.check_input(ref, nbrs, homographies)
        ctx = self.reference_context(ref, ref_full, crop_offset)
        ev: list[Tensor] = []
        f = self.neighbor_features(ctx, ref, nbrs, homographies, evidence=ev)
        z = self.zncc_totals(ev[0]) if ev else None
        return self.predict(self.aggregate(f), ctx, tuple(ref.shape[-2:]), z)
