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


#: glibc's ``mallopt`` parameters (``<malloc.h>``)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    try:
        lib = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return lib if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim") else None


@contextlib.contextmanager
def reused_large_allocations(threshold: int = 1 << 30) -> Iterator[None]:
    """From here on, blocks up to ``threshold`` bytes come from glibc's heap and go back to it when
    freed, so the next view reuses their pages: by default glibc maps each block above 32 MB afresh
    and unmaps it on free, and a view's plane volumes (27-110 MB each at 0.42 MP and 64 planes) cost
    about 52,000 page faults a view (11 views: 684,908 faults; ``depth --jobs 1`` 8.1-8.3 s against
    7.3-7.4 s with this). The thresholds stay for the rest of the process (glibc cannot go back to
    its adaptive default); on leaving, the heap's free memory is given back to the system
    (``malloc_trim``). Hand-written because neither numpy nor torch exposes the allocator's
    thresholds; where the C library is not glibc, nothing changes."""
    lib = _glibc()
    if lib is None:
        yield
        return
    lib.mallopt(_M_MMAP_THRESHOLD, min(int(threshold), 2**31 - 1))  # (a C int)
    lib.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)  # no trimming on free: malloc_trim on leaving
    try:
        yield
    finally:
        lib.malloc_trim(0)
