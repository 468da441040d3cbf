"""Training the DeepMVS network (REFERENCE section 3): ``deepmvs train``.

Loss: cross-entropy over the D plane labels, pixels without GT ignored (label -1). Adam with
gradient-norm clipping; stage 1 trains the pretraining network, stage 2 the full network initialised
from stage 1 where parameter names (and shapes) match. Every value lives in the frozen
:class:`TrainConfig`; :data:`PRESETS` holds the paper's two stages and a CPU-sized ``lite`` schedule.

Output folder ``OUT``::

    OUT/config.json                 the resolved TrainConfig (reloaded by ``--resume``)
    OUT/log.csv, OUT/log.jsonl      one row per ``log_every`` steps: loss, accuracy, grad norm, lr,
                                    timings; validation columns every ``val_every`` steps
    OUT/summary.json                last state (step, losses, best validation, files)
    OUT/checkpoints/step_N.pt       model + optimizer + step + RNG state (the last ``keep_checkpoints``)
    OUT/best.pt, OUT/final.pt       exported weights (:func:`deepmvs_cli.weights.save_weights`)

Determinism: a seed fixes the initialisation and the data; batch p of the stream is a pure function of
(seed, p, worker count) (:class:`deepmvs_cli.train_data.TrainStream`), so a resumed run sees exactly
the batches the uninterrupted run would have seen (with the same ``num_workers``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import random
import time
import typing
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import console
from .errors import InputError
from .train_data import (
    SampleOptions,
    SynthOptions,
    TrainStream,
    holdout_batches,
    make_source,
    validation_batches,
)
from .workspace import atomic_path, write_json

LOG_COLUMNS = (
    "step",
    "time_s",
    "lr",
    "loss",
    "acc",
    "within2",
    "grad_norm",
    "step_s",
    "data_s",
    "samples_per_s",
    "val_loss",
    "val_acc",
    "val_geo",
    "val_abs_rel",
    "val_a1",
    "hold_geo",
    "hold_abs_rel",
    "hold_a1",
)
_CKPT_FORMAT = 1


@dataclass(frozen=True)
class TrainConfig:
    """Every training setting. Sampling fields mirror :class:`SampleOptions`; ``synth_*`` fields (and
    ``textures``) mirror :class:`SynthOptions`."""

    name: str = "custom"
    # model and initialisation
    model: str = "lite"  # network preset (deepmvs_cli.network.PRESETS)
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
    # optimisation
    steps: int = 320_000
    batch_size: int = 1
    optimizer: str = "adam"  # adam | adamw
    lr: float = 1e-5
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    schedule: str = "constant"  # constant | cosine (to min_lr_ratio x lr), after a linear warmup
    warmup_steps: int = 0
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0  # max gradient norm (0: no clipping)
    # samples (REFERENCE section 3)
    patch: tuple[int, int] = (64, 64)
    num_planes: int = 100
    min_neighbors: int = 1
    max_neighbors: int = 4
    min_valid: float = 0.8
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
    fixed_range_prob: float = 0.3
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
    textures: str | None = None
    # loop, logging, validation, checkpoints
    seed: int = 0
    num_workers: int = 1
    device: str = "auto"
    amp: bool = False  # bfloat16 autocast on CUDA
    log_every: int = 10
    val_every: int = 500
    val_scenes: int = 8
    val_patch: tuple[int, int] = (128, 160)
    checkpoint_every: int = 500
    keep_checkpoints: int = 3

    def sample_options(self) -> SampleOptions:
        names = {f.name for f in fields(SampleOptions)}
        return SampleOptions(**{k: v for k, v in asdict(self).items() if k in names})

    def synth_options(self) -> SynthOptions:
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

PRESETS: dict[str, TrainConfig] = {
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
# Fine-tuning of ``lite`` (``--init`` its weights) for user-fixed depth ranges: 60 % of the samples take
# a max disparity 1-10x the nearest point (scene in the low planes, as with ``--min-depth 0.5`` indoors),
# and a quarter of the objects are untextured (textureless walls and tables at finite depth, not sky).
PRESETS["lite-wide"] = replace(
    PRESETS["lite"],
    name="lite-wide",
    steps=4000,
    lr=3e-4,
    warmup_steps=100,
    max_disp_wide_prob=0.6,
    synth_plain_prob=0.25,
)


# lite2: the lite network on an ImageNet MobileNetV2 stem with the classical ZNCC evidence as input,
# trained on real posed RGB-D sequences mixed with the synthetic generator (give the data with
# --data posed-rgbd:DIR --data synth; the held-out sequence validates). Real sensor depth has holes, so
# crops need only half their pixels with GT; frames are fitted to 240 x 320 (a 96 x 128 patch then sees
# a sizeable part of the scene; a step costs about 3-4 s on 2 CPU cores) and the neighbours are
# cropped to what a patch samples; the two full-resolution ImageNet blocks stay fixed.
PRESETS["lite2"] = replace(
    PRESETS["lite"],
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
# ablations of lite2 (docs/benchmarks.md): without the ZNCC input; the same network from random weights
PRESETS["lite2-no-zncc"] = replace(PRESETS["lite2"], name="lite2-no-zncc", model="lite2-no-zncc")
PRESETS["lite2-random"] = replace(PRESETS["lite2"], name="lite2-random", backbone_init="random")
PRESETS["lite2-no-skip"] = replace(PRESETS["lite2"], name="lite2-no-skip", model="lite2-no-skip")


# --------------------------------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------------------------------
def lr_at(config: TrainConfig, step: int) -> float:
    """Learning rate for the update that makes step ``step`` (0-based)."""
    if config.warmup_steps > 0 and step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    if config.schedule == "cosine":
        span = max(1, config.steps - config.warmup_steps)
        t = min(1.0, (step - config.warmup_steps) / span)
        lo = config.lr * config.min_lr_ratio
        return lo + 0.5 * (config.lr - lo) * (1.0 + math.cos(math.pi * t))
    return config.lr


def build_network(config: TrainConfig) -> nn.Module:
    """The network preset ``config.model`` with ``num_planes`` = ``config.num_planes``; VGG-19 ImageNet
    weights loaded for the full network when :mod:`deepmvs_cli.weights` can find them."""
    from .network import PRESETS as MODEL_PRESETS
    from .network import build_model

    if config.model not in MODEL_PRESETS:
        raise InputError(f"unknown model preset {config.model!r}; choose one of: {', '.join(MODEL_PRESETS)}")
    model = build_model(config.model, num_planes=config.num_planes)
    if getattr(model.config, "backbone", "cnn") == "mobilenet_v2" and config.backbone_init != "random":
        from .weights import load_mobilenet_v2

        src = None if config.backbone_init == "imagenet" else config.backbone_init
        path = load_mobilenet_v2(model, src)  # a missing file is an error: no silent random start
        console.info(f"train: MobileNetV2 stem initialised from {path}")
    if getattr(model.config, "uses_vgg", False):
        try:
            from .weights import load_vgg19

            load_vgg19(model)
        except Exception as exc:  # noqa: BLE001 - a missing file must not stop stage-2 training silently
            console.warn(f"VGG-19 ImageNet weights not loaded ({exc}); the VGG branch sees random features")
    return model


def forward(model: nn.Module, batch: dict[str, torch.Tensor], crop: bool = False) -> torch.Tensor:
    """(B, D, h, w) logits of a batch. Networks with a VGG branch get the whole reference and the crop
    offset, one sample at a time (the offset is per call); others get the crops only. ``crop`` (lite):
    neighbours cropped to what the patch can sample (:func:`deepmvs_cli.network.crop_neighbors`; the
    same samples, a fraction of the feature work on large frames)."""
    cfg = getattr(model, "config", None)
    if cfg is not None and getattr(cfg, "uses_vgg", False):
        outs = []
        for i in range(batch["ref"].shape[0]):
            top, left = (int(x) for x in batch["crop_offset"][i])
            outs.append(
                model(
                    batch["ref"][i : i + 1],
                    batch["nbrs"][i : i + 1],
                    batch["homographies"][i : i + 1],
                    ref_full=batch["ref_full"][i : i + 1],
                    crop_offset=(top, left),
                )
            )
        return torch.cat(outs)
    nbrs, hom = batch["nbrs"], batch["homographies"]
    if crop and cfg is not None and getattr(cfg, "arch", "") == "lite":
        from .network import crop_neighbors

        nbrs, hom, _ = crop_neighbors(nbrs, hom, tuple(batch["ref"].shape[-2:]), margin=16, align=4)
    return model(batch["ref"], nbrs, hom)


def label_loss(logits: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Cross-entropy over the planes; label -1 ignored."""
    return F.cross_entropy(logits.float(), label, ignore_index=-1)


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def validate(
    model: nn.Module, batches: list[dict[str, torch.Tensor]], device: torch.device
) -> dict[str, float]:
    """Validation of the argmax prediction: loss, label accuracy, geometric error (mean |disp - disp_gt|
    over valid GT, sky included) and the depth metrics abs_rel / a1 (GT at infinity excluded)."""
    from .evaluate import depth_metrics

    was_training = model.training
    model.eval()
    acc: dict[str, list[float]] = {
        "val_loss": [],
        "val_acc": [],
        "val_geo": [],
        "val_abs_rel": [],
        "val_a1": [],
    }
    for b in batches:
        b = _to(b, device)
        logits = forward(model, b)
        acc["val_loss"].append(float(label_loss(logits, b["label"])))
        D = logits.shape[1]
        pred = logits.argmax(1)
        v = b["valid"]
        acc["val_acc"].append(float((pred == b["label"])[v].float().mean()))
        disp = (pred.float() * (b["max_disparity"].view(-1, 1, 1) / (D - 1))).cpu().numpy()
        gt = b["disparity"].cpu().numpy()
        vm = v.cpu().numpy()
        acc["val_geo"].append(float(np.abs(disp - gt)[vm].mean()))
        for i in range(disp.shape[0]):
            with np.errstate(divide="ignore"):
                pd = np.where(disp[i] > 0, 1.0 / np.maximum(disp[i], 1e-12), 0.0)
                gd = np.where(vm[i] & (gt[i] > 0), 1.0 / np.maximum(gt[i], 1e-12), 0.0)
            m = depth_metrics(pd, gd)
            if m.get("n", 0):
                acc["val_abs_rel"].append(m["abs_rel"])
                acc["val_a1"].append(m["a1"])
    if was_training:
        model.train()
    return {k: float(np.mean(x)) if x else float("nan") for k, x in acc.items()}


