"""The networks' architecture settings: ``ModelConfig`` (every hyper-parameter, unknown keys fail), its named
presets and the layer tables of the ImageNet backbones (torch-free)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

IMAGENET_MEAN = (0.485, 0.456, 0.406)


IMAGENET_STD = (0.229, 0.224, 0.225)


# torchvision ``vgg19().features`` up to relu5_2 (indices 0..31): ("C", in, out) conv3x3 pad 1,
# "R" ReLU(inplace), "M" MaxPool2d(2, 2). Slices [0:4], [4:9], [9:14], [14:23], [23:32] end at
# relu1_2, relu2_2, relu3_2, relu4_2, relu5_2.
VGG19_LAYERS: tuple[tuple[Any, ...], ...] = (
    ("C", 3, 64), ("R",), ("C", 64, 64), ("R",),                                          # 0-3
    ("M",), ("C", 64, 128), ("R",), ("C", 128, 128), ("R",),                              # 4-8
    ("M",), ("C", 128, 256), ("R",), ("C", 256, 256), ("R",),                             # 9-13
    ("C", 256, 256), ("R",), ("C", 256, 256), ("R",), ("M",), ("C", 256, 512), ("R",),     # 14-20
    ("C", 512, 512), ("R",),                                                              # 21-22
    ("C", 512, 512), ("R",), ("C", 512, 512), ("R",), ("M",), ("C", 512, 512), ("R",),     # 23-29
    ("C", 512, 512), ("R",),                                                              # 30-31
)  # fmt: skip


VGG19_SLICES = ((0, 4), (4, 9), (9, 14), (14, 23), (23, 32))


VGG19_CHANNELS = (64, 128, 256, 512, 512)


VGG_FILE_NAME = "vgg19-dcbb9e9d.pth"  # torchvision's ImageNet weights, as kept in the torch hub cache


ARCHS = ("paper", "lite", "residual")


NETWORK_AGGREGATIONS = ("unet", "plain")


VGG_INPUTS = ("imagenet", "raw")


BACKBONES = ("cnn", "mobilenet_v2")


# torchvision ``mobilenet_v2().features[1:7]`` inverted residuals: (in, out, stride, expansion).
MOBILENET_V2_BLOCKS = (
    (32, 16, 1, 1),
    (16, 24, 2, 6),
    (24, 24, 1, 6),
    (24, 32, 2, 6),
    (32, 32, 1, 6),
    (32, 32, 1, 6),
)


MOBILENET_V2_FILE_NAME = "mobilenet_v2-b0353104.pth"  # torchvision's ImageNet weights


@dataclass(frozen=True)
class ModelConfig:
    """All architecture hyper-parameters. Unknown keys fail (:meth:`from_dict`).

    Attributes (``paper`` = REFERENCE section 2; ``lite`` values in the ``lite`` preset):
        name: preset name (informational; the other fields define the network).
        num_planes: D, the number of sweep planes (input volume has 4 D channels, output D logits).
        arch: "paper" (full-resolution pair matching) or "lite" (feature warping at 1/feature_stride).
        aggregation: "unet" (stage 2) or "plain" (stage-1 ``layer_PT``: two 3x3 convs).
        use_vgg: VGG-19 buffer skips in the U-Net (paper stage 2 only).
        vgg_scale: VGG features are multiplied by this (0.01).
        vgg_input: "imagenet" (proper normalisation) or "raw" ([0, 1] RGB, the authors' weights).
        pair_channels: paper ``layer_0`` output per image (64).
        match_channels: paper ``layer_1`` hidden widths (96, 32) / lite per-plane MLP hidden width (first).
        match_kernel: paper patch-matching kernel (5).
        plane_channels: channels per plane in the stacked volume (4).
        enc_channels: level-1 encoder widths (paper 200, 100).
        unet_channels: width of the lower U-Net levels (paper 100).
        unet_levels: number of 2x2/s2 downsamplings (paper 4: 1/2 .. 1/16).
        vgg_buffer: 1x1 buffer widths per level (paper 64, 100, 100, 100, 100).
        dec_channels: level-1 decoder widths (paper 400, 800); the last is the per-neighbour feature width;
            in the "plain" aggregation they are the ``layer_PT`` widths.
        head_channels: hidden width of the final 3x3 conv (paper 400).
        feature_stride: lite: resolution of features / matching / U-Net (4 -> 1/4).
        feature_channels: lite: siamese CNN widths at full, 1/2, 1/4 resolution.
        match_features: lite: width of the matching features (a 1x1 projection of the last CNN layer).
        mask_invisible: lite: the neighbour max ignores neighbours that see a pixel at no plane.
        backbone: lite: "cnn" (the small strided CNN) or "mobilenet_v2" (torchvision's MobileNetV2
            ``features[0:7]``, strides 4 and 8, resampled onto the 1/4 grid and fused to
            ``feature_channels[2]`` widths; ImageNet weights via
            :func:`deepmvs_cli.learning.weights.load_mobilenet_v2`).
        zncc: lite: add the classical evidence -- windowed ZNCC of each neighbour at each plane,
            computed on the luma averaged onto the 1/4 grid (or at half resolution) -- to the per-plane
            matching input and as a volume channel of its own.
        zncc_window: ZNCC window side on its grid (5 on the 1/4 grid = 20 px at full resolution).
        zncc_skip: add ``gain`` x the neighbour-mean ZNCC of each plane to the logits (a learned scalar
            starting at 10 = 1 / the classical temperature): the network starts as the classical
            matcher on the 1/4 grid and learns where to trust, override and fill in.
        zncc_stride: the ZNCC grid: 4 (luma averaged onto the features' 1/4 grid) or 2 (half
            resolution, then 2x2 means onto the 1/4 grid; finer, about 4x the cost).
    """

    name: str
    num_planes: int = 100
    arch: str = "paper"
    aggregation: str = "unet"
    use_vgg: bool = True
    vgg_scale: float = 0.01
    vgg_input: str = "imagenet"
    pair_channels: int = 64
    match_channels: tuple[int, ...] = (96, 32)
    match_kernel: int = 5
    plane_channels: int = 4
    enc_channels: tuple[int, ...] = (200, 100)
    unet_channels: int = 100
    unet_levels: int = 4
    vgg_buffer: tuple[int, ...] = (64, 100, 100, 100, 100)
    dec_channels: tuple[int, ...] = (400, 800)
    head_channels: int = 400
    feature_stride: int = 4
    feature_channels: tuple[int, ...] = (16, 32, 48)
    match_features: int = 24
    mask_invisible: bool = False
    backbone: str = "cnn"
    zncc: bool = False
    zncc_window: int = 5
    zncc_stride: int = 4
    zncc_skip: bool = False
    res_channels: int = 16  # residual: width of the 3D correction network
    res_pool: int = 4  # residual: the correction's grid is the matching grid pooled by this
    res_visibility: bool = False  # residual: the neighbours' visible share per plane is an input
    # residual: the mean score over every neighbour that sees the voxel is an input (beside the top-k
    # mean: whether the neighbours agree); needs res_visibility
    res_mean: bool = False
    # residual: the classical posterior's mass on the planes some neighbour sees, per pixel, is an input
    # (broadcast along the planes) and scales the correction through a learned gate that starts open
    # (1 - a (1 - mass), a = 0); needs res_visibility
    res_seen_mass: bool = False
    # residual: how the 3D convolutions pad the plane axis: "zeros" (the range's ends are visible to
    # the network, which learned a prior there) or "replicate" (no plane but plane 0 is told apart)
    res_plane_pad: str = "zeros"
    # residual: the correction's scale at inference (eval mode): 1 as trained; a value below 1 is a
    # calibration chosen after training on held-out data after the CRF (the label loss rewards a
    # peaked correction the CRF cannot smooth; benchmarks/correction_scale.py). Training runs at 1
    res_correction_scale: float = 1.0
    # residual: at inference (eval mode) the correction fades out where the reference is dark: times
    # clamp((m - lo) / (hi - lo), 0, 1), m the mean grey in [0, 1] over each cell of the correction's
    # pooled grid; off while res_dark_hi is 0. In shadows and unlit corners the MobileNetV2 features
    # see little and the trained correction did worse than the classical evidence, while it did
    # better at every other brightness (docs/experiments.md "Dark pixels, mirrored samples and
    # shadows"): a calibration chosen on held-out training data (benchmarks/dark_gate.py)
    res_dark_lo: float = 0.0
    res_dark_hi: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):  # lists from JSON / weight files -> tuples (hashable, frozen)
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(int(x) for x in v))
        if self.arch not in ARCHS:
            raise ValueError(f"ModelConfig.arch must be one of {ARCHS}, got {self.arch!r}")
        if self.aggregation not in NETWORK_AGGREGATIONS:
            raise ValueError(
                f"ModelConfig.aggregation must be one of {NETWORK_AGGREGATIONS}, got {self.aggregation!r}"
            )
        if self.backbone not in BACKBONES:
            raise ValueError(f"ModelConfig.backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.backbone != "cnn" and self.arch == "paper":
            raise ValueError("ModelConfig.backbone applies to the lite and residual architectures only")
        if self.zncc and (self.arch != "lite" or self.zncc_window < 1 or self.zncc_window % 2 == 0):
            raise ValueError("ModelConfig.zncc needs the lite architecture and an odd zncc_window >= 1")
        if self.zncc_stride not in (2, 4):
            raise ValueError("ModelConfig.zncc_stride must be 2 or 4")
        if self.zncc_skip and not self.zncc:
            raise ValueError("ModelConfig.zncc_skip needs zncc")
        if self.vgg_input not in VGG_INPUTS:
            raise ValueError(f"ModelConfig.vgg_input must be one of {VGG_INPUTS}, got {self.vgg_input!r}")
        if self.num_planes < 2:
            raise ValueError("ModelConfig.num_planes must be >= 2")
        if len(self.dec_channels) != 2 or len(self.enc_channels) != 2:
            raise ValueError("ModelConfig.enc_channels and dec_channels take two widths each")
        if self.arch == "residual":
            if self.use_vgg or self.backbone != "mobilenet_v2" or self.zncc:
                raise ValueError("the residual architecture takes a MobileNetV2 stem, no VGG, no lite ZNCC")
            if self.res_channels < 4 or self.res_channels % 4 or self.res_pool < 1:
                raise ValueError("residual: res_channels a multiple of 4, res_pool >= 1")
            if self.res_mean and not self.res_visibility:
                raise ValueError("residual: res_mean needs res_visibility (the inputs come in that order)")
            if self.res_seen_mass and not self.res_visibility:
                raise ValueError("residual: res_seen_mass needs res_visibility (a mass over seen planes)")
            if not 0.0 <= self.res_correction_scale <= 1.0:
                raise ValueError(f"residual: res_correction_scale in [0, 1], got {self.res_correction_scale}")
            if self.res_dark_hi != 0.0 and not 0.0 <= self.res_dark_lo < self.res_dark_hi <= 1.0:
                raise ValueError(
                    "residual: the dark gate needs 0 <= res_dark_lo < res_dark_hi <= 1 "
                    "(res_dark_hi = 0: off), "
                    f"got {self.res_dark_lo} and {self.res_dark_hi}"
                )
        elif self.arch == "paper":
            if self.use_vgg and self.aggregation == "unet" and len(self.vgg_buffer) != self.unet_levels + 1:
                raise ValueError("ModelConfig.vgg_buffer needs one width per U-Net level (unet_levels + 1)")
            if self.use_vgg and self.unet_levels > 4:
                raise ValueError("VGG-19 features exist down to 1/16: unet_levels must be <= 4 with use_vgg")
        else:
            if self.use_vgg:
                raise ValueError("the lite architecture has no VGG branch (use_vgg=False)")
            if self.aggregation != "unet":
                raise ValueError("the lite architecture uses aggregation='unet'")
            if len(self.feature_channels) != 3 or self.feature_stride != 4:
                raise ValueError("lite: feature_channels takes 3 widths and feature_stride must be 4")
            if self.plane_channels < 2:
                raise ValueError("lite: plane_channels must be >= 2 (evidence channels + validity)")

    @property
    def uses_vgg(self) -> bool:
        return self.arch == "paper" and self.aggregation == "unet" and self.use_vgg

    @property
    def size_multiple(self) -> int:
        """Input sides must be a multiple of this (paper U-Net: 2^levels = 16); the lite takes any size."""
        if self.arch == "paper" and self.aggregation == "unet":
            return 2**self.unet_levels
        return 1

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples), safe for JSON and ``torch.load(weights_only=True)``."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {', '.join(unknown)}")
        return cls(**d)


MODEL_PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(name="paper"),
    "paper-stage1": ModelConfig(name="paper-stage1", aggregation="plain", use_vgg=False),
    "lite": ModelConfig(
        name="lite",
        arch="lite",
        aggregation="unet",
        use_vgg=False,
        match_channels=(16,),
        plane_channels=4,
        enc_channels=(48, 48),
        unet_channels=64,
        unet_levels=2,
        vgg_buffer=(),
        dec_channels=(64, 64),
        head_channels=64,
        feature_stride=4,
        feature_channels=(16, 32, 48),
        match_features=24,
        mask_invisible=True,
    ),
}


# lite2: the lite network on an ImageNet MobileNetV2 stem (fine-tuned) with the classical ZNCC evidence
# as an extra per-plane input (its ablations, measured and not shipped: docs/experiments.md).
MODEL_PRESETS["lite2"] = replace(
    MODEL_PRESETS["lite"], name="lite2", backbone="mobilenet_v2", zncc=True, zncc_skip=True
)
# residual: a plane-shared 3D correction added to the classical matcher's logits (learning.residual).
# The correction's grid is the matching grid pooled 6x (stride 12 of the image; 4x up to training step
# 4154): at 640 x 480, N = 4, D = 100 `depth` took 1.66x the classical time with 4x and 1.29x with 6x
# (docs/benchmarks.md); weights files keep the factor they were trained with. From training step 7968
# the neighbours' visible share per plane is a fourth input (res_visibility; its weights start at zero,
# so the resumed network is unchanged at that step): 70-84 % of ScanNet's gross errors fall where the
# true depth is outside the neighbour's view (docs/experiments.md "Where the gross errors are").
MODEL_PRESETS["residual"] = ModelConfig(
    name="residual",
    arch="residual",
    use_vgg=False,
    backbone="mobilenet_v2",
    vgg_buffer=(),
    res_pool=6,
    res_visibility=True,
    # from training step 12351: the plane axis padded by replicating the end planes (zero padding had
    # let the correction learn a prior at both ends of the range; the parameters are the same)
    res_plane_pad="replicate",
    # from training step 18750: the mean score over every neighbour that sees the voxel is a fifth input
    # (its weights start at zero): with the top-k mean alone a spurious match in one of two neighbours
    # looked like a true one, and the error rose from N = 1 to 2 on both real multi-view sets
    res_mean=True,
    # from training step 21,927: the classical posterior's mass on the planes some neighbour sees is a
    # sixth input and gates the correction (a learned gate starting open; the input's weights start at
    # zero): at inference alone that gate cut kinect_ch5's error at N = 2 from 0.543 to 0.426
    # (docs/experiments.md "A gate on the correction where the neighbours do not see")
    res_seen_mass=True,
)


def get_config(config: str | ModelConfig, **overrides: Any) -> ModelConfig:
    """A preset by name (or a config), with field overrides (e.g. ``num_planes=16`` for tests)."""
    if isinstance(config, str):
        if config not in MODEL_PRESETS:
            raise ValueError(f"unknown model preset {config!r}; choose one of: {', '.join(MODEL_PRESETS)}")
        config = MODEL_PRESETS[config]
    return replace(config, **overrides) if overrides else config
