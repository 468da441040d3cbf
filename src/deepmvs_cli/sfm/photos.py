"""The photo folder: which files are images COLMAP reads, which are photos it cannot (with the fix to
name), and which of the images decode."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..core import console as con
from ..core.console import name_list, plural
from ..core.errors import InputError
from ..core.images import IMAGE_EXTENSIONS, image_size
from .colmap_log import muted_fds

#: photo formats COLMAP's image reader does not take: an iPhone's default HEIC, AVIF, camera raw
UNREADABLE_PHOTO_EXTENSIONS = (
    ".heic", ".heif", ".avif", ".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2",
)  # fmt: skip
CONVERT_HINT = (
    "convert them to JPEG first (e.g. `heif-convert IMG.HEIC IMG.jpg` from libheif, `sips -s format "
    "jpeg` on macOS, or a raw developer), or set the phone's camera format to Most Compatible"
)


def list_images(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursive, case-insensitive extensions), as sorted '/' names.

    Raises:
        InputError: the folder is missing, not a folder, or holds no images.
    """
    images_dir = Path(images_dir)
    if not images_dir.exists():
        raise InputError(f"image folder {images_dir} does not exist: pass the folder that holds your photos")
    if not images_dir.is_dir():
        raise InputError(f"{images_dir} is not a folder: pass the folder that holds your photos")
    files = [p for p in images_dir.rglob("*") if p.is_file()]
    names = sorted(
        p.relative_to(images_dir).as_posix() for p in files if p.suffix.lower() in IMAGE_EXTENSIONS
    )
    other = sorted(
        p.relative_to(images_dir).as_posix() for p in files if p.suffix.lower() in UNREADABLE_PHOTO_EXTENSIONS
    )
    kinds = "/".join(sorted({Path(n).suffix.lower()[1:].upper() for n in other}))
    if not names:
        if other:
            raise InputError(
                f"no readable images in {images_dir}: {plural(len(other), kinds + ' photo')} "
                f"({name_list(other, 3)}), which COLMAP cannot read; {CONVERT_HINT}"
            )
        raise InputError(
            f"no images in {images_dir}: expected {'/'.join(e[1:] for e in IMAGE_EXTENSIONS)} files "
            "(subfolders are searched too)"
        )
    if other:
        con.warn(
            f"sfm: skipping {plural(len(other), kinds + ' photo')} in {images_dir} that COLMAP cannot read "
            f"({name_list(other, 3)}); {CONVERT_HINT}"
        )
    return names


def check_images(images_dir: Path, names: Sequence[str], num_threads: int = -1) -> dict[str, tuple[int, int]]:
    """Decode every image; returns ``{name: (width, height)}`` of the readable ones (decoder noise muted)."""
    workers = (os.cpu_count() or 1) if num_threads < 1 else num_threads
    with muted_fds(), ThreadPoolExecutor(max_workers=max(1, min(workers, 16))) as pool:
        sizes = list(pool.map(lambda n: image_size(Path(images_dir) / n), names))
    return {n: s for n, s in zip(names, sizes, strict=True) if s is not None}