def _state_dict_of(path: Path) -> dict[str, torch.Tensor]:
    """Parameters from a weights file (weights.save_weights), a training checkpoint or a state_dict."""
    try:
        from .weights import load_weights

        m, _ = load_weights(path)
        return m.state_dict()
    except Exception:  # noqa: BLE001 - not a weights file: try the other formats
        pass
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"--init {path}: not a weights file, checkpoint or state_dict ({exc})") from exc
    if isinstance(obj, dict):
        for k in ("model", "state_dict"):
            if isinstance(obj.get(k), dict):
                return obj[k]
        if all(isinstance(v, torch.Tensor) for v in obj.values()):
            return obj
    raise InputError(f"--init {path}: no parameters found")


def init_from(model: nn.Module, path: Path) -> tuple[list[str], list[str]]:
    """Copy the parameters of ``path`` whose names and shapes match (stage 1 -> stage 2).
    Returns (loaded names, model names left at their initialisation)."""
    src = _state_dict_of(Path(path))
    own = model.state_dict()
    loaded = [k for k, v in src.items() if k in own and tuple(own[k].shape) == tuple(v.shape)]
    own.update({k: src[k] for k in loaded})
    model.load_state_dict(own)
    return loaded, sorted(set(own) - set(loaded))


def export_weights(model: nn.Module, path: Path, meta: dict[str, Any]) -> Path:
    """Write inference weights with :func:`deepmvs_cli.weights.save_weights` (a weights_only torch
    file carrying the network config); a model without a ModelConfig gets a plain state_dict file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model_cpu_state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    if hasattr(model, "config") and hasattr(model.config, "to_dict"):
        try:
            from .weights import save_weights
        except ImportError:
            save_weights = None
        if save_weights is not None:
            save_weights(model, path, meta)
            return path
        payload = {"config": model.config.to_dict(), "state_dict": model_cpu_state, "meta": _jsonable(meta)}
    else:
        payload = {"state_dict": model_cpu_state, "meta": _jsonable(meta)}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


# --- checkpoints -----------------------------------------------------------------------------------
def checkpoint_dir(out: Path) -> Path:
    return Path(out) / "checkpoints"


def list_checkpoints(out: Path) -> list[Path]:
    d = checkpoint_dir(out)
    if not d.is_dir():
        return []
    return sorted((p for p in d.glob("step_*.pt") if p.stem[5:].isdigit()), key=lambda p: int(p.stem[5:]))


def _rng_state() -> dict[str, Any]:
    st = np.random.get_state()
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [st[0], torch.from_numpy(np.asarray(st[1], np.int64)), int(st[2]), int(st[3]), float(st[4])],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def _set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    n = st["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    py = st["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def save_checkpoint(
    out: Path,
    model: nn.Module,
    opt: torch.optim.Optimizer,
    step: int,
    config: TrainConfig,
    extra: dict[str, Any],
) -> Path:
    path = checkpoint_dir(out) / f"step_{step:08d}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": _CKPT_FORMAT,
        "step": int(step),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "model_config": model.config.to_dict() if hasattr(model, "config") else None,
        "optimizer": opt.state_dict(),
        "config": config.to_dict(),
        "rng": _rng_state(),
        "extra": _jsonable(extra),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    for old in list_checkpoints(out)[: -max(1, config.keep_checkpoints)]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ck, dict) or ck.get("format") != _CKPT_FORMAT:
        raise InputError(f"{path} is not a deepmvs training checkpoint")
    return ck


# --- logs ------------------------------------------------------------------------------------------
class TrainLog:
    """``log.csv`` (fixed columns) and ``log.jsonl`` in the output folder; on resume, rows after the
    checkpoint's step are dropped so the logs match the restored state."""

    def __init__(self, out: Path, resume_step: int | None) -> None:
        self.csv_path = Path(out) / "log.csv"
        self.jsonl_path = Path(out) / "log.jsonl"
        if resume_step is None:
            for p in (self.csv_path, self.jsonl_path):
                p.unlink(missing_ok=True)
        else:
            self._truncate(resume_step)
        new = not self.csv_path.exists()
        self._csv = open(self.csv_path, "a", newline="")  # noqa: SIM115 - kept open for the run
        self._writer = csv.DictWriter(self._csv, fieldnames=LOG_COLUMNS, extrasaction="ignore")
        if new:
            self._writer.writeheader()
        self._json = open(self.jsonl_path, "a")  # noqa: SIM115

    def _truncate(self, step: int) -> None:
        if self.csv_path.exists():
            with open(self.csv_path, newline="") as f:
                rows = [
                    r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= step
                ]
            with atomic_path(self.csv_path) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=LOG_COLUMNS, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
        if self.jsonl_path.exists():
            keep = []
            for line in self.jsonl_path.read_text().splitlines():
                try:
                    if int(json.loads(line)["step"]) <= step:
                        keep.append(line)
                except (ValueError, KeyError, TypeError):
                    continue
            with atomic_path(self.jsonl_path) as tmp:
                tmp.write_text("".join(k + "\n" for k in keep))

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow({k: _fmt(row.get(k)) for k in LOG_COLUMNS})
        self._csv.flush()
        self._json.write(json.dumps({k: v for k, v in row.items() if v is not None}) + "\n")
        self._json.flush()

    def close(self) -> None:
        self._csv.close()
        self._json.close()


