"""Training settings: :class:`TrainConfig`, the :data:`TRAIN_PRESETS` and how ``deepmvs train`` resolves them.

Torch-free (the CLI imports it for ``--help``); :mod:`deepmvs_cli.learning.train` runs the training. The
fields that ``deepmvs train`` exposes as flags carry their declaration (:func:`cli_field`); every
other value is set with ``--set KEY=VALUE``.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core import console
from ..core.errors import InputError
from ..core.settings import DEVICES, cli_field

if TYPE_CHECKING:
    from .sampling import SampleOptions
    from .synth_source import SynthOptions


@dataclass(frozen=True)
class TrainConfig:
    """Every training setting. Sampling fields mirror :class:`SampleOptions`; ``synth_*`` fields (and
    ``textures``) mirror :class:`SynthOptions`."""

    name: str = "custom"
    # model and initialisation
    model: str = "lite"  # network preset (learning.model_config.MODEL_PRESETS)
    init: str | None = None  # weights / checkpoint to initialise from where names match (stage 2)
    # MobileNetV2 stems: "imagenet" (torchvision's checkpoint, see weights.load_mobilenet_v2), "random",
    # or the path of a torchvision MobileNetV2 state_dict
    backbone_init: str = "imagenet"
    freeze: tuple[str, ...] = ()  # parameter-name prefixes kept fixed (e.g. the first ImageNet blocks)
    # data
    data: tuple[str, ...] = ("synth",)  # synth | mvs-synth:DIR | demon:DIR | colmap:WS:GT_DIR
    data_weights: tuple[float, ...] | None = None
    holdout: str | None = None  # a posed-rgbd sequence (folder name) kept out of training, validated on
    holdout_samples: int = 12
    # residual runs: also score the held-out frames with neighbours drawn from every overlapping frame
    # (benchmarks/holdout_wide.py's "wide"), where the multi-view sets' gross errors lie
    holdout_wide: bool = False
    # optimisation
    steps: int = cli_field(320_000, "--steps", min=0, help="Optimisation steps.")
    batch_size: int = cli_field(1, "--batch-size", min=1, help="Samples per step.")
    optimizer: str = "adam"  # adam | adamw
    lr: float = cli_field(1e-5, "--lr", min=0, min_open=True, help="Peak learning rate.")
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    schedule: str = "constant"  # constant | cosine (to min_lr_ratio x lr), after a linear warmup
    warmup_steps: int = 0
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0  # max gradient norm (0: no clipping)
    # loss weight of the pixels whose label plane no neighbour sees (1: every pixel alike); the
    # cross-entropy stays a weighted mean (:func:`deepmvs_cli.learning.validation.label_loss`)
    unseen_weight: float = 1.0
    # weight of the mean squared correction logit in the loss (``residual`` only; 0: off): a penalty
    # that keeps the learned correction from replacing the classical evidence (it spanned ~28 logits
    # against the evidence's 4-10, and the shipped weights scale it by 0.7 at inference)
    correction_l2: float = 0.0
    # exponential moving average of the weights (0: none); validation, best.pt and the final weights
    # use the average, the optimiser the live weights (decay min(d, (1 + step) / (10 + step)))
    ema_decay: float = 0.0
    # samples (REFERENCE section 3)
    patch: tuple[int, int] = (64, 64)
    num_planes: int = 100
    plane_range: tuple[int, int] | None = None  # per-batch random D (residual: any D works)
    sequence_weighting: str = "frames"  # posed-rgbd: "frames" (proportional) or "sqrt"
    min_neighbors: int = 1
    max_neighbors: int = 4
    min_valid: float = 0.8
    crop_position: str = "uniform"  # "cover": a frame's border rows as often in a crop as its interior
    max_disp_mean: float = 1.2
    max_disp_std: float = 0.2
    max_disp_clip: tuple[float, float] = (0.8, 2.0)
    max_disp_quantile: float = 1.0
    max_disp_wide_prob: float = 0.0
    max_disp_wide: tuple[float, float] = (1.0, 10.0)
    image_size: tuple[int, int] | None = None  # (H, W) resize of file datasets
    photometric: bool = True
    aug_gain: tuple[float, float] = (0.7, 1.35)
    aug_channel: float = 0.08
    aug_gamma: tuple[float, float] = (0.8, 1.25)
    aug_offset: float = 0.04
    aug_noise: float = 0.02
    aug_blur: float = 0.15
    select_points: int = 1000
    select_min_overlap: float = 0.3
    select_min_baseline: float = 0.01
    select_pool: int = 2
    select_wide_prob: float = 0.0
    fixed_range_prob: float = 0.3
    mirror_prob: float = 0.0  # left-right mirrored samples (sampling.SampleOptions.mirror_prob)
    aug_shade_prob: float = 0.0  # smooth shadows shared by the views (sampling.SampleOptions)
    aug_shade_min: tuple[float, float] = (0.12, 0.5)
    fixed_range: tuple[float, float] = (0.5, 4.0)
    crop_neighbors: bool = False  # lite: crop each neighbour to the region the patch can warp from
    # synthetic generator
    synth_size: tuple[int, int] = (240, 320)
    synth_views: tuple[int, int] = (4, 8)
    synth_extra_views: tuple[int, int] = (2, 5)
    synth_spread_deg: tuple[float, float] = (4.0, 60.0)
    synth_jitter: float = 0.12
    synth_rotate_deg: float = 6.0
    synth_zoom: tuple[float, float] = (0.8, 1.25)
    synth_room_prob: float = 0.35
    synth_photo_prob: float = 0.6
    synth_mix_prob: float = 0.3
    synth_pattern_prob: float = 0.15
    synth_low_contrast_prob: float = 0.15
    synth_plain_prob: float = 0.0
    synth_supersample: int = 2
    synth_reuse: int = 4
    textures: str | None = cli_field(
        None,
        "--textures",
        type="dir",
        exists=True,
        help="A folder of photos used as synthetic textures (besides scikit-image's samples).",
    )
    # loop, logging, validation, checkpoints
    seed: int = cli_field(0, "--seed", help="Seed of the initialisation and the data.")
    num_workers: int = cli_field(1, "--workers", min=0, help="Data loader workers.")
    device: str = cli_field("auto", "--device", choices=DEVICES, help="Where training runs.")
    amp: bool = False  # bfloat16 autocast on CUDA
    log_every: int = 10
    val_every: int = cli_field(500, "--val-every", min=0, help="Validate every N steps (0: never).")
    val_scenes: int = 8
    val_patch: tuple[int, int] = (128, 160)
    # the held-out samples' size (None: val_patch); the residual preset scores whole frames, so the CRF
    # sees the product's scale (its result on crops did not rank checkpoints as DeMoN dev did)
    holdout_patch: tuple[int, int] | None = None
    checkpoint_every: int = 500
    keep_checkpoints: int = 3

    def sample_options(self) -> SampleOptions:
        from .sampling import SampleOptions

        names = {f.name for f in fields(SampleOptions)}
        return SampleOptions(**{k: v for k, v in asdict(self).items() if k in names})

    def synth_options(self) -> SynthOptions:
        from .synth_source import SynthOptions

        names = {f.name for f in fields(SynthOptions)}
        kw = {k[6:]: v for k, v in asdict(self).items() if k.startswith("synth_") and k[6:] in names}
        return SynthOptions(textures=self.textures, **kw)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown training settings: {', '.join(unknown)}")
        return cls(**{k: _coerce(cls, k, v) for k, v in d.items()})

    def replace(self, **changes: Any) -> TrainConfig:
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise InputError(f"unknown training settings: {', '.join(unknown)} (see `deepmvs train --list`)")
        return dataclasses.replace(self, **{k: _coerce(type(self), k, v) for k, v in changes.items()})

    def validate(self) -> None:
        if self.steps < 0 or self.batch_size < 1 or self.lr <= 0:
            raise InputError("steps must be >= 0, batch_size >= 1 and lr > 0")
        if not 1 <= self.min_neighbors <= self.max_neighbors:
            raise InputError("need 1 <= min_neighbors <= max_neighbors")
        if self.optimizer not in ("adam", "adamw") or self.schedule not in ("constant", "cosine"):
            raise InputError("optimizer must be adam|adamw and schedule constant|cosine")
        if not 0.0 <= self.ema_decay < 1.0:
            raise InputError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not self.unseen_weight > 0.0:
            raise InputError(f"unseen_weight must be > 0, got {self.unseen_weight}")
        if not self.correction_l2 >= 0.0:
            raise InputError(f"correction_l2 must be >= 0, got {self.correction_l2}")
        if self.crop_position not in ("uniform", "cover"):
            raise InputError(f"crop_position must be uniform or cover, got {self.crop_position!r}")
        if self.num_planes < 2 or min(self.patch) < 8:
            raise InputError("num_planes must be >= 2 and the patch at least 8 x 8")
        if self.data_weights is not None and len(self.data_weights) != len(self.data):
            raise InputError(
                f"{self.name}: data_weights {list(self.data_weights)} need one weight per data source, got "
                f"{len(self.data)} ({', '.join(self.data)}); e.g. --data posed-rgbd:DIR --data synth, or "
                "--set data_weights=none"
            )


def _coerce(cls: type, name: str, value: Any) -> Any:
    """JSON lists -> tuples; strings from ``--set key=value`` -> the field's type."""
    hint = typing.get_type_hints(cls)[name]
    args = typing.get_args(hint)
    is_tuple = (
        hint is tuple or typing.get_origin(hint) is tuple or any(typing.get_origin(a) is tuple for a in args)
    )
    if isinstance(value, str):
        s = value.strip()
        if s.lower() in ("none", "null") and type(None) in args:
            return None
        if is_tuple:
            parts = (
                [p for p in s.replace("x", ",").split(",") if p.strip()] if name != "data" else s.split(",")
            )
            elem = _tuple_elem(hint)
            try:
                return tuple(elem(p.strip()) for p in parts)
            except ValueError as exc:
                raise InputError(f"{name}: expected values like 96x128 or 1,4, got {value!r}") from exc
        base = next((a for a in (args or (hint,)) if a is not type(None)), str)
        if base is bool:
            if s.lower() in ("1", "true", "yes", "on"):
                return True
            if s.lower() in ("0", "false", "no", "off"):
                return False
            raise InputError(f"{name}: expected true/false, got {value!r}")
        try:
            return base(s) if base in (int, float, str) else s
        except ValueError as exc:
            raise InputError(f"{name}: expected {base.__name__}, got {value!r}") from exc
    if isinstance(value, list):
        return tuple(value)
    return value


