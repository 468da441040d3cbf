"""Training checkpoints and exported weights: the checkpoint files of a run (with the RNG states, so a
resumed run continues exactly), initialisation from another run and the weights export."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..core.errors import InputError
from .train_config import TrainConfig
from .weights import CHECKPOINT_FORMAT, save_torch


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


def widen_state(own: dict[str, torch.Tensor], src: dict[str, torch.Tensor]) -> list[str]:
    """Zero-pad, in place in ``src``, the tensors that a network setting widened along the input
    channels (dim 1: e.g. the residual's ``res_visibility`` input): ``src[k]`` becomes a tensor of
    ``own[k]``'s shape with the old weights in the leading channels and zeros in the new ones, so the
    widened network computes exactly what the checkpoint did; a scalar parameter added since with a
    zero start (a gate that starts open) is added at zero. Returns the names widened or added."""
    widened = []
    for k, v in list(src.items()):
        o = own.get(k)
        if o is None or tuple(o.shape) == tuple(v.shape) or o.dim() != v.dim() or o.dim() < 2:
            continue
        if o.shape[0] == v.shape[0] and o.shape[2:] == v.shape[2:] and o.shape[1] > v.shape[1]:
            w = torch.zeros_like(o)
            w[:, : v.shape[1]] = v
            src[k] = w
            widened.append(k)
    for k, o in own.items():  # a parameter added since, at its zero start (e.g. the residual's gate)
        if k not in src and o.dim() == 0 and not bool(o.any()):
            src[k] = o.clone()
            widened.append(k)
    return widened


def export_weights(model: nn.Module, path: Path, meta: dict[str, Any]) -> Path:
    """Write inference weights with :func:`deepmvs_cli.learning.weights.save_weights` (a weights_only torch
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
    save_torch(payload, path)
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
    ema: nn.Module | None = None,
) -> Path:
    """``OUT/checkpoints/step_N.pt``: everything a resumed run needs (``ema``: the averaged weights,
    which :func:`deepmvs_cli.learning.weights.read_weights` prefers when it loads a checkpoint)."""
    path = checkpoint_dir(out) / f"step_{step:08d}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "step": int(step),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "model_config": model.config.to_dict() if hasattr(model, "config") else None,
        "optimizer": opt.state_dict(),
        "config": config.to_dict(),
        "rng": _rng_state(),
        "extra": _jsonable(extra),
    }
    if ema is not None:
        payload["ema"] = {k: v.detach().cpu() for k, v in ema.state_dict().items()}
    save_torch(payload, path)
    for old in list_checkpoints(out)[: -max(1, config.keep_checkpoints)]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path} is not a deepmvs training checkpoint")
    return ck
