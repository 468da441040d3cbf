"""``deepmvs sfm --known-poses``: the given model's poses read (raw quaternions kept) and laid out in the
feature database, so points are triangulated with the poses held fixed."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from struct import error as struct_error
from typing import Any

from ..core.console import name_list, plural
from ..core.errors import InputError
from ..io.colmap_model import add_camera_copy
from .colmap_log import first_line


# ------------------------------------------------------------------------------------------------
# Known poses
# ------------------------------------------------------------------------------------------------
def raw_quaternions(path: Path) -> dict[str, tuple[float, float, float, float]]:
    """The stored (unnormalised) rotation quaternion of each image of a COLMAP model folder.

    Read by hand because pycolmap normalises quaternions on load, so a zero (or NaN) quaternion would
    silently become a rotation; COLMAP's images.txt / images.bin layouts are documented and stable.
    """
    import struct

    path = Path(path)
    out: dict[str, tuple[float, float, float, float]] = {}
    if (path / "images.txt").is_file():
        # two lines per image (the second, its 2D points, may be empty): keep empty lines for pairing
        lines = (path / "images.txt").read_text(errors="replace").splitlines()
        data = [ln for ln in lines if not ln.lstrip().startswith("#")]
        for ln in data[0::2]:
            f = ln.split()
            if len(f) >= 10:
                try:
                    out[" ".join(f[9:])] = tuple(float(x) for x in f[1:5])  # type: ignore[assignment]
                except ValueError:
                    continue
        return out
    raw = (path / "images.bin").read_bytes()
    (n,), o = struct.unpack_from("<Q", raw, 0), 8
    for _ in range(n):
        q = struct.unpack_from("<4d", raw, o + 4)
        o += 4 + 56 + 4  # image_id, qvec + tvec, camera_id
        end = raw.index(b"\0", o)
        name = raw[o:end].decode("utf-8", "replace")
        o = end + 1
        (npts,) = struct.unpack_from("<Q", raw, o)
        o += 8 + 24 * npts
        out[name] = q
    return out


def intrinsics_problem(cam: Any) -> str | None:
    """Why the pycolmap camera ``cam`` cannot describe its images (non-finite parameters, a focal
    length that is not positive, a principal point outside the image), else None."""
    import numpy as np

    w, h = cam.width, cam.height
    if w < 2 or h < 2:
        return f"its size {w}x{h} is not an image size"
    if not np.isfinite(np.asarray(cam.params, np.float64)).all():
        return f"its parameters {list(cam.params)} are not all finite"
    K = np.asarray(cam.calibration_matrix(), np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        return f"its focal length ({fx:.4g}, {fy:.4g}) is not positive"
    if not (0 <= cx <= w and 0 <= cy <= h):
        return f"its principal point ({cx:.4g}, {cy:.4g}) lies outside the {w}x{h} image"
    return None


def load_known_poses(path: Path, names: Sequence[str], sizes: dict[str, tuple[int, int]], images_dir: Path):
    """Read the trusted model; returns a clean reconstruction (posed images, trivial rigs, no points).

    Raises:
        InputError: not a model, no posed images, images missing from ``images_dir``, or size mismatches.
    """
    import pycolmap

    from ..io.colmap_model import require_colmap_model

    path = require_colmap_model(path, "known poses ")
    try:
        model = pycolmap.Reconstruction(str(path))
    except Exception as exc:
        raise InputError(f"cannot read the known-poses model {path}: {first_line(exc)}") from exc
    posed = sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.name)
    if len(posed) < 2:
        raise InputError(f"known-poses model {path} has {len(posed)} posed images; it needs at least 2")
    import numpy as np

    try:
        quats = raw_quaternions(path)
    except (OSError, ValueError, struct_error) as exc:
        raise InputError(f"cannot read the known-poses model {path}: {first_line(exc)}") from exc
    bad = [n for n, q in quats.items() if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6)]
    if bad:
        raise InputError(
            f"known-poses model {path}: {plural(len(bad), 'image')} with a zero or non-finite rotation "
            f"quaternion ({name_list(bad)}); write QW QX QY QZ of a unit quaternion (identity: 1 0 0 0)"
        )
    seen: set[str] = set()
    twice = sorted({im.name for im in posed if im.name in seen or seen.add(im.name)})
    if twice:
        raise InputError(
            f"known-poses model {path}: {plural(len(twice), 'image name')} listed twice "
            f"({name_list(twice)}); give each image once"
        )
    nan_pose = [im.name for im in posed if not np.isfinite(im.cam_from_world().translation).all()]
    if nan_pose:
        raise InputError(
            f"known-poses model {path}: {plural(len(nan_pose), 'image')} with a non-finite translation "
            f"({name_list(nan_pose)}); write TX TY TZ as finite numbers"
        )
    for cam in {im.camera_id: model.camera(im.camera_id) for im in posed}.values():
        problem = intrinsics_problem(cam)
        if problem:
            raise InputError(
                f"known-poses camera {cam.camera_id} ({path}): {problem}; give the intrinsics of the images "
                "in pixels (focal lengths > 0, principal point inside the image)"
            )
    listed = set(names)
    missing = [im.name for im in posed if im.name not in listed]
    if missing:
        raise InputError(
            f"{plural(len(missing), 'image')} of the known-poses model {path} not found in {images_dir}: "
            f"{name_list(missing)} (image names in the model must be paths relative to the image folder)"
        )
    rec = pycolmap.Reconstruction()
    for im in posed:
        if im.name not in sizes:  # unreadable: warned about and skipped by the caller
            continue
        cam = model.camera(im.camera_id)
        if (cam.width, cam.height) != sizes[im.name]:
            w, h = sizes[im.name]
            raise InputError(
                f"known-poses camera {im.camera_id} ({path}) is {cam.width}x{cam.height} but {im.name} is "
                f"{w}x{h}: the model must describe the images at the size they have on disk"
            )
        add_camera_copy(rec, cam)
        new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(new, im.cam_from_world())
    if rec.num_reg_images() < 2:
        raise InputError(f"fewer than 2 images of the known-poses model {path} are readable in {images_dir}")
    return rec


def write_database_layout(rec: Any, database_path: Path) -> None:
    """Add the reconstruction's rigs, cameras, frames and images to a new database with the same ids.

    Feature extraction then reuses these entries (it matches images by name), so the database ids equal
    the model's ids, which ``triangulate_points`` requires.
    """
    import pycolmap

    db = pycolmap.Database.open(str(database_path))
    try:
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for im in rec.images.values():
            db.write_image(im, use_image_id=True)
    finally:
        db.close()


def database_image_names(database_path: Path) -> set[str]:
    import pycolmap

    db = pycolmap.Database.open(str(database_path))
    try:
        return {im.name for im in db.read_all_images() if db.exists_keypoints(im.image_id)}
    finally:
        db.close()