def _fmt(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


# --------------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    out: str
    steps: int
    resumed_from: int | None
    final_loss: float | None
    validation: dict[str, float]
    best_validation: dict[str, float] | None
    weights: str | None
    best_weights: str | None
    checkpoint: str | None
    seconds: float


def _resolve_resume(out: Path, resume: bool | str | Path) -> Path | None:
    if resume is False or resume is None:
        return None
    if resume is True:
        cks = list_checkpoints(out)
        return cks[-1] if cks else None
    p = Path(resume)
    if not p.is_file():
        raise InputError(f"--resume {p}: no such checkpoint")
    return p


def train(
    config: TrainConfig,
    out: Path,
    *,
    resume: bool | str | Path = False,
    export: Path | None = None,
    model: nn.Module | None = None,
    validation: list[dict[str, torch.Tensor]] | None = None,
) -> TrainResult:
    """Train ``config`` into the folder ``out``.

    Args:
        resume: True: continue from the latest checkpoint in ``OUT/checkpoints`` (a fresh start when there
            is none); a path: that checkpoint; False: start over (existing logs are replaced).
        export: where the final weights go (default ``OUT/final.pt``).
        model: use this network instead of ``build_network(config)`` (tests, custom architectures); it
            must follow :meth:`deepmvs_cli.network.DeepMVSNet.forward`.
        validation: fixed validation batches (default: ``config.val_scenes`` synthetic scenes).

    With ``num_workers > 0`` the data comes from *spawned* loader processes (forked ones deadlock on
    locks held by open3d's and torch's threads), so a script calling this needs the usual
    ``if __name__ == "__main__":`` guard; the CLI has it.
    """
    from .depth import resolve_device

    config.validate()
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ck_path = _resolve_resume(out, resume)
    ck = load_checkpoint(ck_path) if ck_path is not None else None
    if resume is True and ck is None:
        console.info(f"train: no checkpoint in {checkpoint_dir(out)}; starting from step 0")
    if ck is not None:
        _warn_config_changes(TrainConfig.from_dict(ck["config"]), config)

    random.seed(config.seed)
    np.random.seed(config.seed % 2**32)
    torch.manual_seed(config.seed)
    device = resolve_device(config.device)
    if model is None:
        model = build_network(config)
    model.to(device)
    model.train()
    if config.init and ck is None:
        loaded, left = init_from(model, Path(config.init))
        console.info(
            f"train: initialised {len(loaded)} tensors from {config.init}; {len(left)} left as initialised"
        )
    if config.freeze:
        frozen = [n for n, p in model.named_parameters() if n.startswith(tuple(config.freeze))]
        if not frozen:
            raise InputError(f"freeze {list(config.freeze)}: no parameter name starts with these prefixes")
        for n, p in model.named_parameters():
            if n in frozen:
                p.requires_grad_(False)
        console.info(f"train: {len(frozen)} parameter tensors frozen ({', '.join(config.freeze)})")
    params = [p for p in model.parameters() if p.requires_grad]
    opt_cls = torch.optim.AdamW if config.optimizer == "adamw" else torch.optim.Adam
    opt = opt_cls(params, lr=config.lr, betas=tuple(config.betas), weight_decay=config.weight_decay)
    step = 0
    extra: dict[str, Any] = {}
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        _set_rng_state(ck["rng"])
        step = int(ck["step"])
        extra = dict(ck.get("extra") or {})
        if extra.get("num_workers") not in (None, config.num_workers):
            console.warn(
                f"resuming with num_workers={config.num_workers} (checkpoint: {extra['num_workers']}): "
                "the data stream continues, but not batch-for-batch as the original run"
            )
        console.info(f"train: resumed from {ck_path} at step {step}")
    write_json(out / "config.json", config.to_dict())

    sample_opt, synth_opt = config.sample_options(), config.synth_options()
    if validation is None and config.val_scenes > 0 and config.val_every > 0:
        console.info(f"train: building {config.val_scenes} fixed synthetic validation samples")
        validation = validation_batches(sample_opt, synth_opt, config.val_scenes, config.val_patch)
    validation = validation or []
    holdout = _holdout_batches(config, sample_opt) if config.holdout else []

    log = TrainLog(out, step if ck is not None else None)
    best = extra.get("best_validation")
    best_path = out / "best.pt"
    last_val: dict[str, float] = extra.get("last_validation") or {}
    last_ckpt: Path | None = ck_path
    window: dict[str, list[float]] = {
        "loss": [],
        "acc": [],
        "within2": [],
        "grad_norm": [],
        "data_s": [],
        "step_s": [],
    }
    final_loss = None

    def checkpoint() -> None:
        nonlocal last_ckpt
        last_ckpt = save_checkpoint(
            out,
            model,
            opt,
            step,
            config,
            {
                "num_workers": config.num_workers,
                "best_validation": best,
                "last_validation": last_val,
                "elapsed_s": extra.get("elapsed_s", 0.0) + time.perf_counter() - t_start,
            },
        )
        write_json(
            out / "summary.json",
            {
                "step": step,
                "steps": config.steps,
                "checkpoint": str(last_ckpt),
                "validation": last_val,
                "best": best,
            },
        )

    def run_validation() -> None:
        nonlocal best, last_val
        if not validation and not holdout:
            return
        last_val = validate(model, validation, device)
        if holdout:
            hv = validate(model, holdout, device)
            last_val.update({f"hold_{k[4:]}": v for k, v in hv.items() if k[4:] in ("geo", "abs_rel", "a1")})
        row = {"step": step, "time_s": round(time.perf_counter() - t_start, 2), **last_val}
        log.write(row)
        key = "val_abs_rel" if math.isfinite(last_val.get("val_abs_rel", float("nan"))) else "val_loss"
        if math.isfinite(last_val.get("hold_abs_rel", float("nan"))):
            key = "hold_abs_rel"  # real held-out data decides the best weights when there is some
        if best is None or last_val[key] < best.get(key, float("inf")):
            best = {**last_val, "step": step}
            export_weights(
                model, best_path, {"train_config": config.to_dict(), "step": step, "validation": last_val}
            )
        console.info(
            f"train: step {step} validation loss {last_val['val_loss']:.4f} acc {last_val['val_acc']:.3f} "
            f"geo {last_val['val_geo']:.4f} abs_rel {last_val['val_abs_rel']:.4f}"
            + (f"; held-out {config.holdout} abs_rel {last_val['hold_abs_rel']:.4f}" if holdout else "")
        )

    loader = None
    if step < config.steps:
        excl = (config.holdout,) if config.holdout else ()
        sources = [make_source(s, sample_opt, synth_opt, config.seed, exclude=excl) for s in config.data]
        stream = TrainStream(
            sources,
            sample_opt,
            config.batch_size,
            config.seed,
            start=step,
            reuse=config.synth_reuse,
            weights=config.data_weights,
        )
        loader = torch.utils.data.DataLoader(
            stream,
            batch_size=None,
            num_workers=config.num_workers,
            pin_memory=device.type == "cuda",
            prefetch_factor=2 if config.num_workers > 0 else None,
            persistent_workers=False,
            # forked workers deadlock on locks held by open3d's / torch's threads in the parent
            multiprocessing_context="spawn" if config.num_workers > 0 else None,
        )
    use_amp = config.amp and device.type == "cuda"
    interactive = console.console.is_terminal
    try:
        with console.progress() as prog:
            task = prog.add_task("train", total=config.steps, completed=step)
            it = iter(loader) if loader is not None else None
            t_prev = time.perf_counter()
            while step < config.steps:
                assert it is not None
                t0 = time.perf_counter()
                batch = _to(next(it), device)
                t1 = time.perf_counter()
                lr = lr_at(config, step)
                for g in opt.param_groups:
                    g["lr"] = lr
                with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
                    logits = forward(model, batch, crop=config.crop_neighbors)
                loss = label_loss(logits, batch["label"])
                if not torch.isfinite(loss):
                    console.warn(f"train: non-finite loss at step {step}; update skipped")
                    step += 1
                    continue
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip > 0:
                    gn = float(torch.nn.utils.clip_grad_norm_(params, config.grad_clip))
                else:
                    gn = float(torch.nn.utils.clip_grad_norm_(params, float("inf")))
                opt.step()
                step += 1
                with torch.no_grad():
                    pred = logits.argmax(1)
                    lab = batch["label"]
                    ok = lab >= 0
                    window["acc"].append(float((pred == lab)[ok].float().mean()))
                    window["within2"].append(float(((pred - lab).abs() <= 2)[ok].float().mean()))
                final_loss = loss.item()
                window["loss"].append(final_loss)
                window["grad_norm"].append(gn)
                now = time.perf_counter()
                window["data_s"].append(t1 - t0)
                window["step_s"].append(now - t_prev)
                t_prev = now
                prog.update(task, advance=1, description=f"train loss {final_loss:.3f}")
                if step % config.log_every == 0 or step == config.steps:
                    row = {k: float(np.mean(v)) for k, v in window.items() if v}
                    row.update(
                        step=step,
                        time_s=round(now - t_start, 2),
                        lr=lr,
                        samples_per_s=config.batch_size / max(row.get("step_s", 1e-9), 1e-9),
                    )
                    log.write(row)
                    if not interactive and step % (5 * config.log_every) == 0:
                        console.info(
                            f"train: step {step}/{config.steps} loss {row['loss']:.4f} acc {row['acc']:.3f} "
                            f"lr {lr:.2e} {row['step_s']:.2f} s/step (data {row['data_s']:.2f} s)"
                        )
                    window = {k: [] for k in window}
                if config.val_every > 0 and step % config.val_every == 0:
                    run_validation()
                if config.checkpoint_every > 0 and step % config.checkpoint_every == 0:
                    checkpoint()
    except KeyboardInterrupt:
        if step > 0 and (last_ckpt is None or not last_ckpt.name.endswith(f"{step:08d}.pt")):
            checkpoint()
            console.info(f"train: interrupted; checkpoint {last_ckpt} (rerun with --resume)")
        log.close()
        raise
    if (validation or holdout) and (config.val_every <= 0 or step % config.val_every != 0 or not last_val):
        run_validation()
    if last_ckpt is None or not last_ckpt.name.endswith(f"{step:08d}.pt"):
        checkpoint()
    log.close()
    weights = export_weights(
        model,
        Path(export) if export else out / "final.pt",
        {"train_config": config.to_dict(), "step": step, "validation": last_val},
    )
    res = TrainResult(
        out=str(out),
        steps=step,
        resumed_from=int(ck["step"]) if ck is not None else None,
        final_loss=final_loss,
        validation=last_val,
        best_validation=best,
        weights=str(weights),
        best_weights=str(best_path) if best_path.exists() else None,
        checkpoint=str(last_ckpt) if last_ckpt else None,
        seconds=time.perf_counter() - t_start,
    )
    write_json(out / "summary.json", asdict(res))
    return res


def _holdout_batches(config: TrainConfig, sample_opt: SampleOptions) -> list[dict[str, torch.Tensor]]:
    """Validation batches cut from the held-out posed-rgbd sequence ``config.holdout``."""
    for spec in config.data:
        kind, _, rest = spec.partition(":")
        if kind != "posed-rgbd" or not rest:
            continue
        root = Path(rest)
        if (root / "K.txt").is_file() and root.name == config.holdout:
            raise InputError(
                f"holdout {config.holdout}: it is the only sequence of {spec}; nothing left to train on"
            )
        if (root / config.holdout / "K.txt").is_file():
            console.info(f"train: validating on the held-out sequence {root / config.holdout}")
            return holdout_batches(
                root, config.holdout, sample_opt, config.holdout_samples, config.val_patch, config.seed
            )
    raise InputError(
        f"holdout {config.holdout!r}: no posed-rgbd data source holds a sequence folder of that name"
    )


_DATA_FIELDS = {f.name for f in fields(SampleOptions)} | {"seed", "batch_size", "data", "synth_reuse"}


def _warn_config_changes(old: TrainConfig, new: TrainConfig) -> None:
    a, b = old.to_dict(), new.to_dict()
    changed = sorted(k for k in a if a[k] != b.get(k))
    if changed:
        console.info(f"train: settings changed since the checkpoint: {', '.join(changed)}")
    data_changed = [k for k in changed if k in _DATA_FIELDS or k.startswith("synth_")]
    if data_changed:
        console.warn(
            f"resuming with different data settings ({', '.join(data_changed)}): not a replay of the run"
        )