def _tuple_elem(hint: Any) -> type:
    for t in (hint, *typing.get_args(hint)):
        a = typing.get_args(t)
        if typing.get_origin(t) is tuple and a:
            return a[0] if a[0] in (int, float, str) else str
    return str


# REFERENCE section 3, stage 1: pretraining network, Adam 1e-5, clip 1.0, 320k iterations, batch 1.
_PAPER_STAGE1 = TrainConfig(
    name="paper-stage1",
    model="paper-stage1",
    steps=320_000,
    batch_size=1,
    lr=1e-5,
    grad_clip=1.0,
    patch=(64, 64),
    synth_size=(360, 480),
    val_patch=(64, 64),
    val_every=5000,
    checkpoint_every=5000,
    log_every=50,
    num_workers=4,
)

TRAIN_PRESETS: dict[str, TrainConfig] = {
    "paper-stage1": _PAPER_STAGE1,
    # Stage 2: full network initialised from stage 1 (--init), Adam 1e-6, clip 0.1, 320k iterations.
    "paper-stage2": replace(_PAPER_STAGE1, name="paper-stage2", model="paper", lr=1e-6, grad_clip=0.1),
    # CPU-sized: the lite network (matching at 1/4 resolution), Adam 5e-4 with warmup and cosine decay,
    # batch 4 of 96 x 128 crops from 192 x 256 synthetic renders (about 1-2 s per step on 2 CPU cores).
    "lite": TrainConfig(
        name="lite",
        model="lite",
        steps=4000,
        batch_size=4,
        lr=5e-4,
        schedule="cosine",
        warmup_steps=200,
        min_lr_ratio=0.05,
        grad_clip=1.0,
        patch=(96, 128),
        synth_size=(192, 256),
        val_patch=(96, 128),
        val_scenes=12,
        val_every=250,
        checkpoint_every=250,
        log_every=10,
        num_workers=1,
    ),
}


