"""The network on a batch (forward, label loss) and validation: the validation stream, the held-out
sequences, and the maps after the CRF next to the classical matcher's."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core import console
from ..core.errors import InputError
from ..mvs.sweep import disparity_to_label
from .sampling import SampleOptions
from .streams import holdout_batches
from .train_config import TrainConfig


def forward(model: nn.Module, batch: dict[str, torch.Tensor], crop: bool = False) -> torch.Tensor:
    """(B, D, h, w) logits of a batch. Networks with a VGG branch get the whole reference and the crop
    offset, one sample at a time (the offset is per call); others get the crops only. ``crop`` (lite):
    neighbours cropped to what the patch can sample (:func:`deepmvs_cli.learning.network.crop_neighbors`; the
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
        from .grids import crop_neighbors

        nbrs, hom, _ = crop_neighbors(nbrs, hom, tuple(batch["ref"].shape[-2:]), margin=16, align=4)
    return model(batch["ref"], nbrs, hom)


def label_loss(logits: torch.Tensor, label: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy over the planes; label -1 ignored. With a (B, H, W) per-pixel ``weight``, the
    weighted mean over the labelled pixels."""
    if weight is None:
        return F.cross_entropy(logits.float(), label, ignore_index=-1)
    per_pixel = F.cross_entropy(logits.float(), label, ignore_index=-1, reduction="none")
    w = weight * (label >= 0)
    return (per_pixel * w).sum() / w.sum().clamp_min(1e-12)


def unseen_labels(label: torch.Tensor, homographies: torch.Tensor, nbr_hw: tuple[int, int]) -> torch.Tensor:
    """(B, H, W) labels, (B, N, D, 3, 3) homographies (reference pixel -> neighbour pixel, array-index
    pixel centres) -> (B, H, W) bool: the pixel's point at its label plane falls outside every
    neighbour (behind it or off its image), so no neighbour sees the answer. Unlabelled pixels: False.
    The training loss's test, from the batch alone (any network); :func:`unseen_mask` is the
    validation's, from the classical matcher's visible share (which also needs half a ZNCC window
    inside the neighbour), so the two differ along the neighbours' frame edges."""
    B, H, W = label.shape
    hn, wn = nbr_hw
    ok = label >= 0
    lab = label.clamp_min(0)
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).to(label.device)  # (H, W, 3)
    seen = torch.zeros_like(ok)
    for n in range(homographies.shape[1]):
        hom = homographies[:, n].double()  # (B, D, 3, 3)
        h = hom[torch.arange(B, device=label.device)[:, None, None], lab]  # (B, H, W, 3, 3)
        q = (h @ pix[None, ..., None])[..., 0]  # (B, H, W, 3)
        z = q[..., 2]
        front = z > 1e-9
        x = q[..., 0] / torch.where(front, z, torch.ones_like(z))
        y = q[..., 1] / torch.where(front, z, torch.ones_like(z))
        seen |= front & (x >= -0.5) & (x <= wn - 0.5) & (y >= -0.5) & (y <= hn - 0.5)
    return ok & ~seen


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def validate(
    model: nn.Module, batches: list[dict[str, torch.Tensor]], device: torch.device
) -> dict[str, float]:
    """Validation of the argmax prediction: loss, label accuracy, geometric error (mean |disp - disp_gt|
    over valid GT, sky included) and the depth metrics abs_rel / a1 (GT at infinity excluded)."""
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
        b = to_device(b, device)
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
            m = _disparity_metrics(disp[i], gt[i], vm[i])
            if m is not None:
                acc["val_abs_rel"].append(m["abs_rel"])
                acc["val_a1"].append(m["a1"])
    if was_training:
        model.train()
    return {k: float(np.mean(x)) if x else float("nan") for k, x in acc.items()}


def _disparity_metrics(disp: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float] | None:
    """abs_rel, a1 ... of a predicted disparity map against the GT disparity where ``valid`` (GT at
    infinity excluded; a prediction of 0 counts as the far end); None when no pixel is scored."""
    from ..evaluation.metrics import depth_metrics

    with np.errstate(divide="ignore"):
        pd = np.where(disp > 0, 1.0 / np.maximum(disp, 1e-12), 0.0)
        gd = np.where(valid & (gt > 0), 1.0 / np.maximum(gt, 1e-12), 0.0)
    m = depth_metrics(pd, gd)
    return m if m.get("n", 0) else None


DARK_GREY = 0.1  # mean grey (in [0, 1], 7 x 7 pixels) below which a pixel counts as dark


def dark_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) pixels whose 7 x 7 mean grey (``rgb`` uint8) is below :data:`DARK_GREY`: shadows and
    unlit corners, where the shipped correction did worse than the classical evidence while it did
    better at every other brightness (docs/experiments.md "Dark pixels, mirrored samples and shadows")."""
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    return cv2.blur(grey, (7, 7)) < DARK_GREY


def depth_errors(disp: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-pixel |z - z_gt| / z_gt of predicted and GT disparities (GT > 0); inf where disp is 0."""
    d, g = disp.astype(np.float64), gt.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, np.abs(g - d) / np.maximum(d, 1e-300), np.inf)


