"""Which image pairs SfM matches: ``--matcher auto``'s choice by set size, names, capture times and
known poses, and the pair lists deepmvs writes itself (sequential in capture-time order, spatial
from known camera centres) for pycolmap's imported-pairs matcher."""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

#: ``--matcher auto``: up to this many images every pair is matched (435 pairs at 30); above it, photos
#: named as a numbered sequence (IMG_0001.jpg ..., frame_000123.png: one camera's order of capture)
#: are matched sequentially, each with its next ``--overlap`` plus quadratic steps, with an
#: exhaustive pass afterwards if that leaves any photo unregistered; known poses go spatial.
AUTO_EXHAUSTIVE_MAX = 30
_NUMBERED = re.compile(r"^(.*?)(\d+)$")


def auto_pairing(
    names: Sequence[str], known_poses: bool, times: Mapping[str, str | None] | None = None
) -> tuple[str, str]:
    """The pair strategy ``--matcher auto`` picks for these image names: (strategy, why). ``times``:
    each image's EXIF capture time (:func:`deepmvs_cli.core.images.capture_time`), for photos not
    named in order: ``sequential-time`` when every one has a time and nearly all differ."""
    n = len(names)
    if n <= AUTO_EXHAUSTIVE_MAX:
        return "exhaustive", f"{n} images (at most {AUTO_EXHAUSTIVE_MAX}: every pair)"
    if known_poses:
        return "spatial", f"{n} images with known poses (nearest camera centres)"
    stems = [Path(x).with_suffix("").as_posix() for x in names]
    parts = [_NUMBERED.match(x) for x in stems]
    if (
        all(parts)
        and len({m.group(1) for m in parts if m}) == 1
        and len({Path(x).suffix.lower() for x in names}) == 1
    ):
        return "sequential", f"{n} images named as one numbered sequence (capture order)"
    got = [times.get(x) for x in names] if times else []
    if got and all(got) and len(set(got)) >= 0.9 * n:
        return "sequential-time", f"{n} images ordered by their EXIF capture time"
    return "exhaustive", f"{n} images in no numbered or timed order (every pair)"


def sequential_pairs(order: Sequence[str], overlap: int) -> list[tuple[str, str]]:
    """The pairs of COLMAP's sequential matcher for images in this order: each with its next
    ``overlap`` images and with those 2, 4, 8 ... places ahead (its quadratic overlap), each pair
    once. For an order COLMAP cannot see (it sorts by name): the EXIF capture time."""
    n = len(order)
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        steps = set(range(1, int(overlap) + 1))
        k = 1
        while 2**k < n:
            steps.add(2**k)
            k += 1
        for s in steps:
            if i + s < n:
                pairs.add((i, i + s))
    return [(order[i], order[j]) for i, j in sorted(pairs)]


def write_spatial_pairs(model: Any, names: list[str], k: int, path: Path) -> int:
    """Write the pairs file of the spatial matcher for known poses: each image with its ``k`` nearest
    images by camera centre (a pair once). Returns the number of pairs. Brute force in blocks of 1024
    rows (memory 1024 x N distances): 10,000 images take well under a second."""
    import numpy as np

    by_name = {model.images[i].name: model.images[i] for i in model.reg_image_ids()}
    use = [n for n in names if n in by_name]
    centers = np.array([by_name[n].projection_center() for n in use], np.float64)
    kk = min(int(k), len(use) - 1)
    pairs: set[tuple[int, int]] = set()
    for a in range(0, len(use), 1024):
        d = np.linalg.norm(centers[a : a + 1024, None] - centers[None], axis=-1)
        for r, row in enumerate(d):
            i = a + r
            row[i] = np.inf
            for j in np.argpartition(row, kk - 1)[:kk] if kk > 0 else []:
                pairs.add((min(i, int(j)), max(i, int(j))))
    with open(path, "w", encoding="utf-8") as f:
        for i, j in sorted(pairs):
            f.write(f"{use[i]} {use[j]}\n")
    return len(pairs)