# lite2: the lite network on an ImageNet MobileNetV2 stem with the classical ZNCC evidence as input,
# trained on real posed RGB-D sequences mixed with the synthetic generator (give the data with
# --data posed-rgbd:DIR --data synth; the held-out sequence validates). Real sensor depth has holes, so
# crops need only half their pixels with GT; frames are fitted to 240 x 320 (a 96 x 128 patch then sees
# a sizeable part of the scene; a step costs about 3-4 s on 2 CPU cores) and the neighbours are
# cropped to what a patch samples; the two full-resolution ImageNet blocks stay fixed.
TRAIN_PRESETS["lite2"] = replace(
    TRAIN_PRESETS["lite"],
    name="lite2",
    model="lite2",
    data=("synth",),
    data_weights=(0.7, 0.3),
    holdout="sun3d_studyroom_b",
    freeze=("mobilenet.features.0.", "mobilenet.features.1."),  # the full-resolution ImageNet blocks
    steps=700,
    lr=5e-4,
    warmup_steps=100,
    min_valid=0.5,
    image_size=(240, 320),
    crop_neighbors=True,
    max_disp_wide_prob=0.3,
    synth_plain_prob=0.2,
    val_scenes=4,
    holdout_samples=10,
    val_every=200,
    checkpoint_every=50,
)