def gross_share(disp: np.ndarray, gt: np.ndarray, valid: np.ndarray, limit: float = 0.5) -> float | None:
    """Share of the pixels with a finite GT depth (``valid``, GT disparity > 0) whose predicted depth is
    off by more than ``limit`` of the GT depth (a prediction at infinity counts as off): the gross
    errors, which on ScanNet rose while abs_rel on the held-out sequences did not move (docs/experiments.md
    "Where the gross errors are"). None when no pixel is scored."""
    scored = valid & (gt > 0)
    n = int(scored.sum())
    if n == 0:
        return None
    d, g = disp[scored].astype(np.float64), gt[scored].astype(np.float64)
    # |1/d - 1/g| / (1/g) = |g - d| / d, and infinite (off) where d = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(d > 0, np.abs(g - d) / np.maximum(d, 1e-300), np.inf)
    return float((rel > limit).sum() / n)


def far_share(disp: np.ndarray, gt: np.ndarray, valid: np.ndarray, plane_step: float) -> float | None:
    """Share of the pixels with a finite GT depth (``valid``, GT disparity > 0) whose predicted
    disparity rounds to plane 0 (infinity, below half a plane step): surfaces sent to the sky, the
    failure abs_rel alone hides when it is rare. None when no pixel is scored."""
    scored = valid & (gt > 0)
    n = int(scored.sum())
    if n == 0:
        return None
    return float(((disp < 0.5 * plane_step) & scored).sum() / n)


def holdout_names(config: TrainConfig) -> tuple[str, ...]:
    """The held-out posed-rgbd sequences (``holdout`` is one folder name or several, comma-separated)."""
    return tuple(n.strip() for n in (config.holdout or "").split(",") if n.strip())


def config_holdout_batches(
    config: TrainConfig, sample_opt: SampleOptions, wide: bool = False
) -> list[dict[str, torch.Tensor]]:
    """Validation batches cut from each held-out posed-rgbd sequence (``holdout_samples`` per sequence;
    ``wide``: neighbours drawn from every overlapping frame, :func:`streams.holdout_batches`)."""
    out: list[dict[str, torch.Tensor]] = []
    for name in holdout_names(config):
        out += _holdout_sequence(config, sample_opt, name, wide)
    return out


def _holdout_sequence(
    config: TrainConfig, sample_opt: SampleOptions, name: str, wide: bool = False
) -> list[dict[str, torch.Tensor]]:
    for spec in config.data:
        kind, _, rest = spec.partition(":")
        if kind != "posed-rgbd" or not rest:
            continue
        root = Path(rest)
        if (root / "K.txt").is_file() and root.name == name:
            raise InputError(f"holdout {name}: it is the only sequence of {spec}; nothing left to train on")
        if (root / name / "K.txt").is_file():
            console.info(f"train: validating on the held-out sequence {root / name}")
            return holdout_batches(
                root,
                name,
                sample_opt,
                config.holdout_samples,
                config.holdout_patch or config.val_patch,
                config.seed,
                wide=wide,
            )
    raise InputError(f"holdout {name!r}: no posed-rgbd data source holds a sequence folder of that name")


def unseen_mask(visible: torch.Tensor, label: np.ndarray) -> np.ndarray:
    """(H, W) bool: the labelled pixels (``label`` >= 0, a plane index at the reference resolution)
    whose true plane no neighbour sees: the visible share of :meth:`ClassicalMatcher.grid_evidence`
    ((D, h, w) on the matching grid, read at each pixel's nearest grid cell) is 0 at the label. Most
    gross errors on ScanNet and kinect_ch5 fall there (docs/benchmarks.md)."""
    vis = visible.detach().float().cpu().numpy()
    D, h, w = vis.shape
    H, W = label.shape
    ys = np.minimum(((np.arange(H) + 0.5) * h / H).astype(np.int64), h - 1)
    xs = np.minimum(((np.arange(W) + 0.5) * w / W).astype(np.int64), w - 1)
    lab = np.clip(label, 0, D - 1)
    seen = vis[lab, ys[:, None], xs[None, :]]
    return (label >= 0) & (seen <= 0)


#: The logit scales the held-out validation also scores after the CRF (a diagnostic: how the CRF,
#: tuned on the classical logits, would take softer logits; the weights are used at scale 1).
SCALE_PROBES = (0.3, 0.5, 1.0)


