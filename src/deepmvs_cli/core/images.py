"""The one place that reads image files (OpenCV), one function per need.

* :func:`read_rgb` -- an (H, W, 3) uint8 RGB image that must be there (raises :class:`InputError`
  naming the file and a fix); ``size=(width, height)`` resizes it (area interpolation) when it differs,
  and refuses a size of another aspect ratio (a squashed image would be matched silently).
* :func:`try_read_rgb` -- the same, None where the file is missing or undecodable (optional colours).
* :func:`workspace_rgb` -- a workspace image (``WS/images/<name>``) at a camera's resolution; an
  unreadable one is a :class:`WorkspaceError` (rerun ``deepmvs sfm``).
* :func:`read_bgr` -- OpenCV's own channel order, for code that re-encodes the pixels as they are.
* :func:`read_unchanged` -- the stored pixels as they are (16-bit depth PNGs, EXR, alpha), or None.
* :func:`image_size` -- (width, height) of a decodable image, else None.
* :func:`read_exr` -- a single-channel float EXR (depth), OpenCV or the ``openexr`` package.

Colour images are read as COLMAP reads them: the pixels as stored, the EXIF Orientation tag ignored
(``cv2.IMREAD_IGNORE_ORIENTATION``), so a phone photo stored sideways is the image its camera describes.

Writing stays with the formats that write (they know their atomic paths and codecs).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # for OpenCV builds with OpenEXR

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from .errors import InputError, WorkspaceError  # noqa: E402

if TYPE_CHECKING:
    from .camera import Camera
    from .workspace import Workspace

#: the photo files COLMAP's image reader and OpenCV both decode (matched case-insensitively)
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
DEFAULT_FIX = "check that it exists and is an image OpenCV can decode (jpg, png, tif, bmp)"
#: the stored pixels, as COLMAP decodes them (OpenCV would otherwise apply the EXIF Orientation tag)
COLOR_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


def same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether sizes ``a`` and ``b`` (width, height) have the same aspect ratio up to the rounding of
    a resize (one pixel of the larger image)."""
    (w, h), (W, H) = a, b
    return abs(w * H - h * W) <= max(w, h, W, H)


def _resized(img: np.ndarray, size: tuple[int, int] | None, path: Path | str) -> np.ndarray:
    if size is None:
        return img
    w, h = int(size[0]), int(size[1])
    if img.shape[:2] == (h, w):
        return img
    if not same_aspect((img.shape[1], img.shape[0]), (w, h)):
        raise InputError(
            f"{path} is {img.shape[1]} x {img.shape[0]} pixels but its camera is {w} x {h}: resizing would "
            "squash it; give the image at its camera's size (rerun `deepmvs sfm` for a workspace image)"
        )
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _imread(path: Path | str, flags: int) -> np.ndarray | None:
    try:
        return cv2.imread(str(path), flags)
    except cv2.error:  # a path OpenCV refuses outright
        return None


def read_bgr(path: Path | str, fix: str | None = None) -> np.ndarray:
    """(H, W, 3) uint8 in OpenCV's BGR order (EXIF orientation ignored); :class:`InputError` (path
    and ``fix``) when unreadable."""
    img = _imread(path, COLOR_FLAGS)
    if img is None:
        raise InputError(f"cannot read {path}; {fix or DEFAULT_FIX}")
    return img


def try_read_rgb(path: Path | str, size: tuple[int, int] | None = None) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB (resized to ``size`` = (width, height) when given), None when unreadable;
    :class:`InputError` when ``size`` has another aspect ratio."""
    img = _imread(path, COLOR_FLAGS)
    if img is None:
        return None
    return np.ascontiguousarray(cv2.cvtColor(_resized(img, size, path), cv2.COLOR_BGR2RGB))


def read_rgb(path: Path | str, size: tuple[int, int] | None = None, fix: str | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB (resized to ``size`` = (width, height) when given); :class:`InputError`
    naming the file and ``fix`` when it is missing or undecodable."""
    img = try_read_rgb(path, size)
    if img is None:
        raise InputError(f"cannot read {path}; {fix or DEFAULT_FIX}")
    return img


def workspace_rgb(ws: Workspace, name: str, camera: Camera | None = None) -> np.ndarray:
    """The workspace image ``name`` as uint8 RGB, at ``camera``'s resolution when given."""
    path = ws.image_path(name)
    size = None if camera is None else (camera.width, camera.height)
    try:
        img = try_read_rgb(path, size)
    except InputError as exc:
        raise WorkspaceError(str(exc)) from None
    if img is None:
        raise WorkspaceError(f"cannot read {path}; rerun `deepmvs sfm` to regenerate the workspace images")
    return img


def read_unchanged(path: Path | str) -> np.ndarray | None:
    """The stored pixels as they are (any depth and channel count, no EXIF rotation), None when
    unreadable."""
    return _imread(path, cv2.IMREAD_UNCHANGED)


def image_size(path: Path | str) -> tuple[int, int] | None:
    """(width, height) of a decodable image with at least 2 x 2 pixels (as stored, EXIF orientation
    ignored), else None."""
    try:
        img = read_unchanged(path)
    except Exception:  # noqa: BLE001 - permission errors, decoder failures
        return None
    if img is None or img.ndim < 2 or img.shape[0] < 2 or img.shape[1] < 2:
        return None
    return int(img.shape[1]), int(img.shape[0])


def read_exr(path: Path | str) -> np.ndarray:
    """(H, W) float32 of a single-channel (or the first channel of a multi-channel) EXR file: OpenCV
    when built with OpenEXR (``OPENCV_IO_ENABLE_OPENEXR=1``), else the ``openexr`` package."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist")
    if cv2.haveImageReader(str(path)):
        d = read_unchanged(path)
        if d is not None:
            return (d[..., 0] if d.ndim == 3 else d).astype(np.float32)
    try:
        import OpenEXR
    except ImportError as exc:
        raise InputError(
            f"cannot read {path}: this OpenCV has no OpenEXR support; `pip install openexr`"
        ) from exc
    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            key = next((k for k in ("Y", "Z", "R", "depth", "RGB", "RGBA") if k in ch), sorted(ch)[0])
            d = np.asarray(ch[key].pixels)
    except Exception as exc:  # noqa: BLE001 - the bindings raise plain exceptions
        raise InputError(f"cannot read {path}: {exc}") from exc
    return (d[..., 0] if d.ndim == 3 else d).astype(np.float32)


#: EXIF tags of the capture time: DateTimeOriginal / SubsecTimeOriginal (Exif IFD), DateTime (IFD0).
_EXIF_IFD, _DATETIME_ORIGINAL, _SUBSEC_ORIGINAL, _DATETIME = 0x8769, 0x9003, 0x9291, 0x0132


def capture_time(path: Path | str) -> str | None:
    """The photo's EXIF capture time as a sortable string ("YYYY:MM:DD HH:MM:SS[.fff]": EXIF's own
    fixed-width format, so string order is time order), else None (no EXIF, no time, unreadable).
    Pillow reads only the header; OpenCV exposes no EXIF tags."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(_EXIF_IFD)
            t = sub.get(_DATETIME_ORIGINAL) or exif.get(_DATETIME)
            frac = sub.get(_SUBSEC_ORIGINAL)
    except (OSError, ValueError, SyntaxError):
        return None
    if not isinstance(t, str) or len(t.strip()) < 19 or t.startswith("0000"):
        return None
    t = t.strip()[:19]
    if isinstance(frac, str) and frac.strip().isdigit():
        t += "." + frac.strip()
    return t