# residual: a zero-initialised, plane-shared correction on top of the classical evidence (docs/network.md).
# About 7 samples/s on the 2 CPU cores at 96 x 128 (8x lite2); half the samples synthetic (unlimited
# scenes), the other half every real sequence but the two held out, whose 20 fixed samples each are
# scored after the product's guided aggregation and CRF next to the classical pipeline's score.
TRAIN_PRESETS["residual"] = replace(
    TRAIN_PRESETS["lite2"],
    name="residual",
    model="residual",
    # from step 2330: real 0.6 / synthetic 0.4 and 40 % untextured synthetic objects (was 0.5 / 0.5 and
    # 20 %): by step 2000 the sky was answered at infinity but so were some textureless indoor
    # surfaces (ScanNet abs_rel 0.235 classical -> 0.322), docs/model-card.md
    data_weights=(0.6, 0.4),
    synth_plain_prob=0.4,
    holdout="sun3d_studyroom_b,tum_fr3_cabinet",
    holdout_samples=20,
    val_patch=(192, 256),
    holdout_patch=(480, 640),  # whole frames (docs/experiments.md "Logit scale")
    # from stop 38 (step 28000 legs): the wide held-out score at every validation; every leg from
    # 28000 drifted there long before the best-neighbour score moved (docs/experiments.md)
    holdout_wide=True,
    plane_range=(48, 128),
    sequence_weighting="sqrt",  # 7-Scenes is 63 % of the real frames
    image_size=(480, 640),  # the product's scale (maps up to 0.52 MP), not lite2's 240 x 320
    synth_size=(360, 480),
    freeze=("mobilenet.features.0.", "mobilenet.features.1."),
    crop_neighbors=False,
    # 20,000 until step 18750, then a second leg to 26,000 with the fifth input (res_mean) and the
    # classical top-k of N - 1: the cosine stretched, so the rate rises from 1.8e-5 to 6.6e-5 there;
    # from step 22,4xx a third leg to 28,000 with the sixth input and the gate (res_seen_mass): the rate
    # rises from 2.9e-5 to 6.6e-5 again; from step 28000 a fourth leg to 34,000 with larger crops
    steps=34_000,
    lr=3e-4,
    warmup_steps=200,
    min_lr_ratio=0.05,
    val_scenes=4,
    val_every=500,
    checkpoint_every=250,
    max_disp_wide_prob=0.3,
    # from step 3325: batch-8 steps at lr 3e-4 move the held-out score by +-0.01 between validations
    ema_decay=0.999,
    # from step 8935: a third of the real samples draw their neighbours from every frame that passes the
    # overlap rule, not the best N + 2: the network had learned that planes no neighbour sees are
    # unlikely, and sent pixels whose true point is out of view too far (docs/experiments.md); from step
    # 11872 every real sample does (labels at a plane no neighbour sees: 2 % of the pixels with the best
    # N + 2, 6 % at 0.3, 13 % at 1.0; ScanNet 20 %, kinect_ch5 at N = 1 over 50 %)
    select_wide_prob=1.0,
    # from step 12258: crops cover a frame's border rows and columns as often as its interior (uniform
    # origins covered the outermost row 96x less often; the multi-view sets' gross errors lie there)
    crop_position="cover",
    # from step 16500: neighbours seeing at least 10 % of the reference's points qualify (was 30 %).
    # `select` keeps every view that shares a sparse point, so sparse sets give neighbours that see
    # little of the reference; with 30 % the network never met them (7-Scenes: 217 instead of 163
    # candidate frames per reference, mean share 0.51 instead of 0.60; TartanAir 18 instead of 12;
    # the other sequences unchanged)
    select_min_overlap=0.1,
    # from step 28000: crops of 192 x 256 in batches of 4 (was 96 x 128 in batches of 8: twice the
    # pixels per step). With the correction on the matching grid pooled 6x, a 96 x 128 crop gave the
    # 3D network an 8 x 11 grid, every cell within two of its zero-padded border, while the product
    # runs it on whole frames (40 x 53 at 480 x 640); now 16 x 22. (28000 -> 28500 tried
    # ``unseen_weight=3``: held-out 0.2209 against 0.2176 at 28000; the held-out pixels no neighbour
    # sees were already answered better than classical's, the excess gross errors lie where some
    # neighbour sees: benchmarks/holdout_wide.py, docs/experiments.md)
    patch=(192, 256),
    batch_size=4,
)


