"""The memory guard of the dense stages: a map whose sweep volume cannot fit in the available memory is
refused with one clear line before any work."""

from __future__ import annotations

import math

from ..core.errors import InputError
from ..core.settings import DepthOptions


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux MemAvailable), None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def estimated_bytes(height: int, width: int, num_planes: int, options: DepthOptions) -> int:
    """A rough peak of one reference's dense stages: float32 (D, H, W) volumes held at once (the
    matcher's top-k and log-probabilities, the CRF's unary and marginals, the aggregation's scans)."""
    volumes = 8 + (6 if options.aggregate == "sgm" else 2 if options.aggregate == "guided" else 0)
    return 4 * volumes * num_planes * height * width


def check_memory(name: str, hw: tuple[int, int], options: DepthOptions) -> None:
    """Refuse (one clear line, before any work) a map that cannot fit in the available memory."""
    avail = available_memory()
    if avail is None or not options.memory_guard:
        return
    H, W = hw
    need = estimated_bytes(H, W, options.planes, options)
    if need <= 0.9 * avail:
        return
    fit = int(H * math.sqrt(0.9 * avail / need)) // 8 * 8
    raise InputError(
        f"{name}: a {W} x {H} map with {options.planes} planes needs about {need / 2**30:.1f} GiB, "
        f"more than the {avail / 2**30:.1f} GiB available; use --image-height {max(fit, 8)} "
        "(or fewer --num-disparities)"
    )
