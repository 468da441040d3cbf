"""Writing PLY files that are verified before they become final.

open3d's writers return success even when the disk filled up mid-write (a truncated file with a
complete header), so every cloud and mesh is written to a temporary name, its size is checked against
its own header, it is flushed to disk, and only then renamed into place. The header check is written
here because no maintained library exposes "does this binary PLY hold what its header says" without
reading the whole file back.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ..core.errors import PipelineError
from ..core.workspace import atomic_path

_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip


def expected_size(path: Path) -> tuple[int, int]:
    """(size the header promises, actual size) of a binary PLY. Elements with list properties (faces)
    are counted as triangles (a count byte + 3 indices), which is what open3d writes."""
    size = os.stat(path).st_size
    data = b""
    with open(path, "rb") as f:  # the header only: a fused cloud is hundreds of MB
        while b"end_header\n" not in data and len(data) < size:
            data += f.read(65536)
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise PipelineError(f"{path}: not a PLY file (no complete header)")
    header = data[: end + len(b"end_header\n")]
    lines = header.decode("ascii", "replace").splitlines()
    if not any(ln.startswith("format binary") for ln in lines):
        return size, size  # ASCII: nothing to check by size
    total, count, record = len(header), 0, 0
    for ln in lines:
        parts = ln.split()
        if parts[:1] == ["element"]:
            total += count * record
            count, record = int(parts[2]), 0
        elif parts[:2] == ["property", "list"]:
            record += _SIZES[parts[2]] + 3 * _SIZES[parts[3]]
        elif parts[:1] == ["property"]:
            record += _SIZES[parts[1]]
    total += count * record
    return total, size


def check_complete(tmp: Path, final: Path, what: str) -> None:
    """Raise PipelineError (naming ``final``) when the PLY ``tmp`` is shorter than its header says (a
    full disk), else fsync it: call it last before ``tmp`` is renamed to ``final``."""
    want, got = expected_size(tmp)
    if got < want:
        raise PipelineError(
            f"writing the {what} {final} stopped after {got} of {want} bytes (disk full?); free "
            f"{(want - got) / 1e6:.1f} MB or more and rerun"
        )
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())


def write_verified(path: Path, write: Any, what: str) -> None:
    """``write(tmp) -> bool`` (an open3d writer) to a temporary ``.ply``, then check, fsync and rename.

    Raises PipelineError naming ``path`` when the writer fails or the file is shorter than its header
    says (a full disk); nothing is left under ``path`` then."""
    path = Path(path)
    with atomic_path(path, suffix=".ply") as tmp:
        if not write(str(tmp)):
            raise PipelineError(f"open3d could not write the {what} {path}")
        check_complete(tmp, path, what)