@torch.no_grad()
def validate_refined(
    model: nn.Module,
    batches: list[dict[str, torch.Tensor]],
    device: torch.device,
    classical: bool = False,
    scales: tuple[float, ...] = (),
    scale: float = 1.0,
) -> dict[str, float]:
    """The product's score of a residual model: each sample's grid log-probabilities through the guided
    aggregation and the CRF exactly as ``deepmvs depth`` runs them (default options), then abs_rel / a1
    against the GT depth. ``classical``: the same with a zero correction (``--method classical``).
    ``scale``: the logits multiplied by it (1: as the weights are used; ``benchmarks/logit_scale.py``).
    ``scales``: also score the logits multiplied by each of these and report the best one
    (``best_scale``, ``best_abs_rel``); ``abs_rel`` / ``a1`` are those at ``scale``; ``far`` (at
    ``scale``): the share of finite-depth pixels answered at infinity (:func:`far_share`); ``gross``
    (at ``scale``): the share off by more than 50 % in depth (:func:`gross_share`); with the visible
    share (``res_visibility``): ``unseen``, the share of those pixels whose true plane no neighbour
    sees (:func:`unseen_mask`), and ``gross_unseen``, the gross share among them."""
    from ..core.settings import DepthOptions
    from ..mvs.refine.crf import aggregate_and_refine
    from .residual import reference_rgb

    was_training = model.training
    model.eval()
    opts = DepthOptions()
    probes = (1.0,) if classical else tuple(dict.fromkeys((float(scale), *scales)))
    rel: dict[float, list[float]] = {s: [] for s in probes}
    a1: dict[float, list[float]] = {s: [] for s in probes}
    far: list[float] = []
    gross: list[float] = []
    unseen: list[float] = []
    gross_unseen: list[tuple[float, int]] = []  # (gross share, pixels) per sample: pooled over pixels
    dark_rel: list[np.ndarray] = []  # per-pixel relative depth errors on dark pixels (dark_mask), pooled
    for b in batches:
        b = to_device(b, device)
        scores, visible = model.evidence(b["ref"], b["nbrs"], b["homographies"])
        if classical:
            logits = scores / model.classical_temperature
        else:
            logits = model.grid_logits(b["ref"], scores, visible)
        for i in range(logits.shape[0]):
            rgb = reference_rgb(b["ref"][i])
            gt, valid = b["disparity"][i].cpu().numpy(), b["valid"][i].cpu().numpy()
            for s in probes:
                lp = torch.log_softmax(logits[i].float().cpu() * s, dim=0)
                res, _ = aggregate_and_refine(lp, rgb, float(b["max_disparity"][i]), opts)
                m = _disparity_metrics(res.disparity, gt, valid)
                if m is not None:
                    rel[s].append(m["abs_rel"])
                    a1[s].append(m["a1"])
                if s == probes[0]:
                    step = float(b["max_disparity"][i]) / max(1, logits.shape[1] - 1)
                    f = far_share(res.disparity, gt, valid, step)
                    if f is not None:
                        far.append(f)
                    g = gross_share(res.disparity, gt, valid)
                    if g is not None:
                        gross.append(g)
                    dark = dark_mask(rgb) & valid & (gt > 0)
                    if dark.any():
                        dark_rel.append(depth_errors(res.disparity[dark], gt[dark]))
                    if visible is not None:
                        # the label rule on the GT (the batch's "label" is -1 outside the crop's valid GT)
                        lab = disparity_to_label(gt, float(b["max_disparity"][i]), logits.shape[1])
                        out_v = unseen_mask(visible[i, 0], lab) & valid & (gt > 0)  # channel 0: visible share
                        scored = int((valid & (gt > 0)).sum())
                        if scored:
                            unseen.append(float(out_v.sum()) / scored)
                        gu = gross_share(res.disparity, gt, out_v)
                        if gu is not None:
                            gross_unseen.append((gu, int(out_v.sum())))
    if was_training:
        model.train()
    mean = {s: float(np.mean(rel[s])) if rel[s] else float("nan") for s in probes}
    first = probes[0]
    out = {
        "abs_rel": mean[first],
        "a1": float(np.mean(a1[first])) if a1[first] else float("nan"),
        "far": float(np.mean(far)) if far else float("nan"),
        "gross": float(np.mean(gross)) if gross else float("nan"),
    }
    if dark_rel:
        e = np.concatenate(dark_rel)
        out["dark"] = e.size / max(1, sum(int((b["valid"] & (b["disparity"] > 0)).sum()) for b in batches))
        out["dark_abs_rel"] = float(np.minimum(e, 10.0).mean())  # (an answer at infinity counts 10)
        out["dark_gross"] = float((e > 0.5).mean())
    if unseen:
        n = sum(k for _, k in gross_unseen)
        out["unseen"] = float(np.mean(unseen))
        out["gross_unseen"] = sum(g * k for g, k in gross_unseen) / n if n else float("nan")
    if scales and not classical:
        best = min(probes, key=lambda s: mean[s] if np.isfinite(mean[s]) else float("inf"))
        out.update(best_scale=float(best), best_abs_rel=mean[best])
    return out
