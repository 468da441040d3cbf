"""The one device rule (``--device auto|cpu|cuda`` -> a ``torch.device``) and OpenBLAS thread control."""

from __future__ import annotations

import contextlib
import ctypes
import functools
from collections.abc import Callable, Iterator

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


@functools.cache
def openblas_threads() -> tuple[Callable[[], int], Callable[[int], None]] | None:
    """(get, set) of the number of threads of the OpenBLAS that numpy loaded, None when not found."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            libs = sorted({ln.split()[-1] for ln in f if "openblas" in ln and ".so" in ln})
    except OSError:
        return None
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", ""):
            for prefix in ("scipy_openblas", "openblas"):
                get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    put.argtypes = [ctypes.c_int]
                    return get, put
    return None


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """numpy's OpenBLAS on one thread inside. Fusion's products are (M, 3) x (3, 3): BLAS threads only
    contend with the view threads (a 300k-point back-projection measured 0.25 s against 0.07 s on one
    thread, 2 busy cores). The values are the same: threads split the rows, each row computed alike."""
    found = openblas_threads()
    if found is None:
        yield
        return
    get, put = found
    old = int(get())
    put(1)
    try:
        yield
    finally:
        put(old)
