"""Readers for posed image sets with ground truth, and a posed-workspace writer.

Convention: poses returned here are ``cam_from_world`` (3 x 4); K uses the array-index pixel
convention; depth is z-depth in model units with 0 = invalid.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core.camera import Camera, K_from_colmap
from ..core.errors import InputError
from ..core.images import read_rgb, read_unchanged
from ..core.workspace import Workspace, atomic_dir
from ..io.colmap_model import write_model


@dataclass
class PosedSample:
    """Images with cameras and (optional) GT depth per view. View 0 is the reference."""

    names: list[str]
    images: list[np.ndarray]  # (H, W, 3) uint8 RGB
    cameras: list[Camera]
    depths: list[np.ndarray | None]
    # the files the images were read from (None: made in memory): a posed workspace gets their
    # bytes, not a re-encoded JPEG of the pixels
    sources: list[Path | None] | None = None


# Ground-truth depth files: the one lookup rule, used by eval, report, training and the DeMoN reader.
GT_FILE_NAMES = "<image name>.npy (e.g. IMG_1.jpg.npy) or <name without extension>.npy (IMG_1.npy)"


def gt_path(gt_dir: Path, name: str) -> Path | None:
    """The GT depth file of image ``name`` in ``gt_dir``, in this order: ``<gt>/<image name>.npy``,
    else ``<gt>/<name without extension>.npy``; None if neither exists."""
    for p in (Path(gt_dir) / f"{name}.npy", (Path(gt_dir) / name).with_suffix(".npy")):
        if p.is_file():
            return p
    return None


def load_gt_depth(path: Path) -> np.ndarray:
    """A GT depth map ``.npy`` as (H, W) float32; InputError naming the file for anything else
    (pickled / object arrays are never loaded, a trailing channel of 1 is accepted)."""
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{path}: not a numeric depth array ({str(exc).splitlines()[0][:100]}); "
            "save an H x W float array with numpy.save"
        ) from exc
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2 or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputError(
            f"{path}: a GT depth map must be an H x W numeric array, got shape {a.shape} dtype {a.dtype}"
        )
    return a.astype(np.float32)


def read_gt_depth(gt_dir: Path, name: str) -> np.ndarray:
    """The GT depth map of image ``name`` (:func:`gt_path`, :func:`load_gt_depth`); InputError when
    ``gt_dir`` has none."""
    p = gt_path(gt_dir, name)
    if p is None:
        raise InputError(f"{gt_dir}: no GT depth map for {name} ({GT_FILE_NAMES})")
    return load_gt_depth(p)


def load_demon_sample(folder: Path) -> PosedSample:
    """A DPSNet/DeMoN-format two-view sample: ``0000.jpg``, ``0001.jpg``, ``000{0,1}.npy`` depth,
    ``cam.txt`` (3 x 3 K, shared) and ``poses.txt`` (one row-major 3 x 4 ``cam_from_world`` a line).

    The K in ``cam.txt`` has cx = W / 2, which is the COLMAP-style convention (pixel centres at
    +0.5); it is converted once here to the array-index convention.
    """
    folder = Path(folder)
    try:
        K = np.loadtxt(folder / "cam.txt").reshape(3, 3)
        poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    except (OSError, ValueError) as exc:
        raise InputError(f"{folder} is not a DeMoN/DPSNet sample (cam.txt, poses.txt): {exc}") from exc
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    if len(images) != len(poses):
        raise InputError(f"{folder}: {len(images)} images but {len(poses)} poses in poses.txt")
    names, rgbs, cams, depths = [], [], [], []
    Kidx = K_from_colmap(K)
    for p, pose in zip(images, poses, strict=True):
        rgb = read_rgb(p)
        d = gt_path(folder, p.name)
        names.append(p.name)
        rgbs.append(rgb)
        cams.append(Camera(Kidx, pose, rgb.shape[1], rgb.shape[0]))
        depths.append(None if d is None else load_gt_depth(d))
    return PosedSample(names, rgbs, cams, depths, sources=images)


def write_posed_workspace(ws: Workspace, sample: PosedSample, overwrite: bool = False) -> None:
    """Write a sample's images and true poses as the workspace's ``images/`` and ``sparse/``
    (a PINHOLE model without points; selection then uses the pose rule). Each folder is built
    beside its destination and renamed into place."""
    if ws.has_model() and not overwrite:
        return
    sources = sample.sources or [None] * len(sample.names)
    with atomic_dir(ws.images_dir) as tmp_images:
        for name, img, src in zip(sample.names, sample.images, sources, strict=True):
            out = tmp_images / name
            out.parent.mkdir(parents=True, exist_ok=True)
            if src is not None and Path(src).suffix.lower() == out.suffix.lower():
                shutil.copyfile(src, out)  # the file's own bytes (a JPEG re-encode would lose detail)
            else:
                cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    with atomic_dir(ws.sparse_dir) as tmp_sparse:
        write_model(tmp_sparse, sample.names, sample.cameras)


def _quat_to_R(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3 x 3 rotation (written out: numpy has none built in)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def load_scannet_mvs2d(folder: Path) -> PosedSample:
    """The MVS2D ScanNet demo layout: ``rgb/*.jpg``, ``depth/<frame>.png`` (uint16 mm, 0 = invalid,
    only for some frames), ``pose/<frame>.txt`` (4 x 4 **world-to-camera**), ``intrinsics.txt``
    (3 x 3, COLMAP-style centre convention assumed). The frame with depth comes first."""
    folder = Path(folder)
    K = K_from_colmap(np.loadtxt(folder / "intrinsics.txt").reshape(3, 3))
    frames = sorted(p.stem for p in (folder / "rgb").glob("*.jpg"))
    frames.sort(key=lambda f: not (folder / "depth" / f"{f}.png").exists())
    names, imgs, cams, depths = [], [], [], []
    for f in frames:
        img = read_rgb(folder / "rgb" / f"{f}.jpg")
        pose = np.loadtxt(folder / "pose" / f"{f}.txt").reshape(4, 4)[:3]
        d = folder / "depth" / f"{f}.png"
        names.append(f"{f}.jpg")
        imgs.append(img)
        cams.append(Camera(K, pose, img.shape[1], img.shape[0]))
        depths.append(read_unchanged(d).astype(np.float32) / 1000.0 if d.exists() else None)
    return PosedSample(names, imgs, cams, depths, sources=[folder / "rgb" / n for n in names])


def load_tum_style_rgbd(folder: Path, K: np.ndarray, depth_scale: float, depth_ext: str) -> PosedSample:
    """slambook2-style RGB-D frames: ``color/<i>.png``, ``depth/<i><depth_ext>`` (uint16, depth = value /
    ``depth_scale``), ``pose.txt`` lines ``tx ty tz qx qy qz qw`` **camera-to-world** (one per frame,
    in order). ``K`` is given in the array-index convention."""
    folder = Path(folder)
    poses = np.loadtxt(folder / "pose.txt").reshape(-1, 7)
    names, imgs, cams, depths = [], [], [], []
    for i, row in enumerate(poses, start=1):
        img = read_rgb(folder / "color" / f"{i}.png")
        R_wc = _quat_to_R(*row[3:])
        R = R_wc.T
        t = -R @ row[:3]
        d = read_unchanged(folder / "depth" / f"{i}{depth_ext}")
        names.append(f"{i}.png")
        imgs.append(img)
        cams.append(Camera(K, np.c_[R, t], img.shape[1], img.shape[0]))
        depths.append(None if d is None else d.astype(np.float32) / depth_scale)
    return PosedSample(names, imgs, cams, depths, sources=[folder / "color" / n for n in names])


def triangulate_posed_workspace(ws: Workspace, sample: PosedSample) -> int:
    """A posed sample (``PosedSample``) -> ``ws`` as ``sfm --known-poses`` makes it (images,
    sparse points triangulated with the poses held fixed, views.json); returns the number of points.
    How the evaluation gives a posed sample its sparse points, as a user would."""
    import shutil
    import tempfile

    from ..core.settings import SfmOptions
    from ..sfm.reconstruction import run_sfm
    from ..sfm.select import run_select

    with tempfile.TemporaryDirectory(prefix="deepmvs-posed-") as tmp:
        posed = Workspace(Path(tmp) / "posed")
        write_posed_workspace(posed, sample, overwrite=True)
        res = run_sfm(posed.images_dir, ws, SfmOptions(known_poses=posed.sparse_dir, overwrite=True))
        for name in sample.names:  # PINHOLE undistortion is the identity: keep the images' bytes
            shutil.copyfile(posed.image_path(name), ws.image_path(name))
    run_select(ws)
    return int(res.num_points3D)