def parse_sets(items: tuple[str, ...] | list[str]) -> dict[str, str]:
    """``--set KEY=VALUE`` items -> {key: raw value} (dashes in keys become underscores)."""
    out = {}
    for it in items:
        key, sep, value = it.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {it!r}: write KEY=VALUE (e.g. --set patch=96x128)")
        out[key.strip().replace("-", "_")] = value
    return out


def resolve_config(
    out: Path,
    preset: str | None = None,
    resuming: bool = False,
    changes: dict[str, Any] | None = None,
    sets: dict[str, str] | None = None,
) -> TrainConfig:
    """The configuration of a ``deepmvs train`` run into ``out``.

    Resuming without ``preset`` reloads ``OUT/config.json`` (the run's own settings); otherwise the
    named preset (default ``lite``). Then ``changes`` (typed values: flags) and ``sets`` (strings:
    ``--set``) are applied, in that order.
    """
    saved = Path(out) / "config.json"
    if resuming and preset is None and saved.is_file():
        try:
            config = TrainConfig.from_dict(json.loads(saved.read_text()))
        except (OSError, ValueError) as exc:
            raise InputError(f"{saved} is unreadable ({exc}); pass --preset to start from a preset") from exc
        console.info(f"train: settings from {saved}")
    else:
        name = preset or "lite"
        if name not in TRAIN_PRESETS:
            raise InputError(f"unknown preset {name!r}; choose one of: {', '.join(TRAIN_PRESETS)}")
        config = TRAIN_PRESETS[name]
    config = config.replace(**(changes or {})).replace(**(sets or {}))
    if config.model == "paper" and not config.init and not resuming:
        console.warn(
            "paper-stage2 without --init trains the full network from scratch (the paper starts from stage 1)"
        )
    return config
