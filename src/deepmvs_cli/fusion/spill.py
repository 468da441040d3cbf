"""The fused points on disk before they are written: the spill file of (x, y, z, colour, normal, view) records
and the streamed binary PLY writer that turns it into the output cloud."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..core.errors import PipelineError
from ..core.workspace import TMP_MARK
from ..io.depthmap import DepthMap

PLY_DTYPE = np.dtype(
    [(k, "<f8") for k in ("x", "y", "z", "nx", "ny", "nz")] + [(k, "u1") for k in ("red", "green", "blue")]
)


_PLY_FIELDS = np.dtype(
    [("xyz", "<f8", (3,)), ("normal", "<f8", (3,)), ("rgb", "u1", (3,))]
)  # PLY_DTYPE's bytes


# a spilled point read back: its PLY record and its view
SPILL_DTYPE = np.dtype(_PLY_FIELDS.descr + [("view", "<i4")])


_BLOCK = 1 << 18  # spill records read at a time


class Spill:
    """Fused points appended to an unnamed temporary file in ``directory`` as PLY records (it disappears
    when closed, also when the process is killed; the view of each point is kept as a count per view);
    read back with plain reads, so the cloud never counts towards the resident memory as a mapped file
    would, or copied by the kernel into the PLY when the normals are the views' (:meth:`copy_to`)."""

    def __init__(self, directory: Path, knn: int | None) -> None:
        self.knn = knn  # view normals with this window (None: none, the cloud's are estimated later)
        self.file: BinaryIO = tempfile.TemporaryFile(prefix=TMP_MARK + "fuse.", dir=directory)  # noqa: SIM115
        self.count = 0
        self.centers: list[np.ndarray] = []  # camera centre of each view that emitted points
        self.ends: list[int] = []  # after how many points each of those views' points end
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)

    def add(self, dm: DepthMap, P: np.ndarray, C: np.ndarray, N: np.ndarray | None) -> None:
        """Append the points ``P`` of ``dm``, their colours ``C`` in [0, 1] and normals ``N`` (None: 0)."""
        if not len(P):
            return
        rec = np.empty(len(P), _PLY_FIELDS)
        rec["xyz"], rec["rgb"], rec["normal"] = P, _color_bytes(C), 0.0 if N is None else N
        self.file.write(rec.data)
        self.centers.append(dm.camera.center)
        self.count += len(P)
        self.ends.append(self.count)
        self.lo = np.minimum(self.lo, P.min(0))
        self.hi = np.maximum(self.hi, P.max(0))

    def blocks(self, size: int = _BLOCK) -> Iterator[np.ndarray]:
        """The points as SPILL_DTYPE records, ``size`` at a time."""
        self.file.flush()
        fd, item, ends = self.file.fileno(), PLY_DTYPE.itemsize, np.asarray(self.ends)
        for start in range(0, self.count, size):
            n = min(size, self.count - start)
            rec = np.empty(n, SPILL_DTYPE)
            raw = np.frombuffer(os.pread(fd, n * item, start * item), np.uint8).reshape(n, item)
            rec.view(np.uint8).reshape(n, SPILL_DTYPE.itemsize)[:, :item] = raw
            rec["view"] = np.searchsorted(ends, np.arange(start, start + n), side="right")
            yield rec

    def all(self) -> np.ndarray:
        return np.concatenate(list(self.blocks())) if self.count else np.zeros(0, SPILL_DTYPE)

    def copy_to(self, out: BinaryIO) -> None:
        """Append the PLY records (with the view normals) to the file ``out``."""
        self.file.flush()
        out.flush()
        size, done = self.count * PLY_DTYPE.itemsize, 0
        try:
            while done < size:
                sent = os.sendfile(out.fileno(), self.file.fileno(), done, size - done)
                if sent == 0:
                    break
                done += sent
        except OSError:  # no file-to-file sendfile here: plain reads and writes
            if done:
                raise
        if done < size:
            self.file.seek(done)
            shutil.copyfileobj(self.file, out, 1 << 24)

    def close(self) -> None:
        self.file.close()


def ply_records(rec: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """PLY records of spilled points (their own normals, or ``normals``)."""
    out = np.empty(len(rec), PLY_DTYPE)
    out.view(np.uint8).reshape(-1, PLY_DTYPE.itemsize)[:] = rec.view(np.uint8).reshape(
        -1, SPILL_DTYPE.itemsize
    )[:, : PLY_DTYPE.itemsize]
    if normals is not None:
        for a, key in enumerate(("nx", "ny", "nz")):
            out[key] = normals[:, a]
    return out


def _color_bytes(colors: np.ndarray) -> np.ndarray:
    """Colours in [0, 1] as the bytes open3d writes: round(clip(c, 0, 1) * 255), halves away from 0."""
    v = np.clip(colors, 0, 1) * 255.0
    r = np.floor(v)
    return (r + (v - r >= 0.5)).astype(np.uint8)


def ply_header(count: int) -> bytes:
    props = "".join(f"property double {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
    props += "".join(f"property uchar {k}\n" for k in ("red", "green", "blue"))
    return (
        f"ply\nformat binary_little_endian 1.0\ncomment Created by deepmvs\nelement vertex {count}\n"
        f"{props}end_header\n"
    ).encode("ascii")


def write_streamed(path: str, count: int, records: Iterator[np.ndarray]) -> bool:
    written = 0
    with open(path, "wb") as f:
        f.write(ply_header(count))
        for rec in records:
            f.write(np.ascontiguousarray(rec).data)
            written += len(rec)
    if written != count:
        raise PipelineError(f"internal error: {written} of {count} fused points reached {path}")
    return True
