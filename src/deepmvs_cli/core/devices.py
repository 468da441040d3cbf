"""The one device rule: ``--device auto|cpu|cuda`` (or a ``torch.device``) -> a ``torch.device``."""

from __future__ import annotations

import torch

from .errors import InputError


def resolve_device(device: str | torch.device) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cpu``, ``cuda`` (``cuda:N``) or a ``torch.device`` as
    given. CUDA without a GPU, or any other name, is an :class:`InputError`."""
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError) as exc:
            raise InputError(f"unknown device {device!r}; choose auto, cpu or cuda") from exc
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"unknown device {device!r}; choose auto, cpu or cuda")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(
            "--device cuda was requested but torch sees no CUDA device; use --device cpu or auto"
        )
    return dev
