"""The image backbones of the networks: VGG-19 features (paper stage 2) and the MobileNetV2 stem (lite2,
residual), with torchvision's layer layout so its ImageNet weights load."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from .model_config import IMAGENET_MEAN, IMAGENET_STD, MOBILENET_V2_BLOCKS, VGG19_LAYERS, VGG19_SLICES


class MobileNetV2Stem(nn.Module):
    """torchvision's ``mobilenet_v2().features[0:7]`` with the same module names (``features.0.0.weight``
    ...), so its ImageNet state_dict loads directly. Returns the stride-4 (24 ch, after block 3) and
    stride-8 (32 ch, after block 6) maps. Written out here because torchvision cannot be installed
    beside the pinned CPU torch build; batch norm is frozen (running statistics never updated: training
    batches of a few crops are too small for them), its affine parameters train.
    Input: RGB in [-0.5, 0.5]; ImageNet normalisation is applied inside."""

    def __init__(self) -> None:
        super().__init__()

        def cbr(cin: int, cout: int, k: int, stride: int = 1, groups: int = 1) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, groups=groups, bias=False),
                nn.BatchNorm2d(cout),
                nn.ReLU6(inplace=True),
            )

        layers: list[nn.Module] = [cbr(3, 32, 3, 2)]
        for cin, cout, stride, t in MOBILENET_V2_BLOCKS:
            layers.append(_InvertedResidual(cin, cout, stride, t, cbr))
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.train()  # batch norm frozen from the start

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
                m.reset_running_stats()

    def train(self, mode: bool = True) -> MobileNetV2Stem:
        super().train(mode)
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        return self

    def fold_batch_norm(self) -> MobileNetV2Stem:
        """For inference: each (frozen) batch norm folded into the convolution before it, so a layer
        is one pass over its activations instead of two (torch's ``fuse_conv_bn_eval``; the same
        function to float rounding). Afterwards the module neither trains nor loads a state_dict:
        call it on an inference copy only, after the weights are in."""
        from torch.nn.utils.fusion import fuse_conv_bn_eval

        for seq in [m for m in self.modules() if isinstance(m, nn.Sequential)]:
            for i in range(len(seq) - 1):
                if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                    seq[i] = fuse_conv_bn_eval(seq[i].eval(), seq[i + 1].eval())
                    seq[i + 1] = nn.Identity()
        return self

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        # channels-last activations: oneDNN's depthwise and 1x1 convolutions run about 25 % faster on
        # CPU (0.147 -> 0.110 s for a 486 x 864 image on one thread), the outputs bit for bit the same
        # here on one thread (to float rounding on two); returned in the default layout
        x = ((images + 0.5 - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        f4 = self.features[:4](x)
        f8 = self.features[4:](f4)
        return f4.contiguous(), f8.contiguous()


class _InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, t: int, cbr: Any) -> None:
        super().__init__()
        hidden = cin * t
        layers: list[nn.Module] = [] if t == 1 else [cbr(cin, hidden, 1)]
        layers += [cbr(hidden, hidden, 3, stride, groups=hidden)]
        layers += [nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout)]
        self.conv = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv(x) if self.residual else self.conv(x)


# --- VGG-19 (frozen, weights as non-persistent buffers) ----------------------------------------------
class VGG19Features(nn.Module):
    """torchvision ``vgg19().features[0:32]`` with identical indices and shapes (so ``features.N.weight``
    keys of torchvision's state_dict map 1:1), frozen.

    The convolution weights are *non-persistent buffers*: they move with ``.to()``, but are not
    parameters (not trained, not counted) and are not in the model's ``state_dict`` (not saved).
    ``loaded`` tells whether ImageNet weights were loaded (:func:`deepmvs_cli.learning.weights.load_vgg19`).
    """

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for spec in VGG19_LAYERS:
            if spec[0] == "C":
                conv = nn.Conv2d(spec[1], spec[2], 3, padding=1)
                w, b = conv.weight.detach().clone(), conv.bias.detach().clone()
                del conv.weight, conv.bias
                conv.register_buffer("weight", w, persistent=False)
                conv.register_buffer("bias", b, persistent=False)
                layers.append(conv)
            elif spec[0] == "R":
                layers.append(nn.ReLU(inplace=True))
            else:
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        self.features = nn.Sequential(*layers)
        self.loaded = False
        self.warned = False

    def conv_shapes(self) -> dict[str, tuple[int, ...]]:
        """``features.N.weight`` / ``.bias`` -> shape, for every conv (the keys a torchvision file has)."""
        out: dict[str, tuple[int, ...]] = {}
        for i, m in enumerate(self.features):
            if isinstance(m, nn.Conv2d):
                out[f"features.{i}.weight"] = tuple(m.weight.shape)
                out[f"features.{i}.bias"] = tuple(m.bias.shape)
        return out

    @torch.no_grad()
    def forward(self, rgb01: Tensor) -> list[Tensor]:
        """(B, 3, H, W) network input (already normalised) -> [relu1_2 (B,64,H,W), relu2_2 (B,128,H/2,W/2),
        relu3_2 (/4, 256), relu4_2 (/8, 512), relu5_2 (/16, 512)] (floor division by the max-pools)."""
        outs = []
        x = rgb01
        for a, b in VGG19_SLICES:
            x = self.features[a:b](x)
            outs.append(x)
        return outs
